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

One element alone can share its run between two threads (:func:`run_element_pair`): one
samples the trajectory while the other runs the servo a block behind and scores, and both
compute effector blocks.  Each sample is still computed once, by the same steps in the same
order, so its row is :func:`run_element`'s, bit for bit.
"""

from __future__ import annotations

import math
import os

import numba
import numpy as np
from numpy.typing import NDArray

from ..compensator import iir3_block, tustin_design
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
from .atomics import atomic_load, atomic_store, claim_below, fetch_add, relax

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
def plan_into(
    e: int, task_of: IntArray, task_f: FloatArray, task_i: IntArray,
    corner_wp: IntArray, corner_len: FloatArray, corner_arc: FloatArray,
    line_a: FloatArray, line_holds: NDArray[np.bool_], line_len: FloatArray, line_dir: FloatArray,
    via_off: IntArray, s: FloatArray, q: FloatArray, J: FloatArray, fine_off: IntArray, q1: FloatArray, q2: FloatArray,
    vt: FloatArray, kind: IntArray, t0: FloatArray, pdur: FloatArray, cart: FloatArray, voff: IntArray,
    vs: FloatArray, vq: FloatArray, vqd: FloatArray, vqdd: FloatArray,
) -> tuple[int, int, int, int, float]:
    """Element e's plan into the piece buffers ``kind`` to ``vqdd`` (the task's ``TI_MAXPIECES`` and
    ``TI_MAXROWS`` long; zeroed first): ``(status, line, pieces, rows, duration s)``, as
    :func:`~mk3s_gym.planner.kernels.plan_path` returns them."""
    k = task_of[e]
    tf = task_f[k]
    ti = task_i[k]
    c_lo, c_hi = ti[TI_CORNER], task_i[k + 1, TI_CORNER]
    l_lo, l_hi = ti[TI_LINE], task_i[k + 1, TI_LINE]
    v_lo, v_hi = ti[TI_VT], task_i[k + 1, TI_VT]
    kind[:] = 0
    t0[:] = 0.0
    pdur[:] = 0.0
    cart[:] = 0.0
    voff[:] = 0
    vs[:] = 0.0
    vq[:] = 0.0
    vqd[:] = 0.0
    vqdd[:] = 0.0
    # Line offsets relative to this task's slice of the via and fine arrays.
    loff = via_off[l_lo: l_hi + 1] - via_off[l_lo]
    foff = fine_off[l_lo: l_hi + 1] - fine_off[l_lo]
    vlo, vhi = via_off[l_lo], via_off[l_hi]
    flo, fhi = fine_off[l_lo], fine_off[l_hi]
    return plan_path(
        tf[TF_WP0: TF_WP0 + 3], corner_wp[c_lo:c_hi], corner_len[c_lo:c_hi], corner_arc[c_lo:c_hi],
        line_a[l_lo:l_hi], line_holds[l_lo:l_hi], line_len[l_lo:l_hi], line_dir[l_lo:l_hi], loff,
        s[vlo:vhi], q[vlo:vhi], J[vlo:vhi], foff, q1[flo:fhi], q2[flo:fhi], tf[TF_LINKS: TF_LINKS + 3].copy(),
        vt[e, : v_hi - v_lo],
        tf[TF_AMAX_PLAN: TF_AMAX_PLAN + 3], tf[TF_VR_PLAN], tf[TF_TS], kind, t0, pdur, cart, voff, vs, vq, vqd, vqdd,
    )  # fmt: skip


@numba.njit(cache=True)
def plan_element(
    e: int, task_of: IntArray, task_f: FloatArray, task_i: IntArray,
    corner_wp: IntArray, corner_len: FloatArray, corner_arc: FloatArray,
    line_a: FloatArray, line_holds: NDArray[np.bool_], line_len: FloatArray, line_dir: FloatArray,
    via_off: IntArray, s: FloatArray, q: FloatArray, J: FloatArray, fine_off: IntArray, q1: FloatArray, q2: FloatArray,
    vt: FloatArray,
):  # type: ignore[no-untyped-def]
    """Element e's plan (:func:`plan_into`) in new buffers: ``(status, line, pieces, rows, duration,
    kind, t0, cart, voff, vs, vq, vqd, vqdd)``."""
    ti = task_i[task_of[e]]
    mmax, rmax = ti[TI_MAXPIECES], ti[TI_MAXROWS]
    # plan_into zeroes them
    kind = np.empty(mmax, dtype=np.int64)
    t0 = np.empty(mmax)
    pdur = np.empty(mmax)
    cart = np.empty((mmax, CART_WIDTH))
    voff = np.empty(mmax + 1, dtype=np.int64)
    vs = np.empty(rmax)
    vq = np.empty((rmax, 3))
    vqd = np.empty((rmax, 3))
    vqdd = np.empty((rmax, 3))
    status, seg, m, r, duration = plan_into(
        e, task_of, task_f, task_i, corner_wp, corner_len, corner_arc, line_a, line_holds, line_len, line_dir,
        via_off, s, q, J, fine_off, q1, q2, vt, kind, t0, pdur, cart, voff, vs, vq, vqd, vqdd,
    )  # fmt: skip
    return status, seg, m, r, duration, kind, t0, cart, voff, vs, vq, vqd, vqdd


@numba.njit(cache=True)
def servo_setup(tf: FloatArray, pole: FloatArray, pl: FloatArray):  # type: ignore[no-untyped-def]
    """The compensator designed for the task's gains (row ``tf``) at the poles ``pole`` (3,), and
    the plant of row ``pl`` (``PL_*``): ``(num, den, kp, kv, amax, Ad, Bd, Ah, Bh)``."""
    ts = tf[TF_TS]
    num = np.empty((3, 4))
    den = np.empty((3, 4))
    kp = tf[TF_KP: TF_KP + 3].copy()
    kv = tf[TF_KV: TF_KV + 3].copy()
    for j in range(3):
        tustin_design(kp[j], kv[j], pole[0], pole[1], pole[2], ts, num[j], den[j])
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
    return num, den, kp_pl, kv_pl, amax, Ad, Bd, Ah, Bh


@numba.njit(cache=True)
def servo_block(
    qr: FloatArray, qo: int, q0: FloatArray, dq: FloatArray, num: FloatArray, den: FloatArray, zs: FloatArray,
    u: FloatArray, uo: int, ud: FloatArray, d: int, x: FloatArray, kp: FloatArray, kv: FloatArray,
    amax: FloatArray, Ad: FloatArray, Bd: FloatArray, Ah: FloatArray, Bh: FloatArray, ts: float,
    th: FloatArray, thd: FloatArray, thdd: FloatArray, z: FloatArray, sat: NDArray[np.bool_], z_end: FloatArray,
    so: int, b: int, lo: int,
) -> None:
    """The compensator and the servo over one block of ``b`` samples, from sample ``lo``: the
    trajectory's joint angles are rows ``qo:qo+b`` of ``qr``, the taught data goes to rows
    ``uo:uo+b`` of ``u`` and the servo's arrays to rows ``so:so+b``.  ``zs`` (filter) and ``x``
    (plant) carry the state from block to block; with a delay of ``d`` > 0 samples ``u`` holds
    the whole run's taught data (rows = samples) and the servo sees ``u[lo + i - d]``."""
    for i in range(b):
        sat[so + i] = False
        for j in range(3):
            dq[i, j] = qr[qo + i, j] - q0[j]
    iir3_block(num, den, dq[:b], q0, u[uo: uo + b], 0, b, zs)
    if d > 0:  # transport delay: the servo holds u[0] (at rest at the start) for the first d samples
        for i in range(b):
            src = lo + i - d if lo + i >= d else 0
            for j in range(3):
                ud[i, j] = u[src, j]
        src_u = ud[:b]
    else:
        src_u = u[uo: uo + b]
    simulate_block(src_u, 0, b, x, kp, kv, amax, Ad, Bd, Ah, Bh, ts / SUBSTEPS, SUBSTEPS, th[so: so + b],
                   thd[so: so + b], thdd[so: so + b], z[so: so + b], sat[so: so + b], z_end[so: so + b])  # fmt: skip


