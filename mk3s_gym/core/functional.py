"""The functional core: ``prepare(task) -> TaskState``, ``transition(state, settings) -> Outcome``.

Gymnasium's ``FuncEnv`` pattern: everything that depends on the task alone
(geometry, observation, reward scales, the packed arrays of the compiled
kernel) is computed once by :func:`prepare`; :func:`transition` then plans,
compensates, simulates and scores one setting, and :func:`transition_batch`
many at once in one compiled, parallel call (:mod:`mk3s_gym.core.kernel`).
A batch equals its elements run one by one, bit for bit: :func:`transition`
*is* a batch of one.

Each element may run on its own :class:`~mk3s_gym.core.plant.Plant` (``plant=``,
``plants=``): the compensator stays designed for the task's nominal gains while
the taught data runs on a servo with scaled gains and a transport delay.  The
default, the nominal plant, gives the plain transition bit for bit.

The steps are those of the reference pipeline
(:func:`mk3s_gym.pipeline.run_proposed`, :func:`mk3s_gym.compensator.design`,
:func:`mk3s_gym.metrics.compute_metrics`), compiled; the tests check that both
give the same numbers.
"""

from __future__ import annotations

import functools
import math
import os
import threading
import time
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray

from ..analytic import reachable_corner_velocity
from ..config import Task
from ..metrics import SPEED_RTOL, Metrics
from ..pipeline import SETTLE_TIME_S, RunResult, check_kept_samples, run_proposed
from ..planner import PathGeometry
from ..planner.kernels import (
    CART_CENTER,
    CART_E1,
    CART_E2,
    CART_RADIUS,
    CART_WIDTH,
    PLAN_TOO_SHORT_TO_SLOW,
    PLAN_UNREACHABLE,
)
from ..planner.lines import too_short
from ..servo import SUBSTEPS, ServoResponse, zoh_transitions
from . import kernel as K
from .codec import ActionScaling
from .layout import ObservationLayout, corners_of, observe
from .plant import NOMINAL_PLANT, Plant
from .reward import RewardParams, RewardScales, RewardTerms, path_time_scale, reward_terms
from .settings import Settings

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PackedTask:
    """A task's geometry and servo as the flat arrays of :func:`mk3s_gym.core.kernel.run_batch`.

    Per corner (real corners only): waypoint index, arc length (m), arc row
    (``CART_*`` columns).  Per line between corners: start (m), whether the
    joints hold v_r on it, length (m), unit direction, via-point count and
    fine-grid count; then the lines' via arc lengths (m), joint angles (rad),
    Jacobians, and profile coefficients q'(s) (rad/m), q''(s) (rad/m^2) of the
    lines the joints cannot hold at v_r (the kernel computes the others' if it
    needs them), concatenated.  ``task_f``: the ``TF_*`` scalars; ``zoh``: the servo's
    transitions, shape (3, 12).
    """

    task_f: FloatArray
    corner_wp: NDArray[np.int64]
    corner_len: FloatArray
    corner_arc: FloatArray
    line_a: FloatArray
    line_holds: NDArray[np.bool_]
    line_len: FloatArray
    line_dir: FloatArray
    line_nvia: NDArray[np.int64]
    line_nfine: NDArray[np.int64]
    s: FloatArray
    q: FloatArray
    J: FloatArray
    q1: FloatArray
    q2: FloatArray
    waypoints: FloatArray
    zoh: FloatArray
    n_vt: int
    max_pieces: int
    max_rows: int


def pack(task: Task, geometry: PathGeometry) -> PackedTask:
    """The :class:`PackedTask` of ``task`` with its planner geometry (the last one is kept:
    a random task is packed to check it plans, then prepared)."""
    last = _LAST_PACKED[0]
    if last is not None and last[0]() is task and last[1] is geometry:
        return last[2]
    packed = _pack(task, geometry)
    _LAST_PACKED[0] = (weakref.ref(task), geometry, packed)
    return packed


