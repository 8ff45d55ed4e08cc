"""One tuning study per (algorithm, env): Optuna's TPE sampler (maximising the objective),
a median pruner over the evaluation checkpoints of a trial's seeds (trained side by side as
one lockstep group), and RDB storage on SQLite (resumable).

The budget (:class:`Budget`: trials, seeds per trial, episodes per trial) is fixed when a
study is created and must be the same for every algorithm compared (docs/protocol.md).
A killed study resumes from its storage: finished trials are kept, a trial that was running
when the process died is marked failed and enqueued again with the same parameters, and
the sampler is reseeded with the number of stored trials, so no trial is lost or repeated.
One process per study (a lock file next to the storage enforces it).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import math
import statistics
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from switched_marl.tune.score import TUNING_SCORE, tuning_score
from switched_marl.tune.space import SearchSpace, load_search_space, search_space_path
from switched_marl.tune.trainer import TrialConfig, train_trials

__all__ = [
    "OBJECTIVES",
    "TUNING_SEED_BASE",
    "Budget",
    "StudyReport",
    "TuneError",
    "check_seeds_disjoint",
    "check_storage",
    "run_study",
    "study_name",
    "tuning_score",
    "tuning_seeds",
]

#: The first tuning seed; evaluation seeds are 0..n-1 (suites), so tuning starts far above.
TUNING_SEED_BASE = 1000
#: How a trial's per-seed scores become its objective value.
OBJECTIVES = ("mean", "iqm")
#: Lowest score a run counts with (a diverged run, or one with J above twice J_zero).
SCORE_FLOOR = -1.0

#: The fraction of a trial's episodes before which it is never pruned (rl-baselines3-zoo's
#: rule: no pruning in the first third of the evaluations), so that a configuration that
#: learns slowly but ends well is not cut on its first, noisiest checkpoint.
PRUNE_WARMUP = 1 / 3


class TuneError(ValueError):
    """A study that cannot run as asked (overlapping seeds, a changed budget, ...)."""


@dataclass(frozen=True)
class Budget:
    """A study's budget, the same for every algorithm compared."""

    trials: int
    seeds_per_trial: int
    episodes_per_trial: int

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise TuneError(f"budget field {name!r} = {value!r}: must be an integer >= 1")


@dataclass
class StudyReport:
    """What :func:`run_study` did: trials run (this call and in all), the best so far."""

    study: str
    storage: str
    trials_run: int
    trials_this_call: int
    budget: Budget
    best_value: float | None
    best_trial: int | None
    preset: Path | None
    wall_s: float


def tuning_seeds(budget: Budget, base: int = TUNING_SEED_BASE) -> list[int]:
    """The tuning seeds of a study: ``base .. base + seeds_per_trial - 1``."""
    return list(range(base, base + budget.seeds_per_trial))


def check_seeds_disjoint(seeds: Sequence[int], suites: Sequence[str] | None = None) -> None:
    """Raise :class:`TuneError` if a tuning seed is an evaluation seed of a suite (every
    suite in ``benchmarks/suites/`` when ``suites`` is None)."""
    from switched_marl.bench.suite import load_suite, suites_dir

    names = (
        list(suites) if suites is not None else sorted(p.stem for p in suites_dir().glob("*.toml"))
    )
    for name in names:
        suite = load_suite(name, algorithms=lambda _name: None)
        overlap = sorted(set(seeds) & set(suite.seeds))
        if overlap:
            raise TuneError(
                f"tuning seeds {overlap} are evaluation seeds of suite {name!r} "
                f"({suite.path}); tune on seeds >= {TUNING_SEED_BASE}"
            )


def study_name(algo: str, env_id: str, budget: Budget) -> str:
    """The study's name in the storage: algorithm, env and budget."""
    b = budget
    return f"{algo}-{env_id}-t{b.trials}-s{b.seeds_per_trial}-e{b.episodes_per_trial}"


def aggregate(scores: Sequence[float | None], objective: str) -> float:
    """A trial's objective: the mean or (rliable) IQM of its seeds' scores, each floored at
    :data:`SCORE_FLOOR` (a missing or non-finite score counts as the floor)."""
    values = [
        max(SCORE_FLOOR, s) if s is not None and math.isfinite(s) else SCORE_FLOOR for s in scores
    ]
    if objective == "mean":
        return float(statistics.fmean(values))
    if objective == "iqm":
        import numpy as np
        from rliable import metrics

        return float(metrics.aggregate_iqm(np.asarray(values)[:, None]))
    raise TuneError(f"objective must be one of {OBJECTIVES}, got {objective!r}")


