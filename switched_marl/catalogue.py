"""Where the data lives: the environment cards and algorithm presets.

From a source checkout the cards are the repository's ``envs/`` and ``algorithms/``
folders; a built wheel ships the same folders as ``switched_marl/_data/``.
"""

from __future__ import annotations

import difflib
import functools
from pathlib import Path

from switched_marl.systems import SwitchedSystem, load_card

__all__ = ["as_system", "card_path", "data_dir", "env_ids", "load_system"]

_PACKAGE = Path(__file__).resolve().parent


def data_dir(kind: str) -> Path:
    """The folder of ``kind`` (``"envs"`` or ``"algorithms"``)."""
    if kind not in ("envs", "algorithms"):
        raise ValueError(f"kind must be 'envs' or 'algorithms', got {kind!r}")
    for candidate in (_PACKAGE / "_data" / kind, _PACKAGE.parent / kind):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"no {kind!r} data folder next to {_PACKAGE}")


def _sort_key(env_id: str) -> tuple[int, str]:
    order = ["FO", "EX1", "MR", "MRSC", "SEA", "COULOMB", "YOYO"]
    stem = env_id.split("-")[0]
    return (order.index(stem) if stem in order else len(order), env_id)


def env_ids() -> list[str]:
    """Every catalogue id (``FO-v0``, ...), in catalogue order."""
    ids = [p.stem for p in data_dir("envs").glob("*.toml")]
    return sorted(ids, key=lambda i: (_sort_key(i)[0], len(i), i))


def card_path(env_id: str) -> Path:
    """Path of the card of ``env_id``; a clear error (with suggestions) if unknown."""
    path = data_dir("envs") / f"{env_id}.toml"
    if not path.is_file():
        close = difflib.get_close_matches(env_id, env_ids(), n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise KeyError(f"unknown environment id {env_id!r}{hint} (known: {', '.join(env_ids())})")
    return path


@functools.cache
def _load(path: str, mtime_ns: int) -> SwitchedSystem:
    return load_card(path)


def load_system(env_id: str) -> SwitchedSystem:
    """Load (and cache) the validated system of catalogue id ``env_id``."""
    path = card_path(env_id)
    return _load(str(path), path.stat().st_mtime_ns)


def as_system(env: str | SwitchedSystem) -> SwitchedSystem:
    """Accept a catalogue id or an already loaded system (what every adapter takes)."""
    if isinstance(env, SwitchedSystem):
        return env
    if isinstance(env, str):
        return load_system(env)
    raise TypeError(f"expected an environment id or a SwitchedSystem, got {type(env).__name__}")
