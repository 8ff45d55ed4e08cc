"""Run claims: two ``bench`` processes on one store split the work instead of both doing it.

A claim is a POSIX record lock on one byte of ``<store>.lock`` (the byte's offset is a hash
of the run key), held by the process that trains the run until its result is stored. The
operating system drops the locks of a process that dies (even by ``kill -9``), so a claim
can never go stale and nothing needs cleaning up. Claims work between processes on one
machine (and on file systems with working POSIX locks); Ray's driver claims like the local
runner, so a local bench and a Ray bench on one store also split their runs.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
from pathlib import Path

from switched_marl.bench.spec import RunSpec, canonical_json

__all__ = ["RunClaims", "claims_path"]

_OFFSET_BITS = 62  # off_t is 64-bit; a 62-bit hash makes a collision negligible


def claims_path(store_path: str | Path) -> Path:
    """The lock file next to the store (``bench.sqlite`` -> ``bench.sqlite.lock``)."""
    path = Path(store_path)
    return path.with_name(path.name + ".lock")


def _offset(spec: RunSpec) -> int:
    digest = hashlib.sha256(canonical_json(list(spec.key)).encode("utf-8")).digest()
    return int.from_bytes(digest[:8], "big") >> (64 - _OFFSET_BITS)


class RunClaims:
    """The claims of this process on the runs of the store at ``store_path``."""

    def __init__(self, store_path: str | Path) -> None:
        self.path = claims_path(store_path)
        # One descriptor for the process's life: closing any descriptor of a file drops
        # every POSIX lock the process holds on it.
        try:
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            from switched_marl.bench.store import StoreError

            raise StoreError(f"{self.path}: cannot open the run claims file ({exc})") from exc
        self._held: dict[tuple[object, ...], int] = {}

    def claim(self, spec: RunSpec) -> bool:
        """Claim ``spec``; False when another process holds it."""
        if spec.key in self._held:
            return True
        offset = _offset(spec)
        try:
            fcntl.lockf(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB, 1, offset)
        except OSError:
            return False
        self._held[spec.key] = offset
        return True

    def release(self, spec: RunSpec) -> None:
        """Give ``spec`` up (after its result is stored, or when it is left pending)."""
        offset = self._held.pop(spec.key, None)
        if offset is not None:
            fcntl.lockf(self._fd, fcntl.LOCK_UN, 1, offset)

    def close(self) -> None:
        """Give every claim up."""
        self._held.clear()
        os.close(self._fd)

    def __enter__(self) -> RunClaims:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
