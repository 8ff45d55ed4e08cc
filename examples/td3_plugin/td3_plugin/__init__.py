"""Per-region TD3 for switched-marl: an example plug-in (see README.md).

It reuses switched-marl's DDPG core for everything but the objective (buffers, per-region
learners, transitions, exploration, update regime) and swaps in TorchRL's ``TD3Loss``:
twin critics with the minimum in the target, target-policy smoothing, and actor updates
every ``policy_delay`` critic updates.

Finite horizon: the core stores the horizon step with ``terminated=True``, which
``TD3Loss``'s TD(0) estimator honours, so the last step never bootstraps.

The networks come from the core, so the input normalisation and the critic's value scale
(``normalize_inputs``, ``value_scale``) apply here too; ``value_max`` and ``bootstrap``
belong to the core's own target and are not used by ``TD3Loss``'s estimator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded
from torchrl.objectives import TD3Loss, ValueEstimators

from switched_marl.algorithms.ddpg import DDPGCore, SMADDPGConfig

__all__ = ["TD3", "TD3Config"]


@dataclass
class TD3Config(SMADDPGConfig):
    """SMADDPG's configuration plus TD3's own settings.

    Attributes:
        policy_noise: std of the target-policy smoothing noise, as a fraction of the
            control range.
        noise_clip: clip of that noise, as a fraction of the control range.
        policy_delay: critic updates per actor (and target) update.
    """

    policy_noise: float = 0.1
    noise_clip: float = 0.25
    policy_delay: int = 2

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.bootstrap != "own":
            raise ValueError("TD3 bootstraps with each learner's own targets (bootstrap='own')")
        if self.transitions == "own_turn" and self.gamma != 1.0:
            raise ValueError("TD3 with own_turn transitions needs gamma = 1")
        if self.policy_delay < 1:
            raise ValueError(f"policy_delay must be >= 1, got {self.policy_delay!r}")


class TD3(DDPGCore):
    """One TD3 learner per region (TorchRL ``TD3Loss``), driven like any algorithm."""

    config_class = TD3Config
    loss_terms = ("loss_actor", "loss_qvalue")

    def make_loss(self, actor: TensorDictModule, critic: TensorDictModule, index: int) -> Any:
        """``TD3Loss`` with twin critics and TD(0) targets (gamma from the config)."""
        low = torch.as_tensor(self.system.u_low, dtype=torch.float32)
        high = torch.as_tensor(self.system.u_high, dtype=torch.float32)
        span = float((high - low).max())
        loss = TD3Loss(
            actor,
            critic,
            action_spec=Bounded(low=low, high=high, shape=low.shape),
            num_qvalue_nets=2,
            policy_noise=self.config.policy_noise * span,
            noise_clip=self.config.noise_clip * span,
            loss_function="l2",
            delay_actor=True,
            delay_qvalue=True,
        )
        loss.make_value_estimator(ValueEstimators.TD0, gamma=self.config.gamma)
        return loss

    def make_optimizers(self, loss: Any) -> tuple[torch.optim.Optimizer, ...]:
        """Adam for the actor and for both critics."""
        return (
            torch.optim.Adam(loss.actor_network_params.values(True, True), lr=self.config.actor_lr),
            torch.optim.Adam(
                loss.qvalue_network_params.values(True, True), lr=self.config.critic_lr
            ),
        )

    def update(self, i: int) -> dict[str, float]:
        """Critic step every update; actor and target step every ``policy_delay``."""
        actor_opt, critic_opt = self.optimizers[i]
        out = self.losses[i](self.buffers[i].sample())
        self.check_finite(out["loss_qvalue"] + out["loss_actor"], self.agent_names[i])
        n_done = self.agent_stats()[self.agent_names[i]]["updates"]
        update_actor = n_done % self.config.policy_delay == 0
        critic_opt.zero_grad(set_to_none=True)
        actor_opt.zero_grad(set_to_none=True)
        total = out["loss_qvalue"] + (out["loss_actor"] if update_actor else 0.0)
        total.backward()
        critic_opt.step()
        if update_actor:
            actor_opt.step()
            self.updaters[i].step()
        self.record_update(i)
        return {k: float(out[k].detach()) for k in self.loss_terms}
