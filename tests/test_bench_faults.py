"""Faults fed to the benchmark runner, store and leaderboard (issue 22): hung runs, corrupt
stores, two benches on one store, typos in suites, suites given as paths. Each test
checks the message and that no stored or trained run is lost.

The runs are made by test executors (:func:`test_bench.fixture_execute`, open-loop
rollouts in milliseconds) unless a test needs the real trainer.
"""

from __future__ import annotations

import os
import re
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_bench import FAKE_ALGOS, REPO, fixture_execute, write_suite

from switched_marl.bench.runner import run_specs
from switched_marl.bench.spec import RunOutcome, RunSpec
from switched_marl.bench.store import ResultsStore, StoreError
from switched_marl.bench.suite import SuiteError, load_suite

ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "tests"), str(REPO)])}


def hang_or_run(spec: RunSpec) -> RunOutcome:
    """``overrides.hang`` (true, or the env id to hang on): write this worker's pid to
    ``overrides.pidfile`` and hang."""
    if spec.overrides.get("hang") in (True, spec.env_id):
        Path(spec.overrides["pidfile"]).write_text(str(os.getpid()))
        time.sleep(3600)
    return fixture_execute(spec)


def must_not_run(spec: RunSpec) -> RunOutcome:
    """An executor that leaves a mark: a test asserts it was never called."""
    Path(spec.overrides["mark"]).write_text("trained")
    return fixture_execute(spec)


def _bench(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "switched_marl.bench.cli", *args]
    return subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=timeout)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


# -- timeouts -------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_hung_run_times_out_its_worker_is_ended_and_the_suite_goes_on(tmp_path: Path) -> None:
    pidfile = tmp_path / "hung.pid"
    body = (
        'envs = ["FO-v0", "MR-v0"]\nalgorithms = ["alpha", "ddpg"]\nseeds = 1\nepisodes = 10\n'
        "eval_every = 5\n[algorithm.alpha]\n"
        f'overrides = {{ hang = "FO-v0", pidfile = "{pidfile}" }}\n'
    )
    suite = load_suite(write_suite(tmp_path, "hang", body), algorithms=FAKE_ALGOS)
    start = time.monotonic()
    with ResultsStore(tmp_path / "s.sqlite") as store:
        report = run_specs(
            suite.runs(),
            store,
            executor=hang_or_run,
            workers=1,  # before: the one worker hung for ever, nothing else ran
            progress=False,
            fresh_process_per_run=False,
            timeout_s=8,  # the runs after the hung one start a fresh worker (imports) in it
        )
        rows = {(r.env_id, r.algo): r for r in store.runs()}
    assert time.monotonic() - start < 90
    assert (report.ok, report.failed) == (3, 1), report.failures
    assert {k: (r.status, r.reason) for k, r in rows.items()} == {
        ("FO-v0", "alpha"): ("failed", "timeout"),
        ("FO-v0", "ddpg"): ("ok", ""),
        ("MR-v0", "alpha"): ("ok", ""),
        ("MR-v0", "ddpg"): ("ok", ""),
    }
    hung = rows["FO-v0", "alpha"]
    assert "timeout of 8 s" in hung.message and "--timeout" in hung.message
    assert hung.final_J is None
    assert not _alive(int(pidfile.read_text()))  # its worker was ended


def test_a_lockstep_group_that_times_out_records_each_seed(tmp_path: Path) -> None:
    """The real trainer: two seeds of FO-v0 SMADDPG in one lockstep task, 0.5 s to train
    200 episodes (the import of torch alone takes longer)."""
    from switched_marl.bench.execute import lockstep_group_key

    specs = [
        RunSpec("t", "FO-v0", "smaddpg", seed, episodes=200, eval_every=0, config_hash="h")
        for seed in (0, 1)
    ]
    assert lockstep_group_key(specs[0]) is not None  # they form one group
    with ResultsStore(tmp_path / "s.sqlite") as store:
        report = run_specs(specs, store, workers=1, progress=False, timeout_s=0.5)
        rows = store.runs()
    assert report.failed == 2 and len(rows) == 2
    assert [(r.seed, r.reason) for r in rows] == [(0, "timeout"), (1, "timeout")]
    assert all("timeout of 1 s" in r.message for r in rows)  # the group's: 2 x 0.5 s


