"""Training throughput through the public API only, side by side: two source trees
(``--before TREE``: e.g. an export of the base commit), or a per-row lockstep group against
its runs one by one (``--rows K``).

Each measurement is a fresh ``python`` subprocess (so both trees import their own
``switched_marl``) that trains and prints the summaries; the variants alternate within every
repeat, so load drift hits them alike. Reports medians and ratios. Usage::

    python benchmarks/perf/train_compare.py --before /tmp/base --episodes 3 --repeats 3
    python benchmarks/perf/train_compare.py --rows 8 --seeds 3 --episodes 2 --repeats 1
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from typing import Any

#: Runs ``train`` (plain, one seed) or ``train_lockstep`` (S seeds) in either tree's layout.
_SNIPPET = r"""
import json, resource, sys, time
spec = json.loads(sys.argv[1])


def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


try:
    from switched_marl.training import train, train_lockstep
except ImportError:  # the layout before switched_marl.training
    from switched_marl.algorithms.runner import train
    from switched_marl.algorithms.lockstep import train_lockstep
kw = {"train_overrides": {"episodes": spec["episodes"], "eval_every": 0}, "threads": 1}
t0, c0 = time.perf_counter(), cpu()
if spec["seeds"] == 0:
    res = [train(spec["env"], spec["algo"], seed=0, logger=None, **kw)]
else:
    res = train_lockstep(spec["env"], spec["algo"], seeds=list(range(spec["seeds"])), **kw)
wall, cpu_s = time.perf_counter() - t0, cpu() - c0
s = [r.summary for r in res]
print(json.dumps({
    "wall_s": wall,
    "cpu_s": cpu_s,
    "train_wall_s": s[0]["wall_time_s"],
    "env_steps": sum(x["env_steps"] for x in s),
    "updates": sum(x["updates"] for x in s),
    "J": [x["final"]["J"] for x in s],
}))
"""

#: Trains K configs x S seeds: one ``train_rows`` group, or the K x S runs one by one.
_ROWS_SNIPPET = r"""
import json, resource, sys, time
from switched_marl.training import Row, train, train_rows
spec = json.loads(sys.argv[1])


def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


c0 = cpu()
kw = {"train_overrides": {"episodes": spec["episodes"], "eval_every": 0}, "threads": 1}
rows = [Row(seed, cfg) for cfg in spec["configs"] for seed in range(spec["seeds"])]
t0 = time.perf_counter()
if spec["group"]:
    res = train_rows(spec["env"], spec["algo"], rows, **kw)
else:
    res = [train(spec["env"], spec["algo"], seed=r.seed, overrides=dict(r.overrides),
                 logger=None, **kw) for r in rows]
print(json.dumps({"wall_s": time.perf_counter() - t0, "cpu_s": cpu() - c0,
                  "J": [r.summary["final"]["J"] for r in res],
                  "statuses": sorted({r.summary["status"] for r in res})}))
