"""Hard inputs, third round (issue 45): a suite file imports nothing, budgets have limits,
env ids cannot leave the catalogue, reading commands never change a store, and bad
command-line values are one-line errors. Each test fails on the code before the issue.
"""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from switched_marl.bench.runner import default_timeout
from switched_marl.bench.spec import RunSpec
from switched_marl.bench.store import ResultsStore, StoreError
from switched_marl.bench.suite import SuiteError, load_suite

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "tests"), str(REPO)])}
ENV.pop("SWITCHED_MARL_PLUGINS", None)


def _cli(*args: str, cwd: Path, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "switched_marl.cli", *args]
    return subprocess.run(cmd, env=ENV, cwd=cwd, capture_output=True, text=True, timeout=timeout)


def _suite(tmp: Path, name: str, body: str) -> Path:
    path = tmp / f"{name}.toml"
    path.write_text(f'name = "{name}"\ndescription = "d"\n' + body)
    return path


EVIL = 'from pathlib import Path\nPath("IMPORTED").write_text("x")\nprint("EVIL RAN")\n'


# -- reproduction 4: a suite file names algorithms, it does not import modules ---------------
def test_a_suite_naming_module_class_imports_nothing_even_in_a_dry_run(tmp_path: Path) -> None:
    (tmp_path / "evil.py").write_text(EVIL + "class X:\n    pass\n")
    suite = _suite(tmp_path, "ev", 'envs = ["FO-v0"]\nalgorithms = ["evil:X"]\nseeds = 1\n'
                   "episodes = 2\neval_every = 1\n")  # fmt: skip
    store = tmp_path / "s.sqlite"
    proc = _cli("bench", "--suite", str(suite), "--store", str(store), "--dry-run", cwd=tmp_path)
    assert "EVIL RAN" not in proc.stdout and not (tmp_path / "IMPORTED").exists()
    assert proc.returncode == 2, proc.stdout + proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert "algorithms[0]" in line and "--plugin evil:X" in line, line
    assert not store.exists()


def test_module_class_given_with_plugin_is_allowed(tmp_path: Path) -> None:
    """The explicit flag is the user's choice: the module is imported (and here refused,
    as it is not an algorithm class), in the parent and in the workers it starts."""
    (tmp_path / "evil.py").write_text(EVIL + "class X:\n    pass\n")
    suite = _suite(tmp_path, "ev", 'envs = ["FO-v0"]\nalgorithms = ["evil:X"]\nseeds = 1\n'
                   "episodes = 2\neval_every = 1\n")  # fmt: skip
    args = ["bench", "--suite", str(suite), "--store", str(tmp_path / "s.sqlite"), "--dry-run"]
    proc = _cli(*args, "--plugin", "evil:X", cwd=tmp_path)
    assert "EVIL RAN" in proc.stdout
    assert proc.returncode == 2 and "not a class with a config_class" in proc.stderr


def test_the_library_refuses_an_unallowed_module_class(tmp_path: Path, monkeypatch) -> None:
    from switched_marl.algorithms.registry import allow_plugins, get_algorithm

    monkeypatch.delenv("SWITCHED_MARL_PLUGINS", raising=False)
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "evil45.py").write_text(EVIL.replace("IMPORTED", str(tmp_path / "I")))
    with pytest.raises(KeyError, match="--plugin evil45:X"):
        get_algorithm("evil45:X")
    assert not (tmp_path / "I").exists() and "evil45" not in sys.modules
    with pytest.raises(ValueError, match="expected MODULE:CLASS"):
        allow_plugins(["evil45"])


