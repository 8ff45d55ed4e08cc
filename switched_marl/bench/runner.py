"""The local runner: a suite's runs in a pool of worker processes, results into the store.

- Each run is a task for a process pool (``spawn`` context; by default a fresh process
  per task, so no state leaks from one task into the next). At most ``workers`` tasks are
  in flight at once, so an interruption loses at most those.
- Lockstep groups (default executor only): the pending seeds of one (env, algorithm,
  config) whose configuration supports it
  (:func:`switched_marl.training.lockstep.lockstep_unsupported`) form one task that
  trains them side by side in one process (:func:`switched_marl.bench.execute.
  execute_runs`, the same results per seed to floating-point tolerance, several times
  cheaper per run). The store still gets one row per seed; a crash of the group's
  process loses only that group, whose seeds are then retried one by one on the plain
  path; ``lockstep=False`` turns grouping off, an int caps the group size.
- A run that raises, diverges or returns a failed outcome is recorded as failed with its
  reason; a worker that dies (segfault, out of memory) breaks the pool: its in-flight runs
  are retried one at a time in their own pool, and the one that kills its process again is
  recorded as failed with reason ``worker_died``. The suite always goes on.
- Only this (parent) process writes the store, one transaction per finished run.
- Resumable: runs whose key is in the store are skipped (failed ones too, unless
  ``retry_failed``). Ctrl-C stops the workers and returns; SIGKILL loses only the in-flight
  runs, whose orphaned workers notice the dead parent and exit.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import multiprocessing
import os
import signal
import subprocess
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from switched_marl.bench.spec import RunOutcome, RunSpec
from switched_marl.bench.store import ResultsStore, RunProvenance
from switched_marl.machine import machine_summary

__all__ = [
    "Executor",
    "Recorder",
    "SuiteReport",
    "longest_first",
    "machine_summary",
    "make_tasks",
    "makespan",
    "plan_runs",
    "provenance",
    "run_specs",
]

Executor = Callable[[RunSpec], RunOutcome]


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

    @property
    def done(self) -> int:
        """Runs finished by this invocation (ok or failed)."""
        return self.ok + self.failed


def _git_commit() -> str | None:
    root = Path(__file__).resolve().parents[2]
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
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{sha}-dirty" if dirty else sha


def provenance() -> RunProvenance:
    """Package version, git commit (``-dirty`` when tracked files changed) and machine."""
    from switched_marl import __version__

    return RunProvenance(__version__, _git_commit(), machine_summary())


# -- the worker side ----------------------------------------------------------------------
def _watch_parent(parent: int) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(1)  # the runner is gone: nobody would store this run's result
        time.sleep(0.5)


def _worker_init(parent: int) -> None:
    # One thread per run: the pool provides the parallelism, and oversubscribed BLAS
    # threads slow every run down on a small machine.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    # Ctrl-C is the parent's to handle; it stops the workers itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()


def _run_task(executor: Executor, specs: list[RunSpec]) -> list[RunOutcome]:
    """A task in a worker: one run through ``executor``, or a lockstep group of seeds."""
    if len(specs) == 1:
        return [_run_one(executor, specs[0])]
    return _run_group(specs)


def _run_group(specs: list[RunSpec]) -> list[RunOutcome]:
    """Train ``specs`` in lockstep; any exception fails every run of the group."""
    from switched_marl.bench.execute import execute_runs

    start = time.perf_counter()
    try:
        outcomes = execute_runs(specs)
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


def _run_one(executor: Executor, spec: RunSpec) -> RunOutcome:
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


def _make_pool(workers: int, fresh: bool) -> ProcessPoolExecutor:
    ctx = multiprocessing.get_context("spawn")
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=ctx,
        initializer=_worker_init,
        initargs=(os.getpid(),),
        max_tasks_per_child=1 if fresh else None,
    )


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    # shutdown() alone waits for running tasks; terminate the workers so Ctrl-C is prompt.
    processes = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        with contextlib.suppress(Exception):
            proc.terminate()


class _Progress:
    """A rich progress display: the suite bar (done/total, failures, ETA) and a line per
    run in flight; silent when disabled."""

    def __init__(self, enabled: bool, total: int, skipped: int) -> None:
        self.enabled = enabled
        self._runs: dict[str, Any] = {}
        if not enabled:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            SpinnerColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._progress = Progress(
            SpinnerColumn(),
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("[red]{task.fields[failed]} failed"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
        )
        self._progress.start()
        self._suite = self._progress.add_task(
            f"suite ({skipped} already stored)", total=total, completed=skipped, failed=0
        )

    def started(self, spec: RunSpec) -> None:
        if self.enabled:
            self._runs[spec.label] = self._progress.add_task(
                f"  {spec.label}", total=None, failed=""
            )

    def finished(self, spec: RunSpec, failed: int) -> None:
        if self.enabled:
            task = self._runs.pop(spec.label, None)
            if task is not None:
                self._progress.remove_task(task)
            self._progress.update(self._suite, advance=1, failed=failed)

    def retracted(self, spec: RunSpec) -> None:
        """A run that left the pool unfinished (it is retried)."""
        if self.enabled:
            task = self._runs.pop(spec.label, None)
            if task is not None:
                self._progress.remove_task(task)

    def close(self) -> None:
        if self.enabled:
            self._progress.stop()


def plan_runs(
    store: ResultsStore, specs: list[RunSpec], retry_failed: bool
) -> tuple[list[RunSpec], SuiteReport]:
    """The specs still to run (not finished in ``store``) and a fresh report.

    Raises ``ValueError`` if two specs share a run key. Shared by every executor.
    """
    done_keys = store.finished_keys(include_failed=not retry_failed)
    keys = [s.key for s in specs]
    if len(set(keys)) != len(keys):
        raise ValueError("the specs contain the same run key twice")
    pending = [s for s in specs if s.key not in done_keys]
    return pending, SuiteReport(total=len(specs), skipped=len(specs) - len(pending))


class Recorder:
    """Writes each finished run to the store (the parent is its only writer) and keeps the
    report and the progress display up to date. Shared by every executor."""

    def __init__(
        self, store: ResultsStore, pending: list[RunSpec], report: SuiteReport, shown: Any
    ) -> None:
        self.store, self.report, self.shown = store, report, shown
        self.prov = provenance()
        self.cards = _card_info(s.env_id for s in pending)

    def __call__(
        self, spec: RunSpec, outcome: RunOutcome, machine: dict[str, Any] | None = None
    ) -> None:
        """Record ``outcome``; ``machine`` replaces this machine's summary (remote runs)."""
        card_hash, version = self.cards[spec.env_id]
        prov = self.prov
        if machine is not None:
            prov = RunProvenance(prov.package_version, prov.git_commit, machine)
        self.store.record(spec, outcome, prov, env_card_hash=card_hash, env_version=version)
        report = self.report
        if outcome.status == "ok":
            report.ok += 1
        else:
            report.failed += 1
            report.failures.append((spec.label, f"{outcome.reason}: {outcome.message[:200]}"))
        self.shown.finished(spec, report.failed)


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
    """
    group_key = None
    if executor is None:
        from switched_marl.bench.execute import execute_run, lockstep_group_key

        executor = execute_run
        if lockstep:
            group_key = lockstep_group_key
    if not isinstance(lockstep, bool) and int(lockstep) < 1:
        raise ValueError(f"lockstep must be a bool or a group size >= 1, got {lockstep!r}")
    max_group = None if isinstance(lockstep, bool) else int(lockstep)
    workers = max(1, workers or os.cpu_count() or 1)
    pending, report = plan_runs(store, specs, retry_failed)
    if not pending:
        return report
    shown = _Progress(progress, total=len(specs), skipped=report.skipped)
    record = Recorder(store, pending, report, shown)
    start = time.perf_counter()

    try:
        queue = list(reversed(longest_first(make_tasks(pending, group_key, max_group))))
        suspects: list[RunSpec] = []
        while queue or suspects:
            if suspects:
                # After a worker death: each suspect alone, so the culprit is identified.
                spec = suspects.pop()
                pool = _make_pool(1, fresh_process_per_run)
                try:
                    shown.started(spec)
                    outcome = pool.submit(_run_one, executor, spec).result()
                except BrokenProcessPool as exc:
                    outcome = RunOutcome.failed("worker_died", f"the worker process died: {exc}")
                finally:
                    _stop_pool(pool)
                record(spec, outcome)
                continue
            pool = _make_pool(workers, fresh_process_per_run)
            in_flight: dict[Future[list[RunOutcome]], list[RunSpec]] = {}
            try:
                while queue or in_flight:
                    while queue and len(in_flight) < workers:
                        task = queue.pop()
                        in_flight[pool.submit(_run_task, executor, task)] = task
                        for spec in task:
                            shown.started(spec)
                    finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        task = in_flight[fut]
                        try:
                            outcomes = fut.result()
                        except BrokenProcessPool:
                            raise  # the task stays in flight: its runs become suspects below
                        except Exception as exc:  # e.g. an outcome that would not pickle
                            failed = RunOutcome.failed("exception", f"{type(exc).__name__}: {exc}")
                            outcomes = [failed] * len(task)
                        del in_flight[fut]
                        for spec, outcome in zip(task, outcomes, strict=True):
                            record(spec, outcome)
            except BrokenProcessPool:
                # each run of the tasks in flight alone (a group's seeds on the plain path)
                suspects = [spec for task in in_flight.values() for spec in task]
                for spec in suspects:
                    shown.retracted(spec)
            finally:
                _stop_pool(pool)
    except KeyboardInterrupt:
        report.interrupted = True
    finally:
        shown.close()
        report.wall_time_s = time.perf_counter() - start
    return report
