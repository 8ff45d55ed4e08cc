"""The results store: one embedded SQLite file, written only by the runner's parent process.

Schema (version :data:`SCHEMA_VERSION`, kept in the ``meta`` table; opening an older store
applies :data:`MIGRATIONS` in order, a newer one is refused)::

    meta(key PRIMARY KEY, value)                    schema_version, created_with
    runs(id, suite, env_id, algo, seed, config_hash, UNIQUE(suite, env_id, algo, seed, config_hash),
         config_json, status 'ok'|'failed', reason, message, final_J, wall_time_s,
         episodes, agent_stats_json, extra_json, package_version, env_version,
         env_card_hash (sha256 of the card file), git_commit, machine_json, finished_at)
    curves(run_id -> runs.id ON DELETE CASCADE, episode, J (NULL: NaN), PRIMARY KEY(run_id, episode))

A finished run and its evaluation curve are written in one transaction, so a killed runner
leaves either the whole run or nothing. Opening a store runs SQLite's ``PRAGMA quick_check``
first, so a damaged file is refused (naming it) before anything trains, not when the
first result is written. Every SQLite or file-system error is a :class:`StoreError` whose
one-line message names the file. WAL mode lets readers (leaderboard, export) read
while a suite is running. Workers never open the store: they return outcomes to the
parent, which is the only writer, so concurrent workers cannot corrupt it.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import math
import random
import secrets
import sqlite3
import time
import urllib.parse
import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from switched_marl.bench.spec import RunOutcome, RunSpec, canonical_json
from switched_marl.bench.store_file import (
    REPLACED,
    DuplicateRunError,
    StoreError,
    _Transaction,
    _TxConnection,
    _why,
    close_connection,
    file_identity,
    header_mismatch,
    held_elsewhere,
    keep_replaced,
    move_wal_aside,
    register_open,
    wal_mismatch,
)
from switched_marl.bench.store_rows import _insert_record, delete_superseded

__all__ = [
    "MIGRATIONS",
    "REPLACED",
    "SCHEMA_VERSION",
    "DuplicateRunError",
    "ResultsStore",
    "RunProvenance",
    "RunRecord",
    "StoreError",
    "delete_superseded",
    "file_identity",
]

SCHEMA_VERSION = 1

_SCHEMA_V1 = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    suite TEXT NOT NULL,
    env_id TEXT NOT NULL,
    algo TEXT NOT NULL,
    seed INTEGER NOT NULL,
    config_hash TEXT NOT NULL,
    config_json TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('ok', 'failed')),
    reason TEXT NOT NULL DEFAULT '',
    message TEXT NOT NULL DEFAULT '',
    final_J REAL,
    wall_time_s REAL NOT NULL,
    episodes INTEGER NOT NULL,
    agent_stats_json TEXT NOT NULL DEFAULT '{}',
    extra_json TEXT NOT NULL DEFAULT '{}',
    package_version TEXT NOT NULL,
    env_version INTEGER,
    env_card_hash TEXT NOT NULL,
    git_commit TEXT,
    machine_json TEXT NOT NULL DEFAULT '{}',
    finished_at REAL NOT NULL,
    UNIQUE (suite, env_id, algo, seed, config_hash)
);
CREATE TABLE IF NOT EXISTS curves (
    run_id INTEGER NOT NULL REFERENCES runs(id) ON DELETE CASCADE,
    episode INTEGER NOT NULL,
    J REAL,
    PRIMARY KEY (run_id, episode)
);
CREATE INDEX IF NOT EXISTS runs_by_suite ON runs (suite, env_id, algo);
"""

# MIGRATIONS[v] upgrades a store from schema version v to v + 1 (inside one transaction).
# Add an entry and bump SCHEMA_VERSION whenever the schema changes; never edit old entries.
MIGRATIONS: dict[int, Callable[[sqlite3.Connection], None]] = {}


@dataclass(frozen=True)
class RunProvenance:
    """Where a run's numbers come from (computed once per suite by the parent)."""

    package_version: str
    git_commit: str | None
    machine: dict[str, Any]


@dataclass
class RunRecord:
    """One row of ``runs`` with its curve, as read back from the store."""

    id: int
    suite: str
    env_id: str
    algo: str
    seed: int
    config_hash: str
    config: dict[str, Any]
    status: str
    reason: str
    message: str
    final_J: float | None
    wall_time_s: float
    episodes: int
    agent_stats: dict[str, Any]
    extra: dict[str, Any]
    package_version: str
    env_version: int | None
    env_card_hash: str
    git_commit: str | None
    machine: dict[str, Any]
    finished_at: float
    curve: list[tuple[int, float]] = field(default_factory=list)