"""


def _measure(snippet: str, spec: dict[str, Any], tree: str | None) -> dict[str, Any]:
    """Run ``snippet`` with ``spec`` in a subprocess (``tree`` first on ``PYTHONPATH``)."""
    env = dict(os.environ)
    if tree:
        env["PYTHONPATH"] = tree + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run(
        [sys.executable, "-c", snippet, json.dumps(spec)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        cwd=tree or None,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def row_configs(k: int) -> list[dict[str, Any]]:
    """``k`` distinct configs over the per-row fields (a small grid of rates, noise, tau)."""
    grid = [
        {"actor_lr": lr, "critic_lr": 2 * lr, "noise": noise, "tau": tau}
        for lr in (1e-4, 3e-4)
        for noise in (0.05, 0.1)
        for tau in (0.05, 0.02)
    ]
    return (grid * (k // len(grid) + 1))[:k]


def compare_trees(args: argparse.Namespace) -> list[str]:
    """Before/after: plain (seed 0) and lockstep (S seeds) per (env, algo), both trees."""
    lines = [
        "| env | algo | variant | tree | env steps/s | env steps per CPU s | wall s | CPU s "
        "| after / before (per CPU s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    trees = {"before": args.before, "after": None}
    for env_id in args.envs:
        for algo in args.algos:
            for seeds in (0, args.lockstep):
                spec = {"env": env_id, "algo": algo, "episodes": args.episodes, "seeds": seeds}
                runs: dict[str, list[dict[str, Any]]] = {t: [] for t in trees}
                for _ in range(args.repeats):
                    for name, tree in trees.items():
                        runs[name].append(_measure(_SNIPPET, spec, tree))
                same_j = runs["before"][0]["J"] == runs["after"][0]["J"]
                med = {
                    name: {
                        "steps": statistics.median(r["env_steps"] / r["train_wall_s"] for r in rs),
                        "per_cpu": statistics.median(r["env_steps"] / r["cpu_s"] for r in rs),
                        "wall": statistics.median(r["wall_s"] for r in rs),
                        "cpu": statistics.median(r["cpu_s"] for r in rs),
                    }
                    for name, rs in runs.items()
                }
                variant = "plain" if seeds == 0 else f"lockstep S={seeds}"
                for name in trees:
                    m = med[name]
                    ratio = (
                        f"{m['per_cpu'] / med['before']['per_cpu']:.2f}x (J bitwise same: {same_j})"
                        if name == "after"
                        else ""
                    )
                    lines.append(
                        f"| {env_id} | {algo} | {variant} | {name} | {m['steps']:.0f} | "
                        f"{m['per_cpu']:.0f} | {m['wall']:.1f} | {m['cpu']:.1f} | {ratio} |"
                    )
                print(lines[-2], lines[-1], sep="\n", flush=True)
    return lines


def compare_rows(args: argparse.Namespace) -> list[str]:
    """One per-row lockstep group of K configs x S seeds against the K x S runs one by one."""
    lines = [
        "| env | algo | K x S | group wall s | one-by-one wall s | speed-up (wall) "
        "| group CPU s | one-by-one CPU s | speed-up (CPU) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    configs = row_configs(args.rows)
    for env_id in args.envs:
        for algo in args.algos:
            spec = {
                "env": env_id,
                "algo": algo,
                "episodes": args.episodes,
                "seeds": args.seeds,
                "configs": configs,
            }
            walls: dict[bool, list[float]] = {True: [], False: []}
            cpus: dict[bool, list[float]] = {True: [], False: []}
            for _ in range(args.repeats):
                for group in (True, False):
                    r = _measure(_ROWS_SNIPPET, {**spec, "group": group}, None)
                    walls[group].append(r["wall_s"])
                    cpus[group].append(r["cpu_s"])
            g, o = statistics.median(walls[True]), statistics.median(walls[False])
            gc, oc = statistics.median(cpus[True]), statistics.median(cpus[False])
            lines.append(
                f"| {env_id} | {algo} | {args.rows} x {args.seeds} | {g:.1f} | {o:.1f} | "
                f"{o / g:.2f}x | {gc:.1f} | {oc:.1f} | {oc / gc:.2f}x |"
            )
            print(lines[-1], flush=True)
    return lines


def main() -> None:
    """Parse the arguments, run the comparison, print the markdown table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--before", help="the other source tree (its root, holding switched_marl/)")
    ap.add_argument("--rows", type=int, help="K: configs of a per-row group (with --seeds)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--lockstep", type=int, default=5, help="seeds of the lockstep variant")
    ap.add_argument("--envs", nargs="+", default=["FO-v0"])
    ap.add_argument("--algos", nargs="+", default=["ddpg", "smaddpg"])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if bool(args.before) == bool(args.rows):
        ap.error("give exactly one of --before TREE or --rows K")
    t0 = time.perf_counter()
    lines = compare_trees(args) if args.before else compare_rows(args)
    print(f"\nCommand: python benchmarks/perf/train_compare.py {' '.join(sys.argv[1:])}")
    print(f"({time.perf_counter() - t0:.0f} s)\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
