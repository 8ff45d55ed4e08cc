"""The rich progress display of a running suite (shared by the local and the Ray runner)."""

from __future__ import annotations

from typing import Any

from switched_marl.bench.spec import RunSpec

__all__ = ["Progress"]


class Progress:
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
