"""Tests for mk3s_gym.compensator: the feed-forward delay compensator (eq. 16, ERRATA §2).

Independent references: python-control frequency and time responses, numpy
polynomial algebra, scipy/python-control discretisation, and the numbers
ERRATA.md §2 prints for the chapter's values.
"""

from __future__ import annotations

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mk3s_gym.compensator import (
    DiscreteCompensator,
    Poles,
    chapter_coefficients,
    closed_loop_tf,
    compensator_tf,
    design,
    q_coefficient,
)
from mk3s_gym.servo import ServoParams, simulate

SETTINGS = settings(max_examples=40, deadline=None, derandomize=True, database=None)

CHAPTER = Poles(-60.0, -60.0, -200.0)
KP = KV = 15.0

pole = st.floats(-500.0, -1.0)
poles_st = st.builds(Poles, pole, pole, pole)
gain = st.floats(1.0, 100.0)
W = np.logspace(-2, 4, 200)


def plant(kp: float, kv: float):
    """G(s) = Kp Kv / (s^2 + Kv s + Kp Kv), the servo's linear part (eq. 4, ERRATA §1)."""
    return control.tf([kp * kv], [1.0, kv, kp * kv])


def freq(sys, w):
    return np.asarray(sys(1j * np.asarray(w)), dtype=complex).ravel()


def noise_gain(den, n: int) -> float:
    """sum_k |h_k| over n samples for h the impulse response of 1 / den(z^-1) (direct recursion)."""
    a = np.asarray(den, dtype=float) / den[0]
    h = np.zeros(n)
    for k in range(n):
        acc = 1.0 if k == 0 else 0.0
        for i in range(1, min(k, len(a) - 1) + 1):
            acc -= a[i] * h[k - i]
        h[k] = acc
    return float(np.abs(h).sum())


def freq_z(sysd, z):
    """A discrete python-control system evaluated at the points z of the complex plane."""
    return np.asarray(sysd(np.asarray(z)), dtype=complex).ravel()


# --------------------------------------------------------------------------- Poles


def test_poles_default_and_repeated_values():
    assert Poles().as_tuple() == (-60.0, -60.0, -200.0)
    assert Poles(-5, -5, -5).as_tuple() == (-5.0, -5.0, -5.0)
    assert Poles(np.float64(-1.5), -2, -3).as_tuple() == (-1.5, -2.0, -3.0)


@pytest.mark.parametrize(
    "args",
    [
        (0.0, -60.0, -200.0),
        (-60.0, 10.0, -200.0),
        (-60.0, -60.0, 0.0),
        (float("nan"), -60.0, -200.0),
        (-60.0, float("-inf"), -200.0),
        ("-60", -60.0, -200.0),
        (None, -60.0, -200.0),
        (-60.0, -60.0, complex(-200.0, 1.0)),
        (True, -60.0, -200.0),
        ([-60.0], -60.0, -200.0),
    ],
)
def test_poles_rejects_bad_values(args):
    with pytest.raises(ValueError):
        Poles(*args)


# --------------------------------------------------------------------------- chapter numbers (ERRATA §2)


def test_chapter_coefficients_match_errata():
    a0, a1, a2, a3 = chapter_coefficients(KP, KV, CHAPTER)
    assert a0 == pytest.approx(720000.0, abs=0.5)
    assert a1 == pytest.approx(71025.0, abs=0.5)
    assert a2 == pytest.approx(4735.0, abs=0.5)
    assert round(a3, 2) == 102.33


@SETTINGS
@given(kp=gain, kv=gain, poles=poles_st)
def test_coefficients_are_g_inverse_times_t(kp, kv, poles):
    """a3 s^3 + ... + a0 = (Q s - mu1 mu2 gamma)(s^2 + Kv s + Kp Kv) / (Kp Kv), by numpy polymul."""
    m1, m2, g = poles.as_tuple()
    Q = (kv + g) * (m1 + m2) + kv**2 + m1 * m2 + kv * g
    assert q_coefficient(kv, poles) == pytest.approx(Q, rel=1e-12, abs=1e-9 * (abs(kv) + abs(g)) ** 2)
    expected = np.polymul([Q, -m1 * m2 * g], [1.0, kv, kp * kv]) / (kp * kv)
    a0, a1, a2, a3 = chapter_coefficients(kp, kv, poles)
    scale = np.abs(expected).max()
    np.testing.assert_allclose([a3, a2, a1, a0], expected, rtol=1e-10, atol=1e-12 * scale)


@SETTINGS
@given(kp=gain, kv=gain, poles=poles_st)
def test_compensated_plant_equals_t(kp, kv, poles):
    """C(s) G(s) = T(s): frequency responses agree to 1e-9 relative on a log grid."""
    CG = compensator_tf(kp, kv, poles) * plant(kp, kv)
    T = closed_loop_tf(kv, poles)
    cg, t = freq(CG, W), freq(T, W)
    rel = np.abs(cg - t) / np.abs(t)
    assert rel.max() <= 1e-9