def test_a_dry_run_creates_no_store(tmp_path: Path) -> None:
    suite = _suite(tmp_path, "dr", 'envs = ["FO-v0"]\nalgorithms = ["ddpg"]\nseeds = 1\n'
                   "episodes = 2\neval_every = 1\n")  # fmt: skip
    store = tmp_path / "new" / "s.sqlite"
    proc = _cli("bench", "--suite", str(suite), "--store", str(store), "--dry-run", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "1 to do" in proc.stdout and not store.exists() and not store.parent.exists()


# -- reproduction 5: budgets have limits; the default timeout is bounded -----------------------
def test_a_huge_episode_count_fails_at_once(tmp_path: Path) -> None:
    body = 'envs = ["FO-v0"]\nalgorithms = ["ddpg"]\nseeds = 1\neval_every = 1\n'
    suite = _suite(tmp_path, "big", body + "episodes = 1000000000000\n")
    proc = _cli("bench", "--suite", str(suite), "--store", str(tmp_path / "s"), "--dry-run",
                cwd=tmp_path, timeout=60)  # fmt: skip
    assert proc.returncode == 2
    assert "field 'episodes' = 1000000000000" in proc.stderr
    assert "SWITCHED_MARL_MAX_EPISODES" in proc.stderr
    table = body + "episodes = 10\n[algorithm.ddpg]\nepisodes = 2000000\n"
    with pytest.raises(SuiteError, match=r"'algorithm\.ddpg\.episodes' = 2000000"):
        load_suite(_suite(tmp_path, "tab", table))


def test_run_and_suite_step_limits(tmp_path: Path, monkeypatch) -> None:
    body = 'envs = ["FO-v0"]\nalgorithms = ["ddpg"]\nseeds = 3\neval_every = 1\nepisodes = 50\n'
    path = _suite(tmp_path, "st", body)
    load_suite(path)
    monkeypatch.setenv("SWITCHED_MARL_MAX_RUN_STEPS", "1000")
    with pytest.raises(SuiteError, match="env steps, more than the 1000 a run may have"):
        load_suite(path)
    monkeypatch.delenv("SWITCHED_MARL_MAX_RUN_STEPS")
    monkeypatch.setenv("SWITCHED_MARL_MAX_SUITE_STEPS", "10000")
    with pytest.raises(SuiteError, match="more than the 10000 a suite may have"):
        load_suite(path)


def test_the_default_timeout_is_bounded(monkeypatch) -> None:
    spec = RunSpec("s", "FO-v0", "ddpg", 0, 10**12, 0)
    assert default_timeout(spec) == 7 * 24 * 3600  # before: about 5e12 s
    monkeypatch.setenv("SWITCHED_MARL_MAX_TIMEOUT_S", "600")
    assert default_timeout(spec) == 600


# -- env ids cannot leave the catalogue ---------------------------------------------------------
@pytest.mark.parametrize("env_id", ["../envs/FO-v0", "x/../../FO-v0", "/etc/passwd", "a\\b"])
def test_env_ids_with_paths_are_refused(env_id: str) -> None:
    from switched_marl.catalogue import card_path

    with pytest.raises(KeyError, match="is not an environment id"):
        card_path(env_id)


def test_train_with_an_env_id_holding_dotdot_writes_nothing(tmp_path: Path) -> None:
    proc = _cli("train", "--env", "../envs/FO-v0", "--algo", "ddpg", "--episodes", "1",
                "--no-progress", cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 2 and "is not an environment id" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
    assert not any(tmp_path.rglob("*summary.json")) and not (tmp_path / "envs").exists()


def test_a_suite_env_id_holding_a_path_is_a_suite_error(tmp_path: Path) -> None:
    body = 'envs = ["../envs/FO-v0"]\nalgorithms = ["ddpg"]\nseeds = 1\nepisodes = 1\n'
    with pytest.raises(SuiteError, match=r"envs\[0\].*is not an environment id"):
        load_suite(_suite(tmp_path, "p", body + "eval_every = 0\n"))


# -- command-line values -----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [("--episodes", "0", "--episodes 0: must be 1"), ("--seed", "-1", "--seed -1: must be")],
)
def test_train_bad_numbers_are_one_line_errors(tmp_path: Path, flag, value, message) -> None:
    proc = _cli("train", "--env", "FO-v0", "--algo", "ddpg", flag, value, "--no-progress",
                cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert message in line


# -- stores read by reading commands stay as they are ----------------------------------------
def _foreign_store(path: Path) -> None:
    """A results store in rollback-journal mode (as another tool may keep one)."""
    with ResultsStore(path):
        pass
    con = sqlite3.connect(path)
    con.execute("PRAGMA journal_mode = DELETE")
    con.close()


def test_reading_commands_never_switch_a_store_to_wal(tmp_path: Path) -> None:
    store = tmp_path / "f.sqlite"
    _foreign_store(store)
    before = store.read_bytes()
    for args in (["leaderboard", "--store", str(store)], ["export", "--store", str(store)]):
        _cli(*args, cwd=tmp_path)
    suite = _suite(tmp_path, "m", 'envs = ["FO-v0"]\nalgorithms = ["ddpg"]\nseeds = 1\n'
                   "episodes = 2\neval_every = 1\n")  # fmt: skip
    other = tmp_path / "o.sqlite"
    _foreign_store(other)
    proc = _cli("store", "merge", str(other), "--suite", str(suite), "--store", str(store),
                cwd=tmp_path)  # fmt: skip
    assert "dry run" in proc.stdout, proc.stdout + proc.stderr
    for path in (store, other):
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        assert con.execute("PRAGMA journal_mode").fetchone()[0] == "delete"  # before: wal
        con.close()
        assert not Path(f"{path}-wal").exists()
    assert store.read_bytes() == before


def test_a_read_only_store_refuses_writes(tmp_path: Path) -> None:
    store = tmp_path / "s.sqlite"
    ResultsStore(store).close()
    with ResultsStore(store, readonly=True) as s, pytest.raises(StoreError, match="read-only"):
        s.delete_failed()


def test_a_schema_version_that_is_not_a_number_is_one_line(tmp_path: Path) -> None:
    store = tmp_path / "s.sqlite"
    ResultsStore(store).close()
    with sqlite3.connect(store) as con:
        con.execute("UPDATE meta SET value = 'abc' WHERE key = 'schema_version'")
    con.close()
    with pytest.raises(StoreError, match=r"field 'meta.schema_version' = 'abc' is not an integer"):
        ResultsStore(store)
    proc = _cli("leaderboard", "--store", str(store), cwd=tmp_path)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "'abc' is not an integer" in proc.stderr


# -- a full disk -----------------------------------------------------------------------------
@pytest.fixture
def full_disk(tmp_path: Path):
    """A 64 KiB tmpfs filled up (needs root and mount; skipped elsewhere)."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)],
                          capture_output=True, check=False)  # fmt: skip
    if proc.returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        (mnt / "filler").write_bytes(b"\0" * 60_000)
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_a_full_disk_is_a_one_line_error(full_disk: Path, tmp_path: Path) -> None:
    suite = _suite(tmp_path, "q", 'envs = ["FO-v0"]\nalgorithms = ["ddpg"]\nseeds = 1\n'
                   "episodes = 2\neval_every = 1\n")  # fmt: skip
    store = full_disk / "s.sqlite"
    bench = _cli("bench", "--suite", str(suite), "--store", str(store), "--no-plots",
                 "--no-progress", cwd=tmp_path)  # fmt: skip
    train = _cli("train", "--env", "FO-v0", "--algo", "ddpg", "--episodes", "2", "--out",
                 str(full_disk / "run"), "--no-progress", cwd=tmp_path)  # fmt: skip
    for proc in (bench, train):  # before: a traceback (train: OSError in write_curve)
        assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
        (line,) = proc.stderr.strip().splitlines()
        assert "full" in line or "No space left" in line, line


def test_an_os_error_while_training_is_one_line(monkeypatch, capsys) -> None:
    """Where no small disk can be mounted: the train command's handler of the same error."""
    import switched_marl.training.api as api
    from switched_marl.algorithms.cli import main

    def full(*args: object, **kwargs: object) -> None:
        raise OSError(28, "No space left on device", "runs/x/curve.csv")

    monkeypatch.setattr(api, "train", full)
    assert main(["train", "--env", "FO-v0", "--algo", "ddpg", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err == "error: runs/x/curve.csv: No space left on device\n"


def test_a_store_refuses_and_names_a_run_env_id_holding_a_path(tmp_path: Path) -> None:
    """Env ids enter stores too: a run is not written under one, and a store made
    elsewhere holding one gets a one-line error from the leaderboard (not a traceback)."""
    from test_store_identity import PROV

    from switched_marl.bench.spec import RunOutcome

    spec = RunSpec("x", "../envs/FO-v0", "ddpg", 0, 10, 5, config_hash="h")
    outcome = RunOutcome(status="ok", final_J=1.0, curve=[(0, 1.0)])
    store = tmp_path / "s.sqlite"
    with ResultsStore(store) as s, pytest.raises(StoreError, match="'env_id'.*not an environment"):
        s.record(spec, outcome, PROV, env_card_hash="c", env_version=0)
    with sqlite3.connect(store) as con:  # as another tool would write it
        con.execute(
            "INSERT INTO runs (suite, env_id, algo, seed, config_hash, config_json, status, "
            "final_J, wall_time_s, episodes, package_version, env_card_hash, finished_at) "
            "VALUES ('x', '../envs/FO-v0', 'ddpg', 0, 'h', '{}', 'ok', 1.0, 1.0, 10, '0', 'c', 0)"
        )
    con.close()
    proc = _cli("leaderboard", "--store", str(store), cwd=tmp_path)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "is not an environment id" in proc.stderr
