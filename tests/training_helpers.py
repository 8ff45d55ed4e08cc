"""Helpers of the tests that train stacked rows: a run's parameters by name, and a callback
that stands for the process being killed at an evaluation."""

from __future__ import annotations

import torch

from switched_marl.training import Callbacks


def params(result) -> dict[str, torch.Tensor]:
    """Every tensor of ``result``'s saved policy, keyed ``network/parameter``."""
    return {
        f"{net}/{k}": v for net, sd in result.algorithm.state_dicts().items() for k, v in sd.items()
    }


class Killed(BaseException):
    """Stands for the process being killed (not caught by the loop)."""


class KillAt(Callbacks):
    """Raise :class:`Killed` at the first evaluation of episode ``episode`` or later."""

    def __init__(self, episode: int | None) -> None:
        self.episode = episode

    def on_evaluated(self, slot: int, row: dict) -> None:
        if self.episode is not None and row["episode"] >= self.episode:
            raise Killed
