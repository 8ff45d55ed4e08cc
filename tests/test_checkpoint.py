"""Resumable training: a stacked group killed between evaluations resumes from its last
checkpoint and ends bitwise as the uninterrupted run; a tuning trial and a benchmark group
killed by SIGKILL resume from theirs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from switched_marl.training import Callbacks, Row, train_rows
from switched_marl.training.checkpoint import CheckpointError

# the fast subset (`pytest -m "not slow"`) leaves this module out: it trains, kills and resumes lockstep groups
pytestmark = pytest.mark.slow

SMALL = {"actor_hidden": (32, 32), "critic_hidden": (32, 32), "batch_size": 32}
TRAIN = {"episodes": 6, "eval_every": 2}


class Killed(BaseException):
    """Stands for the process being killed (not caught by the loop)."""


class Hooks(Callbacks):
    """Kill the run at the evaluation of episode ``kill`` (before its checkpoint is
    written), and prune slot ``prune`` at its first cadence evaluation."""

    def __init__(self, kill: int | None = None, prune: int | None = None) -> None:
        self.kill, self.prune = kill, prune

    def on_evaluated(self, slot: int, row: dict) -> None:
        if self.kill is not None and row["episode"] >= self.kill:
            raise Killed

    def stop_slot(self, slot: int, row: dict) -> bool:
        return slot == self.prune


def _steady(summary: dict) -> dict:
    """A summary without its timings (which differ between any two runs)."""
    timing = ("wall", "cpu_time")
    steady = {
        k: v for k, v in summary.items() if not any(t in k for t in timing) and "_per_s" not in k
    }
    steady["lockstep"] = steady["lockstep"]["seeds"]
    return steady


def _assert_same(a: list, b: list) -> None:
    for ra, rb in zip(a, b, strict=True):
        assert _steady(ra.summary) == _steady(rb.summary)
        strip = [[{k: v for k, v in r.items() if k != "wall_s"} for r in x.curve] for x in (ra, rb)]
        assert strip[0] == strip[1]
        sa, sb = ra.algorithm.state_dicts(), rb.algorithm.state_dicts()
        assert sa.keys() == sb.keys()
        for name in sa:
            for key, value in sa[name].items():
                assert torch.equal(value, sb[name][key]), (name, key)


CASES = {
    # one learner per row, rows with their own learning rates (RowAdam), random starts and
    # both schedules
    "ddpg": (
        [Row(0, {"actor_lr": 1e-4}), Row(1, {"actor_lr": 3e-4})],
        {"lr_schedule": "linear", "noise_schedule": "linear"},
        {"random_x0": True},
        None,
    ),
    # per-region learners with OU noise (each row's processes in the algorithm's state),
    # batches that end mid-episode (150 frames, 100 per episode), a row pruned before the kill
    "smaddpg": ([Row(0), Row(1), Row(2)], {"exploration": "ou", "frames_per_batch": 150}, {}, 1),
    # n-step transitions: the open windows of every env copy carried over
    "ddpg+n_steps": ([Row(0), Row(1)], {"n_steps": 3, "frames_per_batch": 150}, {}, None),
    # own-turn transitions (turns open across batches)
    "iddpg": ([Row(0), Row(1)], {"frames_per_batch": 150}, {"random_x0": True}, None),
    # the row-native core: rows with their own rates and both schedules, random starts
    "td3": (
        [Row(0, {"actor_lr": 1e-4}), Row(1, {"actor_lr": 3e-4})],
        {"lr_schedule": "linear", "noise_schedule": "linear"},
        {"random_x0": True},
        None,
    ),
    # per-region TD3 learners, batches ending mid-episode, a row pruned before the kill
    "smatd3": ([Row(0), Row(1), Row(2)], {"frames_per_batch": 150}, {}, 1),
    # own-turn TD3 learners (turns open across batches)
    "itd3": ([Row(0), Row(1)], {"frames_per_batch": 150}, {"random_x0": True}, None),
    # SAC: rows with their own temperatures (log alpha and its Adam state ride along)
    "sac": (
        [Row(0, {"alpha_init": 1.0}), Row(1, {"alpha_init": 0.1, "alpha_lr": 1e-3})],
        {"lr_schedule": "linear", "frames_per_batch": 150},
        {"random_x0": True},
        None,
    ),
    # per-region SAC learners, a row pruned before the kill
    "smasac": ([Row(0), Row(1), Row(2)], {"frames_per_batch": 150}, {}, 1),
    # own-turn SAC learners (turns open across batches)
    "isac": ([Row(0), Row(1)], {"frames_per_batch": 150}, {"random_x0": True}, None),
}


@pytest.mark.parametrize("algo", sorted(CASES))
def test_a_killed_group_resumes_from_its_checkpoint_bitwise(algo, tmp_path):
    rows, overrides, train, prune = CASES[algo]
    algo = algo.split("+")[0]
    kw = {"overrides": {**SMALL, **overrides}, "train_overrides": {**TRAIN, **train}}
    plain = train_rows("FO-v0", algo, rows, callbacks=Hooks(prune=prune), **kw)
    ckpt = tmp_path / "group.pt"
    with pytest.raises(Killed):
        train_rows("FO-v0", algo, rows, checkpoint=ckpt, callbacks=Hooks(4, prune), **kw)
    assert ckpt.is_file()  # written at episode 2, not at the kill (episode 4)
    torch.load(ckpt, weights_only=True)  # plain data: nothing in it can run code
    resumed = train_rows("FO-v0", algo, rows, checkpoint=ckpt, callbacks=Hooks(prune=prune), **kw)
    assert not ckpt.exists()  # deleted when the group ended
    _assert_same(plain, resumed)
    if prune is not None:
        assert resumed[prune].summary["status"] == "pruned"


def test_a_damaged_or_foreign_checkpoint(tmp_path):
    kw = {"overrides": SMALL, "train_overrides": TRAIN}
    ckpt = tmp_path / "group.pt"
    ckpt.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=f"{ckpt}: not a readable training checkpoint"):
        train_rows("FO-v0", "ddpg", [Row(0)], checkpoint=ckpt, **kw)
    assert ckpt.read_bytes() == b"not a checkpoint"  # nothing overwritten
    ckpt.unlink()
    with pytest.raises(Killed):
        train_rows("FO-v0", "ddpg", [Row(5)], checkpoint=ckpt, callbacks=Hooks(4), **kw)
    # another run's checkpoint (other seeds): ignored with a warning, the run starts afresh
    with pytest.warns(UserWarning, match="a checkpoint of another run"):
        resumed = train_rows("FO-v0", "ddpg", [Row(0)], checkpoint=ckpt, **kw)
    _assert_same(train_rows("FO-v0", "ddpg", [Row(0)], **kw), resumed)


def test_an_engine_without_checkpoints_trains_without_one(tmp_path):
    """The plain engine (one run of any algorithm, a plug-in's included) keeps no
    checkpoint: asked for one, the loop warns and trains the run as without it."""
    from switched_marl.algorithms.presets import resolve
    from switched_marl.algorithms.registry import get_algorithm
    from switched_marl.catalogue import load_system
    from switched_marl.training.loop import Slot, run_slots
    from switched_marl.training.plain import PlainEngine

    def run(checkpoint):
        cls = get_algorithm("ddpg")
        config, train_cfg = resolve(cls.config_class, "FO-v0", None, SMALL, TRAIN)
        system = load_system("FO-v0")
        algo = cls(system, config, seed=0)
        engine = PlainEngine(system, algo, config, train_cfg, 0, "native")
        meta = {"name": "ddpg", "cls": cls, "backend": "native", "preset": None}
        slot = Slot(seed=0, algorithm=algo, config=config)
        kw = {"system": system, "train_cfg": train_cfg, "meta": meta, "checkpoint": checkpoint}
        return run_slots(engine, [slot], **kw)[0]

    ckpt = tmp_path / "run.pt"
    with pytest.warns(UserWarning, match=f"{ckpt}: not written: the PlainEngine has no"):
        without = run(ckpt)
    assert not ckpt.exists()
    plain = run(None)
    assert [r["J"] for r in without.curve] == [r["J"] for r in plain.curve]


def _kill_when(cmd: list[str], folder: Path, cwd: Path, limit_s: float = 240) -> None:
    """Run ``cmd``; SIGKILL it (its process group) once a checkpoint appears in ``folder``."""
    proc = subprocess.Popen(
        cmd, cwd=cwd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.monotonic() + limit_s
    try:
        while not (folder.is_dir() and any(folder.glob("*.pt"))):
            if proc.poll() is not None:
                raise AssertionError(f"ended before a checkpoint: {proc.stderr.read()!r}")
            if time.monotonic() > deadline:
                raise AssertionError("no checkpoint in time")
            time.sleep(0.2)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def test_a_tuning_trial_killed_by_sigkill_resumes_from_its_checkpoint(tmp_path):
    pytest.importorskip("optuna")
    import optuna

    from switched_marl.tune.study import Budget, run_study, study_name

    budget = Budget(trials=1, seeds_per_trial=2, episodes_per_trial=6)
    kw = {"evaluations": 3, "prune": False}
    straight = run_study("FO-v0", "smaddpg", budget, tmp_path / "a.sqlite", **kw)
    storage = tmp_path / "b.sqlite"
    code = (
        "from switched_marl.tune.study import Budget, run_study;"
        f"run_study('FO-v0', 'smaddpg', Budget(1, 2, 6), {str(storage)!r},"
        " evaluations=3, prune=False)"
    )
    folder = storage.with_name(f"{storage.name}.checkpoints")
    _kill_when([sys.executable, "-c", code], folder, tmp_path)
    resumed = run_study("FO-v0", "smaddpg", budget, storage, **kw)
    assert resumed.best_value == straight.best_value  # the same trial, bitwise
    assert not any(folder.glob("*.pt"))
    trials = optuna.load_study(
        study_name=study_name("smaddpg", "FO-v0", budget), storage=f"sqlite:///{storage}"
    ).get_trials()
    assert [t.state.name for t in trials] == ["FAIL", "COMPLETE"]
    # the rerun trial carries the intermediate values of the evaluations before the kill
    assert sorted(trials[1].intermediate_values) == [2, 4]


def test_a_benchmark_group_killed_by_sigkill_resumes_from_its_checkpoint(tmp_path):
    from switched_marl.bench.execute import execute_runs
    from switched_marl.bench.suite import load_suite

    suite = tmp_path / "ck.toml"
    suite.write_text(
        'name = "ck"\ndescription = "d"\nenvs = ["FO-v0"]\nalgorithms = ["ddpg"]\n'
        "seeds = 2\nepisodes = 6\neval_every = 2\n"
        "[algorithm.ddpg]\noverrides = { actor_hidden = [32, 32], critic_hidden = [32, 32] }\n"
    )
    specs = load_suite(str(suite)).runs()
    straight = execute_runs(specs)
    folder = tmp_path / "checkpoints"
    code = (
        "from switched_marl.bench.execute import execute_runs;"
        "from switched_marl.bench.suite import load_suite;from pathlib import Path;"
        f"execute_runs(load_suite({str(suite)!r}).runs(), checkpoints=Path({str(folder)!r}))"
    )
    _kill_when([sys.executable, "-c", code], folder, tmp_path)
    resumed = execute_runs(specs, checkpoints=folder)
    assert [o.final_J for o in resumed] == [o.final_J for o in straight]
    assert [o.curve for o in resumed] == [o.curve for o in straight]
    assert not any(folder.glob("*.pt"))
