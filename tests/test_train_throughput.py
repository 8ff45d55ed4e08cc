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
from switched_marl.training.api import train, train_lockstep

# the fast subset (`pytest -m "not slow"`) leaves this module out: it trains many tiny runs to compare the engines
pytestmark = pytest.mark.slow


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


# ---- lockstep: the seeds of one (env, algorithm) side by side ----------------------------
# Tolerance: in float64 the lockstep and plain paths differ only by the rounding of batched
# (vmapped) against single matrix products, amplified by the closed loop. Measured: FO DDPG
# 256x256, 3 seeds, 337 updates: every parameter within 5.4e-14, final J within 1e-11;
# the early-stop run below (32-wide nets, batch 16, 9-235 updates): within 1.6e-9. A
# mismatch of any random stream (init, noise, replay indices, x0) or of the update rule
# moves parameters by about one Adam step (lr = 1e-4) or more within a few updates, so
# 1e-7 separates the two by three orders of magnitude either way. In float32 the loop
# amplifies the rounding like fused Adam's (1e-3 .. 2e-2 apart after 337 updates), hence
# float64 here.
_ATOL = 1e-7
# The settings the tolerance was measured with, pinned against preset changes (the FO
# presets now train from random x0 with value_scale 5; random x0 is covered below).
_PINNED: dict[str, Any] = {"value_scale": 0.0}
_PINNED_TRAIN: dict[str, Any] = {"episodes": 4, "eval_every": 2, "random_x0": False}


def _compare(lock: Any, plain: Any) -> None:
    a, b = lock.summary, plain.summary
    for key in ("status", "episodes", "env_steps", "updates", "agents", "seed"):
        assert a[key] == b[key], key
    assert a["lockstep"]["seeds"]
    assert [r["episode"] for r in lock.curve] == [r["episode"] for r in plain.curve]
    for ra, rb in zip(lock.curve, plain.curve, strict=True):
        assert ra["J"] == pytest.approx(rb["J"], rel=_ATOL, abs=_ATOL)
        assert ra.keys() == rb.keys()
        if "J_last" in rb:  # an averaged policy: its last iterate is evaluated too
            assert ra["J_last"] == pytest.approx(rb["J_last"], rel=_ATOL, abs=_ATOL)
        assert ra["modes"] == rb["modes"]
        if rb["train_return"] is None:
            assert ra["train_return"] is None
        else:
            assert ra["train_return"] == pytest.approx(rb["train_return"], rel=_ATOL)
    sa, sb = lock.algorithm.state_dicts(), plain.algorithm.state_dicts()
    assert sa.keys() == sb.keys()
    for name in sb:
        for key, value in sb[name].items():
            diff = float((sa[name][key] - value).abs().max()) if value.numel() else 0.0
            assert diff <= _ATOL, f"{name} {key}: {diff}"


@pytest.mark.parametrize("extra", [{}, {"n_steps": 3}, {"actor_average": 50}])
def test_lockstep_matches_plain_per_seed(extra: dict[str, Any], float64: Any) -> None:

    seeds = [3, 4]
    kw: dict[str, Any] = {"overrides": {**_PINNED, **extra}, "train_overrides": _PINNED_TRAIN}
    lock = train_lockstep("FO-v0", "ddpg", seeds=seeds, **kw)
    plain = [train("FO-v0", "ddpg", seed=s, logger=None, **kw) for s in seeds]
    assert [r.summary["seed"] for r in lock] == seeds
    for a, b in zip(lock, plain, strict=True):
        assert b.summary["status"] == "completed"
        assert b.summary["updates"] >= 300
        _compare(a, b)
    # the seeds really differ (the comparison is not between copies of one run)
    p0, p1 = (r.algorithm.state_dicts()["all/actor"] for r in lock)
    assert any(not torch.allclose(p0[k], p1[k]) for k in p0)


