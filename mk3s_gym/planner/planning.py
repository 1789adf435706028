"""Planning: the path's speed-independent geometry once, then a realizable trajectory per setting."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .geometry import CornerGeometry, check_polyline, polyline_corners
from .input import PlannerInput
from .lines import LinePrep, line_pieces, line_prep
from .trajectory import CartesianPiece, Piece, RealizableTrajectory

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PathGeometry:
    """What the planner derives from the path alone, independent of the speeds.

    Built by :func:`path_geometry`; pass it to :func:`plan` to plan many corner
    velocities on one path (the envs do, once per task).

    Attributes
    ----------
    key : tuple
        The inputs it was built from (waypoints, tolerance, margin, radius rule,
        via spacing, arm, v_r, limits); :func:`plan` checks it.
    seglen : ndarray, shape (n-1,)
        Segment lengths (m).
    q_wp : ndarray, shape (n, 3)
        Joint angles at the waypoints (rad).
    corners : tuple of CornerGeometry
        The real corners.
    lines : tuple of LinePrep
        Per line between corners, the speed-independent part of the via pass.
    """

    key: tuple[object, ...]
    seglen: FloatArray
    q_wp: FloatArray
    corners: tuple[CornerGeometry, ...]
    lines: tuple[LinePrep, ...]


def geometry_key(inp: PlannerInput) -> tuple[object, ...]:
    return (inp.waypoints.tobytes(), inp.waypoints.shape, inp.tolerance, inp.tolerance_margin, inp.radius_rule,
            inp.via_spacing, inp.arm, inp.rated_velocity, tuple(inp.accel_limit))  # fmt: skip


def path_geometry(inp: PlannerInput) -> PathGeometry:
    """The speed-independent part of :func:`plan` (same errors as :func:`plan` for the path)."""
    wp = inp.waypoints
    seglen, q_wp = check_polyline(wp, inp.arm)
    corners = tuple(g for g in polyline_corners(wp, inp.tolerance, inp.tolerance_margin, inp.radius_rule) if g)
    ends = [wp[0]] + [p for g in corners for p in (g.start, g.end)] + [wp[-1]]
    lines = tuple(line_prep(ends[2 * k], ends[2 * k + 1], inp) for k in range(len(corners) + 1))
    return PathGeometry(geometry_key(inp), seglen, q_wp, corners, lines)


def plan(inp: PlannerInput, geometry: PathGeometry | None = None) -> RealizableTrajectory:
    """Plan the realizable trajectory through ``inp.waypoints``.

    Parameters
    ----------
    inp : PlannerInput
    geometry : PathGeometry, optional
        :func:`path_geometry` of the same input (only the corner velocities
        may differ); saves recomputing it.

    Raises
    ------
    ValueError
        With the reason: repeated waypoints, a reversal corner, an unreachable
        point, or corner speeds a line is too short to connect.  Lines the joints
        cannot hold at v_r and arcs that do not fit their legs are not errors
        (module docstring).
    """
    if geometry is None:
        geometry = path_geometry(inp)
    elif geometry.key != geometry_key(inp):
        raise ValueError("plan(): the PathGeometry was built for a different path or limits")
    wp = inp.waypoints
    speeds: list[float] = []
    for g in geometry.corners:
        # Arc speed after eq. (9)'s rounding to a whole number of samples.
        nsamp = max(1, int(math.ceil(g.length / (inp.corner_velocity[g.index - 1] * inp.ts) - 1e-9)))
        speeds.append(g.length / (nsamp * inp.ts))
    # Lines between: start / arc exits and arc entries / end.
    pieces: list[Piece] = []
    t = 0.0
    p_from, v_from = wp[0], 0.0
    seg = 0
    for k, (g, v) in enumerate(zip(geometry.corners, speeds)):
        pieces += line_pieces(p_from, g.start, v_from, v, inp, t, seg, geometry.lines[k])
        t = pieces[-1].t0 + pieces[-1].duration
        pieces.append(CartesianPiece(f"corner-{g.index}", t, g.length / v, v, "arc", g.start, g.e2, g))
        t += pieces[-1].duration
        p_from, v_from, seg = g.end, v, g.index
    pieces += line_pieces(p_from, wp[-1], v_from, 0.0, inp, t, seg, geometry.lines[-1])
    return RealizableTrajectory(tuple(pieces), geometry.corners, inp.ts, inp.arm, geometry.q_wp[-1], wp[-1].copy())