def _pack(task: Task, geometry: PathGeometry) -> PackedTask:
    inp = task.planner_input()
    wp = task.waypoints
    corners = geometry.corners
    nc = len(corners)
    arc = np.zeros((nc, CART_WIDTH))
    starts = np.empty((nc + 1, 3))
    starts[0] = wp[0]
    if nc:  # column-wise: a few array operations rather than a few per corner
        center = np.array([g.center for g in corners])
        e1 = np.array([g.e1 for g in corners])
        e2 = np.array([g.e2 for g in corners])
        radius = np.array([g.radius for g in corners])
        arc[:, CART_CENTER : CART_CENTER + 3] = center
        arc[:, CART_E1 : CART_E1 + 3] = e1
        arc[:, CART_E2 : CART_E2 + 3] = e2
        arc[:, CART_RADIUS] = radius
        # Each arc's end, CornerGeometry.end's expression on all corners at once (elementwise, the same numbers).
        phi = np.array([g.angle for g in corners])[:, None]
        starts[1:] = center + radius[:, None] * (np.cos(phi) * e1 + np.sin(phi) * e2)
    lines = list(geometry.lines)  # profile coefficients only where the joints cannot hold v_r (else lazily)
    none = np.zeros((0, 3))
    tf = np.zeros(K.TF_WIDTH)
    tf[K.TF_TS] = task.servo.ts
    tf[K.TF_VR_PLAN] = inp.rated_velocity
    tf[K.TF_TOL] = task.tolerance
    tf[K.TF_SETTLE] = SETTLE_TIME_S
    tf[K.TF_AMAX_PLAN : K.TF_AMAX_PLAN + 3] = inp.accel_limit
    tf[K.TF_KP : K.TF_KP + 3] = task.servo.kp
    tf[K.TF_KV : K.TF_KV + 3] = task.servo.kv
    tf[K.TF_AMAX_SERVO : K.TF_AMAX_SERVO + 3] = task.servo.accel_limit
    tf[K.TF_LINKS : K.TF_LINKS + 3] = task.arm.links
    tf[K.TF_WP0 : K.TF_WP0 + 3] = wp[0]
    tf[K.TF_END_Q : K.TF_END_Q + 3] = geometry.q_wp[-1]
    tf[K.TF_END_P : K.TF_END_P + 3] = wp[-1]
    tr = zoh_transitions(task.servo, SUBSTEPS)
    zoh = np.concatenate([tr.Ad.reshape(3, 4), tr.Bd, tr.Ah.reshape(3, 4), tr.Bh], axis=1)
    return PackedTask(
        task_f=tf,
        corner_wp=np.array([g.index for g in corners], dtype=np.int64),
        corner_len=np.array([g.length for g in corners], dtype=float),
        corner_arc=arc,
        line_a=starts,
        line_holds=np.array([ln.holds_rated for ln in lines], dtype=np.bool_),
        line_len=np.array([ln.length for ln in lines], dtype=float),
        line_dir=np.array([ln.direction for ln in lines], dtype=float).reshape(-1, 3),
        line_nvia=np.array([ln.s.size for ln in lines], dtype=np.int64),
        line_nfine=np.array([0 if ln.q1 is None else ln.q1.shape[0] for ln in lines], dtype=np.int64),
        s=np.concatenate([ln.s for ln in lines]),
        q=np.concatenate([ln.q for ln in lines]),
        J=np.concatenate([ln.J for ln in lines]),
        q1=np.concatenate([none if ln.q1 is None else ln.q1 for ln in lines]),
        q2=np.concatenate([none if ln.q2 is None else ln.q2 for ln in lines]),
        waypoints=np.ascontiguousarray(wp, dtype=float),
        zoh=zoh,
        n_vt=len(wp) - 2,
        max_pieces=3 * len(lines) + nc,
        max_rows=int(sum(ln.n for ln in lines)),
    )


#: Whether a single transition shares its run with a second thread
#: (:func:`mk3s_gym.core.kernel.run_element_pair`), where numba has at least two threads, no
#: early-stop floor is set and the run has at most :data:`PAIR_MAX_SAMPLES` samples: None (the
#: default) when sharing has been the faster way lately (:data:`PAIR_PROBE_EVERY`), True always,
#: False never.  The numbers are the same either way, bit for bit.
PAIR_THREADS: bool | None = None
#: The longest run (samples) that two threads share: they need whole-run buffers, about 250 bytes
#: per sample, kept per calling thread for the next run.  Longer runs run on one thread.
PAIR_MAX_SAMPLES = 100_000
#: A busy machine (other processes on the cores) makes a shared run slower than one alone, so each
#: calling thread times both ways per sample and runs the faster, trying the other one every
#: PAIR_PROBE_EVERY runs; PAIR_SMOOTHING is the weight of the newest time in the running means.
PAIR_PROBE_EVERY = 16
PAIR_SMOOTHING = 0.25

_LAST_PACKED: list[tuple[weakref.ref[Task], PathGeometry, PackedTask] | None] = [None]


def planned_duration(packed: PackedTask, corner_velocity: Sequence[float]) -> float | None:
    """The planned duration (s) at ``corner_velocity`` (m/s per interior waypoint), by the compiled
    planner; None where the planner rejects those speeds."""
    status, _, duration = plan_status(packed, corner_velocity)
    return duration if status == 0 else None


def plan_status(packed: PackedTask, corner_velocity: Sequence[float]) -> tuple[int, int, float]:
    """The compiled planner's verdict on ``corner_velocity`` (m/s per interior waypoint).

    Returns
    -------
    status : int
        ``PLAN_OK`` (0), ``PLAN_TOO_SHORT_TO_SLOW``, ``PLAN_TOO_SHORT_TO_SPEED_UP`` or
        ``PLAN_UNREACHABLE`` (:mod:`mk3s_gym.planner.kernels`).
    line : int
        The line it failed on, between real corners ``line - 1`` and ``line`` (0: before the
        first corner); meaningless where ``status`` is ``PLAN_OK``.
    duration : float
        The planned duration (s) where ``status`` is ``PLAN_OK``.
    """
    pk = packed
    via_off = np.concatenate(([0], np.cumsum(pk.line_nvia))).astype(np.int64)
    fine_off = np.concatenate(([0], np.cumsum(pk.line_nfine))).astype(np.int64)
    vt = np.zeros(max(1, pk.n_vt))
    vt[: len(corner_velocity)] = corner_velocity
    status, line, duration = K.plan_only(
        pk.task_f, pk.corner_wp, pk.corner_len, pk.corner_arc, pk.line_a, pk.line_holds, pk.line_len, pk.line_dir,
        via_off, pk.s, pk.q, pk.J, fine_off, pk.q1, pk.q2, vt, pk.max_pieces, pk.max_rows,
    )  # fmt: skip
    return int(status), int(line), float(duration)


def corner_speeds_plan(task: Task, corner_velocity: Sequence[float]) -> bool:
    """Does the planner plan ``task`` at ``corner_velocity`` (m/s per interior waypoint)?  The
    compiled planner's answer, which is :func:`mk3s_gym.planner.plan`'s (raising or not) at a
    fraction of its cost; False for a path the planner rejects whatever the speeds."""
    try:
        packed = pack(task, task.geometry)
    except ValueError:
        return False
    return planned_duration(packed, corner_velocity) is not None


