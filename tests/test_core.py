"""The functional core and the native vector envs.

Independent references: the reference pipeline (``pipeline.run_proposed`` with
python-side planning, ``compensator.design`` and ``metrics.compute_metrics``),
N single calls for the batch, N single envs and gymnasium's own ``SyncVectorEnv``
(SAME_STEP autoreset) for the vector env.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

import mk3s_gym
from mk3s_gym.analytic import reachable_corner_velocity
from mk3s_gym.core import Settings, prepare, transition, transition_batch
from mk3s_gym.core.codec import decode_action
from mk3s_gym.core.plant import Plant
from mk3s_gym.core.reward import reward_scales, reward_terms
from mk3s_gym.envs import chapter_task_v0, v0_task
from mk3s_gym.pipeline import run_proposed
from mk3s_gym.tasks import WIDE_TASK_PARAMS, random_task

FAST = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _task(kind: str, k: int):  # type: ignore[no-untyped-def]
    if kind == "chapter":
        return chapter_task_v0()
    if kind == "v0":
        return v0_task(random_task(k))
    return random_task(k, WIDE_TASK_PARAMS)


def _settings(task, rng: np.random.Generator) -> Settings:  # type: ignore[no-untyped-def]
    n = len(task.waypoints) - 2
    return decode_action(rng.uniform(-1.0, 1.0, max(6, n) + 3), task)


def _reference(task, s: Settings):  # type: ignore[no-untyped-def]
    """The reference pipeline, with the env's fallback for a rejected plan."""
    error, vt = None, s.corner_velocity
    try:
        run = run_proposed(task, vt, poles=s.poles)
    except ValueError as exc:
        error, vt = str(exc), reachable_corner_velocity(task, vt)
        run = run_proposed(task, vt, poles=s.poles)
    m = run.metrics
    terms = reward_terms(m.cycle_time_s, m.max_contour_error_m, m.saturated_fraction, m.max_speed_mps,
                         float(run.t[-1]), task, scales=reward_scales(task), unplannable=error is not None)  # fmt: skip
    return m, terms, error, vt


@FAST
@given(kind=st.sampled_from(["chapter", "v0", "wide"]), k=st.integers(0, 10**6), seed=st.integers(0, 2**31 - 1))
def test_transition_matches_the_reference_pipeline(kind, k, seed):
    task = _task(kind, k)
    s = _settings(task, np.random.default_rng(seed))
    m, terms, error, vt = _reference(task, s)
    out = transition(prepare(task), s)
    assert out.error == error
    assert out.executed.corner_velocity == pytest.approx(vt, rel=0, abs=0)
    new, old = out.metrics.to_dict(), m.to_dict()
    assert new["satisfies"] == old["satisfies"]
    for key in ("planned_duration_s", "max_contour_error_m", "rms_contour_error_m", "max_tracking_error_m",
                "max_speed_mps", "saturated_fraction"):  # fmt: skip
        assert new[key] == pytest.approx(old[key], rel=1e-12, abs=1e-15), key
    assert (new["cycle_time_s"] is None) == (old["cycle_time_s"] is None)
    if old["cycle_time_s"] is not None:
        assert new["cycle_time_s"] == pytest.approx(old["cycle_time_s"], rel=1e-12)
    np.testing.assert_allclose(new["max_command_accel_radps2"], old["max_command_accel_radps2"], rtol=1e-12)
    assert out.reward == pytest.approx(terms.total, rel=1e-12, abs=1e-12)


def _mixed_batch(ks: list[int], rng: np.random.Generator) -> tuple[list, list[Settings]]:
    """Task states alternating v0 and wide random tasks ``ks``, and a random setting for each."""
    states = [prepare(_task("wide" if i % 2 else "v0", k)) for i, k in enumerate(ks)]
    return states, [_settings(s.task, rng) for s in states]


