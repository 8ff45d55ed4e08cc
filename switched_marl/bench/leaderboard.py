"""Leaderboard statistics from the results store (rendering: :mod:`~switched_marl.bench.render`).

Per env: one row per algorithm plus the reference rows (zero control; the optimum J* with
its status): final J mean +- std over seeds, IQM of final J with a 95% stratified-bootstrap
CI (rliable), the optimality gap of the mean and of the IQM with their CIs and the
normalised score of the IQM (gap and score are affine in J, so they equal the statistic of
the per-run values and the CIs map over), the probability of improvement over DDPG on that
env with its CI, episodes until the evaluation curve first comes within 5% of J*, failed
runs and mean wall time.

Model-based references (runs with ``extra["kind"] == "model-based"``: zero, LQR, MPC) get
rows of their own per env (``EnvSection.model_based``) with their compute per episode and
per step, outside every learner statistic (probabilities of improvement, the aggregate).

Across envs: the IQM of the normalised score with its CI (envs with a reference J*), and
the probability of improvement of each algorithm over DDPG (rliable), computed on -J per
env: the statistic is rank-based per env, so it needs no J* and equals the one on
normalised scores. Runs stored as failed are excluded from the statistics and counted.

A suite (a name, a path or a loaded :class:`~switched_marl.bench.suite.Suite`) is always
reloaded from its file, so the leaderboard knows its current run keys: stored runs of
envs, algorithms or seeds the suite no longer has are left out, and a run of an older
configuration stands only where its seed has no current run; both are said in the notes.
A suite that cannot be loaded, or with no runs in the store, raises (the CLI exits 1).

A run whose J is below the reference J* flags its row (``below_reference``, a
:data:`BELOW_MARK` on the gap) and gets a note: polished, with the command that updates the
card (:func:`~switched_marl.optimal.incumbent.runs_beating_reference`, issue 21).

Scores come from :mod:`switched_marl.optimal.scores` (the suite's one definition); without
that module the gap and score columns are empty and the leaderboard says why.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from switched_marl.bench.protocol import protocol_block  # issue 19
from switched_marl.bench.row_columns import fill_compute, fill_start_gap
from switched_marl.bench.run_selection import SuiteArg, one_run_per_seed, resolve_suite, suite_runs
from switched_marl.bench.stats import bootstrap_seed, iqm_ci, poi_ci
from switched_marl.bench.store import ResultsStore, RunRecord

__all__ = [
    "BELOW_MARK",
    "AggregateRow",
    "EmptyLeaderboardError",
    "EnvSection",
    "Leaderboard",
    "LeaderboardError",
    "Row",
    "bootstrap_seed",
    "build_leaderboard",
    "one_run_per_seed",
    "reference_of",
    "resolve_suite",
    "scores_module",
    "suite_runs",
    "usable_j_star",
]

BASELINE = "ddpg"
WITHIN = 0.05  # "episodes to reach within 5% of J*"
#: the mark on the gap of a row with a run below the reference J* (explained in the notes)
BELOW_MARK = "†"


class LeaderboardError(ValueError):
    """No honest leaderboard can be built from these runs (the message says why)."""


class EmptyLeaderboardError(LeaderboardError):
    """The store has no runs of the suite asked for (or none at all)."""


@dataclass
class Row:
    """One leaderboard row (an algorithm, or a reference row with ``kind`` != 'algo')."""

    label: str
    kind: str  # "algo" | "model-based" | "zero" | "optimum"
    n_ok: int = 0
    n_failed: int = 0
    J_mean: float | None = None
    J_std: float | None = None
    J_mean_ci: tuple[float, float] | None = None  # 95% bootstrap CI of the mean
    J_iqm: float | None = None
    J_ci: tuple[float, float] | None = None
    gap: float | None = None  # of the IQM
    gap_ci: tuple[float, float] | None = None
    gap_mean: float | None = None
    gap_mean_ci: tuple[float, float] | None = None
    score: float | None = None
    poi: float | None = None  # P(improvement over ddpg) on this env (rliable)
    poi_ci: tuple[float, float] | None = None
    episodes_to_5pct: float | None = None
    n_reached: int = 0
    wall_time_s: float | None = None
    below_reference: bool = False  # a run of it is below the reference J* (issue 21): flagged
    # issue 43: the IQM over seeds of each run's mean gap over the card's evaluation start
    # states (extra["start_set"]); None where a run has none (older stores, cards without)
    start_gap: float | None = None
    start_gap_ci: tuple[float, float] | None = None
    start_upper_bounds: int = 0  # of the start states, how many J* are upper bounds
    # model-based rows (issue 42): the controller's mean compute per episode and per step
    compute_s_per_episode: float | None = None
    compute_s_per_step: float | None = None


@dataclass
class EnvSection:
    """The rows of one env, with the reference and the card versions the runs used."""

    env_id: str
    env_versions: list[int]
    card_hashes: list[str]
    J_zero: float
    J_star: float | None
    reference_status: str
    rows: list[Row]
    #: model-based references (kind "model-based"), apart from the learners' rows
    model_based: list[Row] = field(default_factory=list)


@dataclass
class AggregateRow:
    """Across-env statistics of one algorithm."""

    algo: str
    n_envs: int
    n_runs: int
    score_iqm: float | None = None
    score_ci: tuple[float, float] | None = None
    poi: float | None = None
    poi_ci: tuple[float, float] | None = None


@dataclass
class Leaderboard:
    """Everything a rendering needs; built by :func:`build_leaderboard`."""

    suite: str | None
    package_versions: list[str]
    git_commits: list[str]
    sections: list[EnvSection]
    aggregate: list[AggregateRow]
    notes: list[str] = field(default_factory=list)
    protocol: list[str] = field(default_factory=list)  # issue 19: bench/protocol.py


def _reference_row_label(ref: dict[str, Any]) -> str:
    # A card with only an upper bound never shows it as "the optimum".
    if ref.get("status") == "optimal":
        return "optimum J* (optimal)"
    return f"best known J ({ref.get('status')}: J* <= this)"


def scores_module() -> Any | None:
    try:
        from switched_marl.optimal import scores  # type: ignore[attr-defined]
    except ImportError:
        return None
    if not all(hasattr(scores, f) for f in ("optimality_gap", "normalized_score")):
        return None
    return scores


def reference_of(env_id: str) -> dict[str, Any]:
    from switched_marl.catalogue import load_system

    system = load_system(env_id)
    ref = dict(system.reference)
    ref.setdefault("status", "pending")
    ref["J_zero"] = system.zero_control_cost()
    return ref


def usable_j_star(ref: Mapping[str, Any]) -> float | None:
    if ref.get("status") in ("optimal", "upper_bound") and ref.get("J_star") is not None:
        return float(ref["J_star"])
    return None


def _first_within(curve: list[tuple[int, float]], j_star: float, scores: Any) -> int | None:
    for episode, j in curve:
        if j is not None and math.isfinite(j) and scores.optimality_gap(j, j_star) <= WITHIN:
            return episode
    return None


def _algo_row(
    algo: str, runs: list[RunRecord], j_star: float | None, j_zero: float, scores: Any, reps: int
) -> Row:
    ok = [r for r in runs if r.status == "ok" and r.final_J is not None]
    row = Row(label=algo, kind="algo", n_ok=len(ok), n_failed=len(runs) - len(ok))
    walls = [r.wall_time_s for r in runs]
    row.wall_time_s = float(np.mean(walls)) if walls else None
    if not ok:
        return row
    js = np.array([r.final_J for r in ok], dtype=np.float64)
    row.J_mean, row.J_std = float(js.mean()), float(js.std(ddof=1)) if len(js) > 1 else 0.0
    row.J_iqm, row.J_ci = iqm_ci(js, reps, seed=0)
    _, row.J_mean_ci = iqm_ci(js, reps, seed=0, stat="mean")
    if j_star is not None and scores is not None:

        def gap(j: float) -> float:
            return float(scores.optimality_gap(j, j_star))

        row.gap, row.gap_mean = gap(row.J_iqm), gap(row.J_mean)
        # the gap is increasing and affine in J: the CIs of J map to the gap's
        row.gap_ci = (gap(row.J_ci[0]), gap(row.J_ci[1]))
        row.gap_mean_ci = (gap(row.J_mean_ci[0]), gap(row.J_mean_ci[1]))
        row.score = float(scores.normalized_score(row.J_iqm, j_zero, j_star))
        reached = [e for e in (_first_within(r.curve, j_star, scores) for r in ok) if e is not None]
        row.n_reached = len(reached)
        row.episodes_to_5pct = float(np.median(reached)) if reached else None
    fill_start_gap(row, ok, reps)
    return row


MODEL_BASED = "model-based"  # the kind a model-based reference's runs are stored with


def _model_based_row(
    algo: str, runs: list[RunRecord], j_star: float | None, j_zero: float, scores: Any, reps: int
) -> Row:
    """The row of a model-based reference: J statistics as a learner's, and its compute."""
    row = _algo_row(algo, runs, j_star, j_zero, scores, reps)
    row.kind, row.episodes_to_5pct, row.n_reached = MODEL_BASED, None, 0
    fill_compute(row, runs)
    return row