def plans(task: Task) -> bool:
    """Does the planner plan ``task`` at its own corner velocities?  (The compiled planner: the same
    answer as :func:`mk3s_gym.planner.plan` raising or not, much faster.)"""
    try:
        packed = pack(task, task.geometry)
    except ValueError:
        return False
    return planned_duration(packed, task.corner_velocity) is not None


def compiled_reward_scales(task: Task, packed: PackedTask, scaling: ActionScaling = ActionScaling()) -> RewardScales:  # noqa: B008
    """:func:`~mk3s_gym.core.reward.reward_scales` by the compiled planner (the same numbers)."""
    vmin = packed.task_f[K.TF_VR_PLAN] * scaling.vt_fraction[0]
    duration = planned_duration(packed, (vmin,) * packed.n_vt)
    if duration is None:  # as the reference raises for it
        raise ValueError(
            f"the slowest corner velocities of the action range (v_t = {vmin:.6g} m/s at every corner) do not "
            "plan on this path: lines too short to reach or leave them; raise max_joint_acceleration, or "
            "lower rated_velocity (the range is a fraction of it)"
        )
    ts = task.servo.ts
    n = int(math.ceil((duration + SETTLE_TIME_S) / ts)) + 1
    return RewardScales(path_time_scale(task), float(n - 1) * ts)


@dataclass(frozen=True)
class TaskState:
    """Everything about one task that :func:`transition` needs and no setting changes.

    Attributes
    ----------
    task : Task
    geometry : PathGeometry
        The planner's speed-independent geometry.
    observation : ndarray of float32, shape (14 K + 13,), or None
        The task's observation (:class:`~mk3s_gym.core.layout.ObservationLayout`), read-only;
        None when prepared without a layout.
    scales : RewardScales
    packed : PackedTask
    """

    task: Task
    geometry: PathGeometry
    observation: NDArray[np.float32] | None
    scales: RewardScales
    packed: PackedTask


def prepare(
    task: Task,
    layout: ObservationLayout | None = None,
    scaling: ActionScaling = ActionScaling(),  # noqa: B008
    geometry: PathGeometry | None = None,
    scales: RewardScales | None = None,
) -> TaskState:
    """The :class:`TaskState` of ``task``.

    ``layout`` adds the observation (an env's); ``geometry`` and ``scales``, when
    already at hand, are used instead of being derived again.  Raises ValueError
    for a path the planner rejects, or one the layout cannot observe.
    """
    obs = None
    if geometry is None:
        try:
            geometry = task.geometry
        except ValueError:
            if layout is not None:
                layout.observe(task)  # its error first, as when the observation came first
            raise
        # The task's own geometry has the observation's corners (the errata rule at its tolerance).
        corners = corners_of(geometry, len(task.waypoints) - 2)
    else:
        corners = None
    if layout is not None:
        obs = observe(task, layout.max_corners, corners)
        obs.flags.writeable = False
    packed = pack(task, geometry)
    scales = scales if scales is not None else compiled_reward_scales(task, packed, scaling)
    return TaskState(task, geometry, obs, scales, packed)


@dataclass(frozen=True)
class Outcome:
    """One executed setting.

    Attributes
    ----------
    settings : Settings
        As requested.
    executed : Settings
        As run: equal to ``settings`` unless the planner rejected its corner
        speeds, which are then lowered to what the lines can reach.
    metrics : Metrics
    terms : RewardTerms
    error : str or None
        The planner's reason when it rejected ``settings``.
    horizon_s : float
        Simulated time (s): the planned duration plus the settling time.
    state : TaskState
    """

    settings: Settings
    executed: Settings
    metrics: Metrics
    terms: RewardTerms
    error: str | None
    horizon_s: float
    state: TaskState
    plant: Plant = NOMINAL_PLANT

    @property
    def reward(self) -> float:
        return self.terms.total

    @functools.cached_property
    def run(self) -> RunResult:
        """The executed run with its trajectory, by the reference pipeline (computed on first use:
        the same numbers, which no step keeps); on another plant than the nominal one, the compiled
        run's arrays (:func:`run_arrays`), since the reference pipeline knows only the nominal servo."""
        if not self.plant.nominal:
            return run_arrays(self.state, self.executed, self.metrics, self.plant)
        return run_proposed(self.state.task, self.executed.corner_velocity, poles=self.executed.poles,
                            geometry=self.state.geometry)  # fmt: skip


def _check(state: TaskState, st: Settings) -> None:
    """Reject settings the planner's input would reject (same rules as PlannerInput)."""
    n = state.packed.n_vt
    vr = float(state.packed.task_f[K.TF_VR_PLAN])
    if len(st.corner_velocity) != n:
        raise ValueError(
            f"corner_velocity has {len(st.corner_velocity)} values but the path has {n} "
            "interior waypoints (corners); give one per corner"
        )
    for i, v in enumerate(st.corner_velocity):
        if not (math.isfinite(v) and 0.0 < v <= vr):
            raise ValueError(f"corner_velocity[{i}] = {v!r} m/s must lie in (0, v_r] = (0, {vr!r}] m/s")


def plant_row(state: TaskState, plant: Plant) -> FloatArray:
    """The kernel's plant row (``PL_*`` columns) of ``plant`` on the task of ``state``."""
    row = np.empty(K.PL_WIDTH)
    if plant.nominal:  # the packed nominal servo: the very numbers of the plain transition
        tf = state.packed.task_f
        row[K.PL_KP : K.PL_KP + 3] = tf[K.TF_KP : K.TF_KP + 3]
        row[K.PL_KV : K.PL_KV + 3] = tf[K.TF_KV : K.TF_KV + 3]
        row[K.PL_ZOH :] = state.packed.zoh.ravel()
        return row
    servo = plant.servo(state.task.servo)
    tr = zoh_transitions(servo, SUBSTEPS)
    row[K.PL_KP : K.PL_KP + 3] = servo.kp
    row[K.PL_KV : K.PL_KV + 3] = servo.kv
    row[K.PL_ZOH :] = np.concatenate([tr.Ad.reshape(3, 4), tr.Bd, tr.Ah.reshape(3, 4), tr.Bh], axis=1).ravel()
    return row


