"""Time the reference-optimum computation per catalogue system.

    python benchmarks/perf/optimum.py [--time-limit S] [--miqp-time-limit S] [--write]
        [--merge] [--out FILE] [--seed-store STORE ...] [ENV_ID_OR_CARD_PATH ...]

Writes ``benchmarks/results/perf/optimum.md`` (per card: J*, lower bound, gap, status,
seconds, B&B nodes, the method that ran and what certified it, the incumbent's provenance); ``--write`` also stores the
results in the cards' ``[reference]`` tables. ``--merge`` keeps the rows of the systems not
rerun from the existing file (marked as such). ``--miqp-time-limit`` gives SCIP's MIQP that
budget on every card the branch and bound leaves uncertified.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from switched_marl.bench.store import ResultsStore
from switched_marl.catalogue import env_ids
from switched_marl.optimal.dp import grid_dp_1d
from switched_marl.optimal.incumbent import run_seeds
from switched_marl.optimal.miqp import scip_version
from switched_marl.optimal.qp import solver_version
from switched_marl.optimal.store import as_card, compute_reference, write_reference

OUT = Path(__file__).resolve().parents[1] / "results" / "perf" / "optimum.md"


def method_of(system: object, miqp_time_limit: float, ref: dict, branching: str) -> str:
    """The short name of what ran on ``system``: the tree's relaxation, then SCIP if used."""
    tight = {1: "", 2: " + reachable polygons and cuts"}.get(
        system.state_dim, "; if uncertified after 1/4 of the budget, + reachable templates and cuts"
    )
    scip = " then SCIP MIQP" if miqp_time_limit > 0.0 and "SCIP" in ref.get("solver", "") else ""
    tree = "hull" if system.state_dim == 1 else "layered: hull, top nodes re-bounded by transitions"
    return f"B&B ({tree}{tight}; {branching}-step branching){scip}"


def _header(columns: str) -> None:
    """Print a markdown table's header for the ``columns`` separated by ``; ``."""
    names = columns.split("; ")
    print("| " + " | ".join(names) + " |\n" + "|---" * len(names) + "|")


def _stored(cards: list[str]) -> Iterator[tuple[object, dict, float]]:
    """Per card: its system, its stored ``[reference]`` and that reference's gap."""
    for card in cards:
        system = as_card(card)
        a = system.reference
        yield system, a, (a["J_star"] - a["lower_bound"]) / a["J_star"]


def before_after(cards: list[str], commit: str) -> None:
    """One row per card: its ``[reference]`` at git ``commit`` and now (no solving)."""
    import subprocess

    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    _header(
        "card; J before; LB before; gap before; status before; J after; LB after; gap after; "
        "status after; certified by; best incumbent from; nodes; seconds (budget, clock)"
    )
    for system, a, gap in _stored(cards):
        path = Path(system.card_path).resolve()
        rel = path.relative_to(Path(__file__).resolve().parents[2])
        old = subprocess.run(
            ["git", "show", f"{commit}:{rel.as_posix()}"], capture_output=True, text=True
        )
        b = tomllib.loads(old.stdout).get("reference", {}) if old.returncode == 0 else {}
        gap_b = (b["J_star"] - b["lower_bound"]) / b["J_star"] if "J_star" in b else None

        def g(ref: dict, key: str) -> str:
            return f"{ref[key]:.10g}" if key in ref else "-"

        print(
            f"| {system.id} | {g(b, 'J_star')} | {g(b, 'lower_bound')} | "
            f"{'-' if gap_b is None else f'{gap_b:.2e}'} | {b.get('status', '-')} | {a['J_star']:.10g} | {a['lower_bound']:.10g} | "
            f"{gap:.2e} | {a['status']} | {a.get('certified_by', '-')} | "
            f"{a.get('incumbent_source', '-')} | {a.get('nodes', '-')} | "
            f"{a['seconds']:g} ({a.get('time_limit', 0):g}, {a.get('clock', 'wall')}) |"
        )