@FAST
@given(ks=st.lists(st.integers(0, 10**6), min_size=2, max_size=5), seed=st.integers(0, 2**31 - 1))
def test_batch_equals_single_calls_bit_for_bit(ks, seed):
    rng = np.random.default_rng(seed)
    states, sets = _mixed_batch(ks, rng)
    batch = transition_batch(states, sets)
    for b, s, x in zip(batch, states, sets):
        one = transition(s, x)
        assert b.reward == one.reward
        assert b.metrics == one.metrics
        assert b.executed == one.executed and b.error == one.error
    # One task, many settings.
    more = [_settings(states[0].task, rng) for _ in range(6)]
    for b, x in zip(transition_batch(states[0], more), more):
        assert b.metrics == transition(states[0], x).metrics


@FAST
@given(ks=st.lists(st.integers(0, 10**6), min_size=3, max_size=9), seed=st.integers(0, 2**31 - 1))
def test_batch_results_do_not_depend_on_the_threads(ks, seed):
    # The threads take elements from a shared counter, longest first: whatever the thread count,
    # every element runs exactly once and gives the same numbers, with and without early stops.
    import numba

    from mk3s_gym.core import reward_batch

    rng = np.random.default_rng(seed)
    states, sets = _mixed_batch(ks, rng)
    before = numba.get_num_threads()
    results = []
    try:
        for threads in (1, numba.config.NUMBA_NUM_THREADS):
            numba.set_num_threads(threads)
            outs = transition_batch(states, sets)
            # The median reward as every run's floor: the runs certain to lose stop early.
            floors = np.full(len(ks), float(np.median([o.reward for o in outs])))
            results.append(([(o.reward, o.metrics, o.executed) for o in outs],
                             reward_batch(states, sets, floors=floors).tobytes()))  # fmt: skip
    finally:
        numba.set_num_threads(before)
    assert results[1] == results[0]


@pytest.mark.parametrize("n", [0, 1, 3])
def test_meanwhile_runs_alongside_and_changes_nothing(n):
    # The vector envs reset their sub-envs on a second thread while the compiled batch runs:
    # it runs once, on another thread, the outcomes are those without it, and its error surfaces.
    import threading

    states = [prepare(_task("v0", k)) for k in range(n)]
    rng = np.random.default_rng(n)
    sets = [_settings(s.task, rng) for s in states]
    calls: list[str] = []
    alone = transition_batch(states, sets)
    along = transition_batch(states, sets, meanwhile=lambda: calls.append(threading.current_thread().name))
    assert [(o.reward, o.metrics, o.executed) for o in along] == [(o.reward, o.metrics, o.executed) for o in alone]
    assert len(calls) == 1
    assert n == 0 or calls[0] != threading.current_thread().name

    def fails() -> None:
        raise KeyError("from the side thread")

    with pytest.raises(KeyError, match="from the side thread"):
        transition_batch(states, sets, meanwhile=fails)


def test_fetch_add_is_atomic_across_threads():
    import numba

    from mk3s_gym.core.atomics import fetch_add

    @numba.njit(parallel=True)
    def tickets(n: int) -> NDArray[np.int64]:
        c = np.zeros(1, dtype=np.int64)
        seen = np.zeros(n, dtype=np.int64)
        for _ in numba.prange(4):
            while True:
                j = fetch_add(c, 0, 1)
                if j >= n:
                    break
                seen[j] += 1
        return seen

    seen = tickets(200_000)
    assert seen.min() == 1 and seen.max() == 1  # every ticket handed out exactly once


def test_claim_below_hands_out_each_ready_unit_once_across_threads():
    """Two threads claim units while a third makes them ready: each unit goes to exactly one."""
    import threading

    import numba

    from mk3s_gym.core.atomics import atomic_load, atomic_store, claim_below, relax

    @numba.njit(nogil=True)
    def claimer(c: NDArray[np.int64], seen: NDArray[np.int64], n: int) -> None:
        while True:
            j = claim_below(c, 0, 1)
            if j >= 0:
                seen[j] += 1
            elif atomic_load(c, 1) >= n:
                if atomic_load(c, 0) >= n:
                    return
            else:
                relax()

    @numba.njit(nogil=True)
    def producer(c: NDArray[np.int64], n: int) -> None:
        for k in range(1, n + 1):
            atomic_store(c, 1, k)  # unit k - 1 is ready

    n = 100_000
    c = np.zeros(2, dtype=np.int64)
    seen = [np.zeros(n, dtype=np.int64) for _ in range(2)]
    claimer(np.array([5, 5], dtype=np.int64), np.zeros(5, dtype=np.int64), 5)  # compile first
    producer(np.zeros(2, dtype=np.int64), 1)
    threads = [threading.Thread(target=claimer, args=(c, s, n)) for s in seen]
    for t in threads:
        t.start()
    producer(c, n)
    for t in threads:
        t.join()
    total = seen[0] + seen[1]
    assert (total == 1).all() and int(c[0]) == n


