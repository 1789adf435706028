"""The feed-forward delay compensator (chapter eq. 16, read as docs/deviations.md §2).

deviations §2: eq. (16) prints a leading minus sign (DC gain -1); we drop it.
The compensator then factors exactly as ``C(s) = G(s)^-1 T(s)`` with

* ``G(s) = Kp Kv / (s^2 + Kv s + Kp Kv)``, the servo's linear part (eq. 4,
  deviations §1, not eq. 3's ``2 Kv``);
* ``T(s) = (Q s - mu1 mu2 gamma) / ((s - mu1)(s - mu2)(s - gamma))`` with
  ``Q = (Kv + gamma)(mu1 + mu2) + Kv^2 + mu1 mu2 + Kv gamma``; T(0) = 1.

So the compensated servo C G is T, independent of Kp and Kv.  The filter is
discretised at the sample time and run causally over each joint's
realizable trajectory, starting in steady state at the start position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numba
import numpy as np
from numpy.typing import NDArray

from .defaults import packaged

FloatArray = NDArray[np.float64]

DiscretisationMethod = Literal["zoh", "foh", "tustin"]


@dataclass(frozen=True)
class Poles:
    """Compensator poles (1/s): regulator poles mu1, mu2 and observer pole gamma.

    All three must be real and negative; repeated values are allowed (the
    transfer function is built from the polynomial ``(s-mu1)(s-mu2)(s-gamma)``,
    so a double or triple pole needs no special case).
    """

    # Defaults: configs/experiment.yaml (mk3s_gym.defaults), so each number lives in one place.
    mu1: float = field(default_factory=lambda: packaged().mu1)
    mu2: float = field(default_factory=lambda: packaged().mu2)
    gamma: float = field(default_factory=lambda: packaged().gamma)

    def __post_init__(self) -> None:
        for name in ("mu1", "mu2", "gamma"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ValueError(f"pole {name} = {v!r} must be a real number (1/s)")
            if not math.isfinite(v) or v >= 0.0:
                raise ValueError(f"pole {name} = {v!r} 1/s must be real, finite and negative")

    def as_tuple(self) -> tuple[float, float, float]:
        return (float(self.mu1), float(self.mu2), float(self.gamma))


def q_coefficient(kv: float, poles: Poles) -> float:
    """``Q = (Kv + gamma)(mu1 + mu2) + Kv^2 + mu1 mu2 + Kv gamma`` (deviations §2)."""
    m1, m2, g = poles.as_tuple()
    return (kv + g) * (m1 + m2) + kv * kv + m1 * m2 + kv * g


def chapter_coefficients(kp: float, kv: float, poles: Poles) -> tuple[float, float, float, float]:
    """``(a0, a1, a2, a3)`` of eq. (16), as printed (without the sign error)."""
    m1, m2, g = poles.as_tuple()
    Q = q_coefficient(kv, poles)
    a0 = -m1 * m2 * g
    a1 = Q - m1 * m2 * g / kp
    a2 = Q / kp - m1 * m2 * g / (kp * kv)
    a3 = Q / (kp * kv)
    return a0, a1, a2, a3


def _den(poles: Poles) -> FloatArray:
    return np.real(np.poly(poles.as_tuple()))


def closed_loop_tf(kv: float, poles: Poles) -> Any:
    """``T(s)``, the compensated servo's transfer function (python-control)."""
    m1, m2, g = poles.as_tuple()
    import control  # only here: importing python-control costs ~0.75 s of a CLI run

    return control.tf([q_coefficient(kv, poles), -m1 * m2 * g], _den(poles))


def compensator_tf(kp: float, kv: float, poles: Poles) -> Any:
    """``C(s) = G(s)^-1 T(s)`` as a python-control transfer function.

    Its numerator is ``(a3 s^3 + a2 s^2 + a1 s + a0)`` of eq. (16); the product
    is formed exactly rather than by cancelling G's poles numerically.
    """
    a0, a1, a2, a3 = chapter_coefficients(kp, kv, poles)
    import control

    return control.tf([a3, a2, a1, a0], _den(poles))


