# ruff: noqa: E501
"""The compiled transition: plan, compensate, simulate and score many settings in one call.

One element is one (task, settings) pair.  :func:`run_batch` runs each element
through the same compiled steps as the reference pipeline
(:func:`mk3s_gym.pipeline.run_proposed` with :func:`mk3s_gym.compensator.design`):

1. the planner (:func:`mk3s_gym.planner.kernels.plan_path`) on the task's packed
   geometry at the element's corner velocities;
2. the samples every ``ts`` up to the duration plus the settling time
   (:func:`~mk3s_gym.planner.kernels.sample_pieces`);
3. the compensator's Tustin design from the poles, and its filter
   (:func:`~mk3s_gym.compensator.iir3_block`);
4. the saturating servo (:func:`~mk3s_gym.servo.simulate_block`), the end
   effector (:func:`~mk3s_gym.kinematics.fk_velocity`) and the scores
   (:func:`~mk3s_gym.metrics.score_block`).

Steps 2-4 go block by block (:data:`BLOCK` samples), each carrying its state to the
next block, so the numbers are those of whole-run passes; a run given a reward floor
stops once an upper bound on its reward (:func:`reward_bound`) falls below it.

The compensator is designed for the task's gains (``TF_KP``, ``TF_KV``: the
nominal servo), while the taught data runs on the element's *plant*: its own
gains and exact zero-order-hold transitions (a row of ``plant``, columns
``PL_*``) and a transport delay of ``delay[e]`` whole samples (the servo sees
``u[k - d]``, ``u[0]`` before the start).  For the nominal plant (the task's
gains and transitions, no delay) the run is the nominal one, bit for bit.

Elements are independent and run in parallel (numba ``prange`` over the threads,
each taking the next element as it finishes one, longest first); each
writes only its own row of the outputs, so a batch equals its elements run one by
one, bit for bit.  Scalars per element go to one row of ``out`` (columns ``OUT_*``).
"""

from __future__ import annotations

import math
import os

import numba
import numpy as np
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic
from numpy.typing import NDArray

from ..compensator import iir3_block
from ..kinematics import fk_velocity_into
from ..metrics import (
    ACC_LAST_OUT,
    ACC_MAX_E,
    ACC_MAX_TR2,
    ACC_MAX_V2,
    ACC_SUM_E2,
    ACC_WIDTH,
    SPEED_RTOL,
    polyline_distance,
    score_block,
)
from ..planner.kernels import CART_WIDTH, PLAN_OK, plan_path, sample_pieces
from ..servo import SUBSTEPS, simulate_block

# Worker processes fork (gymnasium's AsyncVectorEnv, multiprocessing pools): GNU OpenMP is not
# fork-safe, so unless the user chose a layer, numba takes a fork-safe one.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "forksafe"  # type: ignore[attr-defined]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Columns of a task's scalar row ``task_f``.  ``TF_KP``, ``TF_KV``: the gains the compensator is
#: designed for (the task's nominal servo); the servo that runs is the element's plant (``PL_*``).
TF_TS, TF_VR_PLAN, TF_TOL, TF_SETTLE = 0, 1, 2, 3
TF_AMAX_PLAN, TF_KP, TF_KV, TF_AMAX_SERVO, TF_LINKS, TF_WP0, TF_END_Q, TF_END_P = 4, 7, 10, 13, 16, 19, 22, 25
TF_WIDTH = 28
#: Columns of an element's plant row ``plant``: its Kp and Kv (1/s) per joint, then per joint the
#: 12 numbers of its exact ZOH transitions (Ad (2, 2), Bd (2,), Ah (2, 2), Bh (2,), row-major).
PL_KP, PL_KV, PL_ZOH = 0, 3, 6
PL_ZOH_JOINT = 12
PL_WIDTH = PL_ZOH + 3 * PL_ZOH_JOINT
#: Columns of a task's offsets row ``task_i`` into the ragged arrays.
TI_CORNER, TI_LINE, TI_VIA, TI_FINE, TI_WP, TI_VT, TI_MAXPIECES, TI_MAXROWS = 0, 1, 2, 3, 4, 5, 6, 7
TI_WIDTH = 8

