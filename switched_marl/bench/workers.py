"""A local pool of worker processes in which each task can be ended on its own.

:class:`WorkerPool` runs one task per worker process at a time (``spawn`` context). Unlike
``concurrent.futures.ProcessPoolExecutor``, it knows which process runs which task, so

- a task that runs past its timeout is ended by killing its own worker (the others go on);
- a worker that dies (segfault, out of memory, ``os._exit``) is blamed on its own task,
  with no other task in flight disturbed.

The parent is the only process that talks to the workers; a worker that finds its parent
gone exits (nobody would store its result).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

__all__ = ["START_ALLOWANCE_S", "TaskEvent", "WorkerPool"]

#: Seconds a task with a timeout may take to reach its worker (process start, unpickling)
#: before its own timeout starts counting; a worker stuck before that is ended too.
START_ALLOWANCE_S = 300.0


@dataclass(frozen=True)
class TaskEvent:
    """How a task ended: ``kind`` is ``done`` (``value`` is its return value), ``error``
    (``value`` is the message: the call raised or its result would not pickle), ``timeout``
    (its worker was killed after ``value`` seconds) or ``died`` (``value``: exit code)."""

    task_id: Hashable
    kind: str
    value: Any


def _watch_parent(parent: int) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(1)  # the runner is gone: nobody would store this task's result
        time.sleep(0.5)


def worker_init(parent: int) -> None:
    """Set a worker process up: one BLAS thread, Ctrl-C left to the parent, exit with it."""
    # One thread per run: the pool provides the parallelism, and oversubscribed BLAS
    # threads slow every run down on a small machine.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    # Ctrl-C is the parent's to handle; it stops the workers itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()


def _worker_main(conn: Connection, parent: int, fresh: bool) -> None:
    worker_init(parent)
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        fn, args = message
        conn.send(("started", None))
        try:
            result: tuple[str, Any] = ("done", fn(*args))
        except BaseException as exc:
            tail = "".join(traceback.format_exception(exc)[-6:])
            result = ("error", f"{type(exc).__name__}: {exc}\n{tail}"[-4000:])
        try:
            conn.send(result)
        except Exception as exc:  # the result would not pickle
            conn.send(
                ("error", f"the task's result could not be sent: {type(exc).__name__}: {exc}")
            )
        if fresh:
            return


class _Worker:
    def __init__(self, ctx: Any, fresh: bool) -> None:
        self.conn, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(
            target=_worker_main, args=(child, os.getpid(), fresh), daemon=True
        )
        self.process.start()
        child.close()
        self.task_id: Hashable | None = None
        self.timeout_s: float | None = None
        # submission + start allowance + timeout, then, once the worker says it started
        # the task, start + timeout
        self.deadline: float | None = None

    def kill(self) -> None:
        with contextlib.suppress(Exception):
            self.process.kill()
        self.process.join(5)
        with contextlib.suppress(Exception):
            self.conn.close()


class WorkerPool:
    """At most ``workers`` processes, each running one task at a time.

    Args:
        workers: most tasks in flight.
        fresh: a new process per task (isolation; costs an interpreter start per task).
    """

    def __init__(self, workers: int, fresh: bool = True) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers!r}")
        self.workers = workers
        self.fresh = fresh
        self._ctx = multiprocessing.get_context("spawn")
        self._idle: list[_Worker] = []
        self._busy: list[_Worker] = []

    @property
    def in_flight(self) -> int:
        """Tasks submitted and not yet reported by :meth:`wait`."""
        return len(self._busy)

    def has_capacity(self) -> bool:
        """Whether :meth:`submit` can start a task now."""
        return len(self._busy) < self.workers

    def submit(
        self,
        task_id: Hashable,
        fn: Callable[..., Any],
        args: tuple[Any, ...],
        timeout_s: float | None = None,
    ) -> None:
        """Run ``fn(*args)`` (picklable) in a worker; ``timeout_s`` counts from its start."""
        if not self.has_capacity():
            raise RuntimeError("WorkerPool.submit: every worker is busy")
        worker = self._idle.pop() if self._idle else _Worker(self._ctx, self.fresh)
        worker.task_id, worker.timeout_s, worker.deadline = task_id, timeout_s, None
        if timeout_s is not None and timeout_s > 0:
            worker.deadline = time.monotonic() + START_ALLOWANCE_S + timeout_s
        worker.conn.send((fn, args))
        self._busy.append(worker)

    def wait(self, poll_s: float | None = None) -> list[TaskEvent]:
        """Block until at least one task ended (or ``poll_s`` passed); their events."""
        events: list[TaskEvent] = []
        while not events:
            if not self._busy:
                return events
            now = time.monotonic()
            deadlines = [w.deadline for w in self._busy if w.deadline is not None]
            limit = poll_s
            if deadlines:
                left = max(0.0, min(deadlines) - now)
                limit = left if limit is None else min(limit, left)
            ready = wait(
                [w.conn for w in self._busy] + [w.process.sentinel for w in self._busy], limit
            )
            for worker in list(self._busy):
                event = self._poll(worker, ready)
                if event is not None:
                    events.append(event)
            if poll_s is not None:
                break
        return events

    def _poll(self, worker: _Worker, ready: list[Any]) -> TaskEvent | None:
        task_id = worker.task_id
        if worker.conn in ready or worker.process.sentinel in ready:
            while worker.conn.poll():
                try:
                    kind, value = worker.conn.recv()
                except (EOFError, OSError):
                    break
                if kind == "started":
                    if worker.timeout_s is not None and worker.timeout_s > 0:
                        worker.deadline = time.monotonic() + worker.timeout_s
                    continue
                self._release(worker)
                return TaskEvent(task_id, kind, value)
            if not worker.process.is_alive():
                self._busy.remove(worker)
                worker.kill()
                return TaskEvent(task_id, "died", worker.process.exitcode)
        if worker.deadline is not None and time.monotonic() >= worker.deadline:
            self._busy.remove(worker)
            worker.kill()
            return TaskEvent(task_id, "timeout", worker.timeout_s)
        return None

    def _release(self, worker: _Worker) -> None:
        self._busy.remove(worker)
        worker.task_id = worker.deadline = None
        if self.fresh:
            worker.process.join(5)
            worker.kill()
        else:
            self._idle.append(worker)

    def close(self) -> None:
        """End every worker (in-flight tasks are lost; their runs stay pending)."""
        for worker in self._idle:
            with contextlib.suppress(Exception):
                worker.conn.send(None)
        for worker in self._idle + self._busy:
            if worker in self._busy:
                worker.kill()
            else:
                worker.process.join(2)
                worker.kill()
        self._idle, self._busy = [], []

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