@dataclass(frozen=True)
class DiscreteCompensator:
    """Per-joint discrete filters ``u = C_d(z) q_ref``.

    Attributes
    ----------
    num, den : ndarray, shape (3, 4)
        Filter coefficients in powers of z^-1, one row per joint.
    ts : float
        Sample time (s).
    poles : Poles
    method : str
        Discretisation method: ``"tustin"`` (the closed form of :func:`tustin_design`) or
        ``"zoh"`` / ``"foh"`` (python-control's ``sample_system``); see :func:`design`.
    """

    num: FloatArray
    den: FloatArray
    ts: float
    poles: Poles
    method: str

    def apply(self, q_ref: FloatArray) -> FloatArray:
        """Taught data from the realizable trajectory.

        Parameters
        ----------
        q_ref : ndarray, shape (N, 3)
            Realizable joint trajectory (rad) sampled at ``ts``.

        Returns
        -------
        u : ndarray, shape (N, 3)
            Taught data (rad).  The filter starts in steady state at
            ``q_ref[0]`` (C has unit DC gain), so it adds no start-up transient.

        Raises
        ------
        ValueError
            If ``q_ref`` is not finite with shape (N, 3), N >= 1.
        """
        q_ref = np.asarray(q_ref, dtype=float)
        # The compiled filter runs one column per row of num/den (3) without bounds checks.
        if q_ref.ndim != 2 or q_ref.shape[1] != 3 or q_ref.shape[0] < 1:
            raise ValueError(f"q_ref must have shape (N, 3) with N >= 1 (rad, one column per joint), got {q_ref.shape}")
        if not np.isfinite(q_ref).all():
            raise ValueError("q_ref contains NaN or infinite values; every entry must be a finite angle (rad)")
        q0 = q_ref[0]
        dq = q_ref - q0
        u = np.empty_like(q_ref)
        # Filter the deviation from the start from a zero state and add the start back:
        # that is the steady-state start (C(0) = 1), exact for a constant input, and it
        # avoids lfilter_zi, which is ill-conditioned for poles near z = 1.
        iir3(self.num, self.den, np.ascontiguousarray(dq), q0, u)
        return u


@numba.njit(cache=True)
def iir3(b: FloatArray, a: FloatArray, x: FloatArray, offset: FloatArray, y: FloatArray) -> None:
    """Third-order IIR per column (transposed direct form II, as scipy.signal.lfilter,
    from a zero state), plus a per-column offset: y = lfilter(b, a, x) + offset."""
    zs = np.zeros((x.shape[1], 3))
    iir3_block(b, a, x, offset, y, 0, x.shape[0], zs)


@numba.njit(cache=True, inline="always")
def _tdf2_step(bj, aj, zj, xk):  # type: ignore[no-untyped-def]
    """One sample of a third-order transposed direct form II section: ``(y, new state)`` from the
    numerator ``bj`` (4 numbers), the denominator's ``aj`` (a1, a2, a3) and the state ``zj`` (3)."""
    yk = bj[0] * xk + zj[0]
    return yk, (bj[1] * xk - aj[0] * yk + zj[1], bj[2] * xk - aj[1] * yk + zj[2], bj[3] * xk - aj[2] * yk)