#: Columns of one element's output row.
(OUT_STATUS, OUT_SEGMENT, OUT_DURATION, OUT_SAMPLES, OUT_MAX_E, OUT_MS_E, OUT_MAX_TRACK, OUT_MAX_SPEED,
 OUT_LAST_OUT, OUT_SATURATED, OUT_UNREACHABLE) = range(11)  # fmt: skip
# OUT_SEGMENT holds the line (0 = before the first corner) that a rejected plan failed on.
OUT_JOINT_ACCEL = 11  # 3 columns: peak |actual| joint acceleration (rad/s^2)
OUT_COMMAND_ACCEL = 14  # 3 columns: peak |command| over whole periods (rad/s^2)
OUT_BOUND = 17  # an element stopped early (STATUS_STOPPED): the upper bound on its reward it stopped at
OUT_WIDTH = 18
#: OUT_STATUS of an element whose plan reached an unreachable point.
STATUS_UNREACHABLE = 9  # (PLAN_UNREACHABLE: a profile's grid point; this: a sample)
#: OUT_STATUS of an element stopped early: its reward is certain to be below its floor.
STATUS_STOPPED = 10

#: Columns of an element's reward-bound row ``bound``: the floor (the reward below which the run
#: may stop early; -inf: never), then what the reward needs (:func:`mk3s_gym.core.reward.reward_terms`):
#: t_ref (s), the violation cost C, the contour, saturation, overspeed and tube weights, and v_r (m/s).
BD_FLOOR, BD_T_REF, BD_COST, BD_W_CONTOUR, BD_W_SAT, BD_W_OVER, BD_W_TUBE, BD_V_R = range(8)
BD_WIDTH = 8
#: Samples per block: every stage runs a block before the next stage takes it (its arrays stay in
#: the cache, about 20 % faster than whole-run passes), and a run that may stop early checks its
#: reward's bound after each block.
BLOCK = 512


@numba.njit(cache=True)
def tustin_design(kp: float, kv: float, m1: float, m2: float, g: float, ts: float, num: FloatArray, den: FloatArray) -> None:
    """The compensator's discrete filter for one joint (eq. 16, Tustin), into num and den (4,).

    Same arithmetic, in the same order, as :func:`mk3s_gym.compensator.design`
    (numpy's ``poly``, ``chapter_coefficients`` and the closed-form bilinear transform).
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


@numba.njit(cache=True, parallel=True)
def sample_chunks(
    chunks: int, t: FloatArray, kind: IntArray, t0: FloatArray, cart: FloatArray, voff: IntArray, vs: FloatArray,
    vq: FloatArray, vqd: FloatArray, vqdd: FloatArray, duration: float, end_q: FloatArray, end_p: FloatArray,
    links: FloatArray, qr: FloatArray, pr: FloatArray, idx: IntArray, first_bad: IntArray,
) -> None:
    """:func:`~mk3s_gym.planner.kernels.sample_pieces` (q and p) over ``chunks`` blocks of samples
    in parallel; ``first_bad[c]``: block c's first unreachable sample, or -1."""
    n = t.shape[0]
    for c in numba.prange(chunks):
        lo, hi = (n * c) // chunks, (n * (c + 1)) // chunks
        dummy = np.empty((0, 3))
        b = sample_pieces(t[lo:hi], kind, t0, cart, voff, vs, vq, vqd, vqdd, duration, end_q, end_p, links,
                          qr[lo:hi], dummy, dummy, pr[lo:hi], dummy, idx[lo:hi], False)  # fmt: skip
        first_bad[c] = lo + b if b >= 0 else -1


@numba.njit(cache=True, parallel=True)
def effector_chunks(chunks: int, th: FloatArray, thd: FloatArray, links: FloatArray, p: FloatArray, v: FloatArray,
                    err: FloatArray, waypoints: FloatArray) -> None:  # fmt: skip
    """End-effector position, velocity and contour error over ``chunks`` blocks of samples in parallel."""
    n = th.shape[0]
    for c in numba.prange(chunks):
        lo, hi = (n * c) // chunks, (n * (c + 1)) // chunks
        fk_velocity_into(th[lo:hi], thd[lo:hi], links, p[lo:hi], v[lo:hi])
        err[lo:hi] = polyline_distance(p[lo:hi], waypoints)


