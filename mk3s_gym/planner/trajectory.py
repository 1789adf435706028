"""The realizable trajectory: its pieces, and sampling them in time."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from .. import kinematics
from ..arm import ArmParams
from . import kernels
from .geometry import CornerGeometry, raise_unreachable

FloatArray = NDArray[np.float64]


class _Evaluates:
    """Shared by the pieces: :meth:`evaluate` allocates and calls the piece's ``evaluate_into``."""

    def evaluate_into(self, t: FloatArray, arm: ArmParams, q: FloatArray, qd: FloatArray, qdd: FloatArray,
                      p: FloatArray, pd: FloatArray) -> None:  # fmt: skip
        raise NotImplementedError

    def evaluate(self, t: FloatArray, arm: ArmParams) -> tuple[FloatArray, ...]:
        """q, qd, qdd (rad, rad/s, rad/s^2), p (m) and pd (m/s) at absolute times t (s)."""
        out = tuple(np.empty((np.size(t), 3)) for _ in range(5))
        self.evaluate_into(np.asarray(t, dtype=float), arm, *out)
        return out


@dataclass(frozen=True)
class ViaPiece(_Evaluates):
    """Joint-space piece of constant-acceleration intervals between via points (eqs. 13-14).

    Attributes
    ----------
    label : str
        ``"forward"`` or ``"reverse"``.
    t0 : float
        Start time (s).
    starts : ndarray, shape (m,)
        Interval start times relative to t0 (s).
    dt : ndarray, shape (m,)
        Interval durations (s).
    q, qd, qdd : ndarray, shape (m, 3)
        Joint angle (rad) and velocity (rad/s) at each interval start, and the
        interval's constant acceleration (rad/s^2).
    retimed : ndarray of bool, shape (m,)
        True for an interval lengthened to meet a speed (the join with the
        middle piece or the other profile); no joint need be at its limit there.
    """

    label: str
    t0: float
    starts: FloatArray
    dt: FloatArray
    q: FloatArray
    qd: FloatArray
    qdd: FloatArray
    retimed: NDArray[np.bool_]

    @property
    def duration(self) -> float:
        return float(self.starts[-1] + self.dt[-1]) if self.dt.size else 0.0

    def evaluate_into(self, t: FloatArray, arm: ArmParams, q: FloatArray, qd: FloatArray, qdd: FloatArray,
                      p: FloatArray, pd: FloatArray) -> None:  # fmt: skip
        """:meth:`evaluate` writing into the given (N, 3) arrays."""
        kernels.eval_via_into(t - self.t0, self.starts, self.q, self.qd, self.qdd, q, qd, qdd)
        kinematics.fk_velocity_into(q, qd, np.asarray(arm.links, dtype=float), p, pd)



@dataclass(frozen=True)
class CartesianPiece(_Evaluates):
    """A constant-speed Cartesian piece: a straight middle piece or a corner arc.

    ``kind`` is ``"line"`` (``p = start + v tau direction``) or ``"arc"``.
    """

    label: str
    t0: float
    duration: float
    speed: float
    kind: Literal["line", "arc"]
    start: FloatArray
    direction: FloatArray
    corner: CornerGeometry | None = None

    def evaluate_into(self, t: FloatArray, arm: ArmParams, q: FloatArray, qd: FloatArray, qdd: FloatArray,
                      p: FloatArray, pd: FloatArray) -> None:  # fmt: skip
        """:meth:`evaluate` writing into the given (N, 3) arrays."""
        g = self.corner
        zero = np.zeros(3)
        if g is None:
            geo = (False, self.start, self.direction, zero, zero, zero, 1.0)
        else:
            geo = (True, zero, zero, g.center, g.e1, g.e2, g.radius)
        links = np.asarray(arm.links, dtype=float)
        bad = kernels.constant_speed_motion_into(*geo, self.speed, t - self.t0, links, q, qd, qdd, p, pd)
        raise_unreachable(p, bad, arm)


