"""The catalogue track: its suite, its presets (one per algorithm for every card) and the
paper-claims table generated from the committed stores."""

from __future__ import annotations

from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from switched_marl.algorithms.ddpg import DDPGConfig, SMADDPGConfig
from switched_marl.algorithms.presets import resolve
from switched_marl.bench.protocol import preset_track
from switched_marl.bench.suite import load_suite
from switched_marl.catalogue import data_dir, env_ids

ROOT = Path(__file__).resolve().parents[1]


def test_the_catalogue_suite_covers_every_card_with_ten_untuned_seeds():
    suite = load_suite("catalogue", algorithms=lambda name: None)
    runs = suite.runs()
    assert {r.env_id for r in runs} == set(env_ids())
    assert {r.seed for r in runs} == set(range(10))  # tuning seeds are >= 1000
    assert {r.episodes for r in runs} == {1000}
    # one batched update regime for every off-policy learner, the same on every card;
    # PPO, SMAPPO and the model-based rows keep their own (no override)
    batched = {"frames_per_batch": 100, "updates_per_step": 0.1}
    for r in runs:
        if r.algo in OFF_POLICY:
            assert (r.overrides, r.train) == (batched, {"num_envs": 10}), r
        else:
            assert not r.overrides and not r.train, r
    algos = {r.algo for r in runs}
    assert algos == set(CATALOGUE_ALGOS) | {"zero", "lqr"}  # every learner, and mpc apart
    assert len(runs) == len(env_ids()) * len(algos) * 10


#: the off-policy learners of the catalogue board (one batched update regime)
OFF_POLICY = ("ddpg", "smaddpg", "iddpg", "td3", "smatd3", "itd3", "sac", "smasac", "isac")
OFF_POLICY += ("maddpg",)
#: every learner of the catalogue board, each with its catalogue preset
CATALOGUE_ALGOS = (*OFF_POLICY, "ppo", "smappo")


@pytest.mark.parametrize("algo", CATALOGUE_ALGOS)
def test_every_learner_has_one_catalogue_configuration_for_every_card(algo):
    """Each learner's catalogue preset resolves to the same config on every card."""
    from switched_marl.algorithms.registry import get_config_class

    path = data_dir("algorithms") / "catalogue" / f"{algo}.toml"
    data = tomllib.loads(path.read_text())
    assert data["track"] == "catalogue" and "envs" not in data  # no per-card value
    configs = {env: resolve(get_config_class(algo), env, path)[0] for env in env_ids()}
    assert all(c == configs["FO-v0"] for c in configs.values())


@pytest.mark.parametrize("algo", ["ddpg", "smaddpg", "iddpg"])
def test_a_catalogue_preset_is_one_configuration_for_every_card(algo):
    path = data_dir("algorithms") / "catalogue" / f"{algo}.toml"
    data = tomllib.loads(path.read_text())
    assert data["track"] == "catalogue" and "envs" not in data  # no per-card value
    assert preset_track(path)[0] == "catalogue"
    cls = DDPGConfig if algo == "ddpg" else SMADDPGConfig
    configs = {env: resolve(cls, env, path)[0] for env in env_ids()}
    first = configs["FO-v0"]
    assert all(c == first for c in configs.values())
    assert first.actor_hidden == (256, 256) and first.critic_hidden == (256, 256)
    assert (first.batch_size, first.actor_lr, first.critic_lr, first.noise) == (
        64,
        1e-4,
        2e-4,
        0.05,
    )
    if algo == "smaddpg":
        assert first.bootstrap == "own"  # the paper's rule


def test_the_paper_claims_table_is_generated_from_the_stores():
    pytest.importorskip("rliable")
    from switched_marl.bench.paper_claims import claims_markdown

    text = claims_markdown(ROOT / "benchmarks" / "results")
    paper = text.split("## Track `paper`")[1].split("## Track")[0]
    tuned = text.split("## Track `tuned`")[1].split("## Track")[0]
    # the paper track's SMADDPG bootstraps with its own targets, both tuned presets chose
    # the next region's networks
    assert "| smaddpg | own |" in paper and "next_region" not in paper
    assert tuned.count("| smaddpg | next_region |") == 2
    # the README's P(SMADDPG > DDPG) on the paper track's FO-v0 (0.13 [0.01, 0.31])
    assert "FO-v0, the paper's claims for SMADDPG over DDPG: higher reward: no" in paper
    assert "P = 0.13 [0.01, 0.31]" in paper
    assert "seeds 0-19 pooled" in text
    committed = (ROOT / "docs" / "paper_claims.md").read_text()
    assert committed == text  # the committed table is the command's output
