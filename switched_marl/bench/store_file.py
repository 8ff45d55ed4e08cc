"""The results store file's identity, and its write-ahead log checked against it.

A store replaced while a connection has it open (a ``git checkout`` moves a new file over
it; ``cp OTHER store`` writes new content into the same inode) leaves that connection's
write-ahead log (``<store>-wal``) beside a file it does not belong to. SQLite would replay
it onto that file at the next open (its runs gone, the old ones back, ``integrity_check``
ok), and an open connection would write through it. SQLite records nothing in the WAL that
ties it to its database, so the store does:

- the header's ``application_id`` holds a random identity, set when the store is created;
- the header's ``user_version`` is a commit counter, bumped by every write transaction,
  so each transaction's WAL frames carry page 1 with the counter (and the identity).

:func:`wal_mismatch` reads the main file's header and the WAL's committed page-1 frames
(salts and checksums as SQLite checks them) without SQLite: a WAL whose identity differs
from the file's, or whose counters cannot follow the file's, belongs to another file.
:func:`header_mismatch` is the cheaper check made inside every write transaction.
"""

from __future__ import annotations

import os
import sqlite3
import struct
import threading
import time
import urllib.parse
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from switched_marl.bench.store import ResultsStore

__all__ = [
    "REPLACED",
    "DuplicateRunError",
    "StoreError",
    "StoreWarning",
    "WalPage1",
    "close_connection",
    "close_stale",
    "file_identity",
    "header_mismatch",
    "held_elsewhere",
    "keep_replaced",
    "move_wal_aside",
    "read_header",
    "register_open",
    "release_header_fds",
    "unregister_open",
    "wal_mismatch",
    "wal_page1_frames",
]

#: the reason given when the file was replaced or removed while it was open
REPLACED = (
    "the file was replaced or removed while it was open (a git checkout, stash or copy "
    "over a tracked store does that), so writes through the open connection would be lost"
)

_WAL_MAGIC = (0x377F0682, 0x377F0683)
_WAL_HEADER = 32
_FRAME_HEADER = 24
_USER_VERSION_AT, _APP_ID_AT = 60, 68


class StoreError(RuntimeError):
    """The store file cannot be used (newer schema, not a store, ...)."""


class DuplicateRunError(StoreError):
    """A finished (ok) run with the same key is already in the store."""


class StoreWarning(UserWarning):
    """Something was done to keep a store's runs (a stale write-ahead log moved aside)."""


@dataclass(frozen=True)
class WalPage1:
    """Page 1 as a WAL frame holds it: the store identity and the commit counter."""

    app_id: int
    counter: int


def file_identity(path: Path) -> tuple[int, int] | None:
    """(device, inode) of ``path``, None when it is gone: a file moved over an open store
    has a new inode."""
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_dev, st.st_ino


#: one read-only descriptor per store file (by device and inode), kept while a connection
#: of this process is open: closing any descriptor of a file drops every POSIX lock this
#: process holds on it, SQLite's included, and another process could then checkpoint and
#: truncate the log under a live connection (SQLite's "how to corrupt", section 2.2)
_HEADER_FDS: dict[tuple[int, int], int] = {}


def _header_fd(path: Path) -> int:
    st = os.stat(path)
    key = (st.st_dev, st.st_ino)
    with _OPEN_LOCK:
        fd = _HEADER_FDS.get(key)
        if fd is None:
            fd = _HEADER_FDS[key] = os.open(path, os.O_RDONLY)
        return fd


def release_header_fds(path: Path) -> None:
    """Close the header descriptors of ``path``'s file once no connection of this process
    is open on it (called after the last SQLite connection closed)."""
    if os.path.realpath(path) in _OPEN:
        return
    try:
        st = os.stat(path)
    except OSError:
        return
    with _OPEN_LOCK:
        fd = _HEADER_FDS.pop((st.st_dev, st.st_ino), None)
    if fd is not None:
        os.close(fd)


