"""The batched evaluation of a stacked group's rows gives each row's lone evaluation."""

from __future__ import annotations

import pytest
import torch

from switched_marl.algorithms.evaluation import evaluate, evaluate_batch
from switched_marl.algorithms.presets import resolve
from switched_marl.catalogue import load_system
from switched_marl.training.api import resolve_algorithm

#: one per act_rows path: off-policy core (one learner, per region), SAC, MADDPG, PPO
ALGOS = ["ddpg", "smaddpg", "sac", "smasac", "maddpg", "ppo", "smappo"]


def _core(env: str, algo: str, seeds: list[int]):
    cls, _, preset = resolve_algorithm(algo, "auto")
    config, _ = resolve(cls.config_class, env, preset)
    return cls.from_rows(load_system(env), [config] * len(seeds), seeds)


@pytest.mark.parametrize("algo", ALGOS)
def test_batched_rows_evaluate_as_each_row_alone(algo, env="MR-v0"):  # four regions
    system = load_system(env)
    core = _core(env, algo, [0, 1, 2])
    for rows in ([0, 1, 2], [2, 0]):  # every row in order (views), and a subset (copies)
        act = lambda k, obs, region, rows=rows: core.act_rows([rows[j] for j in k], obs, region)  # noqa: E731
        batched = evaluate_batch(system, act, len(rows))
        for r, ev in zip(rows, batched, strict=True):
            alone = evaluate(system, core.row(r))
            assert ev.J == alone.J  # bitwise: the board's stores hold these numbers
            assert ev.controls == alone.controls
            assert (ev.modes, ev.switching_times, ev.visits) == (
                alone.modes,
                alone.switching_times,
                alone.visits,
            )


class _Constant:
    """A policy acting one constant control."""

    def __init__(self, u: float) -> None:
        self.u = u

    def act(self, observation: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        return torch.full((observation.shape[0], 1), self.u)


def test_a_diverged_rollout_stops_alone():
    system = load_system("FO-v0")
    policies = [_Constant(0.0), _Constant(float("nan")), _Constant(1.0)]

    def act(rows, obs, region):
        return torch.cat(
            [policies[r].act(obs[k : k + 1], region[k : k + 1]) for k, r in enumerate(rows)]
        )

    batched = evaluate_batch(system, act, 3)
    assert [ev.diverged for ev in batched] == [False, True, False]
    for policy, ev in zip(policies, batched, strict=True):
        alone = evaluate(system, policy)
        assert (ev.J, ev.diverged) == (alone.J, alone.diverged)
        assert str(ev.controls) == str(alone.controls)  # NaN != NaN