def _task_args(pk: Sequence[PackedTask]) -> tuple[object, ...]:
    """The task arrays of :func:`~mk3s_gym.core.kernel.run_batch`'s arguments (``task_f`` to
    ``waypoints``) for these packed tasks, concatenated."""
    nt = len(pk)
    ti = np.zeros((nt + 1, K.TI_WIDTH), dtype=np.int64)
    for i, p in enumerate(pk):
        ti[i + 1, K.TI_CORNER] = ti[i, K.TI_CORNER] + p.corner_wp.size
        ti[i + 1, K.TI_LINE] = ti[i, K.TI_LINE] + p.line_len.size
        ti[i + 1, K.TI_WP] = ti[i, K.TI_WP] + p.waypoints.shape[0]
        ti[i + 1, K.TI_VT] = ti[i, K.TI_VT] + p.n_vt
        ti[i, K.TI_MAXPIECES] = p.max_pieces
        ti[i, K.TI_MAXROWS] = p.max_rows
    cat = np.concatenate
    via_off = cat(([0], np.cumsum(cat([p.line_nvia for p in pk])))).astype(np.int64)
    fine_off = cat(([0], np.cumsum(cat([p.line_nfine for p in pk])))).astype(np.int64)
    return (
        np.stack([p.task_f for p in pk]), ti,
        cat([p.corner_wp for p in pk]), cat([p.corner_len for p in pk]),
        cat([p.corner_arc for p in pk]).reshape(-1, CART_WIDTH),
        cat([p.line_a for p in pk]), cat([p.line_holds for p in pk]), cat([p.line_len for p in pk]),
        cat([p.line_dir for p in pk]), via_off, cat([p.s for p in pk]), cat([p.q for p in pk]),
        cat([p.J for p in pk]), fine_off, cat([p.q1 for p in pk]), cat([p.q2 for p in pk]),
        cat([p.waypoints for p in pk]),
    )  # fmt: skip


#: The task arrays of the last single task assembled (an env steps one task many times; the
#: kernels only read them).
_LAST_TASK_ARGS: list[tuple[weakref.ref[PackedTask], tuple[object, ...]] | None] = [None]


def _single_task_args(packed: PackedTask) -> tuple[object, ...]:
    last = _LAST_TASK_ARGS[0]
    if last is not None and last[0]() is packed:
        return last[1]
    args = _task_args([packed])
    _LAST_TASK_ARGS[0] = (weakref.ref(packed), args)
    return args


def kernel_arguments(
    states: Sequence[TaskState],
    task_of: NDArray[np.int64],
    settings: Sequence[Settings],
    plants: Sequence[Plant] | None = None,
    bounds: FloatArray | None = None,
) -> tuple[object, ...]:
    """The arguments of :func:`~mk3s_gym.core.kernel.run_batch` for these elements (``plants``: one per
    element; None: all nominal; ``bounds``: the ``BD_*`` rows, None: no run stops early)."""
    pk = [s.packed for s in states]
    task = _single_task_args(pk[0]) if len(pk) == 1 else _task_args(pk)
    n = len(settings)
    width = max(1, max(p.n_vt for p in pk))
    vt = np.zeros((n, width))
    poles = np.zeros((n, 3))
    plant = np.empty((n, K.PL_WIDTH))
    delay = np.zeros(n, dtype=np.int64)
    nominal: dict[int, FloatArray] = {}  # the nominal plant's row of each task, computed once
    for e, st in enumerate(settings):
        vt[e, : len(st.corner_velocity)] = st.corner_velocity
        poles[e] = st.poles.as_tuple()
        k = int(task_of[e])
        if plants is None:
            if k not in nominal:
                nominal[k] = plant_row(states[k], NOMINAL_PLANT)
            plant[e] = nominal[k]
        else:
            plant[e] = plant_row(states[k], plants[e])
            delay[e] = plants[e].delay_samples
    return (task_of, *task, vt, poles, plant, delay, _no_bounds(n) if bounds is None else bounds)


def _no_bounds(n: int) -> FloatArray:
    """``BD_*`` rows with which no run stops early."""
    rows = np.zeros((n, K.BD_WIDTH))
    rows[:, K.BD_FLOOR] = -math.inf
    return rows


def _run_rows(
    states: Sequence[TaskState],
    task_of: NDArray[np.int64],
    settings: Sequence[Settings],
    plants: Sequence[Plant] | None = None,
    bounds: FloatArray | None = None,
    meanwhile: Callable[[], None] | None = None,
) -> FloatArray:
    out = np.zeros((len(settings), K.OUT_WIDTH))
    if len(settings) > 1:
        args = kernel_arguments(states, task_of, settings, plants, bounds)
        _alongside(lambda: K.run_batch(*args, out, numba.get_num_threads()), meanwhile)  # type: ignore[arg-type,call-arg]
    elif settings:
        args = kernel_arguments(states, task_of, settings, plants, bounds)
        if meanwhile is None and bounds is None and PAIR_THREADS is not False and numba.get_num_threads() > 1:
            ws = _PAIR_WORKSPACE
            pair = ws.chooser.pick() if PAIR_THREADS is None else True
            t0 = time.perf_counter()
            if pair and _run_pair(args, out):
                ws.chooser.record(True, time.perf_counter() - t0, int(out[0, K.OUT_SAMPLES]))
                return out
            out[:] = 0.0
            t0 = time.perf_counter()
            _run_one(args, out)
            if not pair:
                ws.chooser.record(False, time.perf_counter() - t0, int(out[0, K.OUT_SAMPLES]))
            return out
        _alongside(lambda: _run_one(args, out), meanwhile)
    elif meanwhile is not None:
        meanwhile()
    return out