@pytest.mark.slow
def test_the_suite_timeout_field_and_the_cli_flag(tmp_path: Path) -> None:
    pidfile = tmp_path / "hung.pid"
    body = (
        'envs = ["FO-v0"]\nalgorithms = ["alpha", "ddpg"]\nseeds = 1\nepisodes = 10\n'
        "eval_every = 5\ntimeout = 1\n"
        f'[algorithm.alpha]\noverrides = {{ hang = true, pidfile = "{pidfile}" }}\n'
    )
    suite_file = write_suite(tmp_path, "to", body)
    assert load_suite(suite_file, algorithms=FAKE_ALGOS).timeout_s == 1.0
    store = tmp_path / "s.sqlite"
    args = ["bench", "--suite", str(suite_file), "--store", str(store), "--no-plots"]
    args += ["--no-progress", "--executor", "test_bench_faults:hang_or_run", "--reuse-workers"]
    done = _bench(*args)
    assert done.returncode == 0, done.stderr
    assert (
        "failed: FO-v0/alpha/s0: timeout: no result within the run's timeout of 1 s" in done.stderr
    )
    bad = write_suite(tmp_path, "bad", body.replace("timeout = 1", 'timeout = "1h"'))
    with pytest.raises(SuiteError, match="field 'timeout' = '1h': must be a number of seconds"):
        load_suite(bad, algorithms=FAKE_ALGOS)
    assert _bench("bench", "--suite", str(suite_file), "--timeout", "-3").returncode == 2


def record_pid(spec: RunSpec) -> RunOutcome:
    """The test executor's outcome with this worker's pid in ``extra``."""
    outcome = fixture_execute(spec)
    outcome.extra["pid"] = os.getpid()
    return outcome


@pytest.mark.slow
def test_bench_keeps_its_worker_processes_across_runs_unless_told(tmp_path: Path) -> None:
    """By default one worker process serves every run in turn (its imports paid once);
    ``--fresh-workers`` starts one per run."""
    body = 'envs = ["FO-v0"]\nalgorithms = ["alpha", "ddpg"]\nseeds = 2\nepisodes = 4\n'
    suite_file = write_suite(tmp_path, "pids", body + "eval_every = 2\n")
    pids = {}
    for mode, flags in (("kept", []), ("fresh", ["--fresh-workers"])):
        store = tmp_path / f"{mode}.sqlite"
        args = ["bench", "--suite", str(suite_file), "--store", str(store), "--workers", "1"]
        args += ["--no-plots", "--no-progress", "--executor", "test_bench_faults:record_pid"]
        done = _bench(*args, *flags)
        assert done.returncode == 0, done.stderr
        with ResultsStore(store) as s:
            runs = s.runs()
        assert len(runs) == 4
        pids[mode] = {r.extra["pid"] for r in runs}
    assert len(pids["kept"]) == 1 and len(pids["fresh"]) == 4


# -- the store ------------------------------------------------------------------------------
def _filled(tmp: Path) -> tuple[Path, Path]:
    body = 'envs = ["FO-v0", "MR-v0"]\nalgorithms = ["alpha", "ddpg"]\nseeds = 3\nepisodes = 20\n'
    body += "eval_every = 1\n"
    suite_file = write_suite(tmp, "st", body)
    store = tmp / "st.sqlite"
    with ResultsStore(store) as s:
        kw = {"executor": fixture_execute, "workers": 1, "progress": False}
        run_specs(
            load_suite(suite_file, algorithms=FAKE_ALGOS).runs(),
            s,
            fresh_process_per_run=False,
            **kw,
        )
    return suite_file, store


