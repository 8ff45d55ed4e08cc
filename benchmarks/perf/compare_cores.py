"""One SMADDPG update on FO-v0 in both DDPG implementations, side by side (issue 41).

Builds the DDPG core's ``smaddpg`` and the row-native core configured as SMADDPG (tricks
off, ``bootstrap = "own"``) from the same preset, prints the resolved configs' difference,
copies the DDPG core's initial weights into the row-native one, and compares on one
fixed minibatch: the architecture, the action for the same observations, the target, the
gradients and the parameter change of one update (the first Adam step moves every entry
with a nonzero gradient against its sign, so the sign agreement must be 1)::

    PYTHONPATH=. python benchmarks/perf/compare_cores.py
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torch import nn

from switched_marl.algorithms.offpolicy.config import ActorCriticConfig
from switched_marl.algorithms.offpolicy.core import RowActorCritic
from switched_marl.algorithms.presets import resolve
from switched_marl.algorithms.registry import get_algorithm
from switched_marl.catalogue import load_system

ROOT = Path(__file__).resolve().parents[2]


def linears(module: nn.Module) -> list[nn.Linear]:
    """The ``nn.Linear`` layers of ``module``, in order."""
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


def build(seed: int) -> tuple[Any, RowActorCritic, Any]:
    """Both cores on FO-v0 from the ``smaddpg`` preset; prints the configs' difference."""
    old_cls = get_algorithm("smaddpg")
    preset = ROOT / "algorithms" / "smaddpg.toml"
    oc, otc = resolve(old_cls.config_class, "FO-v0", preset, {}, {})
    nc, ntc = resolve(ActorCriticConfig, "FO-v0", preset, {"agents": "per_region"}, {})
    od, nd = dataclasses.asdict(oc), dataclasses.asdict(nc)
    print("config fields that differ (DDPG core vs row-native):")
    for k in sorted(set(od) | set(nd)):
        if od.get(k, "-") != nd.get(k, "-"):
            print(f"  {k}: {od.get(k, '-')!r} vs {nd.get(k, '-')!r}")
    print("train configs equal:", otc == ntc)
    system = otc.training_system(load_system("FO-v0"))
    torch.manual_seed(seed)
    return old_cls(system, oc, seed=seed), RowActorCritic(system, nc, seed=seed), system


@torch.no_grad()
def copy_weights(old: Any, new: RowActorCritic) -> None:
    """The DDPG core's actors and critics (and targets) into the row-native core."""
    for i in range(new.A):
        nets = ((old.actors[i].module, new.actor), (old.losses[i].value_network, new.critics[0]))
        for module, params in nets:
            for j, layer in enumerate(linears(module)):
                params[2 * j][i].copy_(layer.weight)
                params[2 * j + 1][i].copy_(layer.bias)
    for p, q in zip(
        new.actor_target + new.critic_targets[0], new.actor + new.critics[0], strict=True
    ):
        p.copy_(q)
    for loss in old.losses:
        pairs = ((loss.target_actor_network_params, loss.actor_network_params),)
        pairs += ((loss.target_value_network_params, loss.value_network_params),)
        for target, source in pairs:
            for k, v in target.items(True, True):
                v.data.copy_(source.get(k).data)


def minibatch(system: Any, n_regions: int, size: int = 64) -> tuple[TensorDict, dict]:
    """One fixed minibatch in both cores' formats."""
    g = torch.Generator().manual_seed(1)
    lo, hi = torch.as_tensor(system.domain_low), torch.as_tensor(system.domain_high)
    x = lo + (hi - lo) * torch.rand(size, len(lo), generator=g)
    obs = torch.cat([x, torch.rand(size, 1, generator=g) * system.tf], -1).float()
    u_lo, u_hi = torch.as_tensor(system.u_low), torch.as_tensor(system.u_high)
    u = (u_lo + (u_hi - u_lo) * torch.rand(size, len(u_lo), generator=g)).float()
    nobs = obs + 0.01 * torch.randn(obs.shape, generator=g)
    r = -torch.rand(size, 1, generator=g)
    region = torch.randint(n_regions, (size,), generator=g)
    zeros = torch.zeros(size, 1, dtype=torch.bool)
    nxt = {"observation": nobs, "reward": r, "discount": torch.ones(size, 1)}
    nxt.update({"terminated": zeros, "done": zeros, "region": region})
    td = TensorDict({"observation": obs, "action": u, "next": nxt}, batch_size=[size])
    batch = {"obs": obs, "action": u, "reward": r, "next_obs": nobs}
    batch.update({"live": torch.ones(size, 1), "region": region.float().view(size, 1)})
    return td, {k: v[None] for k, v in batch.items()}


def main() -> None:
    """Print every comparison for learner 0 (region R1)."""
    old, new, system = build(seed=0)
    copy_weights(old, new)
    td, batch = minibatch(system, new.A)
    i, idx = 0, torch.tensor([0])
    print("actor layers:", [tuple(m.weight.shape) for m in linears(old.actors[i].module)])
    print("actor modules:", [type(m).__name__ for m in old.actors[i].module])
    ua = old.actors[i].module(td["observation"]).detach()
    ub = new.actor_forward([p[:1] for p in new.actor], batch["obs"])[0]
    print(f"action max|diff| {float((ua - ub).abs().max()):.3g}")
    y_old = old.losses[i].value_estimator.value_estimate(td.clone())
    y_new = new.target(idx, batch)[0]
    print(f"target max|diff| {float((y_old - y_new).abs().max()):.3g}")
    out = old.losses[i](td.clone())
    critic_w = [m.weight for m in linears(old.losses[i].value_network)]
    g_old = torch.autograd.grad(out["loss_value"], critic_w)
    leaves = [p.index_select(0, idx).requires_grad_() for p in new.critics[0]]
    g_new = torch.autograd.grad(new.critic_loss([leaves], idx, batch, y_new[None]).sum(), leaves)
    for j, (a, b) in enumerate(zip(g_old, g_new[0::2], strict=True)):
        print(f"critic W{j} gradient max|diff| {float((a - b[0]).abs().max()):.3g}")
    before_old = [w.detach().clone() for w in critic_w]
    before_new = [p[i].clone() for p in new.critics[0][0::2]]
    old.buffers[i].sample = lambda *a, **k: td.clone()
    old.update(i)
    new.replay.sample = lambda index, size, gens: batch
    new.update(idx)
    after_new = [p[i] for p in new.critics[0][0::2]]
    for j, (g, bo, w, bn, an) in enumerate(
        zip(g_old, before_old, critic_w, before_new, after_new, strict=True)
    ):
        nz = g != 0
        agree_old = (torch.sign(w.detach() - bo) == torch.sign(-g))[nz].float().mean()
        agree_new = (torch.sign(an - bn) == torch.sign(-g))[nz].float().mean()
        print(f"critic W{j} step against the gradient: DDPG core {float(agree_old):.3f}, ", end="")
        print(f"row-native {float(agree_new):.3f}")


if __name__ == "__main__":
    main()
