"""Properties of the planner over wide task ranges: every reachable polyline plans within its limits.

The tasks come from the wide distribution (``WIDE_TASK_PARAMS``: many lines the joints cannot
hold at v_r, arcs that must shrink to fit) with v_r, the per-joint limits and the tolerance
drawn by hypothesis on top; single corners cover sharp to nearly straight angles.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from mk3s_gym.analytic import analytic_corner_velocity
from mk3s_gym.metrics import SPEED_RTOL, polyline_distance
from mk3s_gym.planner import PlannerInput, plan, polyline_corners
from mk3s_gym.tasks import WIDE_TASK_PARAMS, random_task

SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _check_plan(traj, wp, accel_limit, v_r, tolerance, corners) -> None:  # type: ignore[no-untyped-def]
    t = np.linspace(0.0, traj.duration, max(20001, int(traj.duration / 2e-4)))
    s = traj.sample(t)
    a = np.asarray(accel_limit)
    assert np.all(np.abs(s.qdd) <= a * (1 + 1e-9)), "a joint exceeds its planning limit"
    # Between via points a constant-joint-acceleration interval's Cartesian speed departs from the
    # via points' at second order (up to 1.09e-6 relative seen).  The planner runs at v_r less the
    # headroom's velocity margin, which covers it; the bound here is ten times the slack of (6).
    assert s.speed.max() <= v_r * (1 + 10 * SPEED_RTOL), "the speed exceeds v_r"
    # The realizable path stays within rho of the objective polyline ...
    assert np.max(polyline_distance(np.ascontiguousarray(s.p), np.ascontiguousarray(wp))) <= tolerance
    for g in corners:
        # ... and each arc's deviation is a bound that its points keep, within rho: measured to the
        # arc's own two legs, since another part of the polyline may pass nearer (random task 1245).
        assert 0.0 < g.deviation <= tolerance
        pts = g.point(np.linspace(0.0, g.angle, 65))
        legs = np.ascontiguousarray(wp[g.index - 1 : g.index + 2])
        d = polyline_distance(np.ascontiguousarray(pts), legs)
        assert np.max(d) == pytest.approx(g.deviation, rel=1e-6, abs=1e-12)


@SETTINGS
@given(
    seed=st.integers(0, 10_000),
    v_r=st.floats(0.05, 0.3),
    limits=st.tuples(*[st.floats(0.3, 2.0)] * 3),
    tolerance=st.floats(0.5e-3, 2.0e-3),
)
@example(seed=3145, v_r=0.1506052950009804, limits=(0.816850535357353, 1.97265625, 1.7033335962152882),
         tolerance=0.0008145012535145439)  # a reverse via piece 7.7e-7 above v_r between via points
@example(seed=206, v_r=0.05, limits=(0.5324143540602175, 0.3, 1.9828124641770457),
         tolerance=0.0005)  # one 1.09e-6 above
@example(seed=1245, v_r=0.25, limits=(1.0, 1.0, 1.0), tolerance=0.001953125)  # another leg nears an arc
def test_wide_tasks_plan_within_their_limits(seed, v_r, limits, tolerance) -> None:
    base = random_task(seed, WIDE_TASK_PARAMS)
    task = dataclasses.replace(
        base, rated_velocity=v_r, tolerance=tolerance, corner_velocity=(0.01 * v_r,) * len(base.corner_velocity),
        servo=dataclasses.replace(base.servo, accel_limit=limits),
    )  # fmt: skip
    vt = analytic_corner_velocity(task)
    traj = plan(task.planner_input(vt))  # planning succeeds: no line, corner or speed is an error
    corners = [g for g in polyline_corners(task.waypoints, task.tolerance, task.tolerance_margin) if g]
    assert len(traj.corners) == len(corners)
    _check_plan(traj, task.waypoints, task.planning_accel_limit, task.planning_rated_velocity, tolerance, corners)


@SETTINGS
@given(
    beta_deg=st.one_of(st.floats(10.0, 179.0), st.floats(179.0, 179.999)),
    legs=st.tuples(st.floats(0.005, 0.12), st.floats(0.005, 0.12)),
    tilt=st.floats(0.0, math.pi),
    tolerance=st.floats(0.5e-3, 2.0e-3),
)
def test_sharp_to_nearly_straight_corners_plan(beta_deg, legs, tilt, tolerance) -> None:
    """One corner of any angle from 10 to 179.999 deg with 5-120 mm legs: the arc fits (shrunk
    where it must), keeps the tolerance, and the path plans at the corner's analytical speed."""
    b = np.array([0.35, 0.0, 0.15])  # every point within 0.12 m of it is reachable
    u = np.array([math.cos(tilt), 0.0, math.sin(tilt)])  # incoming direction, in the x-z plane
    w = np.array([0.0, 1.0, 0.0])
    turn = math.pi - math.radians(beta_deg)
    out = math.cos(turn) * u + math.sin(turn) * w
    wp = np.array([b - legs[0] * u, b, b + legs[1] * out])
    corners = [g for g in polyline_corners(wp, tolerance, 0.2) if g]
    assert len(corners) == 1
    g = corners[0]
    assert g.tangent_length < min(legs)
    inp = PlannerInput(wp, 0.15, (0.15,), (0.7,) * 3, tolerance)
    from mk3s_gym.planner import corner_speed_limit

    vt = min(0.15, 0.99 * corner_speed_limit(g, (0.7,) * 3, inp.arm).v_max)
    try:
        traj = plan(dataclasses.replace(inp, corner_velocity=(vt,)))
    except ValueError as exc:  # only a leg too short to reach or leave vt may refuse it
        assert "too short" in str(exc)
        traj = plan(dataclasses.replace(inp, corner_velocity=(min(vt, 1e-3),)))
    _check_plan(traj, wp, (0.7,) * 3, 0.15, tolerance, corners)