def test_outcome_run_is_the_reference_run():
    task = chapter_task_v0()
    s = Settings(task.corner_velocity, task.poles)
    out = transition(prepare(task), s)
    assert out.run.metrics.max_contour_error_m == pytest.approx(out.metrics.max_contour_error_m, rel=1e-12)
    assert out.run.t.size == round(out.horizon_s / task.servo.ts) + 1


def test_transition_rejects_settings_outside_the_planner_range():
    task = chapter_task_v0()
    state = prepare(task)
    with pytest.raises(ValueError, match="corner_velocity\\[0\\]"):
        transition(state, Settings((task.rated_velocity * 2, 0.02), task.poles))
    with pytest.raises(ValueError, match="interior waypoints"):
        transition(state, Settings((0.02,), task.poles))
    with pytest.raises(ValueError, match="one per setting"):
        transition_batch([state, state], [Settings(task.corner_velocity, task.poles)])


# --------------------------------------------------------------------------- vector envs


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
def test_make_vec_vector_entry_point_equals_single_envs(env_id):
    n, seed = 4, 123
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    singles = [gym.make(env_id).unwrapped for _ in range(n)]
    obs, info = venv.reset(seed=seed)
    ref = [e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]
    np.testing.assert_array_equal(obs, np.stack(ref))
    assert venv.observation_space.contains(obs)
    rng = np.random.default_rng(0)
    for _ in range(3):
        a = rng.uniform(-1, 1, venv.action_space.shape).astype(np.float32)
        obs, r, term, trunc, info = venv.step(a)
        assert obs.dtype == np.float32 and r.dtype == np.float64
        assert term.all() and not trunc.any()
        for i, e in enumerate(singles):
            o1, r1, *_ = e.step(a[i])
            assert r[i] == r1  # bit for bit
            np.testing.assert_array_equal(info["final_obs"][i], o1)
            np.testing.assert_array_equal(obs[i], e.reset()[0])  # SAME_STEP: the next task's observation
        assert venv.observation_space.contains(obs)
    venv.close()


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
def test_vector_env_matches_gymnasiums_sync_vector_env(env_id):
    n, seed = 3, 7
    mine = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")
    ref = gym.vector.SyncVectorEnv([lambda: gym.make(env_id) for _ in range(n)],
                                   autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)  # fmt: skip
    np.testing.assert_array_equal(mine.reset(seed=seed)[0], ref.reset(seed=seed)[0])
    rng = np.random.default_rng(1)
    for _ in range(3):
        a = rng.uniform(-1, 1, mine.action_space.shape).astype(np.float32)
        o1, r1, t1, u1, i1 = mine.step(a)
        o2, r2, t2, u2, i2 = ref.step(a)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(t1, t2)
        np.testing.assert_array_equal(u1, u2)
        np.testing.assert_array_equal(np.stack(i1["final_obs"]), np.stack(i2["final_obs"]))
    mine.close()
    ref.close()


