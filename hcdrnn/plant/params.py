"""Physical parameters of a 6-UPS Stewart platform, with a JSON schema that outside tools read.

The JSON keys are fixed (datasets store them as the root attribute ``plant``):

``base_joints`` (6×3, m), ``platform_joints`` (6×3, m), ``platform_mass`` (kg), ``platform_com``
(3, platform frame), ``platform_inertia`` (3×3 about the COM, platform frame), ``leg_lower_mass``,
``leg_upper_mass``, ``leg_lower_com`` (base joint → cylinder COM, along the leg), ``leg_upper_com``
(platform joint → piston COM, back along the leg), ``leg_lower_inertia``, ``leg_upper_inertia``
([I_transverse, I_transverse, I_axial] about each part's COM), ``gravity`` (3, m/s²) and the optional
limits ``leg_length_min``, ``leg_length_max``, ``force_min``, ``force_max`` (``null`` when absent).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple

import torch

from hcdrnn.errors import ConfigError

_VECTOR_SHAPES: dict[str, tuple[int, ...]] = {
    "base_joints": (6, 3),
    "platform_joints": (6, 3),
    "platform_com": (3,),
    "platform_inertia": (3, 3),
    "leg_lower_inertia": (3,),
    "leg_upper_inertia": (3,),
    "gravity": (3,),
}
_SCALARS = ("platform_mass", "leg_lower_mass", "leg_upper_mass", "leg_lower_com", "leg_upper_com")
_OPTIONAL = ("leg_length_min", "leg_length_max", "force_min", "force_max")
JSON_KEYS = tuple(_VECTOR_SHAPES) + _SCALARS + _OPTIONAL


class PlantTensors(NamedTuple):
    """The parameters as tensors of one dtype and device, shaped for broadcasting in the dynamics.

    From a :class:`StewartParams`, ``m`` is a Python float and ``inertia`` (3, 3); from a
    :class:`PlantBatch` of ``B`` plants, ``m`` is a (1, B) tensor (batch last, like the dynamics'
    components) and ``inertia`` (B, 3, 3).
    """

    a: torch.Tensor  # (6, 3) base joints, base frame
    b: torch.Tensor  # (6, 3) platform joints, platform frame
    m: float | torch.Tensor  # platform mass (scalars stay Python floats: multiplying by a 0-d tensor is slower)
    c: torch.Tensor  # (3,) platform COM, platform frame
    inertia: torch.Tensor  # (3, 3) platform inertia about COM, platform frame; (B, 3, 3) for a PlantBatch
    m1: float  # cylinder mass
    m2: float  # piston mass
    e1: float  # base joint -> cylinder COM
    e2: float  # platform joint -> piston COM
    it: float  # transverse inertia of both leg parts together, about their own COMs
    ia: float  # axial inertia of both leg parts together
    g: torch.Tensor  # (3,) gravity
    # the same values laid out for the dynamics' stacked (3, N, B) vector fields:
    joints: torch.Tensor | None = None  # (3, 7, 1): columns b_1 … b_6 and c, indexed [j, point, _]
    a_cols: torch.Tensor | None = None  # (3, 6, 1) base joints, component first
    g_col: torch.Tensor | None = None  # (3, 1, 1) gravity
    inertia_cols: torch.Tensor | None = None  # (3, 3, 1, 1) platform inertia [i, j]; (3, 3, 1, B) for a PlantBatch


def _shape_of(value: Any) -> tuple[int, ...]:
    if isinstance(value, (list, tuple)):
        inner = {_shape_of(v) for v in value}
        if len(inner) != 1:
            return (-1,)
        return (len(value), *inner.pop()) if value else (0,)
    return ()


@dataclass(frozen=True)
class StewartParams:
    """Geometry, masses and limits of a Stewart platform (SI units throughout).

    Leg ``i`` runs from base universal joint ``a_i`` to platform spherical joint ``b_i``. Each leg is
    Tsai's two-part prismatic leg: a cylinder pivoting on the base joint and a piston attached to the
    platform joint. The legs do not spin about their own axes (Tsai's assumption), so the axial leg
    inertia is recorded but does not enter the dynamics.
    """

    base_joints: tuple[tuple[float, float, float], ...]
    platform_joints: tuple[tuple[float, float, float], ...]
    platform_mass: float
    platform_com: tuple[float, float, float]
    platform_inertia: tuple[tuple[float, float, float], ...]
    leg_lower_mass: float
    leg_upper_mass: float
    leg_lower_com: float
    leg_upper_com: float
    leg_lower_inertia: tuple[float, float, float]
    leg_upper_inertia: tuple[float, float, float]
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    leg_length_min: float | None = None
    leg_length_max: float | None = None
    force_min: float | None = None
    force_max: float | None = None
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for key, shape in _VECTOR_SHAPES.items():
            value = getattr(self, key)
            if _shape_of(value) != shape:
                raise ConfigError(f"plant parameter {key!r} must have shape {shape}, got {_shape_of(value)}")
            object.__setattr__(self, key, _to_tuple(value))
        for key in _SCALARS + _OPTIONAL:
            value = getattr(self, key)
            if value is None and key in _OPTIONAL:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"plant parameter {key!r} must be a finite number, got {value!r}")
            object.__setattr__(self, key, float(value))
        flat = [x for key in _VECTOR_SHAPES for x in _flatten(getattr(self, key))]
        if not all(math.isfinite(x) for x in flat):
            raise ConfigError("plant parameters must be finite")
        if self.platform_mass <= 0:
            raise ConfigError(f"platform_mass must be positive, got {self.platform_mass}")
        for key in ("leg_lower_mass", "leg_upper_mass", "leg_lower_com", "leg_upper_com"):
            if getattr(self, key) < 0:
                raise ConfigError(f"{key} must be non-negative, got {getattr(self, key)}")
        if any(x < 0 for x in self.leg_lower_inertia + self.leg_upper_inertia):
            raise ConfigError("leg inertias must be non-negative")
        inertia = torch.tensor(self.platform_inertia, dtype=torch.float64)
        if not torch.allclose(inertia, inertia.T) or torch.linalg.eigvalsh(inertia).min() <= 0:
            raise ConfigError("platform_inertia must be symmetric positive definite")
        _check_pair(self.leg_length_min, self.leg_length_max, "leg_length")
        _check_pair(self.force_min, self.force_max, "force")
        if self.leg_length_min is not None and self.leg_length_min <= 0:
            raise ConfigError(f"leg_length_min must be positive, got {self.leg_length_min}")

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready dict with exactly the schema's keys."""
        d = asdict(self)
        d.pop("_cache")
        return {k: _to_list(d[k]) for k in JSON_KEYS}

    def to_json(self, path: str | os.PathLike | None = None, *, indent: int | None = 2) -> str:
        """Serialise to a JSON string; if ``path`` is given, also write it there atomically."""
        text = json.dumps(self.to_dict(), indent=indent)
        if path is not None:
            from hcdrnn.fileio import write_text

            write_text(path, text + "\n")
        return text

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "StewartParams":
        """Build from a schema dict; unknown or missing required keys are a :class:`ConfigError`."""
        if not isinstance(d, dict):
            raise ConfigError(f"plant parameters must be a JSON object, got {type(d).__name__}")
        unknown = sorted(set(d) - set(JSON_KEYS))
        if unknown:
            raise ConfigError(f"unknown plant parameter(s) {unknown}; valid keys are {list(JSON_KEYS)}")
        missing = [k for k in _VECTOR_SHAPES.keys() | set(_SCALARS) if k not in d and k != "gravity"]
        if missing:
            raise ConfigError(f"missing plant parameter(s) {sorted(missing)}")
        return cls(**d)

    @classmethod
    def from_json(cls, source: str | os.PathLike) -> "StewartParams":
        """Load from a JSON file path, or from a JSON string if ``source`` starts with ``{``."""
        text = str(source)
        if not text.lstrip().startswith("{"):
            try:
                with open(source, encoding="utf-8") as fh:
                    text = fh.read()
            except OSError as exc:
                raise ConfigError(f"cannot read plant file {os.fspath(source)!r}: {exc.strerror}") from exc
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"plant JSON is invalid: {exc}") from exc
        return cls.from_dict(d)

    # ------------------------------------------------------------------ tensors
    def tensors(self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> PlantTensors:
        """The parameters as tensors (cached per dtype and device)."""
        key = (dtype, str(device))
        if key not in self._cache:
            with torch.inference_mode(False):  # normal tensors: the cache serves autograd callers too
                t = lambda v: torch.as_tensor(v, dtype=dtype, device=device)  # noqa: E731
                self._cache[key] = PlantTensors(
                    a=t(self.base_joints),
                    b=t(self.platform_joints),
                    m=self.platform_mass,
                    c=t(self.platform_com),
                    inertia=t(self.platform_inertia),
                    m1=self.leg_lower_mass,
                    m2=self.leg_upper_mass,
                    e1=self.leg_lower_com,
                    e2=self.leg_upper_com,
                    it=self.leg_lower_inertia[0] + self.leg_upper_inertia[0],
                    ia=self.leg_lower_inertia[2] + self.leg_upper_inertia[2],
                    g=t(self.gravity),
                )
                pt = self._cache[key]
                self._cache[key] = pt._replace(joints=torch.cat((pt.b, pt.c[None])).T[:, :, None],
                                               a_cols=pt.a.T[:, :, None].contiguous(), g_col=pt.g[:, None, None],
                                               inertia_cols=pt.inertia[:, :, None, None])
        return self._cache[key]

    def arrays(self, dtype: torch.dtype = torch.float64) -> PlantTensors:
        """:meth:`tensors` on the CPU as NumPy arrays (cached; for the dynamics' NumPy path)."""
        return _arrays_of(self, dtype)

    def replace(self, **changes: Any) -> "StewartParams":
        """A copy with some fields changed (for example a ±20% platform-mass mismatch)."""
        d = self.to_dict()
        d.update(changes)
        return StewartParams.from_dict(d)


class PlantBatch:
    """``B`` plants that share ``nominal``'s geometry, legs and limits but have their own platform mass
    and inertia: one batched simulation of many parameter draws (Monte-Carlo studies of mismatch).

    Pass it wherever the dynamics take a :class:`StewartParams` (``forward_dynamics``, ``rk4_step``,
    ``inverse_dynamics``, ``energy``, the closed-loop harness); row ``b`` of the poses, which must be
    flat ``(B, 6)``, then moves under plant ``b`` (:meth:`row`). Kinematics and limits are ``nominal``'s.

    Parameters
    ----------
    nominal
        The shared parameters (its own platform mass and inertia are not used).
    platform_mass
        (B,) kg, positive and finite.
    platform_inertia
        (B, 3, 3) about the COM, platform frame, symmetric positive definite; default: ``nominal``'s
        for every row.
    """

    def __init__(self, nominal: StewartParams, platform_mass: Sequence[float] | torch.Tensor,
                 platform_inertia: Sequence | torch.Tensor | None = None) -> None:
        if not isinstance(nominal, StewartParams):
            raise ConfigError(f"PlantBatch needs StewartParams as nominal, got {type(nominal).__name__}")
        mass = torch.as_tensor(platform_mass, dtype=torch.float64).detach().clone()
        if mass.ndim != 1 or mass.numel() < 1:
            raise ConfigError(f"platform_mass must have shape (B,), got {tuple(mass.shape)}")
        if not bool(torch.isfinite(mass).all()) or bool((mass <= 0).any()):
            raise ConfigError("platform_mass must be positive and finite in every row")
        if platform_inertia is None:
            inertia = torch.tensor(nominal.platform_inertia, dtype=torch.float64).expand(len(mass), 3, 3).clone()
        else:
            inertia = torch.as_tensor(platform_inertia, dtype=torch.float64).detach().clone()
        if inertia.shape != (len(mass), 3, 3):
            raise ConfigError(f"platform_inertia must have shape ({len(mass)}, 3, 3), got {tuple(inertia.shape)}")
        if not bool(torch.isfinite(inertia).all()) or not torch.allclose(inertia, inertia.transpose(1, 2)) \
                or bool((torch.linalg.eigvalsh(inertia).min(-1).values <= 0).any()):
            raise ConfigError("platform_inertia must be finite, symmetric and positive definite in every row")
        self.nominal = nominal
        self.platform_mass = mass
        self.platform_inertia = inertia
        self._cache: dict = {}

    @classmethod
    def from_params(cls, plants: Sequence[StewartParams]) -> "PlantBatch":
        """Stack plants that differ at most in ``platform_mass`` and ``platform_inertia``."""
        plants = list(plants)
        if not plants:
            raise ConfigError("PlantBatch.from_params needs at least one plant")
        shared = {k: v for k, v in plants[0].to_dict().items() if k not in ("platform_mass", "platform_inertia")}
        for i, p in enumerate(plants[1:], 1):
            other = {k: v for k, v in p.to_dict().items() if k not in ("platform_mass", "platform_inertia")}
            if other != shared:
                diff = sorted(k for k in shared if shared[k] != other[k])
                raise ConfigError(f"plant {i} differs from plant 0 in {diff}; a PlantBatch varies only "
                                  "platform_mass and platform_inertia")
        return cls(plants[0], [p.platform_mass for p in plants], [p.platform_inertia for p in plants])

    def __len__(self) -> int:
        return len(self.platform_mass)

    def __repr__(self) -> str:
        m = self.platform_mass
        return f"PlantBatch(B={len(self)}, platform_mass in [{float(m.min()):.4g}, {float(m.max()):.4g}] kg)"

    # shared limits, read by the checks and the harness
    leg_length_min = property(lambda self: self.nominal.leg_length_min)
    leg_length_max = property(lambda self: self.nominal.leg_length_max)
    force_min = property(lambda self: self.nominal.force_min)
    force_max = property(lambda self: self.nominal.force_max)

    def row(self, i: int) -> StewartParams:
        """Plant ``i`` as a :class:`StewartParams`."""
        return self.nominal.replace(platform_mass=float(self.platform_mass[i]),
                                    platform_inertia=self.platform_inertia[i].tolist())

    def select(self, index: torch.Tensor | Sequence[int]) -> "PlantBatch":
        """The rows ``index`` (a long index or a bool mask) as a new batch."""
        index = torch.as_tensor(index)
        out = PlantBatch.__new__(PlantBatch)
        out.nominal, out._cache = self.nominal, {}
        out.platform_mass, out.platform_inertia = self.platform_mass[index], self.platform_inertia[index]
        if out.platform_mass.ndim != 1 or len(out.platform_mass) == 0:
            raise ConfigError("PlantBatch.select needs a 1-d index selecting at least one row")
        return out

    def tensors(self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> PlantTensors:
        """The nominal tensors with ``m`` (1, B) and ``inertia`` (B, 3, 3) per row (cached)."""
        key = (dtype, str(device))
        if key not in self._cache:
            with torch.inference_mode(False):  # normal tensors, as in StewartParams.tensors
                base = self.nominal.tensors(dtype, device)
                self._cache[key] = base._replace(
                    m=self.platform_mass.to(dtype=dtype, device=device).reshape(1, -1),
                    inertia=self.platform_inertia.to(dtype=dtype, device=device),
                    inertia_cols=self.platform_inertia.to(dtype=dtype, device=device).permute(1, 2, 0)[:, :, None],
                )
        return self._cache[key]

    def arrays(self, dtype: torch.dtype = torch.float64) -> PlantTensors:
        """:meth:`tensors` on the CPU as NumPy arrays (cached; for the dynamics' NumPy path)."""
        return _arrays_of(self, dtype)


def _arrays_of(params: "StewartParams | PlantBatch", dtype: torch.dtype) -> PlantTensors:
    """``params.tensors(dtype)`` with every tensor as a NumPy view of it, cached in ``params._cache``."""
    key = (dtype, "numpy")
    if key not in params._cache:
        pt = params.tensors(dtype)
        params._cache[key] = pt._replace(**{k: v.numpy() for k, v in pt._asdict().items() if isinstance(v, torch.Tensor)})
    return params._cache[key]


def _check_pair(lo: float | None, hi: float | None, name: str) -> None:
    if lo is not None and hi is not None and lo >= hi:
        raise ConfigError(f"{name}_min ({lo}) must be below {name}_max ({hi})")


def _to_tuple(v: Any) -> Any:
    return tuple(_to_tuple(x) for x in v) if isinstance(v, (list, tuple)) else float(v)


def _to_list(v: Any) -> Any:
    return [_to_list(x) for x in v] if isinstance(v, (list, tuple)) else v


def _flatten(v: Any):
    if isinstance(v, (list, tuple)):
        for x in v:
            yield from _flatten(x)
    else:
        yield v


def hexagon_joints(radius: float, half_angle_deg: float, offset_deg: float, z: float = 0.0) -> list[list[float]]:
    """Six joints on a circle, in three pairs centred at ``offset + 120°·k``, ``±half_angle`` apart."""
    joints = []
    for k in range(3):
        centre = offset_deg + 120.0 * k
        for sign in (-1.0, 1.0):
            ang = math.radians(centre + sign * half_angle_deg)
            joints.append([radius * math.cos(ang), radius * math.sin(ang), z])
    return joints


def default_params() -> StewartParams:
    """The documented default plant (``docs/plant.md`` gives the design study behind these numbers).

    The paper's paths need sideways accelerations up to 0.35 g with push-only legs (0 ≤ F ≤ 16 N),
    so the legs are steep (a 3.0 m base under a 0.4 m platform at the paths' 1.0 m height) and the
    platform's COM sits 0.4 m above its joint plane (a payload mast). With a 1 kg platform, the
    inverse-dynamics forces along paths (27)–(29) stay within about [2.3, 11] N.
    """
    base = hexagon_joints(3.0, 10.0, 0.0)
    # Platform pairs sit between base pairs; leg i joins base joint i to the nearest platform joint.
    plat = hexagon_joints(0.4, 10.0, 60.0)
    plat = [plat[5], *plat[:5]]
    return StewartParams(
        base_joints=base,
        platform_joints=plat,
        platform_mass=1.0,
        platform_com=(0.0, 0.0, 0.4),
        platform_inertia=((0.05, 0.0, 0.0), (0.0, 0.05, 0.0), (0.0, 0.0, 0.08)),
        leg_lower_mass=0.1,  # a 1.4 m cylinder: I_t ≈ m L²/12
        leg_upper_mass=0.05,
        leg_lower_com=0.7,
        leg_upper_com=0.7,
        leg_lower_inertia=(0.016, 0.016, 1e-4),
        leg_upper_inertia=(0.008, 0.008, 5e-5),
        gravity=(0.0, 0.0, -9.81),
        leg_length_min=2.0,
        leg_length_max=3.6,
        force_min=0.0,
        force_max=16.0,
    )
