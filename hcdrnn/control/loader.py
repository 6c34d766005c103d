"""A registered controller for a simulation or control loop of one's own: :func:`load_controller`.

::

    ctrl = load_controller("hcdrnn_nmpc", checkpoints="checkpoints")
    force = ctrl.step(pose, reference_poses)          # pose (6,), reference (H_p + 1, 6) -> force (6,)

It builds what the experiments run (the registry's spec: same predictor, horizons, κ, iterations)
and keeps what the closed-loop harness would otherwise hand the controller: the time, the force
applied over the previous interval, the step count and the batch size.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch

from hcdrnn.control.base import Controller, Measurement, ReferenceWindow, StepInfo
from hcdrnn.control.registry import (
    ControllerSpec,
    ControlResources,
    NMPCSetup,
    get_controller,
    initial_force,
    load_control_models,
    path_prehistory,
)
from hcdrnn.errors import ConfigError
from hcdrnn.plant.params import StewartParams, default_params
from hcdrnn.plant.trajectories import Trajectory

__all__ = ["LoopController", "load_controller"]

D = torch.float64


def _rows(x: Any, name: str, width: int = 6) -> torch.Tensor:
    """``x`` as a float64 tensor (B, width) from (width,) or (B, width)."""
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x).detach().to(D)
    if t.ndim == 1:
        t = t[None]
    if t.ndim != 2 or t.shape[-1] != width:
        raise ConfigError(f"{name} must have shape ({width},) or (B, {width}), got {tuple(t.shape)}")
    return t


class LoopController:
    """A registered controller driven one sample at a time (:func:`load_controller` builds it).

    Attributes: ``spec`` (the :class:`~hcdrnn.control.registry.ControllerSpec`), ``horizon`` (the
    future reference samples it reads: ``step`` wants ``horizon + 1`` reference poses, now first),
    ``dt``, ``plant``, ``controller`` (the wrapped :class:`~hcdrnn.control.base.Controller`),
    ``last_force`` (B, 6, the force of the last step within the plant's bounds: ``u(t−1)`` of the next
    step) and ``info`` (the last step's :class:`~hcdrnn.control.base.StepInfo`).

    ``u(−1)``, the force assumed applied before the first step, is ``initial_force`` if given, else
    the pre-history's last force, else :func:`~hcdrnn.control.registry.initial_force` at the first
    measured pose and rate (the force that holds them).
    """

    def __init__(self, spec: ControllerSpec, resources: ControlResources, *, prehistory: Any = None,
                 initial_force: Any = None) -> None:
        self.spec, self.resources = spec, resources
        self.plant, self.dt = resources.plant, resources.dt
        self.controller: Controller | None = None
        self.reset(prehistory=prehistory, initial_force=initial_force)

    @property
    def horizon(self) -> int:
        return self.controller.horizon

    def reset(self, *, prehistory: Any = ..., initial_force: Any = ...) -> None:
        """Start a new run at ``t = 0``; ``prehistory`` and ``initial_force`` replace the former ones
        when given (None: drop them)."""
        if prehistory is not ... or self.controller is None:
            self._prehistory = self._as_prehistory(None if prehistory is ... else prehistory)
            self.controller = self.spec.build(self.resources, prehistory=self._prehistory)
        if initial_force is not ...:
            self._initial = None if initial_force is None else _rows(initial_force, "initial_force")
        self._k, self._batch = 0, None
        self.last_force: torch.Tensor | None = None
        self.info: StepInfo | None = None

    def _as_prehistory(self, prehistory: Any) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(poses, forces)`` (1 or B, L, 6) from a pair of (L, 6) / (B, L, 6) arrays or a path's past."""
        if prehistory is None:
            return None
        if isinstance(prehistory, Trajectory):
            self._check_dt(prehistory, "prehistory")
            prehistory = path_prehistory(prehistory.pose, prehistory.pose_dot, prehistory.pose_ddot, self.plant)
        if not isinstance(prehistory, (tuple, list)) or len(prehistory) != 2:
            raise ConfigError("prehistory must be (poses, forces) or a Trajectory of the path's past up to t = 0")
        out = []
        for x, name in zip(prehistory, ("poses", "forces")):
            t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x).detach().to(D)
            t = t[None] if t.ndim == 2 else t
            if t.ndim != 3 or t.shape[-1] != 6:
                raise ConfigError(f"prehistory {name} must have shape (L, 6) or (B, L, 6), got {tuple(t.shape)}")
            out.append(t)
        if out[0].shape != out[1].shape:
            raise ConfigError(f"prehistory poses {tuple(out[0].shape)} and forces {tuple(out[1].shape)} "
                              "differ in shape")
        return out[0], out[1]

    def _check_dt(self, path: Trajectory, name: str) -> None:
        if len(path) > 1 and abs(path.dt - self.dt) > 1e-12:
            raise ConfigError(f"{name} is sampled at {path.dt} s but the controller runs at dt = {self.dt} s")

    def _window(self, reference: Any, batch: int) -> ReferenceWindow:
        h = self.horizon
        if isinstance(reference, ReferenceWindow):
            parts = (reference.pose, reference.pose_dot, reference.pose_ddot)
        elif isinstance(reference, Trajectory):
            self._check_dt(reference, "the reference")
            idx = torch.clamp(torch.arange(self._k, self._k + h + 1), max=len(reference) - 1)
            parts = tuple(x[..., idx, :] for x in (reference.pose, reference.pose_dot, reference.pose_ddot))
        else:
            if self.spec.feedforward:
                raise ConfigError(f"controller {self.spec.name!r} reads the reference's rate and acceleration: "
                                  "pass a Trajectory or a ReferenceWindow, not poses alone")
            pose = torch.as_tensor(np.asarray(reference) if not isinstance(reference, torch.Tensor) else reference)
            parts = (pose, torch.zeros_like(pose), torch.zeros_like(pose))
        out = []
        for x in parts:
            x = torch.as_tensor(x).detach().to(D)
            x = x[None] if x.ndim == 2 else x
            if x.ndim != 3 or x.shape[-1] != 6 or x.shape[1] < h + 1 or x.shape[0] not in (1, batch):
                raise ConfigError(f"the reference must hold {h + 1} poses (now and H = {h} ahead): (H + 1, 6) or "
                                  f"({batch}, H + 1, 6), got {tuple(x.shape)}")
            out.append(x[:, : h + 1].expand(batch, -1, -1))
        return ReferenceWindow(*out)

    def step(self, pose: Any, reference: Any, pose_rate: Any = None) -> Any:
        """The force (6,) or (B, 6) to hold over the next ``dt``, as the type of ``pose`` (NumPy or torch).

        ``pose`` is the measured pose (6,) or (B, 6); ``pose_rate`` its rate (needed by the
        controllers with ``spec.uses_rate``: the oracle and the feedback baselines; the learned NMPCs
        do not read it). ``reference`` is one of: the reference poses from now to ``horizon`` samples
        ahead, (H + 1, 6) or (B, H + 1, 6); a :class:`~hcdrnn.plant.trajectories.Trajectory` sampled at
        ``dt`` from ``t = 0``, of which step ``k`` reads rows ``k … k + H`` (its last row repeated past
        its end, as the harness does); or a :class:`~hcdrnn.control.base.ReferenceWindow`. Poses alone
        leave the reference's rate and acceleration at zero, so the controllers with
        ``spec.feedforward`` (the baselines) need one of the other two.
        """
        numpy_out = not isinstance(pose, torch.Tensor)
        single = np.ndim(pose) == 1
        q = _rows(pose, "pose")
        batch = q.shape[0]
        if pose_rate is None:
            if self.spec.uses_rate:
                raise ConfigError(f"controller {self.spec.name!r} reads the measured pose rate: pass pose_rate")
            qd = torch.zeros_like(q)
        else:
            qd = _rows(pose_rate, "pose_rate").expand(batch, 6)
        if self._batch is None:  # the first step of a run: the batch is known now
            self._batch = batch
            self.controller.reset(batch)
            self.last_force = self._start_force(q, qd)
        elif batch != self._batch:
            raise ConfigError(f"this run has {self._batch} row(s), got a pose of {batch}; reset() to start another")
        meas = Measurement(self._k * self.dt, q, qd, self.last_force)
        out = self.controller.step(meas, self._window(reference, batch))
        forces, self.info = out if isinstance(out, tuple) else (out, StepInfo())
        forces = forces.detach().to(D).reshape(batch, 6)
        lo = self.plant.force_min if self.plant.force_min is not None else -float("inf")
        hi = self.plant.force_max if self.plant.force_max is not None else float("inf")
        self.last_force = torch.nan_to_num(forces, nan=max(lo, 0.0)).clamp(lo, hi)  # what the plant gets
        self._k += 1
        result = (forces[0] if single else forces).clone()  # not a view of the controller's own plan
        return result.numpy() if numpy_out else result

    def _start_force(self, pose: torch.Tensor, rate: torch.Tensor) -> torch.Tensor:
        if self._initial is not None:
            u = self._initial
        elif self._prehistory is not None:
            u = self._prehistory[1][:, -1]
        else:
            u = initial_force(self.plant, pose, rate)
        if u.shape[0] not in (1, pose.shape[0]):
            raise ConfigError(f"u(−1) has {u.shape[0]} rows for a batch of {pose.shape[0]}")
        return u.expand(pose.shape[0], 6).clone()


