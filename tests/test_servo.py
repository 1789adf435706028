"""Tests for mk3s_gym.servo: the saturating P/velocity-loop joint servo (eq. 4, ERRATA §1).

Independent references: python-control (exact ZOH discretisation of the linear
loop G = Kp Kv / (s^2 + Kv s + Kp Kv)) and scipy's solve_ivp for the
saturating law thdd = sat(Kv (Kp (u - th) - thd)).
"""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from mk3s_gym import servo as servo_mod
from mk3s_gym.servo import ServoParams, ServoResponse, simulate

SETTINGS = settings(max_examples=25, deadline=None, derandomize=True, database=None)

gain = st.floats(3.0, 40.0)
gains3 = st.tuples(gain, gain, gain)
sample_times = st.sampled_from([5e-4, 1e-3, 2e-3])


def smooth_input(n: int, ts: float, amp, freq, phase, offset) -> np.ndarray:
    """Per joint: offset + sum of two small sinusoids, sampled at ts (rad), shape (n, 3)."""
    t = np.arange(n)[:, None] * ts
    u = np.asarray(offset)[None, :] + np.zeros((n, 3))
    for a, w, ph in zip(amp, freq, phase):
        u = u + np.asarray(a)[None, :] * np.sin(np.asarray(w)[None, :] * t + np.asarray(ph)[None, :])
    return u


def linear_ss(kp: float, kv: float) -> control.StateSpace:
    """The linear loop in physical coordinates x = (th, thd): y = x."""
    A = [[0.0, 1.0], [-kp * kv, -kv]]
    B = [[0.0], [kp * kv]]
    return control.ss(A, B, np.eye(2), np.zeros((2, 1)))


triples = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))
inputs = st.fixed_dictionaries(
    {
        "amp": st.tuples(st.tuples(*(st.floats(0.0, 0.02),) * 3), st.tuples(*(st.floats(0.0, 0.01),) * 3)),
        "freq": st.tuples(st.tuples(*(st.floats(0.2, 3.0),) * 3), st.tuples(*(st.floats(0.2, 3.0),) * 3)),
        "phase": st.tuples(triples, triples),
        "offset": triples,
    }
)


# --------------------------------------------------------------------------- linear region vs python-control


@SETTINGS
@given(kp=gains3, kv=gains3, ts=sample_times, inp=inputs, n=st.integers(50, 1500))
def test_unsaturated_response_matches_python_control_zoh(kp, kv, ts, inp, n):
    """While nothing saturates, th is G's response to the held input, sampled exactly."""
    servo = ServoParams(kp=kp, kv=kv, accel_limit=(50.0, 50.0, 50.0), ts=ts)
    u = smooth_input(n, ts, **inp)
    res = simulate(u, servo)  # at rest at u[0]
    assert not res.saturated.any()
    assert np.all(np.abs(res.z) <= 50.0)
    np.testing.assert_array_equal(res.th[0], u[0])
    np.testing.assert_array_equal(res.thd[0], 0.0)
    T = np.arange(n) * ts
    for j in range(3):
        G = control.tf([kp[j] * kv[j]], [1.0, kv[j], kp[j] * kv[j]])
        Gd = control.sample_system(G, ts, "zoh")
        # At rest at u[0] = the steady state of G (unit DC gain): shift by u[0], start from zero.
        y = control.forced_response(Gd, T, u[:, j] - u[0, j]).outputs + u[0, j]
        assert np.max(np.abs(res.th[:, j] - y)) <= 1e-6
    np.testing.assert_array_equal(res.thdd, res.z)  # unsaturated: acceleration = command
    kp_, kv_ = np.array(kp), np.array(kv)
    np.testing.assert_allclose(
        res.z_end[:-1], kv_ * (kp_ * (u[:-1] - res.th[1:]) - res.thd[1:]), rtol=1e-12, atol=1e-12
    )


