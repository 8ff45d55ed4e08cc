"""Rows copied and deleted on an open store connection (inside the caller's transaction):
the SQL behind :meth:`~switched_marl.bench.store.ResultsStore.merge_from` and
:meth:`~switched_marl.bench.store.ResultsStore.drop_superseded`."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from switched_marl.bench.spec import canonical_json

if TYPE_CHECKING:
    from switched_marl.bench.store import RunRecord

__all__ = ["delete_superseded"]


def delete_superseded(
    conn: Any,
    suite: str,
    current_keys: set[tuple[str, str, str, int, str]],
    write: bool = True,
) -> list[tuple[str, str, str, int, str]]:
    """:meth:`ResultsStore.drop_superseded` on an open connection (``sqlite3`` or the
    store's, inside the caller's transaction); deletes the curves too, so it does not
    rely on ``PRAGMA foreign_keys``."""
    stored = conn.execute(
        "SELECT id, suite, env_id, algo, seed, config_hash, status FROM runs WHERE suite = ?",
        (suite,),
    ).fetchall()
    current = {
        (env, algo, seed)
        for _, su, env, algo, seed, h, status in stored
        if (su, env, algo, seed, h) in current_keys and status == "ok"
    }
    dropped = []
    for run_id, su, env, algo, seed, h, _ in stored:
        if (su, env, algo, seed, h) not in current_keys and (env, algo, seed) in current:
            if write:
                conn.execute("DELETE FROM curves WHERE run_id = ?", (run_id,))
                conn.execute("DELETE FROM runs WHERE id = ?", (run_id,))
            dropped.append((su, env, algo, seed, h))
    return dropped


def _insert_record(conn: Any, rec: RunRecord) -> None:
    """Insert ``rec`` (from another store) with its curve, keeping every stored field."""
    cur = conn.execute(
        "INSERT INTO runs (suite, env_id, algo, seed, config_hash, config_json, status, "
        "reason, message, final_J, wall_time_s, episodes, agent_stats_json, extra_json, "
        "package_version, env_version, env_card_hash, git_commit, machine_json, "
        "finished_at) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
        (
            rec.suite,
            rec.env_id,
            rec.algo,
            rec.seed,
            rec.config_hash,
            canonical_json(rec.config),
            rec.status,
            rec.reason,
            rec.message,
            rec.final_J,
            rec.wall_time_s,
            rec.episodes,
            canonical_json(rec.agent_stats),
            canonical_json(rec.extra),
            rec.package_version,
            rec.env_version,
            rec.env_card_hash,
            rec.git_commit,
            canonical_json(rec.machine),
            rec.finished_at,
        ),
    )
    conn.executemany(
        "INSERT INTO curves (run_id, episode, J) VALUES (?, ?, ?)",
        [(cur.lastrowid, int(ep), j) for ep, j in rec.curve],
    )
