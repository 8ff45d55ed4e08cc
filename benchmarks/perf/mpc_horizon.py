"""J and compute of the model-based references: ``mpc`` against its horizon H, with
``zero`` and ``lqr`` beside it.

    python benchmarks/perf/mpc_horizon.py run [--envs ID ...] [--horizons H ...]
        [--algos zero lqr mpc] [--time-limit S] [--terminal-cost card|none] [--out FILE]
    python benchmarks/perf/mpc_horizon.py report [--out FILE ...] [--envs ID ...] [--md FILE]
        [--png FILE]

``run`` evaluates every (env, algorithm, H) cell not yet in ``--out`` (a JSON file, written
after each cell, so a killed sweep resumes) by :func:`run_model_based`, the path of
``switched-marl train --algo mpc --set horizon=H``; H ``0`` means the card's whole horizon
N. Each cell records J, the gap to the card's J*, the wall and CPU seconds per episode and
per step, the window solves and the solves stopped by the time limit, and the machine.
``report`` writes the markdown table and the plot of J and CPU seconds per step against H.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "results" / "baselines"
OUT = RESULTS / "mpc_horizon.json"
ENVS = ["FO-v0", "MR-v0", "SEA-v0", "COULOMB-v0", "GRID-2-v0"]
HORIZONS = [5, 10, 25, 50, 0]


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _load(out: Path) -> list[dict]:
    return json.loads(out.read_text()) if out.exists() else []


def _cell(
    env: str, algo: str, horizon: int, time_limit: float, terminal: str, tighten: str = "auto"
) -> dict:
    from switched_marl.algorithms.baselines import run_model_based
    from switched_marl.catalogue import load_system

    N = load_system(env).horizon
    overrides = (
        {
            "horizon": horizon or N,
            "time_limit": time_limit,
            "terminal_cost": terminal,
            "tighten": tighten,
        }
        if algo == "mpc"
        else {}
    )
    s = run_model_based(env, algo, overrides=overrides).summary
    c, final, stats = s["compute"], s["final"], s["agents"]["all"]
    return {
        "env": env,
        "algo": algo,
        "H": (horizon or N) if algo == "mpc" else None,
        "full": algo == "mpc" and (horizon == 0 or horizon >= N),
        "terminal_cost": terminal if algo == "mpc" else None,
        "tighten": tighten if algo == "mpc" else None,
        "N": N,
        "status": s["status"],
        "J": final["J"],
        "J_star": final["J_star"],
        "gap": final["gap"],
        "score": final["normalized_score"],
        "wall_s_per_episode": c["seconds_per_episode"],
        "wall_s_per_step": c["seconds_per_step"],
        "cpu_s_per_episode": c["cpu_seconds_per_episode"],
        "cpu_s_per_step": c["cpu_seconds_per_step"],
        "max_step_s": c["max_step_seconds"],
        "solves": stats.get("solves", 0),
        "uncertified_solves": stats.get("uncertified_solves", 0),
        "plain_tree_solves": stats.get("plain_tree_solves", 0),
        "plain_tree_failures": stats.get("plain_tree_failures", 0),
        "solver": c.get("solver"),
        "cpu": _cpu_model(),
        "load_average": os.getloadavg()[0],
    }


def run(args: argparse.Namespace) -> None:
    """Evaluate the missing cells, writing ``args.out`` after each."""
    rows = _load(args.out)
    done = {(r["env"], r["algo"], r["H_asked"], _terminal(r), _tighten(r), _limit_key(r))
            for r in rows}  # fmt: skip
    cells = [(e, a, 0) for e in args.envs for a in args.algos if a != "mpc"]
    if "mpc" in args.algos:
        cells += [(e, "mpc", h) for h in args.horizons for e in args.envs]
    for env, algo, horizon in cells:
        terminal = args.terminal_cost if algo == "mpc" else None
        tighten = args.tighten if algo == "mpc" else None
        limit = (f"{args.time_limit:g}", "CPU") if algo == "mpc" else ("-", "-")
        if (env, algo, horizon, terminal, tighten, limit) in done:
            continue
        row = _cell(env, algo, horizon, args.time_limit, args.terminal_cost, args.tighten)
        row["H_asked"] = horizon
        rows.append(row)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rows, indent=1) + "\n")
        gap = "-" if row["gap"] is None else f"{100 * row['gap']:.3f}%"
        print(f"{env} {algo} H={row['H']}: J={row['J']:.6g} gap={gap} "
              f"cpu/step={row['cpu_s_per_step']:.3g}s", flush=True)  # fmt: skip


def _terminal(row: dict) -> str | None:
    """A row's MPC window-end cost (rows written before the field existed used ``card``)."""
    return row.get("terminal_cost", "card") if row["algo"] == "mpc" else None


