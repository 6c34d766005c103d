"""The Stewart platform plant: parameters, kinematics, virtual-work dynamics, simulation, trajectories."""

from hcdrnn.plant.dynamics import energy, forward_dynamics, inverse_dynamics, mass_matrix
from hcdrnn.plant.kinematics import (
    check_workspace,
    euler_rate_matrix,
    inverse_kinematics,
    leg_jacobian,
    rotation_matrix,
)
from hcdrnn.plant.params import JSON_KEYS, PlantBatch, StewartParams, default_params
from hcdrnn.plant.simulate import Trace, failed_rows, rk4_step, simulate

__all__ = [
    "JSON_KEYS",
    "PlantBatch",
    "StewartParams",
    "Trace",
    "check_workspace",
    "default_params",
    "energy",
    "euler_rate_matrix",
    "failed_rows",
    "forward_dynamics",
    "inverse_dynamics",
    "inverse_kinematics",
    "leg_jacobian",
    "mass_matrix",
    "rk4_step",
    "rotation_matrix",
    "simulate",
]
