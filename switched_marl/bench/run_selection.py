"""Which stored runs a leaderboard (and the plots, exports and statistics) reads: the
suite reloaded from its file, and one run per (env, algorithm, seed), so runs of an older
configuration are never counted twice."""

from __future__ import annotations

from pathlib import Path

from switched_marl.bench.store import ResultsStore, RunRecord
from switched_marl.bench.suite import Suite

SuiteArg = str | Path | Suite | None

__all__ = ["SuiteArg", "one_run_per_seed", "resolve_suite", "suite_runs"]


def resolve_suite(suite: SuiteArg) -> Suite | None:
    """``suite`` loaded from its file (a name or a path; a :class:`Suite` as it is), or None.

    Raises :class:`~switched_marl.bench.suite.SuiteError` when it cannot be loaded.
    """
    if suite is None or isinstance(suite, Suite):
        return suite
    from switched_marl.bench.suite import load_suite

    return load_suite(suite, algorithms=lambda name: None)


def suite_runs(
    store: ResultsStore, suite: SuiteArg, notes: list[str] | None = None
) -> list[RunRecord]:
    """The stored runs of ``suite`` (every run when None), one per seed
    (:func:`one_run_per_seed`); what the leaderboard, plots and exports read."""
    loaded = resolve_suite(suite)
    return one_run_per_seed(store.runs(None if loaded is None else loaded.name), loaded, notes)


def one_run_per_seed(
    runs: list[RunRecord], suite: SuiteArg, notes: list[str] | None = None
) -> list[RunRecord]:
    """One run per (suite, env, algorithm, seed), so a store that holds runs of an older
    configuration next to the current ones never counts a seed twice.

    With a suite (reloaded from its file, :func:`resolve_suite`), runs of an env, an
    algorithm or a seed that it does not have are left out; the run whose key is the
    current suite file's wins; without one, the latest stored run of that seed stands.
    ``notes`` (when given) says how many runs each rule left out or let stand.
    """
    loaded = resolve_suite(suite)
    keys = None if loaded is None else {spec.key for spec in loaded.runs()}
    cells: dict[tuple[str, str, str, int], list[RunRecord]] = {}
    outside = 0
    if keys is not None:
        in_suite = {key[:4] for key in keys}
    for r in runs:
        cell = (r.suite, r.env_id, r.algo, r.seed)
        if keys is not None and cell not in in_suite:
            outside += 1
            continue
        cells.setdefault(cell, []).append(r)
    chosen: list[RunRecord] = []
    older = dropped = 0
    for cell_runs in cells.values():
        current = [
            r
            for r in cell_runs
            if keys is not None and (r.suite, r.env_id, r.algo, r.seed, r.config_hash) in keys
        ]
        pick = max(current or cell_runs, key=lambda r: (r.finished_at, r.id))
        older += keys is not None and not current
        dropped += len(cell_runs) - 1
        chosen.append(pick)
    name = None if loaded is None else loaded.name
    if notes is not None and outside:
        notes.append(
            f"{outside} stored runs of suite {name!r} left out: their env, algorithm or seed "
            "is not in the current suite file."
        )
    if notes is not None and older:
        notes.append(
            f"{older} of {len(chosen)} runs are from an older configuration of suite "
            f"{name!r} (their run key is not the current suite file's); rerun the suite to "
            "replace them."
        )
    if notes is not None and keys is None:
        configs: dict[tuple[str, str, str], set[str]] = {}
        for r in chosen:
            configs.setdefault((r.suite, r.env_id, r.algo), set()).add(r.config_hash)
        mixed = [f"{env}/{algo}" for (_, env, algo), hashes in configs.items() if len(hashes) > 1]
        if mixed:
            notes.append(
                f"{', '.join(mixed)}: the seeds' runs come from more than one configuration "
                "(no suite given to tell the current one); pass --suite to count only its runs."
            )
    if notes is not None and dropped:
        notes.append(
            f"{dropped} stored runs left out: another run of the same (env, algorithm, seed) "
            "stands for it (the current configuration's, else the latest)."
        )
    chosen.sort(key=lambda r: r.id)
    return chosen