@SETTINGS
@given(
    kp=gains3,
    kv=gains3,
    inp=inputs,
    th0=st.tuples(*(st.floats(-0.001, 0.001),) * 3),
    thd0=st.tuples(*(st.floats(-0.01, 0.01),) * 3),
)
def test_unsaturated_states_match_python_control_from_initial_state(kp, kv, inp, th0, thd0):
    """Angle and velocity from an arbitrary (small) initial state, via a state-space realisation."""
    ts, n = 1e-3, 800
    servo = ServoParams(kp=kp, kv=kv, accel_limit=(50.0, 50.0, 50.0), ts=ts)
    u = smooth_input(n, ts, **inp)
    th0 = u[0] + np.array(th0)
    res = simulate(u, servo, th0=th0, thd0=np.array(thd0))
    assert not res.saturated.any()
    np.testing.assert_array_equal(res.th[0], th0)
    np.testing.assert_array_equal(res.thd[0], thd0)
    T = np.arange(n) * ts
    for j in range(3):
        sysd = control.sample_system(linear_ss(kp[j], kv[j]), ts, "zoh")
        out = control.forced_response(sysd, T, u[:, j], X0=[th0[j], thd0[j]]).outputs
        assert np.max(np.abs(res.th[:, j] - out[0])) <= 1e-6
        assert np.max(np.abs(res.thd[:, j] - out[1])) <= 1e-5


def test_chapter_servo_small_motion_matches_continuous_g_with_held_input():
    """Continuous G integrated by python-control one period at a time with u held constant.

    (python-control 0.10 refuses a time grid with repeated instants, so the held input is
    realised by chaining forced_response over each period [t_k, t_k+1] with U = u[k] at both
    ends, which its linear interpolation keeps constant.)
    """
    servo = ServoParams()  # Kp = Kv = 15, limit 0.72 rad/s^2, ts = 1 ms
    n, ts = 300, servo.ts
    t = np.arange(n) * ts
    u = np.column_stack([1e-3 * np.sin(2.0 * t), 5e-4 * (1 - np.cos(3.0 * t)), np.full(n, 0.2)])
    res = simulate(u, servo)
    assert not res.saturated.any()
    Gss = control.tf2ss(control.tf([225.0], [1.0, 15.0, 225.0]))
    for j in range(3):
        x = np.zeros(Gss.nstates)  # at rest at u[0]: work with deviations from u[0]
        y = np.empty(n)
        for k in range(n):
            y[k] = (np.asarray(Gss.C) @ x)[0] + u[0, j]
            r = control.forced_response(Gss, [0.0, ts], [u[k, j] - u[0, j]] * 2, X0=x, return_x=True)
            x = r.states[:, -1]
        assert np.max(np.abs(res.th[:, j] - y)) <= 1e-6


