"""The decoupled, saturating P/velocity-loop joint servo (chapter eq. 4).

Per joint ``thdd = sat(Kv * (Kp * (u - th) - thd))`` with the taught data
``u`` held constant over each sample period (zero-order hold).  docs/deviations.md §1:
the chapter's eq. (3) prints ``s^2 + 2 Kv s + Kp Kv``, which does not follow
from eq. (4); we use eq. (4), whose linear part is
``Kp Kv / (s^2 + Kv s + Kp Kv)``.

Integration.  While the commanded acceleration stays within the limit the
state is advanced with the exact zero-order-hold transition of the linear
loop, so the simulation equals the linear system sampled exactly (the test
suite checks it against python-control to 1e-6 rad).  In a sample period
where the command leaves the limit, the period is split into ``SUBSTEPS``
sub-intervals; in each the acceleration is the saturated command (exact
constant-acceleration integration) if the command is beyond the limit at the
sub-interval's start or end, and otherwise the exact linear transition.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray

from .defaults import packaged

FloatArray = NDArray[np.float64]

#: Sub-intervals per sample period, used only in periods where the command saturates.
SUBSTEPS = 20

#: Relative slack before a command counts as saturated: floating-point noise
#: of a command planned exactly at the limit must not raise the flag.
SAT_RTOL = 1e-9


@dataclass(frozen=True)
class ServoParams:
    """Servo gains and limits for the three joints.

    Attributes
    ----------
    kp : tuple of float
        Position-loop gains Kp (1/s), one per joint.
    kv : tuple of float
        Velocity-loop gains Kv (1/s), one per joint.
    accel_limit : tuple of float
        Joint acceleration limits (rad/s^2), one per joint.
    ts : float
        Sample time (s).
    """

    # Defaults: configs/robot.yaml (mk3s_gym.defaults), so each number lives in one place.
    kp: tuple[float, float, float] = field(default_factory=lambda: packaged().kp)
    kv: tuple[float, float, float] = field(default_factory=lambda: packaged().kv)
    accel_limit: tuple[float, float, float] = field(default_factory=lambda: packaged().max_joint_acceleration)
    ts: float = field(default_factory=lambda: packaged().sample_time)

    @functools.cached_property
    def zoh(self) -> ZohTransitions:
        """The exact zero-order-hold transitions of each joint's linear loop (per period and sub-step)."""
        # Derived from the frozen fields only, so caching it on the instance is safe.
        return zoh_transitions(self, SUBSTEPS)

    def __post_init__(self) -> None:
        for name in ("kp", "kv", "accel_limit"):
            vals = getattr(self, name)
            if len(vals) != 3:
                raise ValueError(f"{name} must hold 3 values, one per joint, got {vals!r}")
            for v in vals:
                if not np.isfinite(v) or v <= 0.0:
                    raise ValueError(f"{name} = {vals!r}: every entry must be a positive finite number")
        if not np.isfinite(self.ts) or self.ts <= 0.0:
            raise ValueError(f"sample time ts = {self.ts!r} s must be a positive finite number")


@dataclass(frozen=True)
class ServoResponse:
    """Result of :func:`simulate`; every array has shape (N, 3) except ``saturated``.

    Attributes
    ----------
    th : ndarray
        Joint angles (rad) at the sample instants.
    thd : ndarray
        Joint velocities (rad/s).
    thdd : ndarray
        Actual joint accelerations (rad/s^2), ``sat(z)``, at the sample instants.
    z : ndarray
        Commanded accelerations before saturation (rad/s^2) at the sample instants.
    saturated : ndarray of bool, shape (N,)
        True where any joint's command exceeded its limit in that sample period.
    z_end : ndarray
        The command at the end of each period, just before the next taught
        value (rad/s^2).  Within a period the command drifts by about
        ``-Kp Kv thd ts`` (the hold ripple), so for a joint moving in the
        negative direction it peaks here rather than at the sample instant;
        ``max(|z|, |z_end|)`` is the period's peak command.
    """

    th: FloatArray
    thd: FloatArray
    thdd: FloatArray
    z: FloatArray
    saturated: NDArray[np.bool_]
    z_end: FloatArray


@numba.njit(cache=True)
def expm(M: FloatArray) -> FloatArray:
    """Matrix exponential by scaling and squaring with an 18-term Taylor series.

    The matrices here are tiny (3x3) and well scaled, where this is accurate to
    a few ulp; the tests check it against ``scipy.linalg.expm``.  (scipy's expm
    costs milliseconds per call, which the hot path cannot afford.)
    """
    norm = np.abs(M).sum(axis=1).max()
    sq = 0
    while norm > 0.5:
        norm *= 0.5
        sq += 1
    A = M / (2.0**sq)
    n = M.shape[0]
    E = np.eye(n)
    term = np.eye(n)
    for k in range(1, 19):
        term = term @ A / k
        E = E + term
    for _ in range(sq):
        E = E @ E
    return E


