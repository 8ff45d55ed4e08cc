"""Leaderboard renderings: ``table`` (rich, for the terminal), ``md`` (committed),
``csv`` and ``latex``. All of them show the same numbers from one
:class:`~switched_marl.bench.leaderboard.Leaderboard`."""

from __future__ import annotations

import csv
import io
import math
from typing import Any

from switched_marl.bench.leaderboard import BELOW_MARK, MODEL_BASED, Leaderboard, Row
from switched_marl.escape import md_text, rich_text, tex_text

__all__ = [
    "CSV_COLUMNS",
    "FORMATS",
    "START_COL",
    "ci_text",
    "md_table",
    "pct_ci_text",
    "render",
    "start_set_text",
]

FORMATS = ("table", "md", "csv", "latex")
#: issue 43: the IQM over seeds of each run's mean gap over the card's evaluation start states
START_COL = "start-set pooled gap IQM [95% CI]"
_ENV_COLS = [
    "",
    "runs",
    "failed",
    "J mean ± std",
    "J IQM [95% CI]",
    "gap mean [95% CI]",
    "gap IQM [95% CI]",
    START_COL,
    "score",
    "P(improve over ddpg) [95% CI]",
    "episodes to 5%",
    "wall s/run",
]
#: the block of model-based references (issue 42), apart from the learners' table
MB_TITLE = "model-based: knows the dynamics"
_MB_COLS = [
    MB_TITLE,
    "runs",
    "failed",
    "J mean ± std",
    "gap mean",
    START_COL,
    "score",
    "compute s/episode",
    "compute s/step",
]
_AGG_COLS = ["algorithm", "envs", "runs", "score IQM [95% CI]", "P(improve over ddpg) [95% CI]"]


def _g(x: float | None, digits: int = 5) -> str:
    if x is None:
        return "-"
    if not math.isfinite(x):
        return str(x)
    return f"{x:.{digits}g}"


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.2f}%"


def ci_text(point: float | None, ci: tuple[float, float] | None, digits: int = 5) -> str:
    """``point [low, high]`` to ``digits`` significant digits (``-`` for no value)."""
    if point is None:
        return "-"
    if ci is None:
        return _g(point, digits)
    return f"{_g(point, digits)} [{_g(ci[0], digits)}, {_g(ci[1], digits)}]"


def pct_ci_text(point: float | None, ci: tuple[float, float] | None, mark: str = "") -> str:
    """``point% [low%, high%]``, ``mark`` after the point (``-`` for no value)."""
    if point is None:
        return "-"
    return _pct(point) + mark + ("" if ci is None else f" [{_pct(ci[0])}, {_pct(ci[1])}]")


def start_set_text(row: Row) -> str:
    """The start-set gap cell: ``IQM [CI]``, with how many of the start states' J* are
    upper bounds (their gaps are to the best known), ``-`` where the runs have none."""
    text = pct_ci_text(row.start_gap, row.start_gap_ci)
    if row.start_gap is not None and row.start_upper_bounds:
        text += f" ({row.start_upper_bounds} UB)"
    return text


def _env_cells(row: Row) -> list[str]:
    if row.kind != "algo":
        gap = _pct(row.gap)
        return [row.label, "", "", _g(row.J_mean), "", gap, gap, "", _g(row.score, 4), "", "", ""]
    mean = "-" if row.J_mean is None else f"{_g(row.J_mean)} ± {_g(row.J_std, 3)}"
    total = row.n_ok + row.n_failed
    reach = "-" if row.n_ok == 0 else f"{_g(row.episodes_to_5pct, 4)} ({row.n_reached}/{row.n_ok})"
    return [
        row.label,
        str(total),
        str(row.n_failed),
        mean,
        ci_text(row.J_iqm, row.J_ci),
        pct_ci_text(row.gap_mean, row.gap_mean_ci),
        # issue 21: the mark of a run below the reference J* (see the notes)
        pct_ci_text(row.gap, row.gap_ci, BELOW_MARK if row.below_reference else ""),
        start_set_text(row),
        _g(row.score, 4),
        "-" if row.poi is None else ci_text(row.poi, row.poi_ci, 3),
        reach,
        _g(row.wall_time_s, 3),
    ]