@numba.njit(cache=True)
def score_count(
    err: FloatArray, p: FloatArray, v: FloatArray, pr: FloatArray, thdd: FloatArray, z: FloatArray,
    z_end: FloatArray, sat: NDArray[np.bool_], end_p: FloatArray, tol: float, so: int, b: int, lo: int,
    acc: FloatArray, ja: FloatArray, ca: FloatArray,
) -> int:
    """Fold one block (rows ``so:so+b``, samples from ``lo``) into the running scores ``acc``
    and the peak joint (``ja``) and command (``ca``) accelerations; returns its saturated samples."""
    score_block(err, p, v, pr, end_p, tol, so, so + b, acc, lo - so)
    cnt = 0
    for i in range(so, so + b):
        if sat[i]:
            cnt += 1
        for j in range(3):
            ja[j] = max(ja[j], abs(thdd[i, j]))
            ca[j] = max(ca[j], abs(z[i, j]), abs(z_end[i, j]))
    return cnt


@numba.njit(cache=True)
def finish_row(row: FloatArray, acc: FloatArray, n: int, cnt: int, ja: FloatArray, ca: FloatArray) -> None:
    """An element's scores into its output row (``OUT_*`` columns)."""
    row[OUT_MAX_E] = acc[ACC_MAX_E]
    row[OUT_MS_E] = acc[ACC_SUM_E2] / n
    row[OUT_MAX_TRACK] = math.sqrt(acc[ACC_MAX_TR2])
    row[OUT_MAX_SPEED] = math.sqrt(acc[ACC_MAX_V2])
    row[OUT_LAST_OUT] = acc[ACC_LAST_OUT]
    row[OUT_SATURATED] = cnt
    for j in range(3):
        row[OUT_JOINT_ACCEL + j] = ja[j]
        row[OUT_COMMAND_ACCEL + j] = ca[j]


