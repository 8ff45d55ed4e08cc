"""A run's failure reason names who failed: the algorithm's update or the env."""

from __future__ import annotations

import pytest

from switched_marl.algorithms.ddpg import SMADDPG, SMADDPGConfig
from switched_marl.catalogue import load_system
from switched_marl.training import train

_KW = {"train_overrides": {"episodes": 2, "eval_every": 0}, "logger": None}


class _BrokenUpdate(SMADDPG):
    def observe(self, batch):
        raise ValueError("a bug in the plug-in's update")


def test_an_exception_in_observe_is_an_algorithm_error() -> None:
    learner = _BrokenUpdate(load_system("FO-v0"), SMADDPGConfig(frames_per_batch=50))
    result = train("FO-v0", "smaddpg", seed=0, algorithm=learner, **_KW)
    assert result.summary["status"] == "algorithm_error"
    assert "a bug in the plug-in's update" in result.summary["message"]


def test_an_exception_from_the_env_is_an_env_error(monkeypatch: pytest.MonkeyPatch) -> None:
    from switched_marl.envs.torchrl_env import SwitchedTorchEnv

    def broken_step(self, td):
        raise RuntimeError("the simulator broke")

    monkeypatch.setattr(SwitchedTorchEnv, "_step", broken_step)
    learner = SMADDPG(load_system("FO-v0"), SMADDPGConfig(frames_per_batch=50))
    result = train("FO-v0", "smaddpg", seed=0, algorithm=learner, **_KW)
    assert result.summary["status"] == "env_error"
    assert "the simulator broke" in result.summary["message"]
