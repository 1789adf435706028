"""The compiled path geometry (:func:`~mk3s_gym.planner.path_geometry`) equals the Python one
(:func:`~mk3s_gym.planner.reference_path_geometry`) bit for bit, and the v0 acceptance built on it
(:func:`~mk3s_gym.tasks.plannable_as_v0`) decides as the Python rule did."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mk3s_gym import experiment_task
from mk3s_gym.arm import ik
from mk3s_gym.core.functional import pack
from mk3s_gym.core.layout import CORNER_FEATURES, CORNER_SCALES, RADIUS_CAP_M, TASK_SCALES, corners_of, observe
from mk3s_gym.planner import (
    PathGeometry,
    PlannerInput,
    arcs_fit_at_full_tolerance,
    held_path_geometry,
    path_geometry,
    polyline_corners,
    reference_path_geometry,
)
from mk3s_gym.tasks import V1_TASK_PARAMS, WIDE_TASK_PARAMS, plannable, plannable_as_v0, random_task


def assert_same(a: object, b: object, where: str = "") -> None:
    """Equal types and values; arrays equal byte for byte (dtype and shape too)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray), where
        assert (a.dtype, a.shape, a.tobytes()) == (b.dtype, b.shape, b.tobytes()), where
    elif isinstance(a, tuple) and hasattr(a, "_fields"):  # LinePrep
        assert type(a) is type(b), where
        for f in a._fields:
            assert_same(getattr(a, f), getattr(b, f), f"{where}.{f}")
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, (tuple, list)):
        assert isinstance(b, (tuple, list)) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert type(a) is type(b), (where, type(a), type(b))
        assert a == b or (a != a and b != b), (where, a, b)


def geometry_or_error(f, inp: PlannerInput) -> PathGeometry | str:  # noqa: ANN001
    try:
        return f(inp)
    except ValueError as exc:
        return f"ValueError: {exc}"


def check_input(inp: PlannerInput) -> None:
    ref = geometry_or_error(reference_path_geometry, inp)
    # A fresh input object each time, so the kept last geometry is not what is compared.
    got = geometry_or_error(path_geometry, dataclasses.replace(inp, waypoints=inp.waypoints.copy()))
    assert_same(got, ref, "geometry")
    held = geometry_or_error(held_path_geometry, dataclasses.replace(inp, waypoints=inp.waypoints.copy()))
    if isinstance(ref, str):
        assert held is None or isinstance(held, str)  # the lines after an unheld one are not checked
    elif all(ln.holds_rated for ln in ref.lines):
        assert_same(held, ref, "held")
    else:
        assert held is None


ARM = experiment_task().arm
point = st.tuples(st.floats(0.15, 0.55), st.floats(-0.3, 0.3), st.floats(-0.05, 0.45))


@st.composite
def planner_inputs(draw: st.DrawFn) -> PlannerInput:
    pts = draw(st.lists(point, min_size=2, max_size=9))
    wp = np.array(pts, dtype=float)
    if len(wp) > 2 and draw(st.booleans()):  # a collinear corner
        i = draw(st.integers(1, len(wp) - 2))
        wp[i] = 0.5 * (wp[i - 1] + wp[i + 1])
    if len(wp) > 2 and draw(st.booleans()):  # a short leg, whose arcs must shrink
        i = draw(st.integers(1, len(wp) - 1))
        wp[i] = wp[i - 1] + draw(st.floats(1e-4, 5e-3)) * (wp[i] - wp[i - 1])
    vr = draw(st.floats(0.03, 0.3))
    return PlannerInput(
        waypoints=wp,
        rated_velocity=vr,
        corner_velocity=(0.1 * vr,) * (len(wp) - 2),
        accel_limit=tuple(draw(st.floats(0.3, 2.0)) for _ in range(3)),  # type: ignore[arg-type]
        tolerance=draw(st.floats(0.2e-3, 5e-3)),
        arm=ARM,
        tolerance_margin=draw(st.sampled_from([0.0, 0.2, 0.5])),
        radius_rule=draw(st.sampled_from(["errata", "chapter"])),
    )


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(planner_inputs())
def test_the_compiled_geometry_is_the_python_geometry_bit_for_bit(inp: PlannerInput) -> None:
    check_input(inp)