@contextlib.contextmanager
def _one_process(storage: Path) -> Iterator[None]:
    lock = storage.with_name(storage.name + ".lock")
    with open(lock, "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise TuneError(f"{storage}: another process is running a study on it") from None
        yield


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(d, default=list))


def paper_start(
    algo: str, env_id: str, space: SearchSpace, config_class: type
) -> dict[str, Any] | None:
    """The Optuna params of the algorithm's `paper` preset on ``env_id`` (its Table I
    column and the dataclass defaults), enqueued as every study's first trial; None if a
    value lies outside the space."""
    from switched_marl.algorithms.presets import default_preset_path, resolve

    preset = default_preset_path(algo)
    config, train_cfg = resolve(config_class, env_id, preset)
    params: dict[str, Any] = {}
    for p in space.params:
        value = getattr(train_cfg if p.target == "train" else config, p.name)
        if p.unit == "J_zero":
            value = 1.0 if value == 0 else None  # 0 = the automatic rule, 1 x J_zero
        found = None if value is None else p.optuna_params(value)
        if found is None:
            return None
        params.update(found)
    return params


class _CheckpointReporter:
    """The loop's callback of one trial: at each evaluation checkpoint, the objective over
    the trial's seeds evaluated so far (each seed's latest score; a seed stopped early keeps
    its last) is reported to the trial, and, if ``prune``, Optuna's pruner decides for every
    seed. Seeds trained side by side are all evaluated at a checkpoint before it is
    reported; trained one by one (no lockstep), a checkpoint is decided on the seeds that
    reached it first, and a pruned trial's later seeds do not train."""

    def __init__(self, trial: Any, objective: str, prune: bool, j_zero: float) -> None:
        from switched_marl.training import Callbacks

        reporter = self

        class Hooks(Callbacks):
            def on_evaluated(self, slot: int, row: dict[str, Any]) -> None:
                reporter.latest[slot] = tuning_score(row.get("J"), j_zero)
                # (None: a non-finite J, counted as the floor)

            def stop_slot(self, slot: int, row: dict[str, Any]) -> bool:
                return reporter.decide(int(row["episode"]))

            def state(self) -> Any:
                return {
                    "latest": reporter.latest,
                    "decided": reporter.decided,
                    "reported": reporter.reported,
                }

            def load_state(self, state: Any) -> None:
                reporter.restore(state)

        self.trial, self.objective, self.prune = trial, objective, prune
        self.latest: dict[int, float | None] = {}
        self.decided: dict[int, bool] = {}
        #: the value reported at each checkpoint (episode -> objective)
        self.reported: dict[int, float] = {}
        self.callbacks = Hooks()

    def decide(self, episode: int) -> bool:
        """Report the checkpoint once (every seed has been evaluated at it), then prune?"""
        if episode not in self.decided:
            value = aggregate(list(self.latest.values()), self.objective)
            self.trial.report(value, episode)
            self.reported[episode] = value
            self.decided[episode] = self.prune and bool(self.trial.should_prune())
        return self.decided[episode]

    def restore(self, state: dict[str, Any]) -> None:
        """The trial resumed from a training checkpoint (a rerun of a killed trial, with its
        parameters): its earlier checkpoints are reported to this trial as they were."""
        self.latest, self.decided = dict(state["latest"]), dict(state["decided"])
        self.reported = dict(state["reported"])
        for episode, value in sorted(self.reported.items()):
            self.trial.report(value, episode)


def trial_checkpoint(storage: Path, study: str, overrides: Any, train: Any) -> Path:
    """The training checkpoint of a trial with these parameters: a killed trial, tried
    again with its parameters, resumes from it (``<storage>.checkpoints/``)."""
    from switched_marl.bench.spec import canonical_json

    digest = hashlib.sha256(
        canonical_json([study, _jsonable(overrides), _jsonable(train)]).encode()
    ).hexdigest()[:16]
    return storage.with_name(f"{storage.name}.checkpoints") / f"{digest}.pt"