@pytest.mark.parametrize("beta_deg", [178.0, 179.8])
def test_nearly_straight_corner_with_80_mm_legs_plans(beta_deg) -> None:
    """At rho = 1 mm the full arcs of these corners need more than their 80 mm legs."""
    b = np.array([0.38, 0.0, 0.2])
    u, w = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    turn = math.pi - math.radians(beta_deg)
    wp = np.array([b - 0.08 * u, b, b + 0.08 * (math.cos(turn) * u + math.sin(turn) * w)])
    traj = plan(PlannerInput(wp, 0.15, (0.01,), (0.72,) * 3, 1e-3))
    (g,) = traj.corners
    assert g.deviation < 0.8e-3
    assert g.tangent_length == pytest.approx(0.9 * 0.08, rel=1e-9)


def _reach_by_steps(a, b, v_start, inp) -> float:  # type: ignore[no-untyped-def]
    """line_reach_speed as the planner's Python steps compute it: line_prep's grid, then the free-end
    profile (a line the joints cannot hold at v_r) or the via pass."""
    from mk3s_gym import kinematics
    from mk3s_gym.planner import kernels
    from mk3s_gym.planner.lines import line_prep, profile

    prep = line_prep(a, b, inp)
    if not prep.holds_rated:
        x, _, status = profile(prep, v_start, 0.0, inp.rated_velocity, inp, clamp_start=True)
        return float(min(math.sqrt(x[-1]), inp.rated_velocity)) if status == kernels.OK else 0.0
    qd0 = kinematics.solve_one(prep.J[0], prep.direction * v_start)
    k, _, _, _, v = kernels.via_pass(prep.q, prep.J, qd0, np.asarray(inp.accel_limit), inp.rated_velocity)
    return float(min(v[k], inp.rated_velocity)) if k == prep.n else float(inp.rated_velocity)


@SETTINGS
@given(seed=st.integers(0, 10_000), frac=st.floats(0.0, 1.0), limits=st.tuples(*[st.floats(0.3, 2.0)] * 3))
def test_line_reach_speed_is_the_planners_steps_bit_for_bit(seed, frac, limits) -> None:
    """The compiled reach of every line of a wide task, both ways, from any start speed up to v_r."""
    from mk3s_gym.planner import line_reach_speed

    base = random_task(seed, WIDE_TASK_PARAMS)
    task = dataclasses.replace(base, servo=dataclasses.replace(base.servo, accel_limit=limits))
    inp = task.planner_input()
    corners = [g for g in polyline_corners(task.waypoints, task.tolerance, task.tolerance_margin) if g]
    ends = [task.waypoints[0]] + [p for g in corners for p in (g.start, g.end)] + [task.waypoints[-1]]
    v0 = frac * inp.rated_velocity
    for a, b in zip(ends[0::2], ends[1::2]):
        for p, q in ((a, b), (b, a)):
            assert line_reach_speed(p, q, v0, inp) == _reach_by_steps(np.asarray(p), np.asarray(q), v0, inp)
