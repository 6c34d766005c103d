"""Training rules: the dead-zone optimizer (eqs. 6–11) and the chaos annealer (eq. 3)."""

from hcdrnn.optim.annealer import ChaosAnnealer
from hcdrnn.optim.array import compiled_epoch, dead_zone_array_epoch, dead_zone_array_step
from hcdrnn.optim.dead_zone import (
    DeadZone,
    DeadZoneDeltas,
    DeadZoneTrace,
    DeadZoneWeights,
    dead_zone_params,
    dead_zone_update,
)

__all__ = [
    "ChaosAnnealer",
    "DeadZone",
    "DeadZoneDeltas",
    "DeadZoneTrace",
    "DeadZoneWeights",
    "compiled_epoch",
    "dead_zone_array_epoch",
    "dead_zone_array_step",
    "dead_zone_params",
    "dead_zone_update",
]
