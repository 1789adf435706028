"""The planner's input object."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..arm import ArmParams
from ..defaults import packaged
from .geometry import RadiusRule

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PlannerInput:
    """Everything the planner needs.

    Attributes
    ----------
    waypoints : ndarray, shape (n, 3)
        Objective polyline (m), n >= 2.
    rated_velocity : float
        Rated Cartesian velocity v_r on straight lines (m/s).
    corner_velocity : tuple of float
        Tangential velocity v_t (m/s) for each interior waypoint (n - 2
        values).  The value of a collinear waypoint is unused.
    accel_limit : tuple of float
        Joint acceleration limits (rad/s^2), shape (3,).
    tolerance : float
        Trajectory error tolerance rho (m).
    ts : float
        Sample time (s).
    arm : ArmParams
    tolerance_margin : float
        Fraction of rho kept free for the servo's tracking error; the arcs
        use ``rho_c = rho * (1 - tolerance_margin)``.
    radius_rule : {"errata", "chapter"}
        ``"errata"``: ``r = rho_c/(1 - sin(beta/2))`` (default).
        ``"chapter"``: eq. (8), ``r = 2 rho/(1 - sin(beta/2))``, which leaves the
        tube; for comparison only.
    via_spacing : float
        Distance (m) between the via points of eqs. (10)-(14).
    """

    waypoints: FloatArray
    rated_velocity: float
    corner_velocity: tuple[float, ...]
    accel_limit: tuple[float, float, float]
    tolerance: float
    ts: float = field(default_factory=lambda: packaged().sample_time)
    arm: ArmParams = field(default_factory=ArmParams)
    tolerance_margin: float = field(default_factory=lambda: packaged().tolerance_margin)
    radius_rule: RadiusRule = "errata"
    via_spacing: float = 1.0e-3

    def __post_init__(self) -> None:
        wp = np.asarray(self.waypoints, dtype=float)
        if wp.ndim != 2 or wp.shape[1] != 3 or wp.shape[0] < 2:
            raise ValueError(f"waypoints must have shape (n, 3) with n >= 2 (m), got {wp.shape}")
        if not np.all(np.isfinite(wp)):
            raise ValueError("waypoints contain NaN or infinite values")
        object.__setattr__(self, "waypoints", wp)
        _positive("rated_velocity", self.rated_velocity, "m/s")
        _positive("tolerance", self.tolerance, "m")
        _positive("ts", self.ts, "s")
        _positive("via_spacing", self.via_spacing, "m")
        vt = tuple(float(v) for v in self.corner_velocity)
        if len(vt) != wp.shape[0] - 2:
            raise ValueError(
                f"corner_velocity has {len(vt)} values but the path has {wp.shape[0] - 2} "
                "interior waypoints (corners); give one per corner"
            )
        for k, v in enumerate(vt):
            _positive(f"corner_velocity[{k}]", v, "m/s")
            if v > self.rated_velocity:
                top = f"{round_down(self.rated_velocity):.6g}"  # a bound that, read back, passes
                raise ValueError(
                    f"corner_velocity[{k}] = {v:.6g} m/s exceeds the planned rated velocity {top} "
                    f"m/s (a task's v_r (1 - velocity_margin)); it must lie in (0, {top}]"
                )
        object.__setattr__(self, "corner_velocity", vt)
        if len(self.accel_limit) != 3:
            raise ValueError(f"accel_limit must hold 3 values (rad/s^2), got {self.accel_limit!r}")
        for j, a in enumerate(self.accel_limit):
            _positive(f"accel_limit[{j}]", a, "rad/s^2")
        object.__setattr__(self, "accel_limit", tuple(float(a) for a in self.accel_limit))
        if not (0.0 <= self.tolerance_margin < 1.0):
            raise ValueError(f"tolerance_margin = {self.tolerance_margin:.6g} must lie in [0, 1)")
        if self.radius_rule not in ("errata", "chapter"):
            raise ValueError(f"radius_rule = {self.radius_rule!r}; valid: 'errata', 'chapter'")


def _positive(name: str, v: float, unit: str) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} = {v!r} must be a number ({unit})")
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} = {float(v):.6g} {unit} must be a positive finite number")


def round_down(x: float, digits: int = 6) -> float:
    """``x`` > 0 rounded down to ``digits`` significant digits: printed with ``%.6g``, a bound that
    holds (``0.149822948737`` is said as ``0.149822``, not as ``0.149823``, which exceeds it)."""
    from decimal import ROUND_FLOOR, Decimal

    if not (math.isfinite(x) and x > 0.0) or float(f"{x:.{digits}g}") <= x:
        return x
    d = Decimal(x)  # exact: float arithmetic would floor 1.0 to 0.99999
    return float(d.quantize(Decimal(1).scaleb(d.adjusted() - digits + 1), rounding=ROUND_FLOOR))
