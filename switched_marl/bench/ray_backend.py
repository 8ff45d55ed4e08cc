"""The Ray backend: a suite's runs as Ray tasks on a cluster, results into the same store.

``switched-marl bench --suite NAME --backend ray [--address ADDR]`` runs here instead of in
the local process pool. (Words: the *backend* is where runs execute, ``local`` or ``ray``;
the *executor* is the function that does one run, ``RunSpec -> RunOutcome``.) What stays the same as the local runner
(:mod:`switched_marl.bench.runner`):

- the run function (``execute_run`` or a ``MODULE:FUNCTION`` executor), called through the
  same wrapper, so an exception or a divergence becomes a failed outcome with its reason;
- only this (driver) process writes the store, one transaction per finished run, so the
  leaderboard, export, plots and resume work unchanged; a rerun skips stored runs, which is
  how a killed driver is recovered (its in-flight tasks die with its Ray job);
- by default a fresh worker process per run (Ray ``max_calls=1``).

What Ray adds: each run is a task with configurable resources (one CPU by default); a task
whose worker process dies (SIGKILL, out of memory, a lost node) is retried by Ray up to
``max_retries`` times, then recorded as failed with reason ``worker_died``. Exceptions are
never retried (``retry_exceptions=False``; the wrapper turns them into failed outcomes
anyway): a genuine run failure is recorded once, not repeated.

Without ``address`` a private local Ray instance is started (no dashboard, node address
127.0.0.1) and shut down at the end; ``address="auto"`` or ``"ray://..."``/``"HOST:PORT"``
joins an existing cluster, whose nodes must have switched-marl (and any plug-in executor's
module) installed. Ray is optional: ``pip install "switched-marl[ray]"``.
"""

from __future__ import annotations

import contextlib
import importlib
import sys
import time
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

from switched_marl.bench.runner import (
    Executor,
    Progress,
    Recorder,
    SuiteReport,
    lost_outcomes,
    machine_summary,
    plan_runs,
    run_one,
    task_timeout,
)
from switched_marl.bench.spec import RunOutcome, RunSpec
from switched_marl.bench.store import ResultsStore

__all__ = [
    "RAY_INSTALL_HINT",
    "RayOptions",
    "RayUnavailableError",
    "init_ray",
    "require_ray",
    "run_specs_ray",
]

RAY_INSTALL_HINT = 'the Ray backend needs Ray: pip install "switched-marl[ray]"'


class RayUnavailableError(ImportError):
    """Ray is not installed (the message carries the install hint)."""


def require_ray() -> ModuleType:
    """Import and return ``ray``; raises :class:`RayUnavailableError` with the install hint."""
    try:
        return importlib.import_module("ray")
    except ImportError as exc:
        raise RayUnavailableError(f"{RAY_INSTALL_HINT} ({exc})") from exc


