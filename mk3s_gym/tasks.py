"""Seeded random tasks for ``RandomPath-v0`` and ``RandomPath-v1``: a documented function of the seed.

:func:`random_task` draws everything from ``np.random.default_rng(seed)`` in a
fixed order, so task ``k`` is the same on every machine and a held-out set is
just another range of seeds.  The draw, with the ranges of
:class:`RandomTaskParams` (each contains the chapter's value):

1. the number of corners ``n`` uniform in ``1 .. max_corners``; then, per draw,
2. ``rated_velocity`` uniform in ``[0.05, 0.20]`` m/s (chapter: 0.15);
3. one acceleration limit for all joints, uniform in ``[0.5, 1.0]`` rad/s^2 (0.72);
4. ``tolerance`` log-uniform in ``[0.5, 2.0]`` mm (1 mm);
5. the path, grown segment by segment: a start point uniform in the box, then
   per segment a length uniform in ``[0.05, 0.20]`` m and a direction (the
   first uniform on the sphere; after that one making an interior angle beta
   uniform in ``[30, 160]`` deg with the previous segment, about a uniformly
   drawn axis).  A segment is kept when it stays (checked every 5 mm) in the
   box, at least ``min_workspace_margin`` inside the arm's reachable shell and
   at least ``min_radius`` from the base axis; it is redrawn up to 50 times,
   then the draw restarts from item 2.  A finished draw is kept when the
   first planner accepted it (:func:`plannable_as_v0`: arcs fit at the full
   tolerance, the joints can hold v_r on every line); otherwise it restarts
   from item 2.  Every redraw continues the same
   generator, so the distribution is the one above conditioned on a plannable
   task (it leans to lower v_r / a ratios than the ranges alone).

Servo gains, sample time, links and margins are the chapter's
(``configs/robot.yaml``; margins fixed at 0.2 and 0.01, see
:class:`RandomTaskParams`).  Other parameters (``WIDE_TASK_PARAMS``) draw
per-joint limits, gains and sample times too (after the path, so the v0 draws
are unchanged) and keep every task the planner plans (:func:`plannable`).
The task's own ``corner_velocity`` and ``poles`` are placeholders (0.1 v_r
and the chapter's poles): choosing them is the agent's job.

RandomPath-v1 draws from ``random_task(seed, V1_TASK_PARAMS)`` (:data:`V1_TASK_PARAMS`),
the same procedure with these items:

1. ``n`` uniform in ``1 .. K_MAX_V1`` (24);
2. ``rated_velocity`` uniform in ``[0.03, 0.30]`` m/s;
3. each joint's acceleration limit uniform in ``[0.3, 2.0]`` rad/s^2, on its own;
4. ``tolerance`` log-uniform in ``[0.2, 5.0]`` mm;
5. the path as above, with segment lengths uniform in ``[0.01, 0.15]`` m, interior
   angles uniform in ``[10, 178]`` deg and the v0 box, shell margin and base radius;
6. after the path: per-joint Kp, then per-joint Kv, each log-uniform in ``[5, 40]`` 1/s;
7. the sample time log-uniform in ``[0.5, 2.0]`` ms.

A draw is kept when the planner plans it (:func:`plannable`: arcs shrink to fit
short legs, lines the joints cannot hold at v_r are run time-optimally).  Margins
are the physics' (``accel_margin`` and ``velocity_margin`` None, derived from the
task's servo).  Why 1-15 cm legs: the step time grows with the samples simulated,
path length / v_r / ts plus the corners' slow arcs, and 24 corners of legs up to
25 cm at v_r = 0.03 m/s and ts = 0.5 ms are 100 000 samples and more.  Legs of
1-15 cm keep short legs (arcs that must shrink, lines too short to join two
corner speeds) and bound a path at about 2 m (median about 1 m), so that the
median step at the analytical settings stays near 10 ms (docs/environments.md
has the measured times).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np
from numpy.typing import NDArray

from .compensator import Poles
from .config import Task, experiment_task
from .planner import arcs_fit_at_full_tolerance, held_path_geometry
from .servo import ServoParams

FloatArray = NDArray[np.float64]

#: Largest corner count of the envs' fixed-size action and observation.
K_MAX = 6
#: Task seeds RandomPath-v0 trains on (its default ``task_seeds``): ``[low, high)``.
TRAIN_TASK_SEEDS = (0, 1_000_000)
#: Held-out tasks ``TEST_TASK_SEED + i`` of ``mk3s evaluate`` (disjoint from training).
TEST_TASK_SEED = 1_000_000
#: Held-out tasks ``VALIDATION_TASK_SEED + i`` of the periodic evaluation during training
#: (disjoint from both the training and the test seeds).
VALIDATION_TASK_SEED = 2_000_000


#: The speed margin of the v0 distribution and envs (the first planner's default).
V0_VELOCITY_MARGIN = 0.01


@dataclass(frozen=True)
class RandomTaskParams:
    """Ranges of the random task distribution (SI units in the names).

    ``accel_margin`` is 0.2 rather than the chapter experiment's 0.1: at
    v_r up to 0.2 m/s the held taught data's ripple ``Kp Kv |qd| ts / 2``
    (deviations §2; ``docs/analytic.md``) alone can reach 0.1 of a 0.5 rad/s^2
    limit, and a task no setting can run without saturation would be no test
    of the settings.
    """

    max_corners: int = K_MAX
    rated_velocity_mps: tuple[float, float] = (0.05, 0.20)
    accel_limit_radps2: tuple[float, float] = (0.5, 1.0)
    tolerance_m: tuple[float, float] = (0.5e-3, 2.0e-3)
    segment_length_m: tuple[float, float] = (0.05, 0.20)
    interior_angle_deg: tuple[float, float] = (30.0, 160.0)
    box_low_m: tuple[float, float, float] = (0.20, -0.25, 0.02)
    box_high_m: tuple[float, float, float] = (0.48, 0.25, 0.40)
    min_workspace_margin_m: float = 0.04
    min_radius_m: float = 0.2
    accel_margin: float | None = 0.2
    velocity_margin: float | None = V0_VELOCITY_MARGIN
    max_draws: int = 10_000
    #: None: the chapter's servo.  A range: per-joint gains (1/s) drawn log-uniform in it.
    gain_range_per_s: tuple[float, float] | None = None
    #: None: the chapter's 1 ms.  A range: the sample time (s), log-uniform.
    sample_time_s: tuple[float, float] | None = None
    #: False: one limit for all joints (v0).  True: each joint's limit drawn on its own.
    per_joint_limits: bool = False
    #: "v0": only what the first planner accepted (see :func:`plannable_as_v0`);
    #: "reachable": every path the planner plans.
    acceptance: Literal["v0", "reachable"] = "v0"


#: Wide ranges for benchmarks and property tests: up to 15 corners from 10 to 179 deg, short
#: and long segments, v_r up to 0.3 m/s, per-joint limits 0.3-2 rad/s^2, per-joint gains
#: 5-40 1/s, sample times 0.5-2 ms, margins from the physics; every plannable path is kept
#: (lines the joints cannot hold at v_r, arcs that must shrink to fit).
WIDE_TASK_PARAMS = RandomTaskParams(
    max_corners=15,
    rated_velocity_mps=(0.05, 0.30),
    accel_limit_radps2=(0.3, 2.0),
    segment_length_m=(0.01, 0.25),
    interior_angle_deg=(10.0, 179.0),
    accel_margin=None,
    velocity_margin=None,
    gain_range_per_s=(5.0, 40.0),
    sample_time_s=(0.5e-3, 2.0e-3),
    per_joint_limits=True,
    acceptance="reachable",
)


#: Largest corner count of RandomPath-v1 (its action and observation size, and the least of
#: ChapterPath-v1's).
K_MAX_V1 = 24

#: The task distribution of RandomPath-v1 (module docstring): up to 24 corners from 10 to 178 deg,
#: 1-15 cm legs, v_r 0.03-0.3 m/s, per-joint limits 0.3-2 rad/s^2, per-joint gains 5-40 1/s,
#: sample times 0.5-2 ms, tolerances 0.2-5 mm, margins from the physics; every plannable path is
#: kept.
V1_TASK_PARAMS = RandomTaskParams(
    max_corners=K_MAX_V1,
    rated_velocity_mps=(0.03, 0.30),
    accel_limit_radps2=(0.3, 2.0),
    tolerance_m=(0.2e-3, 5.0e-3),
    segment_length_m=(0.01, 0.15),
    interior_angle_deg=(10.0, 178.0),
    accel_margin=None,
    velocity_margin=None,
    gain_range_per_s=(5.0, 40.0),
    sample_time_s=(0.5e-3, 2.0e-3),
    per_joint_limits=True,
    acceptance="reachable",
)

#: Per registered env id: the default ``max_corners`` of its action and observation (ChapterPath-v1:
#: the least; a task with more corners gets its own count) and the distribution its RandomPath
#: draws from (a ChapterPath id: that of the RandomPath id of the same version).
ENV_TASK_PARAMS: dict[str, tuple[int, RandomTaskParams]] = {
    "mk3s_gym/ChapterPath-v0": (K_MAX, RandomTaskParams()),
    "mk3s_gym/RandomPath-v0": (K_MAX, RandomTaskParams()),
    "mk3s_gym/ChapterPath-v1": (K_MAX_V1, V1_TASK_PARAMS),
    "mk3s_gym/RandomPath-v1": (K_MAX_V1, V1_TASK_PARAMS),
    # RandomPath-v1's tasks, run on mismatched servos (mk3s_gym.robust_env)
    "mk3s_gym/RobustPath-v0": (K_MAX_V1, V1_TASK_PARAMS),
}


def env_task_params(env_id: str) -> tuple[int, RandomTaskParams]:
    """``(max_corners, params)`` of a registered env id (:data:`ENV_TASK_PARAMS`): the held-out
    task ``i`` of a RandomPath id is ``random_task(TEST_TASK_SEED + i, params)``, observed with
    ``ObservationLayout(max_corners)``.

    Raises
    ------
    ValueError
        If ``env_id`` is not a registered id.
    """
    try:
        return ENV_TASK_PARAMS[env_id]
    except KeyError:
        raise ValueError(f"env id {env_id!r} is not one of {', '.join(ENV_TASK_PARAMS)}") from None


#: Redraws of one segment before the path is restarted from a new start point.
SEGMENT_TRIES = 50


# The path is drawn by compiled code (numba's np.random.Generator draws the same numbers from the
# same bit generator as numpy's); every test is written as numpy evaluates it (linspace, the
# row norms, hypot), so a seed gives the same path as the numpy version of this draw did.


@numba.njit(cache=True)
def _norm3(v: FloatArray) -> float:
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


@numba.njit(cache=True)
def _unit(rng: np.random.Generator) -> FloatArray:
    v = rng.normal(size=3)
    return v / _norm3(v)


@numba.njit(cache=True)
def _turn(d: FloatArray, beta: float, rng: np.random.Generator) -> FloatArray:
    """A unit direction making the interior angle ``beta`` (rad) with the incoming ``d``."""
    a = _unit(rng)
    e1 = a - (a[0] * d[0] + a[1] * d[1] + a[2] * d[2]) * d
    e1 = e1 / _norm3(e1)
    th = math.pi - beta  # turning angle
    return math.cos(th) * d + math.sin(th) * e1


@numba.njit(cache=True)
def _point_ok(x: float, y: float, z: float, lo: FloatArray, hi: FloatArray, links: FloatArray,
              min_margin: float, min_radius: float) -> bool:  # fmt: skip
    if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]):
        return False
    rxy = math.hypot(x, y)
    dist = math.hypot(rxy - links[0], z)
    margin = min(links[1] + links[2] - dist, dist - abs(links[1] - links[2]))
    return margin >= min_margin and rxy >= min_radius


@numba.njit(cache=True)
def _segment_inside(a: FloatArray, b: FloatArray, lo: FloatArray, hi: FloatArray, links: FloatArray,
                    min_margin: float, min_radius: float) -> bool:  # fmt: skip
    """Points every 5 mm or closer from a to b (both included) all pass :func:`_point_ok`."""
    seg = b - a
    n = max(2, int(math.ceil(_norm3(seg) / 5e-3)))
    step = 1.0 / (n - 1)
    for k in range(n):
        f = 1.0 if k == n - 1 else k * step
        if not _point_ok(a[0] + f * seg[0], a[1] + f * seg[1], a[2] + f * seg[2], lo, hi, links, min_margin,
                         min_radius):  # fmt: skip
            return False
    return True


@numba.njit(cache=True)
def _draw_path_kernel(rng: np.random.Generator, n: int, lo: FloatArray, hi: FloatArray, seg_lo: float, seg_hi: float,
                      b_lo: float, b_hi: float, links: FloatArray, min_margin: float, min_radius: float,
                      tries: int) -> tuple[bool, FloatArray]:  # fmt: skip
    wp = np.empty((n + 2, 3))
    for c in range(3):
        wp[0, c] = rng.uniform(lo[c], hi[c])
    if not _point_ok(wp[0, 0], wp[0, 1], wp[0, 2], lo, hi, links, min_margin, min_radius):
        return False, wp
    d = _unit(rng)
    for k in range(n + 1):
        ok = False
        dk = d
        for _ in range(tries):
            dk = _turn(d, rng.uniform(b_lo, b_hi), rng) if k else _unit(rng)
            nxt = wp[k] + rng.uniform(seg_lo, seg_hi) * dk
            if _segment_inside(wp[k], nxt, lo, hi, links, min_margin, min_radius):
                ok = True
                break
        if not ok:
            return False, wp
        wp[k + 1] = nxt
        d = dk
    return True, wp


#: Drafts drawn per compiled call: handing numpy's Generator to compiled code costs more than
#: drawing a draft, so a few are drawn ahead (about 1.9 are needed per v0 task, 1.2 per v1).
DRAFTS_PER_CALL = 4

# Columns of a draft's raw draws (:func:`_draw_drafts_kernel`): v_r (m/s), the three acceleration
# limits (rad/s^2; one draw repeated unless per joint), the uniform of log(tolerance), the uniforms
# of log(Kp) and log(Kv) per joint and of log(ts); the last seven only where drawn.
_D_VR, _D_ACC, _D_TOL, _D_KP, _D_KV, _D_TS, _D_WIDTH = 0, 1, 4, 5, 8, 11, 12


@numba.njit(cache=True)
def _draw_drafts_kernel(rng: np.random.Generator, k: int, n: int, vr_lo: float, vr_hi: float, per_joint: bool,
                        acc_lo: float, acc_hi: float, log_tol_lo: float, log_tol_hi: float, lo: FloatArray,
                        hi: FloatArray, seg_lo: float, seg_hi: float, b_lo: float, b_hi: float, links: FloatArray,
                        min_margin: float, min_radius: float, tries: int, gains: bool, log_g_lo: float,
                        log_g_hi: float, times: bool, log_t_lo: float, log_t_hi: float,
                        ) -> tuple[NDArray[np.bool_], FloatArray, FloatArray]:  # fmt: skip
    """``k`` consecutive drafts of :func:`random_task`, drawn in its order (v_r, the limits, the
    tolerance, the path, then, for a path that stayed inside, the gains and the sample time):
    whether each path stayed inside, the raw draws (``_D_*`` columns) and the paths."""
    ok = np.zeros(k, dtype=np.bool_)
    raw = np.zeros((k, _D_WIDTH))
    paths = np.zeros((k, n + 2, 3))
    for i in range(k):
        raw[i, _D_VR] = rng.uniform(vr_lo, vr_hi)
        if per_joint:
            raw[i, _D_ACC : _D_ACC + 3] = rng.uniform(acc_lo, acc_hi, size=3)
        else:
            a = rng.uniform(acc_lo, acc_hi)
            raw[i, _D_ACC], raw[i, _D_ACC + 1], raw[i, _D_ACC + 2] = a, a, a
        raw[i, _D_TOL] = rng.uniform(log_tol_lo, log_tol_hi)
        ok[i], paths[i] = _draw_path_kernel(rng, n, lo, hi, seg_lo, seg_hi, b_lo, b_hi, links, min_margin,
                                            min_radius, tries)  # fmt: skip
        if not ok[i]:
            continue
        if gains:
            raw[i, _D_KP : _D_KP + 3] = rng.uniform(log_g_lo, log_g_hi, size=3)
            raw[i, _D_KV : _D_KV + 3] = rng.uniform(log_g_lo, log_g_hi, size=3)
        if times:
            raw[i, _D_TS] = rng.uniform(log_t_lo, log_t_hi)
    return ok, raw, paths


def random_task(seed: int, params: RandomTaskParams | None = None) -> Task:
    """Task number ``seed`` of the random distribution (module docstring).

    Raises
    ------
    ValueError
        If ``seed`` is not a non-negative integer.
    RuntimeError
        If no draw is accepted within ``params.max_draws`` (not seen with the defaults).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"task seed {seed!r} must be a non-negative integer")
    prm = params or RandomTaskParams()
    rng = np.random.default_rng(int(seed))
    base = experiment_task()
    arm = base.arm
    n = int(rng.integers(1, prm.max_corners + 1))
    b_lo, b_hi = (math.radians(x) for x in prm.interior_angle_deg)
    lo_t, hi_t = prm.tolerance_m
    g_lo, g_hi = (math.log(x) for x in prm.gain_range_per_s) if prm.gain_range_per_s is not None else (0.0, 0.0)
    t_lo, t_hi = (math.log(x) for x in prm.sample_time_s) if prm.sample_time_s is not None else (0.0, 0.0)
    draw_args = (
        n, float(prm.rated_velocity_mps[0]), float(prm.rated_velocity_mps[1]), prm.per_joint_limits,
        float(prm.accel_limit_radps2[0]), float(prm.accel_limit_radps2[1]), math.log(lo_t), math.log(hi_t),
        np.asarray(prm.box_low_m, dtype=float), np.asarray(prm.box_high_m, dtype=float),
        float(prm.segment_length_m[0]), float(prm.segment_length_m[1]), b_lo, b_hi,
        np.asarray(arm.links, dtype=float), float(prm.min_workspace_margin_m), float(prm.min_radius_m), SEGMENT_TRIES,
        prm.gain_range_per_s is not None, g_lo, g_hi, prm.sample_time_s is not None, t_lo, t_hi,
    )  # fmt: skip
    # The drafts come DRAFTS_PER_CALL at a time from the same generator, in the order the draws were
    # always made; those drawn past the kept one are never used (the generator is this call's own).
    ok, raw, paths, next_draft = np.zeros(0, dtype=np.bool_), np.zeros((0, _D_WIDTH)), np.zeros((0, n + 2, 3)), 0
    for _ in range(prm.max_draws):
        if next_draft == len(ok):
            ok, raw, paths = _draw_drafts_kernel(rng, DRAFTS_PER_CALL, *draw_args)
            next_draft = 0
        i = next_draft
        next_draft += 1
        d = raw[i]
        vr = float(d[_D_VR])
        amax = (float(d[_D_ACC]), float(d[_D_ACC + 1]), float(d[_D_ACC + 2]))
        tol = float(math.exp(d[_D_TOL]))
        if not ok[i]:
            continue
        w = paths[i].copy()
        kp: tuple[float, ...] = base.servo.kp
        kv: tuple[float, ...] = base.servo.kv
        ts = base.servo.ts
        if prm.gain_range_per_s is not None:  # drawn after the path: the v0 draws stay as they were
            kp = tuple(math.exp(float(x)) for x in d[_D_KP : _D_KP + 3])
            kv = tuple(math.exp(float(x)) for x in d[_D_KV : _D_KV + 3])
        if prm.sample_time_s is not None:
            ts = float(math.exp(d[_D_TS]))
        servo = ServoParams(kp=kp, kv=kv, accel_limit=amax, ts=ts)  # type: ignore[arg-type]
        task = Task(
            waypoints=w,
            rated_velocity=vr,
            corner_velocity=(0.1 * vr * (1.0 - (prm.velocity_margin or V0_VELOCITY_MARGIN)),) * n,
            tolerance=tol,
            servo=servo,
            poles=Poles(),
            arm=arm,
            tolerance_margin=base.tolerance_margin,
            accel_margin=prm.accel_margin,
            velocity_margin=prm.velocity_margin,
            conventional_velocity=base.conventional_velocity,
            trade_acceleration=False,  # the environments' rule, as shipped
        )
        if plannable_as_v0(task) if prm.acceptance == "v0" else plannable(task):
            return task
    raise RuntimeError(f"no random task accepted for seed {seed} in {prm.max_draws} draws")


def plannable(task: Task) -> bool:
    """True when the planner plans the task (its placeholder corner speeds included)."""
    from .core.functional import plans  # the core imports this module

    return plans(task)


def plannable_as_v0(task: Task) -> bool:
    """The acceptance rule of the v0 distribution, kept so that its tasks stay the same.

    The first planner rejected paths whose arcs did not fit their legs at the
    full tolerance and lines the joints could not hold at v_r; the planner now
    runs both (shrunk arcs, time-optimal lines), but RandomPath-v0 draws only
    from the paths the first one accepted (and whose placeholder corner speeds
    it could plan).
    """
    try:
        # One compiled call checks the arcs, then the lines up to the first that does not hold v_r;
        # a kept draft's geometry is the one its task's ``geometry`` then returns (path_geometry
        # keeps it).
        if held_path_geometry(task.planner_input(), full_arcs=True) is None:
            return False
    except ValueError:
        # A path the planner rejects: the arcs' check runs first, as it always did (it raises
        # for a reversal corner); either way the draft is not kept.
        arcs_fit_at_full_tolerance(task.waypoints, task.tolerance, task.tolerance_margin)
        return False
    return plannable(task)
