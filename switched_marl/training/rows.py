"""The row engine: R rows (seeds, and per-row hyperparameters) of a row-native algorithm
trained side by side in one process, on one env of R x ``num_envs`` copies.

A row-native algorithm (:class:`~switched_marl.algorithms.base.RowAlgorithm`) holds every
row's state itself and acts and learns for all rows at once; this engine only builds the
shared env and collector, hands every collected batch to the algorithm, and turns the
rows the algorithm stopped (a non-finite loss) into stopped slots of the loop.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from switched_marl.algorithms.base import EnvLayout
from switched_marl.training.env import SeedCopiesEnv, with_env_transforms
from switched_marl.training.loop import StopSlot
from switched_marl.training.plain import frame_budget

__all__ = ["RowEngine"]


class RowEngine:
    """R rows of the row-native class ``cls``: row ``r`` is ``configs[r]`` with
    ``seeds[r]``; the loop's slot ``r`` is the algorithm's ``row(r)``."""

    def __init__(
        self,
        system: Any,
        cls: Any,
        configs: Sequence[Any],
        train_cfg: Any,
        seeds: Sequence[int],
    ) -> None:
        self.system, self.cls, self.train_cfg = system, cls, train_cfg
        self.configs = list(configs)
        self.seeds = [int(s) for s in seeds]
        self.algorithm = cls.from_rows(system, self.configs, self.seeds)
        self.copies = int(train_cfg.num_envs)
        fpb = int(self.configs[0].frames_per_batch)
        self.frames = fpb * self.copies
        self.total_frames = frame_budget(train_cfg.episodes, self.copies, system.horizon, fpb)
        self.algorithm.set_training_budget(self.total_frames)
        self.group_map = getattr(cls, "group_map", "one_group_per_agent")
        self.layout: EnvLayout | None = None
        self._start = time.perf_counter()

    def views(self) -> list[Any]:
        """Each row as a run (what the loop evaluates and saves)."""
        return [self.algorithm.row(r) for r in range(len(self.seeds))]

    def collector(self) -> Any:
        """One TorchRL ``Collector`` over every row's env copies."""
        from torchrl.collectors import Collector

        env = SeedCopiesEnv(
            self.system,
            self.seeds,
            random_x0=self.train_cfg.random_x0,
            copies=self.copies,
            group_map=self.group_map,
        )
        self.env = env
        env = with_env_transforms(env, self.algorithm)
        self.layout = EnvLayout.of(env, self.system.region_names)
        policy = self.algorithm.exploration_policy(env)
        self._start = time.perf_counter()
        return Collector(
            env,
            policy,
            frames_per_batch=self.frames * len(self.seeds),
            total_frames=self.total_frames * len(self.seeds),
            auto_register_policy_transforms=False,
        )

    def observe(self, batch: TensorDictBase, stop: StopSlot) -> dict[str, float]:
        """The algorithm learns from every row's steps; rows it stopped end as
        ``"nan_loss"``."""
        metrics = self.algorithm.observe(batch)
        for row, message in self.algorithm.take_failures().items():
            stop(row, "nan_loss", message)
        return metrics

    def act_rows(
        self, rows: Sequence[int], observation: torch.Tensor, region: torch.Tensor
    ) -> torch.Tensor:
        """Deterministic controls of the slots ``rows`` for one state each, in one call
        (the loop's batched evaluation of a group's rows)."""
        return self.algorithm.act_rows(rows, observation, region)

    def fingerprint(self) -> str:
        """What determines this group's training, to match a checkpoint to it."""
        from switched_marl.training.checkpoint import fingerprint

        return fingerprint(
            self.system, self.cls, self.configs, self.train_cfg, self.seeds, ("RowEngine",)
        )

    def checkpoint_unsupported(self) -> str | None:
        """None: every row-native group can be checkpointed."""
        return None

    def checkpoint_state(self) -> dict[str, Any]:
        """The algorithm's state and the env copies' start-state generators (the loop adds
        its own and the collector's)."""
        return {
            "algorithm": self.algorithm.state_dict(),
            "env_rngs": [g.get_state() for g in self.env.copy_rngs],
            "elapsed": time.perf_counter() - self._start,
        }

    def restore_state(self, state: dict[str, Any]) -> None:
        """Load :meth:`checkpoint_state`'s ``state`` (after :meth:`collector`)."""
        self.algorithm.load_state_dict(state["algorithm"])
        for g, saved in zip(self.env.copy_rngs, state["env_rngs"], strict=True):
            g.set_state(saved)
        self._start = time.perf_counter() - state["elapsed"]

    def release(self, slot: int) -> None:
        """Row ``slot`` stopped: the algorithm freezes it."""
        self.algorithm.stop_row(slot)

    def summary_extra(self, slot: int) -> dict[str, Any]:
        """``"lockstep"``: the group's seeds and the row's share of the group's wall time."""
        wall = time.perf_counter() - self._start
        return {
            "lockstep": {
                "seeds": list(self.seeds),
                "wall_time_s_share": round(wall / len(self.seeds), 3),
            }
        }