class ResultsStore:
    """A results store at ``path`` (created with its folder if missing).

    Use as a context manager or call :meth:`close`. Only one process should write (the
    runner's parent); any number may read.
    """

    def __init__(self, path: str | Path, *, check: bool = True, readonly: bool = False) -> None:
        self.path = Path(path)
        self.readonly = readonly
        #: the random identity in the file's header (``application_id``; 0: none yet)
        self.identity = 0
        self._stale = False
        if self.path.is_dir():
            raise StoreError(f"{self.path}: is a folder, not a results store file")
        if readonly and not self.path.is_file():
            raise StoreError(f"{self.path}: no results store there")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"{self.path}: cannot create its folder ({_why(exc)})") from exc
        self._guard_wal()
        try:
            # isolation_level=None: transactions are explicit (BEGIN IMMEDIATE ... COMMIT);
            # read-only: mode=ro, so a foreign file is never switched to WAL mode
            target = f"file:{urllib.parse.quote(str(self.path))}?mode=ro" if readonly else None
            self._conn = sqlite3.connect(
                target or self.path, timeout=60.0, isolation_level=None, uri=readonly
            )
        except sqlite3.Error as exc:
            raise StoreError(f"{self.path}: cannot open the results store ({exc})") from exc
        self._closed = False
        _LIVE.add(self)
        register_open(self.path)
        self._identity = file_identity(self.path)
        try:
            self._conn.execute("PRAGMA foreign_keys = ON")
            if not readonly:
                self._conn.execute("PRAGMA journal_mode = WAL")
                self._conn.execute("PRAGMA synchronous = NORMAL")
            if check:
                self.check_integrity()
            self._init_schema()
        except StoreError:
            self._close_connection()
            raise
        except sqlite3.OperationalError as exc:  # a full disk, a read-only file
            self._close_connection()
            raise StoreError(f"{self.path}: cannot write the store ({_why(exc)})") from exc
        except sqlite3.DatabaseError as exc:
            self._close_connection()
            raise StoreError(f"{self.path}: not a usable SQLite results store ({exc})") from exc

    def _guard_wal(self) -> None:
        """Move a write-ahead log that belongs to another file aside before SQLite opens
        the store and replays it (:mod:`~switched_marl.bench.store_file`)."""
        why = wal_mismatch(self.path)
        if why is None:
            return
        holder = held_elsewhere(self.path)
        if holder is not None:
            raise StoreError(
                f"{self.path}: its write-ahead log {self.path.name}-wal belongs to another "
                f"file ({why}) and is still open ({holder}); end that and rerun"
            )
        move_wal_aside(self.path, why)

    def check_integrity(self) -> None:
        """Raise :class:`StoreError` unless SQLite's ``PRAGMA quick_check`` passes."""
        try:
            rows = [r[0] for r in self._conn.execute("PRAGMA quick_check")]
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: the store file is damaged ({exc})") from exc
        if rows != ["ok"]:
            raise StoreError(
                f"{self.path}: the store file is damaged (quick_check: {'; '.join(rows[:3])}); "
                "nothing was trained. Restore it from a copy, or `sqlite3 FILE .recover`"
            )

    # -- lifecycle ------------------------------------------------------------------------
    def close(self) -> None:
        """Close the connection; if the file was replaced meanwhile, without letting SQLite
        checkpoint this connection's log into the file now there. A store never closed is
        closed so at exit or when collected (SQLite's own close would checkpoint)."""
        if self._closed:
            return
        if not self.readonly and not self._stale and self.replaced_why() is not None:
            self._stale = True
        self._close_connection()

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            with contextlib.suppress(Exception):
                self.close()

    def _close_connection(self) -> None:
        self._closed = True
        _LIVE.discard(self)
        close_connection(self._conn, self.path, stale=self._stale)

    def replaced_why(self) -> str | None:
        """Why the file at :attr:`path` is no longer the one this store opened (moved
        over, removed, or another content copied in), or None."""
        if file_identity(self.path) != self._identity:
            return "another file is at its path, or none"
        if not self.identity:
            return None
        try:
            counter = int(self._conn.execute("PRAGMA user_version").fetchone()[0])
        except sqlite3.Error:
            return None
        return header_mismatch(self.path, self.identity, counter)

    def _on_replaced(self, why: str) -> str:
        """Stop writing for good; keep the replaced file's runs if this connection can
        still read them (a file moved over the store leaves the old one open here)."""
        self._stale = True
        if file_identity(self.path) == self._identity:
            return why  # the content was overwritten in place: nothing left to read
        return f"{why}; {keep_replaced(self._conn, self.path)}"

    def __enter__(self) -> ResultsStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _transaction(self) -> _Transaction:
        if self.readonly:
            raise StoreError(f"{self.path}: opened read-only, not written")
        return _Transaction(self)

    def _transaction_if(self, write: bool) -> Any:
        """A write transaction, or (``write=False``, a listing) the connection as it is."""
        return self._transaction() if write else contextlib.nullcontext(_TxConnection(self._conn))

    def _init_schema(self) -> None:
        if self.readonly:
            self.identity = int(self._conn.execute("PRAGMA application_id").fetchone()[0])
            self._check_version(self._conn)
            return
        self.identity = int(self._conn.execute("PRAGMA application_id").fetchone()[0])
        if not self.identity:  # a new store, or one from before identities
            identity = random.SystemRandom().randint(1, 2**31 - 1)
            with self._transaction() as conn:
                conn.execute(f"PRAGMA application_id = {identity}")
            # into the file's header now, so a file without the identity is never this one
            self._conn.execute("PRAGMA wal_checkpoint(PASSIVE)")
            self.identity = identity  # checked from now on (a failed write above is no swap)
        with self._transaction() as conn:
            has_meta = conn.execute(
                "SELECT 1 FROM sqlite_master WHERE type='table' AND name='meta'"
            ).fetchone()
            if not has_meta:
                conn.executescript_in_tx(_SCHEMA_V1)
                conn.execute(
                    "INSERT INTO meta VALUES ('schema_version', ?), ('created_with', ?)",
                    (str(SCHEMA_VERSION), _package_version()),
                )
                return
            version = self._check_version(conn)
            while version < SCHEMA_VERSION:
                if version not in MIGRATIONS:
                    raise StoreError(f"{self.path}: no migration from schema version {version}")
                MIGRATIONS[version](conn.raw)
                version += 1
                conn.execute("UPDATE meta SET value=? WHERE key='schema_version'", (str(version),))

    def _check_version(self, conn: Any) -> int:
        """The file's schema version; :class:`StoreError` if it is missing, not an
        integer, or newer than this package's."""
        try:
            row = conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        except sqlite3.OperationalError as exc:
            raise StoreError(f"{self.path}: not a results store ({exc})") from exc
        if row is None:
            raise StoreError(f"{self.path}: 'meta' table has no schema_version")
        try:
            version = int(row[0])
        except (TypeError, ValueError):
            raise StoreError(
                f"{self.path}: field 'meta.schema_version' = {row[0]!r} is not an integer"
            ) from None
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{self.path}: schema version {version} is newer than this package's "
                f"{SCHEMA_VERSION}; upgrade switched-marl to read it"
            )
        return version

    def checkpoint_key(self) -> str | None:
        """The secret that seals this store's training checkpoints
        (:mod:`~switched_marl.bench.seal`), made on first use; None when read-only."""
        row = self._conn.execute("SELECT value FROM meta WHERE key='checkpoint_key'").fetchone()
        if row is not None or self.readonly:
            return None if row is None else str(row[0])
        key = secrets.token_hex(32)
        with self._transaction() as conn:
            conn.execute("INSERT OR IGNORE INTO meta VALUES ('checkpoint_key', ?)", (key,))
            row = conn.execute("SELECT value FROM meta WHERE key='checkpoint_key'").fetchone()
        return str(row[0])

    @property
    def schema_version(self) -> int:
        """The schema version recorded in the file."""
        row = self._conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        return int(row[0])

    # -- writing --------------------------------------------------------------------------
    def record(
        self,
        spec: RunSpec,
        outcome: RunOutcome,
        provenance: RunProvenance,
        *,
        env_card_hash: str,
        env_version: int | None,
    ) -> int:
        """Write a finished run and its curve in one transaction; returns the run id.

        A failed run with the same key is replaced (a retry); an ok one raises
        :class:`DuplicateRunError`, so a result is never stored twice.
        """
        _check_env(self.path, spec.env_id)
        with self._transaction() as conn:
            row = conn.execute(
                "SELECT id, status FROM runs WHERE suite=? AND env_id=? AND algo=? AND seed=? "
                "AND config_hash=?",
                spec.key,
            ).fetchone()
            if row is not None:
                if row[1] == "ok":
                    raise DuplicateRunError(f"{self.path}: run {spec.label} is already stored")
                conn.execute("DELETE FROM runs WHERE id=?", (row[0],))
            cur = conn.execute(
                "INSERT INTO runs (suite, env_id, algo, seed, config_hash, config_json, status, "
                "reason, message, final_J, wall_time_s, episodes, agent_stats_json, extra_json, "
                "package_version, env_version, env_card_hash, git_commit, machine_json, "
                "finished_at) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (
                    *spec.key,
                    canonical_json(spec.config()),
                    outcome.status,
                    outcome.reason,
                    outcome.message,
                    _real(outcome.final_J),
                    float(outcome.wall_time_s),
                    spec.episodes,
                    canonical_json(outcome.agent_stats),
                    canonical_json(outcome.extra),
                    provenance.package_version,
                    env_version,
                    env_card_hash,
                    provenance.git_commit,
                    canonical_json(provenance.machine),
                    time.time(),
                ),
            )
            run_id = int(cur.lastrowid or 0)
            conn.executemany(
                "INSERT INTO curves (run_id, episode, J) VALUES (?, ?, ?)",
                [(run_id, int(ep), _real(j)) for ep, j in outcome.curve],
            )
        return run_id

    def drop_superseded(
        self, suite: str, current_keys: set[tuple[str, str, str, int, str]], write: bool = True
    ) -> list[tuple[str, str, str, int, str]]:
        """Delete the runs of ``suite`` from an older configuration: a key not in
        ``current_keys`` (e.g. ``{s.key for s in load_suite(suite).runs()}``) whose
        (env, algorithm, seed) has an ok run with a current key. Returns their keys;
        ``write=False`` only lists them. Runs without a current replacement stay."""
        with self._transaction_if(write) as conn:
            return delete_superseded(conn, suite, current_keys, write=write)

    def merge_from(
        self,
        source: ResultsStore,
        keys: set[tuple[str, str, str, int, str]] | None = None,
        *,
        replace: bool = False,
        write: bool = True,
    ) -> list[tuple[str, tuple[str, str, str, int, str]]]:
        """Copy the ok runs of ``source`` (those whose key is in ``keys``, when given) into
        this store with their curves and provenance, in one transaction. A key stored here
        as ok is kept unless ``replace``; a failed one is replaced. Returns ``(action, key)``
        per source run, action ``copy`` | ``replace`` | ``keep`` | ``skip`` (not in
        ``keys``); ``write=False`` only lists them."""
        actions: list[tuple[str, tuple[str, str, str, int, str]]] = []
        with self._transaction_if(write) as conn:
            for rec in source.runs():
                if rec.status != "ok":
                    continue
                key = (rec.suite, rec.env_id, rec.algo, rec.seed, rec.config_hash)
                _check_env(source.path, rec.env_id)
                if keys is not None and key not in keys:
                    actions.append(("skip", key))
                    continue
                old = conn.execute(
                    "SELECT id, status FROM runs WHERE suite=? AND env_id=? AND algo=? AND seed=? "
                    "AND config_hash=?",
                    key,
                ).fetchone()
                if old is not None and old[1] == "ok" and not replace:
                    actions.append(("keep", key))
                    continue
                actions.append(("replace" if old is not None and old[1] == "ok" else "copy", key))
                if write:
                    if old is not None:
                        conn.execute("DELETE FROM curves WHERE run_id = ?", (old[0],))
                        conn.execute("DELETE FROM runs WHERE id = ?", (old[0],))
                    _insert_record(conn, rec)
        return actions

    def rekey(self, updates: list[tuple[int, str]]) -> int:
        """Give the runs ``(run id, new config_hash)`` their new keys, in one transaction
        (``switched-marl store rekey`` decides which runs provably kept their config)."""
        with self._transaction() as conn:
            for run_id, new_hash in updates:
                conn.execute("UPDATE runs SET config_hash = ? WHERE id = ?", (new_hash, run_id))
        return len(updates)

    def delete_failed(self, suite: str | None = None) -> int:
        """Delete failed runs (of ``suite``, or all) so that a rerun redoes them."""
        with self._transaction() as conn:
            if suite is None:
                cur = conn.execute("DELETE FROM runs WHERE status='failed'")
            else:
                cur = conn.execute("DELETE FROM runs WHERE status='failed' AND suite=?", (suite,))
            return cur.rowcount

    # -- reading --------------------------------------------------------------------------
    def finished_keys(self, include_failed: bool = True) -> set[tuple[str, str, str, int, str]]:
        """Keys of stored runs (ok, and failed unless ``include_failed`` is false)."""
        sql = "SELECT suite, env_id, algo, seed, config_hash FROM runs"
        if not include_failed:
            sql += " WHERE status='ok'"
        return {tuple(r) for r in self._conn.execute(sql)}  # type: ignore[misc]

    def has_run(self, key: tuple[str, str, str, int, str], include_failed: bool = True) -> bool:
        """Whether a run with ``key`` is stored (ok, or failed unless ``include_failed``)."""
        sql = "SELECT status FROM runs WHERE suite=? AND env_id=? AND algo=? AND seed=? "
        sql += "AND config_hash=?"
        row = self._conn.execute(sql, key).fetchone()
        return row is not None and (include_failed or row[0] == "ok")

    def suites(self) -> list[str]:
        """Names of the suites with runs in the store."""
        return [r[0] for r in self._conn.execute("SELECT DISTINCT suite FROM runs ORDER BY suite")]

    def runs(self, suite: str | None = None, with_curves: bool = True) -> list[RunRecord]:
        """Every stored run (of ``suite``, or all), in insertion order."""
        cols = (
            "id, suite, env_id, algo, seed, config_hash, config_json, status, reason, message, "
            "final_J, wall_time_s, episodes, agent_stats_json, extra_json, package_version, "
            "env_version, env_card_hash, git_commit, machine_json, finished_at"
        )
        sql = f"SELECT {cols} FROM runs"
        params: tuple[Any, ...] = ()
        if suite is not None:
            sql += " WHERE suite=?"
            params = (suite,)
        records = []
        for r in self._conn.execute(sql + " ORDER BY id", params):
            records.append(
                RunRecord(
                    id=r[0],
                    suite=r[1],
                    env_id=r[2],
                    algo=r[3],
                    seed=r[4],
                    config_hash=r[5],
                    config=json.loads(r[6]),
                    status=r[7],
                    reason=r[8],
                    message=r[9],
                    final_J=r[10],
                    wall_time_s=r[11],
                    episodes=r[12],
                    agent_stats=json.loads(r[13]),
                    extra=json.loads(r[14]),
                    package_version=r[15],
                    env_version=r[16],
                    env_card_hash=r[17],
                    git_commit=r[18],
                    machine=json.loads(r[19]),
                    finished_at=r[20],
                )
            )
        if with_curves and records:
            by_id = {rec.id: rec for rec in records}
            for run_id, episode, j in self._conn.execute(
                "SELECT run_id, episode, J FROM curves ORDER BY run_id, episode"
            ):
                if run_id in by_id:
                    by_id[run_id].curve.append((episode, j))
        return records

    def count(self) -> int:
        """Number of stored runs."""
        return int(self._conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0])