@numba.njit(cache=True, nogil=True)  # nogil: a vector env resets its sub-envs meanwhile
def run_element(
    e: int, task_of: IntArray, task_f: FloatArray, task_i: IntArray,
    corner_wp: IntArray, corner_len: FloatArray, corner_arc: FloatArray,
    line_a: FloatArray, line_holds: NDArray[np.bool_], line_len: FloatArray, line_dir: FloatArray,
    via_off: IntArray, s: FloatArray, q: FloatArray, J: FloatArray, fine_off: IntArray, q1: FloatArray, q2: FloatArray,
    waypoints: FloatArray, vt: FloatArray, poles: FloatArray, plant: FloatArray, delay: IntArray, bound: FloatArray,
    out: FloatArray, keep: bool, t_keep: FloatArray, q_keep: FloatArray, p_keep: FloatArray, u_keep: FloatArray,
    th_keep: FloatArray, thd_keep: FloatArray, thdd_keep: FloatArray, z_keep: FloatArray, sat_keep: NDArray[np.bool_],
    ze_keep: FloatArray, ps_keep: FloatArray, vs_keep: FloatArray,
) -> None:
    """Run element e into ``out[e]``; with ``keep`` also copy its arrays into the ``*_keep`` buffers.

    The run goes in blocks of :data:`BLOCK` samples, each stage carrying its state from
    block to block (the same numbers as one pass).  With a finite floor in ``bound[e]``
    (``BD_*`` columns), after each block an upper bound on the reward
    (:func:`reward_bound`) is checked, and once it is below the floor the run stops with
    ``STATUS_STOPPED`` and the bound in ``OUT_BOUND``: its reward is certain to be below
    the floor, whatever the samples left would do.
    """
    status, seg, m, r, duration, kind, t0, cart, voff, vs, vq, vqd, vqdd = plan_element(
        e, task_of, task_f, task_i, corner_wp, corner_len, corner_arc, line_a, line_holds, line_len, line_dir,
        via_off, s, q, J, fine_off, q1, q2, vt,
    )  # fmt: skip
    k = task_of[e]
    tf = task_f[k]
    ts = tf[TF_TS]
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
    bd = bound[e]
    stops = bd[BD_FLOOR] > -math.inf
    block = BLOCK
    num, den, kp_pl, kv_pl, amax, Ad, Bd, Ah, Bh = servo_setup(tf, poles[e], plant[e])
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
    u = np.empty((n, 3)) if d > 0 else np.empty((block, 3))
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
    wps = waypoints[task_i[k, TI_WP]: task_i[k + 1, TI_WP]].copy()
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
        bad = sample_pieces(t[:b], kind[:m], t0[:m], cart[:m], voff[: m + 1], vs[:r], vq[:r], vqd[:r], vqdd[:r],
                            duration, end_q, end_p, links, qr[:b], dummy, dummy, pr[:b], dummy, idx[:b], False)  # fmt: skip
        if bad >= 0:
            row[OUT_STATUS] = STATUS_UNREACHABLE
            row[OUT_UNREACHABLE] = lo + bad
            return
        if lo == 0:
            for j in range(3):
                q0[j] = qr[0, j]
                x[j, 0] = q0[j]  # the servo starts at rest where the trajectory starts
                x[j, 1] = 0.0
        uo = lo if d > 0 else 0
        servo_block(qr, 0, q0, dq, num, den, zs, u, uo, ud, d, x, kp_pl, kv_pl, amax, Ad, Bd, Ah, Bh, ts,
                    th, thd, thdd, z, sat, z_end, 0, b, lo)  # fmt: skip
        fk_velocity_into(th[:b], thd[:b], links, p[:b], v[:b])
        err[:b] = polyline_distance(p[:b], wps)
        cnt += score_count(err, p, v, pr, thdd, z, z_end, sat, end_p, tf[TF_TOL], 0, b, lo, acc, ja, ca)
        if keep:
            t_keep[lo:hi] = t[:b]
            q_keep[lo:hi] = qr[:b]
            p_keep[lo:hi] = pr[:b]
            u_keep[lo:hi] = u[uo: uo + b]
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
    finish_row(row, acc, n, cnt, ja, ca)


