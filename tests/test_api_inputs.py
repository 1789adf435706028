"""Bad input at the Python entry points is refused with a ValueError before any compiled kernel runs,
and valid input gives the numbers of the kernels called directly (the checks change no result).

Covers :mod:`mk3s_gym.servo` (simulate, linear_response), :mod:`mk3s_gym.compensator` (design,
DiscreteCompensator.apply), :class:`mk3s_gym.planner.RealizableTrajectory` (sample, positions),
:class:`mk3s_gym.planner.PlannerInput` and :mod:`mk3s_gym.arm` (fk, jacobian, jdot_qd, ik, solve3).
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import mk3s_gym
from mk3s_gym import pipeline
from mk3s_gym.arm import ArmParams, fk, ik, jacobian, jdot_qd, solve3
from mk3s_gym.compensator import DiscreteCompensator, Poles, design, iir3, tustin_design
from mk3s_gym.planner import PlannerInput, TrajectorySample, kernels, plan
from mk3s_gym.planner.input import MAX_VIA_POINTS, MIN_CORNER_VELOCITY_FRACTION
from mk3s_gym.servo import SUBSTEPS, ServoParams, linear_kernel, linear_response, simulate, simulate_kernel

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None)

SERVO = ServoParams()
POLES = Poles(-60.0, -60.0, -200.0)
COMP = design((15.0,) * 3, (15.0,) * 3, POLES, 1e-3)
CHAPTER = np.array([[0.35, 0.0, 0.10], [0.41, 0.1, 0.15], [0.28, -0.1, 0.30], [0.35, 0.0, 0.35]])

rows = st.integers(1, 40)
not3 = st.integers(0, 8).filter(lambda k: k != 3)
bad_value = st.sampled_from([np.nan, np.inf, -np.inf])
angle = st.floats(-2.0, 2.0)
joint3 = st.tuples(angle, angle, angle).map(np.array)


def smooth(n: int, seed: int) -> np.ndarray:
    """A random walk of small steps (rad), shape (n, 3): taught data a servo can follow."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.0, 1.0, 3) + np.cumsum(rng.normal(0.0, 2e-3, (n, 3)), axis=0)


def poisoned(n: int, k: int, v: float) -> np.ndarray:
    """(n, 3) finite angles with entry ``k`` (flat index) replaced by ``v``."""
    u = smooth(n, k)
    u.flat[k % u.size] = v
    return u


# --------------------------------------------------------------------------- servo


@SETTINGS
@given(n=rows, k=not3)
def test_simulate_and_linear_response_refuse_taught_data_without_three_columns(n, k):
    u = np.zeros((n, k))
    for f in (simulate, linear_response):
        with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
            f(u, SERVO)


@SETTINGS
@given(k=not3, which=st.sampled_from(["th0", "thd0"]))
def test_simulate_refuses_an_initial_state_without_three_joints(k, which):
    with pytest.raises(ValueError, match=rf"{which} must have shape \(3,\)"):
        simulate(np.zeros((4, 3)), SERVO, **{which: np.ones(k)})
    if which == "th0":
        with pytest.raises(ValueError, match=r"th0 must have shape \(3,\)"):
            linear_response(np.zeros((4, 3)), SERVO, th0=np.ones(k))


@SETTINGS
@given(j=st.integers(0, 2), v=bad_value, which=st.sampled_from(["th0", "thd0"]))
def test_simulate_refuses_a_non_finite_initial_state(j, v, which):
    x = np.zeros(3)
    x[j] = v
    with pytest.raises(ValueError, match=rf"{which} = .* must be finite"):
        simulate(np.zeros((4, 3)), SERVO, **{which: x})
    if which == "th0":
        with pytest.raises(ValueError, match="th0 = .* must be finite"):
            linear_response(np.zeros((4, 3)), SERVO, th0=x)


@SETTINGS
@given(n=rows, k=st.integers(0, 200), v=bad_value)
def test_linear_response_refuses_non_finite_taught_data(n, k, v):
    with pytest.raises(ValueError, match="NaN or infinite"):
        linear_response(poisoned(n, k, v), SERVO)


