"""Stacked rows are single runs: every row of a group trained side by side by the
row-native core (:func:`~switched_marl.training.train_lockstep`, :func:`train_rows`) is
the run :func:`~switched_marl.training.train` gives for its seed and config alone (float64,
to the rounding of stacked matrix products): early stops, random starts from each seed's own stream, start boxes, per-region
learners with either bootstrap, own-turn transitions, OU noise, n-step transitions, env
copies, schedules and rows with their own hyperparameters. And the glibc heap setting
training runs under.
"""

from __future__ import annotations

from typing import Any

import pytest
import torch

from switched_marl.training.api import Row, train, train_lockstep, train_rows

# the fast subset (`pytest -m "not slow"`) leaves this module out: it trains many tiny runs
pytestmark = pytest.mark.slow


# The settings the stops below were measured with, pinned against preset changes.
_PINNED: dict[str, Any] = {"value_scale": 0.0}
_PINNED_TRAIN: dict[str, Any] = {"episodes": 4, "eval_every": 2, "random_x0": False}


# Tolerance: in float64 a row and its single run differ only by the rounding of stacked
# (L learners) against single (L = 1) matrix products, which BLAS may block differently
# for 256-wide layers, amplified by the closed loop (tiny nets come out bitwise:
# tests/test_offpolicy.py, tests/test_ddpg_family.py). A mismatch of any random stream
# (init, noise, replay indices, x0) or of the update rule moves parameters by about one
# Adam step (lr = 1e-4) or more within a few updates, so 1e-7 separates the two by orders
# of magnitude either way.
_ATOL = 1e-7


def _compare(lock: Any, plain: Any) -> None:
    """The row and the single run are the same run: counts, curves and every parameter."""
    a, b = lock.summary, plain.summary
    for key in ("status", "episodes", "env_steps", "updates", "agents", "seed"):
        assert a[key] == b[key], key
    assert a["lockstep"]["seeds"]
    assert [r["episode"] for r in lock.curve] == [r["episode"] for r in plain.curve]
    for ra, rb in zip(lock.curve, plain.curve, strict=True):
        assert ra.keys() == rb.keys()
        assert ra["J"] == pytest.approx(rb["J"], rel=_ATOL, abs=_ATOL)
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


@pytest.mark.parametrize("extra", [{}, {"n_steps": 3}])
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
        ("smaddpg", {"exploration": "ou", "noise": 0.1}),  # each seed's OU state carried
        ("smaddpg", {"n_steps": 5}),  # n-step transitions across the one-step batches
    ],
)
def test_lockstep_per_region_learners_match_plain(
    algo: str, overrides: dict[str, Any], float64: Any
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
    lock = train_lockstep("FO-v0", algo, seeds=seeds, **kw)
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


#: rows of one stacked group with their own hyperparameters (the core's row fields)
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
    tau and value scale (two rows share a seed): each row is the plain run of its own seed
    and config."""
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
    with pytest.raises(ValueError, match="'batch_size'.*may differ only in actor_lr"):
        train_rows("FO-v0", "ddpg", [Row(0), Row(1, {"batch_size": 32})])
    with pytest.raises(ValueError, match="rows must be non-empty"):
        train_rows("FO-v0", "ddpg", [])


def test_a_callback_prunes_one_row_and_the_others_go_on() -> None:
    from switched_marl.training import Callbacks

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
    from switched_marl.training.api import supports_lockstep

    assert supports_lockstep("ddpg", "FO-v0")
    assert supports_lockstep("smaddpg", "MR-v0") and supports_lockstep("iddpg", "FO-v0")
    assert supports_lockstep("ddpg", "FO-v0", train_overrides={"num_envs": 2})
    assert not supports_lockstep("ddpg", "FO-v0", backend="pettingzoo")
    with pytest.raises(ValueError, match="backend='pettingzoo'"):
        train_lockstep("FO-v0", "smaddpg", seeds=[0, 1], backend="pettingzoo")
    with pytest.raises(ValueError, match="seeds"):
        train_lockstep("FO-v0", "ddpg", seeds=[1, 1])
    with pytest.raises(ValueError, match="'gamma'.*may differ only in actor_lr"):
        train_rows("FO-v0", "ddpg", [Row(0), Row(1, {"gamma": 0.9})])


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