# --------------------------------------------------------------------------- one element, two threads

#: Slots of the row ``sync`` (int64) that the threads of :func:`run_element_pair` share, each read
#: and written atomically: how many have arrived; the plan's state (``PAIR_*``); its pieces and
#: interval rows; claims on sample blocks; claims on the servo; blocks through the servo; claims
#: on effector blocks; an unreachable sample was found; the samples a too-small workspace needs.
(SY_ARRIVED, SY_STATE, SY_PIECES, SY_ROWS, SY_SAMPLE, SY_SERVO, SY_SERVOED, SY_EFFECT, SY_ABORT,
 SY_NEED) = range(10)  # fmt: skip
SY_WIDTH = 10
#: ``sync[SY_STATE]``: the plan is being made; it is made (the other thread may start); nothing to do.
PAIR_PLANNING, PAIR_GO, PAIR_DONE = 0, 1, 2
#: ``sampled[j]`` of block j: not yet; sampled; it holds an unreachable sample (its index in ``bad[j]``).
BLOCK_PENDING, BLOCK_SAMPLED, BLOCK_UNREACHABLE = 0, 1, 2


@numba.njit(cache=True, inline="always")
def _claim(sync: IntArray, slot: int) -> int:
    """Claim the next unit of ``sync[slot]``: its value before the claim."""
    return fetch_add(sync, slot, 1)


@numba.njit(cache=True)
def pair_sample(
    sync: IntArray, sampled: IntArray, bad: IntArray, tf: FloatArray, n: int, duration: float, kind: IntArray,
    t0: FloatArray, cart: FloatArray, voff: IntArray, vs: FloatArray, vq: FloatArray, vqd: FloatArray,
    vqdd: FloatArray, qr: FloatArray, pr: FloatArray, t: FloatArray, idx: IntArray,
) -> bool:
    """Claim and sample the next block of the plan (its pieces, trimmed); False if none is left or
    an unreachable sample has ended the run."""
    if atomic_load(sync, SY_ABORT) != 0:
        return False
    lo = _claim(sync, SY_SAMPLE) * BLOCK
    if lo >= n:
        return False
    j = lo // BLOCK
    hi = min(n, lo + BLOCK)
    b = hi - lo
    ts = tf[TF_TS]
    for i in range(b):
        t[i] = float(lo + i) * ts  # np.arange(n) * ts's numbers
    dummy = np.empty((0, 3))
    first = sample_pieces(t[:b], kind, t0, cart, voff, vs, vq, vqd, vqdd, duration, tf[TF_END_Q: TF_END_Q + 3].copy(),
                          tf[TF_END_P: TF_END_P + 3].copy(), tf[TF_LINKS: TF_LINKS + 3].copy(), qr[lo:hi], dummy,
                          dummy, pr[lo:hi], dummy, idx[:b], False)  # fmt: skip
    if first >= 0:
        bad[j] = lo + first
        atomic_store(sampled, j, BLOCK_UNREACHABLE)
        atomic_store(sync, SY_ABORT, 1)
        return False
    atomic_store(sampled, j, BLOCK_SAMPLED)
    return True


