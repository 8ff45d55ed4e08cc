"""What the leaderboard's statistics cost: rliable's metrics against the suite's equal ones.

The bootstrap CIs call the statistic once per resample (2000 by default), and rliable's
``aggregate_iqm`` / ``probability_of_improvement`` spend most of each call in scipy's
input handling (``trim_mean``, one ``mannwhitneyu`` per task). The leaderboard computes the
same numbers with :func:`switched_marl.bench.stats.aggregate_iqm` and
:func:`~switched_marl.bench.stats.probability_of_improvement`. This builds one
stored leaderboard both ways, alternating, and reports the median seconds of each, their
ratio, and whether the rendered markdown is identical::

    python benchmarks/perf/leaderboard_stats.py --suite paper \
        --store benchmarks/results/paper/bench.sqlite --repeats 3 \
        --out benchmarks/results/perf/leaderboard_stats
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from rliable import metrics

from switched_marl.bench import leaderboard, stats
from switched_marl.bench.render import render
from switched_marl.bench.store import ResultsStore
from switched_marl.machine import machine_line, machine_summary


def build_md(store_path: Path, suite: str, rliable_metrics: bool) -> tuple[float, str]:
    """Seconds to build the leaderboard (rliable's metrics or the suite's), and its markdown."""
    saved = stats.aggregate_iqm, stats.probability_of_improvement
    if rliable_metrics:
        stats.aggregate_iqm = metrics.aggregate_iqm
        stats.probability_of_improvement = metrics.probability_of_improvement
    try:
        with ResultsStore(store_path) as store:
            t = time.perf_counter()
            board = leaderboard.build_leaderboard(store, suite)
            seconds = time.perf_counter() - t
    finally:
        stats.aggregate_iqm, stats.probability_of_improvement = saved
    return seconds, render(board, "md")


def main() -> None:
    """Measure and write ``OUT.json`` and ``OUT.md``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suite", default="paper")
    parser.add_argument("--store", type=Path, default=Path("benchmarks/results/paper/bench.sqlite"))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    times: dict[str, list[float]] = {"rliable": [], "suite": []}
    texts: dict[str, str] = {}
    for _ in range(args.repeats):
        for name in ("rliable", "suite"):
            seconds, texts[name] = build_md(args.store, args.suite, name == "rliable")
            times[name].append(seconds)
    med = {k: statistics.median(v) for k, v in times.items()}
    result = {
        "suite": args.suite,
        "store": str(args.store),
        "repeats": args.repeats,
        "seconds": times,
        "median_s": med,
        "speedup": med["rliable"] / med["suite"],
        "identical_markdown": texts["rliable"] == texts["suite"],
        "machine": machine_summary(),
    }
    lines = [
        "# Leaderboard statistics: rliable's metrics vs the suite's equal ones",
        "",
        f"`python benchmarks/perf/leaderboard_stats.py --suite {args.suite} --store "
        f"{args.store} --repeats {args.repeats}`, {machine_line(machine_summary())}",
        "",
        "| metrics | median s | runs (s) |",
        "|---|---|---|",
        *(f"| {k} | {med[k]:.2f} | {', '.join(f'{t:.2f}' for t in v)} |" for k, v in times.items()),
        "",
        f"Speed-up {result['speedup']:.1f}x; rendered markdown identical: "
        f"{result['identical_markdown']}.",
    ]
    print("\n".join(lines))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
        args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