@numba.njit(cache=True, nogil=True)  # nogil: a vector env resets its sub-envs meanwhile
def run_element(
    e: int, task_of: IntArray, task_f: FloatArray, task_i: IntArray,
    corner_wp: IntArray, corner_len: FloatArray, corner_arc: FloatArray,
    line_a: FloatArray, line_holds: NDArray[np.bool_], line_len: FloatArray, line_dir: FloatArray,
    via_off: IntArray, s: FloatArray, q: FloatArray, J: FloatArray, fine_off: IntArray, q1: FloatArray, q2: FloatArray,
    waypoints: FloatArray, vt: FloatArray, poles: FloatArray, plant: FloatArray, delay: IntArray, bound: FloatArray,
    out: FloatArray, keep: bool, t_keep: FloatArray, q_keep: FloatArray, p_keep: FloatArray, u_keep: FloatArray,
    th_keep: FloatArray, thd_keep: FloatArray, thdd_keep: FloatArray, z_keep: FloatArray, sat_keep: NDArray[np.bool_],
    ze_keep: FloatArray, ps_keep: FloatArray, vs_keep: FloatArray, chunks: int,
) -> None:
    """Run element e into ``out[e]``; with ``keep`` also copy its arrays into the ``*_keep`` buffers.

    With ``chunks`` > 1 the per-sample stages (sampling the trajectory, the end
    effector's position and velocity, the contour error) run over that many blocks of
    samples on numba's threads (:func:`sample_chunks`, :func:`effector_chunks`); every
    sample is computed alone, so the result does not depend on ``chunks``.  Inside
    :func:`run_batch`, which runs elements in parallel, ``chunks`` is 1.

    The run goes in blocks of :data:`BLOCK` samples, each stage carrying its state from
    block to block (the same numbers as one pass).  With a finite floor in ``bound[e]``
    (``BD_*`` columns), after each block an upper bound on the reward
    (:func:`reward_bound`) is checked, and once it is below the floor the run stops with
    ``STATUS_STOPPED`` and the bound in ``OUT_BOUND``: its reward is certain to be below
    the floor, whatever the samples left would do.
    """
    k = task_of[e]
    tf = task_f[k]
    ti = task_i[k]
    c_lo, c_hi = ti[TI_CORNER], task_i[k + 1, TI_CORNER]
    l_lo, l_hi = ti[TI_LINE], task_i[k + 1, TI_LINE]
    w_lo, w_hi = ti[TI_WP], task_i[k + 1, TI_WP]
    v_lo, v_hi = ti[TI_VT], task_i[k + 1, TI_VT]
    mmax, rmax = ti[TI_MAXPIECES], ti[TI_MAXROWS]
    ts = tf[TF_TS]
    kind = np.zeros(mmax, dtype=np.int64)
    t0 = np.zeros(mmax)
    pdur = np.zeros(mmax)
    cart = np.zeros((mmax, CART_WIDTH))
    voff = np.zeros(mmax + 1, dtype=np.int64)
    vs = np.zeros(rmax)
    vq = np.zeros((rmax, 3))
    vqd = np.zeros((rmax, 3))
    vqdd = np.zeros((rmax, 3))
    # Line offsets relative to this task's slice of the via and fine arrays.
    loff = via_off[l_lo: l_hi + 1] - via_off[l_lo]
    foff = fine_off[l_lo: l_hi + 1] - fine_off[l_lo]
    vlo, vhi = via_off[l_lo], via_off[l_hi]
    flo, fhi = fine_off[l_lo], fine_off[l_hi]
    status, seg, m, r, duration = plan_path(
        tf[TF_WP0: TF_WP0 + 3], corner_wp[c_lo:c_hi], corner_len[c_lo:c_hi], corner_arc[c_lo:c_hi],
        line_a[l_lo:l_hi], line_holds[l_lo:l_hi], line_len[l_lo:l_hi], line_dir[l_lo:l_hi], loff,
        s[vlo:vhi], q[vlo:vhi], J[vlo:vhi], foff, q1[flo:fhi], q2[flo:fhi], tf[TF_LINKS: TF_LINKS + 3].copy(),
        vt[e, : v_hi - v_lo],
        tf[TF_AMAX_PLAN: TF_AMAX_PLAN + 3], tf[TF_VR_PLAN], ts, kind, t0, pdur, cart, voff, vs, vq, vqd, vqdd,
    )  # fmt: skip
    row = out[e]
    row[OUT_STATUS] = status
    row[OUT_SEGMENT] = seg
    if status != PLAN_OK:
        return
    row[OUT_DURATION] = duration
    n = int(math.ceil((duration + tf[TF_SETTLE]) / ts)) + 1
    row[OUT_SAMPLES] = n
    links = tf[TF_LINKS: TF_LINKS + 3].copy()
    end_q = tf[TF_END_Q: TF_END_Q + 3].copy()
    end_p = tf[TF_END_P: TF_END_P + 3].copy()
    chunks = max(chunks, 1)
    first_bad = np.full(chunks, -1, dtype=np.int64)
    bd = bound[e]
    stops = bd[BD_FLOOR] > -math.inf
    block = BLOCK
    # The compensator (designed for the task's gains) and the plant (its own gains and transitions).
    num = np.empty((3, 4))
    den = np.empty((3, 4))
    kp = tf[TF_KP: TF_KP + 3].copy()
    kv = tf[TF_KV: TF_KV + 3].copy()
    for j in range(3):
        tustin_design(kp[j], kv[j], poles[e, 0], poles[e, 1], poles[e, 2], ts, num[j], den[j])
    pl = plant[e]
    kp_pl = pl[PL_KP: PL_KP + 3].copy()
    kv_pl = pl[PL_KV: PL_KV + 3].copy()
    amax = tf[TF_AMAX_SERVO: TF_AMAX_SERVO + 3].copy()
    Ad = np.empty((3, 2, 2))
    Ah = np.empty((3, 2, 2))
    Bd = np.empty((3, 2))
    Bh = np.empty((3, 2))
    for j in range(3):
        o = PL_ZOH + PL_ZOH_JOINT * j
        for i in range(2):
            for c in range(2):
                Ad[j, i, c] = pl[o + 2 * i + c]
                Ah[j, i, c] = pl[o + 6 + 2 * i + c]
            Bd[j, i] = pl[o + 4 + i]
            Bh[j, i] = pl[o + 10 + i]
    d = delay[e]
    # Per-sample arrays of one block only (row i: sample lo + i): a whole run's would cost more to
    # allocate and fault in than the block's stages take.  Only a delayed servo needs the taught
    # data of earlier blocks, so only then is u kept whole.
    t = np.empty(block)
    qr = np.empty((block, 3))
    pr = np.empty((block, 3))
    dummy = np.empty((0, 3))
    idx = np.empty(block, dtype=np.int64)
    dq = np.empty((block, 3))
    u_all = np.empty((n, 3)) if d > 0 else np.empty((0, 3))
    u = np.empty((block, 3))
    ud = np.empty((block, 3))
    th = np.empty((block, 3))
    thd = np.empty((block, 3))
    thdd = np.empty((block, 3))
    z = np.empty((block, 3))
    z_end = np.empty((block, 3))
    sat = np.zeros(block, dtype=np.bool_)
    p = np.empty((block, 3))
    v = np.empty((block, 3))
    err = np.empty(block)
    wps = waypoints[w_lo:w_hi].copy()
    # State carried from block to block: the filter's, the plant's, and the running scores.
    q0 = np.empty(3)
    zs = np.zeros((3, 3))
    x = np.empty((3, 2))
    acc = np.zeros(ACC_WIDTH)
    acc[ACC_LAST_OUT] = -1.0
    cnt = 0
    ja = np.zeros(3)
    ca = np.zeros(3)
    for lo in range(0, n, block):
        hi = min(n, lo + block)
        b = hi - lo
        for i in range(b):
            t[i] = float(lo + i) * ts  # np.arange(n) * ts's numbers
            sat[i] = False
        if chunks > 1:
            sample_chunks(chunks, t[:b], kind[:m], t0[:m], cart[:m], voff[: m + 1], vs[:r], vq[:r], vqd[:r],
                          vqdd[:r], duration, end_q, end_p, links, qr[:b], pr[:b], idx[:b], first_bad)  # fmt: skip
        else:
            first_bad[0] = sample_pieces(t[:b], kind[:m], t0[:m], cart[:m], voff[: m + 1], vs[:r], vq[:r], vqd[:r],
                                         vqdd[:r], duration, end_q, end_p, links, qr[:b], dummy, dummy, pr[:b],
                                         dummy, idx[:b], False)  # fmt: skip
        for c in range(chunks):
            if first_bad[c] >= 0:
                row[OUT_STATUS] = STATUS_UNREACHABLE
                row[OUT_UNREACHABLE] = lo + first_bad[c]
                return
        if lo == 0:
            for j in range(3):
                q0[j] = qr[0, j]
                x[j, 0] = q0[j]  # the servo starts at rest where the trajectory starts
                x[j, 1] = 0.0
        for i in range(b):
            for j in range(3):
                dq[i, j] = qr[i, j] - q0[j]
        if d > 0:  # transport delay: the servo holds u[0] (at rest at the start) for the first d samples
            iir3_block(num, den, dq[:b], q0, u_all[lo:hi], 0, b, zs)
            for i in range(b):
                src = lo + i - d if lo + i >= d else 0
                for j in range(3):
                    u[i, j] = u_all[lo + i, j]
                    ud[i, j] = u_all[src, j]
            simulate_block(ud, 0, b, x, kp_pl, kv_pl, amax, Ad, Bd, Ah, Bh, ts / SUBSTEPS, SUBSTEPS, th, thd,
                           thdd, z, sat, z_end)  # fmt: skip
        else:
            iir3_block(num, den, dq, q0, u, 0, b, zs)
            simulate_block(u, 0, b, x, kp_pl, kv_pl, amax, Ad, Bd, Ah, Bh, ts / SUBSTEPS, SUBSTEPS, th, thd,
                           thdd, z, sat, z_end)  # fmt: skip
        if chunks > 1:
            effector_chunks(chunks, th[:b], thd[:b], links, p[:b], v[:b], err[:b], wps)
        else:
            fk_velocity_into(th[:b], thd[:b], links, p[:b], v[:b])
            err[:b] = polyline_distance(p[:b], wps)
        score_block(err, p, v, pr, end_p, tf[TF_TOL], 0, b, acc, lo)
        for i in range(b):
            if sat[i]:
                cnt += 1
            for j in range(3):
                ja[j] = max(ja[j], abs(thdd[i, j]))
                ca[j] = max(ca[j], abs(z[i, j]), abs(z_end[i, j]))
        if keep:
            t_keep[lo:hi] = t[:b]
            q_keep[lo:hi] = qr[:b]
            p_keep[lo:hi] = pr[:b]
            u_keep[lo:hi] = u[:b]
            th_keep[lo:hi] = th[:b]
            thd_keep[lo:hi] = thd[:b]
            thdd_keep[lo:hi] = thdd[:b]
            z_keep[lo:hi] = z[:b]
            sat_keep[lo:hi] = sat[:b]
            ze_keep[lo:hi] = z_end[:b]
            ps_keep[lo:hi] = p[:b]
            vs_keep[lo:hi] = v[:b]
        if stops and hi < n:
            ub = reward_bound(acc, cnt, n, ts, tf[TF_TOL], bd)
            if ub < bd[BD_FLOOR] - STOP_SLACK * max(1.0, abs(bd[BD_FLOOR])):
                row[OUT_STATUS] = STATUS_STOPPED
                row[OUT_BOUND] = ub
                return
    row[OUT_MAX_E] = acc[ACC_MAX_E]
    row[OUT_MS_E] = acc[ACC_SUM_E2] / n
    row[OUT_MAX_TRACK] = math.sqrt(acc[ACC_MAX_TR2])
    row[OUT_MAX_SPEED] = math.sqrt(acc[ACC_MAX_V2])
    row[OUT_LAST_OUT] = acc[ACC_LAST_OUT]
    row[OUT_SATURATED] = cnt
    for j in range(3):
        row[OUT_JOINT_ACCEL + j] = ja[j]
        row[OUT_COMMAND_ACCEL + j] = ca[j]