@numba.njit(cache=True)
def pair_servo_block(
    bi: int, n: int, d: int, setup, qr: FloatArray, u: FloatArray,  # type: ignore[no-untyped-def]
    th: FloatArray, thd: FloatArray, thdd: FloatArray, z: FloatArray, z_end: FloatArray, sat: NDArray[np.bool_],
    q0: FloatArray, zs: FloatArray, x: FloatArray, dq: FloatArray, ud: FloatArray, ts: float,
) -> None:
    """Block bi through the compensator and the servo (``setup``: :func:`servo_setup`'s), from the
    state ``q0``, ``zs``, ``x`` that the blocks before left."""
    num, den, kp_pl, kv_pl, amax, Ad, Bd, Ah, Bh = setup
    lo = bi * BLOCK
    b = min(n, lo + BLOCK) - lo
    if bi == 0:
        for j in range(3):
            q0[j] = qr[0, j]
            x[j, 0] = q0[j]  # the servo starts at rest where the trajectory starts
            x[j, 1] = 0.0
    servo_block(qr, lo, q0, dq, num, den, zs, u, lo, ud, d, x, kp_pl, kv_pl, amax, Ad, Bd, Ah, Bh, ts,
                th, thd, thdd, z, sat, z_end, lo, b, lo)  # fmt: skip


@numba.njit(cache=True)
def pair_effector(
    j: int, n: int, tf: FloatArray, wps: FloatArray, th: FloatArray, thd: FloatArray, p: FloatArray, v: FloatArray,
    err: FloatArray, done: IntArray,
) -> None:
    """Block j's end effector and contour error (the servo has run it), then marks it done."""
    lo = j * BLOCK
    hi = min(n, lo + BLOCK)
    fk_velocity_into(th[lo:hi], thd[lo:hi], tf[TF_LINKS: TF_LINKS + 3].copy(), p[lo:hi], v[lo:hi])
    err[lo:hi] = polyline_distance(p[lo:hi], wps)
    atomic_store(done, j, 1)


