"""Merge the finished runs of another store of the `paper` suite into the paper store.

    python benchmarks/results/paper/merge.py SOURCE [--store benchmarks/results/paper/bench.sqlite] [--replace] [--write]

A piece of the suite can run into a store of its own (for example a worktree's, while the
committed store is being edited). This copies every ok run of SOURCE whose key
``(suite, env, algo, seed, config_hash)`` is a run of the current `paper` suite into the
store, with its curve, in one transaction. A key the store already holds as ok is kept,
unless ``--replace`` (then the SOURCE run replaces it: e.g. the seeds of one lockstep group
measured together replace older pieces of the same runs). Failed runs are not copied.
Dry run by default; ``--write`` changes the store. Run keys that the current suite does not
have are reported and skipped: a merged store never mixes configurations.
``--drop-superseded`` also deletes the store's runs of an older configuration (a key the
current suite does not have) of every (env, algo, seed) that has an ok run with the
current key after the merge, e.g. the FO-v0 runs of a preset since changed.
"""

from __future__ import annotations

import argparse
import sqlite3
from pathlib import Path

from switched_marl.bench.store import delete_superseded
from switched_marl.bench.suite import load_suite

ROOT = Path(__file__).resolve().parents[3]
STORE = ROOT / "benchmarks" / "results" / "paper" / "bench.sqlite"
SUITE = ROOT / "benchmarks" / "suites" / "paper.toml"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", type=Path)
    parser.add_argument("--store", type=Path, default=STORE)
    parser.add_argument("--replace", action="store_true", help="SOURCE runs replace stored ones")
    parser.add_argument("--write", action="store_true", help="change the store (else dry run)")
    parser.add_argument(
        "--drop-superseded",
        action="store_true",
        help="delete runs of an older configuration whose seed now has a current run",
    )
    args = parser.parse_args(argv)
    for path in (args.source, args.store):
        if not path.is_file():
            raise SystemExit(f"{path}: no such results store")
    keys = {spec.key for spec in load_suite(SUITE).runs()}
    src = sqlite3.connect(f"file:{args.source}?mode=ro", uri=True)
    dst = sqlite3.connect(args.store)
    try:
        columns = [row[1] for row in src.execute("PRAGMA table_info(runs)") if row[1] != "id"]
        wanted = [row[1] for row in dst.execute("PRAGMA table_info(runs)") if row[1] != "id"]
        if columns != wanted:
            raise SystemExit(f"{args.source}: runs columns {columns} differ from the store's")
        rows = src.execute(
            f"SELECT id, {', '.join(columns)} FROM runs WHERE suite = 'paper' AND status = 'ok'"
        ).fetchall()
        key_at = [columns.index(c) for c in ("suite", "env_id", "algo", "seed", "config_hash")]
        copied = kept = skipped = replaced = 0
        with dst:
            for src_id, *values in rows:
                key = tuple(values[i] for i in key_at)
                label = f"{key[1]}/{key[2]}/s{key[3]}"
                if key not in keys:
                    print(f"skip {label}: not a run of the current paper suite ({key[4][:12]})")
                    skipped += 1
                    continue
                old = dst.execute(
                    "SELECT id, status FROM runs WHERE suite = ? AND env_id = ? AND algo = ? "
                    "AND seed = ? AND config_hash = ?",
                    key,
                ).fetchone()
                if old is not None and old[1] == "ok" and not args.replace:
                    print(f"keep {label}: already in the store")
                    kept += 1
                    continue
                if old is not None:
                    dst.execute("DELETE FROM curves WHERE run_id = ?", (old[0],))
                    dst.execute("DELETE FROM runs WHERE id = ?", (old[0],))
                    replaced += old[1] == "ok"
                cur = dst.execute(
                    f"INSERT INTO runs ({', '.join(columns)}) VALUES "
                    f"({', '.join('?' * len(columns))})",
                    values,
                )
                curve = src.execute(
                    "SELECT episode, J FROM curves WHERE run_id = ? ORDER BY episode", (src_id,)
                ).fetchall()
                dst.executemany(
                    "INSERT INTO curves (run_id, episode, J) VALUES (?, ?, ?)",
                    [(cur.lastrowid, ep, j) for ep, j in curve],
                )
                print(f"{'replace' if old is not None else 'copy'} {label}")
                copied += 1
            dropped = 0
            if args.drop_superseded:
                for _, env, algo, seed, h in delete_superseded(dst, "paper", keys):
                    print(f"drop {env}/{algo}/s{seed}: superseded older configuration ({h[:12]})")
                    dropped += 1
            if not args.write:
                dst.rollback()
        total = dst.execute("SELECT count(*) FROM runs WHERE suite = 'paper'").fetchone()[0]
    finally:
        src.close()
        dst.close()
    mode = "written" if args.write else "dry run, nothing written"
    print(
        f"{copied} copied ({replaced} of them replacing ok runs), {kept} kept, "
        f"{skipped} skipped, {dropped} superseded dropped; the store holds {total} paper "
        f"runs ({mode})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