def _mb_cells(row: Row) -> list[str]:
    """The cells of a model-based reference's row (:data:`_MB_COLS`)."""
    mean = "-" if row.J_mean is None else f"{_g(row.J_mean)} ± {_g(row.J_std, 3)}"
    mark = BELOW_MARK if row.below_reference else ""
    return [
        row.label,
        str(row.n_ok + row.n_failed),
        str(row.n_failed),
        mean,
        pct_ci_text(row.gap_mean, None, mark),
        start_set_text(row),
        _g(row.score, 4),
        _g(row.compute_s_per_episode, 3),
        _g(row.compute_s_per_step, 3),
    ]


def _agg_cells(board: Leaderboard) -> list[list[str]]:
    return [
        [
            a.algo,
            str(a.n_envs),
            str(a.n_runs),
            ci_text(a.score_iqm, a.score_ci, 3),
            "-" if a.poi is None else ci_text(a.poi, a.poi_ci, 3),
        ]
        for a in board.aggregate
    ]


def _short_commit(commit: str) -> str:
    """A commit shortened to 12 hex digits, keeping its ``-dirty`` mark."""
    sha, dirty, _ = commit.partition("-dirty")
    return sha[:12] + dirty


def _header(board: Leaderboard) -> list[str]:
    lines = [
        f"switched-marl {', '.join(board.package_versions) or '?'}"
        + (
            f", git {', '.join(map(_short_commit, board.git_commits))}" if board.git_commits else ""
        ),
        "env cards: "
        + ", ".join(
            f"{s.env_id} v{'/'.join(map(str, s.env_versions)) or '?'} "
            f"(sha256 {'/'.join(h[:12] for h in s.card_hashes)})"
            for s in board.sections
        ),
    ]
    return lines + board.protocol  # issue 19: the protocol block (bench/protocol.py)


def _env_title(board: Leaderboard, i: int) -> str:
    """The heading of an env's table, as plain text (each format escapes it)."""
    s = board.sections[i]
    j_star = "-" if s.J_star is None else _g(s.J_star, 8)
    if s.reference_status == "optimal":
        return f"{s.env_id}: J(u=0) = {_g(s.J_zero, 8)}, J* = {j_star} (optimal)"
    return (
        f"{s.env_id}: J(u=0) = {_g(s.J_zero, 8)}, best known J = {j_star} "
        f"({s.reference_status}; gaps are lower bounds of the true gaps)"
    )


def md_table(cols: list[str], rows: list[list[str]], text_cols: int = 1) -> list[str]:
    """The lines of a markdown table. The first ``text_cols`` cells of a row hold names
    (algorithms, boards) and are escaped as literal text (:func:`md_text`); the rest are
    numbers, where only ``|`` is escaped."""

    def cell(i: int, c: str) -> str:
        return md_text(c) if i < text_cols else c.replace("|", "\\|")

    out = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    out += ["| " + " | ".join(cell(i, c) for i, c in enumerate(r)) + " |" for r in rows]
    return out


