"""Resumable training: the whole state of a stacked group at its evaluation checkpoints.

At every evaluation on the cadence the loop (:func:`~switched_marl.training.loop.run_slots`)
writes one file holding everything the rest of the run depends on: the loop's counters and
curves, the algorithm's own training state (its ``state_dict()``: for the row-native core
parameters, Adam moments and step counts, replay buffers, counters, schedules and every
row's random-generator state), the env copies' start-state generators, and the
collector's public state (its carrier: the env state the next step starts from). A run killed between checkpoints resumes from the last one and ends exactly as the
uninterrupted run (``tests/test_checkpoint.py`` checks it bitwise), so a killed tuning
trial or benchmark group loses at most the episodes since its last evaluation.

It holds only tensors, numbers, strings, lists, tuples and dicts (the loop's evaluations
as dicts, the collector's carrier as a nested dict), and is read with
``torch.load(weights_only=True)``: a checkpoint cannot run code. The file is written atomically (a temporary file, then ``os.replace``); it carries a
fingerprint of the run (env, algorithm, configs, training config, seeds, engine options,
torch version), and a file of another run is ignored with a warning. It is deleted when
the run ends. The plain engine is not checkpointed (``checkpoint_unsupported``).
"""

from __future__ import annotations

import hashlib
import os
import warnings
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = [
    "CheckpointError",
    "fingerprint",
    "from_plain_data",
    "load_checkpoint",
    "plain_data",
    "save_checkpoint",
]

#: bump when the saved state's layout changes (an older file is then ignored)
FORMAT = 2
#: the key that marks a TensorDict stored as a nested dict (:func:`plain_data`)
_TD = "__tensordict__"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read (the message names it and says what to do)."""


def fingerprint(
    system: Any,
    cls: type,
    configs: Any,
    train_cfg: Any,
    seeds: Any,
    options: Any,
) -> str:
    """A digest of what determines a run group's training, to match a checkpoint to it."""
    parts = [
        FORMAT,
        getattr(system, "id", None),
        int(system.horizon),
        float(system.dt),
        [float(v) for v in system.x0],
        f"{cls.__module__}.{cls.__qualname__}",
        [repr(c) for c in configs],
        repr(train_cfg),
        [int(s) for s in seeds],
        repr(options),
        torch.__version__,
    ]
    return hashlib.sha256(repr(parts).encode()).hexdigest()


def plain_data(obj: Any) -> Any:
    """``obj`` with every value ``torch.load(weights_only=True)`` refuses made plain:
    subclasses of ``str`` / ``int`` / ``float`` (torch's version string, numpy scalars)
    and paths become the built-in values, a TensorDict a tagged nested dict
    (:func:`from_plain_data` restores it); containers are copied, tensors kept."""
    if isinstance(obj, torch.Tensor) or obj is None or type(obj) in (str, int, float, bool):
        return obj
    if isinstance(obj, TensorDictBase):
        return {_TD: plain_data(obj.to_dict()), "batch_size": list(obj.batch_size)}
    if isinstance(obj, dict):
        return {plain_data(k): plain_data(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        out = [plain_data(v) for v in obj]
        return out if isinstance(obj, list) else tuple(out)
    if isinstance(obj, bool):
        return bool(obj)
    if isinstance(obj, str | Path):
        return str(obj)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return float(obj)
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalars
        return obj.item()
    raise TypeError(f"checkpoint: cannot store a {type(obj).__name__} as plain data")


def from_plain_data(obj: Any) -> Any:
    """:func:`plain_data`'s inverse for the TensorDicts it tagged."""
    if isinstance(obj, dict):
        if _TD in obj:
            return TensorDict(from_plain_data(obj[_TD]), batch_size=obj["batch_size"])
        return {k: from_plain_data(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        out = [from_plain_data(v) for v in obj]
        return out if isinstance(obj, list) else tuple(out)
    return obj


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` to ``path`` atomically (a reader sees the old file or the new one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    torch.save(plain_data(state), tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, digest: str) -> dict[str, Any] | None:
    """The state saved at ``path`` for the run of fingerprint ``digest``; None if there is
    no file, or (with a warning) if it is another run's or an older format's.

    Raises :class:`CheckpointError` for a file that is not a readable checkpoint.
    """
    if not path.is_file():
        return None
    try:
        # plain tensors, numbers, strings and containers only: nothing in it can run code
        state = from_plain_data(torch.load(path, map_location="cpu", weights_only=True))
    except Exception as exc:  # torch raises several kinds for a damaged file
        raise CheckpointError(
            f"{path}: not a readable training checkpoint ({type(exc).__name__}: {exc}); "
            "delete it to train the run from the start"
        ) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        warnings.warn(f"{path}: a checkpoint of another format, ignored", stacklevel=2)
        return None
    if state.get("fingerprint") != digest:
        warnings.warn(
            f"{path}: a checkpoint of another run (its configuration or seeds differ), "
            "ignored; the run starts from the beginning and replaces it",
            stacklevel=2,
        )
        return None
    return state