def test_compensated_gain_near_one_at_low_frequency_for_chapter_poles():
    CG = compensator_tf(KP, KV, CHAPTER) * plant(KP, KV)
    w = np.linspace(0.0, 9.9, 199)[1:]
    mag = np.abs(freq(CG, w))
    # Within 2 % of 1 up to 9.9 rad/s.  At 10 rad/s itself |CG| = 1.0202 (ERRATA prints 1.020):
    # 2.02 %, just past the 2 % of the issue; the crossing is at about 9.94 rad/s.
    assert np.all(np.abs(mag - 1.0) <= 0.02)
    assert np.all(np.diff(mag) > 0)  # the gain rises monotonically over the band
    m1, m5, m10 = np.abs(freq(CG, [1.0, 5.0, 10.0]))
    assert round(m1, 4) == 1.0002
    assert round(m5, 4) == 1.0054
    assert round(m10, 3) == 1.020
    assert 0.020 < m10 - 1.0 < 0.0205
    # The plant alone is far from unity there: the compensator matters.
    assert abs(np.abs(freq(plant(KP, KV), [10.0]))[0] - 1.0) > 0.1


@SETTINGS
@given(kp=gain, kv=gain, poles=poles_st)
def test_unit_dc_gain(kp, kv, poles):
    assert control.dcgain(closed_loop_tf(kv, poles)) == pytest.approx(1.0, rel=1e-12)
    assert control.dcgain(compensator_tf(kp, kv, poles)) == pytest.approx(1.0, rel=1e-12)
    assert abs(freq(closed_loop_tf(kv, poles), [0.0])[0] - 1.0) <= 1e-12


@SETTINGS
@given(kv=gain, poles=poles_st)
def test_t_zero_and_poles(kv, poles):
    T = closed_loop_tf(kv, poles)
    m1, m2, g = poles.as_tuple()
    Q = q_coefficient(kv, poles)
    z = T.zeros()
    if abs(Q) > 1e-6 * abs(m1 * m2 * g):
        assert len(z) == 1
        assert np.real(z[0]) == pytest.approx(m1 * m2 * g / Q, rel=1e-9)
    np.testing.assert_allclose(np.sort(np.real(T.poles())), np.sort([m1, m2, g]), rtol=1e-4)


def test_t_zero_for_chapter_poles():
    z = closed_loop_tf(KV, CHAPTER).zeros()
    assert len(z) == 1 and round(float(np.real(z[0])), 1) == -31.3


def test_ramp_lag_with_and_without_compensator():
    """ERRATA §2: ramp lag 6.35 ms with the compensator, 1/Kp = 66.7 ms without."""
    t = np.linspace(0.0, 3.0, 30001)
    y_t = control.forced_response(closed_loop_tf(KV, CHAPTER), t, t).outputs
    y_g = control.forced_response(plant(KP, KV), t, t).outputs
    lag_t = t[-1] - y_t[-1]
    lag_g = t[-1] - y_g[-1]
    assert round(lag_t * 1e3, 2) == 6.35
    assert round(lag_g * 1e3, 1) == 66.7
    assert lag_g == pytest.approx(1.0 / KP, rel=1e-5)


# --------------------------------------------------------------------------- discrete filter

gains3 = st.tuples(st.floats(5.0, 40.0), st.floats(5.0, 40.0), st.floats(5.0, 40.0))
slow_poles = st.builds(Poles, st.floats(-200.0, -5.0), st.floats(-200.0, -5.0), st.floats(-400.0, -5.0))
sample_times = st.sampled_from([5e-4, 1e-3, 2e-3])


@SETTINGS
@given(kp=gains3, kv=gains3, poles=slow_poles, ts=sample_times)
def test_discrete_filter_structure_and_unit_dc_gain(kp, kv, poles, ts):
    d = design(kp, kv, poles, ts)
    assert isinstance(d, DiscreteCompensator)
    assert d.num.shape == (3, 4) and d.den.shape == (3, 4)
    np.testing.assert_array_equal(d.den[:, 0], 1.0)
    # DC gain sum(num) / sum(den) = 1.  Slow designs have every pole and zero near z = 1, so
    # both sums are tiny differences of O(1) coefficients: allow a few ulp of the coefficients,
    # relative to the sums (about 1e-8 for poles at -5 1/s and ts = 0.5 ms).
    eps = np.finfo(float).eps
    for j in range(3):
        sn, sd = d.num[j].sum(), d.den[j].sum()
        cond = np.abs(d.num[j]).sum() / abs(sn) + np.abs(d.den[j]).sum() / abs(sd)
        assert abs(sn / sd - 1.0) <= 1e-13 + 16 * eps * cond
    # Stable: the discrete poles lie inside the unit circle.
    for j in range(3):
        assert np.all(np.abs(np.roots(d.den[j])) < 1.0)