def _alongside(kernel: Callable[[], None], meanwhile: Callable[[], None] | None) -> None:
    """``kernel()`` (a compiled call that releases the GIL) with ``meanwhile()`` on a second thread,
    started only now, so that it contends for the GIL with the compiled call alone; both have
    finished on return, and an error of ``meanwhile`` is raised after the kernel's."""
    if meanwhile is None:
        kernel()
        return
    failed: list[BaseException] = []

    def side() -> None:
        try:
            meanwhile()
        except BaseException as exc:  # re-raised on the caller's thread
            failed.append(exc)

    worker = threading.Thread(target=side, name="mk3s-meanwhile", daemon=True)
    worker.start()
    try:
        kernel()
    finally:
        worker.join()
    if failed:
        raise failed[0]


def _run_one(args: tuple[object, ...], out: FloatArray) -> None:
    """Element 0 of ``args`` (:func:`kernel_arguments`) into ``out[0]``, keeping no arrays."""
    e3, e1, eb = np.empty((0, 3)), np.empty(0), np.empty(0, dtype=np.bool_)
    K.run_element(0, *args, out, False, e1, e3, e3, e3, e3, e3, e3, e3, eb, e3, e3, e3)  # type: ignore[arg-type,call-arg]


class PairChooser:
    """Shares a run or not, by the wall time per sample of either way lately.

    :meth:`pick` answers whichever way has the lower running estimate (:meth:`record`), and the
    other one every ``probe_every`` runs, so that a change of machine load is seen; each way
    is tried twice before either is chosen, as its first run is a warm-up (loading compiled
    code, starting the helper thread, faulting in buffers) that says nothing of the next ones.
    Noise only slows a run down, so a time below a way's estimate replaces it at once, while a
    higher one moves it by ``smoothing`` (the weight of the newest time): one slow run does not
    keep the faster way from being chosen for long.
    """

    def __init__(self, probe_every: int = PAIR_PROBE_EVERY, smoothing: float = PAIR_SMOOTHING) -> None:
        self.probe_every = probe_every
        self.smoothing = smoothing
        self.seconds_per_sample: list[float | None] = [None, None]  # shared, alone (None: not yet timed)
        self.timed = [0, 0]  # runs timed each way, the warm-up included
        self.runs = 0

    def pick(self) -> bool:
        """True: share the next run."""
        self.runs += 1
        shared, alone = self.seconds_per_sample
        if shared is None or alone is None:
            return shared is None
        faster = shared <= alone
        return (not faster) if self.runs % self.probe_every == 0 else faster

    def record(self, shared: bool, seconds: float, samples: int) -> None:
        """A run's wall time (s) and its samples; a run of none (a rejected plan) and each way's
        first run (the warm-up) are not counted."""
        if samples < 1:
            return
        i = 0 if shared else 1
        self.timed[i] += 1
        if self.timed[i] == 1:
            return
        x = seconds / samples
        old = self.seconds_per_sample[i]
        self.seconds_per_sample[i] = x if old is None or x < old else old + self.smoothing * (x - old)