def tree_of(method: str) -> str:
    """The short name of the tree a stored ``method`` text describes."""
    rule = "earliest" if "earliest fractional step" in method else "most fractional"
    if "layered tree" in method:
        tree = "layered"
    elif "hull tree for half the time" in method:
        tree = "hull, then transition"
    else:
        tree = "hull"
    scip = " + SCIP" if "SCIP" in method else ""
    return f"B&B ({tree} tree, {rule} step){scip}"


def catalogue_table(cards: list[str]) -> None:
    """One row per card from its stored ``[reference]`` (no solving): J*, certified lower
    bound, gap, status, method, budget, clock, nodes and date."""
    _header(
        "card; J* (or upper bound); certified lower bound; gap; status; method; budget s; "
        "clock; nodes; date"
    )
    for system, a, gap in _stored(cards):
        print(
            f"| {system.id} | {a['J_star']:.10g} | {a['lower_bound']:.10g} | {gap:.2e} | "
            f"{a['status']} | {tree_of(a.get('method', ''))} | {a.get('time_limit', 0):g} | "
            f"{a.get('clock', 'wall')} | {a.get('nodes', '-')} | {a.get('date', '-')} |"
        )


def compare(cards: list[str], tf: float, limit: float) -> None:
    """Branch and bound beside SCIP's MIQP on every card cut to horizon ``tf``."""
    from switched_marl.optimal.miqp import solve_miqp
    from switched_marl.optimal.search import solve_discrete

    print(f"horizon tf = {tf}, budget {limit:g} s each; {solver_version()}; {scip_version()}")
    print("| card | B&B status | B&B J | B&B LB | B&B s | MIQP status | MIQP J | MIQP LB "
          "| MIQP s | rel. diff of J |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for card in cards:
        full = as_card(card)
        system = _cut(full, tf)
        bnb = solve_discrete(system, time_limit=limit)
        mi = solve_miqp(system, time_limit=limit)
        diff = abs(mi.J_upper - bnb.J_upper) / bnb.J_upper
        print(
            f"| {full.id} | {bnb.status} | {bnb.J_upper:.10g} | {bnb.J_lower:.10g} | "
            f"{bnb.seconds:.1f} | {mi.status} | {mi.J_upper:.10g} | {mi.J_lower:.10g} | "
            f"{mi.seconds:.1f} | {diff:.1e} |",
            flush=True,
        )


def _cut(system: object, tf: float | None) -> object:
    """``system`` with its horizon cut to ``tf`` (unchanged for None)."""
    import dataclasses

    if tf is None:
        return system
    return dataclasses.replace(system, tf=tf, horizon=round(tf / system.dt))


def trees(
    cards: list[str], tf: float | None, limit: float, settings: list[str], seeded: bool = False
) -> None:
    """Per card (cut to ``tf`` when given) and tree setting ``RELAXATION:BRANCHING[:plain]``
    (``plain``: no tightening): the branch and bound's J, bound, gap and nodes in ``limit``.
    ``seeded``: the card's stored reference seeds the incumbent, as ``optimal --write``."""
    from switched_marl.optimal.search import solve_discrete
    from switched_marl.optimal.store import load_trajectory

    head = "| card | steps | relaxation | branching | tightened | status | J | LB | gap | nodes |"
    print(f"budget {limit:g} s each; {solver_version()}\n{head} seconds |")
    print("|---" * 11 + "|")
    for card in cards:
        system = _cut(as_card(card), tf)
        seeds = []
        if seeded and tf is None:
            seeds = [(load_trajectory(system)["u"], "stored reference")]
        for setting in settings:
            relaxation, branching, *rest = setting.split(":")
            tighten = rest != ["plain"]
            o = solve_discrete(
                system, time_limit=limit, relaxation=relaxation, branching=branching,
                tighten=tighten, seeds=seeds,
            )  # fmt: skip
            print("  " + "; ".join(o.log), flush=True)
            gap = (o.J_upper - o.J_lower) / o.J_upper
            print(
                f"| {system.id} | {system.horizon} | {relaxation} | {branching} | "
                f"{'yes' if tighten else 'no'} | {o.status} | {o.J_upper:.10g} | "
                f"{o.J_lower:.10g} | {gap:.2e} | {o.nodes} | {o.seconds:.1f} |",
                flush=True,
            )


def roots(cards: list[str]) -> None:
    """Per card: the plain hull relaxation's root bound beside the transition relaxation's."""
    import numpy as np

    from switched_marl.optimal.hull import HullRelaxation
    from switched_marl.optimal.transition import transition_root_bound

    print("| card | J (card) | hull root | transition root | transition status | seconds |")
    print("|---|---|---|---|---|---|")
    for card in cards:
        s = as_card(card)
        hull = HullRelaxation(s)
        N, M = s.horizon, hull.n_modes
        lb, ub = np.zeros((N, M)), np.ones((N, M))
        q0 = int(s.region_of(np.asarray(s.x0, float)[None])[0])
        lb[0, q0], ub[0], ub[0, q0] = 1.0, 0.0, 1.0
        h = hull.solve(lb, ub)
        t0 = time.perf_counter()
        tr = transition_root_bound(s)
        sec = time.perf_counter() - t0
        value = f"{tr.lower:.10g}" if tr.ok else f"({tr.J:.10g}, primal, not certified)"
        print(
            f"| {s.id} | {s.reference.get('J_star', float('nan')):.10g} | {h.lower:.10g} | "
            f"{value} | {tr.status} | {sec:.1f} |",
            flush=True,
        )


def _parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("env_ids", nargs="*")
    parser.add_argument("--time-limit", type=float, default=100.0)
    parser.add_argument(
        "--grid-time-limit", type=float, default=60.0, help="budget per GRID-k card (s)"
    )
    parser.add_argument(
        "--miqp-time-limit", type=float, default=0.0, help="SCIP budget per uncertified card (s)"
    )
    parser.add_argument("--out", type=Path, default=OUT, help="the table (markdown)")
    parser.add_argument(
        "--seed-store",
        type=Path,
        action="append",
        default=[],
        help="results store whose runs' evaluation controls seed the incumbent (repeatable)",
    )
    parser.add_argument("--write", action="store_true")
    parser.add_argument(
        "--merge", action="store_true", help="keep the existing rows of systems not rerun"
    )
    parser.add_argument(
        "--compare-tf",
        type=float,
        default=None,
        help="instead: cut every card to this horizon and time the branch and bound beside "
        "SCIP's MIQP (each with --time-limit), printing one row per card",
    )
    parser.add_argument(
        "--before-after",
        metavar="COMMIT",
        default=None,
        help="instead: print the cards' references at git COMMIT beside the current ones",
    )
    parser.add_argument(
        "--roots",
        action="store_true",
        help="instead: print the hull and the transition relaxations' root bounds per card",
    )
    parser.add_argument(
        "--trees",
        nargs="+",
        metavar="RELAXATION:BRANCHING[:plain]",
        default=None,
        help="instead: run the branch and bound alone per card with each tree setting "
        "(e.g. hull:fractional:plain layered:earliest), each with --time-limit, on the "
        "cards cut to --tf if given",
    )
    parser.add_argument(
        "--table", action="store_true",
        help="instead: print every card's stored reference (J*, bound, gap, method, clock)",
    )  # fmt: skip
    parser.add_argument("--tf", type=float, default=None, help="horizon for --trees")
    parser.add_argument(
        "--seeded", action="store_true",
        help="--trees: the stored reference seeds the incumbent (full horizon only)",
    )  # fmt: skip
    parser.add_argument(
        "--branching", choices=("fractional", "earliest"), default="fractional",
        help="the tree's branching rule for the per-card solves",
    )  # fmt: skip
    return parser


def main() -> None:
    """Run the mode the arguments ask for (see the module docstring)."""
    args = _parser().parse_args()
    if args.trees is not None:
        trees(args.env_ids or env_ids(), args.tf, args.time_limit, args.trees, args.seeded)
        return
    if args.table:
        catalogue_table(args.env_ids or env_ids())
        return
    if args.roots:
        roots(args.env_ids or env_ids())
        return
    if args.before_after is not None:
        before_after(args.env_ids or env_ids(), args.before_after)
        return
    if args.compare_tf is not None:
        compare(args.env_ids or env_ids(), args.compare_tf, args.time_limit)
        return
    run_ids = args.env_ids or env_ids()
    rows = _solve_rows(args, run_ids)
    _write_table(args, run_ids, rows)


def _solve_rows(args: argparse.Namespace, run_ids: list[str]) -> list[str]:
    """Compute (and with ``--write`` store) each card's reference: one table row each
    (``run_ids`` entries become the cards' ids)."""
    rows = []
    records = []
    for store_path in args.seed_store:
        with ResultsStore(store_path) as store:
            records += store.runs(with_curves=False)
    for i, env in enumerate(run_ids):
        system = as_card(env)
        env_id = run_ids[i] = system.id
        limit = args.grid_time_limit if env_id.startswith("GRID-") else args.time_limit
        t0 = time.perf_counter()
        seeds = run_seeds(records, env_id)
        ref, arrays = compute_reference(
            system,
            time_limit=limit,
            miqp_time_limit=args.miqp_time_limit,
            seeds=seeds,
            branching=args.branching,
        )
        seconds = time.perf_counter() - t0
        if args.write:
            write_reference(system, ref, arrays)
        dp = ""
        if system.state_dim == 1:
            xs = arrays["x"][:, 0]
            j_dp = grid_dp_1d(system, float(xs.min()) - 1.0, float(xs.max()) + 1.0)
            dp = f"{j_dp:.8g} ({j_dp / ref['J_star'] - 1:+.1e})"
        cont = ref.get("J_star_continuous")
        gap = (ref["J_star"] - ref["lower_bound"]) / ref["J_star"]
        rows.append(
            f"| {env_id} | {ref['J_star']:.10g} | {ref['lower_bound']:.10g} | {gap:.2e} | "
            f"{ref['lower_bound_in_box']:.10g} | {ref['box_exit_bound']:.6g} | "
            f"{'' if cont is None else f'{cont:.6f}'} | {ref['J_zero']:.8g} | "
            f"{ref['status']} | {method_of(system, args.miqp_time_limit, ref, args.branching)} | "
            f"{ref['certified_by']} | {ref['incumbent_source']} | "
            f"{ref['nodes']} | {ref['time_limit']:.0f} | {seconds:.1f} | {dp} |"
        )
        print(rows[-1], flush=True)
    return rows


def _write_table(args: argparse.Namespace, run_ids: list[str], rows: list[str]) -> None:
    """The markdown table of ``rows`` under its header (``--merge``: beside the kept rows)."""
    head = [
        "# Reference optimum: time per system",
        "",
        f"Machine: {platform.machine()} {platform.processor() or 'cpu'}, "
        f"{os.cpu_count()} cores (shared; load average at the end "
        f"{', '.join(f'{v:.1f}' for v in os.getloadavg())}), Python "
        f"{platform.python_version()}, {solver_version()}; {scip_version()}.",
        "",
        f"Command: `python benchmarks/perf/optimum.py {' '.join(sys.argv[1:])}`",
        "",
        "Lower bound: certified for the unrestricted env problem, min(bound in the search "
        "box, box exit bound); the box bound alone holds only inside the search box. "
        "Status `optimal` only where the unrestricted bound closes the gap (rel. 1e-6); "
        "`upper_bound` rows give the best trajectory found.",
        "",
        "| env | J* (discrete) | certified lower bound | gap | lower bound in box "
        "| box exit bound | J* continuous | J_zero | status | method | certified by "
        "| best incumbent from | B&B nodes | budget s | seconds | grid DP cross-check (rel.) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    out = Path(args.out)
    if args.merge and out.exists():
        old = {}
        for line in out.read_text(encoding="utf-8").splitlines():
            cells = line.split("|")
            if len(cells) > 2 and cells[1].strip() in env_ids():
                old[cells[1].strip()] = line
        new = dict(zip(run_ids, rows, strict=True))
        kept = [e for e in env_ids() if e in old and e not in new]
        rows = [new[e] if e in new else old[e] for e in env_ids() if e in new or e in old]
        if kept:
            head[-3:-3] = [
                "",
                "Rows kept from the previous file (earlier code and command, see its git "
                f"history): {', '.join(kept)}.",
            ]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(head + rows) + "\n", encoding="utf-8")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
