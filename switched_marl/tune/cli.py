"""``switched-marl tune``: run (a piece of) one tuning study and write the tuned preset.

Example (a resumable piece: no new trial after 2 hours; rerun the same command to go on)::

    switched-marl tune --env FO-v0 --algo ddpg --trials 40 --seeds-per-trial 3 \\
        --episodes 300 --storage benchmarks/results/tuning/studies.sqlite --max-hours 2

The protocol and the budget plan: docs/protocol.md.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

__all__ = ["add_tune_parser", "run_tune"]

_INSTALL = 'switched-marl tune needs Optuna: pip install "switched-marl[tune]"'


def add_tune_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``tune`` subcommand to an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "tune",
        help="tune an algorithm on one env (Optuna study, resumable); writes a tuned preset",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--env", required=True, help="environment id, e.g. FO-v0")
    p.add_argument("--algo", required=True, help="ddpg, smaddpg, iddpg, or a plug-in")
    p.add_argument("--trials", type=int, required=True, help="budget: trials per study")
    p.add_argument("--seeds-per-trial", type=int, required=True, help="budget: seeds per trial")
    p.add_argument("--episodes", type=int, required=True, help="budget: episodes per trial")
    p.add_argument("--storage", required=True, help="SQLite file of the Optuna storage")
    p.add_argument("--max-trials", type=int, default=None, help="at most N trials in this call")
    p.add_argument(
        "--max-hours",
        type=float,
        default=None,
        help="start no new trial after H hours (a piece; the running trial finishes)",
    )
    p.add_argument("--space", default=None, help="search-space TOML (default: the algorithm's)")
    p.add_argument("--objective", default="mean", choices=("mean", "iqm"))
    p.add_argument("--evaluations", type=int, default=5, help="evaluation checkpoints per run")
    p.add_argument("--no-prune", action="store_true", help="train every trial on every seed")
    p.add_argument("--sampler-seed", type=int, default=0)
    p.add_argument(
        "--preset-out",
        default="auto",
        help="tuned preset file to write ('auto': algorithms/tuned/<algo>.toml; 'none')",
    )
    p.set_defaults(func=run_tune)
    summary = subparsers.add_parser(
        "tune-summary",
        help="summarise tuning studies (trials, best, CPU time, machines) from their storages",
        description="Read Optuna storages written by `switched-marl tune` and print (or "
        "write) a Markdown summary: per study the budget, trials by state, the best trial, the "
        "CPU time and CPU models, then one row per trial.",
    )
    summary.add_argument("storages", nargs="+", help="SQLite files of `switched-marl tune`")
    summary.add_argument("--format", choices=("md", "json"), default="md")
    summary.add_argument("--out", default=None, help="write to this file instead of stdout")
    return p


def run_tune(args: argparse.Namespace) -> int:
    """Run the ``tune`` subcommand (prints the study's report as JSON) or ``tune-summary``."""
    import importlib.util

    if importlib.util.find_spec("optuna") is None:
        raise SystemExit(_INSTALL)
    if args.command == "tune-summary":
        return _run_summary(args)
    from switched_marl.algorithms.registry import allow_plugins
    from switched_marl.catalogue import data_dir
    from switched_marl.tune.study import Budget, TuneError, run_study

    if ":" in args.algo:  # --algo module:Class on the command line: the user's choice
        try:
            allow_plugins([args.algo])
        except ValueError as exc:
            raise SystemExit(f"switched-marl tune: {exc}") from None
    preset_out = args.preset_out
    if preset_out == "auto":
        preset_out = data_dir("algorithms") / "tuned" / f"{args.algo.lower()}.toml"
    elif preset_out == "none":
        preset_out = None
    try:
        budget = Budget(args.trials, args.seeds_per_trial, args.episodes)
        report = run_study(
            args.env,
            args.algo,
            budget,
            args.storage,
            space=args.space,
            objective=args.objective,
            max_trials=args.max_trials,
            max_hours=args.max_hours,
            sampler_seed=args.sampler_seed,
            evaluations=args.evaluations,
            prune=not args.no_prune,
            preset_out=preset_out,
        )
    except (TuneError, ValueError) as exc:
        raise SystemExit(f"switched-marl tune: {exc}") from None
    out = {**report.__dict__, "budget": report.budget.__dict__, "preset": str(report.preset)}
    print(json.dumps(out, indent=2))
    return 0


def _run_summary(args: argparse.Namespace) -> int:
    from pathlib import Path

    from switched_marl.tune.summary import format_summaries, study_summaries

    try:
        summaries = [s for path in args.storages for s in study_summaries(path)]
    except ValueError as exc:
        raise SystemExit(f"switched-marl tune-summary: {exc}") from None
    text = (
        json.dumps(summaries, indent=2, default=str) + "\n"
        if args.format == "json"
        else format_summaries(summaries)
    )
    if args.out is None:
        print(text, end="")
    else:
        Path(args.out).write_text(text)
    return 0
