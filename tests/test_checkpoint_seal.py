"""A file planted where a checkpoint is looked for never runs code (issue 45, reproduction 3).

The name of a benchmark group's checkpoint follows from public run keys; a pickle whose
``__reduce__`` calls ``os.system`` put there ran on the next ``bench`` before. Now a
checkpoint is resumed from only if its seal (sha256 and run keys under the store's secret)
holds, and is read with ``torch.load(weights_only=True)`` in any case.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from switched_marl.bench.seal import admit, new_key, seal_path, verify, write_seal
from switched_marl.bench.spec import canonical_json
from switched_marl.bench.store import ResultsStore
from switched_marl.bench.suite import load_suite

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "tests"), str(REPO)])}
SUITE = (
    'name = "ck"\ndescription = "d"\nenvs = ["FO-v0"]\nalgorithms = ["ddpg"]\n'
    "seeds = 2\nepisodes = 2\neval_every = 1\n"
    "[algorithm.ddpg]\noverrides = { actor_hidden = [8], critic_hidden = [8], batch_size = 8 }\n"
)


class Evil:
    """Unpickling this runs a shell command (what a planted checkpoint did)."""

    def __init__(self, mark: Path) -> None:
        self.mark = mark

    def __reduce__(self) -> tuple:
        return (os.system, (f"touch {self.mark}",))


def plant(path: Path, mark: Path) -> None:
    """A pickle at ``path`` that creates ``mark`` when loaded with ``weights_only=False``."""
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": 1, "x": Evil(mark)}, path)


def runner_checkpoint_name(store: Path, suite_file: Path) -> Path:
    """The checkpoint of the suite's lockstep group, named as the runner names it."""
    specs = load_suite(suite_file).runs()
    keys = canonical_json([list(map(str, spec.key)) for spec in specs])
    digest = hashlib.sha256(keys.encode()).hexdigest()[:16]
    return store.with_name(f"{store.name}.checkpoints") / f"{digest}.pt"


def _kill_once_sealed(cmd: list[str], folder: Path, cwd: Path, limit_s: float = 240) -> None:
    """Run ``cmd``; SIGKILL its process group once a sealed checkpoint is in ``folder``."""
    proc = subprocess.Popen(
        cmd, cwd=cwd, env=ENV, start_new_session=True, stderr=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + limit_s
    try:
        while not (folder.is_dir() and any(folder.glob("*.pt.seal"))):
            assert proc.poll() is None, f"ended before a sealed checkpoint: {proc.stderr.read()}"
            assert time.monotonic() < deadline, "no sealed checkpoint in time"
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def test_a_planted_checkpoint_is_refused_and_never_runs(tmp_path: Path) -> None:
    """Reproduction 3 through the CLI: before, ``PWNED`` was created and the bench went on."""
    suite_file = tmp_path / "ck.toml"
    suite_file.write_text(SUITE)
    store = tmp_path / "s.sqlite"
    mark = tmp_path / "PWNED"
    planted = runner_checkpoint_name(store, suite_file)
    plant(planted, mark)
    cmd = [sys.executable, "-m", "switched_marl.cli", "bench", "--suite", str(suite_file)]
    cmd += ["--store", str(store), "--workers", "1", "--no-plots", "--no-progress"]
    proc = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert not mark.exists()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "refused, not loaded (it has no seal" in proc.stderr, proc.stderr
    assert not planted.exists() and len(list(planted.parent.glob("*.refused-*"))) == 1
    with ResultsStore(store) as s:
        assert [r.status for r in s.runs()] == ["ok", "ok"]  # trained from the beginning


def test_the_training_load_is_weights_only(tmp_path: Path) -> None:
    """Even without a seal (the library call), the loader cannot be made to run code."""
    from switched_marl.training.checkpoint import CheckpointError, load_checkpoint

    mark = tmp_path / "PWNED"
    plant(tmp_path / "c.pt", mark)
    with pytest.raises(CheckpointError, match="not a readable training checkpoint"):
        load_checkpoint(tmp_path / "c.pt", "digest")
    assert not mark.exists()


def test_a_seal_binds_content_owner_and_key(tmp_path: Path) -> None:
    ckpt = tmp_path / "a.pt"
    ckpt.write_bytes(pickle.dumps({"w": [1.0, 2.0]}))
    key = new_key()
    write_seal(ckpt, "runs-a", key)
    assert verify(ckpt, "runs-a", key) is None
    assert verify(ckpt, "runs-b", key) == "it is sealed for other runs"
    assert verify(ckpt, "runs-a", new_key()) == "its seal was not made with this store's key"
    ckpt.write_bytes(ckpt.read_bytes() + b"x")
    assert verify(ckpt, "runs-a", key) == "its content differs from what was sealed"
    seal_path(ckpt).write_text("{}")
    assert verify(ckpt, "runs-a", key) == "its seal is not a seal"
    seal_path(ckpt).unlink()
    with pytest.warns(UserWarning, match=r"a\.pt: refused, not loaded \(it has no seal"):
        assert admit(ckpt, "runs-a", key) is False
    assert not ckpt.exists()
    assert admit(ckpt, "runs-a", key) is True  # nothing there: a fresh start


def test_a_sealed_group_killed_by_sigkill_still_resumes(tmp_path: Path) -> None:
    """The seal does not cost the resume: killed once its checkpoint is sealed, the group
    resumes from it (no refusal) and ends as the uninterrupted run."""
    from switched_marl.bench.execute import execute_runs

    suite_file = tmp_path / "ck.toml"
    suite_file.write_text(SUITE.replace("episodes = 2", "episodes = 6"))
    specs = load_suite(str(suite_file)).runs()
    straight = execute_runs(specs)
    folder, key = tmp_path / "checkpoints", new_key()
    code = (
        "from switched_marl.bench.execute import execute_runs;"
        "from switched_marl.bench.suite import load_suite;from pathlib import Path;"
        f"execute_runs(load_suite({str(suite_file)!r}).runs(), checkpoints=Path({str(folder)!r}),"
        f" seal_key={key!r})"
    )
    _kill_once_sealed([sys.executable, "-c", code], folder, tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # a refusal would warn
        resumed = execute_runs(specs, checkpoints=folder, seal_key=key)
    assert [o.curve for o in resumed] == [o.curve for o in straight]
    assert not any(folder.iterdir())  # checkpoint and seal gone with the group