@pytest.mark.slow
def test_a_corrupt_store_is_refused_before_anything_trains(tmp_path: Path) -> None:
    suite_file, store = _filled(tmp_path)
    with sqlite3.connect(store) as con:
        con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        (curves_root,) = con.execute(
            "SELECT rootpage FROM sqlite_master WHERE name = 'curves'"
        ).fetchone()
        page = con.execute("PRAGMA page_size").fetchone()[0]
    con.close()
    data = bytearray(store.read_bytes())
    data[(curves_root - 1) * page + 100 : curves_root * page] = b"\xa5" * (page - 100)
    store.write_bytes(bytes(data))
    mark = tmp_path / "trained"
    text = suite_file.read_text() + f'[algorithm.alpha]\noverrides = {{ mark = "{mark}" }}\n'
    suite_file.write_text(text)  # new run keys for alpha: there is work to do
    done = _bench(
        "bench", "--suite", str(suite_file), "--store", str(store), "--no-plots",
        "--no-progress", "--executor", "test_bench_faults:must_not_run",
    )  # fmt: skip
    assert done.returncode == 1, done.stdout + done.stderr
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr
    assert str(store) in done.stderr and "damaged" in done.stderr
    assert not mark.exists()  # before: trained, then died writing the result
    assert store.read_bytes() == bytes(data)  # the store is left as it was


def test_store_errors_are_one_line_with_the_path(tmp_path: Path) -> None:
    (tmp_path / "a-file").write_text("x")
    (tmp_path / "text.sqlite").write_text("not a database\n" * 500)
    (tmp_path / "folder.sqlite").mkdir()
    cases = [
        (tmp_path / "a-file" / "s.sqlite", "cannot create its folder"),
        (tmp_path / "text.sqlite", "not a usable SQLite results store"),
        (tmp_path / "folder.sqlite", "is a folder"),
    ]
    for path, fragment in cases:
        with pytest.raises(StoreError, match=re.escape(str(path)) + ".*" + fragment):
            ResultsStore(path)
        done = _bench("leaderboard", "--store", str(path))
        assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr
        assert done.stderr.startswith("error: ") and str(path) in done.stderr
        assert done.stderr.count("\n") == 1
    debug = _bench("--debug", "leaderboard", "--store", str(tmp_path / "text.sqlite"))
    assert "Traceback" in debug.stderr  # --debug shows it


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes read-only files")
def test_a_read_only_store_says_so(tmp_path: Path) -> None:
    _, store = _filled(tmp_path)
    store.chmod(0o444)
    tmp_path.chmod(0o555)
    try:
        with pytest.raises(StoreError, match="read-only"), ResultsStore(store) as s:
            s.delete_failed()
    finally:
        tmp_path.chmod(0o755)


@pytest.mark.slow
def test_a_store_replaced_while_open_says_so(tmp_path: Path) -> None:
    """A git checkout or stash of a tracked store swaps the file under a running bench:
    the next write names that, not a read-only file."""
    _, store = _filled(tmp_path)
    with ResultsStore(store) as s:
        copy = tmp_path / "checkout.tmp"
        copy.write_bytes(store.read_bytes())
        os.replace(copy, store)
        with pytest.raises(StoreError, match="replaced or removed while it was open") as info:
            s.delete_failed()
    assert str(store) in str(info.value) and "read-only" not in str(info.value)
    with ResultsStore(store) as s:  # the file now at the path is a usable store
        assert s.count() > 0


