"""Where the data lives: the environment cards and algorithm presets.

From a source checkout the cards are the repository's ``envs/`` and ``algorithms/``
folders; a built wheel ships the same folders as ``switched_marl/_data/``.

Wherever an env id is accepted (the adapters, ``train --env``, ``optimal``, ``bench``,
suite files' ``envs``), a path to a user's own ``.toml`` card is accepted too: every caller
goes through :func:`card_path`, the one resolver. A string is a path when it ends in
``.toml`` (or is a ``Path``); a relative path is relative to the working directory.
"""

from __future__ import annotations

import difflib
import functools
import os
import re
from pathlib import Path

from switched_marl.systems import SwitchedSystem, load_card

__all__ = [
    "as_system",
    "card_path",
    "data_dir",
    "env_ids",
    "env_label",
    "is_card_path",
    "load_system",
]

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


#: what a catalogue id may hold: it becomes a file name (``envs/<id>.toml``, ``runs/<id>-...``)
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")


def is_card_path(env: str | os.PathLike[str]) -> bool:
    """Whether ``env`` names a card file (a ``Path``, or a string ending in ``.toml``)."""
    return isinstance(env, os.PathLike) or (isinstance(env, str) and env.lower().endswith(".toml"))


def env_label(env: str | os.PathLike[str]) -> str:
    """A file-name-safe label of ``env``: the id, or a card path's file stem."""
    return Path(env).stem if is_card_path(env) else str(env)


def card_path(env_id: str | os.PathLike[str]) -> Path:
    """The card file of a catalogue id or of a path to a ``.toml`` card (the one resolver).

    Raises ``KeyError`` naming the id (with suggestions) or the missing file.
    """
    if is_card_path(env_id):
        path = Path(env_id).expanduser()
        if not path.is_file():
            raise KeyError(f"no card file {str(env_id)!r} (resolved to {path.resolve()})")
        return path.resolve()
    check_env_id(env_id)
    path = data_dir("envs") / f"{env_id}.toml"
    if not path.is_file():
        close = difflib.get_close_matches(env_id, env_ids(), n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise KeyError(f"unknown environment id {env_id!r}{hint} (known: {', '.join(env_ids())})")
    return path


class EnvIdError(KeyError):
    """A string that cannot be a catalogue id (it would become a path outside the catalogue)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def check_env_id(env_id: object) -> None:
    """Raise :class:`EnvIdError` unless ``env_id`` can be a catalogue id: it becomes a file
    name (``envs/<id>.toml``, ``runs/<id>-...``), so no ``..`` and no path separators."""
    if not isinstance(env_id, str) or not _ID.fullmatch(env_id) or ".." in env_id:
        raise EnvIdError(
            f"{env_id!r} is not an environment id (letters, digits, '-', '_' and '.', no "
            "'..' or path separators; a card file outside the catalogue is a path ending in .toml)"
        )


@functools.cache
def _load(path: str, mtime_ns: int) -> SwitchedSystem:
    return load_card(path)


def load_system(env_id: str | os.PathLike[str]) -> SwitchedSystem:
    """Load (and cache) the validated system of a catalogue id or a card path."""
    path = card_path(env_id)
    return _load(str(path), path.stat().st_mtime_ns)


def as_system(env: str | os.PathLike[str] | SwitchedSystem) -> SwitchedSystem:
    """Accept a catalogue id, a card path or a loaded system (what every adapter takes)."""
    if isinstance(env, SwitchedSystem):
        return env
    if isinstance(env, str | os.PathLike):
        return load_system(env)
    raise TypeError(
        f"expected an environment id, a card path or a SwitchedSystem, got {type(env).__name__}"
    )