def test_vector_env_rejects_bad_arguments():
    with pytest.raises(ValueError, match="num_envs"):
        gym.make_vec(mk3s_gym.ENV_IDS[0], num_envs=0, vectorization_mode="vector_entry_point")
    venv = gym.make_vec(mk3s_gym.ENV_IDS[0], num_envs=2, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((3, 9), np.float32))
    with pytest.raises(ValueError, match="seeds"):
        venv.reset(seed=[1, 2, 3])


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
def test_vector_env_needs_a_reset_and_checks_every_argument_before_resetting(env_id):
    venv = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point")
    action = np.zeros(venv.action_space.shape, np.float32)
    with pytest.raises(gym.error.ResetNeeded):  # the sub-envs hold only a placeholder task
        venv.step(action)
    obs, info = venv.reset(seed=3)
    random = venv.unwrapped.random_tasks
    bad = [dict(seed=[1, -1]), dict(seed=[1, "2"]), dict(seed="7"), dict(options={"bogus": 1}),
           dict(options={"task_seed": 2**63 if random else 1})]  # fmt: skip
    for kw in bad:
        with pytest.raises(ValueError):
            venv.reset(**kw)
        # Nothing changed: the same tasks, and below, the same next step as a vector env never asked.
        assert [e.task_seed for e in venv.unwrapped.envs] == list(np.where(info["task_seed"] < 0, None,
                                                                           info["task_seed"]))  # fmt: skip
    again = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point")
    again.reset(seed=3)
    a, b = venv.step(action), again.step(action)
    assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()
    assert a[4]["task_seed"].tobytes() == b[4]["task_seed"].tobytes()  # the generators were not reseeded


def test_vector_env_takes_numpy_integer_seeds_in_a_list_as_python_ints():
    """np.int64 passes the seed check, so it must reach every sub-env as the int it stands for
    (gymnasium's own reset refuses anything else, which would leave earlier sub-envs reset)."""
    venv = gym.make_vec(mk3s_gym.ENV_IDS[1], num_envs=3, vectorization_mode="vector_entry_point")
    ref = gym.make_vec(mk3s_gym.ENV_IDS[1], num_envs=3, vectorization_mode="vector_entry_point")
    obs, info = venv.reset(seed=[np.int64(5), 6, np.uint32(7)])
    obs_ref, info_ref = ref.reset(seed=[5, 6, 7])
    assert obs.tobytes() == obs_ref.tobytes()
    assert info["task_seed"].tobytes() == info_ref["task_seed"].tobytes()


def test_vector_env_takes_same_step_autoreset_only():
    same = gym.vector.AutoresetMode.SAME_STEP
    for mode in (None, same, "SameStep"):
        venv = gym.make_vec(mk3s_gym.ENV_IDS[0], num_envs=1, vectorization_mode="vector_entry_point",
                            **({} if mode is None else {"autoreset_mode": mode}))  # fmt: skip
        assert venv.metadata["autoreset_mode"] == same
    for mode in (gym.vector.AutoresetMode.NEXT_STEP, gym.vector.AutoresetMode.DISABLED, "next"):
        with pytest.raises(ValueError, match="SAME_STEP.*sync"):
            gym.make_vec(mk3s_gym.ENV_IDS[0], num_envs=1, vectorization_mode="vector_entry_point",
                         autoreset_mode=mode)  # fmt: skip


def test_vector_env_info_holds_the_runs_scalars():
    venv = gym.make_vec(mk3s_gym.ENV_IDS[1], num_envs=2, vectorization_mode="vector_entry_point")
    venv.reset(seed=5)
    _, r, _, _, info = venv.step(np.zeros((2, 9), np.float32))
    fi = info["final_info"]
    np.testing.assert_array_equal(fi["reward"], r)
    assert all(np.all(np.isfinite(fi[k])) or k == "cycle_time_s" for k in fi)
    assert fi["max_contour_error_m"].shape == (2,)
    assert info["task_seed"].dtype == np.int64 and info["_final_obs"].all()
    assert not math.isnan(float(fi["max_speed_mps"][0]))


@FAST
@given(kind=st.sampled_from(["chapter", "v0", "wide"]), k=st.integers(0, 10**6), seed=st.integers(0, 2**31 - 1),
       delay=st.integers(0, 3), gain=st.floats(0.5, 2.0))  # fmt: skip
