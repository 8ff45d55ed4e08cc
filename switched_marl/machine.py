"""One summary of the machine a number was measured on (stored with runs and reports)."""

from __future__ import annotations

import datetime
import functools
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = ["KERNEL_FLAGS", "cpu_key", "cpu_record", "machine_line", "machine_summary"]

#: The /proc/cpuinfo flags that select float kernels (oneDNN, MKL, torch's CPU dispatch):
#: two CPUs that differ in one of them may round float32 results differently.
KERNEL_FLAGS = (
    "sse4_1",
    "sse4_2",
    "avx",
    "f16c",
    "fma",
    "avx2",
    "avx512f",
    "avx512dq",
    "avx512bw",
    "avx512vl",
    "avx512_vnni",
    "avx512_bf16",
    "avx512_fp16",
    "avx_vnni",
    "amx_tile",
    "amx_bf16",
    "amx_int8",
    "asimd",
    "sve",
    "sve2",
)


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


def _cpuinfo_first() -> dict[str, str]:
    """The first processor's ``key: value`` lines of /proc/cpuinfo ({} where there is none)."""
    out: dict[str, str] = {}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return out
    for line in text.splitlines():
        if not line.strip():
            if out:
                break
            continue
        key, _, value = line.partition(":")
        out.setdefault(key.strip(), value.strip())
    return out


@functools.lru_cache(maxsize=1)
def torch_cpu_capability() -> str | None:
    """torch's CPU capability (``torch.backends.cpu.get_cpu_capability()``), or None.

    Where torch is not imported yet (a leaderboard, which stays torch-free), it is asked in
    a short child process, so that this process does not pay torch's import.
    """
    torch = sys.modules.get("torch")
    if torch is not None:
        try:
            return str(torch.backends.cpu.get_cpu_capability())
        except AttributeError:
            return None
    code = "import torch; print(torch.backends.cpu.get_cpu_capability())"
    try:
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def cpu_record() -> dict[str, Any]:
    """What decides a run's float kernels: CPU vendor, family, model, stepping, the
    :data:`KERNEL_FLAGS` it has, and torch's CPU capability (the kernels it dispatches to).

    Two runs of the same code, config and library versions on CPUs with equal records
    should agree bitwise; across records only within the CIs.
    """
    info = _cpuinfo_first()
    flags = set((info.get("flags") or info.get("Features") or "").split())
    return {
        "vendor": info.get("vendor_id") or info.get("CPU implementer") or platform.processor(),
        "family": info.get("cpu family") or info.get("CPU architecture"),
        "model": info.get("model") or info.get("CPU part"),
        "model_name": _cpu_model(),
        "stepping": info.get("stepping") or info.get("CPU variant"),
        "flags": [f for f in KERNEL_FLAGS if f in flags],
        "torch_capability": torch_cpu_capability(),
        "machine": platform.machine(),
    }


def cpu_key(summary: dict[str, Any]) -> tuple | None:
    """The part of a stored machine summary that bitwise reproduction needs to be equal
    (CPU record and torch version); None for a summary without a CPU record (older runs)."""
    rec = summary.get("cpu_record")
    if not isinstance(rec, dict):
        return None
    fields = ("vendor", "family", "model", "stepping", "torch_capability", "machine")
    return (*(str(rec.get(k)) for k in fields), tuple(rec.get("flags") or ()), summary.get("torch"))


def machine_summary() -> dict[str, Any]:
    """CPU model and record (:func:`cpu_record`), core count, platform, library versions,
    load average and UTC date.

    Non-identifying (no host name); the load average says how shared the machine was
    when the measurement started.
    """
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "cpu": _cpu_model(),
        "cpu_record": cpu_record(),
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