@pytest.mark.parametrize("algo", ["ddpg", "smaddpg"])
def test_lockstep_trains_from_the_given_start_box_as_plain(algo: str, float64: Any) -> None:
    """``x0_low`` / ``x0_high``: the lockstep trainer draws its starts in the given box, as
    the plain runs do (the same starts, so the same runs per seed)."""

    seeds = [0, 5]
    kw: dict[str, Any] = {
        "overrides": {"actor_hidden": [16], "critic_hidden": [16], "batch_size": 16},
        "train_overrides": {
            "episodes": 3,
            "eval_every": 1,
            "random_x0": True,
            "x0_low": [0.5],
            "x0_high": [2.2],
        },
    }
    lock = train_lockstep("FO-v0", algo, seeds=seeds, **kw)
    plain = [train("FO-v0", algo, seed=s, logger=None, **kw) for s in seeds]
    for a, b in zip(lock, plain, strict=True):
        assert b.summary["updates"] > 100
        assert a.algorithm.system.x0_distribution[1].tolist() == [2.2]
        _compare(a, b)


def test_lockstep_early_stops_and_random_x0_match_plain(float64: Any) -> None:
    """Seeds that stop at different times (``diverged``), start states from each seed's
    own stream (``random_x0``): the survivors go on, each seed matches its plain run."""

    seeds = [0, 3, 7, 1]
    kw: dict[str, Any] = {
        # pinned: the stops below were measured with these settings
        "overrides": {
            "actor_hidden": [32, 32],
            "critic_hidden": [32, 32],
            "batch_size": 16,
            "value_scale": 0.0,
        },
        "train_overrides": {
            "episodes": 3,
            "eval_every": 1,
            "random_x0": True,
            "x0_high": [3.0],  # the card's U[0, 3], where the stops were measured
            "max_abs_state": 4.0,
        },
    }
    lock = train_lockstep("FO-v0", "ddpg", seeds=seeds, **kw)
    plain = [train("FO-v0", "ddpg", seed=s, logger=None, **kw) for s in seeds]
    # every seed stops, each at its own step (measured: 24, 250, 232, 88), some after updates
    assert {r.summary["status"] for r in plain} == {"diverged"}
    assert len({r.summary["env_steps"] for r in plain}) == len(seeds)
    assert max(r.summary["updates"] for r in plain) > 100
    for a, b in zip(lock, plain, strict=True):
        _compare(a, b)


