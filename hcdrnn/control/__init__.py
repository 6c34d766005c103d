"""Controllers and the closed-loop harness: the NMPC and the baselines share one step interface.

Every controller of the comparison is registered by identifier (:mod:`hcdrnn.control.registry`);
:func:`load_controller` builds one as the experiments do, for a loop of one's own.
"""

from hcdrnn.control.base import Controller, Measurement, ReferenceWindow, StepInfo
from hcdrnn.control.baselines import ComputedTorqueController, PIDController, SlidingModeController, pid_gains
from hcdrnn.control.fuzzy import TSFuzzyModel, fit_ts_fuzzy
from hcdrnn.control.harness import (
    PAPER_DISTURBANCE,
    ClosedLoopConfig,
    ClosedLoopResult,
    ControllerBank,
    Pulse,
    PulseBatch,
    iae,
    run_closed_loop,
)
from hcdrnn.control.loader import LoopController, load_controller
from hcdrnn.control.nmpc import NMPCController, NMPCProblem, NMPCResult
from hcdrnn.control.predictors import (
    ArrayPredictor,
    HistoryModelPredictor,
    LinearPredictor,
    PlantPredictor,
    Predictor,
    fit_arx,
)
from hcdrnn.control.registry import (
    ControllerSpec,
    ControlResources,
    NMPCSetup,
    get_controller,
    initial_force,
    list_controllers,
)

__all__ = [
    "PAPER_DISTURBANCE",
    "ArrayPredictor",
    "ClosedLoopConfig",
    "ClosedLoopResult",
    "ComputedTorqueController",
    "ControlResources",
    "ControllerBank",
    "Controller",
    "ControllerSpec",
    "HistoryModelPredictor",
    "LinearPredictor",
    "LoopController",
    "Measurement",
    "NMPCController",
    "NMPCProblem",
    "NMPCResult",
    "NMPCSetup",
    "PIDController",
    "PlantPredictor",
    "Predictor",
    "Pulse",
    "PulseBatch",
    "ReferenceWindow",
    "SlidingModeController",
    "StepInfo",
    "TSFuzzyModel",
    "fit_arx",
    "fit_ts_fuzzy",
    "get_controller",
    "iae",
    "initial_force",
    "list_controllers",
    "load_controller",
    "pid_gains",
    "run_closed_loop",
]
