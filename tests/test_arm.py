"""Tests for mk3s_gym.arm (kinematics, eqs. 1-2) and its compiled mirrors (kinematics, planner.kernels).

Independent references: central finite differences of fk, numpy.linalg.solve,
the law of cosines, and the IK angles of the experiment's waypoints that
ERRATA.md §5 prints.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from mk3s_gym import kinematics
from mk3s_gym.arm import ArmParams, fk, ik, jacobian, jdot_qd, solve3, workspace_margin
from mk3s_gym.planner import kernels

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True, database=None)

# Joint configurations on the elbow branch, away from the singularities
# theta3 = 0, pi and R = 0 (wrist on the base axis).
theta1 = st.floats(-2.8, 2.8)
theta2 = st.floats(-1.0, 1.3)
theta3 = st.floats(0.2, 2.9)
joint_configs = st.tuples(theta1, theta2, theta3).map(np.array)
velocities = st.tuples(*(st.floats(-2.0, 2.0),) * 3).map(np.array)
link_sets = st.tuples(st.floats(0.02, 0.3), st.floats(0.1, 0.5), st.floats(0.1, 0.5)).map(lambda t: ArmParams(links=t))


def radial(q: np.ndarray, arm: ArmParams) -> np.ndarray:
    """R = L1 + L2 sin t2 + L3 sin(t2 + t3), the horizontal distance of the tip from the base axis."""
    L1, L2, L3 = arm.links
    return L1 + L2 * np.sin(q[..., 1]) + L3 * np.sin(q[..., 1] + q[..., 2])


def angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a - b wrapped to (-pi, pi]."""
    return np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b))))


def numbers_in(msg: str) -> list[float]:
    return [float(m) for m in re.findall(r"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?", msg)]


def mentions(msg: str, value: float, rtol: float = 1e-5, atol: float = 1e-9) -> bool:
    return any(abs(v - value) <= atol + rtol * abs(value) for v in numbers_in(msg))


# --------------------------------------------------------------------------- FK / IK


@SETTINGS
@given(q=joint_configs, arm=link_sets)
def test_fk_ik_round_trip(q, arm):
    assume(radial(q, arm) > 0.02)
    p = fk(q, arm)
    q2 = ik(p, arm)
    assert 0.0 < q2[2] < np.pi
    np.testing.assert_allclose(angle_diff(q2, q), 0.0, atol=1e-9)
    np.testing.assert_allclose(fk(q2, arm), p, atol=1e-12)


@SETTINGS
@given(q=joint_configs, arm=link_sets)
def test_fk_geometry(q, arm):
    """Tip distance from the shoulder obeys the law of cosines; theta1 is the azimuth."""
    assume(radial(q, arm) > 0.02)
    L1, L2, L3 = arm.links
    p = fk(q, arm)
    rxy = np.hypot(p[0], p[1])
    np.testing.assert_allclose(rxy, radial(q, arm), rtol=1e-12)
    np.testing.assert_allclose(np.arctan2(p[1], p[0]), q[0], atol=1e-12)
    shoulder = np.hypot(rxy - L1, p[2])
    np.testing.assert_allclose(shoulder, np.sqrt(L2**2 + L3**2 + 2 * L2 * L3 * np.cos(q[2])), rtol=1e-10)


@pytest.mark.parametrize(
    "name, p, deg",
    [
        ("start", (0.35, 0.0, 0.10), (0.0, 10.8, 114.8)),
        ("corner1", (0.41, 0.1, 0.15), (13.7, 20.3, 89.5)),
        ("corner2", (0.28, -0.1, 0.30), (-19.7, -10.8, 88.2)),
        ("end", (0.35, 0.0, 0.35), (0.0, 4.9, 61.3)),
    ],
)
def test_ik_of_experiment_waypoints_matches_errata(name, p, deg):
    """ERRATA §5 prints the joint angles (deg, to 0.1) of the experiment's waypoints."""
    q = ik(np.array(p), ArmParams())
    assert np.all(np.abs(np.degrees(q) - np.array(deg)) <= 0.05 + 1e-9), (name, np.degrees(q))
    assert q[2] > 0.0
    np.testing.assert_allclose(fk(q, ArmParams()), p, atol=1e-12)


def test_default_links_are_errata_values():
    assert ArmParams().links == (0.10, 0.25, 0.25)


