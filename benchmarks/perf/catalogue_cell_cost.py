"""What a cell of the catalogue board costs: one lockstep group of S seeds for E episodes.

Usage: ``python benchmarks/perf/catalogue_cell_cost.py --cells FO-v0:ddpg MR-v0:smaddpg
--seeds 10 --episodes 5 --out benchmarks/results/perf/catalogue_cell_cost``. Each cell
trains as the `catalogue` suite would train it (its preset, overrides and train settings,
``train_lockstep`` of seeds 0..S-1, one torch thread) for E episodes instead of the
suite's budget, in this process; it writes the process CPU seconds and the wall time with
the machine record, and the CPU seconds a full cell (10 seeds x the suite's episodes)
would take at that rate (linear in episodes: one update per env step, so every episode
costs the same once the replay buffer holds a batch).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from switched_marl.bench.execute import _train_overrides
from switched_marl.bench.suite import load_suite
from switched_marl.machine import machine_line, machine_summary
from switched_marl.training import train_lockstep


def write_md(out: dict, stem: Path) -> None:
    """The markdown table of the rows measured so far (rewritten after every cell)."""
    lines = [
        f"# Catalogue cell cost: {out['seeds']} seeds x {out['episodes']} episodes per cell",
        "",
        machine_line(out["machine"]),
        "",
        "| env | algo | CPU s | wall s | env steps | CPU ms / seed-step | CPU s per cell "
        "(10 seeds x 1000 episodes) | load at start, end |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in out["rows"]:
        lines.append(
            f"| {r['env']} | {r['algo']} | {r['cpu_s']} | {r['wall_s']} | {r['env_steps']} "
            f"| {r['cpu_ms_per_seed_step']} | {r['cell_cpu_s']} | {', '.join(f'{v:.2f}' for v in r['load_average'])} |"
        )
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", nargs="+", required=True, help="ENV:ALGO of the catalogue suite")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--out", type=Path, required=True, help="output stem (.json and .md)")
    args = ap.parse_args()
    suite = load_suite("catalogue")
    specs = {(s.env_id, s.algo): s for s in suite.runs() if s.seed == 0}
    out = {"machine": machine_summary(), "seeds": args.seeds, "episodes": args.episodes}
    out["rows"] = []
    for cell in args.cells:
        env, algo = cell.split(":")
        spec = specs[(env, algo)]
        train = {**_train_overrides(spec), "episodes": args.episodes, "eval_every": 0}
        cpu0, wall0, load0 = time.process_time(), time.perf_counter(), os.getloadavg()[0]
        results = train_lockstep(
            env,
            algo,
            seeds=list(range(args.seeds)),
            preset=spec.preset,
            overrides=dict(spec.overrides),
            train_overrides=train,
            threads=1,
        )
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        steps = sum(int(r.summary.get("env_steps", 0)) for r in results)
        row = {
            "env": env,
            "algo": algo,
            "cpu_s": round(cpu, 2),
            "wall_s": round(wall, 2),
            "env_steps": steps,
            "cpu_ms_per_seed_step": round(1000 * cpu / steps, 4),
            "cell_cpu_s": round(cpu * (10 / args.seeds) * (spec.episodes / args.episodes)),
            "load_average": [load0, os.getloadavg()[0]],
        }
        out["rows"].append(row)
        print(row, flush=True)
        args.out.with_suffix(".json").write_text(json.dumps(out, indent=1) + "\n")
        write_md(out, args.out)


if __name__ == "__main__":
    main()
