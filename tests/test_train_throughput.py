"""The fast (default) training path gives the plain path's results for the same seed.

``DDPGConfig.adam_impl`` only changes how torch executes Adam. Over a few hundred real
updates (collector, exploration noise, replay sampling, ``DDPGLoss``, ``SoftUpdate``)
every parameter, target included, of the default path (``foreach`` Adam,
:class:`ListSoftUpdate`) must equal that of the plain path (torch's CPU default Adam
``for_loop``, TorchRL's ``SoftUpdate``); bitwise here, a stricter check than the
floating-point tolerance the invariant asks for. ``fused`` is opt-in
and not covered: it rounds differently and the closed loop amplifies it (DDPG on FO:
8e-3 apart after 337 updates).
"""

from __future__ import annotations

from typing import Any

import pytest
import torch
from torchrl.objectives import SoftUpdate

from switched_marl.algorithms.ddpg import ADAM_IMPLS, DDPGConfig, ListSoftUpdate
from switched_marl.algorithms.presets import default_preset_path
from switched_marl.algorithms.registry import get_algorithm
from switched_marl.algorithms.runner import train


def _run(algo: str, adam_impl: str, episodes: int, plain: bool = False) -> tuple[dict, dict]:
    """A short FO run; ``plain``: TorchRL's ``SoftUpdate`` instead of ``ListSoftUpdate``."""
    base = get_algorithm(algo)

    class Plain(base):  # type: ignore[misc, valid-type]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self.updaters = [SoftUpdate(loss, tau=self.config.tau) for loss in self.losses]

    res = train(
        "FO-v0",
        Plain if plain else base,
        seed=3,
        preset=default_preset_path(algo),
        overrides={"adam_impl": adam_impl},
        train_overrides={"episodes": episodes, "eval_every": 0},
        logger=None,
    )
    return res.summary, res.algorithm.state_dicts()


def test_default_is_the_fast_path() -> None:
    assert DDPGConfig().adam_impl == "foreach"
    assert set(ADAM_IMPLS) == {"for_loop", "foreach", "fused"}


@pytest.mark.parametrize(("algo", "episodes"), [("ddpg", 4), ("smaddpg", 5), ("iddpg", 5)])
def test_fast_adam_matches_plain(algo: str, episodes: int) -> None:
    plain_summary, plain = _run(algo, "for_loop", episodes, plain=True)
    fast_summary, fast = _run(algo, "foreach", episodes)
    assert DDPGConfig().adam_impl == "foreach"  # the default is the path checked here
    assert plain_summary["status"] == fast_summary["status"] == "completed"
    assert plain_summary["updates"] == fast_summary["updates"] >= 200
    assert plain.keys() == fast.keys()
    for name in plain:
        for key, value in plain[name].items():
            # bitwise: foreach Adam and one foreach lerp round exactly as the plain path
            assert torch.equal(fast[name][key], value), f"{name} {key}"
    assert fast_summary["final"]["J"] == plain_summary["final"]["J"]


def test_adam_impl_is_validated() -> None:
    with pytest.raises(ValueError, match="adam_impl"):
        DDPGConfig(adam_impl="sgd")


def test_list_soft_update_is_soft_update() -> None:
    from switched_marl.algorithms.ddpg import DDPG
    from switched_marl.catalogue import load_system

    torch.manual_seed(0)
    algo = DDPG(load_system("FO-v0"), DDPGConfig(actor_hidden=(8, 8), critic_hidden=(8,)))
    loss = algo.losses[0]
    fast = algo.updaters[0]
    assert isinstance(fast, ListSoftUpdate)
    plain = SoftUpdate(loss, tau=0.3)
    fast.eps = plain.eps
    params = list(loss.actor_network_params.values(True, True)) + list(
        loss.value_network_params.values(True, True)
    )
    expected = None
    for fast_first in (False, True):
        targets = {k: v.detach().clone() for k, v in loss.state_dict().items()}
        gen = torch.Generator().manual_seed(1)
        with torch.no_grad():
            for _ in range(5):
                for p in params:
                    p.add_(torch.randn(p.shape, generator=gen))
                (fast if fast_first else plain).step()
        result = {k: v.detach().clone() for k, v in loss.state_dict().items()}
        loss.load_state_dict(targets)
        if expected is None:
            expected = result
        else:
            assert result.keys() == expected.keys()
            for k, v in expected.items():
                assert torch.equal(result[k], v), k
    moved = [k for k in expected if k.startswith("target_")]
    assert moved and any(not torch.equal(expected[k], targets[k]) for k in moved)