@SETTINGS
@given(kp=gain, kv=gain, h=st.sampled_from([2.5e-5, 5e-5, 1e-4, 5e-4, 1e-3, 2e-3, 1e-2]))
def test_transition_matches_scipy_expm(kp, kv, h):
    """The compiled ZOH transition (servo.expm) equals scipy.linalg.expm of the augmented matrix."""
    M = np.zeros((3, 3))
    M[:2, :2] = np.array([[0.0, 1.0], [-kp * kv, -kv]]) * h
    M[:2, 2] = np.array([0.0, kp * kv]) * h
    E = scipy.linalg.expm(M)
    np.testing.assert_allclose(servo_mod.expm(M), E, rtol=1e-13, atol=1e-15)
    Ad, Bd = servo_mod.zoh_transition(kp, kv, h)
    np.testing.assert_allclose(Ad, E[:2, :2], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(Bd, E[:2, 2], rtol=1e-13, atol=1e-15)


# --------------------------------------------------------------------------- saturation


def test_big_step_saturates_and_respects_the_limit():
    servo = ServoParams()
    lim, ts = 0.72, servo.ts
    u = np.zeros((3000, 3))
    u[1:] = [1.0, -0.5, 0.0]  # step after the first period; joint 3 stays at rest
    res = simulate(u, servo)
    assert res.saturated.any()
    assert res.saturated[1]  # the step's first period: |z| = Kv Kp 1 rad >> limit
    assert not res.saturated[0]
    assert np.all(np.abs(res.thdd) <= lim)
    np.testing.assert_array_equal(res.thdd, np.clip(res.z, -lim, lim))
    dv = np.abs(np.diff(res.thd, axis=0))
    assert np.all(dv <= lim * ts * (1 + 1e-9) + 1e-15)
    # A command beyond the limit at the start of a period always raises that period's flag.
    over = np.any(np.abs(res.z) > lim * (1 + 1e-9), axis=1)
    assert np.all(res.saturated[over])
    # Joint 3 never moves.
    np.testing.assert_array_equal(res.th[:, 2], 0.0)
    # Fully saturated periods (command beyond the limit, same sign, at both ends) are constant
    # acceleration motion, integrated exactly.
    z0 = res.z[:-1, 0]
    z1 = res.z[1:, 0]
    full = (np.abs(z0) > 2 * lim) & (np.abs(z1) > 2 * lim) & (np.sign(z0) == np.sign(z1))
    assert full.sum() > 100
    a = lim * np.sign(z0[full])
    th, thd = res.th[:-1, 0][full], res.thd[:-1, 0][full]
    np.testing.assert_allclose(res.th[1:, 0][full], th + thd * ts + 0.5 * a * ts**2, atol=1e-12)
    np.testing.assert_allclose(res.thd[1:, 0][full], thd + a * ts, atol=1e-12)


def test_velocity_change_when_command_crosses_limit_inside_a_substep():
    """Command z0 = 0.7199 rad/s^2, just under the 0.72 limit, rising ~0.2 rad/s^2 per period."""
    servo = ServoParams()  # Kp = Kv = 15, limit 0.72, ts = 1 ms
    lim, ts = 0.72, servo.ts
    thd0 = -1.0
    th0 = (1.0 - 0.7199 / 15.0) / 15.0  # z0 = Kv (Kp (0 - th0) - thd0) = 0.7199
    res = simulate(np.zeros((3, 3)), servo, th0=np.full(3, th0), thd0=np.full(3, thd0))
    assert res.z[0, 0] == pytest.approx(0.7199, rel=1e-9)
    assert res.z[1, 0] > lim and res.saturated[0]

    # The exact solution obeys the bound (independent check of the premise).
    def rhs(_t, x):
        return [x[1], np.clip(225.0 * (0.0 - x[0]) - 15.0 * x[1], -lim, lim)]

    sol = solve_ivp(rhs, (0.0, ts), [th0, thd0], rtol=1e-12, atol=1e-14, max_step=1e-6)
    assert abs(sol.y[1, -1] - thd0) <= lim * ts
    dv = np.abs(np.diff(res.thd, axis=0))
    assert np.all(dv <= lim * ts * (1 + 1e-9) + 1e-15)


@pytest.mark.parametrize(
    "step, kp, kv, lim, duration",
    [(0.05, 15.0, 15.0, 0.72, 1.5), (0.3, 10.0, 25.0, 2.0, 1.0), (-0.2, 30.0, 8.0, 1.5, 1.0)],
)
def test_saturating_response_matches_ode_solution(step, kp, kv, lim, duration):
    """The saturating law integrated by scipy (tight tolerances) agrees with simulate."""
    ts = 1e-3
    n = int(round(duration / ts)) + 1
    servo = ServoParams(kp=(kp,) * 3, kv=(kv,) * 3, accel_limit=(lim,) * 3, ts=ts)
    u = np.full((n, 3), step)
    res = simulate(u, servo, th0=np.zeros(3), thd0=np.zeros(3))
    assert res.saturated.sum() > 10

    def rhs(_t, x):
        return [x[1], np.clip(kv * (kp * (step - x[0]) - x[1]), -lim, lim)]

    t = np.arange(n) * ts
    sol = solve_ivp(rhs, (0.0, t[-1]), [0.0, 0.0], t_eval=t, rtol=1e-10, atol=1e-12, max_step=2e-4)
    assert sol.success
    assert np.max(np.abs(res.th[:, 0] - sol.y[0])) <= 1e-5
    assert np.max(np.abs(res.thd[:, 0] - sol.y[1])) <= 1e-4


@SETTINGS
@given(kp=gains3, kv=gains3, step=st.tuples(*(st.floats(-2.0, 2.0),) * 3))
def test_huge_limits_never_saturate_and_stay_linear(kp, kv, step):
    ts, n = 1e-3, 1000
    servo = ServoParams(kp=kp, kv=kv, accel_limit=(1e12, 1e12, 1e12), ts=ts)
    u = np.zeros((n, 3))
    u[5:] = step
    res = simulate(u, servo)
    assert not res.saturated.any()
    T = np.arange(n) * ts
    for j in range(3):
        Gd = control.sample_system(control.tf([kp[j] * kv[j]], [1.0, kv[j], kp[j] * kv[j]]), ts, "zoh")
        y = control.forced_response(Gd, T, u[:, j]).outputs
        assert np.max(np.abs(res.th[:, j] - y)) <= 1e-6 * max(1.0, abs(step[j]))


@SETTINGS
@given(
    kp=gains3,
    kv=gains3,
    lim=st.tuples(*(st.floats(0.1, 5.0),) * 3),
    seed=st.integers(0, 2**31),
)
def test_command_formula_and_unsaturated_periods_are_exact_linear_steps(kp, kv, lim, seed):
    """z = Kv (Kp (u - th) - thd) on the returned states; thdd = clip(z); unflagged periods are ZOH steps."""
    ts, n = 1e-3, 1500
    rng = np.random.default_rng(seed)
    servo = ServoParams(kp=kp, kv=kv, accel_limit=lim, ts=ts)
    # Piecewise-constant random steps, some big enough to saturate, some small.
    levels = rng.normal(scale=rng.choice([1e-4, 1e-2, 0.3]), size=(15, 3))
    u = np.repeat(levels, n // 15, axis=0)
    res = simulate(u, servo, th0=u[0] + rng.normal(scale=1e-3, size=3), thd0=rng.normal(scale=1e-3, size=3))
    kp_, kv_, lim_ = np.array(kp), np.array(kv), np.array(lim)
    np.testing.assert_allclose(res.z, kv_ * (kp_ * (u - res.th) - res.thd), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(res.thdd, np.clip(res.z, -lim_, lim_))
    over = np.any(np.abs(res.z) > lim_ * (1 + 1e-9), axis=1)
    assert np.all(res.saturated[over])
    # z_end is the command at the end of each period, on the state the next period starts from
    # (u still held at u[k]); a period whose end command is beyond the limit is flagged too.
    z_end = kv_ * (kp_ * (u[:-1] - res.th[1:]) - res.thd[1:])
    np.testing.assert_allclose(res.z_end[:-1], z_end, rtol=1e-12, atol=1e-12)
    over_end = np.any(np.abs(res.z_end) > lim_ * (1 + 1e-9), axis=1)
    assert np.all(res.saturated[over_end])
    free = ~res.saturated[:-1]
    for j in range(3):
        Ad, Bd = (np.asarray(m) for m in control.ssdata(control.sample_system(linear_ss(kp[j], kv[j]), ts, "zoh"))[:2])
        x = np.column_stack([res.th[:, j], res.thd[:, j]])
        pred = x[:-1] @ Ad.T + u[:-1, j, None] * Bd[:, 0]
        np.testing.assert_allclose(x[1:][free], pred[free], rtol=1e-9, atol=1e-12)
    # Velocity change per period is at most limit * ts (to fp noise), also where the command
    # crosses the limit inside a sub-step.
    dv = np.abs(np.diff(res.thd, axis=0))
    assert np.all(dv <= lim_ * ts * (1 + 1e-9) + 1e-15)


# --------------------------------------------------------------------------- joints are independent


@SETTINGS
@given(kp=gains3, kv=gains3, seed=st.integers(0, 2**31), joint=st.integers(0, 2))
def test_joints_are_independent(kp, kv, seed, joint):
    ts, n = 1e-3, 800
    rng = np.random.default_rng(seed)
    servo = ServoParams(kp=kp, kv=kv, accel_limit=(0.72, 1.0, 2.0), ts=ts)
    u = np.cumsum(rng.normal(scale=0.01, size=(n, 3)), axis=0)
    a = simulate(u, servo)
    u2 = u.copy()
    u2[:, joint] = rng.normal(scale=0.5, size=n)  # a wildly different input on one joint
    b = simulate(u2, servo, th0=u[0], thd0=np.zeros(3))
    others = [j for j in range(3) if j != joint]
    for name in ("th", "thd", "thdd", "z", "z_end"):
        np.testing.assert_array_equal(getattr(a, name)[:, others], getattr(b, name)[:, others])
    # Permuting joints (gains, limits and inputs together) permutes the response.
    perm = rng.permutation(3)
    sp = ServoParams(
        kp=tuple(np.array(kp)[perm]),
        kv=tuple(np.array(kv)[perm]),
        accel_limit=tuple(np.array((0.72, 1.0, 2.0))[perm]),
        ts=ts,
    )
    c = simulate(u[:, perm], sp)
    for name in ("th", "thd", "thdd", "z", "z_end"):
        np.testing.assert_array_equal(getattr(c, name), getattr(a, name)[:, perm])
    np.testing.assert_array_equal(c.saturated, a.saturated)


# --------------------------------------------------------------------------- validation


def test_response_shapes():
    u = np.zeros((7, 3))
    res = simulate(u, ServoParams())
    assert isinstance(res, ServoResponse)
    for name in ("th", "thd", "thdd", "z", "z_end"):
        assert getattr(res, name).shape == (7, 3)
    assert res.saturated.shape == (7,) and res.saturated.dtype == np.bool_


def test_default_params_are_chapter_values():
    s = ServoParams()
    assert s.kp == (15.0, 15.0, 15.0) and s.kv == (15.0, 15.0, 15.0)
    assert s.accel_limit == (0.72, 0.72, 0.72) and s.ts == 1e-3


@pytest.mark.parametrize(
    "u",
    [
        np.zeros(10),
        np.zeros((10, 2)),
        np.zeros((10, 4)),
        np.zeros((0, 3)),
        np.zeros((2, 5, 3)),
        np.array([[0.0, np.nan, 0.0], [0.0, 0.0, 0.0]]),
        np.array([[0.0, 0.0, np.inf]]),
    ],
)
def test_bad_input_raises(u):
    with pytest.raises(ValueError):
        simulate(u, ServoParams())


@pytest.mark.parametrize(
    "kwargs",
    [
        {"kp": (0.0, 15.0, 15.0)},
        {"kp": (15.0, -1.0, 15.0)},
        {"kp": (15.0, 15.0, float("nan"))},
        {"kp": (15.0, 15.0)},
        {"kv": (15.0, 0.0, 15.0)},
        {"kv": (float("nan"), 15.0, 15.0)},
        {"kv": (15.0, 15.0, float("inf"))},
        {"accel_limit": (0.72, 0.72, 0.0)},
        {"accel_limit": (-0.72, 0.72, 0.72)},
        {"accel_limit": (0.72, float("nan"), 0.72)},
        {"ts": 0.0},
        {"ts": -1e-3},
        {"ts": float("nan")},
    ],
)
def test_servo_params_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        ServoParams(**kwargs)
