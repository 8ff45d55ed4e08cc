"""``switched-marl optimal ENV_ID [--recompute] [--out DIR]``: show (or recompute) J*."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_optimal_parser", "run_optimal"]


def add_optimal_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register the ``optimal`` sub-command."""
    p = subparsers.add_parser("optimal", help="print the reference optimum of an env and plot it")
    p.add_argument("env_id", help="catalogue id (FO-v0) or path to a .toml card")
    p.add_argument("--recompute", action="store_true", help="recompute and compare with the card")
    p.add_argument("--time-limit", type=float, default=60.0, help="search budget in seconds")
    p.add_argument("--out", type=Path, default=Path("."), help="folder for the plot")
    p.set_defaults(func=run_optimal)
    return p


def run_optimal(args: argparse.Namespace) -> int:
    """Print J*, status, mode sequence and switching times; write the plot; 0 on success."""
    from switched_marl.catalogue import env_label, load_system
    from switched_marl.optimal.plot import plot_optimum
    from switched_marl.optimal.store import compute_reference, load_trajectory

    system = load_system(args.env_id)
    ref = system.reference
    if ref.get("status", "pending") == "pending" and not args.recompute:
        print(f"{args.env_id}: no reference optimum stored yet (use --recompute)")
        return 1
    rc = 0
    if args.recompute:
        new, arrays = compute_reference(args.env_id, time_limit=args.time_limit)
        if ref.get("J_star") is not None:
            rel = abs(new["J_star"] - ref["J_star"]) / abs(ref["J_star"])
            same = rel <= 1e-6 and new["status"] == ref["status"]
            print(
                f"recomputed J* = {new['J_star']:.10g} ({new['status']}); stored "
                f"{ref['J_star']:.10g} ({ref['status']}): rel. diff {rel:.2e} "
                f"{'OK' if same else 'DIFFERS'}"
            )
            rc = 0 if same else 2
        ref, u, x = new, arrays["u"], arrays["x"]
    else:
        traj = load_trajectory(args.env_id)
        u, x = traj["u"], traj["x"]
    label = "J*" if ref["status"] == "optimal" else "J (best found, UPPER BOUND)"
    print(f"{args.env_id}: {label} = {ref['J_star']:.10g}  [status: {ref['status']}]")
    if "lower_bound" in ref:
        print(f"  certified lower bound: {ref['lower_bound']:.10g}")
    if "J_star_continuous" in ref:
        print(
            f"  continuous-time J* = {ref['J_star_continuous']:.10g}, "
            f"switching time {ref.get('switching_time_continuous')}"
        )
    print(f"  J_zero = {ref['J_zero']:.10g}")
    print("  mode sequence: " + ", ".join(f"{r} x{n}" for r, n in ref["mode_sequence"]))
    print(f"  switching times: {ref['switching_times']}")
    path = plot_optimum(system, u, x, Path(args.out) / f"{env_label(args.env_id)}-optimum.png")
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