class _PairWorkspace(threading.local):
    """Whole-run buffers of :func:`mk3s_gym.core.kernel.run_element_pair`, one set per calling
    thread, kept from run to run (a fresh set would cost page faults on every run)."""

    def __init__(self) -> None:
        self.capacity = 0
        self.samples: tuple[NDArray[np.generic], ...] = ()
        self.pieces: tuple[NDArray[np.generic], ...] = ()
        self.piece_capacity = (0, 0)
        self.sync = np.zeros(K.SY_WIDTH, dtype=np.int64)
        self.sampled = self.bad = self.done = np.zeros(0, dtype=np.int64)
        self.chooser = PairChooser()

    def reserve(self, samples: int, pieces: int, rows: int) -> None:
        """Room for a run of ``samples`` samples and a plan of ``pieces`` pieces and ``rows`` rows."""
        if samples > self.capacity:
            n = min(max(samples, 2 * self.capacity, 8192), PAIR_MAX_SAMPLES)
            f3 = [np.empty((n, 3)) for _ in range(8)]  # qr, pr, u, th, thd, thdd, z, z_end
            self.samples = (*f3, np.zeros(n, dtype=np.bool_), np.empty((n, 3)), np.empty((n, 3)), np.empty(n))
            nb = -(-n // K.BLOCK)
            self.sampled, self.bad, self.done = (np.zeros(nb, dtype=np.int64) for _ in range(3))
            self.capacity = n
        mp, mr = self.piece_capacity
        if pieces > mp or rows > mr:
            mp, mr = max(pieces, 2 * mp, 64), max(rows, 2 * mr, 256)
            self.pieces = (np.zeros(mp, dtype=np.int64), np.zeros(mp), np.zeros(mp), np.zeros((mp, CART_WIDTH)),
                           np.zeros(mp + 1, dtype=np.int64), np.zeros(mr), np.zeros((mr, 3)), np.zeros((mr, 3)),
                           np.zeros((mr, 3)))  # fmt: skip
            self.piece_capacity = (mp, mr)


@dataclass
class _PairJob:
    run: Callable[[], None]
    started: bool = False
    cancelled: bool = False
    error: BaseException | None = None
    finished: threading.Event = field(default_factory=threading.Event)


class _PairHelper:
    """One daemon thread that joins a caller's :func:`~mk3s_gym.core.kernel.run_element_pair`.

    A caller offers its run, runs it itself, then finishes: if the helper has not taken the run
    by then it is withdrawn (the caller has done all of it), otherwise the caller waits for the
    helper to leave it.  While the helper serves one caller, others run alone."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._job: _PairJob | None = None
        self._thread: threading.Thread | None = None

    def after_fork(self) -> None:  # the thread does not survive a fork
        self.__init__()  # type: ignore[misc]

    def offer(self, run: Callable[[], None]) -> _PairJob | None:
        with self._lock:
            if self._job is not None:
                return None
            if self._thread is None:
                self._thread = threading.Thread(target=self._serve, name="mk3s-pair", daemon=True)
                self._thread.start()
            job = self._job = _PairJob(run)
        self._wake.set()
        return job

    def _serve(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                job = self._job
                if job is None or job.cancelled:
                    continue
                job.started = True
            try:
                job.run()
            except BaseException as exc:  # re-raised on the caller's thread
                job.error = exc
            with self._lock:
                self._job = None
            job.finished.set()

    def finish(self, job: _PairJob | None) -> None:
        if job is None:
            return
        with self._lock:
            if not job.started:
                job.cancelled = True
                self._job = None
                return
        job.finished.wait()
        if job.error is not None:
            raise job.error


_PAIR_HELPER = _PairHelper()
_PAIR_WORKSPACE = _PairWorkspace()
os.register_at_fork(after_in_child=_PAIR_HELPER.after_fork)


def _run_pair(args: tuple[object, ...], out: FloatArray) -> bool:
    """Element 0 of ``args`` into ``out[0]`` on this thread and the helper's; False (``out[0]``
    holding only its plan) if its run is longer than :data:`PAIR_MAX_SAMPLES`."""
    ws = _PAIR_WORKSPACE
    task_of, ti = args[0], args[2]
    assert isinstance(task_of, np.ndarray) and isinstance(ti, np.ndarray)
    k = int(task_of[0])  # the element's task: not task 0 where a batch's lowered element runs alone
    ws.reserve(1, int(ti[k, K.TI_MAXPIECES]), int(ti[k, K.TI_MAXROWS]))
    while True:
        ws.sync[:] = 0
        ws.sampled[:] = 0
        ws.done[:] = 0
        run = functools.partial(K.run_element_pair, 0, *args, out, *ws.samples, *ws.pieces, ws.sync, ws.sampled,
                                ws.bad, ws.done)  # fmt: skip
        job = _PAIR_HELPER.offer(run)
        try:
            run()
        finally:
            _PAIR_HELPER.finish(job)
        need = int(ws.sync[K.SY_NEED])
        if need == 0:
            return True
        if need > PAIR_MAX_SAMPLES:
            return False
        ws.reserve(need, 0, 0)


def _arc_speeds(state: TaskState, vt: Sequence[float]) -> list[float]:
    """Each real corner's arc speed after the planner's rounding to whole samples (m/s)."""
    ts = state.task.servo.ts
    out = []
    for g in state.geometry.corners:
        nsamp = max(1, int(math.ceil(g.length / (vt[g.index - 1] * ts) - 1e-9)))
        out.append(g.length / (nsamp * ts))
    return out


def _plan_error(state: TaskState, vt: Sequence[float], row: FloatArray) -> str:
    """The planner's message for a rejected plan (as :func:`mk3s_gym.planner.plan` words it)."""
    if int(row[K.OUT_STATUS]) in (K.STATUS_UNREACHABLE, PLAN_UNREACHABLE):
        return "the planned trajectory leaves the arm's workspace"
    k = int(row[K.OUT_SEGMENT])
    corners = state.geometry.corners
    speeds = _arc_speeds(state, vt)
    seg = 0 if k == 0 else corners[k - 1].index
    v_start = 0.0 if k == 0 else speeds[k - 1]
    v_end = speeds[k] if k < len(corners) else 0.0
    return str(too_short(seg, v_start, v_end, slow=int(row[K.OUT_STATUS]) == PLAN_TOO_SHORT_TO_SLOW))


def _metrics(state: TaskState, row: FloatArray) -> Metrics:
    """:class:`~mk3s_gym.metrics.Metrics` from an output row (as compute_metrics forms them)."""
    task = state.task
    n = int(row[K.OUT_SAMPLES])
    last = int(row[K.OUT_LAST_OUT])
    cycle = float((last + 1) * task.servo.ts) if last + 1 < n else math.inf
    sat = float(int(row[K.OUT_SATURATED])) / n
    max_e, max_v = float(row[K.OUT_MAX_E]), float(row[K.OUT_MAX_SPEED])
    return Metrics(
        cycle_time_s=cycle,
        planned_duration_s=float(row[K.OUT_DURATION]),
        max_contour_error_m=max_e,
        rms_contour_error_m=math.sqrt(float(row[K.OUT_MS_E])),
        max_tracking_error_m=float(row[K.OUT_MAX_TRACK]),
        max_speed_mps=max_v,
        max_joint_accel_radps2=[float(x) for x in row[K.OUT_JOINT_ACCEL : K.OUT_JOINT_ACCEL + 3]],
        max_command_accel_radps2=[float(x) for x in row[K.OUT_COMMAND_ACCEL : K.OUT_COMMAND_ACCEL + 3]],
        saturated_fraction=sat,
        satisfies={
            "acceleration": sat == 0.0,
            "velocity": max_v <= task.rated_velocity * (1.0 + SPEED_RTOL),
            "tolerance": max_e <= task.tolerance,
        },
    )


#: How often a rejected setting's lowered corner speeds may be halved again before giving up.
LOWER_HALVINGS = 30