def _tighten(row: dict) -> str | None:
    """An MPC row's ``MPCConfig.tighten`` (rows written before the field existed ran
    every window on the tightened relaxation: ``"always"``)."""
    return row.get("tighten", "always") if row["algo"] == "mpc" else None


def _time_limit(row: dict) -> str:
    """The MPC cell's time limit per window solve, read from its solver line."""
    match = re.search(r"time limit ([0-9.]+) (CPU )?s", row.get("solver") or "")
    return match.group(1) if match and row["algo"] == "mpc" else "-"


def _clock(row: dict) -> str:
    """The clock of an MPC cell's window limit: ``CPU`` (the process's CPU seconds, every
    cell run since the solvers' budgets moved to CPU time; their solver line says "CPU s")
    or ``wall`` (the cells run before)."""
    if row["algo"] != "mpc":
        return "-"
    return "CPU" if "CPU s per window" in (row.get("solver") or "") else "wall"


def _limit_key(row: dict) -> tuple[str, str]:
    """An MPC cell's window limit and its clock (part of what makes a cell)."""
    return _time_limit(row), _clock(row)


#: the table's name of an MPC row's window tree (MPCConfig.tighten)
_TREE = {"always": "tightened", "never": "plain", "auto": "plain, else tightened", None: "-"}


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def rescore(rows: list[dict]) -> dict[str, dict]:
    """Set each row's ``gap`` and ``score`` from its card's current ``[reference]`` (the J*
    at run time stays in ``J_star``); returns ``{env: reference}``."""
    from switched_marl.catalogue import load_system
    from switched_marl.optimal.scores import normalized_score, optimality_gap

    refs = {env: load_system(env).reference for env in dict.fromkeys(r["env"] for r in rows)}
    for r in rows:
        ref = refs[r["env"]]
        J_star, J_zero = ref.get("J_star"), ref.get("J_zero")
        r["J_star_now"] = J_star
        r["gap"] = None if J_star is None else optimality_gap(r["J"], J_star)
        r["score"] = (
            None if J_star is None or J_zero is None else normalized_score(r["J"], J_zero, J_star)
        )
    return refs


def _reference_note(env: str, ref: dict) -> str:
    """``J* (certified)`` or ``J* (upper bound)`` of a card's current reference."""
    if ref.get("J_star") is None:
        return "-"
    kind = "certified" if ref.get("status") == "optimal" else "upper bound"
    return f"{ref['J_star']:.7g}, {kind}"


def report(args: argparse.Namespace) -> None:
    """The markdown table and the plot of the cells in ``args.out`` (and, with ``--doc``,
    the summary block of that doc); gaps and scores are computed against each card's
    ``[reference]`` now, not the J* of the run's day."""
    cells = {
        (r["env"], r["algo"], r["H"], _terminal(r), _tighten(r), _limit_key(r)): r
        for out in args.out
        for r in _load(out)
    }
    rows = [r for r in cells.values() if not args.envs or r["env"] in args.envs]
    envs = list(dict.fromkeys(r["env"] for r in rows))
    from switched_marl.catalogue import load_system

    refs = rescore(rows)
    has_terminal = {env: load_system(env).terminal_P is not None for env in envs}
    args.md.parent.mkdir(parents=True, exist_ok=True)
    args.md.write_text(_table(rows, envs, refs, has_terminal))
    if args.doc is not None:
        _write_doc_block(args.doc, _summary(rows, envs, refs, has_terminal))
    _plot(rows, envs, has_terminal, args.png)
    print(f"wrote {args.md} and {args.png}" + (f" and {args.doc}" if args.doc else ""))