def test_one_transition_shared_by_two_threads_gives_the_same_numbers(kind, k, seed, delay, gain):
    import mk3s_gym.core.functional as functional

    task = _task(kind, k)
    state = prepare(task)
    s = _settings(task, np.random.default_rng(seed))
    plant = Plant(kp_scale=(gain, 1.0, 1.0), kv_scale=(1.0, gain, 1.0), delay_samples=delay)
    before = functional.PAIR_THREADS
    try:
        functional.PAIR_THREADS = False
        one = [transition(state, s), transition(state, s, plant=plant)]
        functional.PAIR_THREADS = True
        two = [transition(state, s), transition(state, s, plant=plant)]
    finally:
        functional.PAIR_THREADS = before
    for a, b in zip(one, two):
        assert a.metrics == b.metrics and a.reward == b.reward and a.error == b.error


def test_a_batch_element_rerun_alone_gets_buffers_for_its_own_task():
    # A batch's rejected element reruns alone with the batch's arrays, its task not task 0: the shared
    # run must size its plan buffers for its own task (a 13-corner path after a 1-corner one), on a
    # thread whose buffers are new.
    import threading

    import mk3s_gym.core.functional as functional

    small = prepare(v0_task(random_task(11)))
    big = prepare(random_task(0, WIDE_TASK_PARAMS))
    assert big.packed.max_rows > 4 * small.packed.max_rows
    sets = [Settings(small.task.corner_velocity, small.task.poles),
            decode_action(np.ones(len(big.task.waypoints) + 1), big.task)]  # fmt: skip
    results: dict[bool, list] = {}

    def run(pair: bool) -> None:
        results[pair] = transition_batch([small, big], sets)

    before = functional.PAIR_THREADS
    try:
        for pair in (False, True):
            functional.PAIR_THREADS = pair
            t = threading.Thread(target=run, args=(pair,))
            t.start()
            t.join()
    finally:
        functional.PAIR_THREADS = before
    assert results[True][1].error is not None  # the big task's fastest setting is rejected, and rerun
    for a, b in zip(results[False], results[True]):
        assert a.metrics == b.metrics and a.reward == b.reward and a.executed == b.executed


def test_the_pair_chooser_runs_the_faster_way_and_probes_the_other():
    from mk3s_gym.core.functional import PairChooser

    c = PairChooser(probe_every=4, smoothing=0.5)
    assert c.pick() is True
    c.record(True, 5.0, 1000)  # the first run shared is a warm-up (compiled code loading): not counted
    assert c.seconds_per_sample == [None, None] and c.pick() is True
    c.record(True, 2e-3, 1000)  # 2 us per sample shared
    assert c.pick() is False
    c.record(False, 9.0, 1000)  # the warm-up alone
    assert c.pick() is False
    c.record(False, 1e-3, 1000)  # 1 us alone: alone is faster
    picks = [c.pick() for _ in range(8)]
    assert picks == [False, False, False, True, False, False, False, True]  # runs 5..12: a probe every 4th
    c.record(True, 1.6e-3, 1000)  # faster than the estimate: taken at once
    assert c.seconds_per_sample[0] == pytest.approx(1.6e-6)
    c.record(True, 2.6e-3, 1000)  # slower: moves the estimate halfway (smoothing 0.5)
    assert c.seconds_per_sample[0] == pytest.approx(2.1e-6)
    c.record(True, 0.2e-3, 1000)  # sharing became faster (the other cores freed up)
    assert c.seconds_per_sample[0] < c.seconds_per_sample[1]
    assert [c.pick() for _ in range(4)] == [True, True, True, False]  # runs 13..16
    c.record(False, 50e-3, 1000)  # one slow run alone (a pause) moves its estimate, not past sharing's
    assert c.seconds_per_sample[1] == pytest.approx(25.5e-6)
    before = list(c.seconds_per_sample)
    c.record(False, 1.0, 0)  # a rejected plan simulates no samples: not counted
    assert c.seconds_per_sample == before