@pytest.mark.parametrize("params", [None, V1_TASK_PARAMS, WIDE_TASK_PARAMS], ids=["v0", "v1", "wide"])
def test_the_compiled_geometry_of_random_tasks_is_the_python_geometry(params) -> None:  # noqa: ANN001
    for seed in range(40):
        check_input(random_task(seed, params).planner_input())


def python_v0_rule(task) -> bool:  # noqa: ANN001
    """The v0 acceptance as the Python planner computed it (before the compiled geometry)."""
    if not arcs_fit_at_full_tolerance(task.waypoints, task.tolerance, task.tolerance_margin):
        return False
    try:
        if not all(ln.holds_rated for ln in reference_path_geometry(task.planner_input()).lines):
            return False
    except ValueError:
        return False
    return plannable(task)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(planner_inputs())
def test_the_v0_acceptance_decides_as_the_python_rule(inp: PlannerInput) -> None:
    base = random_task(0)
    task = dataclasses.replace(
        base, waypoints=inp.waypoints, tolerance=inp.tolerance, rated_velocity=inp.rated_velocity,
        corner_velocity=(0.1 * inp.rated_velocity * 0.99,) * (len(inp.waypoints) - 2),
    )  # fmt: skip
    # Repeated waypoints raise from the corner check that runs first (ZeroDivisionError), as they did.
    try:
        want: object = python_v0_rule(dataclasses.replace(task))
    except (ValueError, ZeroDivisionError) as exc:
        want = (type(exc), str(exc))
    try:
        got: object = plannable_as_v0(dataclasses.replace(task))
    except (ValueError, ZeroDivisionError) as exc:
        got = (type(exc), str(exc))
    assert got == want


def observe_per_corner(task, max_corners: int) -> np.ndarray:  # noqa: ANN001
    """The observation as it was built before: one corner block at a time (the reference)."""
    wp = task.waypoints
    n = len(wp) - 2
    corners = polyline_corners(wp, task.tolerance, task.tolerance_margin)
    block = np.zeros((max_corners, len(CORNER_FEATURES)))
    q = ik(wp[1:-1], task.arm) if n else np.zeros((0, 3))
    for i, g in enumerate(corners):
        d_in, d_out = wp[i + 1] - wp[i], wp[i + 2] - wp[i + 1]
        L_in, L_out = float(np.linalg.norm(d_in)), float(np.linalg.norm(d_out))
        beta = math.pi if g is None else g.beta
        radius = 0.0 if g is None else min(g.radius, RADIUS_CAP_M)
        block[i] = (beta, radius, L_in, L_out, *q[i], *(d_in / L_in), *(d_out / L_out), 1.0)
    block /= np.asarray(CORNER_SCALES)
    a, kp, kv = task.servo.accel_limit, task.servo.kp, task.servo.kv
    glob = np.array([task.rated_velocity, *a, task.tolerance, *kp, *kv, task.servo.ts, n / max_corners])
    glob /= np.asarray(TASK_SCALES)
    return np.concatenate([block.ravel(), glob]).astype(np.float32)


@pytest.mark.parametrize("params", [None, V1_TASK_PARAMS, WIDE_TASK_PARAMS], ids=["v0", "v1", "wide"])
def test_the_observation_from_the_geometrys_corners_is_the_per_corner_one(params) -> None:  # noqa: ANN001
    for seed in range(40):
        task = random_task(seed, params)
        k = 24
        want = observe_per_corner(task, k).tobytes()
        assert observe(task, k).tobytes() == want
        assert observe(task, k, corners_of(task.geometry, len(task.waypoints) - 2)).tobytes() == want


@pytest.mark.parametrize("params", [None, V1_TASK_PARAMS, WIDE_TASK_PARAMS], ids=["v0", "v1", "wide"])
def test_the_packed_line_starts_are_the_arcs_ends(params) -> None:  # noqa: ANN001
    for seed in range(40):
        task = random_task(seed, params)
        packed = pack(task, task.geometry)
        want = np.array([task.waypoints[0]] + [g.end for g in task.geometry.corners], dtype=float).reshape(-1, 3)
        assert_same(packed.line_a, want, "line_a")