def _table(rows: list[dict], envs: list[str], refs: dict, has_terminal: dict) -> str:
    """Every cell, one line each (the catalogue table)."""
    lines = [
        "| env (J* now) | controller | H | window-end cost (cards with one) | J | gap to J* | "
        "CPU s/step | CPU s/episode | wall s/episode | solves (uncertified) | "
        "time limit per window | window tree |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for env in envs:
        cell = [r for r in rows if r["env"] == env]
        cell.sort(
            key=lambda r: (r["algo"] == "mpc", r["H"] or 0, _terminal(r) or "", _tighten(r) or "")
        )
        for i, r in enumerate(cell):
            H = "-" if r["H"] is None else f"{r['H']}{' (full)' if r['full'] else ''}"
            gap = "-" if r["gap"] is None else f"{100 * r['gap']:.3f} %"
            solves = f"{r['solves']} ({r['uncertified_solves']})" if r["algo"] == "mpc" else "-"
            end = "tf" if r["full"] else (_terminal(r) or "-")
            name = f"{env} ({_reference_note(env, refs[env])})" if i == 0 else env
            lines.append(
                f"| {name} | {r['algo']} | {H} | {end if has_terminal[env] else '-'} | "
                f"{r['J']:.6g} | {gap} | "
                f"{_fmt(r['cpu_s_per_step'], '.3g')} | {_fmt(r['cpu_s_per_episode'], '.3g')} | "
                f"{_fmt(r['wall_s_per_episode'], '.3g')} | {solves} | {_limit_text(r)} | "
                f"{_TREE[_tighten(r)]} |"
            )
    machines = sorted({r["cpu"] for r in rows})
    lines += ["", "Gaps are to each card's `[reference]` J* when this table was generated "
              "(`mpc_horizon.py report`), not the J* of the run's day. A window's time "
              "limit is on the clock its cell names: `wall` (the cells run before the "
              "solvers' budgets moved to CPU time; on a loaded machine such a limit leaves "
              "a window less work) or `CPU` (the process's CPU seconds). A window stopped "
              "by it applies its best plan and counts as uncertified.",
              "", f"CPU: {', '.join(machines)}; load average at each cell's end: "
              f"{min(r['load_average'] for r in rows):.1f} to "
              f"{max(r['load_average'] for r in rows):.1f}."]  # fmt: skip
    return "\n".join(lines) + "\n"


def _limit_text(row: dict) -> str:
    """``60 s wall`` or ``1 s CPU``: an MPC cell's window limit with its clock."""
    return "-" if row["algo"] != "mpc" else f"{_time_limit(row)} s {_clock(row)}"


#: the MPC horizons of the summary's columns
SUMMARY_HORIZONS = (10, 25, 50)
#: the markers of the generated block in a doc (``report --doc``)
DOC_BEGIN = "<!-- mpc_horizon.py report: begin -->"
DOC_END = "<!-- mpc_horizon.py report: end -->"


def _summary_cell(r: dict | None) -> str:
    """``J, gap, CPU s/episode`` of one cell, with its stopped windows and limit."""
    if r is None:
        return "not run"
    gap = "" if r["gap"] is None else f", {100 * r['gap']:.2f} %"
    text = f"{r['J']:.5g}{gap}, {_fmt(r['cpu_s_per_episode'], '.3g')} s"
    if r["algo"] == "mpc":
        text += f" ({r['uncertified_solves']} of {r['solves']} at the {_limit_text(r)} limit)"
    return text


def _pick(mine: list[dict], algo: str, H: int | None, has_terminal: bool) -> dict | None:
    """A card's cell of ``algo`` (at horizon H, window-end cost ``none`` on a card with a
    terminal cost); the cheapest when several ran."""
    found = [
        r
        for r in mine
        if r["algo"] == algo
        and (H is None or (r["H"] == H and not r["full"]))
        and (algo != "mpc" or _terminal(r) == "none" or not has_terminal)
    ]
    return min(found, key=lambda r: r["cpu_s_per_episode"], default=None)


def _summary(rows: list[dict], envs: list[str], refs: dict, has_terminal: dict) -> str:
    """Per card: zero, lqr and the default MPC (window-end cost ``none``) at
    :data:`SUMMARY_HORIZONS`: J, gap to the current J*, CPU seconds per episode."""
    heads = ["zero", "lqr", *(f"mpc H = {h}" for h in SUMMARY_HORIZONS)]
    lines = [
        "| card (J* now) | " + " | ".join(heads) + " |",
        "|---|" + "---|" * len(heads),
    ]
    for env in envs:
        mine, end = [r for r in rows if r["env"] == env], has_terminal[env]
        cells = [
            _pick(mine, "zero", None, end),
            _pick(mine, "lqr", None, end),
            *(_pick(mine, "mpc", h, end) for h in SUMMARY_HORIZONS),
        ]
        lines.append(
            f"| {env} ({_reference_note(env, refs[env])}) | "
            + " | ".join(_summary_cell(c) for c in cells)
            + " |"
        )
    return "\n".join(lines) + "\n"


def _write_doc_block(doc: Path, block: str) -> None:
    """Replace the text between :data:`DOC_BEGIN` and :data:`DOC_END` in ``doc``."""
    text = doc.read_text(encoding="utf-8")
    head, sep, rest = text.partition(DOC_BEGIN)
    _, sep2, tail = rest.partition(DOC_END)
    if not (sep and sep2):
        raise SystemExit(f"{doc}: no {DOC_BEGIN} ... {DOC_END} block to write")
    doc.write_text(f"{head}{DOC_BEGIN}\n{block}{DOC_END}{tail}", encoding="utf-8")


def _plot(rows: list[dict], envs: list[str], has_terminal: dict, png: Path) -> None:
    """J's gap and CPU seconds per step of the default MPC against H, lqr dotted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_gap, ax_cpu) = plt.subplots(1, 2, figsize=(12, 4.5))
    colors = plt.get_cmap("tab20").colors
    for i, env in enumerate(envs):
        # the default controller (window-end cost "none"; on a card without a terminal
        # cost "card" is the same controller, and so is any cost over the whole horizon)
        mpc = [
            r
            for r in rows
            if r["env"] == env
            and r["algo"] == "mpc"
            and (_terminal(r) == "none" or r["full"] or not has_terminal[env])
        ]
        mpc.sort(key=lambda r: r["H"])
        if not mpc or mpc[0]["gap"] is None:
            continue
        hs, color = [r["H"] for r in mpc], colors[(2 * i) % 20 + (2 * i) // 20]
        for ax, ys in ((ax_gap, [max(r["gap"], 1e-9) for r in mpc]),
                       (ax_cpu, [r["cpu_s_per_step"] for r in mpc])):  # fmt: skip
            ax.plot(hs, ys, "-", color=color, label=env)
            # open markers: cells with windows stopped by their time limit
            stopped = [r["uncertified_solves"] > 0 and not r["full"] for r in mpc]
            ax.scatter(hs, ys, s=22, color=color, zorder=3,
                       facecolors=["none" if st else color for st in stopped])  # fmt: skip
        lqr = [r for r in rows if r["env"] == env and r["algo"] == "lqr"]
        if lqr and lqr[0]["gap"] is not None:
            ax_gap.axhline(max(lqr[0]["gap"], 1e-9), color=color, ls=":", lw=1)
    ax_gap.set(xscale="log", yscale="log", xlabel="MPC horizon H (steps)",
               ylabel="gap J / J* - 1 (dotted: lqr; < 1e-9 drawn at 1e-9)",
               title="cost (open: some windows stopped by the time limit)")  # fmt: skip
    ax_cpu.set(xscale="log", yscale="log", xlabel="MPC horizon H (steps)",
               ylabel="CPU seconds per step", title="compute")  # fmt: skip
    ax_gap.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(png, dpi=110)


def main(argv: list[str] | None = None) -> int:
    """Command line (module docstring)."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run")
    r.add_argument("--envs", nargs="+", default=ENVS)
    r.add_argument("--horizons", nargs="+", type=int, default=HORIZONS)
    r.add_argument("--algos", nargs="+", default=["zero", "lqr", "mpc"])
    r.add_argument("--time-limit", type=float, default=60.0)
    r.add_argument("--terminal-cost", default="none", choices=["card", "none"])
    r.add_argument("--tighten", default="auto", choices=["auto", "always", "never"])
    r.add_argument("--out", type=Path, default=OUT)
    r.set_defaults(func=run)
    q = sub.add_parser("report")
    q.add_argument("--out", type=Path, nargs="+", default=[OUT], help="result files, merged")
    q.add_argument("--envs", nargs="+", default=None, help="only these envs (default: all)")
    q.add_argument("--md", type=Path, default=RESULTS / "mpc_horizon.md")
    q.add_argument("--png", type=Path, default=RESULTS / "mpc_horizon.png")
    q.add_argument("--doc", type=Path, default=None, help="a doc whose summary block to write")
    q.set_defaults(func=report)
    args = p.parse_args(argv)
    args.func(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