def test_the_audit_cases_of_the_servo_are_refused():
    with pytest.raises(ValueError, match="th0"):
        simulate(np.zeros((4, 3)), SERVO, th0=np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="thd0"):
        simulate(np.zeros((4, 3)), SERVO, thd0=np.zeros(5))
    with pytest.raises(ValueError, match="th0"):
        simulate(np.zeros((4, 3)), SERVO, th0=np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match=r"\(4, 2\)"):
        linear_response(np.ones((4, 2)), SERVO)
    with pytest.raises(ValueError, match=r"N >= 1"):
        linear_response(np.zeros((0, 3)), SERVO)


@SETTINGS
@given(n=rows, seed=st.integers(0, 2**31 - 1), th0=joint3, thd0=st.one_of(st.none(), joint3),
       as_tuple=st.booleans())  # fmt: skip
def test_valid_servo_input_gives_the_kernels_numbers_bit_for_bit(n, seed, th0, thd0, as_tuple):
    u = smooth(n, seed)
    th0_in = tuple(th0) if as_tuple else th0
    res = simulate(u, SERVO, th0=th0_in, thd0=thd0)
    tr = SERVO.zoh
    ref = [np.empty((n, 3)) for _ in range(5)]
    sat = np.zeros(n, dtype=np.bool_)
    simulate_kernel(
        u, th0.copy(), np.zeros(3) if thd0 is None else thd0.copy(),
        np.asarray(SERVO.kp, float), np.asarray(SERVO.kv, float), np.asarray(SERVO.accel_limit, float),
        tr.Ad, tr.Bd, tr.Ah, tr.Bh, SERVO.ts / SUBSTEPS, SUBSTEPS, ref[0], ref[1], ref[2], ref[3], sat, ref[4],
    )  # fmt: skip
    for got, want in zip((res.th, res.thd, res.thdd, res.z, res.z_end), ref):
        assert np.array_equal(got, want)
    assert np.array_equal(res.saturated, sat)
    lin = linear_response(u, SERVO, th0=th0_in)
    lref = [np.empty((n, 3)) for _ in range(4)]
    linear_kernel(u, th0.copy(), np.asarray(SERVO.kp, float), np.asarray(SERVO.kv, float), tr.Ad, tr.Bd, *lref)
    for got, want in zip((lin.th, lin.thd, lin.z, lin.z_end), lref):
        assert np.array_equal(got, want)
    # The default start (at rest at u[0]) is the same call with th0 = u[0].
    assert np.array_equal(simulate(u, SERVO).th, simulate(u, SERVO, th0=u[0], thd0=np.zeros(3)).th)


# --------------------------------------------------------------------------- compensator


@SETTINGS
@given(n=rows, k=not3)
def test_apply_refuses_a_reference_without_three_columns(n, k):
    with pytest.raises(ValueError, match=r"q_ref must have shape \(N, 3\)"):
        COMP.apply(np.outer(np.linspace(0.0, 1.0, n), np.ones(k)))


@SETTINGS
@given(n=rows, k=st.integers(0, 200), v=bad_value)
def test_apply_refuses_a_non_finite_reference(n, k, v):
    with pytest.raises(ValueError, match="NaN or infinite"):
        COMP.apply(poisoned(n, k, v))


def test_apply_refuses_other_shapes():
    for q in (np.zeros((0, 3)), np.zeros(3), np.zeros((2, 3, 1))):
        with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
            COMP.apply(q)


@SETTINGS
@given(n=rows, seed=st.integers(0, 2**31 - 1))
def test_valid_reference_gives_the_filters_numbers_bit_for_bit(n, seed):
    q = smooth(n, seed)
    want = np.empty_like(q)
    iir3(COMP.num, COMP.den, np.ascontiguousarray(q - q[0]), q[0], want)
    assert np.array_equal(COMP.apply(q), want)


gain_sets = st.tuples(*(st.floats(5.0, 40.0),) * 3)