def read_header(path: Path) -> WalPage1 | None:
    """The identity and commit counter in the main file's header, read without SQLite;
    None when the file is missing or shorter than a header."""
    try:
        head = os.pread(_header_fd(path), 100, 0)
    except OSError:
        return None
    if len(head) < 100 or not head.startswith(b"SQLite format 3\x00"):
        return None
    return _page1(head)


def _page1(page: bytes) -> WalPage1:
    (counter,) = struct.unpack_from(">I", page, _USER_VERSION_AT)
    (app_id,) = struct.unpack_from(">I", page, _APP_ID_AT)
    return WalPage1(app_id=_signed(app_id), counter=_signed(counter))


def _signed(value: int) -> int:
    """SQLite's PRAGMAs report these header fields as signed 32-bit integers."""
    return value - (1 << 32) if value >= 1 << 31 else value


def _checksum(data: bytes, big_endian: bool, s0: int, s1: int) -> tuple[int, int]:
    """SQLite's WAL checksum of ``data`` (a multiple of 8 bytes) from ``(s0, s1)``."""
    words = struct.unpack(f"{'>' if big_endian else '<'}{len(data) // 4}I", data)
    mask = 0xFFFFFFFF
    for i in range(0, len(words), 2):
        s0 = (s0 + words[i] + s1) & mask
        s1 = (s1 + words[i + 1] + s0) & mask
    return s0, s1


def _frame_sums(words: np.ndarray) -> tuple[list[list[int]], list[int], list[int]]:
    """The checksum of every frame at once: ``words`` (frames x pairs x 2, uint64) are the
    words each frame's checksum covers. SQLite's step ``s0 += x0 + s1; s1 += x1 + s0`` is
    linear mod 2**32: ``s' = M s + (x0, x0 + x1)`` with ``M = [[1, 1], [1, 2]]``, so a
    frame maps ``s`` to ``M**n s + c`` with ``c`` a dot product with powers of ``M``
    (uint64 arithmetic wraps mod 2**64, which keeps every value right mod 2**32).
    Returns ``M**n`` and each frame's ``c`` (its two components)."""
    n = words.shape[1]
    mask = 0xFFFFFFFF
    powers = np.empty((n, 4), dtype=np.uint64)  # row j: M**j as (a, b, c, d)
    a, b, c, d = 1, 0, 0, 1
    for j in range(n):
        powers[j] = (a, b, c, d)
        a, b, c, d = (a + c) & mask, (b + d) & mask, (a + 2 * c) & mask, (b + 2 * d) & mask
    full = [[a, b], [c, d]]  # M**n
    weights = powers[::-1]  # pair k is multiplied by M**(n - 1 - k)
    x0, x1 = words[:, :, 0], words[:, :, 1]
    v1 = (x0 + x1) & np.uint64(mask)
    c0 = (x0 @ weights[:, 0] + v1 @ weights[:, 1]) & np.uint64(mask)
    c1 = (x0 @ weights[:, 2] + v1 @ weights[:, 3]) & np.uint64(mask)
    return full, [int(v) for v in c0], [int(v) for v in c1]


