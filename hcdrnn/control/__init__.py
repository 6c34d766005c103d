"""Controllers and the closed-loop harness: the NMPC and the baselines share one step interface."""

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
from hcdrnn.control.nmpc import NMPCController, NMPCProblem, NMPCResult
from hcdrnn.control.predictors import (
    ArrayPredictor,
    HistoryModelPredictor,
    LinearPredictor,
    PlantPredictor,
    Predictor,
    fit_arx,
)

__all__ = [
    "PAPER_DISTURBANCE",
    "ArrayPredictor",
    "ClosedLoopConfig",
    "ClosedLoopResult",
    "ComputedTorqueController",
    "ControllerBank",
    "Controller",
    "HistoryModelPredictor",
    "LinearPredictor",
    "Measurement",
    "NMPCController",
    "NMPCProblem",
    "NMPCResult",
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
    "iae",
    "pid_gains",
    "run_closed_loop",
]