def load_controller(name: str, checkpoints: str | os.PathLike = "checkpoints", *, plant: StewartParams | None = None,
                    data: Any = None, dt: float = 0.01, setup: NMPCSetup | None = None, prehistory: Any = None,
                    initial_force: Any = None) -> LoopController:
    """The registered controller ``name`` (:func:`~hcdrnn.control.registry.list_controllers`), built as
    the experiments build it, ready for a loop of one's own (:class:`LoopController`).

    Parameters
    ----------
    checkpoints
        Folder holding the control checkpoints the spec names (``<checkpoints>/hcdrnn_hp10/best.pt``, …).
    plant
        The nominal plant the controller is built for (default: :func:`~hcdrnn.plant.default_params`).
    data
        The dataset (a path or a loaded :class:`~hcdrnn.data.Dataset`) for the controllers fitted on
        its training split (``spec.needs_dataset``: ``arx_mpc``, ``fuzzy_nmpc``).
    dt
        Sample time (s); the control models were trained at 0.01 s.
    setup
        :class:`~hcdrnn.control.registry.NMPCSetup` overrides of the NMPC formulation (default: the experiments').
    prehistory
        The plant before ``t = 0`` for the NMPCs on learned models (the experiments give them
        ``PREHISTORY_SAMPLES`` samples of the path's own past): ``(poses, forces)``, each (L, 6) or
        (B, L, 6), oldest first, ``forces[-1]`` applied over the last interval before ``t = 0``; or a
        :class:`~hcdrnn.plant.trajectories.Trajectory` sampling the path from ``−L·dt`` to ``0``
        (forces by inverse dynamics, :func:`~hcdrnn.control.registry.path_prehistory`). None: the
        plant at rest before the first step. The other controllers ignore it.
    initial_force
        ``u(−1)`` (6,) or (B, 6), overriding the rule of :class:`LoopController`.
    """
    spec = get_controller(name)
    dataset = None
    if spec.needs_dataset:
        if data is None:
            raise ConfigError(f"controller {name!r} is fitted on the dataset's training split: pass data=PATH")
        if isinstance(data, (str, os.PathLike)):
            from hcdrnn.data.dataset import load_dataset

            data = load_dataset(data)
        dataset = data
    models = load_control_models(checkpoints, spec.checkpoints)
    resources = ControlResources(plant or default_params(), dt, models, dataset, setup or NMPCSetup())
    return LoopController(spec, resources, prehistory=prehistory, initial_force=initial_force)