def _seal_key(rdb: Any, name: str) -> str:
    """The study's secret sealing its trials' checkpoints (:mod:`switched_marl.bench.seal`),
    kept as a system attribute (not in the user attributes a summary publishes)."""
    from switched_marl.bench.seal import new_key

    study_id = rdb.get_study_id_from_name(name)
    key = rdb.get_study_system_attrs(study_id).get("checkpoint_key")
    if not isinstance(key, str):
        key = new_key()
        rdb.set_study_system_attr(study_id, "checkpoint_key", key)
    return key


def check_storage(path: Path) -> None:
    """Raise ``ValueError`` naming ``path`` if it is not an Optuna storage, before Optuna
    opens it (Optuna creates its tables in any SQLite file, a bench store included)."""
    import sqlite3

    try:
        with contextlib.closing(sqlite3.connect(f"file:{path.resolve()}?mode=ro", uri=True)) as db:
            tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except sqlite3.DatabaseError as exc:
        raise ValueError(f"{path}: not an Optuna storage ({exc})") from None
    missing = sorted({"studies", "trials", "version_info"} - tables)
    if missing:
        raise ValueError(f"{path}: not an Optuna storage (no table {', '.join(missing)})")


def _replaced_message(storage: Path) -> str:
    """The error when the storage file was replaced or removed while the study ran."""
    from switched_marl.bench.store import REPLACED

    return (
        f"{storage}: {REPLACED}, and the running trial stopped unrecorded. The trials "
        "finished before are in whatever file is at that path now: rerun the same command "
        "to go on (a trial left running is tried again with its parameters)"
    )


def _requeue_stale(study: Any, storage: Any) -> int:
    """Mark trials left running by a killed process failed, and enqueue their params."""
    from optuna.trial import TrialState

    stale = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    study_id = storage.get_study_id_from_name(study.study_name)
    for t in stale:
        trial_id = storage.get_trial_id_from_study_id_trial_number(study_id, t.number)
        storage.set_trial_state_values(trial_id, TrialState.FAIL)
        study.enqueue_trial(dict(t.params), user_attrs={"retry_of": t.number})
    return len(stale)


