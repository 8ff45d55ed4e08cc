"""``switched-marl optimal CARD [--recompute | --write] [--time-limit S]``: show or compute J*.

``CARD`` is a catalogue id (``FO-v0``) or the path of a card (``my/MY-v0.toml``). ``--write``
computes the reference and stores it: the card's ``[reference]`` table is rewritten and the
trajectory goes to ``reference/<ID>.npz`` beside the card (the catalogue's layout, for any
card).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

__all__ = ["add_optimal_parser", "run_optimal"]


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not value > 0.0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return value


def _nonnegative(text: str) -> float:
    if text.strip() in ("0", "0.0"):
        return 0.0
    return _positive(text)


def add_optimal_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register the ``optimal`` sub-command."""
    p = subparsers.add_parser("optimal", help="print the reference optimum of an env and plot it")
    p.add_argument("env_id", metavar="CARD", help="catalogue id (FO-v0) or a card's path (.toml)")
    p.add_argument("--recompute", action="store_true", help="recompute and compare with the card")
    p.add_argument(
        "--write", action="store_true", help="recompute and store the reference in the card"
    )
    p.add_argument(
        "--time-limit", type=_positive, default=60.0, help="branch-and-bound budget in CPU seconds"
    )
    p.add_argument(
        "--miqp-time-limit",
        type=_nonnegative,
        default=0.0,
        help="SCIP MIQP budget in CPU seconds when the branch and bound does not certify (0: off)",
    )
    p.add_argument(
        "--seed-store",
        type=Path,
        action="append",
        default=[],
        metavar="STORE",
        help="results store (bench.sqlite) whose runs of this card seed the incumbent "
        "(each run's evaluation controls, polished by the QP); repeatable",
    )
    p.add_argument(
        "--branching",
        choices=("fractional", "earliest"),
        default="fractional",
        help="the tree's branching step: the most fractional, or the first fractional one "
        "(settles the sequence from the start; see docs/optimum.md for which cards it helps)",
    )
    p.add_argument("--out", type=Path, default=Path("."), help="folder for the plot")
    p.set_defaults(func=run_optimal)
    return p


def _show(ref: dict) -> None:
    """Print what the reference table says is known."""
    if ref["status"] == "optimal":
        print(f"  J* = {ref['J_star']:.10g}  [status: optimal, rel. gap {ref['tolerance']:g}]")
    else:
        print(f"  J = {ref['J_star']:.10g}  [status: {ref['status']}: an UPPER BOUND on J*]")
        print(f"  certified lower bound: {ref['lower_bound']:.10g}")
    if "certified_by" in ref:
        print(f"  certified by: {ref['certified_by']}; solver: {ref['solver']}")
    if ref.get("incumbent_source"):
        print(f"  best trajectory from: {ref['incumbent_source']}")
    if "seconds" in ref:
        unit = "CPU s" if ref.get("clock") == "cpu" else "s"
        budget = f" of a {ref['time_limit']:g} {unit} budget" if "time_limit" in ref else ""
        print(f"  computed in {ref['seconds']:g} {unit}{budget} on {ref.get('date', '?')}")


def _same_card(stored: str, card: str) -> bool:
    """Whether a stored run's env (an id or a card path) is the card ``card``: a card
    loaded by path is stored under its path, not its id."""
    from switched_marl.catalogue import card_path

    try:
        return card_path(stored).resolve() == card_path(card).resolve()
    except KeyError:
        return False


def _write(write_reference: Any, system: Any, new: dict[str, Any], arrays: Any) -> bool:
    """Store the recomputed reference; False after a one-line error (nothing replaced)."""
    try:
        path = write_reference(system, new, arrays)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}")
        return False
    print(f"  wrote the reference to {path} and {path.parent / new['trajectory']}")
    return True


def _stored_trajectory(system: Any, load: Any) -> dict[str, Any] | None:
    """The card's stored optimal trajectory, or None after a one-line error saying which
    file is missing or unreadable (a card copied without its ``reference/`` folder)."""
    try:
        return load(system)
    except (KeyError, OSError, ValueError) as exc:
        rel = str(system.reference.get("trajectory", "reference/"))
        where = Path(system.card_path).parent / rel
        why = exc.args[0] if isinstance(exc, KeyError) and exc.args else type(exc).__name__
        print(
            f"error: {system.id}: its reference trajectory {where} cannot be read ({why}): "
            "copy it with the card, or recompute it with --write"
        )
        return None


def run_optimal(args: argparse.Namespace) -> int:
    """Print J*, status, mode sequence and switching times; write the plot; 0 on success."""
    from switched_marl.optimal.plot import plot_optimum
    from switched_marl.optimal.store import (
        as_card,
        compute_reference,
        load_trajectory,
        write_reference,
    )
    from switched_marl.systems import CardError

    try:
        system = as_card(args.env_id)
    except (KeyError, FileNotFoundError, CardError) as exc:
        print(f"error: {exc.args[0] if exc.args else exc}")
        return 1
    name = system.id
    ref = system.reference
    compute = args.recompute or args.write
    if ref.get("status", "pending") == "pending" and not compute:
        print(f"{name}: no reference optimum stored yet (use --write)")
        return 1
    rc = 0
    if compute:
        seeds = []
        for store_path in args.seed_store:
            if not Path(store_path).is_file():
                print(f"error: results store {store_path}: no such file")
                return 1
            from switched_marl.bench.store import ResultsStore
            from switched_marl.optimal.incumbent import run_seeds

            with ResultsStore(store_path) as store:
                records = store.runs(with_curves=False)
            for env_id in sorted({r.env_id for r in records}):
                if _same_card(env_id, args.env_id):
                    seeds += run_seeds(records, env_id)
        if args.seed_store:
            print(f"{name}: {len(seeds)} stored runs seed the incumbent")
        new, arrays = compute_reference(
            system,
            time_limit=args.time_limit,
            miqp_time_limit=args.miqp_time_limit,
            seeds=seeds,
            branching=args.branching,
        )
        if ref.get("J_star") is not None:
            rel = abs(new["J_star"] - ref["J_star"]) / abs(ref["J_star"])
            same = rel <= 1e-6 and new["status"] == ref["status"]
            print(
                f"recomputed J* = {new['J_star']:.10g} ({new['status']}); stored "
                f"{ref['J_star']:.10g} ({ref['status']}): rel. diff {rel:.2e} "
                f"{'OK' if same else 'DIFFERS'}"
            )
            rc = 0 if same or args.write else 2
        if args.write and not _write(write_reference, system, new, arrays):
            return 1
        ref, u, x = new, arrays["u"], arrays["x"]
    else:
        traj = _stored_trajectory(system, load_trajectory)
        if traj is None:
            return 1
        u, x = traj["u"], traj["x"]
    print(f"{name}:")
    _show(ref)
    if "J_star_continuous" in ref:
        print(
            f"  continuous-time J* = {ref['J_star_continuous']:.10g}, "
            f"switching time {ref.get('switching_time_continuous')}"
        )
    print(f"  J_zero = {ref['J_zero']:.10g}")
    print("  mode sequence: " + ", ".join(f"{r} x{n}" for r, n in ref["mode_sequence"]))
    print(f"  switching times: {ref['switching_times']}")
    path = plot_optimum(system, u, x, Path(args.out) / f"{name}-optimum.png")
    print(f"  plot: {path}")
    return rc


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m switched_marl.optimal.cli``)."""
    parser = argparse.ArgumentParser(prog="switched-marl")
    add_optimal_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