#: Relative slack on the floor before a run stops early: the bound and the reward are sums of
#: the same terms in another order, equal to about 1e-15; this is far above that.
STOP_SLACK = 1.0e-9


@numba.njit(cache=True)
def reward_bound(acc: FloatArray, saturated: int, n: int, ts: float, tol: float, bd: FloatArray) -> float:
    """An upper bound on the reward of a run from its first samples' running scores.

    The reward (:func:`mk3s_gym.core.reward.reward_terms`) falls as the run's max contour
    error, saturated samples, max speed and last sample outside the end ball grow, and the
    samples left can only make them grow; so the reward with the scores so far, the cycle
    time at least up to the last sample outside the ball (an unsettled run's horizon is
    longer still), bounds it from above.  Needs non-negative weights (``bd``'s ``BD_*``).
    """
    last = acc[ACC_LAST_OUT]
    cycle = (last + 1.0) * ts if last >= 0.0 else 0.0
    e = acc[ACC_MAX_E] / tol
    cost = bd[BD_COST]
    ub = -cycle / bd[BD_T_REF] - bd[BD_W_CONTOUR] * e
    if saturated > 0:
        ub -= cost + bd[BD_W_SAT] * (saturated / n)
    over = math.sqrt(acc[ACC_MAX_V2]) / bd[BD_V_R] - 1.0
    if over > SPEED_RTOL:
        ub -= cost + bd[BD_W_OVER] * over
    if e > 1.0:
        ub -= cost + bd[BD_W_TUBE] * (e - 1.0)
    return ub