def _render_md(board: Leaderboard) -> str:
    title = f"suite {md_text(board.suite)}" if board.suite else "all runs"
    lines = [
        f"# switched-marl leaderboard: {title}",
        "",
        "Generated from the results store by `switched-marl leaderboard --format md`; "
        "do not edit by hand.",
        "",
    ]
    lines += [f"- {md_text(h)}" for h in _header(board)] + [""]
    for i, section in enumerate(board.sections):
        lines += [f"## {md_text(_env_title(board, i))}", ""]
        lines += [*md_table(_ENV_COLS, [_env_cells(r) for r in section.rows]), ""]
        if section.model_based:  # issue 42: their own block, outside the learners' statistics
            lines += [*md_table(_MB_COLS, [_mb_cells(r) for r in section.model_based]), ""]
    lines += ["## Aggregate across envs (rliable)", ""]
    lines += [*md_table(_AGG_COLS, _agg_cells(board)), ""]
    lines += [f"- {md_text(n)}" for n in board.notes]
    lines += [
        "- J: cost of the final deterministic policy from x0 (lower is better); IQM and "
        "CIs: 95% stratified bootstrap; gap = (J - J*) / |J*|; score = (J_zero - J) / "
        "(J_zero - J*); gap mean / gap IQM: the gap of the mean / the IQM of J; P(improve "
        "over ddpg): the probability that a run of the row's algorithm has a lower J than a "
        "ddpg run (rliable), on that env, or averaged over the envs in the aggregate; "
        "episodes to 5%: median first evaluation within 5% of J* (runs that got there / runs); "
        "start-set pooled gap: the IQM over seeds of each run's sum of J over the card's "
        "evaluation start states divided by the sum of the optima from those states, minus 1 "
        "(n UB: n of them are upper bounds, so the gap is to the best known; - : no "
        "start-set score)."
    ]
    return "\n".join(lines) + "\n"


CSV_COLUMNS = [
    "section",
    "env",
    "row",
    "kind",
    "runs",
    "failed",
    "J_mean",
    "J_std",
    "J_iqm",
    "J_ci_low",
    "J_ci_high",
    "J_mean_ci_low",
    "J_mean_ci_high",
    "gap",
    "gap_ci_low",
    "gap_ci_high",
    "gap_mean",
    "gap_mean_ci_low",
    "gap_mean_ci_high",
    "start_gap",
    "start_gap_ci_low",
    "start_gap_ci_high",
    "start_upper_bounds",
    "score",
    "score_ci_low",
    "score_ci_high",
    "episodes_to_5pct",
    "n_reached",
    "wall_time_s",
    "poi_vs_ddpg",
    "poi_ci_low",
    "poi_ci_high",
    "below_reference",
    "compute_s_per_episode",
    "compute_s_per_step",
]
"""The columns of the CSV leaderboard, the one spec every row is written against: an env
row fills the J, gap and score columns; an aggregate row the score (IQM over envs and its
CI) and P(improve); a protocol or note row only its line, under ``row``."""


def _ci_fields(name: str, ci: tuple[float, float] | None) -> dict[str, float | None]:
    low, high = ci if ci is not None else (None, None)
    return {f"{name}_ci_low": low, f"{name}_ci_high": high}


def _csv_env_row(env_id: str, r: Row) -> dict[str, Any]:
    return {
        "section": "env",
        "env": env_id,
        "row": r.label,
        "kind": r.kind,
        "runs": r.n_ok + r.n_failed,
        "failed": r.n_failed,
        "J_mean": r.J_mean,
        "J_std": r.J_std,
        "J_iqm": r.J_iqm,
        **_ci_fields("J", r.J_ci),
        **_ci_fields("J_mean", r.J_mean_ci),
        "gap": r.gap,
        **_ci_fields("gap", r.gap_ci),
        "gap_mean": r.gap_mean,
        **_ci_fields("gap_mean", r.gap_mean_ci),
        "start_gap": r.start_gap,
        **_ci_fields("start_gap", r.start_gap_ci),
        "start_upper_bounds": r.start_upper_bounds if r.start_gap is not None else None,
        "score": r.score,
        "episodes_to_5pct": r.episodes_to_5pct,
        "n_reached": r.n_reached,
        "wall_time_s": r.wall_time_s,
        "poi_vs_ddpg": r.poi,
        **_ci_fields("poi", r.poi_ci),
        "below_reference": r.below_reference if r.kind in ("algo", MODEL_BASED) else None,
        "compute_s_per_episode": r.compute_s_per_episode,
        "compute_s_per_step": r.compute_s_per_step,
    }


