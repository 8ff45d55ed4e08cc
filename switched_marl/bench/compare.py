"""``switched-marl compare``: the leaderboards of several suites side by side, per env one
table of algorithm x board (a track, or its held-out seeds), as the protocol's results are
read (docs/protocol.md): the gap of the mean and of the IQM with their CIs, and each
algorithm's probability of improvement over DDPG with its CI, within its own board.

Every number is the board's own leaderboard's (:func:`~switched_marl.bench.leaderboard.
build_leaderboard` on its store and suite); nothing is pooled across boards, because their
configurations differ. Each board's protocol lines (track, seeds, CPU) head the output, and
a warning says when the boards' runs came from different CPU models.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from switched_marl.bench.leaderboard import AggregateRow, Leaderboard, Row
from switched_marl.bench.render import ci_text, md_table, pct_ci_text
from switched_marl.escape import md_text, rich_text

__all__ = ["COMPARE_FORMATS", "Board", "parse_board", "render_comparison"]

COMPARE_FORMATS = ("table", "md", "csv")
_PROTOCOL_KEYS = ("protocol:", "evaluation seeds:", "training budget:", "CPU:")
_COLS = [
    "algorithm",
    "board",
    "runs",
    "failed",
    "gap mean [95% CI]",
    "gap IQM [95% CI]",
    "P(improve over ddpg) [95% CI]",
]
_AGG_COLS = [
    "algorithm",
    "board",
    "envs",
    "runs",
    "score IQM [95% CI]",
    "P(improve over ddpg) [95% CI]",
]


@dataclass(frozen=True)
class Board:
    """One board of a comparison: its name (the suite's), the store and its leaderboard."""

    name: str
    store: Path
    leaderboard: Leaderboard


def parse_board(text: str) -> tuple[str, Path]:
    """``SUITE=STORE`` -> ``(suite, store path)``; ``ValueError`` naming the value otherwise."""
    suite, sep, store = text.partition("=")
    if not sep or not suite.strip() or not store.strip():
        raise ValueError(f"expected SUITE=STORE (e.g. paper=bench.sqlite), got {text!r}")
    return suite.strip(), Path(store.strip())


def _protocol(board: Board) -> list[str]:
    return [line for line in board.leaderboard.protocol if line.startswith(_PROTOCOL_KEYS)]


def _cpus(board: Board) -> set[str]:
    """The CPU models of a board's runs, from its protocol line ``CPU: model (n runs); ...``."""
    for line in board.leaderboard.protocol:
        if line.startswith("CPU: "):
            return {part.rsplit(" (", 1)[0] for part in line[5:].split("; ")}
    return set()


def _envs(boards: Sequence[Board]) -> list[str]:
    seen: dict[str, None] = {}
    for b in boards:
        for s in b.leaderboard.sections:
            seen.setdefault(s.env_id, None)
    return list(seen)


def _algos(boards: Sequence[Board]) -> list[str]:
    seen: dict[str, None] = {}
    for b in boards:
        for s in b.leaderboard.sections:
            for r in s.rows:
                if r.kind == "algo":
                    seen.setdefault(r.label, None)
    return list(seen)


def _env_rows(boards: Sequence[Board], env_id: str) -> list[tuple[Board, Row]]:
    """Per algorithm (in first-seen order), its row of each board that has it on ``env_id``."""
    found = [
        (b, r)
        for b in boards
        for s in b.leaderboard.sections
        if s.env_id == env_id
        for r in s.rows
        if r.kind == "algo"
    ]
    return [(b, r) for algo in _algos(boards) for b, r in found if r.label == algo]


def _agg_rows(boards: Sequence[Board]) -> list[tuple[Board, AggregateRow]]:
    found = [(b, a) for b in boards for a in b.leaderboard.aggregate]
    return [(b, a) for algo in _algos(boards) for b, a in found if a.algo == algo]


def _env_cells(board: Board, r: Row) -> list[str]:
    return [
        r.label,
        board.name,
        str(r.n_ok + r.n_failed),
        str(r.n_failed),
        pct_ci_text(r.gap_mean, r.gap_mean_ci),
        pct_ci_text(r.gap, r.gap_ci),
        "-" if r.poi is None else ci_text(r.poi, r.poi_ci, 3),
    ]


def _agg_cells(board: Board, a: AggregateRow) -> list[str]:
    poi = "-" if a.poi is None else ci_text(a.poi, a.poi_ci, 3)
    score = ci_text(a.score_iqm, a.score_ci, 3)
    return [a.algo, board.name, str(a.n_envs), str(a.n_runs), score, poi]


def _titles(boards: Sequence[Board]) -> dict[str, str]:
    titles: dict[str, str] = {}
    for b in boards:
        for s in b.leaderboard.sections:
            if s.env_id in titles:
                continue
            if s.J_star is None:
                titles[s.env_id] = f"{s.env_id}: no usable reference J*"
            elif s.reference_status == "optimal":
                titles[s.env_id] = f"{s.env_id}: J* = {s.J_star:.8g} (optimal)"
            else:
                titles[s.env_id] = (
                    f"{s.env_id}: best known J = {s.J_star:.8g} ({s.reference_status}; "
                    "gaps are lower bounds of the true gaps)"
                )
    return titles


def _header(boards: Sequence[Board]) -> list[str]:
    lines = []
    for b in boards:
        lines.append(f"board `{b.name}` ({b.store}): " + "; ".join(_protocol(b)))
    models = set().union(*(_cpus(b) for b in boards)) if boards else set()
    if len(models) > 1:
        lines.append(
            f"WARNING: the boards' runs came from {len(models)} CPU models "
            f"({'; '.join(sorted(models))}); per-seed float32 results differ between CPU "
            "models, so compare across boards only through the CIs"
        )
    return lines


_NOTE = (
    "Each board's numbers are its own leaderboard's: gap = (J - J*) / |J*| of the mean and "
    "of the IQM of the final policies' J, 95% stratified-bootstrap CIs (rliable); "
    "P(improve over ddpg): the probability that a run of the row's algorithm has a lower J "
    "than a DDPG run of the same board (paired on its seeds), on that env, or averaged "
    "over the envs in the aggregate. Nothing is pooled across boards."
)


def _render_md(boards: Sequence[Board]) -> str:
    names = ", ".join(md_text(b.name) for b in boards)
    lines = [
        f"# switched-marl comparison: {names}",
        "",
        "Generated from the results stores by `switched-marl compare --format md`; do not "
        "edit by hand.",
        "",
    ]
    lines += [f"- {h}" for h in _header(boards)] + [""]
    titles = _titles(boards)
    for env_id in _envs(boards):
        lines += [
            f"## {md_text(titles[env_id])}",
            "",
            *md_table(_COLS, [_env_cells(b, r) for b, r in _env_rows(boards, env_id)], 2),
            "",
        ]
    lines += ["## Aggregate across envs (rliable)", ""]
    lines += [
        *md_table(_AGG_COLS, [_agg_cells(b, a) for b, a in _agg_rows(boards)], 2),
        "",
        f"- {_NOTE}",
    ]
    return "\n".join(lines) + "\n"


def _triple(point: float | None, ci: tuple[float, float] | None) -> list[float | None]:
    low, high = ci if ci is not None else (None, None)
    return [point, low, high]


def _render_csv(boards: Sequence[Board]) -> str:
    buf = io.StringIO()
    cols = ["section", "env", "algorithm", "board", "envs", "runs", "failed"]
    for name in ("gap_mean", "gap_iqm", "score_iqm", "poi_vs_ddpg"):
        cols += [name, f"{name}_ci_low", f"{name}_ci_high"]
    w = csv.DictWriter(buf, fieldnames=cols)
    w.writeheader()

    def row(values: list[object]) -> None:  # a row of a different length raises
        w.writerow(dict(zip(cols, values, strict=True)))

    for env_id in _envs(boards):
        for b, r in _env_rows(boards, env_id):
            head = ["env", env_id, r.label, b.name, 1, r.n_ok + r.n_failed, r.n_failed]
            gaps = _triple(r.gap_mean, r.gap_mean_ci) + _triple(r.gap, r.gap_ci)
            row(head + gaps + ["", "", ""] + _triple(r.poi, r.poi_ci))
    for b, a in _agg_rows(boards):
        head = ["aggregate", "", a.algo, b.name, a.n_envs, a.n_runs, ""]
        scores = _triple(a.score_iqm, a.score_ci) + _triple(a.poi, a.poi_ci)
        row(head + [""] * 6 + scores)
    for line in _header(boards):
        row(["protocol", "", line] + [""] * (len(cols) - 3))
    return buf.getvalue()


def _render_table(boards: Sequence[Board]) -> str:
    from rich.console import Console
    from rich.table import Table

    console = Console(record=True, width=200, file=io.StringIO())
    for h in _header(boards):
        console.print(h, markup=False, highlight=False)
    titles = _titles(boards)
    for env_id in _envs(boards):
        table = Table(title=rich_text(titles[env_id]))
        for c in _COLS:
            table.add_column(c, justify="left" if c in ("algorithm", "board") else "right")
        for b, r in _env_rows(boards, env_id):
            table.add_row(*map(rich_text, _env_cells(b, r)))
        console.print(table)
    agg = Table(title="Aggregate across envs (rliable)")
    for c in _AGG_COLS:
        agg.add_column(c, justify="left" if c in ("algorithm", "board") else "right")
    for b, a in _agg_rows(boards):
        agg.add_row(*map(rich_text, _agg_cells(b, a)))
    console.print(agg)
    console.print(_NOTE, markup=False, highlight=False)
    return console.export_text()


def render_comparison(boards: Sequence[Board], fmt: str) -> str:
    """The boards side by side as text in ``fmt`` (one of :data:`COMPARE_FORMATS`)."""
    renderers = {"table": _render_table, "md": _render_md, "csv": _render_csv}
    if fmt not in renderers:
        raise ValueError(f"format must be one of {', '.join(COMPARE_FORMATS)}, got {fmt!r}")
    return renderers[fmt](boards)