@pytest.mark.parametrize("links", [(0.1, 0.25), (0.1, 0.0, 0.25), (-0.1, 0.25, 0.25), (0.1, float("nan"), 0.25)])
def test_arm_params_rejects_bad_links(links):
    with pytest.raises(ValueError):
        ArmParams(links=links)


# --------------------------------------------------------------------------- derivatives


@SETTINGS
@given(q=joint_configs, arm=link_sets)
def test_jacobian_matches_central_differences(q, arm):
    h = 1e-6
    J = jacobian(q, arm)
    fd = np.empty((3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        fd[:, j] = (fk(q + e, arm) - fk(q - e, arm)) / (2 * h)
    np.testing.assert_allclose(J, fd, atol=1e-8)


@SETTINGS
@given(q=joint_configs, qd=velocities, arm=link_sets)
def test_jdot_qd_matches_time_derivative_of_jacobian(q, qd, arm):
    """jdot_qd = d/dt [J(q(t)) qd] at t = 0 along q(t) = q + qd t."""
    h = 1e-5
    fd = (jacobian(q + qd * h, arm) @ qd - jacobian(q - qd * h, arm) @ qd) / (2 * h)
    np.testing.assert_allclose(jdot_qd(q, qd, arm), fd, atol=1e-7)


@SETTINGS
@given(q=joint_configs, qd=velocities, qdd=velocities, arm=link_sets)
def test_cartesian_acceleration_is_j_qdd_plus_jdot_qd(q, qd, qdd, arm):
    """Second difference of fk along q(t) = q + qd t + qdd t^2 / 2 gives J qdd + jdot_qd."""
    h = 1e-4

    def p(t):
        return fk(q + qd * t + 0.5 * qdd * t * t, arm)

    fd = (p(h) - 2 * p(0.0) + p(-h)) / h**2
    np.testing.assert_allclose(jacobian(q, arm) @ qdd + jdot_qd(q, qd, arm), fd, atol=2e-6)


def test_jdot_qd_vanishes_at_rest_and_is_quadratic_in_qd():
    arm = ArmParams()
    q = np.array([0.3, 0.2, 1.4])
    qd = np.array([0.5, -0.7, 1.1])
    np.testing.assert_array_equal(jdot_qd(q, np.zeros(3), arm), 0.0)
    np.testing.assert_allclose(jdot_qd(q, 3.0 * qd, arm), 9.0 * jdot_qd(q, qd, arm), rtol=1e-12)


# --------------------------------------------------------------------------- batches


@pytest.mark.parametrize("shape", [(), (5,), (2, 4), (3, 1, 2)])
def test_batch_shapes_match_pointwise(shape):
    rng = np.random.default_rng(0)
    arm = ArmParams()
    q = np.stack([rng.uniform(-1.0, 1.0, shape), rng.uniform(0.0, 0.8, shape), rng.uniform(0.5, 2.5, shape)], axis=-1)
    qd = rng.uniform(-1, 1, shape + (3,))
    p, J, h = fk(q, arm), jacobian(q, arm), jdot_qd(q, qd, arm)
    assert p.shape == shape + (3,)
    assert J.shape == shape + (3, 3)
    assert h.shape == shape + (3,)
    qi = ik(p, arm)
    assert qi.shape == shape + (3,)
    assert workspace_margin(p, arm).shape == shape
    for idx in np.ndindex(*shape):
        np.testing.assert_allclose(p[idx], fk(q[idx], arm), atol=1e-15)
        np.testing.assert_allclose(J[idx], jacobian(q[idx], arm), atol=1e-15)
        np.testing.assert_allclose(h[idx], jdot_qd(q[idx], qd[idx], arm), atol=1e-15)
        np.testing.assert_allclose(qi[idx], ik(p[idx], arm), atol=1e-15)
    np.testing.assert_allclose(qi, q, atol=1e-9)


def test_ik_rejects_wrong_trailing_axis():
    with pytest.raises(ValueError):
        ik(np.zeros((4, 2)), ArmParams())


# --------------------------------------------------------------------------- unreachable points


@SETTINGS
@given(
    az=st.floats(-3.0, 3.0),
    el=st.floats(-1.4, 1.4),
    d=st.floats(1e-3, 0.5),
    arm=link_sets,
)
def test_ik_beyond_reach_names_point_and_distance(az, el, d, arm):
    L1, L2, L3 = arm.links
    rho = L2 + L3 + d  # distance from the shoulder circle
    r = L1 + rho * np.cos(el)
    assume(r > 1e-3)
    p = np.array([r * np.cos(az), r * np.sin(az), rho * np.sin(el)])
    with pytest.raises(ValueError) as exc:
        ik(p, arm)
    msg = str(exc.value)
    assert "\n" not in msg
    assert mentions(msg, d), msg
    assert " m" in msg
    for c in p:
        assert mentions(msg, c, rtol=1e-5, atol=1e-6), (c, msg)
    np.testing.assert_allclose(workspace_margin(p, arm), -d, atol=1e-12)


def test_ik_inside_inner_boundary_names_distance():
    arm = ArmParams(links=(0.1, 0.3, 0.2))  # |L2 - L3| = 0.1 m
    p = np.array([0.1 + 0.03, 0.0, 0.04])  # 0.05 m from the shoulder
    with pytest.raises(ValueError) as exc:
        ik(p, arm)
    assert mentions(str(exc.value), 0.05), str(exc.value)
    np.testing.assert_allclose(workspace_margin(p, arm), -0.05, atol=1e-12)


@pytest.mark.parametrize("p", [(0.0, 0.0, 0.3), (0.0, 0.0, -0.2), (0.0, -0.0, 0.1)])
def test_ik_on_base_axis_raises(p):
    with pytest.raises(ValueError) as exc:
        ik(np.array(p), ArmParams())
    msg = str(exc.value)
    assert "axis" in msg and "\n" not in msg
    assert mentions(msg, p[2]), msg


@pytest.mark.parametrize("p", [(np.nan, 0.0, 0.2), (0.3, 0.0, np.nan), (np.inf, 0.0, 0.2)])
def test_ik_non_finite_raises(p):
    with pytest.raises(ValueError) as exc:
        ik(np.array(p), ArmParams())
    msg = str(exc.value).lower()
    assert "nan" in msg or "inf" in msg


def test_ik_batch_error_names_first_bad_point():
    good = [0.35, 0.0, 0.1]
    bad1 = [0.9, 0.0, 0.1]  # 0.8 m from the shoulder: 0.3 m beyond reach
    bad2 = [0.0, 1.5, 0.0]
    with pytest.raises(ValueError) as exc:
        ik(np.array([good, good, bad1, bad2]), ArmParams())
    msg = str(exc.value)
    assert mentions(msg, 0.9), msg
    assert mentions(msg, np.hypot(0.9 - 0.1, 0.1) - 0.5), msg  # shoulder distance minus reach L2 + L3
    assert not mentions(msg, 1.5)


@SETTINGS
@given(p=st.tuples(st.floats(-0.7, 0.7), st.floats(-0.7, 0.7), st.floats(-0.7, 0.7)).map(np.array))
def test_workspace_margin_sign_agrees_with_ik(p):
    arm = ArmParams(links=(0.1, 0.3, 0.2))
    m = workspace_margin(p, arm)
    assume(abs(m) > 1e-6 and np.hypot(p[0], p[1]) > 1e-6)
    if m > 0:
        q = ik(p, arm)
        np.testing.assert_allclose(fk(q, arm), p, atol=1e-10)
    else:
        with pytest.raises(ValueError) as exc:
            ik(p, arm)
        assert mentions(str(exc.value), -m), str(exc.value)


# --------------------------------------------------------------------------- solve3


@SETTINGS
@given(
    A=st.lists(st.floats(-2.0, 2.0), min_size=9, max_size=9).map(lambda v: np.reshape(v, (3, 3))),
    b=st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3).map(np.array),
)
def test_solve3_matches_numpy(A, b):
    assume(np.linalg.cond(A) < 1e6)
    x = solve3(A, b)
    ref = np.linalg.solve(A, b)
    scale = np.linalg.cond(A) * 1e-14 * (1.0 + np.abs(ref).max())
    np.testing.assert_allclose(x, ref, atol=scale)
    np.testing.assert_allclose(A @ x, b, atol=scale * 10)


def test_solve3_broadcasts_like_numpy():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(4, 3, 3)) + 3 * np.eye(3)
    b = rng.normal(size=(2, 1, 3))
    x = solve3(A, b)
    ref = np.linalg.solve(A, b[..., None])[..., 0]
    assert x.shape == (2, 4, 3)
    np.testing.assert_allclose(x, ref, rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------- compiled mirrors


def _configs(arm: ArmParams, n: int):
    return st.lists(joint_configs, min_size=1, max_size=n).map(np.array).filter(lambda q: np.all(radial(q, arm) > 0.05))


@SETTINGS
@given(data=st.data(), arm=link_sets)
def test_kin_ik_jac_batch_matches_numpy(data, arm):
    q = data.draw(_configs(arm, 8))
    p = np.ascontiguousarray(fk(q, arm))
    links = np.array(arm.links, dtype=np.float64)
    qk, Jk, bad = kinematics.ik_jac_batch(p, links)
    assert bad == -1
    np.testing.assert_allclose(qk, ik(p, arm), atol=1e-12)
    np.testing.assert_allclose(Jk, jacobian(ik(p, arm), arm), atol=1e-12)


@pytest.mark.parametrize("bad_point", [(0.9, 0.0, 0.1), (0.0, 0.0, 0.3), (np.nan, 0.0, 0.1)])
@pytest.mark.parametrize("k", [0, 2])
def test_kin_kernels_report_first_unreachable_index(bad_point, k):
    p = np.tile([0.35, 0.0, 0.1], (4, 1))
    p[k] = bad_point
    p[3] = (0.9, 0.9, 0.9)  # also unreachable, later
    links = np.array([0.1, 0.25, 0.25])
    assert kinematics.ik_jac_batch(p, links)[2] == k
    z = np.zeros_like(p)
    assert kinematics.cartesian_to_joint(p, z, z, links)[3] == k


@SETTINGS
@given(data=st.data(), arm=link_sets)
def test_kin_cartesian_to_joint_matches_numpy(data, arm):
    q = data.draw(_configs(arm, 6))
    n = len(q)
    rng = np.random.default_rng(data.draw(st.integers(0, 2**31)))
    pd, pdd = rng.uniform(-0.2, 0.2, (n, 3)), rng.uniform(-1.0, 1.0, (n, 3))
    p = np.ascontiguousarray(fk(q, arm))
    links = np.array(arm.links, dtype=np.float64)
    qk, qdk, qddk, bad = kinematics.cartesian_to_joint(p, pd, pdd, links)
    assert bad == -1
    qr = ik(p, arm)
    J = jacobian(qr, arm)
    qd_ref = np.linalg.solve(J, pd[..., None])[..., 0]
    qdd_ref = np.linalg.solve(J, (pdd - jdot_qd(qr, qd_ref, arm))[..., None])[..., 0]
    scale = np.linalg.cond(J).max() * 1e-13
    np.testing.assert_allclose(qk, qr, atol=1e-12)
    np.testing.assert_allclose(qdk, qd_ref, atol=scale * (1 + np.abs(qd_ref).max()))
    np.testing.assert_allclose(qddk, qdd_ref, atol=scale * (1 + np.abs(qdd_ref).max()) * 10)
    # Consistency with the forward map: J qd = pd and J qdd + jdot_qd = pdd.
    np.testing.assert_allclose(np.einsum("nij,nj->ni", J, qdk), pd, atol=1e-10)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", J, qddk) + jdot_qd(qk, qdk, arm), pdd, atol=1e-9)


@SETTINGS
@given(data=st.data(), arm=link_sets)
def test_kin_fk_velocity_matches_numpy(data, arm):
    n = data.draw(st.integers(1, 8))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**31)))
    q = rng.uniform(-3.0, 3.0, (n, 3))
    qd = rng.uniform(-2.0, 2.0, (n, 3))
    links = np.array(arm.links, dtype=np.float64)
    p, v = kinematics.fk_velocity(q, qd, links)
    np.testing.assert_allclose(p, fk(q, arm), atol=1e-14)
    np.testing.assert_allclose(v, np.einsum("nij,nj->ni", jacobian(q, arm), qd), atol=1e-14)


