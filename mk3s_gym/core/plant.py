"""The plant: the servo the taught data actually runs on, when it is not the nominal one.

The compensator is always designed for the task's nominal gains
(``task.servo.kp``, ``task.servo.kv``).  A :class:`Plant` says how the servo
that executes the taught data differs from them: each joint's Kp and Kv
scaled by its own factor, and a transport delay of whole samples on the
taught data.  :data:`NOMINAL_PLANT` (every factor 1, no delay) is the
nominal servo: a transition on it is the plain one, bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from ..servo import ServoParams


@dataclass(frozen=True)
class Plant:
    """How the executing servo differs from the nominal one (dimensionless factors, samples).

    Attributes
    ----------
    kp_scale : tuple of float
        Per joint, the plant's Kp over the nominal Kp (> 0).
    kv_scale : tuple of float
        Per joint, the plant's Kv over the nominal Kv (> 0).
    delay_samples : int
        Transport delay of the taught data (whole sample periods, >= 0): the servo
        receives ``u[k - d]`` at sample k, and ``u[0]`` (at rest at the start) before.
    """

    kp_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    kv_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    delay_samples: int = 0

    def __post_init__(self) -> None:
        for name in ("kp_scale", "kv_scale"):
            vals = getattr(self, name)
            if len(vals) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in vals):
                raise ValueError(f"{name} = {vals!r} must be 3 positive finite factors, one per joint")
        d = self.delay_samples
        if isinstance(d, bool) or not isinstance(d, int) or d < 0:
            raise ValueError(f"delay_samples = {d!r} must be a non-negative integer")

    @property
    def nominal(self) -> bool:
        """Every factor exactly 1 and no delay."""
        return self == NOMINAL_PLANT

    def servo(self, nominal: ServoParams) -> ServoParams:
        """The plant's servo: ``nominal`` with each joint's Kp and Kv scaled (limits and ts unchanged)."""
        kp = tuple(float(k * s) for k, s in zip(nominal.kp, self.kp_scale))
        kv = tuple(float(k * s) for k, s in zip(nominal.kv, self.kv_scale))
        return dataclasses.replace(nominal, kp=kp, kv=kv)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, object]:
        return {"kp_scale": list(self.kp_scale), "kv_scale": list(self.kv_scale), "delay_samples": self.delay_samples}


#: The nominal servo: the compensator's own design gains, no delay.
NOMINAL_PLANT = Plant()