@numba.njit(cache=True)
def iir3_block(b: FloatArray, a: FloatArray, x: FloatArray, offset: FloatArray, y: FloatArray,
               lo: int, hi: int, zs: FloatArray) -> None:  # fmt: skip
    """Rows ``lo`` to ``hi`` of :func:`iir3` from the filter state ``zs`` (columns, 3), which it
    leaves at the state after row ``hi - 1``: consecutive blocks give the whole filter's numbers."""
    if x.shape[1] == 3:
        # The arm's three joints side by side: three independent recurrences overlap in the
        # pipeline, where one after another each waits on its own multiply-add chain (about 1.5x).
        p0 = (b[0, 0], b[0, 1], b[0, 2], b[0, 3])
        p1 = (b[1, 0], b[1, 1], b[1, 2], b[1, 3])
        p2 = (b[2, 0], b[2, 1], b[2, 2], b[2, 3])
        r0, r1, r2 = (a[0, 1], a[0, 2], a[0, 3]), (a[1, 1], a[1, 2], a[1, 3]), (a[2, 1], a[2, 2], a[2, 3])
        s0 = (zs[0, 0], zs[0, 1], zs[0, 2])
        s1 = (zs[1, 0], zs[1, 1], zs[1, 2])
        s2 = (zs[2, 0], zs[2, 1], zs[2, 2])
        o0, o1, o2 = offset[0], offset[1], offset[2]
        for k in range(lo, hi):
            y0, s0 = _tdf2_step(p0, r0, s0, x[k, 0])
            y1, s1 = _tdf2_step(p1, r1, s1, x[k, 1])
            y2, s2 = _tdf2_step(p2, r2, s2, x[k, 2])
            y[k, 0] = y0 + o0
            y[k, 1] = y1 + o1
            y[k, 2] = y2 + o2
        zs[0, 0], zs[0, 1], zs[0, 2] = s0
        zs[1, 0], zs[1, 1], zs[1, 2] = s1
        zs[2, 0], zs[2, 1], zs[2, 2] = s2
        return
    for j in range(x.shape[1]):
        pj, rj = (b[j, 0], b[j, 1], b[j, 2], b[j, 3]), (a[j, 1], a[j, 2], a[j, 3])
        sj = (zs[j, 0], zs[j, 1], zs[j, 2])
        for k in range(lo, hi):
            yk, sj = _tdf2_step(pj, rj, sj, x[k, j])
            y[k, j] = yk + offset[j]
        zs[j, 0], zs[j, 1], zs[j, 2] = sj


@numba.njit(cache=True)
def tustin_design(
    kp: float, kv: float, m1: float, m2: float, g: float, ts: float, num: FloatArray, den: FloatArray
) -> None:
    """The Tustin-discretised compensator of one joint, into ``num`` and ``den`` (4,), powers of z^-1.

    Parameters
    ----------
    kp, kv : float
        The joint's position and velocity gains (1/s).
    m1, m2, g : float
        The poles mu1, mu2 and gamma (1/s).
    ts : float
        Sample time (s).
    num, den : ndarray, shape (4,)
        Written: the filter, normalised to ``den[0] = 1``.

    The denominator is ``np.poly((m1, m2, g))`` and the numerator
    :func:`chapter_coefficients`, in their own order of operations; the bilinear
    transform ``s = (2/ts)(1 - z^-1)/(1 + z^-1)``, multiplied through by
    ``(1 + z^-1)^3``, is summed term by term.  :func:`design` and the compiled
    transition both call this one function, so their filters agree bit for bit
    (a matrix product would leave the summation order, and fused multiply-adds,
    to the BLAS library of the machine).
    """
    # np.poly((m1, m2, g)): convolve [1] with [1, -root] for each root in turn.
    p1 = -m1
    a1 = p1 + -m2
    a2 = p1 * -m2
    d1 = a1 + -g
    d2 = a2 + a1 * -g
    d3 = a2 * -g
    Q = (kv + g) * (m1 + m2) + kv * kv + m1 * m2 + kv * g
    c0 = -m1 * m2 * g
    c1 = Q - m1 * m2 * g / kp
    c2 = Q / kp - m1 * m2 * g / (kp * kv)
    c3 = Q / (kp * kv)
    c = 2.0 / ts
    w3, w2, w1, w0 = math.pow(c, 3.0), math.pow(c, 2.0), math.pow(c, 1.0), math.pow(c, 0.0)
    bn = (c3 * w3, c2 * w2, c1 * w1, c0 * w0)
    an = (1.0 * w3, d1 * w2, d2 * w1, d3 * w0)
    # Rows of (1 - z^-1)^k (1 + z^-1)^(3 - k), the s^3 row first.
    W = ((1.0, -3.0, 3.0, -1.0), (1.0, -1.0, -1.0, 1.0), (1.0, 1.0, -1.0, -1.0), (1.0, 3.0, 3.0, 1.0))
    nn = np.zeros(4)
    dd = np.zeros(4)
    for j in range(4):
        sn = bn[0] * W[0][j]
        sd = an[0] * W[0][j]
        for i in range(1, 4):
            sn = sn + bn[i] * W[i][j]
            sd = sd + an[i] * W[i][j]
        nn[j] = sn
        dd[j] = sd
    for j in range(4):
        num[j] = nn[j] / dd[0]
        den[j] = dd[j] / dd[0]