def _pair_workspace(n: int, args) -> tuple[list[NDArray[np.generic]], list[NDArray[np.int64]]]:  # type: ignore[no-untyped-def]
    """Buffers of ``run_element_pair`` for ``n`` samples (the per-sample ones filled with junk), and its
    zeroed ``sync``, ``sampled``, ``bad`` and ``done`` rows."""
    from mk3s_gym.core import kernel as K

    arrays = [np.full((n, 3), np.nan) for _ in range(8)] + [np.ones(n, dtype=np.bool_)]
    arrays += [np.full((n, 3), np.nan), np.full((n, 3), np.nan), np.full(n, np.nan)]
    mp, mr = int(args[2][0, K.TI_MAXPIECES]), int(args[2][0, K.TI_MAXROWS])
    arrays += [np.full(mp, 7, dtype=np.int64), np.full(mp, np.nan), np.full(mp, np.nan),
               np.full((mp, K.CART_WIDTH), np.nan), np.full(mp + 1, 7, dtype=np.int64), np.full(mr, np.nan),
               np.full((mr, 3), np.nan), np.full((mr, 3), np.nan), np.full((mr, 3), np.nan)]  # fmt: skip
    nb = -(-n // K.BLOCK)
    return arrays, [np.zeros(K.SY_WIDTH, dtype=np.int64)] + [np.zeros(nb, dtype=np.int64) for _ in range(3)]


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(["chapter", "wide"]), k=st.integers(0, 10**6), seed=st.integers(0, 2**31 - 1),
       order=st.sampled_from(["alone", "together", "second_late", "second_first"]))  # fmt: skip
def test_the_shared_kernel_equals_the_one_thread_kernel_whoever_arrives_first(kind, k, seed, order):
    import threading
    import time

    from mk3s_gym.core import kernel as K
    from mk3s_gym.core.functional import kernel_arguments

    task = _task(kind, k)
    state = prepare(task)
    rng = np.random.default_rng(seed)
    s = _settings(task, rng)
    args = kernel_arguments([state], np.zeros(1, dtype=np.int64), [s])
    e3, e1, eb = np.empty((0, 3)), np.empty(0), np.empty(0, dtype=np.bool_)
    one = np.zeros((1, K.OUT_WIDTH))
    K.run_element(0, *args, one, False, e1, e3, e3, e3, e3, e3, e3, e3, eb, e3, e3, e3)
    n = int(one[0, K.OUT_SAMPLES])
    if n == 0 or n > 200_000:
        return  # nothing sampled (the plan was rejected) or too long for a test's workspace
    arrays, rows = _pair_workspace(n, args)
    two = np.full((1, K.OUT_WIDTH), 0.0)

    def run(wait_s: float) -> None:
        time.sleep(wait_s)
        K.run_element_pair(0, *args, two, *arrays, *rows)

    waits = {"alone": None, "together": (0.0, 0.0), "second_late": (0.0, 0.003), "second_first": (0.003, 0.0)}[order]
    if waits is None:
        run(0.0)
    else:
        threads = [threading.Thread(target=run, args=(w,)) for w in waits]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    np.testing.assert_array_equal(two, one)
    sync, sampled, _, done = rows
    assert int(sync[K.SY_ARRIVED]) == (1 if waits is None else 2) and int(sync[K.SY_NEED]) == 0
    assert (sampled == K.BLOCK_SAMPLED).all() and done.all() and int(sync[K.SY_SERVOED]) == done.size
    assert not np.isnan(arrays[11]).any()  # every contour error is set


