"""The local runner: a suite's runs in a pool of worker processes, results into the store.

- Each run is a task for a pool of worker processes (:class:`~switched_marl.bench.workers.
  WorkerPool`, ``spawn`` context; by default a fresh process per task, so no state leaks
  from one task into the next). At most ``workers`` tasks are in flight at once, so an
  interruption loses at most those.
- Lockstep groups (default executor only): the pending seeds of one (env, algorithm,
  config) whose configuration supports it
  (a row-native algorithm: :func:`switched_marl.training.api.supports_lockstep`) form one task that
  trains them side by side in one process (:func:`switched_marl.bench.execute.
  execute_runs`, the same results per seed to floating-point tolerance, several times
  cheaper per run). The store still gets one row per seed; a crash of the group's
  process loses only that group, whose seeds are then retried one by one on the plain
  path; ``lockstep=False`` turns grouping off, an int caps the group size.
- A run that raises, diverges or returns a failed outcome is recorded as failed with its
  reason. A run whose worker dies (segfault, out of memory) is recorded as failed with
  reason ``worker_died`` (the pool knows which process ran which task, so no other run is
  disturbed). A run still going after its wall-clock timeout (:func:`task_timeout`;
  default :func:`default_timeout`, from its budget) has its worker killed and is recorded
  as failed with reason ``timeout``; a lockstep group that times out records each of its
  seeds so. The suite always goes on.
- Only this (parent) process writes the store, one transaction per finished run. Each run
  is claimed before it starts (:mod:`switched_marl.bench.claims`), so two ``bench``
  processes on one store split the runs instead of both training them.
- Resumable: runs whose key is in the store are skipped (failed ones too, unless
  ``retry_failed``). Ctrl-C stops the workers and returns; SIGKILL loses only the in-flight
  runs, whose orphaned workers notice the dead parent and exit.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import os
import subprocess
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from switched_marl.bench.claims import RunClaims
from switched_marl.bench.progress import Progress
from switched_marl.bench.spec import RunOutcome, RunSpec
from switched_marl.bench.store import DuplicateRunError, ResultsStore, RunProvenance
from switched_marl.bench.workers import TaskEvent, WorkerPool
from switched_marl.machine import machine_summary

__all__ = [
    "TIMEOUT_BASE_S",
    "TIMEOUT_S_PER_STEP",
    "Executor",
    "Progress",
    "Recorder",
    "SuiteReport",
    "checkpoint_dir",
    "default_timeout",
    "longest_first",
    "lost_outcomes",
    "machine_summary",
    "make_tasks",
    "makespan",
    "plan_runs",
    "provenance",
    "run_one",
    "run_specs",
    "run_task",
    "task_timeout",
]

#: An executor: the function that does one run (where it runs is the backend).
Executor = Callable[[RunSpec], RunOutcome]

#: The default timeout of a run (:func:`default_timeout`): a fixed allowance for start-up
#: and evaluation, plus about 5x the slowest env step measured in the committed stores
#: (0.01 s per env step, standard suite, MR-v0 DDPG).
TIMEOUT_BASE_S = 300.0
TIMEOUT_S_PER_STEP = 0.05


@dataclass
class SuiteReport:
    """What one invocation of the runner did."""

    total: int
    skipped: int
    ok: int = 0
    failed: int = 0
    interrupted: bool = False
    wall_time_s: float = 0.0
    failures: list[tuple[str, str]] = field(default_factory=list)
    claimed_elsewhere: int = 0  # runs left to another bench process on the same store

    @property
    def done(self) -> int:
        """Runs finished by this invocation (ok or failed)."""
        return self.ok + self.failed


# Tracked data that runs themselves write: a store being filled must not mark its runs dirty.
_DATA_PATHSPEC = (":(exclude)benchmarks/results", ":(exclude,glob)**/*.sqlite")


def _git_commit(root: Path | None = None) -> str | None:
    """HEAD of the checkout the package runs from, ``-dirty`` when a tracked file other than
    the stored results (``benchmarks/results/``, ``*.sqlite``) differs from it."""
    root = root or Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None
    try:
        sha = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no",
             "--", ".", *_DATA_PATHSPEC],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{sha}-dirty" if dirty else sha


def provenance() -> RunProvenance:
    """Package version, git commit (``-dirty`` when tracked code or config changed) and machine."""
    from switched_marl import __version__

    return RunProvenance(__version__, _git_commit(), machine_summary())


# -- the worker side ----------------------------------------------------------------------
def run_task(
    executor: Executor,
    specs: list[RunSpec],
    checkpoints: Path | None = None,
    seal_key: str | None = None,
) -> list[RunOutcome]:
    """A task in a worker: one run through ``executor``, or a lockstep group of seeds
    (with its training checkpoint in the folder ``checkpoints``, if given, sealed with
    the store's ``seal_key``: :mod:`~switched_marl.bench.seal`)."""
    if len(specs) == 1:
        return [run_one(executor, specs[0])]
    return _run_group(specs, checkpoints, seal_key)


def _run_group(
    specs: list[RunSpec], checkpoints: Path | None = None, seal_key: str | None = None
) -> list[RunOutcome]:
    """Train ``specs`` in lockstep; any exception fails every run of the group."""
    from switched_marl.bench.execute import execute_runs

    start = time.perf_counter()
    try:
        outcomes = execute_runs(specs, checkpoints=checkpoints, seal_key=seal_key)
        if len(outcomes) != len(specs) or not all(isinstance(o, RunOutcome) for o in outcomes):
            raise TypeError("execute_runs did not return one RunOutcome per spec")
    except Exception as exc:
        tail = "".join(traceback.format_exception(exc)[-6:])
        message = f"lockstep group: {type(exc).__name__}: {exc}\n{tail}"[-4000:]
        share = (time.perf_counter() - start) / len(specs)
        return [RunOutcome.failed("exception", message, share) for _ in specs]
    return outcomes


def make_tasks(
    pending: list[RunSpec],
    group_key: Callable[[RunSpec], Any] | None,
    max_group: int | None = None,
) -> list[list[RunSpec]]:
    """The pending runs as tasks: lockstep groups of the specs sharing a non-None
    ``group_key`` (at most ``max_group`` each), the others alone; in spec order (a group
    where its first spec is)."""
    if group_key is None:
        return [[spec] for spec in pending]
    tasks: list[list[RunSpec]] = []
    open_groups: dict[Any, list[RunSpec]] = {}
    for spec in pending:
        key = group_key(spec)
        if key is None:
            tasks.append([spec])
            continue
        group = open_groups.get(key)
        if group is None or (max_group is not None and len(group) >= max_group):
            group = open_groups[key] = []
            tasks.append(group)
        group.append(spec)
    return tasks


@functools.cache
def _horizon(env_id: str) -> int:
    """Steps per episode of ``env_id`` (1 for an id the catalogue does not know)."""
    from switched_marl.catalogue import load_system

    try:
        return int(load_system(env_id).horizon)
    except (KeyError, ValueError, FileNotFoundError):
        return 1


def _task_cost(task: list[RunSpec]) -> float:
    """Rough cost of a task: env steps of its runs (episodes x the env's horizon)."""
    return float(sum(spec.episodes * _horizon(spec.env_id) for spec in task))


def longest_first(tasks: list[list[RunSpec]]) -> list[list[RunSpec]]:
    """``tasks`` ordered by :func:`_task_cost`, largest first (stable among equals).

    Starting the long runs first lets the pool's workers finish together (the longest-
    processing-time rule), instead of one worker running the last long run alone.
    """
    costs = {id(t): _task_cost(t) for t in tasks}
    return sorted(tasks, key=lambda t: -costs[id(t)])


def makespan(durations: Sequence[float], workers: int) -> float:
    """Wall time of ``durations`` (one per task) on ``workers`` under the longest-first
    rule of :func:`longest_first`: each task, longest first, goes to the least-loaded
    worker. Used to turn measured task times into a suite's wall time."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers!r}")
    loads = [0.0] * workers
    for d in sorted(durations, reverse=True):
        loads[loads.index(min(loads))] += float(d)
    return max(loads)


def run_one(executor: Executor, spec: RunSpec) -> RunOutcome:
    """Run ``executor(spec)`` in a worker, turning any exception into a failed outcome."""
    start = time.perf_counter()
    try:
        outcome = executor(spec)
        if not isinstance(outcome, RunOutcome):
            raise TypeError(f"executor returned {type(outcome).__name__}, not RunOutcome")
    except Exception as exc:
        tail = "".join(traceback.format_exception(exc)[-6:])
        return RunOutcome.failed(
            "exception", f"{type(exc).__name__}: {exc}\n{tail}"[-4000:], time.perf_counter() - start
        )
    if not outcome.wall_time_s:
        outcome.wall_time_s = time.perf_counter() - start
    return outcome


# -- the parent side ----------------------------------------------------------------------
def _card_info(env_ids: Iterable[str]) -> dict[str, tuple[str, int | None]]:
    from switched_marl.catalogue import card_path, load_system

    info = {}
    for env_id in set(env_ids):
        digest = hashlib.sha256(card_path(env_id).read_bytes()).hexdigest()
        info[env_id] = (digest, load_system(env_id).version)
    return info


def plan_runs(
    store: ResultsStore, specs: list[RunSpec], retry_failed: bool
) -> tuple[list[RunSpec], SuiteReport]:
    """The specs still to run (not finished in ``store``) and a fresh report.

    Raises ``ValueError`` if two specs share a run key. Shared by every backend (local, Ray).
    """
    done_keys = store.finished_keys(include_failed=not retry_failed)
    keys = [s.key for s in specs]
    if len(set(keys)) != len(keys):
        raise ValueError("the specs contain the same run key twice")
    pending = [s for s in specs if s.key not in done_keys]
    return pending, SuiteReport(total=len(specs), skipped=len(specs) - len(pending))


class Recorder:
    """Writes each finished run to the store (the parent is its only writer), holds the
    claims of the runs in flight (:mod:`switched_marl.bench.claims`) and keeps the report
    and the progress display up to date. Shared by every backend (local, Ray)."""

    def __init__(
        self,
        store: ResultsStore,
        pending: list[RunSpec],
        report: SuiteReport,
        shown: Any,
        *,
        retry_failed: bool = False,
    ) -> None:
        self.store, self.report, self.shown = store, report, shown
        self.retry_failed = retry_failed
        self.prov = provenance()
        self.cards = _card_info(s.env_id for s in pending)
        self.claims = RunClaims(store.path)

    def take(self, task: list[RunSpec]) -> list[RunSpec]:
        """The runs of ``task`` this process may start now, claimed: a run another bench
        process has claimed, or has stored since this one planned, is left to it."""
        taken = []
        for spec in task:
            if not self.claims.claim(spec):
                self.report.claimed_elsewhere += 1
                self.shown.finished(spec, self.report.failed, "left to another bench process")
            elif self.store.has_run(spec.key, include_failed=not self.retry_failed):
                self.claims.release(spec)
                self.report.skipped += 1
                self.shown.finished(spec, self.report.failed, "already stored")
            else:
                taken.append(spec)
        return taken

    def release(self, spec: RunSpec) -> None:
        """Give up the claim of a run left pending (it was not started or not finished)."""
        self.claims.release(spec)

    def close(self) -> None:
        """Give every claim up."""
        self.claims.close()

    def __call__(
        self, spec: RunSpec, outcome: RunOutcome, machine: dict[str, Any] | None = None
    ) -> None:
        """Record ``outcome``; ``machine`` replaces this machine's summary (remote runs)."""
        card_hash, version = self.cards[spec.env_id]
        prov = self.prov
        if machine is not None:
            prov = RunProvenance(prov.package_version, prov.git_commit, machine)
        report = self.report
        try:
            self.store.record(spec, outcome, prov, env_card_hash=card_hash, env_version=version)
        except DuplicateRunError:  # a process that does not claim stored it meanwhile
            report.skipped += 1
            self.shown.finished(spec, report.failed, "stored by another process")
            return
        finally:
            self.claims.release(spec)
        if outcome.status == "ok":
            report.ok += 1
            j = "?" if outcome.final_J is None else f"{outcome.final_J:.6g}"
            result = f"ok, J = {j}, {outcome.wall_time_s:.1f} s"
        else:
            report.failed += 1
            report.failures.append((spec.label, f"{outcome.reason}: {outcome.message[:200]}"))
            result = f"failed ({outcome.reason})"
        self.shown.finished(spec, report.failed, result)


def checkpoint_dir(store: Path) -> Path:
    """Where the lockstep groups of ``store``'s runs keep their training checkpoints
    (``<store>.checkpoints/``; each file is deleted when its group ends)."""
    return store.with_name(f"{store.name}.checkpoints")


def default_timeout(spec: RunSpec) -> float:
    """The wall-clock limit of a run when none is given: :data:`TIMEOUT_BASE_S` plus
    :data:`TIMEOUT_S_PER_STEP` per env step of its budget (episodes x the env's horizon),
    at most ``MAX_TIMEOUT_S`` (:mod:`switched_marl.limits`)."""
    from switched_marl.limits import limit

    by_budget = TIMEOUT_BASE_S + TIMEOUT_S_PER_STEP * spec.episodes * _horizon(spec.env_id)
    return min(by_budget, float(limit("MAX_TIMEOUT_S")))


def task_timeout(task: list[RunSpec], timeout_s: float | None) -> float | None:
    """A task's wall-clock limit: ``timeout_s`` per run (``None``: :func:`default_timeout`;
    0: none), summed over the seeds of a lockstep group."""
    if timeout_s is not None and timeout_s <= 0:
        return None
    return float(sum(default_timeout(s) if timeout_s is None else timeout_s for s in task))


def lost_outcomes(kind: str, value: Any, task: list[RunSpec]) -> list[RunOutcome]:
    """The failed outcomes of a task that returned none: ``timeout`` (``value``: its limit
    in s), ``died`` (exit code) or ``error`` (message)."""
    if kind == "timeout":
        message = (
            f"no result within the run's timeout of {value:g} s, so its worker was ended "
            "(raise it with the suite's 'timeout' field or --timeout SECONDS; 0 = none)"
        )
        share = float(value) / len(task)
        return [RunOutcome.failed("timeout", message, share) for _ in task]
    if kind == "died":
        message = f"the worker process died (exit code {value})"
        return [RunOutcome.failed("worker_died", message) for _ in task]
    return [RunOutcome.failed("exception", str(value)) for _ in task]


def _executor_and_grouping(
    executor: Executor | None, lockstep: bool | int
) -> tuple[Executor, Callable[[RunSpec], Any] | None, int | None]:
    """The executor to run (the built-in training by default), the lockstep grouping key
    (built-in training with lockstep only) and the most seeds per group (None: no cap)."""
    group_key = None
    if executor is None:
        from switched_marl.bench.execute import execute_run, lockstep_group_key

        executor = execute_run
        if lockstep:
            group_key = lockstep_group_key
    if not isinstance(lockstep, bool) and int(lockstep) < 1:
        raise ValueError(f"lockstep must be a bool or a group size >= 1, got {lockstep!r}")
    max_group = None if isinstance(lockstep, bool) else int(lockstep)
    return executor, group_key, max_group


def _task_ended(
    event: TaskEvent,
    task: list[RunSpec],
    queue: list[list[RunSpec]],
    record: Recorder,
    shown: Progress,
) -> None:
    """Store the outcomes of an ended task (failed ones for a task that returned none); a
    lockstep group whose process died goes back on ``queue`` as one task per seed."""
    if event.kind == "died" and len(task) > 1:
        # a lockstep group's process died: each seed again alone (one process per run)
        for spec in task:
            shown.retracted(spec)
            queue.append([spec])
        return
    outcomes = event.value if event.kind == "done" else None
    if not (
        isinstance(outcomes, list)
        and len(outcomes) == len(task)
        and all(isinstance(o, RunOutcome) for o in outcomes)
    ):
        outcomes = lost_outcomes(event.kind, event.value, task)
    for spec, outcome in zip(task, outcomes, strict=True):
        record(spec, outcome)


def run_specs(
    specs: list[RunSpec],
    store: ResultsStore,
    *,
    executor: Executor | None = None,
    workers: int | None = None,
    retry_failed: bool = False,
    fresh_process_per_run: bool = True,
    progress: bool = True,
    lockstep: bool | int = True,
    timeout_s: float | None = None,
) -> SuiteReport:
    """Run every spec not yet in ``store``; returns what this invocation did.

    Args:
        specs: the runs (e.g. ``suite.runs()``).
        store: the results store (this process is its only writer).
        executor: a picklable module-level callable ``RunSpec -> RunOutcome``; default
            :func:`switched_marl.bench.execute.execute_run`.
        workers: processes in the pool (default: the number of cores).
        retry_failed: redo runs stored as failed (their rows are replaced).
        fresh_process_per_run: one process per task (isolation; costs an interpreter
            start per task).
        progress: show the rich progress display.
        lockstep: with the default executor, train the pending seeds of each (env,
            algorithm, config) that supports it as one lockstep task (module docstring);
            an int caps the seeds per task; False runs every seed alone. Ignored with a
            custom executor.
        timeout_s: wall-clock limit per run in seconds (``None``: :func:`default_timeout`
            from its budget; 0: none). A run past it is recorded failed (``timeout``).
    """
    executor, group_key, max_group = _executor_and_grouping(executor, lockstep)
    workers = max(1, workers or os.cpu_count() or 1)
    # a lockstep group's training state, so a killed benchmark resumes it mid-run
    checkpoints = checkpoint_dir(store.path)
    pending, report = plan_runs(store, specs, retry_failed)
    if not pending:
        return report
    seal_key = store.checkpoint_key()
    shown = Progress(progress, total=len(specs), skipped=report.skipped)
    record = Recorder(store, pending, report, shown, retry_failed=retry_failed)
    start = time.perf_counter()
    pool = WorkerPool(workers, fresh=fresh_process_per_run)
    tasks: dict[int, list[RunSpec]] = {}
    try:
        queue = list(reversed(longest_first(make_tasks(pending, group_key, max_group))))
        ids = itertools.count()
        while queue or pool.in_flight:
            while queue and pool.has_capacity():
                task = record.take(queue.pop())
                if not task:
                    continue
                task_id = next(ids)
                tasks[task_id] = task
                args = (executor, task, checkpoints, seal_key)
                pool.submit(task_id, run_task, args, task_timeout(task, timeout_s))
                for spec in task:
                    shown.started(spec)
            for event in pool.wait():
                _task_ended(event, tasks.pop(event.task_id), queue, record, shown)
    except KeyboardInterrupt:
        report.interrupted = True
    finally:
        pool.close()
        for task in tasks.values():
            for spec in task:
                record.release(spec)
        record.close()
        shown.close()
        report.wall_time_s = time.perf_counter() - start
    return report
