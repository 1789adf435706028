"""Planner properties on hypothesis-generated reachable polylines, and its bad-input errors."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from mk3s_gym.arm import ArmParams, ik, workspace_margin
from mk3s_gym.metrics import polyline_distance
from mk3s_gym.planner import (
    CartesianPiece,
    PlannerInput,
    ProfiledLinePiece,
    ViaPiece,
    arcs_fit_at_full_tolerance,
    corner_geometry,
    corner_speed_limit,
    interior_angle,
    path_geometry,
    plan,
    polyline_corners,
)

ARM = ArmParams()
SETTINGS = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
CHAPTER = np.array([[0.35, 0.0, 0.10], [0.41, 0.1, 0.15], [0.28, -0.1, 0.30], [0.35, 0.0, 0.35]])

point = st.tuples(
    st.floats(0.26, 0.40), st.floats(-0.12, 0.12), st.floats(0.08, 0.30)
).map(np.array)


@st.composite
def tasks(draw: st.DrawFn) -> PlannerInput:
    n = draw(st.integers(2, 5))
    wp = np.array([draw(point) for _ in range(n)])
    seg = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    assume(np.all(seg > 0.04))
    dense = np.concatenate([a + np.linspace(0, 1, 50)[:, None] * (b - a) for a, b in zip(wp[:-1], wp[1:])])
    assume(np.all(workspace_margin(dense, ARM) > 0.03))
    for i in range(1, n - 1):
        beta = interior_angle(wp[i - 1], wp[i], wp[i + 1])
        assume(math.radians(20) < beta < math.radians(170))
    amax = tuple(draw(st.floats(0.4, 1.5)) for _ in range(3))
    rho = draw(st.floats(5e-4, 3e-3))
    vr = draw(st.floats(0.04, 0.15))
    margin = 0.2
    vt = []
    for i in range(1, n - 1):
        g = corner_geometry(wp[i - 1], wp[i], wp[i + 1], rho * (1 - margin), i)
        vt.append(min(0.95 * corner_speed_limit(g, amax, ARM).v_max, vr))
    return PlannerInput(wp, vr, tuple(vt), amax, rho, 1e-3, ARM, tolerance_margin=margin)


def _plan_or_reject(inp: PlannerInput):
    try:
        return plan(inp)
    except ValueError as exc:  # corner speeds a line cannot connect; anything else fails the test
        msg = str(exc)
        assert "too short" in msg, msg
        assume(False)


@SETTINGS
@given(tasks())
def test_planned_trajectory_keeps_the_constraints(inp: PlannerInput) -> None:
    traj = _plan_or_reject(inp)
    amax = np.asarray(inp.accel_limit)
    t = np.linspace(0.0, traj.duration, 20001)
    s = traj.sample(t)
    # (5): no joint above its limit anywhere (sampled densely, not only at ts).
    assert np.all(np.abs(s.qdd) <= amax * (1 + 1e-9))
    # (6): speed at most v_r everywhere, and at most v_t on each arc.
    assert s.speed.max() <= inp.rated_velocity * (1 + 1e-9)
    for pc in traj.pieces:
        if isinstance(pc, CartesianPiece) and pc.kind == "arc":
            k = pc.corner.index - 1
            m = s.labels == pc.label
            assert s.speed[m].max(initial=0.0) <= inp.corner_velocity[k] * (1 + 1e-9)
    # (7): the plan stays inside the tolerance tube around the polyline.
    assert polyline_distance(s.p, inp.waypoints).max() <= inp.tolerance
    # Starts and ends at rest on the end points.
    np.testing.assert_allclose(s.p[0], inp.waypoints[0], atol=1e-12)
    np.testing.assert_allclose(s.p[-1], inp.waypoints[-1], atol=1e-9)
    assert np.abs(s.qd[0]).max() < 1e-12 and np.abs(s.qd[-1]).max() < 1e-9


@SETTINGS
@given(tasks())
def test_forward_and_reverse_pieces_run_a_joint_at_its_limit(inp: PlannerInput) -> None:
    traj = _plan_or_reject(inp)
    amax = np.asarray(inp.accel_limit)
    via = [pc for pc in traj.pieces if isinstance(pc, ViaPiece)]
    # Lines the joints cannot hold at v_r run a profile instead (tests/test_planner_wide.py).
    assume(not any(isinstance(pc, ProfiledLinePiece) for pc in traj.pieces))
    assert via, "every line has a forward or a reverse piece"
    for pc in via:
        ratio = np.max(np.abs(pc.qdd) / amax, axis=1)
        # Every interval but the one retimed to meet a speed has a joint exactly at its limit.
        np.testing.assert_allclose(ratio[~pc.retimed], 1.0, rtol=1e-9)
        assert np.count_nonzero(pc.retimed) <= 1
        assert np.all(ratio <= 1 + 1e-9)


@SETTINGS
@given(tasks())
def test_interval_time_is_the_chapter_time_unless_that_breaks_a_limit(inp: PlannerInput) -> None:
    """ERRATA §4: eq. (11)'s t_min = max_j t_j^min is kept exactly when eq. (12) then keeps every
    joint within its limit; otherwise the interval is longer, never shorter."""
    traj = _plan_or_reject(inp)
    amax = np.asarray(inp.accel_limit)
    for pc in (p for p in traj.pieces if isinstance(p, ViaPiece) and p.label == "forward"):
        q_next = np.vstack((pc.q[1:], pc.q[-1:] + pc.qd[-1:] * pc.dt[-1] + 0.5 * pc.qdd[-1:] * pc.dt[-1] ** 2))
        dq = q_next - pc.q
        qd = pc.qd
        # eq. (10) with |dq| (the printed sign for dq < 0 is wrong: the root must be real)
        tj = (np.sqrt(qd**2 + 2 * amax * np.abs(dq)) - np.sign(dq) * qd) / amax
        t_ch = tj.max(axis=1)
        acc_ch = 2 * (dq - qd * t_ch[:, None]) / t_ch[:, None] ** 2  # eq. (12)
        feasible = np.all(np.abs(acc_ch) <= amax * (1 + 1e-9), axis=1)
        keep = ~pc.retimed
        assert np.all(pc.dt[keep] >= t_ch[keep] * (1 - 1e-9))
        np.testing.assert_allclose(pc.dt[keep & feasible], t_ch[keep & feasible], rtol=1e-9)


@SETTINGS
@given(tasks())
def test_analytic_velocity_and_acceleration_match_finite_differences(inp: PlannerInput) -> None:
    traj = _plan_or_reject(inp)
    h = 1e-5
    t = np.linspace(h, traj.duration - h, 997)
    s0, sm, sp = traj.sample(t), traj.sample(t - h), traj.sample(t + h)
    # Skip samples whose stencil straddles a piece boundary (acceleration steps there by design).
    same = (sm.piece == sp.piece) & (s0.piece == sp.piece)
    # ... and stencils straddling a via interval, where the constant acceleration changes.
    via_interval_jump = np.max(np.abs(sp.qdd - sm.qdd), axis=1) > 1e-4  # smooth pieces change far less
    ok = same & ~via_interval_jump
    # Enough stencils to compare: a path of many short via intervals leaves fewer (79 % seen).
    assert np.count_nonzero(ok) > 0.5 * t.size
    fd_v = (sp.q - sm.q) / (2 * h)
    np.testing.assert_allclose(fd_v[ok], s0.qd[ok], atol=1e-7)
    # At piece junctions position is continuous and velocity nearly so: the via-point profiles
    # meet the middle piece or each other within one via interval's speed change.
    ends = np.array([pc.t0 + pc.duration for pc in traj.pieces[:-1]])
    before, after = traj.sample(ends - 1e-9), traj.sample(ends + 1e-9)
    np.testing.assert_allclose(before.q, after.q, atol=1e-8)
    np.testing.assert_allclose(before.qd, after.qd, atol=2e-3)
    fd_a = (sp.q - 2 * s0.q + sm.q) / h**2
    np.testing.assert_allclose(fd_a[ok], s0.qdd[ok], atol=2e-3)


def test_sample_at_ts_and_labels() -> None:
    inp = PlannerInput(CHAPTER, 0.15, (0.015, 0.014), (0.648,) * 3, 1e-3)
    traj = plan(inp)
    s = traj.sampled()
    np.testing.assert_allclose(np.diff(s.t), 1e-3, rtol=0, atol=1e-12)
    assert s.t[-1] >= traj.duration
    labels = [str(k) for k, _ in itertools.groupby(s.labels)]  # runs, in order
    # Each line is forward, an optional middle (absent where the line is too short), reverse.
    assert [x for x in labels if x != "middle"] == ["forward", "reverse", "corner-1", "forward", "reverse",
                                                    "corner-2", "forward", "reverse"]  # fmt: skip
    assert "middle" in labels
    # Eq. (9): each arc takes a whole number of samples at a speed no higher than v_t.
    for pc in traj.pieces:
        if isinstance(pc, CartesianPiece) and pc.kind == "arc":
            n = pc.duration / inp.ts
            assert abs(n - round(n)) < 1e-9
            assert pc.speed <= inp.corner_velocity[pc.corner.index - 1]


@settings(max_examples=40, deadline=None)
@given(
    st.floats(math.radians(20), math.radians(170)),
    st.floats(0.0, 2 * math.pi),
    st.floats(5e-4, 3e-3),
    st.tuples(st.floats(0.3, 1.5), st.floats(0.3, 1.5), st.floats(0.3, 1.5)),
)
def test_kinematic_corner_limit_against_finite_differences(beta, tilt, rho, amax) -> None:
    """Run the arc at v_max, IK at 5000 instants, difference twice: the peak |qdd|/limit is 1 to 1e-3."""
    b = np.array([0.33, 0.02, 0.2])
    u = np.array([math.cos(tilt), math.sin(tilt) * 0.6, math.sin(tilt) * 0.8])
    u /= np.linalg.norm(u)
    w = np.cross(u, [0.0, 0.0, 1.0])
    w /= np.linalg.norm(w)
    a = b + 0.05 * u
    c = b + 0.05 * (math.cos(beta) * u + math.sin(beta) * w)
    assert abs(interior_angle(a, b, c) - beta) < 1e-9
    g = corner_geometry(a, b, c, rho, 1)
    lim = corner_speed_limit(g, amax, ARM)
    T = g.length / lim.v_max
    dt = T / 5000
    t = np.arange(-1, int(T / dt) + 2) * dt
    phi = np.clip(t, 0, None) * lim.v_max / g.radius  # stencil stays on the arc's own curvature
    phi = np.where(t > T, t * lim.v_max / g.radius, phi)
    q = ik(g.point(phi), ARM)
    qdd = (q[2:] - 2 * q[1:-1] + q[:-2]) / dt**2
    inside = (t[1:-1] - dt >= 0) & (t[1:-1] + dt <= T)
    peak = np.max(np.abs(qdd[inside]) / np.asarray(amax))
    assert abs(peak - 1.0) < 1e-3


def test_chapter_corner_speed_breaks_the_limit_on_the_assumed_arm() -> None:
    """ERRATA §5: with rho_c = rho the limits are about 0.018 and 0.017 m/s; 0.02 m/s needs ~0.9 rad/s^2."""
    lims = []
    for i in (1, 2):
        g = corner_geometry(CHAPTER[i - 1], CHAPTER[i], CHAPTER[i + 1], 1e-3, i)
        lims.append(corner_speed_limit(g, (0.72,) * 3, ARM).v_max)
    assert lims[0] == pytest.approx(0.018, abs=5e-4)
    assert lims[1] == pytest.approx(0.017, abs=5e-4)
    need = [0.72 * (0.02 / v) ** 2 for v in lims]
    assert need[0] == pytest.approx(0.9, abs=0.05)
    assert min(need) > 0.72


def test_errata_radius_keeps_the_tube_and_the_chapter_radius_doubles_the_error() -> None:
    common = dict(rated_velocity=0.1, corner_velocity=(0.01, 0.01), accel_limit=(0.648,) * 3, tolerance=1e-3)
    ours = plan(PlannerInput(CHAPTER, tolerance_margin=0.0, **common)).sampled()
    chap = plan(PlannerInput(CHAPTER, tolerance_margin=0.0, radius_rule="chapter", **common)).sampled()
    e_ours = polyline_distance(ours.p, CHAPTER).max()
    e_chap = polyline_distance(chap.p, CHAPTER).max()
    assert e_ours <= 1e-3 * (1 + 1e-9)
    assert e_ours == pytest.approx(1e-3, rel=2e-3)  # the arc midpoint touches the tube: largest arc
    assert e_chap == pytest.approx(2e-3, rel=2e-3)  # eq. (8) with lines on the objective: 2 rho


def test_short_line_never_reaches_rated_velocity() -> None:
    wp = np.array([[0.35, 0.0, 0.1], [0.36, 0.005, 0.105], [0.36, 0.06, 0.15]])
    inp = PlannerInput(wp, 0.15, (0.01,), (0.5,) * 3, 1e-3)
    traj = plan(inp)
    first_line = traj.pieces[: [pc.label for pc in traj.pieces].index("corner-1")]
    assert [pc.label for pc in first_line] == ["forward", "reverse"]  # no middle piece
    s = traj.sample(np.linspace(0, first_line[-1].t0 + first_line[-1].duration, 2000))
    assert s.speed.max() < 0.15 * 0.9
    # Speed is continuous where the two profiles meet (to one via interval's change).
    assert np.max(np.abs(np.diff(s.speed))) < 2e-3


def test_collinear_waypoint_is_passed_straight_through() -> None:
    a, b = np.array([0.3, -0.05, 0.12]), np.array([0.36, 0.08, 0.22])
    wp = np.array([a, 0.4 * a + 0.6 * b, b])
    inp = PlannerInput(wp, 0.12, (0.02,), (0.7,) * 3, 1e-3)
    straight = plan(PlannerInput(wp[[0, 2]], 0.12, (), (0.7,) * 3, 1e-3))
    traj = plan(inp)
    assert traj.corners == ()
    assert not any(pc.label.startswith("corner") for pc in traj.pieces)
    assert traj.duration == pytest.approx(straight.duration, rel=1e-3)


@pytest.mark.parametrize(
    ("waypoints", "vt", "match"),
    [
        ([[0.35, 0, 0.1], [0.35, 0, 0.1], [0.4, 0.05, 0.2]], (0.01,), "repeat"),
        ([[0.30, 0, 0.1], [0.40, 0, 0.1], [0.30, 0.0001, 0.1]], (0.01,), "reversal"),
        ([[0.35, 0, 0.1], [0.9, 0.0, 0.1]], (), "unreachable"),
        ([[0.35, 0, 0.1], [0.0, 0.0, 0.3]], (), "base axis"),
    ],
)
def test_bad_paths_raise_with_the_reason(waypoints, vt, match) -> None:
    with pytest.raises(ValueError, match=match):
        plan(PlannerInput(np.array(waypoints, dtype=float), 0.1, vt, (0.7,) * 3, 1e-3))


def test_unreachable_message_says_how_far() -> None:
    with pytest.raises(ValueError, match=r"0\.15 m beyond the workspace"):
        plan(PlannerInput(np.array([[0.35, 0, 0.1], [0.75, 0.0, 0.0]]), 0.1, (), (0.7,) * 3, 1e-3))


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        (dict(rated_velocity=0.0), "rated_velocity"),
        (dict(rated_velocity=float("nan")), "rated_velocity"),
        (dict(corner_velocity=(0.2, 0.01)), "exceeds the planned rated velocity"),
        (dict(corner_velocity=(0.01,)), "one per corner"),
        (dict(accel_limit=(0.7, -1.0, 0.7)), "accel_limit"),
        (dict(tolerance=-1e-3), "tolerance"),
        (dict(tolerance_margin=1.0), "tolerance_margin"),
        (dict(radius_rule="huge"), "radius_rule"),
    ],
)
def test_bad_planner_input_raises(kw, match) -> None:
    base = dict(waypoints=CHAPTER, rated_velocity=0.15, corner_velocity=(0.01, 0.01), accel_limit=(0.7,) * 3,
                tolerance=1e-3)  # fmt: skip
    base.update(kw)
    with pytest.raises(ValueError, match=match):
        PlannerInput(**base)


def test_lines_the_joints_cannot_hold_at_v_r_run_slower_within_the_limits() -> None:
    """At 0.3 rad/s^2 no line of the chapter's path holds 0.15 m/s: each runs a time-optimal
    profile instead, never above v_r and with every joint within its limit."""
    inp = PlannerInput(CHAPTER, 0.15, (0.008, 0.008), (0.3,) * 3, 1e-3)  # both arcs below their limits
    geometry = path_geometry(inp)
    assert not any(line.holds_rated for line in geometry.lines)
    traj = plan(inp, geometry)
    assert [pc.label for pc in traj.pieces] == ["profile", "corner-1", "profile", "corner-2", "profile"]
    s = traj.sample(np.linspace(0.0, traj.duration, 40001))
    assert np.max(np.abs(s.qdd)) <= 0.3 * (1 + 1e-9)
    assert s.speed.max() <= 0.15 * (1 + 1e-12)
    # Finite differences of the sampled motion, not the kernel's own derivatives: q and qd agree,
    # and the mean acceleration over any two samples keeps the limit too.
    h = s.t[1] - s.t[0]
    assert np.max(np.abs((s.q[2:] - s.q[:-2]) / (2 * h) - s.qd[1:-1])) < 0.3 * h  # h |jump in qdd| / 4
    assert np.max(np.abs((s.qd[2:] - s.qd[:-2]) / (2 * h))) <= 0.3 * (1 + 1e-6)


def test_arcs_that_do_not_fit_their_legs_are_shrunk_to_fit() -> None:
    """Two corners 1.4 mm apart at rho = 1 mm would overlap; both arcs shrink to share 90 % of the
    short segment, with a deviation below the tolerance, and the path plans."""
    wp = np.array([[0.30, 0, 0.1], [0.40, 0, 0.1], [0.401, 0.001, 0.1], [0.3, 0.05, 0.1]])
    inp = PlannerInput(wp, 0.1, (0.01, 0.01), (0.7,) * 3, 1e-3)
    assert not arcs_fit_at_full_tolerance(wp, 1e-3, inp.tolerance_margin)
    corners = [g for g in polyline_corners(wp, 1e-3, inp.tolerance_margin) if g is not None]
    short = float(np.linalg.norm(wp[2] - wp[1]))
    assert corners[0].tangent_length + corners[1].tangent_length == pytest.approx(0.9 * short, rel=1e-9)
    assert all(0.0 < g.deviation < 1e-3 * (1 - inp.tolerance_margin) for g in corners)
    traj = plan(PlannerInput(wp, 0.1, (1e-3, 1e-3), (0.7,) * 3, 1e-3))
    s = traj.sample(np.linspace(0.0, traj.duration, 20001))
    assert np.max(polyline_distance(np.ascontiguousarray(s.p), wp)) <= 1e-3


# --------------------------------------------------------------------------- joint 1's +-180 deg limit

behind = st.tuples(st.floats(-0.45, 0.45), st.floats(-0.45, 0.45), st.floats(0.0, 0.3)).map(np.array)


@SETTINGS
@given(wp=st.lists(behind, min_size=2, max_size=5).map(np.array))
def test_a_segment_is_rejected_exactly_where_theta1_wraps_along_it(wp: np.ndarray) -> None:
    # Independent check: numpy's arctan2 on points every 0.1 mm; joint 1 wraps where it jumps by
    # more than pi between neighbours (a continuous theta1 moves far less than that in 0.1 mm,
    # unless the segment passes within a hair of the base axis, which is left out).
    from mk3s_gym.planner.kernels import joint1_limit_crossing

    seg = np.diff(wp, axis=0)
    assume(np.all(np.linalg.norm(seg, axis=1) > 1e-3))
    first = -1
    for i, (a, d) in enumerate(zip(wp[:-1], seg)):
        f = np.linspace(0.0, 1.0, int(np.linalg.norm(d) / 1e-4) + 2)[:, None]
        p = a + f * d
        p[0], p[-1] = a, wp[i + 1]  # the ends exactly (a + 0 d turns y = -0.0 into +0.0)
        assume(np.hypot(p[:, 0], p[:, 1]).min() > 1e-3)
        if first < 0 and np.abs(np.diff(np.arctan2(p[:, 1], p[:, 0]))).max() > math.pi:
            first = i
    assert joint1_limit_crossing(np.ascontiguousarray(wp)) == first


def test_a_path_behind_the_base_is_refused_as_its_mirror_is_planned() -> None:
    behind_base = np.array([[-0.33, -0.05, 0.12], [-0.38, 0.05, 0.16], [-0.31, 0.06, 0.26]])
    with pytest.raises(ValueError, match=r"segment 0 \(waypoints 0-1\) passes behind the base through joint 1's"):
        plan(PlannerInput(behind_base, 0.05, (0.01,), (0.648,) * 3, 1e-3))
    with pytest.raises(ValueError, match="joint 1's limit"):
        path_geometry(PlannerInput(behind_base, 0.05, (0.01,), (0.648,) * 3, 1e-3))
    turned = behind_base[:, [1, 0, 2]] * np.array([-1.0, 1.0, 1.0])  # the same shape across -y instead
    assert plan(PlannerInput(turned, 0.05, (0.01,), (0.648,) * 3, 1e-3)).duration > 0


def test_a_segment_through_the_base_axis_is_refused_and_one_beside_it_is_not() -> None:
    from mk3s_gym.planner.kernels import base_axis_crossing

    through = np.array([[0.2, 0.0, 0.1], [-0.2, 0.0, 0.12], [-0.2, 0.1, 0.1]])
    with pytest.raises(ValueError, match=r"segment 0 \(waypoints 0-1\) passes through the base axis .* z = 0.11 m"):
        plan(PlannerInput(through, 0.05, (0.01,), (0.648,) * 3, 1e-3))
    for shift in (1e-3, -1e-3):  # beside the axis: theta1 swings fast there, and the lines slow down for it
        beside = through + np.array([0.0, shift, 0.0])
        assert base_axis_crossing(beside) == -1
    # A segment that ends on its way to the axis, or points away from it, does not pass through it.
    assert base_axis_crossing(np.array([[0.2, 0.0, 0.1], [0.3, 0.0, 0.1]])) == -1
    assert base_axis_crossing(np.array([[0.3, 0.1, 0.1], [0.3, 0.1, 0.3], [-0.3, -0.1, 0.2]])) == 1