def _reachable_segment(arm: ArmParams, data) -> tuple[np.ndarray, np.ndarray]:
    """Two joint configurations whose tips span a short line that stays well inside the workspace."""
    qa = data.draw(joint_configs)
    dq = data.draw(st.tuples(*(st.floats(-0.1, 0.1),) * 3).map(np.array))
    qb = qa + dq
    assume(np.all(radial(np.array([qa, qb]), arm) > 0.05) and 0.25 < qb[2] < 2.85)
    a, b = fk(qa, arm), fk(qb, arm)
    assume(np.linalg.norm(b - a) > 1e-3)
    s = np.linspace(0.0, 1.0, 21)
    pts = a + s[:, None] * (b - a)
    assume(np.all(workspace_margin(pts, arm) > 1e-3) and np.all(np.hypot(pts[:, 0], pts[:, 1]) > 0.05))
    return a, b


@SETTINGS
@given(data=st.data(), arm=link_sets)
def test_kin_line_prep_matches_numpy(data, arm):
    """line_prep: IK and J at a + s d, and the peak |J^-1 (-Jdot(q, q') q')| with q' = J^-1 d."""
    a, b = _reachable_segment(arm, data)
    L = np.linalg.norm(b - a)
    d = (b - a) / L
    s = np.linspace(0.0, L, 15)
    links = np.array(arm.links, dtype=np.float64)
    q, J, cmax, bad = kernels.line_prep(a, d, s, links)
    assert bad == -1
    p = a + s[:, None] * d
    qr = ik(p, arm)
    Jr = jacobian(qr, arm)
    qp = np.linalg.solve(Jr, np.broadcast_to(d, p.shape)[..., None])[..., 0]
    c = np.linalg.solve(Jr, -jdot_qd(qr, qp, arm)[..., None])[..., 0]
    np.testing.assert_allclose(q, qr, atol=1e-12)
    np.testing.assert_allclose(J, Jr, atol=1e-12)
    np.testing.assert_allclose(cmax, np.abs(c).max(axis=0), rtol=1e-8, atol=1e-10)


