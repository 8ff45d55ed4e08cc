"""The plain engine: one algorithm of any kind, learning through its own ``observe(batch)``
(the :class:`~switched_marl.algorithms.base.Algorithm` protocol, so every plug-in works)."""

from __future__ import annotations

from typing import Any

from tensordict import TensorDictBase

from switched_marl.algorithms.base import EnvLayout
from switched_marl.training.env import make_env, with_env_transforms
from switched_marl.training.loop import StopSlot

__all__ = ["PlainEngine", "frame_budget"]


def frame_budget(episodes: int, copies: int, horizon: int, frames_per_batch: int) -> int:
    """The frames a run collects per slot: ``episodes`` rounded up to whole batches of
    ``copies`` env copies, then to whole collected batches of ``frames_per_batch`` steps
    of every copy."""
    frames = int(frames_per_batch) * copies
    total = -(-int(episodes) // copies) * copies * horizon
    return -(-total // frames) * frames


class PlainEngine:
    """One slot: ``algorithm`` on its own env (``num_envs`` copies), its own collector."""

    def __init__(
        self, system: Any, algorithm: Any, config: Any, train_cfg: Any, seed: int, backend: str
    ) -> None:
        self.algorithm = algorithm
        self.copies = n_envs = int(train_cfg.num_envs)
        env = make_env(
            system,
            backend,
            random_x0=train_cfg.random_x0,
            batch_size=(n_envs,) if n_envs > 1 else (),
            seed=seed,
            group_map=getattr(algorithm, "group_map", "one_group_per_agent"),
        )
        self.env = with_env_transforms(env, algorithm)
        self.layout = EnvLayout.of(self.env, system.region_names)
        fpb = int(config.frames_per_batch)
        self.frames = fpb * n_envs
        self.total_frames = frame_budget(train_cfg.episodes, n_envs, system.horizon, fpb)
        if hasattr(algorithm, "set_training_budget"):  # optional: progress-driven schedules
            algorithm.set_training_budget(self.total_frames)

    def collector(self) -> Any:
        """TorchRL's ``Collector`` with the algorithm's exploration policy."""
        from torchrl.collectors import Collector

        #: the exploration policy the collector runs
        self.policy = self.algorithm.exploration_policy(self.env)
        return Collector(
            self.env,
            self.policy,
            frames_per_batch=self.frames,
            total_frames=self.total_frames,
            auto_register_policy_transforms=False,
        )

    def observe(self, batch: TensorDictBase, stop: StopSlot) -> dict[str, float]:
        """``algorithm.observe(batch)`` (its ``TrainingStopped`` ends the run)."""
        return self.algorithm.observe(batch) or {}

    def release(self, slot: int) -> None:
        """Nothing to do: the algorithm owns its state."""

    def summary_extra(self, slot: int) -> dict[str, Any]:
        """No extra summary entries."""
        return {}