@numba.njit(cache=True)
def estimated_samples(e: int, task_of: IntArray, task_f: FloatArray, task_i: IntArray, corner_wp: IntArray,
                      corner_len: FloatArray, line_len: FloatArray, vt: FloatArray) -> float:  # fmt: skip
    """A rough count of element e's samples, for scheduling only: its lines at v_r, its arcs at their
    corner speeds, and the settling time, over the sample time.  (The lines' speed-ups and slow-downs
    are left out; a run's cost grows with its samples, and a batch's spread comes mostly from its
    arcs, whose speeds run from 0.2 % to 100 % of v_r.)"""
    k = task_of[e]
    tf = task_f[k]
    c_lo, c_hi = task_i[k, TI_CORNER], task_i[k + 1, TI_CORNER]
    l_lo, l_hi = task_i[k, TI_LINE], task_i[k + 1, TI_LINE]
    t = tf[TF_SETTLE]
    for i in range(l_lo, l_hi):
        t += line_len[i] / tf[TF_VR_PLAN]
    for c in range(c_lo, c_hi):
        t += corner_len[c] / max(vt[e, corner_wp[c] - 1], 1e-12)
    return t / tf[TF_TS]


@intrinsic
def fetch_add(typingctx, counter, index, value):  # type: ignore[no-untyped-def]
    """``counter[index] += value`` as one atomic read-modify-write; returns the old value.  The
    threads of :func:`run_batch` take their elements from one shared counter with it.  ``counter``:
    a 1-D int64 array; ``index`` and ``value``: integers."""
    if not (isinstance(counter, types.Array) and counter.ndim == 1 and counter.dtype == types.int64):
        return None
    if not (isinstance(index, types.Integer) and isinstance(value, types.Integer)):
        return None
    sig = types.int64(counter, index, value)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        i = context.cast(builder, args[1], signature.args[1], types.intp)
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [i])
        v = context.cast(builder, args[2], signature.args[2], types.int64)
        return builder.atomic_rmw("add", ptr, v, "seq_cst")

    return sig, codegen