@dataclass(frozen=True)
class RayOptions:
    """How the suite uses Ray.

    Attributes:
        address: cluster to join (``"auto"``, ``"HOST:PORT"``, ``"ray://HOST:10001"``);
            ``None`` starts a private local instance (or reuses the one this process has
            already initialised).
        num_cpus: CPUs of the local instance (default: Ray's, the machine's cores); only
            without ``address``.
        cpus_per_run: CPUs each run task reserves (Ray ``num_cpus``; Ray also sets the
            task's ``OMP_NUM_THREADS`` from it).
        gpus_per_run: GPUs each run task reserves.
        resources: custom resources each run task reserves (``{"big_mem": 1}``).
        max_retries: times a task whose worker died is retried before it is recorded failed.
        max_in_flight: most runs submitted at once (default: the cluster's CPUs divided by
            ``cpus_per_run``, at least 1); an interruption loses at most these.
        fresh_process_per_run: a new worker process per run (Ray ``max_calls=1``).
        runtime_env: Ray runtime environment for the tasks (e.g. ``{"env_vars": {...}}``).
    """

    address: str | None = None
    num_cpus: int | None = None
    cpus_per_run: float = 1.0
    gpus_per_run: float = 0.0
    resources: dict[str, float] = field(default_factory=dict)
    max_retries: int = 2
    max_in_flight: int | None = None
    fresh_process_per_run: bool = True
    runtime_env: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.address is not None and self.num_cpus is not None:
            raise ValueError("num_cpus sizes a local Ray instance; it cannot be given with address")
        if self.num_cpus is not None and self.num_cpus < 1:
            raise ValueError(f"num_cpus must be >= 1, got {self.num_cpus}")
        if self.cpus_per_run < 0 or self.gpus_per_run < 0:
            raise ValueError(
                f"cpus_per_run and gpus_per_run must be >= 0, got {self.cpus_per_run}, "
                f"{self.gpus_per_run}"
            )
        if any(v < 0 for v in self.resources.values()):
            raise ValueError(f"resources must be >= 0, got {self.resources}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.max_in_flight is not None and self.max_in_flight < 1:
            raise ValueError(f"max_in_flight must be >= 1, got {self.max_in_flight}")


def init_ray(options: RayOptions) -> bool:
    """Connect to Ray as ``options`` say; returns True when this call started the connection
    (the caller then shuts it down), False when this process was already connected."""
    ray = require_ray()
    if ray.is_initialized():
        return False
    if options.address is None:
        # A private instance on this machine: no dashboard, and "local" so that a
        # RAY_ADDRESS in the environment is not joined by accident.
        ray.init(
            address="local",
            num_cpus=options.num_cpus,
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            runtime_env=options.runtime_env,
        )
    else:
        ray.init(address=options.address, runtime_env=options.runtime_env)
    return True


def _ray_task(executor: Executor, spec: RunSpec) -> tuple[RunOutcome, dict[str, Any]]:
    """The body of one Ray task: the run (exceptions become failed outcomes) and the
    machine it ran on (stored as the run's provenance)."""
    return run_one(executor, spec), {**machine_summary(), "executor": "ray"}


def _cluster_lost(exc: BaseException) -> bool:
    """Whether ``exc`` says this driver lost its Ray cluster (its own raylet or the GCS):
    then no result can come back, and the runs not recorded are left pending."""
    from ray import exceptions as rex

    lost = tuple(
        getattr(rex, name)
        for name in ("LocalRayletDiedError", "RaySystemError")
        if hasattr(rex, name)
    )
    return isinstance(exc, lost)


def _failure_from(exc: BaseException, retries: int) -> RunOutcome:
    """A failed outcome for a task that Ray could not complete."""
    from ray import exceptions as rex

    died = (rex.WorkerCrashedError, rex.NodeDiedError, rex.OutOfMemoryError)
    if isinstance(exc, died):
        return RunOutcome.failed(
            "worker_died",
            f"the Ray worker died on each of {retries + 1} attempts; last: "
            f"{type(exc).__name__}: {exc}"[-4000:],
        )
    # RayTaskError here means the task failed outside the run wrapper (e.g. the executor
    # could not be imported on the worker); other RayErrors are lost objects and the like.
    return RunOutcome.failed("exception", f"{type(exc).__name__}: {exc}"[-4000:])


def _check_feasible(ray: ModuleType, options: RayOptions, *, local: bool) -> None:
    """Refuse resources that a local instance lacks (Ray would wait for them forever); on a
    cluster, warn only (an autoscaler may still add such nodes)."""
    have = ray.cluster_resources()
    want = {"CPU": options.cpus_per_run, "GPU": options.gpus_per_run, **options.resources}
    missing = {k: v for k, v in want.items() if v > 0 and have.get(k, 0.0) < v}
    if not missing:
        return
    message = f"each run asks for {missing}, but the Ray cluster has {have}"
    if local:
        raise ValueError(message)
    print(f"warning: {message}; runs wait until such a node joins", file=sys.stderr)


def _in_flight_limit(ray: ModuleType, options: RayOptions) -> int:
    if options.max_in_flight is not None:
        return options.max_in_flight
    cpus = float(ray.cluster_resources().get("CPU", 1.0))
    per_run = options.cpus_per_run if options.cpus_per_run > 0 else 1.0
    return max(1, int(cpus // per_run))


def run_specs_ray(
    specs: list[RunSpec],
    store: ResultsStore,
    *,
    executor: Executor | None = None,
    options: RayOptions | None = None,
    retry_failed: bool = False,
    progress: bool = True,
    timeout_s: float | None = None,
) -> SuiteReport:
    """Run every spec not yet in ``store`` as a Ray task; returns what this invocation did.

    The same contract as :func:`switched_marl.bench.runner.run_specs` (``executor`` must be a
    module-level callable importable on the cluster's workers; ``timeout_s`` likewise,
    counted from the task's submission: a task past it is cancelled with its worker and
    recorded failed, reason ``timeout``), with the Ray settings in ``options`` (default
    :class:`RayOptions`: a local instance, one CPU per run, two retries for a dead
    worker). If the driver loses its cluster, the runs without a result are left pending
    (``report.interrupted``), never recorded as failed.
    """
    ray = require_ray()
    options = options or RayOptions()
    if executor is None:
        from switched_marl.bench.execute import execute_run

        executor = execute_run
    pending, report = plan_runs(store, specs, retry_failed)
    if not pending:
        return report
    started_ray = init_ray(options)
    task = _remote_task(ray, options)
    shown = Progress(progress, total=len(specs), skipped=report.skipped)
    record = Recorder(store, pending, report, shown, retry_failed=retry_failed)
    start = time.perf_counter()
    in_flight: dict[Any, tuple[RunSpec, float | None]] = {}

    try:
        _check_feasible(ray, options, local=started_ray and options.address is None)
        limit = _in_flight_limit(ray, options)
        queue = list(reversed(pending))
        while queue or in_flight:
            while queue and len(in_flight) < limit:
                taken = record.take([queue.pop()])
                if not taken:
                    continue
                spec = taken[0]
                limit_s = task_timeout(taken, timeout_s)
                deadline = None if limit_s is None else time.monotonic() + limit_s
                in_flight[task.remote(executor, spec)] = (spec, deadline)
                shown.started(spec)
            deadlines = [d for _, d in in_flight.values() if d is not None]
            wait_s = max(0.0, min(deadlines) - time.monotonic()) if deadlines else None
            finished, _ = ray.wait(list(in_flight), num_returns=1, timeout=wait_s)
            _record_finished(ray, finished, in_flight, record, options.max_retries)
            _cancel_overdue(ray, in_flight, record, timeout_s)
    except KeyboardInterrupt:
        report.interrupted = True
        for ref in in_flight:
            with contextlib.suppress(Exception):  # already finished or gone
                ray.cancel(ref, force=True)
    except _ClusterLost as exc:
        report.interrupted = True
        report.failures.append(
            (
                "ray",
                f"the Ray cluster was lost ({exc}); {len(in_flight)} runs in flight left pending",
            )
        )
    finally:
        for spec, _ in in_flight.values():
            record.release(spec)
        record.close()
        shown.close()
        report.wall_time_s = time.perf_counter() - start
        if started_ray:
            with contextlib.suppress(Exception):
                ray.shutdown()
    return report


def _remote_task(ray: Any, options: RayOptions) -> Any:
    """The Ray remote function that runs one spec, with the resources of ``options``."""
    return ray.remote(
        num_cpus=options.cpus_per_run,
        num_gpus=options.gpus_per_run,
        resources=dict(options.resources) or None,
        max_retries=options.max_retries,
        retry_exceptions=False,
        max_calls=1 if options.fresh_process_per_run else 0,
    )(_ray_task)


def _record_finished(
    ray: Any,
    finished: list[Any],
    in_flight: dict[Any, tuple[RunSpec, float | None]],
    record: Recorder,
    max_retries: int,
) -> None:
    """Store the outcome of each finished task (a failure for one whose task raised);
    a lost cluster raises :class:`_ClusterLost` with that task left in flight."""
    for ref in finished:
        spec, _ = in_flight.pop(ref)
        machine = None
        try:
            outcome, machine = ray.get(ref)
        except ray.exceptions.RayError as exc:
            if _cluster_lost(exc):
                in_flight[ref] = (spec, None)
                raise _ClusterLost(exc) from exc
            outcome = _failure_from(exc, max_retries)
        record(spec, outcome, machine)


def _cancel_overdue(
    ray: Any,
    in_flight: dict[Any, tuple[RunSpec, float | None]],
    record: Recorder,
    timeout_s: float | None,
) -> None:
    """Cancel the tasks past their deadline, each recorded failed (reason ``timeout``)."""
    now = time.monotonic()
    for ref, (spec, deadline) in list(in_flight.items()):
        if deadline is not None and now >= deadline:
            with contextlib.suppress(Exception):  # finished or gone meanwhile
                ray.cancel(ref, force=True)
            del in_flight[ref]
            record(spec, lost_outcomes("timeout", task_timeout([spec], timeout_s), [spec])[0])


class _ClusterLost(Exception):
    """The driver lost its Ray cluster: stop, leaving the unrecorded runs pending."""
