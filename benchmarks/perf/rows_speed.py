"""Cost per env step of one training run alone versus R runs stacked in one process.

For each (env, algorithm): ``--single`` runs alone (``switched_marl.training.train``, one
after another) and one stacked group of ``--rows`` seeds (``train_lockstep``), same preset,
same overrides, one process; one JSON line each with the wall milliseconds per env step
per row of both and their ratio. It imports whichever ``switched_marl`` is first on
``PYTHONPATH``.

``--compare TREE`` runs every measurement twice, alternately, in subprocesses: once with
``TREE`` on the path (e.g. an export of an older commit: its own engine for the same
names and presets) and once with this checkout, so both see the same machine load. The
DDPG family's lockstep engine against its row-native core (issue 41; ``2d18187`` is the
last commit with the lockstep engine)::

    git archive 2d18187 | tar -x -C /tmp/old41
    PYTHONPATH=. python benchmarks/perf/rows_speed.py --compare /tmp/old41 \\
        --algos ddpg smaddpg iddpg --envs FO-v0 MR-v0 --episodes 3 --rows 10 --single 2

``--set`` overrides apply to every algorithm (e.g. the update regime). ``--regime board``
measures the board's batched regime instead of the paper's (one update per env step):
``num_envs = 10`` env copies per row, and for an off-policy learner ``frames_per_batch =
100`` and ``updates_per_step = 0.1`` (an on-policy learner keeps its own rollout length).
Every line records the load average before and after it and, beside the wall times, the
process's CPU times (``time.process_time``: on a shared machine a waiting process's idle
share does not count; every run uses one thread).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[2]

#: ``--regime board``: the train and the algorithm overrides (the latter where the
#: algorithm's config has the field)
BOARD = {"num_envs": 10}, {"frames_per_batch": 100, "updates_per_step": 0.1}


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
    """Milliseconds per env step per row: single runs and one stacked group."""
    from switched_marl.algorithms.base import is_row_native
    from switched_marl.algorithms.registry import get_algorithm
    from switched_marl.training import train, train_lockstep

    overrides = parse_set(args.set)
    train_overrides: dict[str, object] = {"episodes": args.episodes, "eval_every": 0}
    if args.regime == "board":
        fields = {f.name for f in dataclasses.fields(get_algorithm(algo).config_class)}
        train_overrides |= BOARD[0]
        overrides = {k: v for k, v in BOARD[1].items() if k in fields} | overrides
    kw = {"preset": "auto", "overrides": overrides, "train_overrides": train_overrides}
    load = [round(os.getloadavg()[0], 2)]
    seeds = list(range(args.rows))
    single = single_cpu = None
    if args.single:
        t0, c0 = time.perf_counter(), time.process_time()
        for seed in seeds[: args.single]:
            train(env, algo, seed=seed, logger=None, **kw)
        single = (time.perf_counter() - t0) / args.single
        single_cpu = (time.process_time() - c0) / args.single
    t0, c0 = time.perf_counter(), time.process_time()
    results = train_lockstep(env, algo, seeds=seeds, **kw)
    stacked = (time.perf_counter() - t0) / len(seeds)
    stacked_cpu = (time.process_time() - c0) / len(seeds)
    steps = results[0].summary["env_steps"]
    out: dict[str, object] = {
        "env": env,
        "algo": algo,
        "engine": "row-native" if is_row_native(get_algorithm(algo)) else "lockstep",
        "regime": args.regime,
        "rows": len(seeds),
        "env_steps_per_row": steps,
        "stacked_ms_per_step_per_row": round(1e3 * stacked / steps, 4),
        "stacked_cpu_ms_per_step_per_row": round(1e3 * stacked_cpu / steps, 4),
    }
    if single is not None and single_cpu is not None:
        out["single_ms_per_step"] = round(1e3 * single / steps, 4)
        out["speedup_per_row"] = round(single / stacked, 2)
        out["single_cpu_ms_per_step"] = round(1e3 * single_cpu / steps, 4)
        out["cpu_speedup_per_row"] = round(single_cpu / stacked_cpu, 2)
    out["load_average"] = [*load, round(os.getloadavg()[0], 2)]
    return out


def compare(args: argparse.Namespace) -> None:
    """Each measurement in ``args.compare``'s tree and in this one, alternately."""
    common = [
        "--episodes", str(args.episodes), "--rows", str(args.rows),
        "--single", str(args.single), "--regime", args.regime, "--set", *args.set,
    ]  # fmt: skip
    for _ in range(args.repeats):
        for env in args.envs:
            for algo in args.algos:
                for tree in (args.compare, str(ROOT)):
                    cmd = [sys.executable, __file__, "--envs", env, "--algos", algo, *common]
                    environ = {**os.environ, "PYTHONPATH": tree}
                    done = subprocess.run(
                        cmd, env=environ, capture_output=True, text=True, check=False
                    )
                    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("{")]
                    if done.returncode != 0 or not lines:
                        raise SystemExit(f"{tree}: {done.stderr[-2000:]}")
                    print(json.dumps({"tree": tree, **json.loads(lines[-1])}), flush=True)


def main() -> None:
    """Parse the arguments and print one JSON line per measurement."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--algos", nargs="+", default=["ddpg", "smaddpg", "iddpg"])
    ap.add_argument("--envs", nargs="+", default=["FO-v0", "MR-v0"])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--rows", type=int, default=10)
    ap.add_argument("--single", type=int, default=2, help="single runs timed (0: none)")
    ap.add_argument("--set", nargs="*", default=[], help="config overrides key=value")
    ap.add_argument("--regime", choices=("paper", "board"), default="paper", help="see above")
    ap.add_argument("--compare", metavar="TREE", help="also measure TREE, alternately")
    ap.add_argument("--repeats", type=int, default=1, help="with --compare: rounds")
    args = ap.parse_args()
    if args.compare:
        compare(args)
        return
    for env in args.envs:
        for algo in args.algos:
            print(json.dumps(measure(env, algo, args)), flush=True)


if __name__ == "__main__":
    main()