def run_study(
    env_id: str,
    algo: str,
    budget: Budget,
    storage: str | Path,
    *,
    space: str | Path | None = None,
    objective: str = "mean",
    max_trials: int | None = None,
    max_hours: float | None = None,
    sampler_seed: int = 0,
    evaluations: int = 5,
    prune: bool = True,
    preset_out: str | Path | None = None,
    seed_base: int = TUNING_SEED_BASE,
) -> StudyReport:
    """Run (or resume) the study of ``algo`` on ``env_id`` until ``budget.trials`` trials
    have finished, or ``max_trials`` more in this call, or no new trial starts after
    ``max_hours`` (a resumable piece); then write the best configuration so far as a tuned
    preset (``preset_out``, if given)."""
    import optuna
    from optuna.trial import TrialState

    from switched_marl.catalogue import load_system

    _check_study_arguments(objective, max_trials, max_hours)
    space_path = Path(space) if space is not None else search_space_path(algo)
    search, config_class = _checked_search(space_path, algo)
    seeds = tuning_seeds(budget, seed_base)
    check_seeds_disjoint(seeds)
    j_zero = float(load_system(env_id).zero_control_cost())
    storage = _prepared_storage(Path(storage))
    name = study_name(algo, env_id, budget)
    episodes = budget.episodes_per_trial
    warmup = math.ceil(episodes * PRUNE_WARMUP)
    attrs = {"env": env_id, "algorithm": algo, "budget": asdict(budget), "tuning_seeds": seeds}
    attrs |= _method_attrs(objective, evaluations, prune, warmup, space_path, search.path)
    finished_states = (TrialState.COMPLETE, TrialState.PRUNED)
    start = time.perf_counter()
    with _one_process(storage), warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        rdb = optuna.storages.RDBStorage(f"sqlite:///{storage.resolve()}")
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        study, seal_key = _open_study(rdb, name, storage, attrs, sampler_seed, prune, warmup)
        _requeue_stale(study, rdb)
        if not study.get_trials(deepcopy=False):  # a new study starts at the paper preset
            _enqueue_paper_start(study, algo, env_id, search, config_class)
        trial = _TrialRun(
            env_id, algo, search, j_zero, objective, prune, seeds, episodes,
            max(1, episodes // evaluations), storage, name, seal_key,
        )  # fmt: skip
        done = len(study.get_trials(deepcopy=False, states=finished_states))
        todo = max(0, budget.trials - done)
        todo = todo if max_trials is None else min(todo, max_trials)
        if todo:
            _optimize(study, trial, todo, max_hours, storage)
        trials_run = len(study.get_trials(deepcopy=False, states=finished_states))
        best = _best_complete(study)
        written = None
        if best is not None and preset_out is not None:
            written = _write_best_preset(
                preset_out, best, algo, env_id, budget, attrs, trials_run, sampler_seed, storage
            )
    return StudyReport(
        study=name,
        storage=str(storage),
        trials_run=trials_run,
        trials_this_call=trials_run - done,
        budget=budget,
        best_value=None if best is None else float(best.value),
        best_trial=None if best is None else best.number,
        preset=written,
        wall_s=round(time.perf_counter() - start, 1),
    )


def _checked_search(space_path: Path, algo: str) -> tuple[Any, type]:
    """The search space in ``space_path``, checked against ``algo``'s config fields, and
    that config class."""
    from switched_marl.algorithms.base import TrainConfig
    from switched_marl.algorithms.registry import get_algorithm

    search = load_search_space(space_path)
    cls = get_algorithm(algo)
    search.check_fields(cls.config_class, TrainConfig)
    return search, cls.config_class


def _enqueue_paper_start(
    study: Any, algo: str, env_id: str, search: Any, config_class: type
) -> None:
    """Queue the paper preset's point as the first trial (where the space holds it)."""
    first = paper_start(algo, env_id, search, config_class)
    if first is not None:
        study.enqueue_trial(first, user_attrs={"start": "paper preset"})


def _best_complete(study: Any) -> Any | None:
    """The complete trial with the highest value so far (None before any)."""
    from optuna.trial import TrialState

    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    return max(complete, key=lambda t: t.value) if complete else None


def _prepared_storage(storage: Path) -> Path:
    """``storage``, checked to be an Optuna storage of its own (or new), its folder made."""
    if storage.exists() and (not storage.is_file() or storage.stat().st_size > 0):
        try:
            check_storage(storage)
        except ValueError as exc:
            raise TuneError(f"{exc}; give the study its own file") from None
    storage.parent.mkdir(parents=True, exist_ok=True)
    return storage


def _method_attrs(
    objective: str, evaluations: int, prune: bool, warmup: int, space: Path, space_file: Path
) -> dict[str, Any]:
    """The study's attributes that say how it scores, prunes and searches."""
    pruner = (
        f"MedianPruner(n_startup_trials=5, n_warmup_steps={warmup}) on the "
        f"{objective} of the trial's seeds at each evaluation"
    )
    return {
        "objective": objective,
        "score": TUNING_SCORE,
        "evaluations": evaluations,
        "prune": prune,
        "pruner": pruner if prune else "none",
        "search_space": space.name,
        "search_space_sha256": _sha256(space_file),
    }


def _check_study_arguments(objective: str, max_trials: int | None, max_hours: float | None) -> None:
    """Raise :class:`TuneError` for an unknown objective or a negative or infinite limit."""
    if objective not in OBJECTIVES:
        raise TuneError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    if max_trials is not None and max_trials < 0:
        raise TuneError(
            f"max_trials must be >= 0 (0: only resume and write the preset), got {max_trials}"
        )
    if max_hours is not None and not (max_hours >= 0 and math.isfinite(max_hours)):
        raise TuneError(f"max_hours must be a finite number >= 0, got {max_hours}")


def _open_study(
    rdb: Any,
    name: str,
    storage: Path,
    attrs: dict[str, Any],
    sampler_seed: int,
    prune: bool,
    warmup: int,
) -> tuple[Any, Any]:
    """The study ``name`` in ``rdb`` (created with ``attrs``, or checked against them)
    with its sampler and pruner, and the key that seals its trials' checkpoints."""
    import optuna

    study = optuna.create_study(
        study_name=name, storage=rdb, load_if_exists=True, direction="maximize"
    )
    if study.direction != optuna.study.StudyDirection.MAXIMIZE:
        raise TuneError(
            f"{storage}: study {name!r} minimises its objective (made by an older "
            "switched-marl); a score is maximised: remove the study or use another storage"
        )
    stored = study.user_attrs
    if not stored:
        for key, value in attrs.items():
            study.set_user_attr(key, value)
    elif {k: stored.get(k) for k in attrs} != _jsonable(attrs):
        diff = sorted(k for k in attrs if stored.get(k) != _jsonable(attrs)[k])
        raise TuneError(f"{storage}: study {name!r} was created with other {', '.join(diff)}")
    seal_key = _seal_key(rdb, name)
    n_stored = len(study.get_trials(deepcopy=False))
    study = optuna.load_study(
        study_name=name,
        storage=rdb,
        # reseeded by the number of stored trials, so a resumed piece draws new points
        sampler=optuna.samplers.TPESampler(seed=sampler_seed + n_stored, multivariate=True),
        pruner=optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=warmup)
        if prune
        else optuna.pruners.NopPruner(),
    )
    return study, seal_key


