"""Planning: the path's speed-independent geometry once, then a realizable trajectory per setting."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import kernels
from .geometry import (
    ARC_FIT_SHARE,
    COLLINEAR_TURN_RAD,
    MIN_INTERIOR_ANGLE_RAD,
    MIN_SEGMENT_M,
    CornerGeometry,
    check_polyline,
    clearance,
    polyline_corners,
)
from .input import PlannerInput
from .lines import LinePrep, line_pieces, line_prep, with_profile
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
    """The speed-independent part of :func:`plan` (same errors as :func:`plan` for the path).

    Compiled (:func:`~mk3s_gym.planner.kernels.path_geometry_kernel`); the same numbers as
    :func:`reference_path_geometry`, bit for bit.  The last geometry built is kept: a random
    task's acceptance (:func:`held_path_geometry`) builds the geometry its task then asks for.
    """
    key = geometry_key(inp)
    last = _LAST_GEOMETRY[0]
    if last is not None and last[0] == key:
        return last[1]
    geometry = _compiled_geometry(inp, key, stop_unheld=False, need_fit=False)
    assert geometry is not None
    return geometry


def held_path_geometry(inp: PlannerInput, full_arcs: bool = False) -> PathGeometry | None:
    """:func:`path_geometry` when the joints hold v_r on every line (``LinePrep.holds_rated``),
    else None, found without computing the lines after the first that does not hold (nor its
    profile): the cheap rejection of the v0 task distribution.  ``full_arcs``: None also when an
    arc would have to shrink (:func:`~mk3s_gym.planner.arcs_fit_at_full_tolerance` False), found
    before any line is computed.  Raises ValueError as :func:`path_geometry` does, for a path
    whose lines up to the first unheld one are invalid."""
    key = geometry_key(inp)
    last = _LAST_GEOMETRY[0]
    if last is not None and last[0] == key and not full_arcs:
        geometry: PathGeometry | None = last[1]
    else:
        geometry = _compiled_geometry(inp, key, stop_unheld=True, need_fit=full_arcs)
    if geometry is None or not all(ln.holds_rated for ln in geometry.lines):
        return None
    return geometry


#: The last geometry built, by its key: (key, geometry).
_LAST_GEOMETRY: list[tuple[tuple[object, ...], PathGeometry] | None] = [None]


def _compiled_geometry(inp: PlannerInput, key: tuple[object, ...], stop_unheld: bool,
                       need_fit: bool) -> PathGeometry | None:  # fmt: skip
    """The compiled geometry of ``inp``; None when ``stop_unheld`` found a line that does not hold v_r,
    or ``need_fit`` an arc that does not fit at the full clearance.
    A path the planner rejects is handed to :func:`reference_path_geometry`, which names the error."""
    wp = np.ascontiguousarray(inp.waypoints, dtype=float)
    k = 1.0 if inp.radius_rule == "errata" else 2.0
    rho_c = float(clearance(inp.tolerance, inp.tolerance_margin, inp.radius_rule))
    status, seglen, q_wp, cidx, crow, line_len, line_dir, line_n, s, q, J, cl, holds = kernels.path_geometry_kernel(
        wp, np.asarray(inp.arm.links, dtype=float), rho_c, k, float(inp.via_spacing), float(inp.rated_velocity),
        np.asarray(inp.accel_limit, dtype=float), MIN_SEGMENT_M, COLLINEAR_TURN_RAD, MIN_INTERIOR_ANGLE_RAD,
        ARC_FIT_SHARE, stop_unheld, need_fit,
    )  # fmt: skip
    if status in (kernels.GEO_NOT_HELD, kernels.GEO_NOT_FIT):
        return None
    if status != kernels.GEO_OK:
        geometry = reference_path_geometry(inp)  # raises with the planner's message  # pragma: no cover
        _LAST_GEOMETRY[0] = (key, geometry)  # pragma: no cover
        return geometry  # pragma: no cover
    G = kernels
    corners = tuple(
        CornerGeometry(int(i), wp[i].copy(), float(r[G.GC_BETA]), float(r[G.GC_RADIUS]), float(r[G.GC_TANGENT]),
                       r[G.GC_CENTER: G.GC_CENTER + 3].copy(), r[G.GC_E1: G.GC_E1 + 3].copy(),
                       r[G.GC_E2: G.GC_E2 + 3].copy(), math.pi - float(r[G.GC_BETA]), k * float(r[G.GC_RHO]))
        for i, r in zip(cidx.tolist(), crow)
    )  # fmt: skip
    starts = [wp[0]] + [r[G.GC_END : G.GC_END + 3].copy() for r in crow]
    lines = []
    o = 0
    for m, n in enumerate(line_n.tolist()):
        e = o + n + 1
        prep = LinePrep(float(line_len[m]), line_dir[m].copy(), n, s[o:e].copy(), q[o:e].copy(), J[o:e].copy(),
                        cl[m].copy(), bool(holds[m]), None, None)  # fmt: skip
        lines.append(prep if prep.holds_rated else with_profile(prep, starts[m], inp))
        o = e
    geometry = PathGeometry(key, seglen, q_wp, corners, tuple(lines))
    _LAST_GEOMETRY[0] = (key, geometry)
    return geometry


def reference_path_geometry(inp: PlannerInput) -> PathGeometry:
    """:func:`path_geometry` in Python, from the geometry and line functions (the tests' reference)."""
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