@numba.njit(cache=True)
def zoh_transition(kp: float, kv: float, h: float) -> tuple[FloatArray, FloatArray]:
    """Exact ZOH transition of x' = A x + B u for the linear loop over h seconds."""
    M = np.zeros((3, 3))
    M[0, 1] = h
    M[1, 0] = -kp * kv * h
    M[1, 1] = -kv * h
    M[1, 2] = kp * kv * h
    E = expm(M)
    return E[:2, :2].copy(), E[:2, 2].copy()


@numba.njit(cache=True)
def simulate_kernel(
    u: FloatArray,
    th0: FloatArray,
    thd0: FloatArray,
    kp: FloatArray,
    kv: FloatArray,
    amax: FloatArray,
    Ad: FloatArray,
    Bd: FloatArray,
    Ah: FloatArray,
    Bh: FloatArray,
    h: float,
    substeps: int,
    th: FloatArray,
    thd: FloatArray,
    thdd: FloatArray,
    z: FloatArray,
    sat: NDArray[np.bool_],
    z_end: FloatArray,
) -> None:
    """:func:`simulate` on arrays: writes th, thd, thdd, z, sat and z_end (shapes as
    :class:`ServoResponse`) for taught data u (N, 3) from the state (th0, thd0)."""
    x = np.empty((3, 2))
    for j in range(3):
        x[j, 0] = th0[j]
        x[j, 1] = thd0[j]
    simulate_block(u, 0, u.shape[0], x, kp, kv, amax, Ad, Bd, Ah, Bh, h, substeps, th, thd, thdd, z, sat, z_end)


@numba.njit(cache=True)
def simulate_block(
    u: FloatArray,
    lo: int,
    hi: int,
    x: FloatArray,
    kp: FloatArray,
    kv: FloatArray,
    amax: FloatArray,
    Ad: FloatArray,
    Bd: FloatArray,
    Ah: FloatArray,
    Bh: FloatArray,
    h: float,
    substeps: int,
    th: FloatArray,
    thd: FloatArray,
    thdd: FloatArray,
    z: FloatArray,
    sat: NDArray[np.bool_],
    z_end: FloatArray,
) -> None:
    """Samples ``lo`` to ``hi`` of :func:`simulate_kernel` from the state ``x`` (3, 2) (rad,
    rad/s per joint), which it leaves at the state after sample ``hi - 1``: consecutive
    blocks give the whole run's numbers, bit for bit."""
    for j in range(3):
        x0 = x[j, 0]
        x1 = x[j, 1]
        lim = amax[j]
        tol = lim * (1.0 + SAT_RTOL)
        # The joint's numbers in locals: the compiler cannot prove the output arrays do not alias
        # them, and would reload each one on every sample (about 1.8x slower).
        kpj, kvj = kp[j], kv[j]
        d00, d01, d10, d11, e0, e1 = Ad[j, 0, 0], Ad[j, 0, 1], Ad[j, 1, 0], Ad[j, 1, 1], Bd[j, 0], Bd[j, 1]
        h00, h01, h10, h11, f0, f1 = Ah[j, 0, 0], Ah[j, 0, 1], Ah[j, 1, 0], Ah[j, 1, 1], Bh[j, 0], Bh[j, 1]
        for k in range(lo, hi):
            uk = u[k, j]
            zk = kvj * (kpj * (uk - x0) - x1)
            th[k, j] = x0
            thd[k, j] = x1
            z[k, j] = zk
            thdd[k, j] = min(max(zk, -lim), lim)
            # Exact linear step, then check the command at the end of the period.
            n0 = d00 * x0 + d01 * x1 + e0 * uk
            n1 = d10 * x0 + d11 * x1 + e1 * uk
            ze = kvj * (kpj * (uk - n0) - n1)
            if abs(zk) <= tol and abs(ze) <= tol:
                x0 = n0
                x1 = n1
                z_end[k, j] = ze
                continue
            if abs(zk) > tol:
                sat[k] = True
                # Fast path, same result as the sub-steps: under the constant saturated
                # acceleration a the command is a parabola c0 + c1 tau + c2 tau^2; if it stays
                # beyond the limit (same side) at every sub-step start, every sub-step holds a.
                a = lim if zk > 0.0 else -lim
                sg = 1.0 if zk > 0.0 else -1.0
                c1 = -kvj * (kpj * x1 + a)
                c2 = -0.5 * kvj * kpj * a
                te = (substeps - 1) * h
                zlo = min(sg * zk, sg * (zk + c1 * te + c2 * te * te))
                tv = -c1 / (2.0 * c2)
                if 0.0 < tv < te:
                    zlo = min(zlo, sg * (zk + c1 * tv + c2 * tv * tv))
                if zlo > tol:
                    T = substeps * h
                    x0 = x0 + x1 * T + 0.5 * a * T * T
                    x1 = x1 + a * T
                    z_end[k, j] = kvj * (kpj * (uk - x0) - x1)
                    continue
            for _ in range(substeps):
                zs = kvj * (kpj * (uk - x0) - x1)
                if abs(zs) <= tol:
                    m0 = h00 * x0 + h01 * x1 + f0 * uk
                    m1 = h10 * x0 + h11 * x1 + f1 * uk
                    zm = kvj * (kpj * (uk - m0) - m1)
                    if abs(zm) <= tol:
                        x0 = m0
                        x1 = m1
                        continue
                    # The command crosses the limit inside this sub-step: hold it at the
                    # limit for the whole sub-step, so |thdd| never exceeds the limit.
                    zs = zm
                sat[k] = True
                a = lim if zs > 0.0 else -lim
                x0 = x0 + x1 * h + 0.5 * a * h * h
                x1 = x1 + a * h
            z_end[k, j] = kvj * (kpj * (uk - x0) - x1)
            if abs(z_end[k, j]) > tol:
                sat[k] = True
        x[j, 0] = x0
        x[j, 1] = x1


