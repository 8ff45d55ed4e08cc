"""Run keys hash what determines a run, not how its files are written."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import tomli_w

from switched_marl.bench.spec import RunSpec
from switched_marl.bench.suite import (
    card_run_content,
    config_hash,
    preset_run_content,
)
from switched_marl.catalogue import card_path, data_dir

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib


def _spec(preset: Path) -> RunSpec:
    return RunSpec("t", "MR-v0", "smaddpg", 0, episodes=2, eval_every=1, preset=str(preset))


def test_documenting_a_card_keeps_its_content_and_changing_it_does_not() -> None:
    card = tomllib.loads(card_path("MR-v0").read_text(encoding="utf-8"))
    documented = dict(card, description="other words", summary="other")
    documented["history"] = [*card["history"], {"version": 0, "date": "x", "change": "doc"}]
    documented["regions"] = [dict(r, description="renamed") for r in card["regions"]]
    assert card_run_content(documented) == card_run_content(card)
    changed = dict(card, tf=float(card["tf"]) * 2)
    assert card_run_content(changed) != card_run_content(card)


def test_restating_a_default_keeps_the_key_and_changing_a_value_does_not(tmp_path: Path) -> None:
    source = data_dir("algorithms") / "smaddpg.toml"
    base = tmp_path / "smaddpg.toml"
    shutil.copy(source, base)
    data = tomllib.loads(source.read_text(encoding="utf-8"))

    restated = tmp_path / "restated" / "smaddpg.toml"
    restated.parent.mkdir()
    more = dict(data)
    more["defaults"] = {**data.get("defaults", {}), "gamma": 1.0}  # the dataclass default
    restated.write_text(tomli_w.dumps(more), encoding="utf-8")

    changed = tmp_path / "changed" / "smaddpg.toml"
    changed.parent.mkdir()
    other = dict(data)
    other["envs"] = {**data["envs"], "MR-v0": {**data["envs"]["MR-v0"], "actor_lr": 3e-4}}
    changed.write_text(tomli_w.dumps(other), encoding="utf-8")

    content = preset_run_content(base, "smaddpg", "MR-v0")
    assert preset_run_content(restated, "smaddpg", "MR-v0") == content
    assert preset_run_content(changed, "smaddpg", "MR-v0") != content
    assert config_hash(_spec(restated)) == config_hash(_spec(base))
    assert config_hash(_spec(changed)) != config_hash(_spec(base))


def test_a_broken_preset_is_a_suite_error_naming_the_file(tmp_path: Path) -> None:
    from switched_marl.bench.suite import SuiteError

    bad = tmp_path / "smaddpg.toml"
    bad.write_text('[envs."MR-v0"]\nactor_lr = "fast"\n', encoding="utf-8")
    with pytest.raises(SuiteError, match="actor_lr"):
        preset_run_content(bad, "smaddpg", "MR-v0")