def _model_based_rows(
    algos: list[str],
    env_runs: list[RunRecord],
    j_star: float | None,
    j_zero: float,
    scores: Any,
    reps: int,
    below: set[str],
) -> list[Row]:
    """The model-based rows of one env (``below``: the algorithms with a run below J*)."""
    rows = [
        _model_based_row(a, [r for r in env_runs if r.algo == a], j_star, j_zero, scores, reps)
        for a in algos
        if any(r.algo == a for r in env_runs)
    ]
    for row in rows:
        row.below_reference = row.label in below
    return rows


def _neg_j(runs: list[RunRecord]) -> dict[tuple[str, str], dict[int, float]]:
    """-J of the final policy per (env, algorithm) and seed, of the runs that did not fail."""
    neg_j: dict[tuple[str, str], dict[int, float]] = {}
    for r in runs:
        if r.status == "ok" and r.final_J is not None:
            neg_j.setdefault((r.env_id, r.algo), {})[r.seed] = -float(r.final_J)
    return neg_j


def _poi(
    neg_j: dict[tuple[str, str], dict[int, float]], algo: str, envs: list[str], reps: int
) -> tuple[float, tuple[float, float]] | None:
    """P(``algo`` improves over DDPG) on ``envs`` with its 95% CI (rliable), on the seeds
    both have on every env; None without such seeds."""
    pair_seeds = _common_seeds(neg_j, [algo, BASELINE], envs)
    if not pair_seeds:
        return None
    x = _matrix(neg_j, algo, envs, pair_seeds)
    y = _matrix(neg_j, BASELINE, envs, pair_seeds)
    return poi_ci(x, y, reps, seed=2)


