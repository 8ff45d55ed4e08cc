"""Plots from the results store (matplotlib, Agg backend; every figure as PNG and PDF).

- ``curves_<env>``: evaluation J vs training episodes, mean +- std over seeds per
  algorithm, with the J* line (the paper's Fig. (c)) and the zero-control level;
- ``controls_<env>``: the final policy's u(t) per algorithm (the run with the median
  final J), with the optimal u*(t) when one is given (the paper's Fig. (b));
- ``trajectories_<env>`` (2-D systems): those closed-loop trajectories over the region
  partition, with the optimal one when given;
- ``performance_profile``: rliable performance profiles of the normalised score across
  the suite's envs that have a reference J*.

Trajectories are rebuilt from the stored controls with ``system.rollout`` (float64, from
the card's x0), which reproduces the closed-loop evaluation exactly.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from switched_marl.bench.leaderboard import (
    reference_of,
    scores_module,
    suite_runs,
    usable_j_star,
)
from switched_marl.bench.stats import bootstrap_seed
from switched_marl.bench.store import ResultsStore, RunRecord
from switched_marl.catalogue import env_label
from switched_marl.escape import mpl_text

__all__ = [
    "OptimalControls",
    "algo_colors",
    "performance_profiles",
    "plot_all",
    "stored_optimal_controls",
]

# env id -> the optimal control sequence (N, m), or None when unknown.
OptimalControls = Callable[[str], "np.ndarray | None"]


def stored_optimal_controls(env_id: str) -> np.ndarray | None:
    """The reference controls saved beside the card (``envs/reference/``), if any."""
    from switched_marl.optimal.store import load_trajectory

    try:
        return np.asarray(load_trajectory(env_id)["u"], dtype=np.float64)
    except KeyError:
        return None


def algo_colors(algos: Any) -> dict[str, str]:
    """One colour per algorithm (matplotlib's tab10, then tab20, by sorted name), so that
    an algorithm has the same colour in every plot of a suite and in its report."""
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    names = sorted(set(algos))
    palette = [*colormaps["tab10"].colors, *colormaps["tab20"].colors[1::2]]
    return {a: to_hex(palette[i % len(palette)]) for i, a in enumerate(names)}


def _reference_label(ref: Mapping[str, Any]) -> str:
    # An upper bound is never drawn as "the optimum".
    return "optimal" if ref.get("status") == "optimal" else "best known (upper bound)"


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, out: Path, stem: str) -> list[Path]:
    paths = [out / f"{stem}.png", out / f"{stem}.pdf"]
    for p in paths:
        if p.suffix == ".png":
            fig.savefig(p, dpi=150, bbox_inches="tight")
        else:  # no creation date: the same store gives the same file
            fig.savefig(p, bbox_inches="tight", metadata={"CreationDate": None})
    _pyplot().close(fig)
    return paths


def _ok(records: list[RunRecord]) -> list[RunRecord]:
    return [r for r in records if r.status == "ok" and r.final_J is not None]


def _curves(
    env_id: str,
    runs: list[RunRecord],
    ref: Mapping[str, Any],
    out: Path,
    colors: Mapping[str, str],
) -> list[Path]:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for algo in dict.fromkeys(r.algo for r in runs):
        curves = [dict(r.curve) for r in runs if r.algo == algo and r.curve]
        if not curves:
            continue
        episodes = sorted(set.intersection(*(set(c) for c in curves)))
        js = np.array([[c[e] for e in episodes] for c in curves], dtype=np.float64)
        mean, std = np.nanmean(js, axis=0), np.nanstd(js, axis=0)
        ax.plot(episodes, mean, color=colors[algo], label=mpl_text(f"{algo} (n={len(curves)})"))
        ax.fill_between(episodes, mean - std, mean + std, color=colors[algo], alpha=0.2)
    ax.axhline(float(ref["J_zero"]), color="grey", ls=":", lw=1, label="zero control")
    j_star = usable_j_star(ref)
    if j_star is not None:
        ax.axhline(
            j_star,
            color="black",
            ls="--",
            lw=1,
            label="J* (optimal)"
            if ref.get("status") == "optimal"
            else "best known J (upper bound)",
        )
    ax.set(xlabel="training episodes", ylabel="J (evaluation from x0)", title=mpl_text(env_id))
    ax.set_yscale("log" if all(v > 0 for v in ax.get_ylim()) else "linear")
    ax.legend(fontsize=8)
    return _save(fig, out, f"curves_{env_label(env_id)}")


def _median_runs(runs: list[RunRecord]) -> dict[str, RunRecord]:
    chosen = {}
    for algo in dict.fromkeys(r.algo for r in runs):
        mine = sorted(
            (r for r in runs if r.algo == algo and r.extra.get("controls")), key=lambda r: r.final_J
        )
        if mine:
            chosen[algo] = mine[(len(mine) - 1) // 2]
    return chosen


def _controls(
    env_id: str,
    chosen: dict[str, RunRecord],
    u_star: np.ndarray | None,
    out: Path,
    colors: Mapping[str, str],
    ref_label: str = "optimal",
) -> list[Path]:
    from switched_marl.catalogue import load_system

    plt = _pyplot()
    system = load_system(env_id)
    t = np.arange(system.horizon) * system.dt
    fig, axes = plt.subplots(
        system.control_dim, 1, figsize=(6.4, 3.2 * system.control_dim), squeeze=False
    )
    for i, ax in enumerate(axes[:, 0]):
        for algo, rec in chosen.items():
            u = np.asarray(rec.extra["controls"], dtype=np.float64).reshape(system.horizon, -1)
            ax.step(
                t,
                u[:, i],
                where="post",
                color=colors[algo],
                label=mpl_text(f"{algo} (seed {rec.seed})"),
            )
        if u_star is not None:
            ax.step(
                t,
                np.asarray(u_star).reshape(system.horizon, -1)[:, i],
                where="post",
                color="black",
                ls="--",
                label=f"{ref_label} u*",
            )
        ax.set(xlabel="t", ylabel=f"u{i + 1}(t)")
    axes[0, 0].set_title(mpl_text(f"{env_id}: final policy (median seed)"))
    axes[0, 0].legend(fontsize=8)
    return _save(fig, out, f"controls_{env_label(env_id)}")


def _trajectories(
    env_id: str,
    chosen: dict[str, RunRecord],
    u_star: np.ndarray | None,
    out: Path,
    colors: Mapping[str, str],
    ref_label: str = "optimal",
) -> list[Path]:
    from switched_marl.catalogue import load_system

    plt = _pyplot()
    system = load_system(env_id)
    paths = {
        algo: system.rollout(np.asarray(rec.extra["controls"]))["x"] for algo, rec in chosen.items()
    }
    if u_star is not None:
        paths[ref_label] = system.rollout(np.asarray(u_star))["x"]
    pts = np.concatenate(list(paths.values()) or [system.x0[None]])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.15 * np.maximum(hi - lo, 1e-3)
    lo = np.maximum(lo - pad, system.domain_low)
    hi = np.minimum(hi + pad, system.domain_high)
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 300), np.linspace(lo[1], hi[1], 300))
    regions = system.region_of(np.stack([gx, gy], axis=-1).reshape(-1, 2)).reshape(gx.shape)
    fig, ax = plt.subplots(figsize=(5.6, 5.0))
    ax.pcolormesh(
        gx,
        gy,
        regions,
        cmap="Pastel1",
        shading="auto",
        vmin=-0.5,
        vmax=max(8.5, system.n_regions - 0.5),
    )
    for k, name in enumerate(system.region_names):
        mask = regions == k
        if mask.any():
            ax.annotate(
                mpl_text(name), (gx[mask].mean(), gy[mask].mean()), ha="center", color="dimgrey"
            )
    for label, x in paths.items():
        style = {"color": "black", "ls": "--"} if label == ref_label else {"color": colors[label]}
        ax.plot(x[:, 0], x[:, 1], label=mpl_text(label), **style)
    ax.plot(*system.x0, "ko", ms=4)
    ax.set(xlabel="x1", ylabel="x2", title=mpl_text(f"{env_id}: trajectories over the partition"))
    ax.legend(fontsize=8)
    return _save(fig, out, f"trajectories_{env_label(env_id)}")


def performance_profiles(
    records: list[RunRecord], refs: Mapping[str, Mapping[str, Any]]
) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]] | None:
    """rliable's performance profiles of the normalised score of ``records``' ok runs over
    the envs of ``refs`` with a usable J*: ``(taus, profiles, 95% CIs)`` per algorithm, or
    None when nothing can be scored (the plot and the report share them)."""
    from rliable import library

    scores = scores_module()
    envs = [e for e in refs if usable_j_star(refs[e]) is not None]
    if scores is None or not envs:
        return None
    per_algo: dict[str, dict[str, list[float]]] = {}
    for r in _ok(records):
        if r.env_id in envs:
            ref = refs[r.env_id]
            s = scores.normalized_score(r.final_J, float(ref["J_zero"]), usable_j_star(ref))
            per_algo.setdefault(r.algo, {}).setdefault(r.env_id, []).append(float(s))
    matrices = {}
    for algo, by_env in per_algo.items():
        n = min((len(by_env.get(e, [])) for e in envs), default=0)
        if n:
            matrices[algo] = np.array([[by_env[e][i] for e in envs] for i in range(n)])
    if not matrices:
        return None
    taus = np.linspace(min(0.0, *(m.min() for m in matrices.values())), 1.05, 101)
    with bootstrap_seed(3):  # rliable draws its resamples from numpy's global generator
        profiles, cis = library.create_performance_profile(matrices, taus, reps=500)
    return taus, profiles, cis


def _profile(
    records: list[RunRecord],
    refs: dict[str, Mapping[str, Any]],
    out: Path,
    colors: Mapping[str, str],
) -> list[Path]:
    from rliable import plot_utils

    computed = performance_profiles(records, refs)
    if computed is None:
        return []
    taus, profiles, cis = computed
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    plot_utils.plot_performance_profiles(
        {mpl_text(a): p for a, p in profiles.items()},
        taus,
        performance_profile_cis={mpl_text(a): c for a, c in cis.items()},
        ax=ax,
        colors={mpl_text(a): colors[a] for a in profiles},
        xlabel="normalised score ($\\tau$)",
    )
    # the labels rliable gave each line: a bare list of names would be matched to the
    # lines and CI bands in drawing order, naming the wrong lines
    ax.legend(fontsize=8)
    return _save(fig, out, "performance_profile")


def plot_all(
    store: ResultsStore,
    out: str | Path,
    suite: Any = None,
    *,
    references: Mapping[str, Mapping[str, Any]] | None = None,
    optimal_controls: OptimalControls | None = stored_optimal_controls,
) -> list[Path]:
    """Write every plot of ``suite`` (or all runs) into ``out``; returns the files.

    Args:
        store: the results store.
        out: output folder (created).
        suite: the suite (a name, a path or a loaded suite); None takes every run.
        references: per env, ``J_zero``/``J_star``/``status`` overriding the cards'.
        optimal_controls: env id -> optimal u*(t) (N, m) or None; the u(t) and trajectory
            plots show the optimum when it returns one (default: the controls stored with
            the card's reference; labelled "best known" when the card has only a bound).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    records = suite_runs(store, suite)
    files: list[Path] = []
    refs: dict[str, Mapping[str, Any]] = {}
    colors = algo_colors(r.algo for r in records)
    for env_id in dict.fromkeys(r.env_id for r in records):
        refs[env_id] = (references or {}).get(env_id) or reference_of(env_id)
        runs = _ok([r for r in records if r.env_id == env_id])
        if not runs:
            continue
        files += _curves(env_id, runs, refs[env_id], out, colors)
        chosen = _median_runs(runs)
        u_star = optimal_controls(env_id) if optimal_controls else None
        if chosen or u_star is not None:
            from switched_marl.catalogue import load_system

            label = _reference_label(refs[env_id])
            files += _controls(env_id, chosen, u_star, out, colors, label)
            if load_system(env_id).state_dim == 2:
                files += _trajectories(env_id, chosen, u_star, out, colors, label)
    files += _profile(records, refs, out, colors)
    return files
