"""The tuner's one training function batches configurations as per-row lockstep groups, and
each trial run is the run its configuration gives alone."""

from __future__ import annotations

import pytest

from switched_marl.training import train
from switched_marl.tune.trainer import TrialConfig, _groups, train_trials

CONFIGS = [
    TrialConfig({"actor_lr": 1e-4, "batch_size": 16}),
    TrialConfig({"actor_lr": 3e-4, "tau": 0.1, "batch_size": 16}),  # same group: row fields
    TrialConfig({"actor_lr": 1e-4, "batch_size": 32}),  # its own group
]


def test_configs_group_by_what_is_not_a_row_field() -> None:
    assert sorted(_groups(CONFIGS).values()) == [[0, 1], [2]]


@pytest.mark.parametrize("algo", ["ddpg", "smaddpg"])
def test_each_trial_run_is_its_own_single_run(algo: str, float64: None) -> None:
    over = {"frames_per_batch": 50, "warmup": 16}
    configs = [TrialConfig({**c.overrides, **over}) for c in CONFIGS]
    runs = train_trials("FO-v0", algo, configs, seeds=[1000, 1001], episodes=2)
    assert [[r.seed for r in rs] for rs in runs] == [[1000, 1001]] * 3
    for config, rs in zip(configs, runs, strict=True):
        for r in rs:
            alone = train(
                "FO-v0",
                algo,
                seed=r.seed,
                preset=None,
                overrides=config.overrides,
                train_overrides={"episodes": 2, "eval_every": 0},
                logger=None,
            )
            assert r.status == "completed"
            assert r.J == pytest.approx(alone.summary["final"]["J"], rel=1e-9)