@SETTINGS
@given(kp=gain_sets, kv=gain_sets, ts=st.sampled_from([5e-4, 1e-3, 2e-3]))
def test_valid_design_gives_tustin_designs_numbers_bit_for_bit(kp, kv, ts):
    d = design(kp, kv, POLES, ts)
    for j in range(3):
        n, den = np.empty(4), np.empty(4)
        tustin_design(kp[j], kv[j], *POLES.as_tuple(), ts, n, den)
        assert np.array_equal(d.num[j], n) and np.array_equal(d.den[j], den)
    assert design(np.array(kp), list(kv), POLES, np.float64(ts)).num.tobytes() == d.num.tobytes()


bad_number = st.sampled_from([0.0, -15.0, -1e-3, np.nan, np.inf, -np.inf, "15", True, None])


@SETTINGS
@given(which=st.sampled_from(["kp", "kv"]), j=st.integers(0, 2), v=bad_number)
def test_design_refuses_a_gain_that_is_not_positive_and_finite(which, j, v):
    gains = [15.0, 15.0, 15.0]
    gains[j] = v
    kw = dict(kp=(15.0,) * 3, kv=(15.0,) * 3, poles=POLES, ts=1e-3)
    kw[which] = tuple(gains)
    with pytest.raises(ValueError, match=rf"{which} = .*positive finite"):
        design(**kw)


@pytest.mark.parametrize("ts", [0.0, -1e-3, np.nan, np.inf, "0.001", True, None])
def test_design_refuses_a_sample_time_that_is_not_positive_and_finite(ts):
    with pytest.raises(ValueError, match="sample time ts = .* positive finite"):
        design((15.0,) * 3, (15.0,) * 3, POLES, ts)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(kp=(15.0, 15.0)), "kp = .* 3 gains"),
        (dict(kv=15.0), "kv = .* 3 gains"),
        (dict(poles=(-60.0, -60.0, -200.0)), "poles = .* must be a Poles"),
        (dict(method="bilinear"), "method = 'bilinear'"),
    ],
)
def test_design_refuses_other_bad_arguments(kw, match):
    base = dict(kp=(15.0,) * 3, kv=(15.0,) * 3, poles=POLES, ts=1e-3)
    base.update(kw)
    with pytest.raises(ValueError, match=match):
        design(**base)


# --------------------------------------------------------------------------- trajectory sampling


@pytest.fixture(scope="module")
def trajectories():
    """The chapter's plan (a forward via piece first) and one whose lines all run a speed profile."""
    task = mk3s_gym.experiment_task()
    chapter = plan(task.planner_input())
    profiled = plan(PlannerInput(CHAPTER, 0.15, (0.008, 0.008), (0.3,) * 3, 1e-3))
    assert profiled.pieces[0].label == "profile"
    return (chapter, profiled)


