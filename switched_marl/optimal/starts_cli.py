"""``switched-marl starts CARD... [--write] [--time-limit S]``: the evaluation start states
of cards and their optima (:mod:`switched_marl.optimal.eval_starts`).

Without ``--write`` it prints the stored states (or the draw, when none are stored); with
``--write`` it solves the card from each state and stores ``reference/<ID>.starts.json``.
"""

from __future__ import annotations

import argparse

from switched_marl.optimal.cli import _nonnegative, _positive

__all__ = ["add_starts_parser", "run_starts"]


def add_starts_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register the ``starts`` sub-command."""
    p = subparsers.add_parser(
        "starts", help="the evaluation start states of cards, with the optimum from each"
    )
    p.add_argument("env_ids", nargs="+", metavar="CARD", help="catalogue ids or card paths")
    p.add_argument("--write", action="store_true", help="solve from each state and store them")
    p.add_argument(
        "--time-limit", type=_positive, default=60.0, help="branch-and-bound seconds per state"
    )
    p.add_argument(
        "--miqp-time-limit",
        type=_nonnegative,
        default=0.0,
        help="SCIP MIQP seconds per state when the branch and bound does not certify (0: off)",
    )
    p.set_defaults(func=run_starts)
    return p


def _line(entry: dict) -> str:
    x0 = ", ".join(f"{v:.6g}" for v in entry["x0"])
    if "J_star" not in entry:
        return f"  [{entry['index']}] x0 = ({x0})"
    kind = "J*" if entry["status"] == "optimal" else "J <= (upper bound)"
    return (
        f"  [{entry['index']}] x0 = ({x0})  {kind} {entry['J_star']:.8g}  "
        f"lower {entry['lower_bound']:.8g}  J_zero {entry['J_zero']:.6g}  {entry['seconds']:.1f} s"
    )


def run_starts(args: argparse.Namespace) -> int:
    """Print or compute each card's start states; 0 on success, 1 on a bad card or file."""
    from switched_marl.optimal.eval_starts import (
        StartsError,
        compute_starts,
        draw_starts,
        load_starts,
        write_starts,
    )
    from switched_marl.optimal.store import as_card
    from switched_marl.systems import CardError

    rc = 0
    for env in args.env_ids:
        try:
            system = as_card(env)
            if args.write:
                print(f"{system.id}: solving from each start state", flush=True)
                content = compute_starts(
                    system,
                    time_limit=args.time_limit,
                    miqp_time_limit=args.miqp_time_limit,
                    progress=lambda e: print(_line(e), flush=True),
                )
                print(f"{system.id}: wrote {write_starts(system, content)}")
                continue
            stored = load_starts(system)
            if stored is None:
                print(f"{system.id}: no start states stored (use --write); the draw:")
                for i, x0 in enumerate(draw_starts(system)):
                    print(_line({"index": i, "x0": list(x0)}))
            else:
                print(f"{system.id}: {stored['draw']}; solved {stored['date']}")
                for entry in stored["starts"]:
                    print(_line(entry))
        except (KeyError, FileNotFoundError, CardError, StartsError) as exc:
            print(f"error: {exc.args[0] if exc.args else exc}")
            rc = 1
    return rc