def _elements(
    states: TaskState | Sequence[TaskState],
    settings: Sequence[Settings],
    plants: Plant | Sequence[Plant] | None,
) -> tuple[list[TaskState], NDArray[np.int64], list[Plant] | None]:
    """The task of each element (``task_of`` into the list of states) and its plant (None: all nominal)."""
    one = isinstance(states, TaskState)
    sts: list[TaskState] = [states] if one else list(states)  # type: ignore[list-item,arg-type]
    if not one and len(sts) != len(settings):
        raise ValueError(f"{len(sts)} task states for {len(settings)} settings; give one per setting or one in all")
    pls: list[Plant] | None
    if plants is None or isinstance(plants, Plant):
        pls = None if plants is None or plants.nominal else [plants] * len(settings)
    else:
        pls = list(plants)
        if len(pls) != len(settings):
            raise ValueError(f"{len(pls)} plants for {len(settings)} settings; give one per setting or one in all")
    task_of = np.zeros(len(settings), dtype=np.int64) if one else np.arange(len(settings), dtype=np.int64)
    for e, st in enumerate(settings):
        _check(sts[int(task_of[e])], st)
    return sts, task_of, pls


def _execute(
    sts: list[TaskState],
    task_of: NDArray[np.int64],
    settings: Sequence[Settings],
    pls: list[Plant] | None,
    bounds: FloatArray | None = None,
    unplannable_cost: FloatArray | None = None,
    meanwhile: Callable[[], None] | None = None,
) -> tuple[FloatArray, list[Settings], list[str | None]]:
    """Run every element; a setting the planner rejects runs with its corner speeds lowered
    (:func:`transition`).  Returns the output rows, the settings as executed and the planner's
    reasons (None where it accepted).  With ``bounds``, a lowered run's floor rises by its
    ``unplannable_cost`` (the reward's charge for it), so it stops on the same reward.
    ``meanwhile`` runs alongside the first compiled call (:func:`transition_batch`)."""
    rows = _run_rows(sts, task_of, settings, pls, bounds, meanwhile)
    executed = list(settings)
    errors: list[str | None] = [None] * len(settings)
    done = (0, K.STATUS_STOPPED)
    bad = [e for e in range(len(settings)) if int(rows[e, K.OUT_STATUS]) not in done]
    if bad:
        # Rejected corner speeds run lowered to what the lines can reach (charged as unplannable).
        for e in bad:
            state = sts[int(task_of[e])]
            errors[e] = _plan_error(state, settings[e].corner_velocity, rows[e])
            vt = reachable_corner_velocity(state.task, settings[e].corner_velocity)
            executed[e] = Settings(vt, settings[e].poles)
        if bounds is not None:
            assert unplannable_cost is not None
            bounds = bounds.copy()
            bounds[bad, K.BD_FLOOR] += unplannable_cost[bad]
        todo = list(bad)
        for halvings in range(LOWER_HALVINGS + 1):
            again = _run_rows(sts, task_of[todo], [executed[e] for e in todo],
                              None if pls is None else [pls[e] for e in todo],
                              None if bounds is None else bounds[todo])  # fmt: skip
            left = []
            for i, e in enumerate(todo):
                if int(again[i, K.OUT_STATUS]) in done:
                    rows[e] = again[i]
                    continue
                if halvings == LOWER_HALVINGS:
                    raise ValueError(_plan_error(sts[int(task_of[e])], executed[e].corner_velocity, again[i]))
                # The one-pass lowering can still leave a pair of corners a line cannot join
                # (its reach depends on both ends); halving every speed always ends in a plan.
                executed[e] = Settings(tuple(0.5 * v for v in executed[e].corner_velocity), settings[e].poles)
                left.append(e)
            if not left:
                break
            todo = left
    return rows, executed, errors


def _terms(
    state: TaskState, row: FloatArray, params: RewardParams, unplannable: bool
) -> tuple[Metrics, RewardTerms, float]:
    """The metrics, reward terms and horizon (s) of one finished output row."""
    m = _metrics(state, row)
    horizon = float((int(row[K.OUT_SAMPLES]) - 1) * state.task.servo.ts)
    terms = reward_terms(
        m.cycle_time_s, m.max_contour_error_m, m.saturated_fraction, m.max_speed_mps, horizon, state.task,
        params, state.scales, unplannable=unplannable,
    )  # fmt: skip
    return m, terms, horizon


def transition_batch(
    states: TaskState | Sequence[TaskState],
    settings: Sequence[Settings],
    params: RewardParams = RewardParams(),  # noqa: B008
    plants: Plant | Sequence[Plant] | None = None,
    meanwhile: Callable[[], None] | None = None,
) -> list[Outcome]:
    """:func:`transition` of many settings in one compiled call, parallel across cores.

    Parameters
    ----------
    states : TaskState or sequence of TaskState
        One task for every setting, or one task per setting.
    settings : sequence of Settings
    params : RewardParams
    plants : Plant or sequence of Plant, optional
        The servo each setting runs on: one for all, or one per setting (None: the nominal one).
        One task times M plant draws is ``transition_batch(state, [s] * M, plants=draws)``.
    meanwhile : callable, optional
        Called with no arguments on a second thread while the compiled call runs (it releases
        the GIL), so that Python work of the caller's fills the cores the batch leaves idle;
        the vector envs draw their sub-envs' next tasks so.  It must not change what the batch
        reads (``states``, ``settings``, ``plants``); the outcomes do not depend on it.
        Both have finished on return; its error is raised here.

    Returns
    -------
    list of Outcome
        Equal, bit for bit, to ``[transition(s, x, params, p) for s, x, p in zip(...)]``.
    """
    sts, task_of, pls = _elements(states, settings, plants)
    rows, executed, errors = _execute(sts, task_of, settings, pls, meanwhile=meanwhile)
    out = []
    for e, st in enumerate(settings):
        state = sts[int(task_of[e])]
        m, terms, horizon = _terms(state, rows[e], params, errors[e] is not None)
        out.append(Outcome(st, executed[e], m, terms, errors[e], horizon, state,
                           NOMINAL_PLANT if pls is None else pls[e]))  # fmt: skip
    return out