@dataclass(frozen=True)
class ZohTransitions:
    """Exact zero-order-hold transitions ``x+ = A x + B u`` of each joint's linear loop.

    Attributes
    ----------
    Ad, Bd : ndarray, shape (3, 2, 2) and (3, 2)
        Over one sample period ``ts``; state (th rad, thd rad/s), input u (rad).
    Ah, Bh : ndarray, shape (3, 2, 2) and (3, 2)
        Over one sub-step ``ts / substeps``.
    """

    Ad: FloatArray
    Bd: FloatArray
    Ah: FloatArray
    Bh: FloatArray


def zoh_transitions(servo: ServoParams, substeps: int) -> ZohTransitions:
    """:class:`ZohTransitions` of ``servo`` with ``substeps`` sub-steps per period (read-only arrays,
    shared between equal servos: many random tasks have the same one)."""
    return _zoh_of(tuple(servo.kp), tuple(servo.kv), float(servo.ts), int(substeps))


@functools.lru_cache(maxsize=256)
def _zoh_of(kp: tuple[float, ...], kv: tuple[float, ...], ts: float, substeps: int) -> ZohTransitions:
    h = ts / substeps
    Ad, Bd, Ah, Bh = (np.empty((3, 2, 2)), np.empty((3, 2)), np.empty((3, 2, 2)), np.empty((3, 2)))
    for j in range(3):
        Ad[j], Bd[j] = zoh_transition(kp[j], kv[j], ts)
        Ah[j], Bh[j] = zoh_transition(kp[j], kv[j], h)
    for a in (Ad, Bd, Ah, Bh):
        a.flags.writeable = False
    return ZohTransitions(Ad, Bd, Ah, Bh)


def _taught_data(u: FloatArray) -> FloatArray:
    """``u`` as a C-contiguous float array, or ValueError unless it is finite with shape (N, 3), N >= 1:
    the compiled loops index three columns and ``u[0]`` without bounds checks."""
    u = np.ascontiguousarray(u, dtype=float)
    if u.ndim != 2 or u.shape[1] != 3 or u.shape[0] < 1:
        raise ValueError(f"taught data u must have shape (N, 3) with N >= 1 (rad, one column per joint), got {u.shape}")
    if not np.isfinite(u).all():
        raise ValueError("taught data u contains NaN or infinite values; every entry must be a finite angle (rad)")
    return u


def _joint_state(v: FloatArray, name: str, unit: str) -> FloatArray:
    """A copy of the initial joint state ``v`` as a float array, or ValueError unless it is finite with shape (3,)."""
    a = np.array(v, dtype=float)  # a copy: the caller's array is never aliased by the result
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), one value ({unit}) per joint, got shape {a.shape}")
    if not all(map(math.isfinite, a.tolist())):  # 3 numbers: plain floats are quicker than numpy
        raise ValueError(f"{name} = {a.tolist()} {unit}: every entry must be finite")
    return a