@SETTINGS
@given(data=st.data(), arm=link_sets, v=st.floats(0.01, 0.3), arc=st.booleans())
def test_kin_constant_speed_motion_matches_numpy(data, arm, v, arc):
    """constant_speed_motion = cartesian_to_joint of the analytic line/arc motion."""
    a, b = _reachable_segment(arm, data)
    L = np.linalg.norm(b - a)
    links = np.array(arm.links, dtype=np.float64)
    zero = np.zeros(3)
    if arc:
        # A quarter of the circle through a with centre at the midpoint of a-b, radius L/2.
        center = 0.5 * (a + b)
        e1 = (a - center) / np.linalg.norm(a - center)
        e2 = np.cross(e1, [0.3, -0.5, 0.8])
        assume(np.linalg.norm(e2) > 0.1)
        e2 /= np.linalg.norm(e2)
        r = L / 2
        tau = np.linspace(0.0, 0.5 * np.pi * r / v, 12)
        phi = v * tau / r
        p = center + r * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
        assume(np.all(workspace_margin(p, arm) > 1e-3) and np.all(np.hypot(p[:, 0], p[:, 1]) > 0.05))
        pd = v * (-np.sin(phi)[:, None] * e1 + np.cos(phi)[:, None] * e2)
        pdd = -(v * v / r) * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
        geo = (True, zero, zero, center, e1, e2, r)
    else:
        d = (b - a) / L
        tau = np.linspace(0.0, L / v, 12)
        p = a + v * tau[:, None] * d
        pd = np.broadcast_to(v * d, p.shape).copy()
        pdd = np.zeros_like(p)
        geo = (False, a, d, zero, zero, zero, 1.0)
    q, qd, qdd, pk, pdk, bad = kernels.constant_speed_motion(*geo, v, tau, links)
    assert bad == -1
    np.testing.assert_allclose(pk, p, atol=1e-13)
    np.testing.assert_allclose(pdk, pd, atol=1e-13)
    qr, qdr, qddr, badr = kinematics.cartesian_to_joint(p, pd, pdd, links)
    assert badr == -1
    np.testing.assert_allclose(q, ik(p, arm), atol=1e-12)
    np.testing.assert_allclose(qd, qdr, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(qdd, qddr, rtol=1e-7, atol=1e-9)
    # And against the forward map: J qdd + jdot_qd reproduces the Cartesian acceleration.
    J = jacobian(q, arm)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", J, qd), pd, atol=1e-11)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", J, qdd) + jdot_qd(q, qd, arm), pdd, atol=1e-9)