def wal_page1_frames(wal: Path, *, verify: bool = True) -> list[WalPage1] | None:
    """Page 1 in each committed frame of the WAL at ``wal`` (in log order), as SQLite
    would replay it: frames of the header's salts, checksums chained (``verify``), up to
    the last commit frame. None when there is no usable WAL (missing, empty, not a WAL).

    ``verify=False`` reads only up to the first page-1 frame of the header's salts (no
    checksums): the lowest counter of the log, which the check inside every write
    transaction needs (the lock is held there, nothing is half written)."""
    try:
        with open(wal, "rb") as fh:
            data = fh.read() if verify else None
            if data is None:
                return _page1_frames_unverified(fh)
    except OSError:
        return None
    if len(data) < _WAL_HEADER:
        return None
    magic, _version, page_size, _seq, salt1, salt2, c0, c1 = struct.unpack_from(">8I", data, 0)
    if magic not in _WAL_MAGIC or page_size < 512 or page_size & (page_size - 1):
        return None
    big = magic & 1 == 1
    s = _checksum(data[:24], big, 0, 0)
    if s != (c0, c1):
        return None
    stride = _FRAME_HEADER + page_size
    count = (len(data) - _WAL_HEADER) // stride
    if count == 0:
        return []
    body = np.frombuffer(data, dtype=">u4" if big else "<u4", count=count * stride // 4,
                         offset=_WAL_HEADER).reshape(count, stride // 4)  # fmt: skip
    covered = np.concatenate([body[:, :2], body[:, _FRAME_HEADER // 4 :]], axis=1)
    full, sum0, sum1 = _frame_sums(covered.astype(np.uint64).reshape(count, -1, 2))
    frames: list[WalPage1] = []
    pending: list[WalPage1] = []
    mask = 0xFFFFFFFF
    for i in range(count):
        at = _WAL_HEADER + i * stride
        pgno, commit, fsalt1, fsalt2, f0, f1 = struct.unpack_from(">6I", data, at)
        if (fsalt1, fsalt2) != (salt1, salt2) or pgno == 0:
            break
        s = (
            (full[0][0] * s[0] + full[0][1] * s[1] + sum0[i]) & mask,
            (full[1][0] * s[0] + full[1][1] * s[1] + sum1[i]) & mask,
        )
        if s != (f0, f1):
            break
        if pgno == 1:
            pending.append(_page1(data[at + _FRAME_HEADER : at + _FRAME_HEADER + 100]))
        if commit:
            frames.extend(pending)
            pending = []
    return frames


def _page1_frames_unverified(fh: object) -> list[WalPage1] | None:
    read, seek = fh.read, fh.seek  # type: ignore[attr-defined]
    head = read(_WAL_HEADER)
    if len(head) < _WAL_HEADER:
        return None
    magic, _v, page_size, _seq, salt1, salt2, _c0, _c1 = struct.unpack(">8I", head)
    if magic not in _WAL_MAGIC or page_size < 512 or page_size & (page_size - 1):
        return None
    at = _WAL_HEADER
    while True:  # counters grow along the log: the first page-1 frame has the lowest
        seek(at)
        frame = read(_FRAME_HEADER + 100)
        if len(frame) < _FRAME_HEADER + 100:
            return []
        pgno, _commit, fsalt1, fsalt2 = struct.unpack_from(">4I", frame, 0)
        if (fsalt1, fsalt2) != (salt1, salt2) or pgno == 0:
            return []
        if pgno == 1:
            return [_page1(frame[_FRAME_HEADER:])]
        at += _FRAME_HEADER + page_size


def _follows(main: WalPage1, frames: list[WalPage1]) -> bool:
    """Whether a WAL holding ``frames`` can belong to a file whose header is ``main``: the
    file holds the counter of a checkpointed frame, or the one before the first."""
    counters = [f.counter for f in frames]
    return min(counters) - 1 <= main.counter <= max(counters)


def wal_mismatch(path: Path) -> str | None:
    """Why the WAL beside the store file ``path`` belongs to another file, or None (no
    WAL, one without page 1, or one that fits)."""
    frames = wal_page1_frames(Path(f"{path}-wal"))
    if not frames:
        return None
    main = read_header(path)
    last = frames[-1]
    if main is None:
        return "the file has no SQLite header, but the log holds a database's first page"
    if main.app_id != last.app_id and not (main.app_id == 0 and _follows(main, frames)):
        return f"the log is of store {last.app_id}, the file is store {main.app_id}"
    if not _follows(main, frames):
        return (
            f"the file's commit counter {main.counter} cannot precede the log's "
            f"{frames[0].counter}..{last.counter} (an older copy was put there)"
        )
    return None


def header_mismatch(path: Path, identity: int, counter: int) -> str | None:
    """Inside a write transaction of the store ``identity`` whose latest committed counter
    is ``counter``: why the file at ``path`` is no longer the one this connection opened
    (another store's header, or an older copy of this store), or None."""
    main = read_header(path)
    if main is None:
        return "the file has no SQLite header"
    frames = wal_page1_frames(Path(f"{path}-wal"), verify=False) or []
    low = min([f.counter for f in frames], default=counter + 1) - 1
    in_range = low <= main.counter <= counter
    # 0: the identity was given in a transaction not yet checkpointed into the file
    if main.app_id != identity and not (main.app_id == 0 and in_range and frames):
        return f"the file is now store {main.app_id}, not {identity}"
    if not in_range:
        return f"its commit counter {main.counter} is outside {low}..{counter}"
    return None


# -- who holds a WAL ------------------------------------------------------------------------
_OPEN: dict[str, int] = {}
_OPEN_LOCK = threading.Lock()


def register_open(path: Path) -> None:
    """Note that this process has a connection on ``path`` (closed: :func:`unregister_open`)."""
    key = os.path.realpath(path)
    with _OPEN_LOCK:
        _OPEN[key] = _OPEN.get(key, 0) + 1


def unregister_open(path: Path) -> None:
    """The connection :func:`register_open` noted is closed."""
    key = os.path.realpath(path)
    with _OPEN_LOCK:
        if _OPEN.get(key, 0) <= 1:
            _OPEN.pop(key, None)
        else:
            _OPEN[key] -= 1


def held_elsewhere(path: Path) -> str | None:
    """Who else may be using the WAL of the store ``path``: this process (a connection
    still open), another process (a POSIX lock on ``<store>-shm`` in ``/proc/locks``), or
    "unknown" where the system cannot say; None when nobody."""
    if os.path.realpath(path) in _OPEN:
        return "a connection of this process"
    shm = Path(f"{path}-shm")
    try:
        inode = shm.stat().st_ino
    except OSError:
        return None
    try:
        table = Path("/proc/locks").read_text()
    except OSError:
        return "unknown (this system has no /proc/locks to ask)"
    me = os.getpid()
    for line in table.splitlines():
        fields = line.split()
        if "->" in fields:  # a blocked request, shown under the lock it waits for
            fields.remove("->")
        if len(fields) < 6:
            continue
        pid, where = fields[4], fields[5].split(":")
        if len(where) == 3 and where[2] == str(inode) and pid.isdigit() and int(pid) != me:
            return f"process {pid}"
    return None


def move_wal_aside(path: Path, why: str) -> Path:
    """Rename the WAL of ``path`` to ``<store>-wal.stale-<UTC time>`` (and drop its index,
    ``-shm``), with a :class:`StoreWarning` naming both; returns the new name."""
    wal = Path(f"{path}-wal")
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    target = wal.with_name(f"{wal.name}.stale-{stamp}")
    n = 1
    while target.exists():
        n += 1
        target = wal.with_name(f"{wal.name}.stale-{stamp}-{n}")
    os.replace(wal, target)
    Path(f"{path}-shm").unlink(missing_ok=True)
    warnings.warn(
        StoreWarning(
            f"{path}: its write-ahead log belongs to another file ({why}); moved aside to "
            f"{target.name}, so it is not replayed onto this store"
        ),
        stacklevel=3,
    )
    return target


def keep_replaced(conn: sqlite3.Connection, path: Path) -> str:
    """Copy what ``conn`` still reads of a store moved away from ``path`` (the old file,
    open here) to ``<store>.replaced-<UTC time>.sqlite``; says where, or why not."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    kept = path.with_name(f"{path.name}.replaced-{stamp}.sqlite")
    try:
        with sqlite3.connect(kept) as dst:
            conn.backup(dst)
        dst.close()
    except (sqlite3.Error, OSError) as exc:
        return f"its runs could not be kept ({exc})"
    return f"the runs of the file that was there are kept in {kept.name}"


def close_stale(conn: sqlite3.Connection, path: Path) -> None:
    """Close ``conn`` on a file replaced under it without SQLite checkpointing its log into
    the file now at ``path``, then move that log aside (if nobody else holds it)."""
    # SQLite checkpoints on the last close of a file: a read-only connection of this
    # process holding it keeps that from happening (and never checkpoints itself)
    blocker = None
    try:
        blocker = sqlite3.connect(f"file:{urllib.parse.quote(str(path))}?mode=ro", uri=True)
        blocker.execute("SELECT count(*) FROM sqlite_master").fetchone()
    except sqlite3.Error:
        pass
    conn.close()
    if blocker is not None:
        blocker.close()
    why = wal_mismatch(path)
    if why is not None and held_elsewhere(path) is None:
        move_wal_aside(path, why)


class _TxConnection:
    """The connection as seen inside a transaction (``executescript`` would commit)."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.raw = conn

    def execute(self, sql: str, params: Any = ()) -> sqlite3.Cursor:
        return self.raw.execute(sql, params)

    def executemany(self, sql: str, rows: Any) -> sqlite3.Cursor:
        return self.raw.executemany(sql, rows)

    def executescript_in_tx(self, script: str) -> None:
        for statement in script.split(";"):
            if statement.strip():
                self.raw.execute(statement)


class _Transaction:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` (``ROLLBACK`` on any exception); an SQLite error
    becomes a :class:`StoreError` naming the file. Refused before anything is written if
    the file was replaced (:meth:`ResultsStore.replaced_why`); each transaction bumps the
    header's commit counter (:mod:`~switched_marl.bench.store_file`)."""

    def __init__(self, store: ResultsStore) -> None:
        self._store = store
        self._conn, self._path = store._conn, store.path

    def _refuse(self, why: str) -> StoreError:
        """The error for a file replaced under this connection (which stops writing)."""
        detail = why if self._store._stale else self._store._on_replaced(why)
        return StoreError(
            f"{self._path}: cannot write the store ({REPLACED} ({detail}); rerun the command "
            "to go on from the file now there)"
        )

    def _error(self, exc: BaseException) -> StoreError:
        why = None if self._store._stale else self._store.replaced_why()
        if why is not None:
            return self._refuse(why)
        return StoreError(f"{self._path}: cannot write the store ({_why(exc)})")

    def __enter__(self) -> _TxConnection:
        store = self._store
        # in WAL mode SQLite would take the write, for the old file or the new: refuse first
        if store._stale or file_identity(self._path) != store._identity:
            raise self._refuse("another file is at its path, or none")
        try:
            self._conn.execute("BEGIN IMMEDIATE")
            counter = int(self._conn.execute("PRAGMA user_version").fetchone()[0])
            why = header_mismatch(self._path, store.identity, counter) if store.identity else None
            if why is not None:
                self._conn.execute("ROLLBACK")
                raise self._refuse(why)
            self._conn.execute(f"PRAGMA user_version = {(counter + 1) % 2**31}")
        except sqlite3.Error as exc:
            if self._conn.in_transaction:
                self._conn.execute("ROLLBACK")
            raise self._error(exc) from exc
        return _TxConnection(self._conn)

    def __exit__(self, exc_type: object, exc: object, tb: object) -> bool:
        try:
            if exc_type is None:
                self._conn.execute("COMMIT")
                return False
            self._conn.execute("ROLLBACK")
        except sqlite3.Error as err:
            raise self._error(err) from err
        if isinstance(exc, sqlite3.Error):
            raise self._error(exc) from exc
        return False


def _why(exc: BaseException) -> str:
    """A short reason for an SQLite or OS error (read-only files are the common case)."""
    text = str(exc) or type(exc).__name__
    if isinstance(exc, PermissionError) or "readonly" in text or "read-only" in text:
        return f"{text}; the file or its folder is read-only"
    return text


def close_connection(conn: sqlite3.Connection, path: Path, *, stale: bool) -> None:
    """Close a store's connection (a replaced file's without letting SQLite checkpoint its
    log: :func:`close_stale`), then the header descriptors once no connection is left."""
    unregister_open(path)
    if stale:
        close_stale(conn, path)
    else:
        conn.close()
    release_header_fds(path)
