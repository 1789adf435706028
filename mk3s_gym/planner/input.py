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

#: The most via points (path length over ``via_spacing``) a plan may lay on its lines: about
#: 2 s and 300 MB of planning.  The default 1 mm spacing puts about 500 on the chapter's path.
MAX_VIA_POINTS = 1_000_000

#: The slowest corner velocity, as a fraction of the rated velocity: the package's own settings
#: go down to 2e-3 (RandomPath-v1's codec), and a planner's last resort halves those a few times
#: more.  Slower arcs last so long (1e-300 m/s: 1e297 s) that their sample counts overflow.
MIN_CORNER_VELOCITY_FRACTION = 1.0e-9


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
        values), in ``[MIN_CORNER_VELOCITY_FRACTION * rated_velocity, rated_velocity]``.
        The value of a collinear waypoint is unused.
    accel_limit : tuple of float
        Joint acceleration limits (rad/s^2), shape (3,).
    tolerance : float
        Trajectory error tolerance rho (m).
    ts : float
        Sample time (s), in (0, 1] (a task file's bound, ``config.TASK_MAXIMA``).
    arm : ArmParams
    tolerance_margin : float
        Fraction of rho kept free for the servo's tracking error, in [0, 1); the arcs
        use ``rho_c = rho * (1 - tolerance_margin)``.
    radius_rule : {"errata", "chapter"}
        ``"errata"``: ``r = rho_c/(1 - sin(beta/2))`` (default).
        ``"chapter"``: eq. (8), ``r = 2 rho/(1 - sin(beta/2))``, which leaves the
        tube; for comparison only.
    via_spacing : float
        Distance (m) between the via points of eqs. (10)-(14); at least the path's
        length over :data:`MAX_VIA_POINTS`.

    Every number must be a real, finite number (not a str or bool).  Raises ValueError
    naming the first value out of range.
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
        from ..config import TASK_MAXIMA  # here: config imports this module

        ts_top = TASK_MAXIMA["sample_time"][0]
        if self.ts > ts_top:
            raise ValueError(f"ts = {self.ts!r} s is out of range; give a sample time in (0, {ts_top:g}] s")
        _positive("via_spacing", self.via_spacing, "m")
        pts = wp.tolist()  # a few points: plain floats are ~5x quicker than numpy here
        length = sum(math.dist(a, b) for a, b in zip(pts[:-1], pts[1:]))
        if length > self.via_spacing * MAX_VIA_POINTS:
            raise ValueError(
                f"via_spacing = {self.via_spacing!r} m is too fine: the {length:.6g} m path would need over "
                f"{MAX_VIA_POINTS} via points; give at least {length / MAX_VIA_POINTS:.3g} m (default 1e-3)"
            )
        if not _sized(self.corner_velocity):
            raise ValueError(
                f"corner_velocity = {self.corner_velocity!r} must be a sequence of speeds (m/s), one per "
                "interior waypoint (corner)"
            )
        for k, v in enumerate(self.corner_velocity):
            _real(f"corner_velocity[{k}]", v, "m/s")
        vt = tuple(float(v) for v in self.corner_velocity)
        if len(vt) != wp.shape[0] - 2:
            raise ValueError(
                f"corner_velocity has {len(vt)} values but the path has {wp.shape[0] - 2} "
                "interior waypoints (corners); give one per corner"
            )
        v_low = MIN_CORNER_VELOCITY_FRACTION * self.rated_velocity
        for k, v in enumerate(vt):
            _positive(f"corner_velocity[{k}]", v, "m/s")
            if v < v_low:
                low = f"{round_up(v_low):.6g}"  # a bound that, read back, passes
                raise ValueError(
                    f"corner_velocity[{k}] = {v:.6g} m/s is too slow: give at least {low} m/s "
                    f"({MIN_CORNER_VELOCITY_FRACTION:g} of the planned rated velocity)"
                )
            if v > self.rated_velocity:
                top = f"{round_down(self.rated_velocity):.6g}"  # a bound that, read back, passes
                raise ValueError(
                    f"corner_velocity[{k}] = {v:.6g} m/s exceeds the planned rated velocity {top} "
                    f"m/s (a task's v_r (1 - velocity_margin)); it must lie in (0, {top}]"
                )
        object.__setattr__(self, "corner_velocity", vt)
        if not _sized(self.accel_limit) or len(self.accel_limit) != 3:
            raise ValueError(f"accel_limit must hold 3 values (rad/s^2), got {self.accel_limit!r}")
        for j, a in enumerate(self.accel_limit):
            _positive(f"accel_limit[{j}]", a, "rad/s^2")
        object.__setattr__(self, "accel_limit", tuple(float(a) for a in self.accel_limit))
        _real("tolerance_margin", self.tolerance_margin, "a fraction")
        if not (0.0 <= self.tolerance_margin < 1.0):
            raise ValueError(f"tolerance_margin = {self.tolerance_margin:.6g} must lie in [0, 1)")
        if self.radius_rule not in ("errata", "chapter"):
            raise ValueError(f"radius_rule = {self.radius_rule!r}; valid: 'errata', 'chapter'")


def _sized(v: object) -> bool:
    """True for a sequence of values (tuple, list, 1-D array ...), False for a scalar or a str."""
    if isinstance(v, (tuple, list)):
        return True
    if isinstance(v, np.ndarray):
        return v.ndim == 1
    return hasattr(v, "__len__") and not isinstance(v, (str, bytes))


def _real(name: str, v: object, unit: str) -> None:
    """ValueError unless ``v`` is a real number (int, float or numpy scalar; not bool or str)."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} = {v!r} must be a number ({unit})")


def _positive(name: str, v: float, unit: str) -> None:
    _real(name, v, unit)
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


def round_up(x: float, digits: int = 6) -> float:
    """``x`` > 0 rounded up to ``digits`` significant digits: :func:`round_down`'s mirror, for a lower bound."""
    from decimal import ROUND_CEILING, Decimal

    if not (math.isfinite(x) and x > 0.0) or float(f"{x:.{digits}g}") >= x:
        return x
    d = Decimal(x)
    return float(d.quantize(Decimal(1).scaleb(d.adjusted() - digits + 1), rounding=ROUND_CEILING))