@numba.njit(cache=True)
def pair_work(
    first: bool, e: int, n: int, duration: float, tf: FloatArray, wps: FloatArray, poles: FloatArray,
    plant: FloatArray, delay: IntArray, qr: FloatArray, pr: FloatArray, u: FloatArray, th: FloatArray,
    thd: FloatArray, thdd: FloatArray, z: FloatArray, z_end: FloatArray, sat: NDArray[np.bool_], p: FloatArray,
    v: FloatArray, err: FloatArray, kind: IntArray, t0: FloatArray, cart: FloatArray, voff: IntArray,
    vs: FloatArray, vq: FloatArray, vqd: FloatArray, vqdd: FloatArray, sync: IntArray, sampled: IntArray,
    bad: IntArray, done: IntArray, row: FloatArray,
) -> None:
    """A thread's share of :func:`run_element_pair` once the plan is made (``first``: the caller that
    made it); the plan's pieces are trimmed to their used length.

    The thread that owns the servo runs each block through it as soon as the block is sampled,
    computes effector blocks the other has not taken, and scores the blocks in order: the
    servo's arrays stay in its cache.  The second caller takes the servo on arrival, and samples
    blocks while the next one for the servo is not yet sampled; the first samples while blocks
    are left, then takes the servo if no one has, or else effector blocks."""
    nb = (n + BLOCK - 1) // BLOCK
    ts = tf[TF_TS]
    t = np.empty(BLOCK)
    idx = np.empty(BLOCK, dtype=np.int64)
    dq = np.empty((BLOCK, 3))
    ud = np.empty((BLOCK, 3))
    q0 = np.empty(3)
    zs = np.zeros((3, 3))
    x = np.empty((3, 2))
    d = delay[e]
    servo = (not first) and _claim(sync, SY_SERVO) == 0
    setup = servo_setup(tf, poles[e], plant[e])
    end_p = tf[TF_END_P: TF_END_P + 3].copy()
    acc = np.zeros(ACC_WIDTH)
    acc[ACC_LAST_OUT] = -1.0
    cnt = 0
    ja = np.zeros(3)
    ca = np.zeros(3)
    nxt = 0  # the next block through the servo (its owner's)
    scored = 0
    sampling = first
    helping = not first  # the second caller: also samples while its servo waits
    while True:
        if sampling:
            sampling = pair_sample(sync, sampled, bad, tf, n, duration, kind, t0, cart, voff, vs, vq, vqd, vqdd, qr,
                                   pr, t, idx)  # fmt: skip
            if sampling:
                continue
        if first and not servo and _claim(sync, SY_SERVO) == 0:
            servo = True  # no second caller has taken it: this thread scores (or reports) too
        if atomic_load(sync, SY_ABORT) != 0:
            if servo:
                _report_unreachable(row, sampled, bad)
            return
        if servo and nxt < nb and atomic_load(sampled, nxt) == BLOCK_SAMPLED:
            pair_servo_block(nxt, n, d, setup, qr, u, th, thd, thdd, z, z_end, sat, q0, zs, x, dq, ud, ts)
            nxt += 1
            atomic_store(sync, SY_SERVOED, nxt)
            continue
        if helping:
            # The servo waits for a block the sampler has not finished: sample one meanwhile (the
            # sampling is most of a run's work, the servo a sequential part of the rest).
            helping = pair_sample(sync, sampled, bad, tf, n, duration, kind, t0, cart, voff, vs, vq, vqd, vqdd, qr,
                                  pr, t, idx)  # fmt: skip
            if helping:
                continue
        j = claim_below(sync, SY_EFFECT, SY_SERVOED)
        if j >= 0:
            pair_effector(j, n, tf, wps, th, thd, p, v, err, done)
        if not servo:
            if j < 0:
                if atomic_load(sync, SY_EFFECT) >= nb:
                    return  # every effector block is taken: the servo's owner finishes
                relax()
            continue
        before = scored
        while scored < nb and atomic_load(done, scored) != 0:  # score, in order, every block done so far
            lo = scored * BLOCK
            cnt += score_count(err, p, v, pr, thdd, z, z_end, sat, end_p, tf[TF_TOL], lo, min(n, lo + BLOCK) - lo,
                               lo, acc, ja, ca)  # fmt: skip
            scored += 1
        if scored == nb:
            finish_row(row, acc, n, cnt, ja, ca)
            return
        if j < 0 and scored == before:
            relax()


@numba.njit(cache=True)
def _report_unreachable(row: FloatArray, sampled: IntArray, bad: IntArray) -> None:
    """The first unreachable sample into ``row``: every block before the first that holds one was
    claimed before it, so each is (or soon will be) marked sampled."""
    j = 0
    while True:
        st = atomic_load(sampled, j)
        if st == BLOCK_UNREACHABLE:
            break
        if st == BLOCK_SAMPLED:
            j += 1
        else:
            relax()
    row[OUT_STATUS] = STATUS_UNREACHABLE
    row[OUT_UNREACHABLE] = bad[j]


