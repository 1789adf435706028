"""The realizable-trajectory planner (chapter §3, with docs/deviations.md §3-§4).

A polyline of waypoints goes in (:class:`PlannerInput`); a
:class:`RealizableTrajectory` comes out, with ``.duration`` (s) and
``sample(t)`` returning joint positions, velocities and accelerations.

* Corners are circular arcs tangent to both legs with radius
  ``rho_c / (1 - sin(beta/2))`` (deviations §3: the chapter's eq. (8) radius
  ``2 rho / (1 - sin(beta/2))`` puts the arc 2 rho from the legs, breaking the
  tolerance by a factor of two; it is kept as ``radius_rule="chapter"`` for
  comparison only).  ``rho_c = rho * (1 - tolerance_margin)`` leaves part of
  the tube to the servo's own tracking error.  Arcs are run at constant speed
  with the sample-count rounding of eq. (9).
* Straight lines have a forward piece (eqs. 10-14 from the line's start), a
  middle piece at the rated velocity in Cartesian space (eq. 15 with the
  missing ``t`` restored, deviations §4) and a reverse piece (eqs. 10-14 run
  backwards from the line's end).  The via-point interval time is the
  smallest time at which *every* joint stays within its limit, not eq. (11)'s
  max of per-joint accelerating times (deviations §4: eq. 12 can otherwise put a
  decelerating joint above its limit).  Short lines take the lower of the
  forward and reverse profiles.
* A line the joints cannot hold at v_r (or whose chapter pieces fail to meet)
  runs a time-optimal speed profile capped at v_r instead
  (:class:`ProfiledLinePiece`, :mod:`~mk3s_gym.planner.kernels`; deviations §7).
* Arcs that would need more of a segment than it has are shrunk to fit
  (:func:`polyline_corners`; deviations §8).  Only repeated waypoints and
  reversals are errors.
"""

from __future__ import annotations

from .geometry import (
    ARC_FIT_SHARE,
    COLLINEAR_TURN_RAD,
    MIN_INTERIOR_ANGLE_RAD,
    MIN_SEGMENT_M,
    CornerGeometry,
    RadiusRule,
    arcs_fit_at_full_tolerance,
    check_polyline,
    corner_geometry,
    interior_angle,
    path_points,
    polyline_corners,
    raise_unreachable,
)
from .input import PlannerInput
from .lines import (
    CornerSpeedLimit,
    LinePrep,
    arc_accel_coefficients,
    corner_speed_limit,
    line_pieces,
    line_prep,
    line_reach_speed,
)
from .planning import PathGeometry, held_path_geometry, path_geometry, plan, reference_path_geometry
from .trajectory import (
    CartesianPiece,
    Piece,
    ProfiledLinePiece,
    RealizableTrajectory,
    TrajectorySample,
    ViaPiece,
    joint_motion,
)

__all__ = [
    "ARC_FIT_SHARE",
    "COLLINEAR_TURN_RAD",
    "MIN_INTERIOR_ANGLE_RAD",
    "MIN_SEGMENT_M",
    "CartesianPiece",
    "CornerGeometry",
    "CornerSpeedLimit",
    "LinePrep",
    "PathGeometry",
    "Piece",
    "PlannerInput",
    "ProfiledLinePiece",
    "RadiusRule",
    "RealizableTrajectory",
    "TrajectorySample",
    "ViaPiece",
    "arc_accel_coefficients",
    "arcs_fit_at_full_tolerance",
    "check_polyline",
    "corner_geometry",
    "corner_speed_limit",
    "held_path_geometry",
    "interior_angle",
    "joint_motion",
    "line_pieces",
    "line_prep",
    "line_reach_speed",
    "path_geometry",
    "path_points",
    "plan",
    "polyline_corners",
    "raise_unreachable",
    "reference_path_geometry",
]