def _matrix(
    by_cell: dict[tuple[str, str], dict[int, float]], algo: str, envs: list[str], seeds: list[int]
) -> np.ndarray:
    return np.array([[by_cell[(env, algo)][s] for env in envs] for s in seeds], dtype=np.float64)


def _common_seeds(
    by_cell: dict[tuple[str, str], dict[int, float]], algos: list[str], envs: list[str]
) -> list[int]:
    sets = [set(by_cell.get((env, a), {})) for env in envs for a in algos]
    return sorted(set.intersection(*sets)) if sets else []


def build_leaderboard(
    store: ResultsStore,
    suite: SuiteArg = None,
    *,
    references: Mapping[str, Mapping[str, Any]] | None = None,
    reps: int = 2000,
) -> Leaderboard:
    """Compute the leaderboard of ``suite`` (or of every run in the store).

    Args:
        store: the results store.
        suite: the suite (name, path or :class:`Suite`, reloaded from its file; see the
            module docstring); None takes every run. One run stands for each (env,
            algorithm, seed): the one with the current suite file's run key, else the
            latest (noted), so runs of an older configuration are never counted twice.

    Raises:
        SuiteError: the suite cannot be loaded.
        EmptyLeaderboardError: the store has no runs of it.
        references: per env id, ``J_zero``, ``J_star`` and ``status`` overriding the cards'
            (the default reads each card's reference and computes J_zero).
        reps: bootstrap replications (the CIs use a fixed random state, so a leaderboard
            is reproducible from its store).
    """
    with warnings.catch_warnings():
        # rliable passes random_state to arch, which calls it deprecated; the fixed
        # RandomState is what makes a leaderboard reproducible from its store.
        warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
        return _build(store, suite, references, reps)


def _ordered(found: Mapping[str, None], preferred: list[str]) -> list[str]:
    """``found`` (in first-seen order) with the names of ``preferred`` first, in its order."""
    return [n for n in preferred if n in found] + [n for n in found if n not in preferred]