@numba.njit(cache=True, nogil=True)
def run_element_pair(
    e: int, task_of: IntArray, task_f: FloatArray, task_i: IntArray,
    corner_wp: IntArray, corner_len: FloatArray, corner_arc: FloatArray,
    line_a: FloatArray, line_holds: NDArray[np.bool_], line_len: FloatArray, line_dir: FloatArray,
    via_off: IntArray, s: FloatArray, q: FloatArray, J: FloatArray, fine_off: IntArray, q1: FloatArray, q2: FloatArray,
    waypoints: FloatArray, vt: FloatArray, poles: FloatArray, plant: FloatArray, delay: IntArray, bound: FloatArray,
    out: FloatArray, qr: FloatArray, pr: FloatArray, u: FloatArray, th: FloatArray, thd: FloatArray,
    thdd: FloatArray, z: FloatArray, z_end: FloatArray, sat: NDArray[np.bool_], p: FloatArray, v: FloatArray,
    err: FloatArray, kind: IntArray, t0: FloatArray, pdur: FloatArray, cart: FloatArray, voff: IntArray,
    vs: FloatArray, vq: FloatArray, vqd: FloatArray, vqdd: FloatArray,
    sync: IntArray, sampled: IntArray, bad: IntArray, done: IntArray,
) -> None:
    """:func:`run_element` (no early stop: ``bound`` is not read) shared by the threads that call it
    with the same arguments, ``sync`` (``SY_WIDTH``) and ``sampled`` and ``done`` zeroed; the same
    ``out[e]``, bit for bit.

    Each sample's numbers are computed once, by the same steps in the same order as in
    :func:`run_element`, whichever thread computes them.  The first caller plans, into the plan
    buffers ``kind`` to ``vqdd`` (at least the task's ``TI_MAXPIECES`` and ``TI_MAXROWS`` long),
    and samples the trajectory block by block (:func:`pair_work`).  The second caller takes the
    servo, runs each block through it as soon as that block is sampled and scores the blocks in
    order; if no second caller has come by the time every block is sampled, the first takes the
    servo.  Both take effector blocks that the servo has run.  A thread waits (spinning) only on
    work another thread has taken, so one caller alone runs the whole element, and a second that
    arrives late finds less to do.

    The per-sample arrays are whole-run workspaces of at least the run's samples (``sampled``,
    ``bad`` and ``done``: its blocks); if they are smaller, ``out[e]`` holds the plan only and
    ``sync[SY_NEED]`` the samples needed.  An unreachable sample ends the run as in
    :func:`run_element`: the first one, in sample order, is reported.
    """
    k = task_of[e]
    tf = task_f[k]
    row = out[e]
    wps = waypoints[task_i[k, TI_WP]: task_i[k + 1, TI_WP]]
    if _claim(sync, SY_ARRIVED) > 0:
        while atomic_load(sync, SY_STATE) == PAIR_PLANNING:
            relax()
        if atomic_load(sync, SY_STATE) == PAIR_GO:
            m, r = sync[SY_PIECES], sync[SY_ROWS]
            pair_work(False, e, int(row[OUT_SAMPLES]), row[OUT_DURATION], tf, wps, poles, plant, delay, qr, pr, u,
                      th, thd, thdd, z, z_end, sat, p, v, err, kind[:m], t0[:m], cart[:m], voff[: m + 1], vs[:r],
                      vq[:r], vqd[:r], vqdd[:r], sync, sampled, bad, done, row)  # fmt: skip
        return
    mmax, rmax = task_i[k, TI_MAXPIECES], task_i[k, TI_MAXROWS]
    status, seg, m, r, duration = plan_into(
        e, task_of, task_f, task_i, corner_wp, corner_len, corner_arc, line_a, line_holds, line_len, line_dir,
        via_off, s, q, J, fine_off, q1, q2, vt, kind[:mmax], t0[:mmax], pdur[:mmax], cart[:mmax],
        voff[: mmax + 1], vs[:rmax], vq[:rmax], vqd[:rmax], vqdd[:rmax],
    )  # fmt: skip
    row[OUT_STATUS] = status
    row[OUT_SEGMENT] = seg
    if status != PLAN_OK:
        atomic_store(sync, SY_STATE, PAIR_DONE)
        return
    row[OUT_DURATION] = duration
    n = int(math.ceil((duration + tf[TF_SETTLE]) / tf[TF_TS])) + 1
    row[OUT_SAMPLES] = n
    if n > qr.shape[0] or (n + BLOCK - 1) // BLOCK > done.shape[0]:
        sync[SY_NEED] = n
        atomic_store(sync, SY_STATE, PAIR_DONE)
        return
    sync[SY_PIECES] = m
    sync[SY_ROWS] = r
    atomic_store(sync, SY_STATE, PAIR_GO)
    pair_work(True, e, n, duration, tf, wps, poles, plant, delay, qr, pr, u, th, thd, thdd, z, z_end, sat, p, v,
              err, kind[:m], t0[:m], cart[:m], voff[: m + 1], vs[:r], vq[:r], vqd[:r], vqdd[:r], sync, sampled,
              bad, done, row)  # fmt: skip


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
    (:func:`~mk3s_gym.core.atomics.fetch_add`) as it finishes one, the longest by :func:`estimated_samples` first.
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
                        bound, out, False, e1, e3, e3, e3, e3, e3, e3, e3, eb, e3, e3, e3)  # fmt: skip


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