@numba.njit(cache=True, parallel=True, nogil=True)  # nogil: a vector env resets its sub-envs meanwhile
def run_batch(
    task_of: IntArray, task_f: FloatArray, task_i: IntArray,
    corner_wp: IntArray, corner_len: FloatArray, corner_arc: FloatArray,
    line_a: FloatArray, line_holds: NDArray[np.bool_], line_len: FloatArray, line_dir: FloatArray,
    via_off: IntArray, s: FloatArray, q: FloatArray, J: FloatArray, fine_off: IntArray, q1: FloatArray, q2: FloatArray,
    waypoints: FloatArray, vt: FloatArray, poles: FloatArray, plant: FloatArray, delay: IntArray, bound: FloatArray,
    out: FloatArray, threads: int,
) -> None:
    """Every element of the batch, on ``threads`` threads (``numba.get_num_threads()``: an argument, since
    a kernel that asks numba itself cannot be cached), into ``out`` (shape (N, OUT_WIDTH)).

    The elements' costs differ by orders of magnitude (a slow corner speed runs a minute of
    trajectory, a losing run of the search stops early), so rather than numba's equal split
    of the index range, each thread takes the next element from a shared counter
    (:func:`fetch_add`) as it finishes one, the longest by :func:`estimated_samples` first.
    Elements are independent and each writes only its own row, so the rows do not depend on
    which thread ran them.
    """
    e3 = np.empty((0, 3))
    e1 = np.empty(0)
    eb = np.empty(0, dtype=np.bool_)
    n = task_of.shape[0]
    threads = max(1, min(threads, n))
    cost = np.empty(n)
    for e in range(n):
        cost[e] = estimated_samples(e, task_of, task_f, task_i, corner_wp, corner_len, line_len, vt)
    order = np.argsort(-cost, kind="mergesort")
    taken = np.zeros(1, dtype=np.int64)
    for _ in numba.prange(threads):
        while True:
            j = fetch_add(taken, 0, 1)
            if j >= n:
                break
            run_element(order[j], task_of, task_f, task_i, corner_wp, corner_len, corner_arc, line_a, line_holds,
                        line_len, line_dir, via_off, s, q, J, fine_off, q1, q2, waypoints, vt, poles, plant, delay,
                        bound, out, False, e1, e3, e3, e3, e3, e3, e3, e3, eb, e3, e3, e3, 1)  # fmt: skip


