"""Cost per env step of one training run alone versus R runs stacked in one process.

For each algorithm: ``--rows`` single runs (``switched_marl.training.train``, one after
another) and one stacked group of the same seeds (``train_lockstep``), same preset, same
overrides, one process. Prints one JSON line per (env, algorithm) with the wall seconds
per env step per row of each, and their ratio. It imports whichever ``switched_marl`` is
first on ``PYTHONPATH``, so the same command measures two source trees side by side::

    PYTHONPATH=. python benchmarks/perf/rows_speed.py --algos ddpg td3 --envs MR-v0 \
        --episodes 4 --rows 10 --set frames_per_batch=1

``--set`` overrides apply to every algorithm (e.g. the update regime); ``--single 0``
skips the single runs (only the stacked group is timed).
"""

from __future__ import annotations

import argparse
import json
import time

import tomllib

from switched_marl.training import train, train_lockstep


def parse_set(items: list[str]) -> dict[str, object]:
    """``key=value`` pairs, values read as TOML (``1e-4``, ``true``, ``[64, 64]``)."""
    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected key=value")
        out[key] = tomllib.loads(f"v = {value}")["v"]
    return out


def measure(env: str, algo: str, args: argparse.Namespace) -> dict[str, object]:
    """Seconds per env step per row: single runs and one stacked group."""
    overrides = parse_set(args.set)
    train_over = {"episodes": args.episodes, "eval_every": 0}
    seeds = list(range(args.rows))
    steps = None
    single = None
    if args.single:
        t0 = time.perf_counter()
        for seed in seeds[: args.single]:
            result = train(
                env, algo, seed=seed, overrides=overrides, train_overrides=train_over, logger=None
            )
            steps = result.summary["env_steps"]
        single = (time.perf_counter() - t0) / args.single
    t0 = time.perf_counter()
    results = train_lockstep(
        env, algo, seeds=seeds, overrides=overrides, train_overrides=train_over
    )
    stacked = (time.perf_counter() - t0) / len(seeds)
    steps = results[0].summary["env_steps"]
    out: dict[str, object] = {
        "env": env,
        "algo": algo,
        "rows": len(seeds),
        "env_steps_per_row": steps,
        "stacked_ms_per_step_per_row": round(1e3 * stacked / steps, 4),
        "J_stacked_row0": round(float(results[0].summary["final"]["J"]), 6),
    }
    if single is not None:
        out["single_ms_per_step"] = round(1e3 * single / steps, 4)
        out["speedup_per_row"] = round(single / stacked, 2)
    return out


def main() -> None:
    """Parse the arguments and print one JSON line per (env, algorithm)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--algos", nargs="+", default=["ddpg", "smaddpg", "iddpg"])
    ap.add_argument("--envs", nargs="+", default=["FO-v0", "MR-v0"])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--rows", type=int, default=10)
    ap.add_argument("--single", type=int, default=2, help="single runs timed (0: none)")
    ap.add_argument("--set", nargs="*", default=[], help="config overrides key=value")
    args = ap.parse_args()
    for env in args.envs:
        for algo in args.algos:
            print(json.dumps(measure(env, algo, args)), flush=True)


if __name__ == "__main__":
    main()
