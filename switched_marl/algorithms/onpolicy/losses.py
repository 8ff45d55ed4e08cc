"""PPO's pieces over stacked rows: the Gaussian's log-density, GAE through TorchRL's
``generalized_advantage_estimate`` per row, and the clipped surrogate and value losses of
TorchRL's ``ClipPPOLoss`` computed for every row at once (``tests/test_ppo.py`` checks
them against ``ClipPPOLoss`` and ``GAE`` on the same batch and parameters)."""

from __future__ import annotations

import math

import torch

__all__ = ["clip_ppo_losses", "gae_rows", "normal_log_prob"]

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def normal_log_prob(
    mean: torch.Tensor, log_std: torch.Tensor, sample: torch.Tensor
) -> torch.Tensor:
    """``log N(sample; mean, exp(log_std))`` summed over the last (action) dimension: the
    log-probability of TorchRL's ``IndependentNormal`` (``torch.distributions.Normal``)."""
    z = (sample - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - _LOG_SQRT_2PI).sum(-1)


def gae_rows(
    gammas: torch.Tensor,
    lambdas: torch.Tensor,
    value: torch.Tensor,
    next_value: torch.Tensor,
    reward: torch.Tensor,
    done: torch.Tensor,
    terminated: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and value targets of every row: TorchRL's
    ``generalized_advantage_estimate`` with row ``r``'s ``gammas[r]`` and ``lambdas[r]``.

    Every tensor is ``(R, copies, T, 1)`` with time on dimension -2; ``terminated`` marks
    the horizon (no bootstrap past it), ``done`` every end of a trajectory.
    """
    from torchrl.objectives.value.functional import generalized_advantage_estimate

    advantages, targets = [], []
    for r in range(value.shape[0]):
        adv, target = generalized_advantage_estimate(
            float(gammas[r]),
            float(lambdas[r]),
            value[r],
            next_value[r],
            reward[r],
            done[r],
            terminated[r],
        )
        advantages.append(adv)
        targets.append(target)
    return torch.stack(advantages), torch.stack(targets)


def clip_ppo_losses(
    log_prob: torch.Tensor,
    old_log_prob: torch.Tensor,
    advantage: torch.Tensor,
    clip_epsilon: torch.Tensor,
    value: torch.Tensor,
    value_target: torch.Tensor,
    *,
    normalize_advantage: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per row ``(R,)``: ClipPPOLoss's ``loss_objective`` and ``loss_critic`` (``l2``,
    ``critic_coeff = 1``, no entropy bonus) and the clip fraction.

    ``log_prob``, ``old_log_prob`` and ``advantage`` are ``(R, M)``; ``value`` and
    ``value_target`` ``(R, M, 1)``; ``clip_epsilon`` ``(R,)``. As in TorchRL the ratio is
    clipped in log space and the advantage is standardised over the minibatch when asked.
    """
    if normalize_advantage and advantage.shape[-1] > 1:
        eps = torch.finfo(torch.float).resolution
        mean = advantage.mean(-1, keepdim=True)
        advantage = (advantage - mean) / advantage.std(-1, keepdim=True).clamp_min(eps)
    log_weight = log_prob - old_log_prob
    eps_r = clip_epsilon.to(log_weight.dtype).unsqueeze(-1)
    clipped = log_weight.clamp(torch.log1p(-eps_r), torch.log1p(eps_r))
    gain = torch.minimum(log_weight.exp() * advantage, clipped.exp() * advantage)
    clip_fraction = (clipped != log_weight).to(log_weight.dtype).mean(-1)
    loss_critic = (value - value_target).pow(2).mean((-2, -1))
    return -gain.mean(-1), loss_critic, clip_fraction.detach()
