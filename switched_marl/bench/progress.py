"""The progress display of a running suite (shared by the local and the Ray runner): a
rich live display in a terminal, one plain line per finished run otherwise (a log file,
a pipe, CI)."""

from __future__ import annotations

import sys
from typing import Any, TextIO

from switched_marl.bench.spec import RunSpec

__all__ = ["Progress"]


class Progress:
    """The suite's progress: in a terminal, a rich display (the suite bar with done/total,
    failures and ETA, and a "running" line per run in flight); elsewhere one flushed line
    per finished run; silent when disabled.

    Args:
        enabled: False: print nothing.
        total: runs in the suite.
        skipped: runs already stored before this bench started.
        stream: where to print (default ``sys.stdout``).
        live: the rich display (default: when ``stream`` is a terminal).
    """

    def __init__(
        self,
        enabled: bool,
        total: int,
        skipped: int,
        *,
        stream: TextIO | None = None,
        live: bool | None = None,
    ) -> None:
        self.enabled = enabled
        self._runs: dict[str, Any] = {}
        self._stream = stream if stream is not None else sys.stdout
        self._live = bool(self._stream.isatty()) if live is None else live
        self._total, self._done = total, skipped
        if not enabled or not self._live:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            SpinnerColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )
        from rich.progress import Progress as RichProgress

        self._progress = RichProgress(
            SpinnerColumn(),
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            # the suite's line counts failures; a run in flight says so (never "failed")
            TextColumn("{task.fields[state]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=Console(file=self._stream),
        )
        self._progress.start()
        self._suite = self._progress.add_task(
            f"suite ({skipped} already stored)",
            total=total,
            completed=skipped,
            state="[red]0 failed",
        )

    def started(self, spec: RunSpec) -> None:
        """A run went into the pool."""
        if self.enabled and self._live:
            from rich.markup import escape

            self._runs[spec.label] = self._progress.add_task(
                f"  {escape(spec.label)}", total=None, state="running"
            )

    def finished(self, spec: RunSpec, failed: int, result: str = "skipped") -> None:
        """A run left the suite: stored (``result`` says how it ended) or skipped;
        ``failed``: the suite's failures so far."""
        if not self.enabled:
            return
        self._done += 1
        if not self._live:
            line = f"[{self._done}/{self._total}] {spec.label}: {result} ({failed} failed)"
            print(" ".join(line.splitlines()), file=self._stream, flush=True)
            return
        task = self._runs.pop(spec.label, None)
        if task is not None:
            self._progress.remove_task(task)
        self._progress.update(self._suite, advance=1, state=f"[red]{failed} failed")

    def retracted(self, spec: RunSpec) -> None:
        """A run that left the pool unfinished (it is retried)."""
        if self.enabled and self._live:
            task = self._runs.pop(spec.label, None)
            if task is not None:
                self._progress.remove_task(task)

    def close(self) -> None:
        """Stop the display."""
        if self.enabled and self._live:
            self._progress.stop()