@pytest.mark.parametrize(
    ("algo", "overrides"),
    [
        ("smaddpg", {"bootstrap": "next_region"}),
        ("smaddpg", {"bootstrap": "own"}),
        ("iddpg", {}),
        ("smaddpg", {"policy_groups": "all"}),  # per-seed policy calls, not batched acting
        ("smaddpg", {"exploration": "ou", "noise": 0.1}),  # each seed's OU state carried
        ("smaddpg", {"exploration": "ou", "noise": 0.1, "policy_groups": "all"}),
        ("smaddpg", {"n_steps": 5}),  # n-step transitions across the one-step batches
        ("iddpg", {"actor_average": 40}),  # each learner's average moves with its updates
    ],
)
def test_lockstep_per_region_learners_match_plain(
    algo: str, overrides: dict[str, Any], float64: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SMADDPG / IDDPG in lockstep: only each seed's acting learners update (their own
    Adam and targets), in the plain order; every learner of every seed matches, with
    either bootstrap (``next_region``: the target reads the seed's other learners)."""

    seeds = [3, 4]
    # random start states, so that both regions' learners act and learn (from x0 = 2
    # alone these seeds never leave R1)
    kw: dict[str, Any] = {
        "overrides": {**_PINNED, **overrides},
        "train_overrides": {**_PINNED_TRAIN, "random_x0": True},
    }
    from switched_marl.training.acting import BatchedActing

    calls = []
    batched = BatchedActing.__call__
    monkeypatch.setattr(
        BatchedActing, "__call__", lambda self, td: calls.append(1) or batched(self, td)
    )
    lock = train_lockstep("FO-v0", algo, seeds=seeds, **kw)
    # the default policy runs every seed's actors in one batched call
    assert bool(calls) == (overrides.get("policy_groups", "active") == "active")
    plain = [train("FO-v0", algo, seed=s, logger=None, **kw) for s in seeds]
    for a, b in zip(lock, plain, strict=True):
        assert b.summary["status"] == "completed"
        assert b.summary["updates"] >= 250
        # both regions act and learn, at different rates (the per-agent counts match)
        counts = [c["updates"] for c in b.summary["agents"].values()]
        assert all(counts) and len(set(counts)) > 1, counts
        _compare(a, b)


@pytest.mark.parametrize(
    ("algo", "extra"),
    [
        ("ddpg", {}),
        ("smaddpg", {}),
        ("iddpg", {}),
        ("ddpg", {"lr_schedule": "cosine", "lr_final": 0.2}),
        ("smaddpg", {"lr_schedule": "linear", "lr_final": 0.0}),
        ("ddpg", {"exploration": "ou", "noise": 0.1}),
        ("iddpg", {"exploration": "ou", "noise": 0.1}),
        ("ddpg", {"n_steps": 4}),
        ("ddpg", {"noise_schedule": "linear", "noise_final": 0.0}),
        ("iddpg", {"exploration": "ou", "noise": 0.1, "noise_schedule": "cosine"}),
    ],
)
def test_lockstep_with_env_copies_matches_plain(
    algo: str, extra: dict[str, Any], float64: Any
) -> None:
    """``num_envs`` copies per seed (the quick and standard suites' regime): each seed's
    block of copies runs as its own batched env (start states, noise, transitions and
    updates per batch), and every learner matches its plain run, with a progress-driven
    learning-rate schedule too."""

    seeds = [3, 4]
    kw: dict[str, Any] = {
        "overrides": {
            **_PINNED,
            **extra,
            "frames_per_batch": 20,
            "updates_per_step": 0.25,
            "actor_hidden": [32, 32],
            "critic_hidden": [32, 32],
        },
        "train_overrides": {"episodes": 9, "eval_every": 3, "random_x0": True, "num_envs": 3},
    }
    lock = train_lockstep("FO-v0", algo, seeds=seeds, **kw)
    plain = [train("FO-v0", algo, seed=s, logger=None, **kw) for s in seeds]
    for a, b in zip(lock, plain, strict=True):
        assert b.summary["status"] == "completed"
        assert b.summary["episodes"] == 9 and b.summary["updates"] >= 200
        _compare(a, b)


#: rows of one lockstep group with their own hyperparameters (every kind of ROW_FIELDS)
_ROWS: list[tuple[int, dict[str, Any]]] = [
    (3, {}),
    (
        4,
        {
            "actor_lr": 3e-4,
            "critic_lr": 1e-3,
            "tau": 0.1,
            "noise": 0.2,
            "noise_schedule": "linear",
            "noise_final": 0.25,
            "lr_schedule": "cosine",
            "lr_final": 0.5,
            "gamma": 0.95,
            "value_scale": 5.0,
        },
    ),
    (3, {"tau": 0.01, "noise": 0.02, "actor_lr": 5e-5, "value_scale": 12.5}),
]


@pytest.mark.parametrize("algo", ["ddpg", "smaddpg", "iddpg"])
def test_lockstep_rows_with_their_own_hyperparameters_match_their_own_runs(
    algo: str, float64: Any
) -> None:
    """A group whose rows differ in learning rates, their schedule, noise, its schedule,
    tau, gamma and value scale (two rows share a seed): each row is the plain run of its
    own seed and config (IDDPG: own-turn transitions, whose returns depend on gamma)."""
    from switched_marl.training.api import Row, train_rows

    train_kw = {**_PINNED_TRAIN, "random_x0": algo != "ddpg"}  # both regions act
    rows = [Row(seed, {**_PINNED, **extra}) for seed, extra in _ROWS]
    lock = train_rows("FO-v0", algo, rows, train_overrides=train_kw)
    for row, a in zip(rows, lock, strict=True):
        b = train(
            "FO-v0",
            algo,
            seed=row.seed,
            logger=None,
            overrides=dict(row.overrides),
            train_overrides=train_kw,
        )
        assert b.summary["status"] == "completed" and b.summary["updates"] >= 250
        assert a.summary["config"] == b.summary["config"]
        _compare(a, b)
    # rows 0 and 2 share seed 3 but not their settings: they really differ
    first, third = (lock[k].algorithm.state_dicts() for k in (0, 2))
    assert any(not torch.allclose(first[n][k], third[n][k]) for n in first for k in first[n])


def test_lockstep_rows_may_differ_only_in_row_fields() -> None:
    from switched_marl.training.api import Row, train_rows

    with pytest.raises(ValueError, match="'batch_size'.*may differ only in actor_lr"):
        train_rows("FO-v0", "ddpg", [Row(0), Row(1, {"batch_size": 32})])
    with pytest.raises(ValueError, match="rows must be non-empty"):
        train_rows("FO-v0", "ddpg", [])


def test_a_callback_prunes_one_row_and_the_others_go_on() -> None:
    from switched_marl.training import Callbacks
    from switched_marl.training.api import Row, train_rows

    class PruneSecond(Callbacks):
        def __init__(self) -> None:
            self.seen: list[tuple[int, int]] = []

        def on_evaluated(self, slot: int, row: dict[str, Any]) -> None:
            self.seen.append((slot, row["episode"]))

        def stop_slot(self, slot: int, row: dict[str, Any]) -> bool:
            return slot == 1

    kw: dict[str, Any] = {
        "overrides": {"batch_size": 16},
        "train_overrides": {"episodes": 3, "eval_every": 1},
    }
    hooks = PruneSecond()
    res = train_rows(
        "FO-v0", "smaddpg", [Row(0), Row(1, {"noise": 0.1}), Row(2)], callbacks=hooks, **kw
    )
    assert [r.summary["status"] for r in res] == ["completed", "pruned", "completed"]
    assert res[1].summary["episodes"] == 1 and res[0].summary["episodes"] == 3
    assert (1, 2) not in hooks.seen and (0, 2) in hooks.seen
    plain = train("FO-v0", "smaddpg", seed=0, logger=None, callbacks=PruneSecond(), **kw)
    assert plain.summary["status"] == "completed"  # slot 0 is never pruned


def test_lockstep_scope() -> None:
    from switched_marl.training.api import supports_lockstep, train_lockstep

    assert supports_lockstep("ddpg", "FO-v0")
    assert supports_lockstep("smaddpg", "MR-v0") and supports_lockstep("iddpg", "FO-v0")
    assert supports_lockstep("ddpg", "FO-v0", train_overrides={"num_envs": 2})
    assert not supports_lockstep("ddpg", "FO-v0", backend="pettingzoo")
    with pytest.raises(ValueError, match="backend='pettingzoo'"):
        train_lockstep("FO-v0", "smaddpg", seeds=[0, 1], backend="pettingzoo")
    with pytest.raises(ValueError, match="seeds"):
        train_lockstep("FO-v0", "ddpg", seeds=[1, 1])
    with pytest.raises(ValueError, match="adam must be"):
        train_lockstep("FO-v0", "ddpg", seeds=[0], adam="sgd")


def test_lockstep_capability_is_declared_and_cleared_by_an_override() -> None:
    """A core subclass overriding an engine-replaced hook, or a policy subclass with its
    own forward, loses the capability unless it declares it again."""
    from switched_marl.algorithms.ddpg import DDPG, ActiveGroupPolicy, DDPGConfig
    from switched_marl.training.lockstep import lockstep_unsupported

    class OwnUpdate(DDPG):
        def update(self, *args, **kwargs):  # pragma: no cover - never called
            return super().update(*args, **kwargs)

    class Declared(OwnUpdate):
        lockstep = True

    class OwnLoss(DDPG):
        loss_terms = ("loss_value",)  # not a hook: still lockstep

    assert DDPG.lockstep and OwnLoss.lockstep and Declared.lockstep
    assert not OwnUpdate.lockstep
    assert (
        lockstep_unsupported(OwnUpdate, DDPGConfig(), None) == "OwnUpdate overrides DDPGCore.update"
    )
    assert lockstep_unsupported(Declared, DDPGConfig(), None) is None

    class Drawn(ActiveGroupPolicy):
        def forward(self, tensordict):  # pragma: no cover - never called
            return super().forward(tensordict)

    class Same(ActiveGroupPolicy):
        pass

    assert ActiveGroupPolicy.batched_form == "groups" and Same.batched_form == "groups"
    assert Drawn.batched_form is None


@pytest.mark.parametrize(
    ("env_id", "algo", "extra"),
    [
        ("FO-v0", "ddpg", {}),
        ("MR-v0", "ddpg", {"actor_hidden": [32, 32, 32], "critic_hidden": [32, 32]}),
        ("FO-v0", "smaddpg", {"bootstrap": "next_region"}),  # targets given with the sample
        ("FO-v0", "iddpg", {"normalize_inputs": False}),
        (
            "FO-v0",
            "ddpg",
            {"critic_activation": "elu", "critic_advantage": 0.5, "value_max": 0.0},
        ),
    ],
)
def test_rowwise_loss_is_the_vmapped_loss_bitwise(
    env_id: str, algo: str, extra: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The lockstep default runs the stacked DDPGLoss as one call on a row-wise copy of
    the loss module (batched linear layers) instead of vmap: the same products, so whole
    runs are bitwise equal, in float32, every parameter and evaluation."""
    from switched_marl.training import acting, rowwise

    used: list[str] = []
    batched, vmapped = rowwise.batched_loss, rowwise.vmapped_loss

    def spy_batched(*args: Any, **kwargs: Any) -> Any:
        out = batched(*args, **kwargs)
        used.append("rowwise" if out is not None else "none")
        return out

    def spy_vmapped(*args: Any, **kwargs: Any) -> Any:
        used.append("vmap")
        return vmapped(*args, **kwargs)

    converted: list[int] = []
    to_rowwise = rowwise.to_rowwise

    def spy_rowwise(nets: Any) -> bool:
        converted.append(len(nets))
        return to_rowwise(nets)

    monkeypatch.setattr(rowwise, "batched_loss", spy_batched)
    monkeypatch.setattr(rowwise, "vmapped_loss", spy_vmapped)
    monkeypatch.setattr(rowwise, "to_rowwise", spy_rowwise)
    monkeypatch.setattr(acting, "to_rowwise", spy_rowwise)
    kw: dict[str, Any] = {
        "overrides": {"batch_size": 16, **extra},
        "train_overrides": {"episodes": 3, "eval_every": 1, "random_x0": True},
    }
    fast = train_lockstep(env_id, algo, seeds=[3, 4], **kw)
    assert used and set(used) == {"rowwise"}, used  # no fallback for the library's nets
    assert 1 in converted  # the batched acting policy's actor too
    used.clear()
    converted.clear()
    slow = train_lockstep(env_id, algo, seeds=[3, 4], loss="vmap", **kw)
    assert used and set(used) == {"vmap"} and not converted, (used, converted)
    for a, b in zip(fast, slow, strict=True):
        assert a.summary["updates"] == b.summary["updates"] >= 100
        assert [r["J"] for r in a.curve] == [r["J"] for r in b.curve]
        sa, sb = a.algorithm.state_dicts(), b.algorithm.state_dicts()
        assert sa.keys() == sb.keys()
        for name in sb:
            for key, value in sb[name].items():
                assert torch.equal(sa[name][key], value), f"{name} {key}"
    with pytest.raises(ValueError, match="loss must be"):
        train_lockstep(env_id, algo, seeds=[0], loss="jit")


def test_rowwise_copy_refuses_unknown_modules() -> None:
    """A network with a module the row-wise copy does not know (here a LayerNorm, whose
    parameters are not per-row linear weights) falls back to vmap, and the template
    loss is left untouched."""
    from tensordict.nn import TensorDictModule
    from torch import nn
    from torchrl.objectives import DDPGLoss

    from switched_marl.training import rowwise

    actor = TensorDictModule(
        nn.Sequential(nn.Linear(2, 8), nn.LayerNorm(8), nn.Linear(8, 1)),
        in_keys=["observation"],
        out_keys=["action"],
    )

    class Q(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = nn.Linear(3, 1)

        def forward(self, o: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            return self.net(torch.cat([o, a], -1))

    critic = TensorDictModule(
        Q(), in_keys=["observation", "action"], out_keys=["state_action_value"]
    )
    loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
    assert rowwise.rowwise_copy(loss) is None
    assert rowwise.batched_loss(loss, ("loss_actor",)) is None
    assert type(loss.actor_network.module[0]) is nn.Linear  # the template is not modified


def test_stacked_replay_rows_are_torchrl_buffers() -> None:
    """Each row of ``StackedReplay`` holds what a TorchRL ring buffer of the same capacity
    holds after the same writes, in the same slots, whatever the order rows are written."""
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from switched_marl.training.replay import StackedReplay

    gen = torch.Generator().manual_seed(0)
    n_rows, capacity = 4, 7
    stacked = StackedReplay(n_rows, capacity)
    buffers = [TensorDictReplayBuffer(storage=LazyTensorStorage(capacity)) for _ in range(n_rows)]
    counter = 0
    for _ in range(12):  # batches of 0..9 transitions to random rows, wrapping the rings
        m = int(torch.randint(0, 10, (1,), generator=gen))
        rows = torch.randint(0, n_rows, (m,), generator=gen)
        td = TensorDict({"x": torch.arange(counter, counter + m).float()[:, None]}, [m])
        counter += m
        if m:
            stacked.add(rows, td)
        for r in range(n_rows):
            if bool((rows == r).any()):
                buffers[r].extend(td[rows == r])
    for r in range(n_rows):
        n = len(buffers[r])
        assert stacked.length(r) == n
        assert torch.equal(stacked.data[r, :n]["x"], buffers[r].storage[:n]["x"])
    # sampling: TorchRL's RandomSampler indices from torch's generator
    torch.manual_seed(5)
    index = torch.stack([stacked.draw(r, 6) for r in range(n_rows)])
    torch.manual_seed(5)
    expected = [buffers[r].sample(6)["x"] for r in range(n_rows)]
    got = stacked.gather(index, torch.arange(n_rows))["x"]
    for r in range(n_rows):
        assert torch.equal(got[r], expected[r])
    with pytest.raises(ValueError, match="capacity"):
        stacked.add(
            torch.zeros(capacity + 1, dtype=torch.int64),
            TensorDict({"x": torch.zeros(capacity + 1, 1)}, [capacity + 1]),
        )


def test_keep_heap_stops_the_page_faults_of_a_training_step() -> None:
    """``keep_heap`` (called by ``training_numerics``): after it, a loop that
    allocates and frees MB-sized tensors, as a training step does, no longer faults in
    fresh pages. In a fresh process (the setting is process-wide), which first pins
    glibc's default mmap threshold (128 KiB) so that the heap's starting state does not
    depend on what ran before."""
    import subprocess
    import sys

    code = """
import ctypes, resource, torch
from switched_marl.training.numerics import keep_heap
def churn():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(50):
        live = [torch.empty(2560, 256).fill_(1.0) for _ in range(8)]
        del live
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
try:
    pinned = ctypes.CDLL(None).mallopt(-3, 128 * 1024) == 1  # M_MMAP_THRESHOLD
except AttributeError:
    pinned = False
default = [churn() for _ in range(2)]
applied = keep_heap()
kept = [churn() for _ in range(3)]
print(int(pinned and applied), default[-1], kept[-1])
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    applied, default, kept = map(int, out.stdout.split())
    if not applied:
        pytest.skip("not glibc: keep_heap does nothing here")
    # 400 allocations of 2.5 MiB: each one fresh pages by default (640 faults each)
    assert default > 100_000, default
    assert kept * 100 < default, (default, kept)