def stops_early(params: RewardParams) -> bool:
    """Can :func:`reward_batch` stop runs early for ``params``?  Its bound needs every weight and
    penalty non-negative (the reward then only falls as a run's scores grow)."""
    return all(
        math.isfinite(w) and w >= 0.0
        for w in (
            params.contour_weight, params.violation_penalty, params.saturation_weight, params.overspeed_weight,
            params.tube_weight, params.unsettled_penalty,
        )
    )  # fmt: skip


def reward_batch(
    states: TaskState | Sequence[TaskState],
    settings: Sequence[Settings],
    params: RewardParams = RewardParams(),  # noqa: B008
    floors: Sequence[float] | FloatArray | None = None,
    plants: Plant | Sequence[Plant] | None = None,
) -> FloatArray:
    """The rewards of many settings, each run stopping as soon as its reward is certain to be
    below its floor: what a search needs, which only asks whether a candidate beats another.

    Parameters
    ----------
    states, settings, params, plants
        As :func:`transition_batch`.
    floors : array_like of float, shape (N,), optional
        Per setting, the reward that matters: a run whose reward is certain to be below it
        (:func:`~mk3s_gym.core.kernel.reward_bound`, checked every
        :data:`~mk3s_gym.core.kernel.BLOCK` samples) stops there.  -inf: never stops;
        None: none stops.  Ignored (no run stops) where :func:`stops_early` is False.

    Returns
    -------
    ndarray, shape (N,)
        The reward of each setting, equal bit for bit to :func:`transition_batch`'s; where a
        run stopped early, an upper bound on it that is below its floor.
    """
    sts, task_of, pls = _elements(states, settings, plants)
    n = len(settings)
    bounds = None
    cost = np.zeros(n)
    if floors is not None and stops_early(params):
        fl = np.asarray(floors, dtype=float).reshape(-1)
        if fl.size != n:
            raise ValueError(f"{fl.size} floors for {n} settings; give one per setting")
        if np.isnan(fl).any():
            raise ValueError("a reward floor is NaN; give a number or -inf (never stop)")
        bounds = _no_bounds(n)
        for e in range(n):
            state = sts[int(task_of[e])]
            cost[e] = state.scales.violation_cost(params)
            bounds[e] = (fl[e], state.scales.t_ref_s, cost[e], params.contour_weight, params.saturation_weight,
                         params.overspeed_weight, params.tube_weight, state.task.rated_velocity)  # fmt: skip
    rows, _, errors = _execute(sts, task_of, settings, pls, bounds, cost)
    out = np.empty(n)
    for e in range(n):
        if int(rows[e, K.OUT_STATUS]) == K.STATUS_STOPPED:
            # The bound of the run as executed; a lowered run's reward carries the unplannable charge.
            out[e] = rows[e, K.OUT_BOUND] - (cost[e] if errors[e] is not None else 0.0)
        else:
            out[e] = _terms(sts[int(task_of[e])], rows[e], params, errors[e] is not None)[1].total
    return out


def transition(
    state: TaskState,
    settings: Settings,
    params: RewardParams = RewardParams(),  # noqa: B008
    plant: Plant | None = None,
) -> Outcome:
    """Plan, compensate, simulate and score ``settings`` on the prepared task.

    ``plant`` (default: the nominal servo) is the servo the taught data runs on; the
    compensator is designed for the task's nominal gains either way.

    A setting the planner rejects (a line too short to join its two corner
    speeds) runs with those speeds lowered by
    :func:`~mk3s_gym.analytic.reachable_corner_velocity` (halved, all of them,
    until they plan, in the rare case they still do not) and is charged one
    violation (``unplannable``).  Raises ValueError for corner velocities
    outside (0, v_plan] or of the wrong count.
    """
    return transition_batch(state, [settings], params, plant)[0]


def run_arrays(
    state: TaskState, settings: Settings, metrics: Metrics | None = None, plant: Plant | None = None
) -> RunResult:
    """The arrays of one compiled run (the :class:`~mk3s_gym.pipeline.RunResult` of the reference pipeline),
    on ``plant`` (default: the nominal servo; ``u`` is the taught data before any delay)."""
    _check(state, settings)
    args = kernel_arguments([state], np.zeros(1, dtype=np.int64), [settings], None if plant is None else [plant])
    out = np.zeros((1, K.OUT_WIDTH))
    _run_one(args, out)
    if int(out[0, K.OUT_STATUS]) != 0:
        raise ValueError(_plan_error(state, settings.corner_velocity, out[0]))
    n = int(out[0, K.OUT_SAMPLES])
    check_kept_samples(n, state.task.servo.ts)
    t = np.empty(n)
    a3 = [np.empty((n, 3)) for _ in range(11)]
    sat = np.zeros(n, dtype=np.bool_)
    q, p_ref, u, th, thd, thdd, z, z_end, p, v = a3[:10]
    K.run_element(0, *args, out, True, t, q, p_ref, u, th, thd, thdd, z, sat, z_end, p, v)  # type: ignore[arg-type,call-arg]
    resp = ServoResponse(th=th, thd=thd, thdd=thdd, z=z, saturated=sat, z_end=z_end)
    m = metrics if metrics is not None else _metrics(state, out[0])
    return RunResult("proposed", t, q, u, p_ref, resp, p, v, m, tuple(settings.corner_velocity), None)