@pytest.mark.slow
def test_two_benches_on_one_store_split_the_work(tmp_path: Path) -> None:
    body = 'envs = ["FO-v0", "MR-v0"]\nalgorithms = ["alpha", "ddpg"]\nseeds = 3\nepisodes = 20\n'
    body += "eval_every = 5\n[algorithm.alpha]\noverrides = { sleep = 0.4 }\n"
    body += "[algorithm.ddpg]\noverrides = { sleep = 0.4 }\n"
    suite_file = write_suite(tmp_path, "two", body)
    store = tmp_path / "two.sqlite"
    ResultsStore(store).close()
    args = [
        sys.executable, "-m", "switched_marl.bench.cli", "bench", "--suite", str(suite_file),
        "--store", str(store), "--executor", "test_bench:fixture_execute", "--workers", "1",
        "--reuse-workers", "--no-plots", "--no-progress",
    ]  # fmt: skip
    procs = [
        subprocess.Popen(args, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=180) for p in procs]
    for p, (out, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0 and "Traceback" not in err, out + err  # before: DuplicateRunError
    trained = [int(re.search(r"done: (\d+) ok", out).group(1)) for out, _ in outs]
    assert sum(trained) == 12 and min(trained) >= 1, outs  # each run trained once, both worked
    with sqlite3.connect(store) as con:
        n, distinct = con.execute(
            "SELECT COUNT(*), COUNT(DISTINCT env_id || algo || seed) FROM runs WHERE status='ok'"
        ).fetchone()
    con.close()
    assert n == distinct == 12


# -- suites ---------------------------------------------------------------------------------
def test_a_huge_seed_count_fails_at_once_even_in_a_dry_run(tmp_path: Path) -> None:
    body = (
        'envs = ["FO-v0"]\nalgorithms = ["ddpg"]\nseeds = 100000000\nepisodes = 2\neval_every = 1\n'
    )
    suite_file = write_suite(tmp_path, "typo", body)
    start = time.monotonic()
    done = _bench("bench", "--suite", str(suite_file), "--store", str(tmp_path / "s"), "--dry-run")
    assert time.monotonic() - start < 60  # before: hung
    assert done.returncode == 2 and "field 'seeds' = 100000000" in done.stderr
    assert "MAX_SEEDS" in done.stderr and "SWITCHED_MARL_MAX_SEEDS" in done.stderr
    many = body.replace("seeds = 100000000", "seeds = 600").replace('["ddpg"]', FAKES)
    with pytest.raises(SuiteError, match="3 algorithms x 600 seeds = .* SWITCHED_MARL_MAX_RUNS"):
        os.environ["SWITCHED_MARL_MAX_RUNS"] = "1000"
        try:
            load_suite(write_suite(tmp_path, "many", many), algorithms=FAKE_ALGOS)
        finally:
            del os.environ["SWITCHED_MARL_MAX_RUNS"]


FAKES = '["alpha", "beta", "ddpg"]'


def test_algorithm_names_are_canonical_and_duplicates_an_error(tmp_path: Path) -> None:
    body = (
        'envs = ["FO-v0"]\nalgorithms = ["ddpg", "DDPG"]\nseeds = 1\nepisodes = 2\neval_every = 1\n'
    )
    with pytest.raises(SuiteError, match=r"algorithms\[1\]' = 'DDPG': listed twice \(as 'ddpg'"):
        load_suite(write_suite(tmp_path, "dup", body))
    one = load_suite(write_suite(tmp_path, "one", body.replace('"ddpg", "DDPG"', '"DDPG"')))
    assert one.algorithms == ("ddpg",) and {s.algo for s in one.runs()} == {"ddpg"}
    (tmp_path / "lower").mkdir()
    lower = load_suite(write_suite(tmp_path / "lower", "one", body.replace(', "DDPG"', "")))
    assert [s.key for s in one.runs()] == [s.key for s in lower.runs()]  # the same run keys


def test_a_subset_of_a_suite_has_the_full_suites_run_keys() -> None:
    suite = load_suite("quick")
    full = {s.key for s in suite.runs()}
    part = suite.select(envs=["FO-v0"], algorithms=["SMADDPG"], seeds=[1])
    assert [s.label for s in part] == ["FO-v0/smaddpg/s1"] and {s.key for s in part} <= full
    with pytest.raises(SuiteError, match=r"seeds \[7\] not in the suite"):
        suite.select(seeds=[7])


@pytest.mark.slow
def test_bench_cli_runs_a_subset(tmp_path: Path) -> None:
    suite_file, store = _filled(tmp_path)
    args = ["bench", "--suite", str(suite_file), "--store", str(tmp_path / "sub.sqlite")]
    args += ["--envs", "MR-v0", "--algos", "ALPHA", "--seeds", "0", "2", "--dry-run"]
    args += ["--executor", "test_bench:fixture_execute"]
    done = _bench(*args)
    assert done.returncode == 0, done.stderr
    assert "2 runs, 0 already in" in done.stdout
    assert "MR-v0/alpha/s0" in done.stdout and "MR-v0/alpha/s2" in done.stdout


# -- leaderboards ---------------------------------------------------------------------------
@pytest.mark.slow
def test_a_leaderboard_of_a_suite_path_counts_only_its_current_runs(tmp_path: Path) -> None:
    body = 'envs = ["FO-v0"]\nalgorithms = ["alpha", "ddpg"]\nseeds = 6\nepisodes = 20\n'
    body += "eval_every = 5\n[algorithm.alpha]\noverrides = { gain = 0.3 }\n"
    suite_file = write_suite(tmp_path, "lbp", body)
    store = tmp_path / "lbp.sqlite"
    with ResultsStore(store) as s:  # an older configuration with 6 seeds
        kw = {"executor": fixture_execute, "workers": 1, "progress": False}
        kw["fresh_process_per_run"] = False
        run_specs(load_suite(suite_file, algorithms=FAKE_ALGOS).runs(), s, **kw)
        suite_file.write_text(suite_file.read_text().replace("seeds = 6", "seeds = 2"))
        suite_file.write_text(suite_file.read_text().replace("gain = 0.3", "gain = 0.9"))
        run_specs(load_suite(suite_file, algorithms=FAKE_ALGOS).runs(), s, **kw)
    done = _bench(
        "leaderboard", "--suite", str(suite_file), "--store", str(store), "--format", "md"
    )
    assert done.returncode == 0, done.stderr
    assert "| alpha | 2 | 0 |" in done.stdout and "| ddpg | 2 | 0 |" in done.stdout  # before: 6
    assert "8 stored runs of suite 'lbp' left out" in done.stdout
    for suite in ("nosuch", str(tmp_path / "missing.toml")):
        bad = _bench("leaderboard", "--suite", suite, "--store", str(store))
        assert bad.returncode == 1 and "error:" in bad.stderr and not bad.stdout  # before: 0
    other = write_suite(tmp_path, "empty", body)  # a valid suite without runs in the store
    bad = _bench("leaderboard", "--suite", str(other), "--store", str(store))
    assert bad.returncode == 1 and "no runs of suite 'empty'" in bad.stderr


# -- failure reasons ------------------------------------------------------------------------
def test_a_failed_training_keeps_no_final_J() -> None:
    from types import SimpleNamespace

    from switched_marl.bench.execute import _outcome

    spec = RunSpec("t", "FO-v0", "ddpg", 0, episodes=2, eval_every=1)
    result = SimpleNamespace(
        summary={"status": "env_error", "message": "boom", "final": {"J": 7.5}},
        curve=[{"episode": 0, "J": 9.0}],
        algorithm=None,
    )
    outcome = _outcome(spec, result, 1.0)
    assert (outcome.status, outcome.reason, outcome.final_J) == ("failed", "env_error", None)
    assert outcome.extra["J_at_failure"] == 7.5 and outcome.message == "boom"


@pytest.mark.slow
def test_a_leaderboard_without_a_suite_never_mixes_suites_or_configs_silently(
    tmp_path: Path,
) -> None:
    from dataclasses import replace

    from switched_marl.bench.leaderboard import LeaderboardError, build_leaderboard

    spec = RunSpec("one", "FO-v0", "ddpg", 0, episodes=20, eval_every=5, config_hash="a" * 64)
    older = replace(spec, seed=1, config_hash="b" * 64, overrides={"gain": 0.3})
    path = tmp_path / "s.sqlite"
    kw = {"executor": fixture_execute, "workers": 1, "progress": False}
    with ResultsStore(path) as store:
        run_specs([spec, older], store, fresh_process_per_run=False, **kw)
        board = build_leaderboard(store, reps=50)
        assert any("FO-v0/ddpg: the seeds' runs come from more than one" in n for n in board.notes)
        run_specs([replace(spec, suite="two")], store, fresh_process_per_run=False, **kw)
        with pytest.raises(LeaderboardError, match="2 suites \\(one, two\\).*pass --suite"):
            build_leaderboard(store, reps=50)
    done = _bench("leaderboard", "--store", str(path))
    assert done.returncode == 1 and "pass --suite" in done.stderr  # before: one mixed row