def design(
    kp: tuple[float, float, float],
    kv: tuple[float, float, float],
    poles: Poles,
    ts: float,
    method: DiscretisationMethod = "tustin",
) -> DiscreteCompensator:
    """Build C(s) per joint (eq. 16) and discretise it at ``ts`` (s).

    ``"tustin"`` (the default) is the bilinear transform, done in closed form by
    :func:`tustin_design` (python-control's ``sample_system`` gives the same filter, as
    the tests check, but takes milliseconds; ``"zoh"`` and ``"foh"`` use it).  It follows the
    continuous filter far better than ``"zoh"``, whose discrete command
    overshoots an acceleration step by ~50 % instead of T's 10.6 %.
    Joints with equal gains share one design.

    Parameters
    ----------
    kp, kv : sequence of float, length 3
        Position- and velocity-loop gains (1/s) per joint, positive and finite.
    poles : Poles
        Compensator poles (1/s), validated by :class:`Poles`.
    ts : float
        Sample time (s), positive and finite.
    method : {"tustin", "zoh", "foh"}
        Discretisation method.

    Returns
    -------
    DiscreteCompensator

    Raises
    ------
    ValueError
        If a gain, ``ts``, ``poles`` or ``method`` is not as above (a zero gain or sample time
        would divide by zero in the design, a negative one give a meaningless filter).
    """
    _check_gains("kp", kp)
    _check_gains("kv", kv)
    if not isinstance(poles, Poles):
        raise ValueError(f"poles = {poles!r} must be a Poles (mu1, mu2, gamma in 1/s)")
    if not (_is_real(ts) and math.isfinite(ts) and ts > 0.0):
        raise ValueError(f"sample time ts = {ts!r} s must be a positive finite number")
    if method not in ("tustin", "zoh", "foh"):
        raise ValueError(f"method = {method!r}; valid: 'tustin', 'zoh', 'foh'")
    num, den = np.empty((3, 4)), np.empty((3, 4))
    done: dict[tuple[float, float], tuple[FloatArray, FloatArray]] = {}
    for j in range(3):
        key = (float(kp[j]), float(kv[j]))
        if key not in done:
            if method == "tustin":
                n, d = np.empty(4), np.empty(4)
                tustin_design(key[0], key[1], *poles.as_tuple(), float(ts), n, d)
            else:
                n, d = _sampled(key[0], key[1], poles, ts, method)
            done[key] = (n, d)
        num[j], den[j] = done[key]
    return DiscreteCompensator(num, den, ts, poles, method)


def _is_real(v: object) -> bool:
    """True for a real number (int, float or numpy scalar), False for bool, str and the rest."""
    return isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, (bool, np.bool_))


def _check_gains(name: str, vals: Any) -> None:
    """ValueError unless ``vals`` holds 3 positive finite gains (1/s), as :class:`~mk3s_gym.servo.ServoParams` asks."""
    try:
        n = len(vals)
    except TypeError:
        n = -1
    if n != 3:
        raise ValueError(f"{name} = {vals!r} must hold 3 gains (1/s), one per joint")
    for v in vals:
        if not (_is_real(v) and math.isfinite(v) and v > 0.0):
            raise ValueError(f"{name} = {tuple(vals)!r}: every entry must be a positive finite number (1/s)")


def _sampled(kp: float, kv: float, poles: Poles, ts: float, method: str) -> tuple[FloatArray, FloatArray]:
    """One joint's filter by ``control.sample_system`` (num and den (4,), ``den[0] = 1``)."""
    import control

    a0, a1, a2, a3 = chapter_coefficients(kp, kv, poles)
    sysd = control.sample_system(control.tf([a3, a2, a1, a0], _den(poles)), ts, method=method)
    n, d = np.ravel(sysd.num[0][0]), np.ravel(sysd.den[0][0])
    n = np.pad(np.atleast_1d(n), (4 - np.size(n), 0))
    return n / d[0], np.asarray(d) / d[0]