@dataclass(frozen=True)
class ProfiledLinePiece(_Evaluates):
    """A straight line run on a time-optimal speed profile (a line the joints cannot hold at v_r).

    ``p = start + s(t) direction`` with constant path acceleration on each via
    interval (:mod:`~mk3s_gym.planner.kernels`); the speed ``s'`` never exceeds v_r.

    Attributes
    ----------
    label : str
        ``"profile"``.
    t0 : float
        Start time (s).
    starts, dt : ndarray, shape (m,)
        Interval start times relative to t0, and durations (s).
    s0, sd0, sdd : ndarray, shape (m,)
        Arc length (m), speed (m/s) at each interval start, and the interval's
        constant path acceleration (m/s^2).
    start, direction : ndarray, shape (3,)
        The line's start point (m) and unit direction.
    """

    label: str
    t0: float
    starts: FloatArray
    dt: FloatArray
    s0: FloatArray
    sd0: FloatArray
    sdd: FloatArray
    start: FloatArray
    direction: FloatArray

    @property
    def duration(self) -> float:
        return float(self.starts[-1] + self.dt[-1]) if self.dt.size else 0.0

    @property
    def peak_speed(self) -> float:
        """Highest speed on the line (m/s); x = s'^2 is linear within an interval, so a grid point."""
        return float(max(np.max(self.sd0), self.sd0[-1] + self.sdd[-1] * self.dt[-1]))

    def path_state(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """s (m), s' (m/s) and s'' (m/s^2) at absolute times t (s)."""
        tau = np.asarray(t, dtype=float) - self.t0
        i = np.clip(np.searchsorted(self.starts, tau, side="right") - 1, 0, self.starts.size - 1)
        h = tau - self.starts[i]
        return self.s0[i] + self.sd0[i] * h + 0.5 * self.sdd[i] * h * h, self.sd0[i] + self.sdd[i] * h, self.sdd[i]

    def evaluate_into(self, t: FloatArray, arm: ArmParams, q: FloatArray, qd: FloatArray, qdd: FloatArray,
                      p: FloatArray, pd: FloatArray) -> None:  # fmt: skip
        """:meth:`evaluate` writing into the given (N, 3) arrays."""
        s, sd, sdd = self.path_state(t)
        d = self.direction
        p[:] = self.start + s[:, None] * d
        pd[:] = sd[:, None] * d
        q[:], qd[:], qdd[:] = joint_motion(p, pd, sdd[:, None] * d, arm)


def joint_motion(
    p: FloatArray, pd: FloatArray, pdd: FloatArray, arm: ArmParams
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Joint angles, velocities and accelerations of a Cartesian motion.

    Parameters
    ----------
    p, pd, pdd : ndarray, shape (N, 3)
        End-effector position (m), velocity (m/s) and acceleration (m/s^2).

    Returns
    -------
    q, qd, qdd : ndarray, shape (N, 3)
        In rad, rad/s and rad/s^2: ``qd = J^-1 pd``, ``qdd = J^-1 (pdd - Jdot qd)``.
    """
    p = np.ascontiguousarray(p, dtype=float)
    q, qd, qdd, bad = kinematics.cartesian_to_joint(
        p, np.ascontiguousarray(pd, dtype=float), np.ascontiguousarray(pdd, dtype=float),
        np.asarray(arm.links, dtype=float),
    )  # fmt: skip
    raise_unreachable(p, bad, arm)
    return q, qd, qdd


Piece = ViaPiece | CartesianPiece | ProfiledLinePiece


def _not_finite_message(t: FloatArray) -> str:
    """The ValueError message for times ``t`` (s, 1-D) with a NaN or infinite entry: names the first."""
    k = int(np.argmax(~np.isfinite(t)))
    return f"t must be finite times (s); t[{k}] = {float(t[k])!r}"


@dataclass(frozen=True)
class TrajectorySample:
    """Samples of a trajectory; arrays have N rows.

    Attributes
    ----------
    t : ndarray, shape (N,)
        Time (s).
    q, qd, qdd : ndarray, shape (N, 3)
        Joint angles (rad), velocities (rad/s), accelerations (rad/s^2).
    p : ndarray, shape (N, 3)
        End-effector position (m).
    speed : ndarray, shape (N,)
        End-effector speed (m/s).
    piece : ndarray of int, shape (N,)
        Index into ``piece_labels`` of the piece each sample lies in.
    piece_labels : tuple of str
        The label of every piece of the trajectory, in order (so labels repeat): ``forward``,
        ``middle`` or ``reverse`` (a line's chapter pieces, :class:`ViaPiece` and
        :class:`CartesianPiece`), ``profile`` (a line run on a time-optimal speed profile,
        :class:`ProfiledLinePiece`) or ``corner-k`` (the arc at waypoint k).
    """

    t: FloatArray
    q: FloatArray
    qd: FloatArray
    qdd: FloatArray
    p: FloatArray
    speed: FloatArray
    piece: NDArray[np.intp]
    piece_labels: tuple[str, ...]

    @property
    def labels(self) -> NDArray[np.str_]:
        """Label of each sample, shape (N,)."""
        return np.asarray(self.piece_labels)[self.piece]


@dataclass(frozen=True)
class RealizableTrajectory:
    """The planner's output: a sequence of pieces in time.

    Attributes
    ----------
    pieces : tuple of Piece
    corners : tuple of CornerGeometry
        Only the real corners (collinear waypoints are not corners).
    ts : float
        Sample time (s) of :meth:`sampled`.
    arm : ArmParams
    end_q : ndarray, shape (3,)
        Joint angles (rad) at the final waypoint, held after ``duration``.
    end_p : ndarray, shape (3,)
        The final waypoint (m).
    """

    pieces: tuple[Piece, ...]
    corners: tuple[CornerGeometry, ...]
    ts: float
    arm: ArmParams
    end_q: FloatArray
    end_p: FloatArray

    @property
    def duration(self) -> float:
        """Total time (s)."""
        last = self.pieces[-1]
        return float(last.t0 + last.duration)

    @functools.cached_property
    def _packed(self) -> tuple[NDArray[np.int64], FloatArray, FloatArray, NDArray[np.int64], FloatArray,
                               FloatArray, FloatArray, FloatArray]:  # fmt: skip
        """The pieces as flat arrays for :func:`~mk3s_gym.kernels.sample_pieces` (derived from
        the frozen fields only, so caching it on the instance is safe)."""
        m = len(self.pieces)
        kind = np.zeros(m, dtype=np.int64)
        t0 = np.array([pc.t0 for pc in self.pieces])
        cart = np.zeros((m, 17))
        voff = np.zeros(m + 1, dtype=np.int64)
        vs, vq, vqd, vqdd = [], [], [], []
        for i, pc in enumerate(self.pieces):
            if isinstance(pc, ViaPiece):
                vs.append(pc.starts)
                vq.append(pc.q)
                vqd.append(pc.qd)
                vqdd.append(pc.qdd)
                voff[i + 1] = voff[i] + pc.starts.size
                continue
            if isinstance(pc, ProfiledLinePiece):  # kind 3: vq rows hold (s, s', s'') per interval
                kind[i] = 3
                m_i = pc.starts.size
                vs.append(pc.starts)
                vq.append(np.column_stack((pc.s0, pc.sd0, pc.sdd)))
                vqd.append(np.zeros((m_i, 3)))
                vqdd.append(np.zeros((m_i, 3)))
                voff[i + 1] = voff[i] + m_i
                cart[i, 0:3], cart[i, 3:6] = pc.start, pc.direction
                continue
            voff[i + 1] = voff[i]
            g = pc.corner
            if g is None:
                kind[i] = 1
                cart[i, 0:3], cart[i, 3:6] = pc.start, pc.direction
            else:
                kind[i] = 2
                cart[i, 6:9], cart[i, 9:12], cart[i, 12:15], cart[i, 15] = g.center, g.e1, g.e2, g.radius
            cart[i, 16] = pc.speed
        cat = (lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape))  # noqa: E731
        return (kind, t0, cart, voff, cat(vs, (0,)), np.ascontiguousarray(cat(vq, (0, 3))),
                np.ascontiguousarray(cat(vqd, (0, 3))), np.ascontiguousarray(cat(vqdd, (0, 3))))  # fmt: skip

    def sample(self, t: FloatArray | float) -> TrajectorySample:
        """Evaluate the trajectory at times ``t`` (s).

        Parameters
        ----------
        t : float or array_like, shape (N,)
            Times (s), in any order.  The trajectory starts at 0 and ends at
            :attr:`duration`: times past the end hold the final state at rest
            (``end_q``, ``end_p``, zero velocity and acceleration), and times before
            0 likewise hold the start state at rest (the angles and position at
            t = 0, zero velocity and acceleration, piece 0).

        Returns
        -------
        TrajectorySample
            N samples (1 for a scalar ``t``), with ``t`` as given.

        Raises
        ------
        ValueError
            If ``t`` has more than one dimension or holds NaN or an infinite time.
        """
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if t.ndim != 1:
            raise ValueError(f"t must be a scalar or a 1-D array of times (s), got shape {t.shape}")
        n = t.size
        labels = tuple(pc.label for pc in self.pieces)
        ordered = n < 2 or bool(np.all(t[1:] >= t[:-1]))
        if n:
            # Sorted (the usual case; a NaN fails the comparison): the two ends bound every time.
            finite = math.isfinite(t[0]) and math.isfinite(t[-1]) if ordered else bool(np.isfinite(t).all())
            if not finite:
                raise ValueError(_not_finite_message(t))
        # Times before the start are evaluated at 0, then held at rest (the pieces would run the
        # first one backwards, off the path); other times take the unchanged path below.
        early = n > 0 and (t[0] < 0.0 if ordered else bool(np.any(t < 0.0)))
        te = np.where(t < 0.0, 0.0, t) if early else t
        if ordered:
            # Sorted times: one compiled pass over all pieces.
            q, qd, qdd, p, v = (np.empty((n, 3)) for _ in range(5))
            idx = np.empty(n, dtype=np.int64)
            tc = np.ascontiguousarray(te)
            bad = kernels.sample_pieces(
                tc, *self._packed, self.duration, self.end_q, self.end_p,
                np.asarray(self.arm.links, dtype=float), q, qd, qdd, p, v, idx, True,
            )  # fmt: skip
            raise_unreachable(p, bad, self.arm)
            idx = idx.astype(np.intp)
        else:
            q, qd, qdd = np.empty((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
            p, v = np.empty((n, 3)), np.zeros((n, 3))
            starts = np.array([pc.t0 for pc in self.pieces])
            idx = np.clip(np.searchsorted(starts, te, side="right") - 1, 0, len(self.pieces) - 1)
            after = te >= self.duration
            q[after] = self.end_q
            p[after] = self.end_p
            for i, pc in enumerate(self.pieces):
                m = np.flatnonzero((idx == i) & ~after)
                if m.size:
                    q[m], qd[m], qdd[m], p[m], v[m] = pc.evaluate(te[m], self.arm)
        if early:
            rest = t < 0.0
            qd[rest] = 0.0
            qdd[rest] = 0.0
            v[rest] = 0.0
        speed = np.sqrt(np.einsum("ni,ni->n", v, v))
        return TrajectorySample(t, q, qd, qdd, p, speed, idx, labels)

    def positions(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Joint angles q (rad) and positions p (m), shape (N, 3), at sorted times ``t`` (s).

        :meth:`sample` without the derivatives: the env's hot path (about a third cheaper).
        Times before 0 and past :attr:`duration` hold the start and the end, as in :meth:`sample`.
        Raises ValueError unless ``t`` is a 1-D array of sorted, finite times.
        """
        t = np.ascontiguousarray(t, dtype=float)
        if t.ndim != 1 or (t.size > 1 and not bool(np.all(t[1:] >= t[:-1]))):
            if t.ndim == 1 and not np.isfinite(t).all():
                raise ValueError(_not_finite_message(t))
            raise ValueError("positions() needs a 1-D array of sorted times; use sample() otherwise")
        n = t.size
        # Sorted, so the two ends bound every time (O(1) on the hot path).
        if n and not (math.isfinite(t[0]) and math.isfinite(t[-1])):
            raise ValueError(_not_finite_message(t))
        if n and t[0] < 0.0:
            t = np.where(t < 0.0, 0.0, t)  # hold the start (sorted still); only positions are returned
        q, p = np.empty((n, 3)), np.empty((n, 3))
        dummy = np.empty((0, 3))
        idx = np.empty(n, dtype=np.int64)
        bad = kernels.sample_pieces(
            t, *self._packed, self.duration, self.end_q, self.end_p,
            np.asarray(self.arm.links, dtype=float), q, dummy, dummy, p, dummy, idx, False,
        )  # fmt: skip
        raise_unreachable(p, bad, self.arm)
        return q, p

    def sampled(self) -> TrajectorySample:
        """Samples at ``k ts`` for k = 0 .. ceil(duration / ts)."""
        n = int(math.ceil(self.duration / self.ts - 1e-9)) + 1
        return self.sample(np.arange(n, dtype=np.float64) * self.ts)