def reference_sample(traj, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """The compiled sampler called directly (no checks) at sorted times ``t``."""
    n = t.size
    q, qd, qdd, p, v = (np.empty((n, 3)) for _ in range(5))
    idx = np.empty(n, dtype=np.int64)
    bad = kernels.sample_pieces(np.ascontiguousarray(t), *traj._packed, traj.duration, traj.end_q, traj.end_p,
                                np.asarray(traj.arm.links, dtype=float), q, qd, qdd, p, v, idx, True)  # fmt: skip
    assert bad == -1
    return q, qd, qdd, p, np.sqrt(np.einsum("ni,ni->n", v, v)), idx


@SETTINGS
@given(which=st.integers(0, 1), t=st.floats(-1e6, 0.0, exclude_max=True), shuffle=st.booleans())
def test_times_before_the_start_hold_the_start_at_rest(trajectories, which, t, shuffle):
    traj = trajectories[which]
    start = traj.sample(0.0)
    s = traj.sample(t)
    assert np.array_equal(s.t, [t])
    assert np.array_equal(s.q, start.q) and np.array_equal(s.p, start.p)
    assert not s.qd.any() and not s.qdd.any() and not s.speed.any()
    assert s.piece.tolist() == [0]
    # Among other times, sorted or not: the early ones hold the start, the others are unchanged.
    times = np.array([t, 0.0, 0.5 * traj.duration, t / 2, traj.duration + 1.0])
    if not shuffle:
        times.sort()
    s = traj.sample(times)
    early = times < 0.0
    assert np.array_equal(s.t, times)
    assert np.array_equal(s.q[early], np.tile(start.q, (early.sum(), 1)))
    assert np.array_equal(s.p[early], np.tile(start.p, (early.sum(), 1)))
    assert not s.qd[early].any() and not s.qdd[early].any() and not s.speed[early].any()
    later = traj.sample(times[~early])
    for name in ("q", "qd", "qdd", "p", "speed", "piece"):
        assert np.array_equal(getattr(s, name)[~early], getattr(later, name))
    # positions() holds the start too (sorted times only).
    q, p = traj.positions(np.sort(times))
    k = int(early.sum())
    assert np.array_equal(q[:k], np.tile(start.q, (k, 1))) and np.array_equal(p[:k], np.tile(start.p, (k, 1)))


@SETTINGS
@given(which=st.integers(0, 1), seed=st.integers(0, 2**31 - 1), n=st.integers(1, 60))
def test_valid_times_give_the_samplers_numbers_bit_for_bit(trajectories, which, seed, n):
    """Times in [0, duration] and past the end: sorted, the compiled pass's numbers exactly; shuffled,
    the same samples (the per-piece path) in the given order."""
    traj = trajectories[which]
    rng = np.random.default_rng(seed)
    t = np.sort(np.concatenate([rng.uniform(0.0, traj.duration * 1.2, n), [0.0, traj.duration]]))
    s = traj.sample(t)
    for got, want in zip((s.q, s.qd, s.qdd, s.p, s.speed, s.piece), reference_sample(traj, t)):
        assert np.array_equal(got, want)
    q, p = traj.positions(t)
    assert np.array_equal(q, s.q) and np.array_equal(p, s.p)
    perm = rng.permutation(t.size)
    u = traj.sample(t[perm])
    if t.size > 1 and not np.all(np.diff(t[perm]) >= 0):
        for name in ("q", "qd", "qdd", "p", "speed"):
            np.testing.assert_allclose(getattr(u, name), getattr(s, name)[perm], rtol=1e-12, atol=1e-12)
        assert np.array_equal(u.piece, s.piece[perm])
    assert np.array_equal(traj.sample(float(t[-1])).q, s.q[-1:])


@SETTINGS
@given(which=st.integers(0, 1), v=bad_value, k=st.integers(0, 4), sorted_=st.booleans())
def test_non_finite_times_are_refused(trajectories, which, v, k, sorted_):
    traj = trajectories[which]
    t = np.linspace(0.0, traj.duration, 5) if sorted_ else np.array([3.0, 0.0, 1.0, 5.0, 2.0])
    t[k] = v
    with pytest.raises(ValueError, match=r"t must be finite"):
        traj.sample(t)
    with pytest.raises(ValueError, match=r"t must be finite"):
        traj.sample(v)
    with pytest.raises(ValueError, match=r"t must be finite"):
        traj.positions(np.array([v]))
    if sorted_ or v != np.inf:  # a shuffled array is refused as unsorted or as not finite
        with pytest.raises(ValueError, match=r"t must be finite|sorted"):
            traj.positions(t)


@pytest.mark.parametrize("shape", [(2, 2), (1, 1), (3, 1, 2)])
def test_times_with_more_than_one_dimension_are_refused(trajectories, shape):
    with pytest.raises(ValueError, match=r"t must be a scalar or a 1-D array"):
        trajectories[0].sample(np.zeros(shape))


def test_the_audit_cases_of_sampling_are_refused_or_held(trajectories):
    traj = trajectories[0]
    s = traj.sample(-0.1)
    assert np.array_equal(s.p, traj.sample(0.0).p) and not s.qd.any()
    for t in (np.nan, -np.inf, np.array([0.1, np.nan, 0.2])):
        with pytest.raises(ValueError, match="t must be finite"):
            traj.sample(t)


# --------------------------------------------------------------------------- planner input


@pytest.fixture(scope="module")
def planner_input():
    return mk3s_gym.experiment_task().planner_input()


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(via_spacing=1e-9), "via_spacing = 1e-09 m is too fine"),
        (dict(via_spacing=0.54 / MAX_VIA_POINTS / 2), "via_spacing = .* too fine"),
        (dict(tolerance_margin="0.2"), "tolerance_margin = '0.2' must be a number"),
        (dict(tolerance_margin=True), "tolerance_margin = True must be a number"),
        (dict(tolerance_margin=np.nan), "tolerance_margin = nan must lie in"),
        (dict(corner_velocity=0.01), "corner_velocity = 0.01 must be a sequence"),
        (dict(corner_velocity="0.01"), "corner_velocity = '0.01' must be a sequence"),
        (dict(corner_velocity=("0.01", "0.01")), r"corner_velocity\[0\] = '0.01' must be a number"),
        (dict(corner_velocity=(0.01, True)), r"corner_velocity\[1\] = True must be a number"),
        (dict(corner_velocity=(1e-300, 0.01)), r"corner_velocity\[0\] = 1e-300 m/s is too slow"),
        (dict(corner_velocity=(0.01, np.nan)), r"corner_velocity\[1\] = nan"),
        (dict(accel_limit=0.7), "accel_limit must hold 3 values"),
        (dict(ts=10.0), r"ts = 10.0 s is out of range; give a sample time in \(0, 1\] s"),
        (dict(ts="0.001"), "ts = '0.001' must be a number"),
        (dict(rated_velocity=True), "rated_velocity = True must be a number"),
        (dict(via_spacing="1e-3"), "via_spacing = '1e-3' must be a number"),
    ],
)
def test_bad_planner_input_is_refused_with_a_value_error(planner_input, kw, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(planner_input, **kw)


def test_the_bounds_named_in_the_messages_pass(planner_input):
    """A message's bound, read back, is accepted: the slowest corner speed and the finest via spacing."""
    for kw in (dict(corner_velocity=(1e-300, 0.01)), dict(via_spacing=1e-9)):
        with pytest.raises(ValueError) as exc:
            dataclasses.replace(planner_input, **kw)
        low = float(re.search(r"give at least ([0-9.e+-]+) m", str(exc.value)).group(1))
        key = next(iter(kw))
        value = (low, 0.01) if key == "corner_velocity" else low
        dataclasses.replace(planner_input, **{key: value})
    top = 1.0  # config.TASK_MAXIMA's sample time
    assert dataclasses.replace(planner_input, ts=top).ts == top


def test_the_packages_own_ranges_still_plan(planner_input):
    """RandomPath-v1's sample times (0.5-2 ms) and corner speeds down to 0.2 % of v_r, and a
    finer grid than the default, are accepted; the chapter's plan is unchanged by the checks."""
    vr = planner_input.rated_velocity
    for ts in (0.5e-3, 2e-3):
        assert plan(dataclasses.replace(planner_input, ts=ts)).duration > 0
    slow = dataclasses.replace(planner_input, corner_velocity=(0.002 * vr, 0.002 * vr))
    assert plan(slow).duration > plan(planner_input).duration
    assert MIN_CORNER_VELOCITY_FRACTION * 1e6 <= 0.002  # far below the package's own floor
    dataclasses.replace(planner_input, corner_velocity=(0.002 * vr * 2.0**-20,) * 2)  # a fallback's halvings
    assert plan(dataclasses.replace(planner_input, via_spacing=1e-5)).duration > 0
    same = plan(dataclasses.replace(planner_input)).sampled()
    ref = plan(planner_input).sampled()
    assert np.array_equal(same.q, ref.q) and np.array_equal(same.t, ref.t)


# --------------------------------------------------------------------------- arm


@SETTINGS
@given(k=not3, lead=st.lists(st.integers(1, 3), max_size=2))
def test_kinematics_refuse_a_trailing_axis_other_than_3(k, lead):
    arm = ArmParams()
    q = np.zeros((*lead, k))
    with pytest.raises(ValueError, match="trailing axis of 3"):
        fk(q, arm)
    with pytest.raises(ValueError, match="trailing axis of 3"):
        jacobian(q, arm)
    with pytest.raises(ValueError, match="trailing axis of 3"):
        jdot_qd(q, q, arm)
    with pytest.raises(ValueError, match=r"qd \(rad/s\) must have a trailing axis of 3"):
        jdot_qd(np.zeros((*lead, 3)), q, arm)


@SETTINGS
@given(q=st.lists(joint3, min_size=1, max_size=5).map(np.array))
def test_valid_joint_angles_give_the_formulas_numbers_bit_for_bit(q):
    """fk and jacobian of eqs. (1)-(2), written out here on the same numpy operations."""
    arm = ArmParams()
    L1, L2, L3 = arm.links
    s1, c1, s2, c2 = np.sin(q[:, 0]), np.cos(q[:, 0]), np.sin(q[:, 1]), np.cos(q[:, 1])
    s23, c23 = np.sin(q[:, 1] + q[:, 2]), np.cos(q[:, 1] + q[:, 2])
    R = L1 + L2 * s2 + L3 * s23
    Z = L2 * c2 + L3 * c23
    assert np.array_equal(fk(q, arm), np.stack((R * c1, R * s1, Z), axis=-1))
    J = jacobian(q, arm)
    assert np.array_equal(J[:, 0, 0], -s1 * R) and np.array_equal(J[:, 2, 2], -L3 * s23)
    assert np.array_equal(fk(q[0], arm), fk(q[:1], arm)[0])


@SETTINGS
@given(
    d=st.floats(-4.0, 4.0),
    phi=st.floats(-3.0, 3.0),
    psi=st.floats(-1.5, 1.5),
    links=st.sampled_from([(0.1, 0.25, 0.25), (0.1, 0.3, 0.2), (0.05, 0.2, 0.35)]),
    outer=st.booleans(),
)
def test_unreachable_messages_never_give_a_negative_distance(d, phi, psi, links, outer):
    """Points within a few ulp of either workspace boundary: where ik refuses one, its message
    gives a distance >= 0 or says the point is at the boundary within rounding."""
    arm = ArmParams(links=links)
    L1, L2, L3 = links
    bound = L2 + L3 if outer else abs(L2 - L3)
    # cos(theta3) rounds to -1 within ~1e-9 m of the shoulder when L2 = L3, within ~1e-16 m otherwise.
    dist = abs(d) * 1e-9 + 1e-12 if bound == 0.0 else bound + d * 1e-16
    r, z = dist * np.cos(psi), dist * np.sin(psi)
    p = np.array([(L1 + r) * np.cos(phi), (L1 + r) * np.sin(phi), z])
    try:
        ik(p, arm)
    except ValueError as exc:
        msg = str(exc)
        assert "it is -" not in msg, msg
        m = re.search(r"it is ([0-9.e+-]+) m (beyond|inside)", msg)
        assert m is not None or "boundary (within rounding)" in msg, msg
        if m is not None:
            assert float(m.group(1)) > 0.0, msg


def test_the_audit_case_of_the_inner_boundary_is_said_honestly():
    with pytest.raises(ValueError, match=r"at the inner workspace boundary \(within rounding\)") as exc:
        ik(np.array([0.1 + 1e-9, 0.0, 0.0]), ArmParams())
    assert "-1e-09" not in str(exc.value)
    with pytest.raises(ValueError, match=r"0\.15 m beyond the workspace"):  # far outside: unchanged
        ik(np.array([0.75, 0.0, 0.0]), ArmParams())


def test_solve3_names_a_singular_system():
    J = np.stack([np.eye(3), np.zeros((3, 3)), np.eye(3)])
    with pytest.raises(ValueError, match=r"J at index \(1,\) = .* is singular"):
        solve3(J, np.ones((3, 3)))
    with pytest.raises(ValueError, match=r"J = .* is singular"):
        solve3(np.zeros((3, 3)), np.ones(3))
    x = solve3(np.diag([2.0, 4.0, 8.0]), np.ones(3))
    assert np.array_equal(x, [0.5, 0.25, 0.125])


# --------------------------------------------------------------------------- docstrings


def test_docstrings_say_what_the_code_does(trajectories):
    labels = {lab for traj in trajectories for lab in traj.sample(0.0).piece_labels}
    assert "profile" in labels
    doc = TrajectorySample.__doc__
    for lab in labels:
        assert f"``{re.sub(r'-[0-9]+$', '-k', lab)}``" in doc, lab
    method_doc = DiscreteCompensator.__doc__.split("method : str", 1)[1]
    assert "tustin" in method_doc and "closed form" in method_doc
    assert "saves the python-control design" not in pipeline.run_proposed.__doc__
