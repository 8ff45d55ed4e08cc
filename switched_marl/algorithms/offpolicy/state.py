"""The whole training state of a row-native core as plain data (what a checkpoint holds):
parameters, targets, Adam, replay, counters, schedules, open turns, n-step windows, OU
processes and the rows' generator states."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from switched_marl.algorithms.offpolicy.core import RowActorCritic

__all__ = ["load_training_state", "training_state"]


def training_state(core: RowActorCritic) -> dict[str, Any]:
    """Every row's training state as plain tensors, lists and numbers (loadable with
    ``torch.load(weights_only=True)``): parameters, targets, Adam, replay, counters,
    schedules, open turns, n-step windows, OU processes and the generators."""
    pending, multi = core.builder._pending, core.builder._multi
    return {
        "actor": [p.clone() for p in core.actor],
        "critics": [[p.clone() for p in c] for c in core.critics],
        "actor_target": [p.clone() for p in core.actor_target],
        "critic_targets": [[p.clone() for p in c] for c in core.critic_targets],
        "actor_adam": core.actor_adam.state_dict(),
        "critic_adams": [a.state_dict() for a in core.critic_adams],
        "replay": core.replay.state_dict(),
        "counts": {k: v.clone() for k, v in core.counts.items()},
        "critic_updates": core.critic_updates.clone(),
        "carry": core.carry.clone(),
        "live": list(core.live),
        "frames_seen": int(core.frames_seen),
        "generators": [g.get_state() for g in core.generators],
        "pending": None if pending is None else {k: v.clone() for k, v in pending.items()},
        "ou": None if core.ou is None or core.ou.state is None else core.ou.state.clone(),
        "multistep": None if multi is None or multi._buffer is None else multi._buffer.copy(),
    }


@torch.no_grad()
def load_training_state(core: RowActorCritic, state: dict[str, Any]) -> None:
    """Load :func:`training_state`'s ``state`` into ``core`` (built with the same rows)."""
    pairs = [(core.actor, state["actor"]), (core.actor_target, state["actor_target"])]
    pairs += list(zip(core.critics, state["critics"], strict=True))
    pairs += list(zip(core.critic_targets, state["critic_targets"], strict=True))
    for params, saved in pairs:
        for p, v in zip(params, saved, strict=True):
            p.copy_(v)
    core.actor_adam.load_state_dict(state["actor_adam"])
    for adam, saved in zip(core.critic_adams, state["critic_adams"], strict=True):
        adam.load_state_dict(saved)
    core.replay.load_state_dict(state["replay"])
    core.counts = {k: v.clone() for k, v in state["counts"].items()}
    core.critic_updates = state["critic_updates"].clone()
    core.carry = state["carry"].clone()
    core.live = list(state["live"])
    core.frames_seen = int(state["frames_seen"])
    for g, saved in zip(core.generators, state["generators"], strict=True):
        g.set_state(saved)
    pending = state["pending"]
    core.builder._pending = None if pending is None else {k: v.clone() for k, v in pending.items()}
    if core.ou is not None:
        core.ou.state = None if state["ou"] is None else state["ou"].clone()
    if core.builder._multi is not None:
        saved = state["multistep"]
        core.builder._multi._buffer = None if saved is None else saved.copy()
    core._apply_noise_schedule()
