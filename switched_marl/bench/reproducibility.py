"""Which leaderboard rows should reproduce bitwise on the reader's machine.

A run records its CPU (:func:`switched_marl.machine.cpu_record`: vendor, family, model,
stepping, the flags that select float kernels, torch's CPU capability) with its machine
summary. The same code and config on a CPU with an equal record and the same torch version
(:func:`switched_marl.machine.cpu_key`) should give the same float32 numbers bit for bit;
on any other CPU only numbers within the CIs. Runs stored before the record existed have
none, so they reproduce only within the CIs.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from switched_marl.machine import cpu_key, machine_summary

__all__ = ["describe_key", "reproducibility_lines", "row_reproducibility"]


def describe_key(key: tuple | None) -> str:
    """One phrase for a :func:`~switched_marl.machine.cpu_key` (or its absence)."""
    if key is None:
        return "no CPU record (stored before records existed)"
    vendor, family, model, stepping, capability, machine, flags, torch = key
    return (
        f"{vendor} family {family} model {model} stepping {stepping} ({machine}), "
        f"flags {' '.join(flags) or 'none'}, torch {torch} capability {capability}"
    )


def row_reproducibility(runs: Iterable[Any], here: tuple | None) -> dict[tuple[str, str], str]:
    """Per (env, algorithm) row: ``"bitwise"`` when every run of it has the CPU key
    ``here``, else ``"CI"`` (reproducible only within its confidence intervals)."""
    out: dict[tuple[str, str], str] = {}
    for r in runs:
        row = (r.env_id, r.algo)
        same = here is not None and cpu_key(r.machine) == here
        out[row] = "bitwise" if same and out.get(row, "bitwise") == "bitwise" else "CI"
    return out


def reproducibility_lines(runs: list[Any], here: dict[str, Any] | None = None) -> list[str]:
    """The leaderboard's reproducibility lines: the CPU records of its runs, and which rows
    should reproduce bitwise on the machine ``here`` (a machine summary; default: this
    one) and which only within the CIs."""
    here_key = cpu_key(here if here is not None else machine_summary())
    keys: dict[tuple | None, int] = {}
    for r in runs:
        k = cpu_key(r.machine)
        keys[k] = keys.get(k, 0) + 1
    lines = [f"CPU record: {describe_key(k)} ({n} runs)" for k, n in keys.items()]
    rows = row_reproducibility(runs, here_key)
    bitwise = [f"{e} {a}" for (e, a), v in rows.items() if v == "bitwise"]
    within = [f"{e} {a}" for (e, a), v in rows.items() if v == "CI"]
    lines.append(f"this machine: {describe_key(here_key)}")
    lines.append(
        "reproduce bitwise on this machine (same CPU record and torch): "
        + (", ".join(bitwise) or "none")
    )
    if within:
        lines.append("reproduce only within the CIs here: " + ", ".join(within))
    return lines