@dataclass(frozen=True)
class _TrialRun:
    """The objective of one trial: train its sampled configuration on the tuning seeds,
    record what it did on the trial, and return the aggregate of the seeds' scores."""

    env_id: str
    algo: str
    search: Any
    j_zero: float
    objective: str
    prune: bool
    seeds: list[int]
    episodes: int
    eval_every: int
    storage: Path
    name: str
    seal_key: Any

    def __call__(self, trial: Any) -> float:
        import optuna

        from switched_marl.machine import machine_summary

        overrides, train = self.search.sample(trial, self.j_zero)
        config = TrialConfig(overrides, train)
        trial.set_user_attr("overrides", _jsonable(overrides))
        trial.set_user_attr("machine", machine_summary())
        trial.set_user_attr("train", _jsonable(train))
        reporter = _CheckpointReporter(trial, self.objective, self.prune, self.j_zero)
        runs = train_trials(
            self.env_id,
            self.algo,
            [config],
            self.seeds,
            self.episodes,
            eval_every=self.eval_every,
            callbacks=reporter.callbacks,
            checkpoint=trial_checkpoint(self.storage, self.name, overrides, train),
            seal_key=self.seal_key,
        )[0]
        trial.set_user_attr("scores", [r.score for r in runs])
        trial.set_user_attr("J", [r.J for r in runs])
        trial.set_user_attr("status", [r.status for r in runs])
        trial.set_user_attr("wall_s", round(sum(r.wall_s for r in runs), 1))
        if any(r.status == "pruned" for r in runs):
            raise optuna.TrialPruned()
        return aggregate([r.score for r in runs], self.objective)


def _optimize(
    study: Any, trial: _TrialRun, todo: int, max_hours: float | None, storage: Path
) -> None:
    """Run ``todo`` more trials (no new one after ``max_hours``); a storage file replaced
    under the study is a :class:`TuneError` that says so."""
    from switched_marl.bench.store import file_identity

    timeout = None if max_hours is None else max_hours * 3600.0
    opened = file_identity(storage)
    try:
        study.optimize(trial, n_trials=todo, timeout=timeout)
    except Exception as exc:
        if file_identity(storage) != opened:
            raise TuneError(_replaced_message(storage)) from exc
        raise


def _write_best_preset(
    preset_out: str | Path,
    best: Any,
    algo: str,
    env_id: str,
    budget: Budget,
    attrs: dict[str, Any],
    trials_run: int,
    sampler_seed: int,
    storage: Path,
) -> Path:
    """The tuned preset of the best complete trial so far, with the study's provenance."""
    import optuna

    from switched_marl.tune.preset import write_tuned_preset

    provenance = {
        "study": study_name(algo, env_id, budget),
        "storage": storage.name,
        "trials_run": trials_run,
        "complete": trials_run >= budget.trials,
        "best_trial": best.number,
        "best_value": float(best.value),
        "objective": f"{attrs['objective']} of {TUNING_SCORE} of the final deterministic policy",
        "budget": asdict(budget),
        "tuning_seeds": attrs["tuning_seeds"],
        "search_space": attrs["search_space"],
        "search_space_sha256": attrs["search_space_sha256"],
        "sampler": f"optuna TPESampler(multivariate, seed {sampler_seed} + trials stored)",
        "pruner": attrs["pruner"],
        "optuna": optuna.__version__,
    }
    return write_tuned_preset(
        preset_out, algo, env_id, best.user_attrs["overrides"], best.user_attrs["train"], provenance
    )
