"""One summary of the machine a number was measured on (stored with runs and reports)."""

from __future__ import annotations

import datetime
import os
import platform
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = ["machine_line", "machine_summary"]


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_summary() -> dict[str, Any]:
    """CPU model, core count, platform, library versions, load average and UTC date.

    Non-identifying (no host name); the load average says how shared the machine was
    when the measurement started.
    """
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "machine": platform.machine(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": _version("torch"),
        "torchrl": _version("torchrl"),
        "tensordict": _version("tensordict"),
        "numpy": _version("numpy"),
        "load_average": [round(v, 2) for v in load] if load else None,
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    }


def machine_line(summary: dict[str, Any]) -> str:
    """One line for a report's header from a :func:`machine_summary`: CPU, cores, torch
    and TorchRL versions, the load average when the measurement started, and the date."""
    m = summary
    return (
        f"Machine: {m.get('cpu')}, {m.get('cores')} logical CPUs, torch {m.get('torch')}, "
        f"torchrl {m.get('torchrl')}; load average at start {m.get('load_average')}; "
        f"{m.get('date')}."
    )
