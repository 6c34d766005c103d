"""The controller registry: one :class:`ControllerSpec` per controller of the comparison.

Beside the model registry (:mod:`hcdrnn.models.registry`): ``evaluate.py``, the Monte-Carlo study,
the benchmarks, :func:`~hcdrnn.control.load_controller` and the tests name controllers by their
identifier (``hcdrnn_nmpc``, ``pid``, …) and read from the spec its display label (the tables and
figures), the control checkpoints it needs, whether it needs the dataset, whether it is an NMPC, its
expected cost per step and how to build it::

    spec = get_controller("hcdrnn_nmpc")
    resources = ControlResources(default_params(), models=load_control_models("checkpoints", spec.checkpoints))
    controller = spec.build(resources, initial_force=u0)      # a Controller for the harness

The NMPC formulation constants below are the experiments' (``hcdrnn.experiments.tracking`` imports
them); :class:`NMPCSetup` overrides them per study.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from hcdrnn.control.base import Controller
from hcdrnn.control.baselines import ComputedTorqueController, PIDController, SlidingModeController
from hcdrnn.control.fuzzy import fit_ts_fuzzy
from hcdrnn.control.nmpc import NMPCController, NMPCProblem
from hcdrnn.control.predictors import ArrayPredictor, HistoryModelPredictor, LinearPredictor, PlantPredictor, fit_arx
from hcdrnn.errors import ConfigError
from hcdrnn.plant.dynamics import inverse_dynamics
from hcdrnn.plant.params import StewartParams

__all__ = [
    "ARRAY_STATE",
    "ARX_LAGS",
    "CONTROL_SUFFIX",
    "DISTURBANCE_GAIN",
    "LEARNED_HORIZONS",
    "NMPC_ITERATIONS",
    "ORACLE_HORIZONS",
    "ORACLE_SUBSTEPS",
    "PREHISTORY_SAMPLES",
    "ControlResources",
    "ControllerSpec",
    "NMPCSetup",
    "check_controllers",
    "controller_specs",
    "get_controller",
    "initial_force",
    "list_controllers",
    "load_control_models",
    "path_prehistory",
    "register_controller",
]

# (H_p, H_u) of the NMPCs, from the horizon study on the tuning paths (bench/nmpc_formulation.py,
# docs/nmpc-formulation.md) [J]. Learned models (arrays, ARX, TS fuzzy): H_p < 10 leaves the workspace
# (H_p = 3) or errs 20× more (H_p = 5) on the tuning steps; at H_p = 10 the smooth-path IAE at
# H_u = 5 is within 3 % of its H_u = 10 value (H_u = 2: 2.5–3.5× higher; H_u = 3: +7–13 % for the
# ARX, TS fuzzy and MLP models), and H_u = 5 errs 32 % less than H_u = 10 on the steps. The oracle is
# best at H_p = H_u = 10 (1.9e-8 m on the tuning path, against 1.1e-6 at (10, 5) and 5.5e-7 at the
# former (3, 2)).
HISTORY_MODEL_HP = 10
LEARNED_HORIZONS = (HISTORY_MODEL_HP, 5)
ORACLE_HORIZONS = (10, 10)
NMPC_ITERATIONS = 1  # Gauss–Newton iterations per sample: the real-time iteration [J]
# Samples of the path's own past (poses, and inverse-dynamics forces along it) that the NMPCs'
# predictors start from, the recurrent arrays' state warmed along them [J]; 0: the plant at rest
PREHISTORY_SAMPLES = 20
# The arrays predict from their initial recurrent state at every step [J]: carried along the closed
# loop, the DRNN family's state feeds each applied force back into the next prediction and the
# forces alternate (tuning path, H_p = 10, H_u = 2: HCDRNN effort 4.4 N, 67 % of force steps change
# sign; from the initial state 0.14 N, 2 %, the IAE 2 % lower; GRU unchanged or better).
ARRAY_STATE = "initial"
# κ of the NMPCs' offset-free disturbance estimate (integrating profile) [J]: on the tuning path at
# (10, 5) κ = 0.3 cuts the IAE 10× (ARX) and 5× (HCDRNN) with 2–3 % of force steps changing sign;
# κ = 0.5 gains ≤ 8 % more at 7–18 % sign changes; κ = 1 (the plain d(t)) chatters, 64–75 %, 7–8 N.
DISTURBANCE_GAIN = 0.3
# (n_y, n_u) of the ARX-MPC's model and of the control arrays (configs/*_hp10.toml) [J]: on the tuning
# paths at (10, 5), κ = 0.3, the ARX-MPC errs 1.33e-6 m at (3, 4), 1.42e-6 at (4, 4), 6.4e-6 at (2, 3);
# with the 0.3 N pulse 2.63e-6, 5.37e-6 (effort 0.79 N), 6.82e-6 (docs/nmpc-formulation.md §6).
ARX_LAGS = (3, 4)
# RK4 steps per sample inside the oracle's predictor [J]: the experiments simulate the plant with as
# many (``PLANT_SUBSTEPS`` of hcdrnn.experiments.tracking), so the oracle predicts the plant exactly.
ORACLE_SUBSTEPS = 1
# Control models: the arrays trained for H_p = 10 (checkpoints/<model>_hp10, configs/<model>_hp10.toml).
CONTROL_SUFFIX = "_hp10"


@dataclass(frozen=True)
class NMPCSetup:
    """How the NMPCs are posed (defaults: the module's constants).

    ``horizons`` maps controller identifiers to ``(H_p, H_u)``, overriding each spec's own
    (:data:`LEARNED_HORIZONS`, :data:`ORACLE_HORIZONS`; an array's H_p cannot exceed the levels it
    was trained for); ``prehistory`` is the number of the path's past samples the predictors start
    from (0: the plant at rest before t = 0); ``array_state`` and the disturbance estimate are those
    of :class:`~hcdrnn.control.ArrayPredictor` and :class:`~hcdrnn.control.NMPCController`.
    """

    horizons: dict[str, tuple[int, int]] = field(default_factory=dict)
    prehistory: int = PREHISTORY_SAMPLES
    array_state: str = ARRAY_STATE  # ArrayPredictor(state=…): "carry" or "initial"
    disturbance_gain: float = DISTURBANCE_GAIN  # κ of the offset-free estimate (0: off)
    disturbance_profile: str = "integrating"
    arx_lags: tuple[int, int] = ARX_LAGS  # (n_y, n_u) of the ARX-MPC's model

    def __post_init__(self) -> None:
        for name, hz in self.horizons.items():
            if len(hz) != 2 or not 1 <= int(hz[1]) <= int(hz[0]):
                raise ConfigError(f"horizons[{name!r}] must be (H_p, H_u) with 1 <= H_u <= H_p, got {hz}")
        if self.prehistory < 0:
            raise ConfigError(f"prehistory must be >= 0 samples, got {self.prehistory}")


# ------------------------------------------------------------------------------ start of a run
def initial_force(plant: StewartParams, pose: torch.Tensor, pose_rate: torch.Tensor | None = None,
                  pose_accel: torch.Tensor | None = None) -> torch.Tensor:
    """``u(−1)``: the inverse-dynamics leg forces (…, 6) that give the plant at ``pose`` moving at
    ``pose_rate`` (default: at rest) the acceleration ``pose_accel`` (default zero: they hold it).

    The NMPCs assume it applied before their first step, so the rate limit does not let a hovering
    platform fall at the first sample; the experiments and :func:`~hcdrnn.control.load_controller`
    both take it from here.
    """
    pose = torch.as_tensor(pose, dtype=torch.float64)
    rate = torch.zeros_like(pose) if pose_rate is None else torch.as_tensor(pose_rate, dtype=torch.float64)
    accel = torch.zeros_like(pose) if pose_accel is None else torch.as_tensor(pose_accel, dtype=torch.float64)
    return inverse_dynamics(pose, rate, accel, plant)


def path_prehistory(pose: torch.Tensor, pose_rate: torch.Tensor, pose_accel: torch.Tensor,
                    plant: StewartParams) -> tuple[torch.Tensor, torch.Tensor]:
    """Pre-history ``(y(−L) … y(−1), u(−L) … u(−1))`` (each (…, L, 6)) of a plant that followed a path.

    ``pose``, ``pose_rate`` and ``pose_accel`` (…, L + 1, 6) sample the path from ``t = −L·dt`` to
    ``t = 0``; ``u(τ)`` is the inverse-dynamics force at ``τ + 1`` (the force that produced the path's
    motion over ``[τ, τ + 1)``), so ``u(−1)`` is :func:`initial_force` at ``t = 0``.
    """
    if pose.shape[-2] < 2:
        raise ConfigError(f"a pre-history needs at least 2 samples of the path (L + 1), got {pose.shape[-2]}")
    return pose[..., :-1, :], inverse_dynamics(pose[..., 1:, :], pose_rate[..., 1:, :], pose_accel[..., 1:, :], plant)


# ------------------------------------------------------------------------------ resources
def load_control_models(checkpoints: str | os.PathLike, names: Iterable[str]) -> dict[str, torch.nn.Module]:
    """``{name: array}`` from ``<checkpoints>/<name>/best.pt`` (:func:`hcdrnn.train.load_checkpoint`);
    a missing checkpoint is a :class:`ConfigError` naming its path."""
    from hcdrnn.train.checkpoint import build_from_checkpoint, load_checkpoint

    out = {}
    for name in dict.fromkeys(names):
        path = Path(checkpoints) / name / "best.pt"
        if not path.exists():
            raise ConfigError(f"missing control checkpoint {path}")
        out[name] = build_from_checkpoint(load_checkpoint(path))
    return out


class ControlResources:
    """What the builders draw on, shared by every controller built from it.

    ``models`` maps control checkpoint names (``hcdrnn_hp10``, …) to trained predictor arrays;
    ``dataset`` (a :class:`~hcdrnn.data.Dataset`) is needed by the ARX and TS fuzzy models, which are
    fitted on its training split on first use and then shared by every controller built here.
    """

    def __init__(self, plant: StewartParams, dt: float = 0.01, models: dict[str, torch.nn.Module] | None = None,
                 dataset: Any = None, setup: NMPCSetup = NMPCSetup()) -> None:
        self.plant, self.dt, self.models, self.dataset, self.setup = plant, dt, dict(models or {}), dataset, setup

    def has(self, spec: ControllerSpec) -> bool:
        """Whether ``spec``'s checkpoints (and dataset) are here."""
        return all(c in self.models for c in spec.checkpoints) and (self.dataset is not None or not spec.needs_dataset)

    def model(self, checkpoint: str) -> torch.nn.Module:
        if checkpoint not in self.models:
            raise ConfigError(f"no control model {checkpoint!r} loaded; loaded: {sorted(self.models)}")
        return self.models[checkpoint]

    @functools.cached_property
    def training_split(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """``[(pose, forces), …]`` of the dataset's training trajectories."""
        if self.dataset is None:
            raise ConfigError("this controller's model is fitted on the dataset; none was given")
        return [(torch.as_tensor(r.pose), torch.as_tensor(r.forces)) for r in self.dataset.split("train")]

    @functools.cached_property
    def arx(self) -> LinearPredictor:
        """The ARX model (``setup.arx_lags``) fitted on the training split."""
        return fit_arx(self.training_split, *self.setup.arx_lags)

    @functools.cached_property
    def fuzzy(self):
        """The TS fuzzy model fitted on the training split."""
        return fit_ts_fuzzy(self.training_split)


# ------------------------------------------------------------------------------ specs
Builder = Callable[..., Controller]


@dataclass(frozen=True)
class ControllerSpec:
    """One registered controller.

    ``name``: the identifier (CLI, TOML); ``label``: the display name of the tables and figures;
    ``checkpoints``: the control checkpoints it needs (``<dir>/<name>/best.pt``); ``needs_dataset``:
    its model is fitted on the dataset's training split; ``nmpc``: an NMPC (it takes the
    experiments' reference smoothing, fixed forces and pre-history); ``horizons``: its default
    ``(H_p, H_u)``; ``prehistory``: its predictor starts from a pre-history when given one;
    ``uses_rate``: it reads the measured pose rate; ``feedforward``: it reads the reference's rate
    and acceleration; ``cost``: its expected solve time per step relative to the others (ms per step
    for the four experiments batched, as ``make demo`` measures it), to balance workers.
    """

    name: str
    label: str
    builder: Builder
    checkpoints: tuple[str, ...] = ()
    needs_dataset: bool = False
    nmpc: bool = False
    horizons: tuple[int, int] | None = None
    prehistory: bool = False
    uses_rate: bool = False
    feedforward: bool = False
    cost: float = 1.0
    description: str = ""

    def build(self, resources: ControlResources, *, initial_force: torch.Tensor | None = None,
              reference_smoothing: float | Sequence[float] = 0.0, fixed_forces: tuple[int, ...] = (),
              prehistory: tuple[torch.Tensor, torch.Tensor] | None = None) -> Controller:
        """A fresh controller. The keywords are the NMPCs' (:class:`~hcdrnn.control.NMPCController`:
        ``u(−1)``, α per batch row, legs held at ``u(−1)``, ``(poses, forces)`` before t = 0);
        the other controllers ignore them, and so does a spec without ``prehistory`` its pre-history."""
        missing = [c for c in self.checkpoints if c not in resources.models]
        if missing:
            raise ConfigError(f"controller {self.name!r} needs the control checkpoint(s) {missing}")
        if self.needs_dataset and resources.dataset is None:
            raise ConfigError(f"controller {self.name!r} needs the dataset (its model is fitted on it)")
        return self.builder(self, resources, initial_force=initial_force, reference_smoothing=reference_smoothing,
                            fixed_forces=fixed_forces, prehistory=prehistory if self.prehistory else None)


_REGISTRY: dict[str, ControllerSpec] = {}


def register_controller(spec: ControllerSpec) -> ControllerSpec:
    """Add ``spec``; an identifier or label registered twice is a :class:`ConfigError`."""
    if spec.name in _REGISTRY:
        raise ConfigError(f"controller {spec.name!r} is already registered")
    if any(s.label == spec.label for s in _REGISTRY.values()):
        raise ConfigError(f"controller label {spec.label!r} is already registered")
    _REGISTRY[spec.name] = spec
    return spec


def list_controllers(*, nmpc: bool | None = None) -> list[str]:
    """Registered identifiers in the comparison's order (optionally only the NMPCs or the others)."""
    return [n for n, s in _REGISTRY.items() if nmpc is None or s.nmpc == nmpc]


def controller_specs() -> list[ControllerSpec]:
    """Every registered spec, in the comparison's order."""
    return list(_REGISTRY.values())


def get_controller(name: str) -> ControllerSpec:
    """The spec registered as ``name`` (a :class:`ConfigError` listing the valid identifiers otherwise)."""
    if name not in _REGISTRY:
        raise ConfigError(f"unknown controller {name!r}; valid: {list(_REGISTRY)}")
    return _REGISTRY[name]


def check_controllers(names: Iterable[str], where: str = "") -> list[str]:
    """``names`` as a list if every one is registered, else a :class:`ConfigError` (prefixed by
    ``where``) naming the unknown ones and listing the valid identifiers."""
    names = list(names)
    unknown = [n for n in names if n not in _REGISTRY]
    if unknown:
        raise ConfigError(f"{where}unknown controller(s) {unknown}; valid: {list(_REGISTRY)}")
    return names


def _nmpc(predictor: Callable[[ControlResources, int], Any], solver: str = "gauss_newton") -> Builder:
    """Builder of an NMPC on ``predictor(resources, H_p)`` with the set-up's horizons, κ and iterations."""
    def build(spec: ControllerSpec, res: ControlResources, *, initial_force, reference_smoothing, fixed_forces,
              prehistory) -> NMPCController:
        setup = res.setup
        hp, hu = setup.horizons.get(spec.name, spec.horizons)
        model = predictor(res, hp)
        iterations = NMPC_ITERATIONS if solver == "gauss_newton" else None
        problem = NMPCProblem(model, hp=hp, hu=hu, solver=solver, iterations=iterations, fixed_forces=fixed_forces)
        return NMPCController(problem, initial_force=initial_force, reference_smoothing=reference_smoothing,
                              prehistory=prehistory, disturbance_gain=setup.disturbance_gain,
                              disturbance_profile=setup.disturbance_profile)
    return build


def _array(checkpoint: str) -> Callable[[ControlResources, int], ArrayPredictor]:
    return lambda res, hp: ArrayPredictor(res.model(checkpoint), hp=hp, state=res.setup.array_state)


def _feedback(make: Callable[[ControlResources], Controller]) -> Builder:
    return lambda spec, res, **_: make(res)


def _learned(name: str, label: str, model: str, cost: float, description: str, solver: str = "gauss_newton"):
    checkpoint = model + CONTROL_SUFFIX
    register_controller(ControllerSpec(name, label, _nmpc(_array(checkpoint), solver), checkpoints=(checkpoint,),
                                       nmpc=True, horizons=LEARNED_HORIZONS, prehistory=True, cost=cost,
                                       description=description))


# Costs: the mean step ms of the four experiments batched in `make demo` (its closed_loop_metrics.md,
# "solve mean"; two workers on 2 cores, 2026-12-21; the literal array, not shipped, as the HCDRNN's), rounded.
_learned("hcdrnn_nmpc", "HCDRNN-NMPC", "hcdrnn", 1.7, "Gauss–Newton NMPC on the HCDRNN array")
_learned("drnn_nmpc", "DRNN-NMPC", "drnn", 1.7, "Gauss–Newton NMPC on the DRNN array")
_learned("mlp_nmpc", "MLP-NMPC", "mlp", 3.1, "Gauss–Newton NMPC on the MLP array")
_learned("gru_nmpc", "GRU-NMPC", "gru", 4.9, "Gauss–Newton NMPC on the GRU array")
_learned("hcdrnn_paper_nmpc", "HCDRNN-NMPC (literal model)", "hcdrnn_paper", 1.7,
         "Gauss–Newton NMPC on the literal HCDRNN array (absolute target, no skip)")
_learned("hcdrnn_nmpc_paper_solver", "HCDRNN-NMPC (paper solver)", "hcdrnn", 1.5,
         "the paper's gradient step, eq. (19), on the HCDRNN array", solver="paper")
register_controller(ControllerSpec(
    "arx_mpc", "Linear MPC (ARX)", _nmpc(lambda res, hp: LinearPredictor(res.arx.A, res.arx.B, res.arx.c, hp=hp)),
    needs_dataset=True, nmpc=True, horizons=LEARNED_HORIZONS, prehistory=True, cost=1.1,
    description="linear MPC on a least-squares ARX model of the training split"))
register_controller(ControllerSpec(
    "fuzzy_nmpc", "Fuzzy NMPC (TS)",
    _nmpc(lambda res, hp: HistoryModelPredictor(res.fuzzy, hp=hp, n_u=res.fuzzy.config.n_u,
                                                n_y=res.fuzzy.config.n_y)),
    needs_dataset=True, nmpc=True, horizons=LEARNED_HORIZONS, prehistory=True, cost=2.0,
    description="NMPC on a Takagi–Sugeno fuzzy model of the training split"))
register_controller(ControllerSpec(
    "oracle_nmpc", "Oracle NMPC (true plant)",
    _nmpc(lambda res, hp: PlantPredictor(res.plant, res.dt, substeps=ORACLE_SUBSTEPS, hp=hp)),
    nmpc=True, horizons=ORACLE_HORIZONS, uses_rate=True, cost=70.0,
    description="NMPC on the true plant (the best any learned model can do)"))
register_controller(ControllerSpec(
    "pid", "PID", _feedback(lambda res: PIDController(res.plant, dt=res.dt)), uses_rate=True, feedforward=True,
    cost=2.5, description="one PID per leg on the leg-length error, around the static forces"))
register_controller(ControllerSpec(
    "sliding_mode", "Sliding mode", _feedback(lambda res: SlidingModeController(res.plant)), uses_rate=True,
    feedforward=True, cost=1.4, description="task-space sliding mode with a boundary layer"))
register_controller(ControllerSpec(
    "computed_torque", "Computed torque (model-based)", _feedback(lambda res: ComputedTorqueController(res.plant)),
    uses_rate=True, feedforward=True, cost=0.8, description="inverse dynamics of the nominal plant with a PD loop"))
