"""A results store replaced under an open connection (issue 45, reproductions 1 and 2).

A ``git checkout`` moves a new file over the store (new inode); ``cp OTHER store`` writes
new content into the same inode. In both cases the process that had the store open must
refuse to write, its write-ahead log must never be replayed onto the file now there, and
no run of either file may be lost. The holder is a real second process, as a running
``bench`` is.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from switched_marl.bench.spec import RunOutcome, RunSpec
from switched_marl.bench.store import ResultsStore, RunProvenance, StoreError

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "tests"), str(REPO)])}
PROV = RunProvenance(package_version="0", git_commit=None, machine={})


def spec(suite: str, seed: int) -> RunSpec:
    """A run key of ``suite`` (no training: the store only sees specs and outcomes)."""
    return RunSpec(suite, "FO-v0", "ddpg", seed, 10, 5, config_hash=f"h{seed}")


def fill(store: ResultsStore, suite: str, seeds: range) -> None:
    """Record one ok run per seed of ``seeds`` for ``suite``."""
    for seed in seeds:
        outcome = RunOutcome(status="ok", final_J=1.0 + seed, curve=[(0, 2.0), (10, 1.0)])
        store.record(spec(suite, seed), outcome, PROV, env_card_hash="c", env_version=0)


def runs_of(path: Path) -> dict[str, int]:
    """Runs per suite in the file at ``path``, read by a fresh connection."""
    with ResultsStore(path) as s:
        counts: dict[str, int] = {}
        for rec in s.runs(with_curves=False):
            counts[rec.suite] = counts.get(rec.suite, 0) + 1
        assert s.check_integrity() is None
    return counts


HOLDER = textwrap.dedent(
    """
    import sys
    from test_store_identity import fill
    from switched_marl.bench.store import ResultsStore, StoreError
    store = ResultsStore(sys.argv[1])
    fill(store, "old", range(3))  # committed, in the write-ahead log
    print("ready", flush=True)
    sys.stdin.readline()  # the test replaces the file now
    try:
        fill(store, "old", range(3, 4))
        print("wrote")
    except StoreError as exc:
        print("refused:", exc)
    store.close()
    """
)


def _replace_under_a_holder(tmp_path: Path, how: str) -> tuple[Path, str]:
    path = tmp_path / "s.sqlite"
    other = tmp_path / "other.sqlite"
    with ResultsStore(other) as s:
        fill(s, "new", range(2))
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(path)],
        env=ENV,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stdin is not None
    assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
    assert Path(f"{path}-wal").stat().st_size > 0  # the holder's runs are in its WAL
    if how == "mv":
        os.replace(other, path)
    else:
        shutil.copyfile(other, path)
    out, err = proc.communicate("go\n", timeout=60)
    assert proc.returncode == 0, err
    return path, out + err


def test_a_store_moved_over_an_open_one_loses_no_run(tmp_path: Path) -> None:
    """Reproduction 1: ``mv other.sqlite s.sqlite`` while a bench has ``s.sqlite`` open;
    before, the old WAL was replayed onto the new file at the next open (its runs gone)."""
    path, out = _replace_under_a_holder(tmp_path, "mv")
    assert "refused:" in out and "replaced" in out and str(path) in out, out
    assert "write-ahead log belongs to another file" in out and "moved aside" in out, out
    assert runs_of(path) == {"new": 2}  # the file that was moved there, untouched
    # the runs of the file that was replaced are kept in a copy beside it
    (kept,) = tmp_path.glob("s.sqlite.replaced-*.sqlite")
    assert kept.name in out
    assert runs_of(kept) == {"old": 3}


def test_a_store_copied_over_an_open_one_loses_no_run(tmp_path: Path) -> None:
    """Reproduction 2: ``cp other.sqlite s.sqlite`` (the same inode) while a bench has it
    open; before, nothing noticed, the bench wrote on and the copied-in runs were lost."""
    path, out = _replace_under_a_holder(tmp_path, "cp")
    assert "refused:" in out and "replaced" in out, out
    assert "write-ahead log belongs to another file" in out and "moved aside" in out, out
    assert runs_of(path) == {"new": 2}  # before: {"old": 4}
    assert len(list(tmp_path.glob("s.sqlite-wal.stale-*"))) == 1  # moved aside, not deleted


def test_a_copy_of_the_same_store_copied_back_is_noticed(tmp_path: Path) -> None:
    """An older copy of the same store (same identity) copied over the open one: its
    commit counter is behind the write-ahead log, so the write is refused."""
    path = tmp_path / "s.sqlite"
    backup = tmp_path / "backup.sqlite"
    with ResultsStore(path) as s:
        fill(s, "a", range(2))
    shutil.copyfile(path, backup)
    with pytest.warns(UserWarning, match="write-ahead log"), ResultsStore(path) as s:
        s._conn.execute("PRAGMA wal_autocheckpoint = 0")
        fill(s, "a", range(2, 4))
        s._conn.execute("PRAGMA wal_checkpoint(PASSIVE)")  # the main file holds 4 runs
        fill(s, "a", range(4, 5))
        shutil.copyfile(backup, path)
        with pytest.raises(StoreError, match="commit counter"):
            fill(s, "a", range(5, 6))
    assert runs_of(path) == {"a": 2}


def test_a_killed_writers_wal_is_kept_and_replayed(tmp_path: Path) -> None:
    """The ordinary case must stay as it was: a process killed with its runs in the WAL
    leaves them to the next open (the WAL belongs to the file, so it is replayed)."""
    path = tmp_path / "s.sqlite"
    script = (
        "import os, sys\nfrom test_store_identity import fill\n"
        "from switched_marl.bench.store import ResultsStore\n"
        "s = ResultsStore(sys.argv[1])\nfill(s, 'k', range(3))\nos._exit(9)\n"
    )
    proc = subprocess.run([sys.executable, "-c", script, str(path)], env=ENV, timeout=60)
    assert proc.returncode == 9
    assert Path(f"{path}-wal").stat().st_size > 0
    assert runs_of(path) == {"k": 3}
    assert not list(tmp_path.glob("*.stale-*"))


def test_a_foreign_wal_with_a_live_holder_is_refused(tmp_path: Path) -> None:
    """A stale WAL that another connection still holds is not moved (it would break that
    connection): the open is refused with the reason."""
    path = tmp_path / "s.sqlite"
    other = tmp_path / "other.sqlite"
    with ResultsStore(other) as s:
        fill(s, "new", range(1))
    holder = ResultsStore(path)
    fill(holder, "old", range(2))
    shutil.copyfile(other, path)
    try:
        with pytest.raises(StoreError, match="still open"):
            ResultsStore(path)
    finally:
        with pytest.warns(UserWarning, match="write-ahead log"):
            holder.close()  # it sees the file changed: no checkpoint into it
    assert runs_of(path) == {"new": 1}


def test_the_raw_header_carries_the_store_identity(tmp_path: Path) -> None:
    """The identity is in the main file's header (application_id), readable without
    SQLite, and stays the same across opens."""
    path = tmp_path / "s.sqlite"
    with ResultsStore(path) as s:
        ident = s.identity
    with sqlite3.connect(path) as con:
        assert con.execute("PRAGMA application_id").fetchone()[0] == ident != 0
    con.close()
    with ResultsStore(path) as s:
        assert s.identity == ident


def test_the_wal_reader_follows_sqlites_checksums(tmp_path: Path) -> None:
    """The vectorised checksum gives the frames the plain one does (SQLite's step, word by
    word), and a frame whose bytes are damaged ends the log there, as SQLite ends it."""
    import struct

    from switched_marl.bench.store_file import _checksum, _page1, wal_page1_frames

    path = tmp_path / "w.sqlite"
    script = (
        "import os, sys\nfrom test_store_identity import fill\n"
        "from switched_marl.bench.store import ResultsStore\n"
        "s = ResultsStore(sys.argv[1])\nfill(s, 'w', range(40))\nos._exit(0)\n"
    )
    subprocess.run([sys.executable, "-c", script, str(path)], env=ENV, timeout=60, check=True)
    wal = Path(f"{path}-wal")
    data = wal.read_bytes()
    magic, _, size, _, salt1, salt2, _, _ = struct.unpack_from(">8I", data, 0)
    s, at, plain, pending = _checksum(data[:24], magic & 1 == 1, 0, 0), 32, [], []
    while at + 24 + size <= len(data):
        pgno, commit, f1, f2, c0, c1 = struct.unpack_from(">6I", data, at)
        s = _checksum(data[at : at + 8] + data[at + 24 : at + 24 + size], magic & 1 == 1, *s)
        if (f1, f2) != (salt1, salt2) or s != (c0, c1):
            break
        pending += [_page1(data[at + 24 : at + 124])] if pgno == 1 else []
        plain, pending = (plain + pending, []) if commit else (plain, pending)
        at += 24 + size
    frames = wal_page1_frames(wal)
    assert frames == plain and len(frames) == 41  # the schema's transaction and 40 runs
    damaged = bytearray(data)
    damaged[32 + 20 * (24 + size) + 500] ^= 0xFF  # a byte of the 21st frame's page
    wal.write_bytes(bytes(damaged))
    assert len(wal_page1_frames(wal)) < len(frames)


@pytest.mark.parametrize("how", ["mv", "cp"])
def test_a_holder_that_exits_without_closing_loses_no_run(tmp_path: Path, how: str) -> None:
    """A process that never writes again and ends without ``close()``: SQLite's own close
    at exit would checkpoint its log into the file now there (cp); it must not."""
    path, other = tmp_path / "s.sqlite", tmp_path / "other.sqlite"
    with ResultsStore(other) as s:
        fill(s, "new", range(2))
    script = (
        "import sys\nfrom test_store_identity import fill\n"
        "from switched_marl.bench.store import ResultsStore\n"
        "store = ResultsStore(sys.argv[1])\nfill(store, 'old', range(3))\n"
        "print('ready', flush=True)\nsys.stdin.readline()\n"  # exits with the store open
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script, str(path)],
        env=ENV,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    if how == "mv":
        os.replace(other, path)
    else:
        shutil.copyfile(other, path)
    _, err = proc.communicate("go\n", timeout=60)
    assert proc.returncode == 0, err
    assert runs_of(path) == {"new": 2}  # before this fix (cp): {"old": 3}
