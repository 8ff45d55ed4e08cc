"""The five names (zero, lqr, mpc, ppo, smappo) through ``train`` and through ``bench`` on
every catalogue card, at a smoke budget: one training episode, mpc with a short horizon.

    python benchmarks/perf/five_names_smoke.py [--envs ID ...] [--algos NAME ...]
        [--out FILE] [--md FILE]

For each (card, algorithm): one ``switched_marl.training.train`` run (the references run
their one evaluation episode there, as ``switched-marl train`` does) and one
``bench`` run (a one-seed suite of every card and algorithm through the runner and a
results store), each with its status, J and seconds. ``tests/test_five_names.py`` runs the
same settings (:data:`OVERRIDES`, :data:`EPISODES`) on a subset in CI; this script is the
whole product, and its committed output (``benchmarks/results/baselines/five_names_smoke``)
lists every run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parents[1] / "results" / "baselines"
ALGOS = ["zero", "lqr", "mpc", "ppo", "smappo"]
#: training episodes of a learner (the references run their one evaluation episode)
EPISODES = 1
#: per algorithm: a two-step MPC window on the plain tree (one window solve per step) and
#: small PPO networks, rollouts and one epoch
_PPO = {
    "actor_hidden": [8, 8],
    "critic_hidden": [8, 8],
    "frames_per_batch": 64,
    "batch_size": 32,
    "epochs": 1,
}
OVERRIDES: dict[str, dict[str, Any]] = {
    "mpc": {"horizon": 2, "tighten": "never", "time_limit": 10.0},
    "ppo": _PPO,
    "smappo": _PPO,
}
#: the bench path's changes: a bench run also scores the card's 8 start states (9 MPC
#: episodes), so its MPC plans one step (the bounded least-squares window, no tree); the
#: train path runs the two-step windows through the branch and bound on every card
BENCH_OVERRIDES: dict[str, dict[str, Any]] = {"mpc": {"horizon": 1}}


def overrides(algo: str, bench: bool = False) -> dict[str, Any]:
    """The smoke settings of ``algo`` that its config has (:data:`OVERRIDES`, with
    :data:`BENCH_OVERRIDES` on the bench path)."""
    from switched_marl.algorithms import registry

    fields = set(registry.get_config_class(algo).__dataclass_fields__)
    wanted = {**OVERRIDES.get(algo, {}), **(BENCH_OVERRIDES.get(algo, {}) if bench else {})}
    return {k: v for k, v in wanted.items() if k in fields}


def train_one(env_id: str, algo: str) -> dict[str, Any]:
    """One ``switched_marl.training.train`` run of ``algo`` on ``env_id`` (a reference
    runs its one evaluation episode there): status, J and wall seconds."""
    from switched_marl.training import train

    start = time.perf_counter()
    train_overrides = {"episodes": EPISODES, "eval_every": 0}
    result = train(env_id, algo, overrides=overrides(algo), train_overrides=train_overrides,
                   logger=None)  # fmt: skip
    s = result.summary
    return {
        "env": env_id,
        "algo": algo,
        "path": "train",
        "status": s["status"],
        "J": s["final"]["J"],
        "seconds": round(time.perf_counter() - start, 3),
    }


def suite_text(envs: list[str], algos: list[str], name: str = "five_names") -> str:
    """A one-seed suite of ``envs`` x ``algos`` with the bench path's smoke settings."""
    lines = [
        f'name = "{name}"',
        'description = "the five names on the catalogue, smoke budget"',
        "envs = [" + ", ".join(f'"{e}"' for e in envs) + "]",
        "algorithms = [" + ", ".join(f'"{a}"' for a in algos) + "]",
        "seeds = 1",
        f"episodes = {EPISODES}",
        "eval_every = 0",
    ]
    for algo in algos:
        inline = ", ".join(f"{k} = {json.dumps(v)}" for k, v in overrides(algo, True).items())
        if inline:
            lines += [f'[algorithm."{algo}"]', f"overrides = {{ {inline} }}"]
    return "\n".join(lines) + "\n"


def bench_all(envs: list[str], algos: list[str], workers: int = 1) -> list[dict[str, Any]]:
    """Every (card, algorithm) through the runner and a results store, one seed."""
    from switched_marl.bench.runner import run_specs
    from switched_marl.bench.store import ResultsStore
    from switched_marl.bench.suite import load_suite

    with tempfile.TemporaryDirectory() as tmp:
        suite_file = Path(tmp) / "five_names.toml"
        suite_file.write_text(suite_text(envs, algos))
        with ResultsStore(Path(tmp) / "bench.sqlite") as store:
            run_specs(load_suite(suite_file).runs(), store, workers=workers, progress=False,
                      fresh_process_per_run=False)  # fmt: skip
            runs = store.runs("five_names", with_curves=False)
    return [
        {
            "env": r.env_id,
            "algo": r.algo,
            "path": "bench",
            "status": r.status,
            "J": r.final_J,
            "seconds": round(r.wall_time_s, 3),
            "message": r.message if r.status != "ok" else "",
        }
        for r in runs
    ]


def markdown(rows: list[dict[str, Any]]) -> str:
    """One line per (card, algorithm): status, J and seconds of the train and bench runs."""
    by = {(r["env"], r["algo"], r["path"]): r for r in rows}
    envs = list(dict.fromkeys(r["env"] for r in rows))
    algos = list(dict.fromkeys(r["algo"] for r in rows))
    lines = [
        "| card | algorithm | train: status | train: J | train: s | bench: status | "
        "bench: J | bench: s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for env in envs:
        for algo in algos:
            cells = []
            for path in ("train", "bench"):
                r = by.get((env, algo, path))
                cells += (
                    ["-", "-", "-"] if r is None else [r["status"], f"{r['J']:.6g}", f"{r['seconds']:.2f}"]
                )  # fmt: skip
            lines.append(f"| {env} | {algo} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Command line (module docstring)."""
    from switched_marl.catalogue import env_ids
    from switched_marl.machine import machine_summary

    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--envs", nargs="+", default=None, help="cards (default: the catalogue)")
    p.add_argument("--algos", nargs="+", default=ALGOS)
    p.add_argument("--out", type=Path, default=RESULTS / "five_names_smoke.json")
    p.add_argument("--md", type=Path, default=RESULTS / "five_names_smoke.md")
    args = p.parse_args(argv)
    envs = args.envs or env_ids()
    start = time.perf_counter()
    rows = []
    for env in envs:
        for algo in args.algos:
            rows.append(train_one(env, algo))
            r = rows[-1]
            print(f"train {env} {algo}: {r['status']} J={r['J']:.6g} {r['seconds']:.2f}s",
                  flush=True)  # fmt: skip
    rows += bench_all(envs, args.algos)
    total = time.perf_counter() - start
    record = {
        "machine": machine_summary(),
        "load_average_end": os.getloadavg()[0],
        "total_seconds": round(total, 1),
        "overrides": {a: overrides(a) for a in args.algos},
        "bench_overrides": {a: overrides(a, True) for a in args.algos},
        "episodes": EPISODES,
        "runs": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    failed = [r for r in rows if r["status"] not in ("ok", "completed")]
    args.md.write_text(
        markdown(rows)
        + f"\n{len(rows)} runs, {len(failed)} not completed; {total:.0f} s in all (wall, one "
        f"process; load average at the end {record['load_average_end']:.1f}).\n"
        "Command: `python benchmarks/perf/five_names_smoke.py`.\n"
    )
    print(f"wrote {args.out} and {args.md}: {len(rows)} runs, {len(failed)} not completed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