def test_the_shared_kernel_asks_for_a_larger_workspace_and_reports_the_first_unreachable_sample():
    import threading

    from mk3s_gym.core import kernel as K
    from mk3s_gym.core.functional import kernel_arguments

    task = chapter_task_v0()
    state = prepare(task)
    args = list(kernel_arguments([state], np.zeros(1, dtype=np.int64), [Settings(task.corner_velocity, task.poles)]))
    e3, e1, eb = np.empty((0, 3)), np.empty(0), np.empty(0, dtype=np.bool_)
    one = np.zeros((1, K.OUT_WIDTH))
    K.run_element(0, *args, one, False, e1, e3, e3, e3, e3, e3, e3, e3, eb, e3, e3, e3)
    n = int(one[0, K.OUT_SAMPLES])
    arrays, rows = _pair_workspace(n - 1, args)
    small = np.zeros((1, K.OUT_WIDTH))
    K.run_element_pair(0, *args, small, *arrays, *rows)
    sync = rows[0]
    assert int(sync[K.SY_NEED]) == n and int(small[0, K.OUT_SAMPLES]) == n
    assert small[0, K.OUT_MAX_E] == 0.0 and int(sync[K.SY_STATE]) == K.PAIR_DONE
    # Shorter links in the sampler's row than the plan's: the Cartesian pieces cannot be reached.
    task_f = np.array(args[1], copy=True)
    task_f[:, K.TF_LINKS: K.TF_LINKS + 3] *= 0.5
    args[1] = task_f
    one[:] = 0.0
    K.run_element(0, *args, one, False, e1, e3, e3, e3, e3, e3, e3, e3, eb, e3, e3, e3)
    assert int(one[0, K.OUT_STATUS]) == K.STATUS_UNREACHABLE
    for helper in (False, True):
        arrays, rows = _pair_workspace(int(one[0, K.OUT_SAMPLES]), args)
        two = np.zeros((1, K.OUT_WIDTH))
        second = threading.Thread(target=K.run_element_pair, args=(0, *args, two, *arrays, *rows))
        if helper:
            second.start()
        K.run_element_pair(0, *args, two, *arrays, *rows)
        if helper:
            second.join()
        np.testing.assert_array_equal(two, one)
        assert int(rows[0][K.SY_ABORT]) == 1 and K.BLOCK_UNREACHABLE in rows[1]


@FAST
@given(kind=st.sampled_from(["chapter", "v0", "wide"]), k=st.integers(0, 10**6))
def test_run_arrays_equal_the_reference_runs_arrays(kind, k):
    from mk3s_gym.core.functional import run_arrays

    task = _task(kind, k)
    s = Settings(task.corner_velocity, task.poles)
    try:
        ref = run_proposed(task, s.corner_velocity, poles=s.poles)
    except ValueError:
        return  # the placeholder speeds need not plan on a wide task; the transition tests cover that
    got = run_arrays(prepare(task), s)
    assert got.t.shape == ref.t.shape
    for name in ("q_ref", "u", "p_ref", "p", "v"):
        np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=1e-12, atol=1e-15, err_msg=name)
    np.testing.assert_array_equal(got.response.saturated, ref.response.saturated)


@FAST
@given(k=st.integers(0, 10**6), seed=st.integers(0, 2**31 - 1), extra=st.integers(0, 6),
       v1=st.booleans())  # fmt: skip
def test_decoding_in_one_pass_gives_lerp_logs_settings(k, seed, extra, v1):
    """Both parts of an action in one array pass: the settings of the two lerp_log maps, bit for bit."""
    from mk3s_gym.compensator import Poles
    from mk3s_gym.core.codec import V1_ACTION_SCALING, ActionScaling, clip_action, decode_clipped, lerp_log

    task = _task("wide", k)
    scaling = V1_ACTION_SCALING if v1 else ActionScaling()
    n = len(task.corner_velocity)
    rng = np.random.default_rng(seed)
    a = rng.uniform(-1.2, 1.2, n + extra + 3).astype(np.float32)  # some entries clipped to the box
    c, _ = clip_action(a)
    vt = task.planning_rated_velocity * lerp_log(c[:n], *scaling.vt_fraction)
    m = lerp_log(c[n + extra:], *scaling.pole_magnitude)
    want = Settings(tuple(float(v) for v in vt), Poles(-float(m[0]), -float(m[1]), -float(m[2])))
    got = decode_clipped(c, task, scaling)
    assert got == want and got == decode_action(c, task, scaling)
    assert all(type(v) is float for v in got.corner_velocity)


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
def test_an_unwrapped_random_env_needs_a_reset_before_it_steps(env_id):
    """Without the order-enforcing wrapper, a RandomPath (or RobustPath) env that has not been
    reset has no task of its own: it refuses to step rather than score the placeholder task.
    A fixed-task env's task is there from the start."""
    env = gym.make(env_id).unwrapped
    action = np.zeros(env.action_space.shape, np.float32)
    if env.random_tasks:
        with pytest.raises(gym.error.ResetNeeded):
            env.step(action)
        env.reset(seed=0)
    assert np.isfinite(env.step(action)[1])
