"""Re-key the runs of the paper store after a change of how run keys are computed.

The store's unique key holds ``config_hash`` (``switched_marl.bench.suite.config_hash``).
Until git 2615b46 the preset file entered that hash as its raw bytes, so editing a
comment of ``algorithms/*.toml`` orphaned every stored run; it now enters as its parsed
TOML. Later only the preset's tables that configure the run's env
enter (``switched_marl.bench.suite.preset_tables_for``), so editing the FO-v0 table of
``algorithms/ddpg.toml`` no longer orphans the MR-v0 DDPG runs. This script gives each
stored run of the ``paper`` suite (or ``--suite``) the current key of the same (env, algorithm, seed), but
only when the run provably had the same configuration:

- its stored run config (``config_json``: env, algorithm, budget, evaluation interval,
  overrides, run settings) equals the current spec's, and
- the preset file's tables for the run's env and the env card at the run's own git
  commit (``git_commit``, the ``-dirty`` suffix stripped) parse to the same TOML as now
  (the card without its ``reference`` table, as ``card_config_hash``).

Anything else is left as it is and reported. Dry run by default; ``--write`` updates.

    python benchmarks/results/paper/rekey.py [--suite paper] [--store benchmarks/results/paper/bench.sqlite] [--write]

(``--suite quick --store benchmarks/results/quick/bench.sqlite`` for another suite's store.)
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import subprocess
from pathlib import Path

import tomllib

from switched_marl.bench.suite import load_suite, preset_tables_for

ROOT = Path(__file__).resolve().parents[3]
STORE = ROOT / "benchmarks" / "results" / "paper" / "bench.sqlite"


def _toml_at(commit: str, rel: str) -> dict | None:
    proc = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{commit}:{rel}"],
        capture_output=True,
        text=True,
        check=False,
    )
    return tomllib.loads(proc.stdout) if proc.returncode == 0 else None


def _card(data: dict | None) -> dict | None:
    if data is not None:
        data = dict(data)
        data.pop("reference", None)
    return data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="paper")
    ap.add_argument("--store", type=Path, default=STORE)
    ap.add_argument("--write", action="store_true", help="update the store (default: report)")
    args = ap.parse_args()
    specs = {(s.env_id, s.algo, s.seed): s for s in load_suite(args.suite).runs()}
    con = sqlite3.connect(args.store)
    rows = con.execute(
        "SELECT id, env_id, algo, seed, config_hash, config_json, git_commit FROM runs "
        "WHERE suite = ?",
        (args.suite,),
    ).fetchall()
    updates = []
    for run_id, env_id, algo, seed, key, config_json, commit in rows:
        spec = specs.get((env_id, algo, seed))
        label = f"{env_id}/{algo}/s{seed} (run {run_id})"
        if spec is None:
            print(f"{label}: not a run of the current {args.suite} suite, left alone")
            continue
        if key == spec.config_hash:
            print(f"{label}: already has the current key")
            continue
        if json.loads(config_json) != json.loads(json.dumps(spec.config(), default=str)):
            print(f"{label}: its run config differs from the current spec, left alone")
            continue
        at = (commit or "").removesuffix("-dirty")
        preset = f"algorithms/{algo}.toml" if spec.preset is None else spec.preset
        card = f"envs/{env_id}.toml"
        then = _toml_at(at, preset)
        now = tomllib.loads((ROOT / preset).read_text())
        same_preset = then is not None and preset_tables_for(then, env_id) == preset_tables_for(
            now, env_id
        )
        same_card = _card(_toml_at(at, card)) == _card(tomllib.loads((ROOT / card).read_text()))
        if not (at and same_preset and same_card):
            print(f"{label}: preset or card at {at or '(no commit)'} differs, left alone")
            continue
        print(f"{label}: same configuration at {commit}: {key[:12]} -> {spec.config_hash[:12]}")
        updates.append((spec.config_hash, run_id))
    if args.write and updates:
        with con:
            con.executemany("UPDATE runs SET config_hash = ? WHERE id = ?", updates)
    print(f"{len(updates)} of {len(rows)} runs re-keyed" + ("" if args.write else " (dry run)"))


if __name__ == "__main__":
    main()