def _build(
    store: ResultsStore,
    suite_arg: SuiteArg,
    references: Mapping[str, Mapping[str, Any]] | None,
    reps: int,
) -> Leaderboard:
    notes: list[str] = []
    loaded = resolve_suite(suite_arg)
    suite = None if loaded is None else loaded.name
    runs = suite_runs(store, loaded, notes)
    if not runs:
        where = "no runs" if suite is None else f"no runs of suite {suite!r}"
        raise EmptyLeaderboardError(f"{store.path}: {where} (run `switched-marl bench` first)")
    suites = sorted({r.suite for r in runs})
    if suite is None and len(suites) > 1:
        raise LeaderboardError(
            f"{store.path}: holds runs of {len(suites)} suites ({', '.join(suites)}), whose "
            "budgets and configurations differ: pass --suite NAME_OR_PATH"
        )
    scores = scores_module()
    if scores is None:
        notes.append("switched_marl.optimal.scores is not available: no gaps or scores.")
    from switched_marl.catalogue import env_ids

    env_order = _ordered(
        dict.fromkeys(r.env_id for r in runs), list(loaded.envs) if loaded else env_ids()
    )
    algo_order = _ordered(
        dict.fromkeys(r.algo for r in runs), list(loaded.algorithms) if loaded else []
    )
    # model-based references: rows of their own, outside every learner statistic
    model_based = {r.algo for r in runs if r.extra.get("kind") == MODEL_BASED}
    mb_order = [a for a in algo_order if a in model_based]
    algo_order = [a for a in algo_order if a not in model_based]
    sections = []
    j_stars: dict[str, float | None] = {}
    refs: dict[str, Mapping[str, Any]] = {}
    for env_id in env_order:
        ref = (
            dict(references[env_id])
            if references and env_id in references
            else reference_of(env_id)
        )
        refs[env_id] = ref
        env_runs = [r for r in runs if r.env_id == env_id]
        j_stars[env_id] = usable_j_star(ref)
        # --- issue 21 hook: a run below J* flags its row and is polished and explained
        below = _below_reference(
            env_id, env_runs, j_stars[env_id], references, str(store.path), notes
        )
        # --- end of the issue 21 hook
        orders = (algo_order, mb_order)
        sections.append(_env_section(env_id, env_runs, ref, orders, below, scores, reps))
        if len(sections[-1].card_hashes) > 1:
            notes.append(
                f"{env_id}: runs used {len(sections[-1].card_hashes)} different card files."
            )
    if any(row.below_reference for s in sections for row in s.rows + s.model_based):
        notes.append(
            f"{BELOW_MARK} on a gap: a run of that row has J below the reference J*, so the "
            "reference is an upper bound that run beats (or the run's evaluation is off); the "
            "notes above give each such run's polished J and the command that updates the card."
        )
    learners = [r for r in runs if r.algo not in model_based]
    aggregate = _aggregate(learners, env_order, algo_order, j_stars, refs, scores, reps, notes)
    return Leaderboard(
        suite=suite,
        package_versions=sorted({r.package_version for r in runs}),
        git_commits=sorted({r.git_commit for r in runs if r.git_commit}),
        sections=sections,
        aggregate=aggregate,
        notes=notes,
        protocol=protocol_block(runs, loaded),  # issue 19: the protocol block
    )


def _env_section(
    env_id: str,
    env_runs: list[RunRecord],
    ref: Mapping[str, Any],
    orders: tuple[list[str], list[str]],
    below: set[str],
    scores: Any,
    reps: int,
) -> EnvSection:
    """One env's section: the learners' rows (with P(improve over ddpg) on this env), the
    reference rows and the model-based rows (``orders``: learners, model-based)."""
    algo_order, mb_order = orders
    j_star, j_zero = usable_j_star(ref), float(ref["J_zero"])
    rows = [
        _algo_row(a, [r for r in env_runs if r.algo == a], j_star, j_zero, scores, reps)
        for a in algo_order
        if any(r.algo == a for r in env_runs)
    ]
    mb_rows = _model_based_rows(mb_order, env_runs, j_star, j_zero, scores, reps, below)
    neg_j = _neg_j([r for r in env_runs if r.algo not in mb_order])
    for row in rows:
        row.below_reference = row.label in below
        if row.label != BASELINE and any(r.algo == BASELINE for r in env_runs):
            row.poi, row.poi_ci = _poi(neg_j, row.label, [env_id], reps) or (None, None)
    rows += _reference_rows(ref, j_star, j_zero, scores)
    return EnvSection(
        env_id=env_id,
        env_versions=sorted({r.env_version for r in env_runs if r.env_version is not None}),
        card_hashes=sorted({r.env_card_hash for r in env_runs}),
        J_zero=j_zero,
        J_star=None if ref.get("J_star") is None else float(ref["J_star"]),
        reference_status=str(ref["status"]),
        rows=rows,
        model_based=mb_rows,
    )