@numba.njit(cache=True)
def plan_only(
    task_f: FloatArray, corner_wp: IntArray, corner_len: FloatArray, corner_arc: FloatArray,
    line_a: FloatArray, line_holds: NDArray[np.bool_], line_len: FloatArray, line_dir: FloatArray,
    via_off: IntArray, s: FloatArray, q: FloatArray, J: FloatArray, fine_off: IntArray, q1: FloatArray, q2: FloatArray,
    vt: FloatArray, max_pieces: int, max_rows: int,
) -> tuple[int, int, float]:
    """Only the plan of one task (its packed arrays, offsets from 0) at ``vt``: (status, line, duration s)."""
    kind = np.zeros(max_pieces, dtype=np.int64)
    t0 = np.zeros(max_pieces)
    pdur = np.zeros(max_pieces)
    cart = np.zeros((max_pieces, CART_WIDTH))
    voff = np.zeros(max_pieces + 1, dtype=np.int64)
    vs = np.zeros(max_rows)
    vq = np.zeros((max_rows, 3))
    vqd = np.zeros((max_rows, 3))
    vqdd = np.zeros((max_rows, 3))
    status, line, _, _, duration = plan_path(
        task_f[TF_WP0: TF_WP0 + 3], corner_wp, corner_len, corner_arc, line_a, line_holds, line_len, line_dir,
        via_off, s, q, J, fine_off, q1, q2, task_f[TF_LINKS: TF_LINKS + 3].copy(), vt,
        task_f[TF_AMAX_PLAN: TF_AMAX_PLAN + 3], task_f[TF_VR_PLAN],
        task_f[TF_TS], kind, t0, pdur, cart, voff, vs, vq, vqd, vqdd,
    )  # fmt: skip
    return status, line, duration