def simulate(
    u: FloatArray,
    servo: ServoParams,
    th0: FloatArray | None = None,
    thd0: FloatArray | None = None,
) -> ServoResponse:
    """Simulate the saturating servo for N samples of taught data.

    Parameters
    ----------
    u : array_like, shape (N, 3)
        Taught data (rad), held over each sample period ``servo.ts``.
    servo : ServoParams
    th0, thd0 : array_like, shape (3,), optional
        Initial joint angles (rad) and velocities (rad/s).  Default: at rest
        at ``u[0]``.

    Returns
    -------
    ServoResponse
        State at the start of each period, so ``th[0] == th0``.

    Raises
    ------
    ValueError
        If ``u`` is not finite with shape (N, 3), N >= 1, or ``th0`` or ``thd0`` is not
        finite with shape (3,).
    """
    u = _taught_data(u)
    th0a = u[0].copy() if th0 is None else _joint_state(th0, "th0", "rad")
    thd0a = np.zeros(3) if thd0 is None else _joint_state(thd0, "thd0", "rad/s")
    tr = servo.zoh
    n = u.shape[0]
    th, thd, thdd, z, z_end = (np.empty((n, 3)) for _ in range(5))
    sat = np.zeros(n, dtype=np.bool_)
    simulate_kernel(
        u, th0a, thd0a,
        np.asarray(servo.kp, float), np.asarray(servo.kv, float), np.asarray(servo.accel_limit, float),
        tr.Ad, tr.Bd, tr.Ah, tr.Bh, servo.ts / SUBSTEPS, SUBSTEPS,
        th, thd, thdd, z, sat, z_end,
    )  # fmt: skip
    return ServoResponse(th=th, thd=thd, thdd=thdd, z=z, saturated=sat, z_end=z_end)


@dataclass(frozen=True)
class LinearResponse:
    """Result of :func:`linear_response`; arrays have shape (N, 3).

    Attributes
    ----------
    th, thd : ndarray
        Joint angle (rad) and velocity (rad/s) at the start of each period.
    z, z_end : ndarray
        Command ``Kv (Kp (u - th) - thd)`` (rad/s^2) at the start and at the
        end of each period.
    """

    th: FloatArray
    thd: FloatArray
    z: FloatArray
    z_end: FloatArray


@numba.njit(cache=True)
def linear_kernel(
    u: FloatArray, th0: FloatArray, kp: FloatArray, kv: FloatArray, Ad: FloatArray, Bd: FloatArray,
    th: FloatArray, thd: FloatArray, z: FloatArray, z_end: FloatArray,
) -> None:  # fmt: skip
    """The compiled loop of :func:`linear_response`: the servo without its limit, from ``th0`` (3,) at
    rest, through the exact ZOH transitions ``Ad`` (3, 2, 2), ``Bd`` (3, 2), into ``th``, ``thd``
    (rad, rad/s), ``z`` and ``z_end`` (rad/s^2), each (N, 3); no checks (:func:`linear_response`'s)."""
    for j in range(3):
        x0 = th0[j]
        x1 = 0.0
        for k in range(u.shape[0]):
            uk = u[k, j]
            th[k, j] = x0
            thd[k, j] = x1
            z[k, j] = kv[j] * (kp[j] * (uk - x0) - x1)
            n0 = Ad[j, 0, 0] * x0 + Ad[j, 0, 1] * x1 + Bd[j, 0] * uk
            n1 = Ad[j, 1, 0] * x0 + Ad[j, 1, 1] * x1 + Bd[j, 1] * uk
            x0 = n0
            x1 = n1
            z_end[k, j] = kv[j] * (kp[j] * (uk - x0) - x1)


def linear_response(u: FloatArray, servo: ServoParams, th0: FloatArray | None = None) -> LinearResponse:
    """The servo's linear part (no saturation), sampled exactly, from rest at ``th0``.

    While every ``|z|`` and ``|z_end|`` stays within the limit this *is* what
    :func:`simulate` computes (it takes the same exact step and raises no
    flag), so a linear response within the limits proves a run free of
    saturation.  Used by the analytical pole selection, which must not tune on
    the saturating simulation.

    Parameters
    ----------
    u : array_like, shape (N, 3)
        Taught data (rad).
    servo : ServoParams
    th0 : array_like, shape (3,), optional
        Initial joint angles (rad); default ``u[0]``.

    Returns
    -------
    LinearResponse

    Raises
    ------
    ValueError
        If ``u`` is not finite with shape (N, 3), N >= 1, or ``th0`` is not finite with shape (3,).
    """
    u = _taught_data(u)
    th0a = u[0].copy() if th0 is None else _joint_state(th0, "th0", "rad")
    tr = servo.zoh
    th, thd, z, z_end = (np.empty_like(u) for _ in range(4))
    linear_kernel(
        u, th0a, np.asarray(servo.kp, float), np.asarray(servo.kv, float), tr.Ad, tr.Bd, th, thd, z, z_end
    )
    return LinearResponse(th, thd, z, z_end)


def servo_tf(kp: float, kv: float):  # type: ignore[no-untyped-def]
    """The linear part of eq. (4) as a python-control transfer function."""
    import control

    return control.tf([kp * kv], [1.0, kv, kp * kv])
