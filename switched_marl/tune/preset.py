"""Tuned-track presets: a study's best configuration as ``algorithms/tuned/<algo>.toml``.

Same layout as a `paper` preset (:mod:`switched_marl.algorithms.presets`) plus a top-level
``track = "tuned"`` and, per env, an ``[envs."ID".provenance]`` table: study, trials run,
best value, budget, tuning seeds, search space, package version and date. Writing one env
keeps the file's other envs.
"""

from __future__ import annotations

import datetime
import sys
from pathlib import Path
from typing import Any

import tomli_w

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["PROVENANCE_KEYS", "read_provenance", "write_tuned_preset"]

#: What every tuned env table's provenance holds (tests/test_protocol.py checks it).
PROVENANCE_KEYS = (
    "study",
    "trials_run",
    "best_value",
    "budget",
    "tuning_seeds",
    "search_space",
    "package_version",
    "date",
)

_HEADER = """\
# Tuned-track presets of {algo}: written by `switched-marl tune`, do not edit by hand.
# Each env table is the best trial of one Optuna study; its provenance table says which
# (study, trials run, best value, budget, tuning seeds, search space, version, date).
# The protocol: docs/protocol.md.
"""


def write_tuned_preset(
    path: str | Path,
    algo: str,
    env_id: str,
    overrides: dict[str, Any],
    train: dict[str, Any],
    provenance: dict[str, Any],
) -> Path:
    """Write (or replace) ``env_id``'s table of ``algo``'s tuned preset file ``path``."""
    from switched_marl import __version__

    path = Path(path)
    data: dict[str, Any] = {"track": "tuned", "envs": {}}
    if path.is_file():
        data = tomllib.loads(path.read_text(encoding="utf-8"))
        data.setdefault("envs", {})
        data["track"] = "tuned"
    table: dict[str, Any] = dict(overrides)
    if train:
        table["train"] = dict(train)
    table["provenance"] = {
        **provenance,
        "package_version": __version__,
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    }
    data["envs"][env_id] = table
    data["envs"] = dict(sorted(data["envs"].items()))
    path.parent.mkdir(parents=True, exist_ok=True)
    text = _HEADER.format(algo=algo) + "\n" + tomli_w.dumps(data)
    path.write_text(text, encoding="utf-8")
    return path


def read_provenance(path: str | Path) -> dict[str, dict[str, Any]]:
    """``{env_id: provenance}`` of a tuned preset file ({} for a `paper` preset)."""
    data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    if data.get("track") != "tuned":
        return {}
    return {env: dict(t.get("provenance", {})) for env, t in data.get("envs", {}).items()}
