"""The ``switched-marl`` command line.

Subcommands are added by the parts of the suite that own them; this module only wires
them. ``switched-marl envs`` prints the catalogue.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["main"]

# (module, function adding the subparser, function running it): each subcommand's module,
# imported when the parser is built (optional dependencies are imported by the commands).
_PLUGINS: list[tuple[str, str, str]] = [
    ("switched_marl.optimal.cli", "add_optimal_parser", "run_optimal"),
    ("switched_marl.optimal.starts_cli", "add_starts_parser", "run_starts"),
    ("switched_marl.algorithms.cli", "add_train_parser", "run_train"),
    ("switched_marl.bench.cli", "add_bench_parsers", "run_bench_command"),
    ("switched_marl.tune.cli", "add_tune_parser", "run_tune"),
]


def _catalogue_rows(errors: list[str] | None = None) -> list[dict[str, Any]]:
    """One row per catalogue card; a card that fails to load goes to ``errors`` (when
    given, else it raises), so one bad card does not hide the others."""
    from switched_marl.catalogue import env_ids, load_system
    from switched_marl.systems.card import CardError

    rows = []
    for env_id in env_ids():
        try:
            system = load_system(env_id)
        except CardError as exc:
            if errors is None:
                raise
            errors.append(str(exc))
            continue
        ref = system.reference
        rows.append(
            {
                "id": env_id,
                "state_dim": system.state_dim,
                "regions": system.n_regions,
                "tf": system.tf,
                "dt": system.dt,
                "steps": system.horizon,
                "x0": system.x0.tolist(),
                "J_zero": system.zero_control_cost(),
                "J_star": ref.get("J_star"),
                "reference": ref.get("status", "pending"),
            }
        )
    return rows


def _run_envs(args: argparse.Namespace) -> int:
    errors: list[str] = []
    rows = _catalogue_rows(errors)
    for message in errors:
        print(f"error: {message}", file=sys.stderr)
    if args.format == "json":
        print(json.dumps(rows, indent=2))
        return 1 if errors else 0
    from rich.console import Console
    from rich.table import Table

    from switched_marl.escape import rich_text

    table = Table(title="switched-marl environment catalogue")
    for col in ("id", "state dim", "regions", "horizon", "x0", "J(u=0)", "J*", "reference"):
        table.add_column(col, justify="right" if col not in ("id", "x0", "reference") else "left")
    for r in rows:
        j_star = "-" if r["J_star"] is None else f"{r['J_star']:.6g}"
        table.add_row(
            rich_text(r["id"]),  # a card's id is shown as text, never as rich markup
            str(r["state_dim"]),
            str(r["regions"]),
            f"tf={r['tf']:g} ({r['steps']} x {r['dt']:g})",
            "(" + ", ".join(f"{v:g}" for v in r["x0"]) + ")",
            f"{r['J_zero']:.6g}",
            j_star,
            r["reference"],
        )
    Console(width=max(120, Console().width)).print(table)
    return 1 if errors else 0


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, Callable[[Any], int]]]:
    """The argument parser and the runner of each subcommand."""
    from switched_marl import __version__

    parser = argparse.ArgumentParser(
        prog="switched-marl",
        description="Benchmark suite for optimal control of state-dependent switched systems.",
    )
    parser.add_argument("--version", action="version", version=f"switched-marl {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    envs = sub.add_parser("envs", help="list the environment catalogue")
    envs.add_argument("--format", choices=("table", "json"), default="table")
    runners: dict[str, Callable[[Any], int]] = {"envs": _run_envs}
    for module_name, add_name, run_name in _PLUGINS:
        module = importlib.import_module(module_name)
        before = set(sub.choices)
        getattr(module, add_name)(sub)
        for name in set(sub.choices) - before:
            runners[name] = getattr(module, run_name)
    return parser, runners


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``switched-marl`` console script."""
    parser, runners = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    result = runners[args.command](args)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