def _render_csv(board: Leaderboard) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, restval="")
    w.writeheader()
    for s in board.sections:
        # model-based rows (issue 42) follow the learners, with kind "model-based"
        w.writerows(_csv_env_row(s.env_id, r) for r in s.rows + s.model_based)
    for a in board.aggregate:
        w.writerow(
            {
                "section": "aggregate",
                "row": a.algo,
                "kind": "algo",
                "runs": a.n_runs,
                "score": a.score_iqm,
                **_ci_fields("score", a.score_ci),
                "poi_vs_ddpg": a.poi,
                **_ci_fields("poi", a.poi_ci),
            }
        )
    for line in board.protocol:  # issue 19: the protocol block, one row per line
        w.writerow({"section": "protocol", "row": line})
    for note in board.notes:  # what a flagged row (below_reference) and the rest mean
        w.writerow({"section": "note", "row": note})
    return buf.getvalue()


def _tex_comment(text: str) -> str:
    """``text`` on one LaTeX comment line (a newline would end the comment)."""
    return " ".join(str(text).splitlines())


def _latex_table(caption: str, cols: list[str], rows: list[list[str]]) -> list[str]:
    out = [
        "\\begin{table}[ht]",
        "\\centering",
        f"\\caption{{{tex_text(caption)}}}",
        "\\begin{tabular}{l" + "r" * (len(cols) - 1) + "}",
        "\\toprule",
        " & ".join(tex_text(c) for c in cols) + " \\\\",
        "\\midrule",
    ]
    out += [" & ".join(tex_text(c) for c in r) + " \\\\" for r in rows]
    return [*out, "\\bottomrule", "\\end{tabular}", "\\end{table}", ""]


def _render_latex(board: Leaderboard) -> str:
    lines = [f"% {_tex_comment(h)}" for h in _header(board)]
    lines += ["% requires \\usepackage{booktabs}", ""]
    for i, section in enumerate(board.sections):
        caption = _env_title(board, i)
        if any(r.below_reference for r in section.rows):
            caption += f"; {BELOW_MARK}: a run below the reference J* (see the notes)"
        lines += _latex_table(caption, _ENV_COLS, [_env_cells(r) for r in section.rows])
        if section.model_based:  # issue 42: their own block
            rows = [_mb_cells(r) for r in section.model_based]
            lines += _latex_table(f"{section.env_id}: {MB_TITLE}", _MB_COLS, rows)
    lines += _latex_table("Aggregate across envs (rliable)", _AGG_COLS, _agg_cells(board))
    lines += [f"% note: {_tex_comment(n)}" for n in board.notes]
    return "\n".join(lines)


def _render_table(board: Leaderboard) -> str:
    from rich.console import Console
    from rich.table import Table

    console = Console(record=True, width=200, file=io.StringIO())
    for h in _header(board):
        console.print(h, markup=False, highlight=False)
    for i, section in enumerate(board.sections):
        table = Table(title=rich_text(_env_title(board, i)))
        for c in _ENV_COLS:
            table.add_column(c, justify="left" if c == "" else "right")
        for r in section.rows:
            cells = map(rich_text, _env_cells(r))
            table.add_row(*cells, style=None if r.kind == "algo" else "dim")
        console.print(table)
        if section.model_based:  # issue 42: their own block
            mb = Table(title=rich_text(f"{section.env_id}: {MB_TITLE}"))
            for c in _MB_COLS:
                mb.add_column(c, justify="left" if c == MB_TITLE else "right")
            for r in section.model_based:
                mb.add_row(*map(rich_text, _mb_cells(r)))
            console.print(mb)
    agg = Table(title="Aggregate across envs (rliable)")
    for c in _AGG_COLS:
        agg.add_column(c, justify="left" if c == "algorithm" else "right")
    for cells in _agg_cells(board):
        agg.add_row(*map(rich_text, cells))
    console.print(agg)
    for n in board.notes:
        console.print(f"note: {n}", markup=False, highlight=False)
    return console.export_text()


def render(board: Leaderboard, fmt: str) -> str:
    """The leaderboard as text in ``fmt`` (one of :data:`FORMATS`)."""
    renderers = {
        "table": _render_table,
        "md": _render_md,
        "csv": _render_csv,
        "latex": _render_latex,
    }
    if fmt not in renderers:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    return renderers[fmt](board)
