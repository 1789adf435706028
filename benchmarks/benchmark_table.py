"""The table of docs/benchmark.md from the packaged reference scores and bench_rl.py's JSON files.

    python benchmarks/benchmark_table.py docs/benchmark/*.json

Per env id: the random, analytical and search rows of :func:`mk3s_gym.reference.reference_scores`,
then one row per bench_rl.py file (the shipped policy, PPO, SAC, ...).  Each row gives the mean
reward over the id's test tasks, the normalised score (0 = random, 100 = search; mean +- sample
std over seeds), the share of tasks that keep (5)-(7), and the regret against the search's mean
reward, (r_search - r) / |r_search|.  Prints Markdown; exit 2 if a file is not bench_rl.py output.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

AGENT_NAMES = {"shipped": "shipped policy (raw proposals)", "ppo": "PPO (zoo)", "sac": "SAC (zoo)", "td3": "TD3 (zoo)"}


def pm(stat: dict[str, float], fmt: str) -> str:
    return f"{stat['mean']:{fmt}} ± {stat['std']:{fmt}}" if stat["std"] else f"{stat['mean']:{fmt}}"


def reference_kept(env_id: str) -> dict[str, float]:
    """Share (%) of the test tasks on which each reference method keeps (5)-(7), from the packaged file."""
    import importlib.resources

    from mk3s_gym.reference import REFERENCES_PACKAGE, reference_file

    doc = json.loads((importlib.resources.files(REFERENCES_PACKAGE) / reference_file(env_id)).read_text())
    es = doc["entries"]
    return {
        "random": sum(e["random"]["constraints_kept_pct"] for e in es) / len(es),
        "analytic": 100.0 * sum(bool(e["analytic"]["constraints_kept"]) for e in es) / len(es),
        "search": 100.0 * sum(bool(e["search"]["constraints_kept"]) for e in es) / len(es),
    }


def rows(env_id: str, results: list[dict[str, Any]]) -> list[str]:
    from mk3s_gym.reference import reference_scores

    ref = reference_scores(env_id)
    kept = reference_kept(env_id)
    rnd, search = ref.random_mean, ref.search_mean
    out = []
    for name, r in (("random", rnd), ("analytic", ref.analytic_mean), ("search", search)):
        score = 100.0 * (r - rnd) / (search - rnd)
        regret = 100 * (search - r) / abs(search)
        out.append(f"| | {name} | – | {r:.4g} | {score:.2f} | {kept[name]:.0f} % | {regret:.1f} % |")
    for res in results:
        s = dict(res["summary"])
        # against the packaged scores as they are now (the file may have been regenerated since)
        ns = np.array([100.0 * (r["mean_reward"] - rnd) / (search - rnd) for r in res["runs"]])
        s["normalized_score"] = {"mean": float(ns.mean()), "std": float(ns.std(ddof=1)) if ns.size > 1 else 0.0}
        n = len(res["runs"])
        budget = "–" if res["agent"] == "shipped" else f"{res['n_timesteps'] or 'file'} steps × {n} seeds"
        reg = {"mean": 100 * (search - s["mean_reward"]["mean"]) / abs(search),
               "std": 100 * s["mean_reward"]["std"] / abs(search)}  # fmt: skip
        out.append(
            f"| | {AGENT_NAMES.get(res['agent'], res['agent'])} | {budget} | {pm(s['mean_reward'], '.4g')} | "
            f"{pm(s['normalized_score'], '.2f')} | {pm(s['constraints_kept_pct'], '.0f')} % | {pm(reg, '.1f')} % |"
        )
    out[0] = out[0].replace("| |", f"| `{env_id}` ({ref.tasks} tasks) |", 1)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("files", nargs="*", help="bench_rl.py JSON outputs")
    args = p.parse_args(argv)
    import mk3s_gym

    by_env: dict[str, list[dict[str, Any]]] = {e: [] for e in mk3s_gym.ENV_IDS}
    for f in args.files:
        try:
            res = json.loads(Path(f).read_text())
            by_env[res["env_id"]].append(res)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"{f}: not a bench_rl.py result ({exc})", file=sys.stderr)
            return 2
    order = {k: i for i, k in enumerate(AGENT_NAMES)}
    print("| env | agent | budget | mean reward | normalised score | constraints kept | regret vs search |")
    print("|---|---|---|---:|---:|---:|---:|")
    for env_id, results in by_env.items():
        try:
            lines = rows(env_id, sorted(results, key=lambda r: order.get(r["agent"], 99)))
        except ValueError:  # no packaged reference scores for this id
            continue
        print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