def _reference_rows(
    ref: Mapping[str, Any], j_star: float | None, j_zero: float, scores: Any
) -> list[Row]:
    """The zero-control row and the optimum's (or best known J's) row of an env."""
    zero = Row(label="zero control", kind="zero", J_mean=j_zero, J_iqm=j_zero)
    if j_star is not None and scores is not None:
        zero.gap = float(scores.optimality_gap(j_zero, j_star))
        zero.score = float(scores.normalized_score(j_zero, j_zero, j_star))
    if ref.get("J_star") is None:
        return [zero, Row(label=_reference_row_label(dict(ref)), kind="optimum")]
    opt = Row(
        label=_reference_row_label(dict(ref)),
        kind="optimum",
        J_mean=float(ref["J_star"]),
        J_iqm=float(ref["J_star"]),
    )
    if j_star is not None and scores is not None:
        opt.gap = float(scores.optimality_gap(j_star, j_star))
        opt.score = float(scores.normalized_score(j_star, j_zero, j_star))
    return [zero, opt]


def _below_reference(
    env_id: str,
    env_runs: list[RunRecord],
    j_star: float | None,
    references: Mapping[str, Mapping[str, Any]] | None,
    store: str,
    notes: list[str],
) -> set[str]:
    """The algorithms with a run below ``j_star``, each such run noted: against the card's
    J*, polished (:func:`~switched_marl.optimal.incumbent.runs_beating_reference`)."""
    from switched_marl.optimal.incumbent import runs_beating_reference, runs_below_reference

    below = runs_below_reference(env_runs, j_star) if j_star is not None else []
    if not below:
        return set()
    if references and env_id in references:
        notes.append(
            f"{env_id}: {len(below)} runs have J below the J* given ({j_star:.8g}, not the "
            "card's): not polished."
        )
    else:
        from switched_marl.catalogue import load_system

        system = load_system(env_id)
        notes.extend(runs_beating_reference(system, below, store, env_id=env_id))
    return {r.algo for r in below}


def _aggregate(
    runs: list[RunRecord],
    envs: list[str],
    algos: list[str],
    j_stars: dict[str, float | None],
    refs: dict[str, Mapping[str, Any]],
    scores: Any,
    reps: int,
    notes: list[str],
) -> list[AggregateRow]:
    neg_j = _neg_j(runs)
    scored_envs = [e for e in envs if j_stars[e] is not None] if scores is not None else []
    if scores is not None and len(scored_envs) < len(envs):
        notes.append(
            "Aggregate normalised score over envs with a reference J*: "
            + (", ".join(scored_envs) if scored_envs else "none yet")
            + "."
        )
    out = []
    for algo in algos:
        row = AggregateRow(algo=algo, n_envs=0, n_runs=0)
        seeds = _common_seeds(neg_j, [algo], scored_envs) if scored_envs else []
        if seeds:
            m = _matrix(neg_j, algo, scored_envs, seeds)
            sc = np.empty_like(m)
            for j, env in enumerate(scored_envs):
                j_zero, j_star = float(refs[env]["J_zero"]), j_stars[env]
                sc[:, j] = [scores.normalized_score(-v, j_zero, j_star) for v in m[:, j]]
            row.n_envs, row.n_runs = len(scored_envs), sc.size
            row.score_iqm, row.score_ci = iqm_ci(sc, reps, seed=1)
        if algo != BASELINE and (BASELINE in algos):
            row.poi, row.poi_ci = _poi(neg_j, algo, envs, reps) or (None, None)
        out.append(row)
    if BASELINE not in algos:
        notes.append(f"No {BASELINE} runs: no probability of improvement over {BASELINE}.")
    return out