#: stores not yet closed: closed by :meth:`ResultsStore.close` at exit (before the module
#: teardown, when SQLite's own close would checkpoint a replaced file's log into it)
_LIVE: weakref.WeakSet[ResultsStore] = weakref.WeakSet()


@atexit.register
def _close_live_stores() -> None:
    for store in list(_LIVE):
        with contextlib.suppress(Exception):
            store.close()


def _check_env(path: Path, env_id: str) -> None:
    """A run's env must be a catalogue id or a card path (ids become file names)."""
    from switched_marl.catalogue import EnvIdError, check_env_id, is_card_path

    if not is_card_path(env_id):
        try:
            check_env_id(env_id)
        except EnvIdError as exc:
            raise StoreError(f"{path}: a run's field 'env_id': {exc}") from None


def _real(value: float | None) -> float | None:
    """A float for SQLite: NaN becomes NULL (SQLite would do so silently); inf is kept."""
    if value is None:
        return None
    value = float(value)
    return None if math.isnan(value) else value


def _package_version() -> str:
    from switched_marl import __version__

    return __version__


def iter_curve_rows(records: list[RunRecord]) -> Iterator[tuple[RunRecord, int, float]]:
    """``(record, episode, J)`` for every curve point of ``records``."""
    for rec in records:
        for episode, j in rec.curve:
            yield rec, episode, j
