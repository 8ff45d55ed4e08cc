"""The argument parsers of the benchmark commands (``bench``, ``leaderboard``, ``compare``,
``export``, ``plot``, ``report``, ``prune``, ``store``), apart from what runs them
(:mod:`switched_marl.bench.cli`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

__all__ = ["BACKENDS", "DEFAULT_STORE", "add_bench_parsers"]

DEFAULT_STORE = Path("results") / "bench.sqlite"
BACKENDS = ("local", "ray")


def _lockstep_arg(value: str) -> bool | int:
    """``--lockstep``: on / off / a group size >= 1."""
    low = value.strip().lower()
    if low in ("on", "true", "yes"):
        return True
    if low in ("off", "false", "no"):
        return False
    try:
        size = int(low)
    except ValueError:
        size = 0
    if size < 1:
        raise argparse.ArgumentTypeError(f"expected on, off or a group size >= 1, got {value!r}")
    return size


def _timeout_arg(value: str) -> float:
    """``--timeout``: seconds >= 0 (0: no timeout)."""
    try:
        seconds = float(value)
    except ValueError:
        seconds = -1.0
    if not 0 <= seconds < float("inf"):
        raise argparse.ArgumentTypeError(f"expected seconds >= 0 (0: none), got {value!r}")
    return seconds


def _store_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--store",
        type=Path,
        default=DEFAULT_STORE,
        help=f"SQLite results store (default: ./{DEFAULT_STORE})",
    )


def add_bench_parsers(subparsers: Any) -> None:
    """Add ``bench``, ``leaderboard``, ``compare``, ``export``, ``prune``, ``store``,
    ``plot`` and ``report`` to ``subparsers``."""
    b = subparsers.add_parser("bench", help="run a benchmark suite, then print its leaderboard")
    _add_bench_selection(b)
    _add_bench_outputs(b)
    _add_bench_execution(b)
    _add_ray_options(b)
    _add_leaderboard_parser(subparsers)
    _add_compare_parser(subparsers)
    _add_export_and_prune_parsers(subparsers)
    from switched_marl.bench.store_cli import add_store_parser

    add_store_parser(subparsers, _store_arg)
    pl = subparsers.add_parser("plot", help="learning curves, u(t), trajectories, profiles")
    pl.add_argument("--suite", default=None)
    _store_arg(pl)
    pl.add_argument("--out", type=Path, default=None, help="folder (default: plots/<suite>)")
    _add_report_parser(subparsers)


def _add_bench_selection(b: argparse.ArgumentParser) -> None:
    """``bench``: the suite, the store and which of its runs to do."""
    b.add_argument("--suite", required=True, help="suite name (quick, paper, standard) or path")
    _store_arg(b)
    b.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes (default: cores); with Ray, the most runs in flight "
        "(default: cluster CPUs / --ray-cpus-per-run)",
    )
    b.add_argument("--envs", nargs="+", default=None, metavar="ID", help="only these envs")
    b.add_argument("--algos", nargs="+", default=None, metavar="NAME", help="only these algorithms")
    b.add_argument(
        "--seeds", nargs="+", type=int, default=None, metavar="N", help="only these seeds"
    )
    b.add_argument(
        "--timeout",
        type=_timeout_arg,
        default=None,
        metavar="SECONDS",
        help="wall-clock limit per run (default: the suite's 'timeout', else derived from "
        "the run's budget; 0: none); a run past it is recorded failed, reason 'timeout'",
    )
    b.add_argument("--retry-failed", action="store_true", help="redo runs stored as failed")
    b.add_argument("--dry-run", action="store_true", help="list the runs to do and stop")
    b.add_argument(
        "--allow-unfinished-tuning",
        action="store_true",
        help="run a tuned-track suite although a study is unfinished or the algorithms' "
        "tuning budgets differ (its leaderboard then says so); default: refuse",
    )


def _add_bench_outputs(b: argparse.ArgumentParser) -> None:
    """``bench``: the plots, the report and the progress display after and during a run."""
    b.add_argument(
        "--no-plots", action="store_true", help="skip the plots and the report after the run"
    )
    b.add_argument(
        "--plots",
        type=Path,
        default=None,
        help="plot folder (default: next to the store, plots/<suite>)",
    )
    b.add_argument("--no-report", action="store_true", help="skip the HTML report after the run")
    b.add_argument(
        "--report",
        type=Path,
        default=None,
        help="report folder (default: next to the store, report/<suite>)",
    )
    b.add_argument("--no-progress", action="store_true", help="no progress display")


def _add_bench_execution(b: argparse.ArgumentParser) -> None:
    """``bench``: how the runs execute (worker processes, lockstep, plug-ins, backend)."""
    workers = b.add_mutually_exclusive_group()
    workers.add_argument(
        "--reuse-workers",
        dest="reuse_workers",
        action="store_true",
        default=True,
        help="keep each worker process for the next run (the default: a run's imports "
        "are paid once per worker; results are the same, docs/performance.md)",
    )
    workers.add_argument(
        "--fresh-workers",
        dest="reuse_workers",
        action="store_false",
        help="a new worker process for every run (isolation; an interpreter start and "
        "the imports per run)",
    )
    b.add_argument(
        "--lockstep",
        type=_lockstep_arg,
        default=True,
        metavar="on|off|N",
        help="train the pending seeds of each (env, algorithm) together in one process "
        "where the configuration allows (default: on; the same runs per seed to "
        "floating-point tolerance); N: at most N seeds per group (smaller groups store "
        "their results sooner); off: one process per run. Local backend only",
    )
    from switched_marl.algorithms.registry import add_plugin_argument

    add_plugin_argument(b)
    b.add_argument(
        "--executor",
        default=None,
        metavar="MODULE:FUNCTION",
        help="run each spec with this callable instead of the built-in training "
        "(RunSpec -> RunOutcome); its algorithm names are not checked against "
        "the registry. Where the runs execute is --backend",
    )
    b.add_argument(
        "--backend",
        choices=BACKENDS,
        default=None,
        help="where the runs execute: a local process pool (default) or Ray tasks",
    )


def _add_ray_options(b: argparse.ArgumentParser) -> None:
    """``bench``: the options of the Ray backend, in a group of their own."""
    r = b.add_argument_group("Ray backend (--backend ray)")
    r.add_argument(
        "--address",
        default=None,
        metavar="ADDR",
        help="Ray cluster to join (auto, HOST:PORT, ray://HOST:10001); default: start a "
        "private local instance",
    )
    r.add_argument(
        "--ray-num-cpus",
        type=int,
        default=None,
        metavar="N",
        help="CPUs of the local instance (default: cores)",
    )
    r.add_argument(
        "--ray-cpus-per-run",
        type=float,
        default=1.0,
        metavar="X",
        help="CPUs each run reserves (default 1)",
    )
    r.add_argument(
        "--ray-gpus-per-run",
        type=float,
        default=0.0,
        metavar="X",
        help="GPUs each run reserves (default 0)",
    )
    r.add_argument(
        "--ray-resources",
        default=None,
        metavar="JSON",
        help="custom resources each run reserves, e.g. '{\"big_mem\": 1}'",
    )
    r.add_argument(
        "--ray-max-retries",
        type=int,
        metavar="N",
        default=2,
        help="retries of a run whose worker died (default 2); exceptions are not retried",
    )


def _add_leaderboard_parser(subparsers: Any) -> None:
    from switched_marl.bench.render import FORMATS

    lb = subparsers.add_parser("leaderboard", help="leaderboard from the results store")
    lb.add_argument("--suite", default=None, help="suite name (default: every run)")
    _store_arg(lb)
    lb.add_argument("--format", choices=FORMATS, default="table")
    lb.add_argument("--output", type=Path, default=None, help="write to a file, not stdout")


def _add_compare_parser(subparsers: Any) -> None:
    from switched_marl.bench.compare import COMPARE_FORMATS

    cp = subparsers.add_parser(
        "compare",
        help="several suites' leaderboards side by side (the protocol's tracks)",
        description=(
            "Per env, one table of algorithm x board: the gap of the mean and of the IQM "
            "with their CIs and the probability of improvement over DDPG within each board "
            "(each board's own leaderboard; nothing pooled), headed by each board's "
            "protocol lines (track, seeds, budget, CPU)."
        ),
    )
    cp.add_argument(
        "boards",
        nargs="+",
        metavar="SUITE=STORE",
        help="a suite (name or path) and its results store, e.g. "
        "paper=benchmarks/results/paper/bench.sqlite",
    )
    cp.add_argument("--format", choices=COMPARE_FORMATS, default="table")
    cp.add_argument("--output", type=Path, default=None, help="write to a file, not stdout")


def _add_export_and_prune_parsers(subparsers: Any) -> None:
    ex = subparsers.add_parser("export", help="export the results store (csv, marl-eval json)")
    ex.add_argument("--suite", default=None)
    _store_arg(ex)
    ex.add_argument("--format", choices=("csv", "json"), default="csv")
    ex.add_argument("--output", type=Path, default=None)

    pr = subparsers.add_parser(
        "prune",
        help="delete a suite's runs of an older configuration that a current run replaces",
        description=(
            "Delete the stored runs of SUITE whose configuration is not the suite's current "
            "one (a preset or card changed since) where the same env, algorithm and seed "
            "has an ok run with the current configuration. Runs without such a "
            "replacement are kept. Dry run unless --write."
        ),
    )
    pr.add_argument("--suite", required=True, help="suite name (quick, paper, standard) or path")
    _store_arg(pr)
    pr.add_argument("--write", action="store_true", help="delete (default: only list)")


def _add_report_parser(subparsers: Any) -> None:
    rp = subparsers.add_parser(
        "report",
        help="the suite's results as a static HTML site (opens offline from file://)",
        description=(
            "Write a self-contained site (index.html, plotly.min.js beside it, the plots as "
            "images, CSV/markdown/LaTeX/JSON downloads): the protocol block, per-card "
            "sortable leaderboards with CIs, learning curves, u(t), trajectories and "
            "switching times beside the optimum, the aggregate and performance profiles."
        ),
    )
    rp.add_argument("--suite", default=None, help="suite name or path (default: every run)")
    _store_arg(rp)
    rp.add_argument(
        "--out", type=Path, default=None, help="folder (default: next to the store, report/<suite>)"
    )