@SETTINGS
@given(
    kp=gains3,
    kv=gains3,
    poles=slow_poles,
    ts=sample_times,
    c=st.tuples(*(st.floats(-3.0, 3.0),) * 3),
)
def test_apply_constant_gives_constant(kp, kv, poles, ts, c):
    """Steady-state start: a constant trajectory passes through with no transient.

    Without the steady-state start the first output would be about a3 * c (a3 ~ 1 .. 100).
    """
    d = design(kp, kv, poles, ts)
    q = np.tile(np.array(c), (500, 1))
    u = d.apply(q)
    assert u.shape == q.shape
    np.testing.assert_allclose(u, q, rtol=1e-12, atol=1e-14)


def test_apply_constant_gives_constant_for_chapter_design():
    d = design((KP,) * 3, (KV,) * 3, CHAPTER, 1e-3)
    q = np.tile([0.37, -1.2, 2.5], (2000, 1))
    # Without the steady-state start u[0] would be about a3 q[0] ~ 100 q[0].
    np.testing.assert_allclose(d.apply(q), q, rtol=1e-9, atol=1e-14)


def test_apply_constant_is_exact_for_a_slow_design():
    d = design((5.0,) * 3, (40.0,) * 3, Poles(-5.0, -5.0, -5.0), 5e-4)
    q = np.tile([0.37, -1.2, 2.5], (300, 1))
    u = d.apply(q)
    assert np.all(np.abs(u - q) <= 4 * np.finfo(float).eps * np.abs(q))


@SETTINGS
@given(
    kp=gains3,
    kv=gains3,
    poles=slow_poles,
    ts=sample_times,
    seed=st.integers(0, 2**31),
    start=st.tuples(*(st.floats(-2.0, 2.0),) * 3),
)
def test_apply_matches_python_control_forced_response(kp, kv, poles, ts, seed, start):
    """apply() = forced_response of the Tustin-discretised C, started in steady state at q[0].

    By linearity and unit DC gain, the steady state at q[0] corresponds to the zero state for
    the deviation q - q[0].
    """
    n = 400
    rng = np.random.default_rng(seed)
    q = np.array(start) + np.cumsum(rng.normal(scale=1e-3, size=(n, 3)), axis=0)
    q[0] = start
    d = design(kp, kv, poles, ts, method="tustin")
    u = d.apply(q)
    T = np.arange(n) * ts
    # The response to the constant q[0] (q[0] itself, up to the start-state rounding tested
    # above) separates the steady-state start from the filter's dynamics.
    u_const = d.apply(np.tile(q[0], (n, 1)))
    for j in range(3):
        Cd = control.sample_system(compensator_tf(kp[j], kv[j], poles), ts, "tustin")
        y = control.forced_response(Cd, T, q[:, j] - q[0, j]).outputs
        # Round-off scale of a direct-form IIR filter: the input scaled by sum|num| and by the
        # noise gain of 1/den (the l1 norm of its impulse response), which grows as the poles
        # approach z = 1.  Both implementations round (and their coefficients differ by a few
        # ulp), so allow ~1000 ulp of that scale: ~1e-10 for the chapter's design.
        scale = np.abs(q[:, j] - q[0, j]).max() * np.abs(d.num[j]).sum() * noise_gain(d.den[j], n)
        tol = 1e-12 + 1024 * np.finfo(float).eps * scale
        np.testing.assert_allclose(u[:, j] - u_const[:, j], y, atol=tol)
        np.testing.assert_allclose(u[:, j], y + q[0, j], rtol=1e-5, atol=tol)


def test_apply_from_zero_matches_forced_response_from_zero_state():
    ts, n = 1e-3, 600
    t = np.arange(n) * ts
    q = np.column_stack([0.2 * t**2, np.sin(3 * t) * t, 1 - np.cos(5 * t)])
    d = design((15.0, 20.0, 10.0), (15.0, 12.0, 30.0), CHAPTER, ts)
    u = d.apply(q)
    for j, (kp, kv) in enumerate(zip((15.0, 20.0, 10.0), (15.0, 12.0, 30.0))):
        Cd = control.sample_system(compensator_tf(kp, kv, CHAPTER), ts, "tustin")
        y = control.forced_response(Cd, t, q[:, j]).outputs
        np.testing.assert_allclose(u[:, j], y, atol=1e-10)


