"""The tuner's one training function batches configurations as per-row lockstep groups, and
each trial run is the run its configuration gives alone."""

from __future__ import annotations

import pytest

from switched_marl.training import train
from switched_marl.tune.trainer import TrialConfig, _groups, row_fields, train_trials

# the fast subset (`pytest -m "not slow"`) leaves this module out: it trains the tuner's trials
pytestmark = pytest.mark.slow

CONFIGS = [
    TrialConfig({"actor_lr": 1e-4, "batch_size": 16}),
    TrialConfig({"actor_lr": 3e-4, "tau": 0.1, "batch_size": 16}),  # same group: row fields
    TrialConfig({"actor_lr": 1e-4, "batch_size": 32}),  # its own group
]


def test_configs_group_by_what_is_not_a_row_field() -> None:
    """By the algorithm class's ``row_fields``: none for one that is not row-native."""
    assert {"actor_lr", "tau"} <= set(row_fields("ddpg")) and "batch_size" not in row_fields("td3")
    assert sorted(_groups(CONFIGS, row_fields("ddpg")).values()) == [[0, 1], [2]]
    assert row_fields("zero") == ()
    assert sorted(_groups(CONFIGS, row_fields("zero")).values()) == [[0], [1], [2]]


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


@pytest.mark.parametrize("lockstep", [True, False])
def test_a_callback_sees_every_run_config_major_and_a_pruned_config_stops(
    lockstep: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    import switched_marl.training as training
    from switched_marl.training import Callbacks

    if not lockstep:
        monkeypatch.setattr(training, "supports_lockstep", lambda *a, **k: False)

    class PruneConfig1Seed0(Callbacks):
        def __init__(self) -> None:
            self.seen: set[tuple[int, int]] = set()

        def on_evaluated(self, slot: int, row: dict) -> None:
            self.seen.add((slot, row["episode"]))

        def stop_slot(self, slot: int, row: dict) -> bool:
            return slot == 2  # config 1, seed 1000

    hooks = PruneConfig1Seed0()
    configs = [TrialConfig({"batch_size": 16, "actor_lr": lr}) for lr in (1e-4, 3e-4)]
    runs = train_trials("FO-v0", "ddpg", configs, [1000, 1001], 3, eval_every=1, callbacks=hooks)
    assert {slot for slot, _ in hooks.seen} == ({0, 1, 2, 3} if lockstep else {0, 1, 2})
    assert [r.status for r in runs[0]] == ["completed", "completed"]
    # lockstep: the group's other rows go on; one by one: the pruned config's next seed is
    # not trained
    want = ["pruned", "completed"] if lockstep else ["pruned"]
    assert [r.status for r in runs[1]] == want
