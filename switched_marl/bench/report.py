"""``switched-marl report``: a suite's results as a static site that opens from
``file://`` with no network (plotly's bundled ``plotly.min.js`` beside the page, once per
site; the plots of :mod:`switched_marl.bench.plots` as images beside it).

The page holds: the protocol block (track, presets, seeds, budget, CPU models) with the
CPU-hours of the stored training processes; per card a sortable leaderboard with its CIs
(reference and model-based rows apart from the learners), the learning curves with 95%
CIs, u(t) and the trajectories over the region partition beside the optimum, and each
median run's switching times beside the optimum's; the cross-card aggregate and the
performance profiles; the data behind it as CSV, markdown, LaTeX and JSON downloads.

Every number comes from what the leaderboard, plots and exports already compute; this
module only lays them out. Every name (card, algorithm, suite) is HTML-escaped (jinja2's
autoescape, and :func:`~switched_marl.escape.html_text` for the plot labels).
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import tempfile
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np

from switched_marl.bench.leaderboard import (
    Leaderboard,
    build_leaderboard,
    reference_of,
    resolve_suite,
    suite_runs,
    usable_j_star,
)
from switched_marl.bench.plots import (
    OptimalControls,
    algo_colors,
    performance_profiles,
    plot_all,
    stored_optimal_controls,
)

# the table layout of the text leaderboards, so the page shows the same cells
from switched_marl.bench.render import (
    _AGG_COLS,
    _ENV_COLS,
    _MB_COLS,
    _agg_cells,
    _env_cells,
    _env_title,
    _header,
    _mb_cells,
    render,
)
from switched_marl.bench.stats import bootstrap_seed
from switched_marl.bench.store import ResultsStore, RunRecord
from switched_marl.catalogue import env_label
from switched_marl.escape import html_text

__all__ = ["REFERENCE_KINDS", "curve_bands", "write_report"]

#: Row kinds of a leaderboard that are references (shown in the learners' table, dimmed);
#: the model-based baselines (``EnvSection.model_based``) get a table of their own.
REFERENCE_KINDS = ("zero", "optimum")
_TEMPLATE = Path(__file__).with_name("report_template.html")


def curve_bands(
    runs: list[RunRecord], reps: int = 200
) -> dict[str, tuple[list[int], np.ndarray, np.ndarray, np.ndarray]]:
    """Per algorithm: the evaluation episodes all its runs have, the mean J over its seeds
    there and the 95% stratified-bootstrap CI of that mean (rliable)."""
    from rliable import library

    out = {}
    for algo in dict.fromkeys(r.algo for r in runs):
        curves = [dict(r.curve) for r in runs if r.algo == algo and r.curve]
        if not curves:
            continue
        episodes = sorted(set.intersection(*(set(c) for c in curves)))
        js = np.array([[c[e] for e in episodes] for c in curves], dtype=np.float64)
        js[~np.isfinite(js)] = np.nan
        mean = np.nanmean(js, axis=0)
        if len(curves) > 1 and np.isfinite(js).all():

            def means(x: np.ndarray) -> np.ndarray:
                return x.mean(axis=(0, 1))

            with bootstrap_seed(5), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # arch's random_state deprecation
                _, cis = library.get_interval_estimates({algo: js[:, None, :]}, means, reps=reps)
            low, high = cis[algo]
        else:  # one seed (or a diverged evaluation): no interval
            low = high = mean
        out[algo] = (episodes, mean, np.asarray(low), np.asarray(high))
    return out


def _band_trace(x: list[Any], low: Any, high: Any, color: str, name: str) -> dict[str, Any]:
    """A filled plotly band between ``low`` and ``high`` over ``x`` (a 95 % CI), no legend."""
    return {
        "x": list(x) + list(x)[::-1],
        "y": _finite(list(high) + list(low[::-1])),
        "fill": "toself",
        "fillcolor": color,
        "opacity": 0.2,
        "line": {"width": 0},
        "hoverinfo": "skip",
        "legendgroup": name,
        "showlegend": False,
        "type": "scatter",
        "name": f"{name}: 95% CI",
    }


def _finite(values: Any) -> list[float | None]:
    return [float(v) if v is not None and math.isfinite(v) else None for v in values]


def _curve_figure(
    fig_id: str,
    env_id: str,
    runs: list[RunRecord],
    ref: Mapping[str, Any],
    colors: Mapping[str, str],
    reps: int,
) -> dict[str, Any] | None:
    bands = curve_bands(runs, reps)
    if not bands:
        return None
    traces: list[dict[str, Any]] = []
    for algo, (episodes, mean, low, high) in bands.items():
        n = sum(1 for r in runs if r.algo == algo and r.curve)
        name = html_text(f"{algo} (n={n})")
        traces.append(_band_trace(episodes, low, high, colors[algo], name))
        traces.append(
            {
                "x": episodes,
                "y": _finite(mean),
                "mode": "lines+markers",
                "line": {"color": colors[algo]},
                "legendgroup": name,
                "name": name,
                "type": "scatter",
            }
        )
    xs = sorted({e for b in bands.values() for e in b[0]})
    levels = [("zero control", float(ref["J_zero"]), "dot", "grey")]
    j_star = usable_j_star(ref)
    if j_star is not None:
        label = "J* (optimal)" if ref.get("status") == "optimal" else "best known J"
        levels.append((label, j_star, "dash", "black"))
    for label, level, dash, color in levels:
        traces.append(
            {
                "x": [xs[0], xs[-1]],
                "y": [level, level],
                "mode": "lines",
                "line": {"dash": dash, "color": color, "width": 1},
                "name": label,
                "type": "scatter",
            }
        )
    positive = all(v is None or v > 0 for t in traces for v in t["y"])
    return {
        "id": fig_id,
        "traces": traces,
        "layout": {
            "title": {"text": html_text(f"{env_id}: learning curves")},
            "xaxis": {"title": {"text": "training episodes"}},
            "yaxis": {
                "title": {"text": "J (evaluation from x0)"},
                "type": "log" if positive else "linear",
            },
        },
    }


def _profile_figure(
    records: list[RunRecord], refs: Mapping[str, Mapping[str, Any]], colors: Mapping[str, str]
) -> dict[str, Any] | None:
    computed = performance_profiles(records, refs)
    if computed is None:
        return None
    taus, profiles, cis = computed
    x = [float(t) for t in taus]
    traces = []
    for algo, profile in profiles.items():
        low, high = cis[algo]
        name = html_text(algo)
        traces.append(_band_trace(x, low, high, colors[algo], name))
        traces.append(
            {
                "x": x,
                "y": _finite(profile),
                "mode": "lines",
                "line": {"color": colors[algo]},
                "legendgroup": name,
                "name": name,
                "type": "scatter",
            }
        )
    return {
        "id": "performance-profile",
        "traces": traces,
        "layout": {
            "title": {"text": "performance profiles of the normalised score"},
            "xaxis": {"title": {"text": "normalised score τ"}},
            "yaxis": {"title": {"text": "fraction of runs with score > τ"}, "range": [0, 1.02]},
        },
    }


def _switch_row(label: str, modes: Any, times: Any) -> dict[str, str]:
    return {
        "label": label,
        "modes": " → ".join(map(str, modes or [])) or "-",
        "times": ", ".join(f"{t:.2f}" for t in times or []) or "-",
    }


def _switching(env_id: str, runs: list[RunRecord]) -> list[dict[str, str]]:
    """The median run of each algorithm (by final J) and the optimum: mode sequence and
    switching times (the time of the first step in each new region)."""
    from switched_marl.catalogue import load_system
    from switched_marl.optimal.store import load_trajectory

    rows = []
    for algo in dict.fromkeys(r.algo for r in runs):
        mine = sorted((r for r in runs if r.algo == algo), key=lambda r: r.final_J)
        if mine:
            med = mine[(len(mine) - 1) // 2]
            rows.append(
                _switch_row(
                    f"{algo} (seed {med.seed})",
                    med.extra.get("modes"),
                    med.extra.get("switching_times"),
                )
            )
    try:
        regions = np.asarray(load_trajectory(env_id)["region"], dtype=np.int64)
    except KeyError:
        return rows
    names = load_system(env_id).region_names
    changes = [k for k in range(1, len(regions)) if regions[k] != regions[k - 1]]
    modes = [names[regions[0]], *(names[regions[k]] for k in changes)]
    dt = load_system(env_id).dt
    rows.append(_switch_row("optimum", modes, [k * dt for k in changes]))
    return rows


def _sort_keys(row: Any) -> list[float | None]:
    """The numbers the page sorts each column of an env table by (None: no value)."""
    total = row.n_ok + row.n_failed if row.kind == "algo" else None
    return [
        None,
        total,
        row.n_failed if row.kind == "algo" else None,
        row.J_mean,
        row.J_iqm,
        row.gap_mean,
        row.gap,
        row.start_gap,
        row.score,
        row.poi,
        row.episodes_to_5pct,
        row.wall_time_s,
    ]


def _sections(
    board: Leaderboard,
    records: list[RunRecord],
    refs: Mapping[str, Mapping[str, Any]],
    colors: Mapping[str, str],
    images: set[str],
    reps: int,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    sections, figures = [], []
    for i, s in enumerate(board.sections):
        runs = [
            r
            for r in records
            if r.env_id == s.env_id and r.status == "ok" and r.final_J is not None
        ]
        kinds = [r for r in s.rows if r.kind == "algo" or r.kind in REFERENCE_KINDS]
        figure = (
            _curve_figure(f"curves-{i}", s.env_id, runs, refs[s.env_id], colors, reps)
            if runs
            else None
        )
        if figure is not None:
            figures.append(figure)
        label = env_label(s.env_id)
        sections.append(
            {
                "id": f"env-{i}",
                "env_id": s.env_id,
                "title": _env_title(board, i),
                "rows": [
                    {"cells": _env_cells(r), "keys": _sort_keys(r), "kind": r.kind} for r in kinds
                ],
                # issue 42: the model-based references' own block, with their compute
                "model_based": [{"cells": _mb_cells(r), "kind": r.kind} for r in s.model_based],
                "curves": None if figure is None else figure["id"],
                "images": [
                    {"src": f"img/{quote(f'{stem}_{label}.png')}", "alt": f"{stem} of {s.env_id}"}
                    for stem in ("controls", "trajectories")
                    if f"{stem}_{label}.png" in images
                ],
                "switching": _switching(s.env_id, runs) if runs else [],
            }
        )
    return sections, figures


def _cpu_hours(records: list[RunRecord]) -> str:
    from switched_marl.bench.store_cli import processes

    procs = processes(records)
    wall = sum(p["wall_s"] for p in procs)
    return (
        f"compute: {wall / 3600:.2f} CPU-hours, the serial sum of the wall times of the "
        f"{len(procs)} training processes that stored these runs (one thread each)"
    )


def _downloads(store: ResultsStore, board: Leaderboard, suite: Any, data: Path) -> list[str]:
    from switched_marl.bench.export import export_csv, export_json

    files = {
        "leaderboard.csv": render(board, "csv"),
        "leaderboard.md": render(board, "md"),
        "leaderboard.tex": render(board, "latex"),
        "runs.csv": export_csv(store, None if suite is None else suite.name),
    }
    with contextlib.suppress(ValueError):  # marl-eval rejects names with commas
        files["marl_eval.json"] = export_json(store, suite)
    data.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (data / name).write_text(text, encoding="utf-8")
    return list(files)


def _script_json(value: Any) -> str:
    """JSON that is safe inside a ``<script>`` element (no ``<``, ``>`` or ``&``)."""
    text = json.dumps(value, allow_nan=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def write_report(
    store: ResultsStore,
    suite: Any,
    out: str | Path,
    *,
    references: Mapping[str, Mapping[str, Any]] | None = None,
    optimal_controls: OptimalControls | None = stored_optimal_controls,
    reps: int = 2000,
    curve_reps: int = 200,
) -> Path:
    """Write the report site of ``suite`` (a name, a path, a loaded suite, or None for
    every run) into ``out`` and return its ``index.html``.

    Args:
        store: the results store.
        suite: the suite (see :func:`~switched_marl.bench.leaderboard.build_leaderboard`).
        out: the site's folder (created; the files of an earlier report are replaced).
        references: per env, ``J_zero``/``J_star``/``status`` overriding the cards'.
        optimal_controls: the optimum's u*(t) per env for the images (as ``plot_all``).
        reps: bootstrap replications of the leaderboard's CIs.
        curve_reps: bootstrap replications of the learning curves' CIs.
    """
    import jinja2
    import plotly.offline

    from switched_marl import __version__

    loaded = resolve_suite(suite)
    out = Path(out)
    board = build_leaderboard(store, loaded, references=references, reps=reps)
    records = suite_runs(store, loaded)
    refs = {e: (references or {}).get(e) or reference_of(e) for e in dict.fromkeys(
        r.env_id for r in records)}  # fmt: skip
    colors = algo_colors(r.algo for r in records)
    img = out / "img"
    shutil.rmtree(img, ignore_errors=True)
    img.mkdir(parents=True)
    with tempfile.TemporaryDirectory() as tmp:
        for f in plot_all(
            store, tmp, loaded, references=references, optimal_controls=optimal_controls
        ):
            if f.suffix == ".png" and f.name.startswith(("controls_", "trajectories_")):
                shutil.copy(f, img / f.name)  # curves and profiles are drawn interactively
    images = {p.name for p in img.iterdir()}
    sections, figures = _sections(board, records, refs, colors, images, curve_reps)
    profile = _profile_figure(records, refs, colors)
    if profile is not None:
        figures.append(profile)
    assets = out / "assets"
    assets.mkdir(exist_ok=True)
    (assets / "plotly.min.js").write_text(plotly.offline.get_plotlyjs(), encoding="utf-8")
    downloads = _downloads(store, board, loaded, out / "data")
    (out / "data" / "figures.json").write_text(json.dumps(figures, indent=1), encoding="utf-8")
    downloads.append("figures.json")
    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)
    page = env.from_string(_TEMPLATE.read_text(encoding="utf-8")).render(
        title=f"suite {loaded.name}" if loaded is not None else "all runs",
        version=__version__,
        header=[*_header(board), _cpu_hours(records)],
        sections=sections,
        env_cols=_ENV_COLS,
        mb_cols=_MB_COLS,
        agg_cols=_AGG_COLS,
        aggregate=_agg_cells(board),
        profile=None if profile is None else profile["id"],
        notes=board.notes,
        downloads=downloads,
        figures_json=jinja2.utils.markupsafe.Markup(_script_json(figures)),
    )
    index = out / "index.html"
    index.write_text(page, encoding="utf-8")
    return index