@SETTINGS
@given(kp=gains3, kv=gains3, poles=slow_poles, ts=sample_times, method=st.sampled_from(["tustin", "zoh"]))
def test_design_equals_python_control_sample_system(kp, kv, poles, ts, method):
    """Each joint's filter is control.sample_system(C, ts, method): compare on the unit circle."""
    d = design(kp, kv, poles, ts, method=method)
    assert d.method == method and d.ts == ts
    zs = np.exp(1j * np.linspace(1e-3, np.pi, 60))
    for j in range(3):
        Cd = control.sample_system(compensator_tf(kp[j], kv[j], poles), ts, method)
        ref = freq_z(Cd, zs)
        # num/den are in powers of z^-1, both of degree 3.
        got = np.polyval(d.num[j], zs) / np.polyval(d.den[j], zs)
        # Slow designs put poles and zeros within ~1e-3 of z = 1, where evaluating a cubic in
        # direct form loses digits: bound the error by the standard Horner condition number
        # sum|c_k||z|^k / |p(z)| of numerator and denominator (a few ulp of each coefficient).
        rn, rd = (np.ravel(v) for v in (Cd.num[0][0], Cd.den[0][0]))
        cond = sum(np.polyval(np.abs(c), 1.0) / np.abs(np.polyval(c, zs)) for c in (rn, rd))
        assert np.all(np.abs(got - ref) <= (1e-12 + 64 * np.finfo(float).eps * cond) * np.abs(ref))


# --------------------------------------------------------------------------- compensated servo


def test_compensated_servo_tracks_slow_sinusoid_much_better():
    ts, n = 1e-3, 8000
    t = np.arange(n) * ts
    A, w = 0.1, 1.0
    q = np.column_stack([A * np.sin(w * t), A * np.sin(w * t + 1.0), A * (1 - np.cos(w * t))])
    servo = ServoParams(accel_limit=(1e9, 1e9, 1e9))
    d = design(servo.kp, servo.kv, CHAPTER, ts)
    u = d.apply(q)
    plain = simulate(q, servo, th0=q[0])
    comp = simulate(u, servo, th0=q[0])
    assert not plain.saturated.any() and not comp.saturated.any()
    tail = slice(n // 2, None)  # after the start-up transient
    e_plain = np.abs(plain.th - q)[tail].max()
    e_comp = np.abs(comp.th - q)[tail].max()
    assert e_plain / e_comp > 5.0
    # The compensated servo is T(s) applied to the reference, up to the sample-and-hold delay.
    T = closed_loop_tf(KV, CHAPTER)
    for j in range(3):
        y = control.forced_response(T, t, q[:, j] - q[0, j]).outputs + q[0, j]
        assert np.abs(comp.th[:, j] - y).max() <= A * w * ts


@SETTINGS
@given(
    cols=st.sampled_from([1, 2, 3, 5]),
    n=st.integers(1, 400),
    seed=st.integers(0, 2**31 - 1),
    poles=poles_st,
    cuts=st.lists(st.integers(0, 400), max_size=6),
)
def test_the_filter_is_lfilter_per_column_and_blocks_carry_its_state(cols, n, seed, poles, cuts):
    """iir3 (the three joints side by side, or any other column count one by one) against
    scipy.signal.lfilter, an independent implementation of the same difference equation; and
    iir3_block over any split into blocks gives the whole run's numbers bit for bit."""
    from scipy.signal import lfilter

    from mk3s_gym.compensator import iir3, iir3_block, tustin_design

    rng = np.random.default_rng(seed)
    ts = float(rng.uniform(5e-4, 2e-3))
    b = np.empty((cols, 4))
    a = np.empty((cols, 4))
    for j in range(cols):  # each column its own gains and poles, so that a mixed-up column shows
        f = 1.0 + 0.37 * j
        tustin_design(float(rng.uniform(5, 40)), float(rng.uniform(5, 40)), f * poles.mu1, f * poles.mu2,
                      f * poles.gamma, ts, b[j], a[j])  # fmt: skip
    x = np.cumsum(rng.normal(0.0, 1e-3, (n, cols)), axis=0)
    off = rng.uniform(-1.0, 1.0, cols)
    y = np.empty((n, cols))
    iir3(b, a, x, off, y)
    for j in range(cols):
        ref = lfilter(b[j], a[j], x[:, j]) + off[j]
        # The two sum each step's terms in different orders; slow poles amplify the rounding.
        np.testing.assert_allclose(y[:, j], ref, rtol=1e-9, atol=1e-9 * float(np.abs(ref).max()))
    yb = np.full((n, cols), np.nan)
    zs = np.zeros((cols, 3))
    edges = sorted({0, n, *(c for c in cuts if c < n)})
    for lo, hi in zip(edges[:-1], edges[1:]):
        iir3_block(b, a, x, off, yb, lo, hi, zs)
    assert np.array_equal(yb, y)
