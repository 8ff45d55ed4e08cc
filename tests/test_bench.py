"""Benchmarks: suite validation, the results store, the runner (resume, failures, a real
SIGKILL mid-suite), the leaderboard, export and plots.

The runs here are made by :func:`fixture_execute`, a test executor that does real work on
the catalogue systems (open-loop rollouts with ``system.rollout``) instead of training, so
the infrastructure is tested in seconds; ``execute_run`` itself is covered by one tiny run.
"""

from __future__ import annotations

import argparse
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from switched_marl.bench.runner import run_specs
from switched_marl.bench.spec import RunOutcome, RunSpec
from switched_marl.bench.store import SCHEMA_VERSION, DuplicateRunError, ResultsStore, StoreError
from switched_marl.bench.suite import SuiteError, load_suite
from switched_marl.catalogue import load_system

REPO = Path(__file__).resolve().parents[1]
FAKE_ALGOS = ("alpha", "beta", "ddpg")


def fixture_execute(spec: RunSpec) -> RunOutcome:
    """A test executor: the 'policy' after e episodes is the constant control that pulls
    x0 toward 0 with a gain growing with e; J by ``system.rollout``. ``overrides``:
    ``sleep`` (s), ``fail`` = ``raise`` | ``crash`` | ``diverge``, ``gain``."""
    start = time.perf_counter()
    fail = spec.overrides.get("fail")
    if fail == "raise":
        raise RuntimeError(f"fixture failure in {spec.label}")
    if fail == "crash":
        os._exit(3)
    system = load_system(spec.env_id)
    rng = np.random.default_rng(spec.seed)
    gain = float(spec.overrides.get("gain", 1.0)) * (1 + 0.1 * rng.standard_normal())
    curve = []
    step = spec.eval_every or spec.episodes
    for episode in [*range(0, spec.episodes, step), spec.episodes]:
        u = -gain * (episode / spec.episodes) * system.x0[: system.control_dim]
        controls = np.tile(u, (system.horizon, 1))
        curve.append((episode, float(system.rollout(controls)["J"])))
    time.sleep(float(spec.overrides.get("sleep", 0.0)))
    final_J = float("inf") if fail == "diverge" else curve[-1][1]
    return RunOutcome(
        status="ok",
        final_J=final_J,
        curve=curve,
        wall_time_s=time.perf_counter() - start,
        agent_stats={"all": {"updates": spec.episodes}},
        extra={"controls": controls.tolist()},
    )


def write_suite(tmp: Path, name: str, body: str) -> Path:
    path = tmp / f"{name}.toml"
    path.write_text(f'name = "{name}"\ndescription = "test suite"\n' + body)
    return path


BASE = 'envs = ["FO-v0", "MR-v0"]\nalgorithms = ["alpha", "ddpg"]\nseeds = 2\nepisodes = 20\neval_every = 5\n'


# -- suites -------------------------------------------------------------------------------
def test_builtin_suites_are_valid() -> None:
    for name in ("quick", "paper", "standard"):
        suite = load_suite(name)
        runs = suite.runs()
        assert len(runs) == len(suite.envs) * len(suite.algorithms) * len(suite.seeds)
        assert len({r.key for r in runs}) == len(runs)
    quick = load_suite("quick")
    assert quick.envs == ("FO-v0", "MR-v0") and len(quick.seeds) == 2


@pytest.mark.parametrize(
    ("body", "words"),
    [
        (BASE + "episods = 3\n", ["'episods'", "unknown key"]),
        (BASE.replace('"MR-v0"', '"MR-v9"'), ["envs[1]", "'MR-v9'", "MR-v0"]),
        (BASE.replace('"ddpg"', '"dqn"'), ["algorithms[1]", "'dqn'"]),
        (BASE.replace("seeds = 2", "seeds = 0"), ["'seeds'", ">= 1"]),
        (BASE.replace("episodes = 20", "episodes = -1"), ["'episodes'", "-1"]),
        (BASE.replace("eval_every = 5\n", ""), ["missing", "'eval_every'"]),
        (BASE + '[algorithm.gamma]\npreset = "x"\n', ["algorithm.gamma", "not in 'algorithms'"]),
        (BASE + "[algorithm.alpha]\nlr = 1\n", ["algorithm.alpha.lr", "unknown key"]),
        (BASE + '[algorithm.alpha]\npreset = "nope"\n', ["'preset'", "'nope'", "no such preset"]),
        (BASE + "[algorithm.alpha]\ntrain = 3\n", ["algorithm.alpha.train", "must be a table"]),
        (
            BASE + "[algorithm.alpha]\ntrain = { episodes = 3 }\n",
            ["algorithm.alpha.train.episodes", "not in 'train'"],
        ),
        ("envs = [", ["not valid TOML"]),
        (BASE + '[env."EX1-v0"]\nepisodes = 3\n', ['env."EX1-v0"', "not in 'envs'"]),
        (BASE + '[env."FO-v0"]\npreset = "x"\n', ['env."FO-v0".preset', "unknown key"]),
        (BASE + '[env."FO-v0"]\nepisodes = 0\n', ['env."FO-v0".episodes', ">= 1"]),
        (BASE + '[env."FO-v0"]\noverrides = 2\n', ['env."FO-v0".overrides', "a table"]),
    ],
)
def test_suite_errors_name_file_field_value(tmp_path: Path, body: str, words: list[str]) -> None:
    path = write_suite(tmp_path, "bad", body)
    with pytest.raises(SuiteError) as info:
        load_suite(path, algorithms=FAKE_ALGOS)
    message = str(info.value)
    assert str(path) in message
    for word in words:
        assert word in message


def test_suite_registry_validation(tmp_path: Path) -> None:
    path = write_suite(tmp_path, "reg", BASE.replace('"alpha"', '"smadpg"'))
    with pytest.raises(SuiteError, match=r"algorithms\[0\].*smadpg.*smaddpg"):
        load_suite(path)
    bad = BASE.replace('"alpha"', '"smaddpg"') + "[algorithm.smaddpg]\noverrides = { bogus = 1 }\n"
    with pytest.raises(SuiteError, match=r"algorithm\.smaddpg.*bogus"):
        load_suite(write_suite(tmp_path, "reg2", bad))
    bad_train = (
        BASE.replace('"alpha"', '"smaddpg"') + "[algorithm.smaddpg]\ntrain = { num_envs = 0 }\n"
    )
    with pytest.raises(SuiteError, match=r"algorithm\.smaddpg.*num_envs"):
        load_suite(write_suite(tmp_path, "reg3", bad_train))
    good = BASE.replace('"alpha"', '"smaddpg"') + "[algorithm.smaddpg]\ntrain = { num_envs = 4 }\n"
    runs = load_suite(write_suite(tmp_path, "reg4", good)).runs()
    assert {r.algo: r.train for r in runs}["smaddpg"] == {"num_envs": 4}
    assert {r.algo: r.train for r in runs}["ddpg"] == {}
    name_mismatch = tmp_path / "other.toml"
    name_mismatch.write_text('name = "nope"\ndescription = "d"\n' + BASE)
    with pytest.raises(SuiteError, match="stem"):
        load_suite(name_mismatch, algorithms=FAKE_ALGOS)


def test_config_hash_tracks_config_not_seed(tmp_path: Path) -> None:
    a = load_suite(write_suite(tmp_path, "h", BASE), algorithms=FAKE_ALGOS).runs()
    b = load_suite(
        write_suite(tmp_path, "h", BASE.replace("episodes = 20", "episodes = 21")),
        algorithms=FAKE_ALGOS,
    ).runs()
    assert a[0].config_hash == a[1].config_hash  # seeds 0 and 1
    assert a[0].config_hash != b[0].config_hash


def test_config_hash_tracks_preset_values_not_comments(tmp_path: Path) -> None:
    preset = tmp_path / "p.toml"
    suite = write_suite(tmp_path, "hp", BASE + '[algorithm.alpha]\npreset = "p.toml"\n')

    def alpha_hash(text: str) -> str:
        preset.write_text(text)
        runs = load_suite(suite, algorithms=FAKE_ALGOS).runs()
        return next(r.config_hash for r in runs if r.algo == "alpha")

    base = alpha_hash("[defaults]\nbatch_size = 16\n")
    assert alpha_hash("# a note\n[defaults]\nbatch_size   = 16  # why\n\n") == base
    assert alpha_hash("[defaults]\nbatch_size = 32\n") != base
    preset.write_text("[defaults\n")
    with pytest.raises(SuiteError, match="p.toml"):
        load_suite(suite, algorithms=FAKE_ALGOS).runs()


def test_config_hash_tracks_only_the_preset_tables_of_its_env(tmp_path: Path) -> None:
    preset = tmp_path / "p.toml"
    suite = write_suite(tmp_path, "he", BASE + '[algorithm.alpha]\npreset = "p.toml"\n')

    def alpha_hashes(text: str) -> dict[str, str]:
        preset.write_text(text)
        runs = load_suite(suite, algorithms=FAKE_ALGOS).runs()
        return {r.env_id: r.config_hash for r in runs if r.algo == "alpha" and r.seed == 0}

    base = alpha_hashes('[defaults]\nbatch_size = 16\n[envs."FO-v0"]\nnoise = 0.1\n')
    fo_edit = alpha_hashes('[defaults]\nbatch_size = 16\n[envs."FO-v0"]\nnoise = 0.2\n')
    assert fo_edit["FO-v0"] != base["FO-v0"] and fo_edit["MR-v0"] == base["MR-v0"]
    mr_added = alpha_hashes(
        '[defaults]\nbatch_size = 16\n[envs."FO-v0"]\nnoise = 0.1\n[envs."MR-v0".train]\nrandom_x0 = true\n'
    )
    assert mr_added["FO-v0"] == base["FO-v0"] and mr_added["MR-v0"] != base["MR-v0"]
    shared = alpha_hashes('[defaults]\nbatch_size = 32\n[envs."FO-v0"]\nnoise = 0.1\n')
    assert shared["FO-v0"] != base["FO-v0"] and shared["MR-v0"] != base["MR-v0"]


# -- store --------------------------------------------------------------------------------
def test_store_schema_transactions_uniqueness(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    spec = RunSpec("t", "FO-v0", "alpha", 0, 10, 5, config_hash="h")
    with ResultsStore(path) as store:
        assert store.schema_version == SCHEMA_VERSION
        from switched_marl.bench.runner import provenance

        prov = provenance()
        failed = RunOutcome.failed("exception", "boom")
        store.record(spec, failed, prov, env_card_hash="c", env_version=0)
        ok = fixture_execute(spec)
        run_id = store.record(spec, ok, prov, env_card_hash="c", env_version=0)  # replaces
        with pytest.raises(DuplicateRunError):
            store.record(spec, ok, prov, env_card_hash="c", env_version=0)
        # a failing write (bad curve point) leaves neither run nor curve behind
        bad = RunOutcome(status="ok", final_J=1.0, curve=[(0, 1.0), (0, 2.0)])
        other = RunSpec("t", "FO-v0", "alpha", 1, 10, 5, config_hash="h")
        # (an SQLite error is a StoreError naming the file since issue 22)
        with pytest.raises(StoreError, match="s.sqlite: cannot write.*UNIQUE constraint"):
            store.record(other, bad, prov, env_card_hash="c", env_version=0)
        (rec,) = store.runs()
        assert rec.id == run_id and rec.status == "ok" and rec.curve == ok.curve
        assert rec.package_version and rec.machine["cores"] and rec.env_card_hash == "c"
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert conn.execute("SELECT COUNT(*) FROM curves").fetchone()[0] == len(ok.curve)
    conn.execute("UPDATE meta SET value='99' WHERE key='schema_version'")
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match="newer"):
        ResultsStore(path)


def test_git_commit_is_dirty_for_changed_code_not_for_a_store_being_filled(
    tmp_path: Path,
) -> None:
    from switched_marl.bench.runner import _git_commit

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(tmp_path), *args], capture_output=True, text=True, check=True
        ).stdout.strip()

    git("init", "-q")
    (tmp_path / "code.py").write_text("x = 1\n")
    results = tmp_path / "benchmarks" / "results" / "tuned"
    results.mkdir(parents=True)
    (results / "bench.sqlite").write_bytes(b"v1")
    (tmp_path / "tuning.sqlite").write_bytes(b"v1")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "c")
    head = git("rev-parse", "HEAD")
    assert _git_commit(tmp_path) == head
    (results / "bench.sqlite").write_bytes(b"v2")  # runs being stored
    (tmp_path / "tuning.sqlite").write_bytes(b"v2")
    (tmp_path / "new.py").write_text("untracked\n")
    assert _git_commit(tmp_path) == head
    (tmp_path / "code.py").write_text("x = 2\n")
    assert _git_commit(tmp_path) == f"{head}-dirty"


# -- runner -------------------------------------------------------------------------------
@pytest.mark.slow
def test_runner_records_failures_and_resumes(tmp_path: Path) -> None:
    body = (
        'envs = ["FO-v0"]\nalgorithms = ["alpha", "beta", "ddpg"]\nseeds = 2\n'
        "episodes = 10\neval_every = 5\n"
        '[algorithm.alpha]\noverrides = { fail = "raise" }\n'
        '[algorithm.beta]\noverrides = { fail = "diverge" }\n'
    )
    suite = load_suite(write_suite(tmp_path, "f", body), algorithms=FAKE_ALGOS)
    with ResultsStore(tmp_path / "s.sqlite") as store:
        kw = dict(executor=fixture_execute, workers=2, progress=False, fresh_process_per_run=False)
        report = run_specs(suite.runs(), store, **kw)
        assert (report.ok, report.failed, report.skipped) == (2, 4, 0)
        reasons = {(r.algo, r.reason) for r in store.runs() if r.status == "failed"}
        assert reasons == {("alpha", "exception"), ("beta", "diverged")}
        assert "fixture failure" in next(r.message for r in store.runs() if r.algo == "alpha")
        again = run_specs(suite.runs(), store, **kw)
        assert (again.ok, again.failed, again.skipped) == (0, 0, 6)
        retry = run_specs(suite.runs(), store, retry_failed=True, **kw)
        assert retry.skipped == 2 and retry.failed == 4 and store.count() == 6


@pytest.mark.slow
def test_worker_death_is_recorded_and_suite_goes_on(tmp_path: Path) -> None:
    body = (
        'envs = ["FO-v0"]\nalgorithms = ["alpha", "ddpg"]\nseeds = 1\nepisodes = 10\n'
        'eval_every = 5\n[algorithm.alpha]\noverrides = { fail = "crash" }\n'
    )
    suite = load_suite(write_suite(tmp_path, "c", body), algorithms=FAKE_ALGOS)
    with ResultsStore(tmp_path / "s.sqlite") as store:
        report = run_specs(suite.runs(), store, executor=fixture_execute, workers=2, progress=False)
        status = {r.algo: (r.status, r.reason) for r in store.runs()}
    assert status == {"alpha": ("failed", "worker_died"), "ddpg": ("ok", "")}
    assert report.ok == 1 and report.failed == 1


def _bench_cmd(suite: Path, store: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "switched_marl.bench.cli",
        "bench",
        "--suite",
        str(suite),
        "--store",
        str(store),
        "--executor",
        "test_bench:fixture_execute",
        "--workers",
        "2",
        "--no-plots",
        "--no-progress",
    ]


@pytest.mark.slow
def test_sigkill_mid_suite_then_resume(tmp_path: Path) -> None:
    body = (
        BASE
        + "[algorithm.alpha]\noverrides = { sleep = 0.3 }\n[algorithm.ddpg]\noverrides = { sleep = 0.3 }\n"
    )
    suite_file = write_suite(tmp_path, "kill", body)
    store_path = tmp_path / "kill.sqlite"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "tests"), str(REPO)])}
    proc = subprocess.Popen(
        _bench_cmd(suite_file, store_path),
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    deadline = time.monotonic() + 60
    stored = 0
    while time.monotonic() < deadline and proc.poll() is None:
        if store_path.exists():
            with sqlite3.connect(store_path, timeout=5) as conn:
                try:
                    stored = conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
                except sqlite3.OperationalError:
                    stored = 0
            if stored >= 2:
                break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stdout.read().decode()  # killed while still running
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    proc.stdout.close()
    with ResultsStore(store_path) as store:
        before = {(r.env_id, r.algo, r.seed): r.curve for r in store.runs()}
    assert 2 <= len(before) < 8
    done = subprocess.run(
        _bench_cmd(suite_file, store_path), env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"{len(before)} already in" in done.stdout
    with sqlite3.connect(store_path) as conn:
        n, distinct = conn.execute(
            "SELECT COUNT(*), COUNT(DISTINCT suite || env_id || algo || seed || config_hash) FROM runs"
        ).fetchone()
        assert n == distinct == 8
        assert conn.execute("SELECT COUNT(*) FROM runs WHERE status != 'ok'").fetchone()[0] == 0
    with ResultsStore(store_path) as store:
        after = {(r.env_id, r.algo, r.seed): r.curve for r in store.runs()}
    assert all(after[k] == v for k, v in before.items())  # nothing lost or rewritten
    assert all(len(c) == 5 for c in after.values())  # 0, 5, 10, 15, 20


@pytest.mark.slow
def test_execute_run_trains_a_tiny_run() -> None:
    from switched_marl.bench.execute import execute_run

    spec = RunSpec(
        "t", "FO-v0", "smaddpg", 0, episodes=2, eval_every=1, overrides={"frames_per_batch": 100}
    )
    outcome = execute_run(spec)
    assert outcome.status == "ok", outcome.message
    assert [e for e, _ in outcome.curve] == [0, 1, 2]
    assert outcome.agent_stats and len(outcome.extra["controls"]) == load_system("FO-v0").horizon


def test_per_env_tables_go_on_top_of_the_algorithm_tables(tmp_path: Path) -> None:
    body = (
        BASE.replace('"alpha"', '"smaddpg"')
        + "[algorithm.smaddpg]\noverrides = { frames_per_batch = 10, batch_size = 32 }\n"
        + "train = { num_envs = 4 }\n"
        + '[env."MR-v0"]\noverrides = { batch_size = 16 }\ntrain = { num_envs = 2 }\n'
        + "episodes = 7\n"
    )
    runs = {(r.env_id, r.algo): r for r in load_suite(write_suite(tmp_path, "pe", body)).runs()}
    fo, mr = runs["FO-v0", "smaddpg"], runs["MR-v0", "smaddpg"]
    assert fo.overrides == {"frames_per_batch": 10, "batch_size": 32} and fo.episodes == 20
    assert mr.overrides == {"frames_per_batch": 10, "batch_size": 16} and mr.episodes == 7
    assert fo.train == {"num_envs": 4} and mr.train == {"num_envs": 2}
    assert runs["MR-v0", "ddpg"].overrides == {"batch_size": 16}
    assert fo.config_hash != mr.config_hash
    bad = body.replace("batch_size = 16", "batch_sise = 16")
    with pytest.raises(SuiteError, match=r'env\."MR-v0".*batch_sise'):
        load_suite(write_suite(tmp_path, "pe2", bad))


def test_make_tasks_groups_lockstep_seeds() -> None:
    from switched_marl.bench.execute import lockstep_group_key
    from switched_marl.bench.runner import make_tasks

    bad = {"batch_size": 0}  # an invalid config: each of its runs fails on its own
    specs = [
        RunSpec("t", env, algo, seed, episodes=2, eval_every=1, overrides=overrides)
        for env in ("FO-v0", "MR-v0")
        for algo, overrides in (("ddpg", {}), ("smaddpg", bad))
        for seed in range(3)
    ]
    tasks = make_tasks(specs, lockstep_group_key)
    labels = [[s.label for s in t] for t in tasks]
    # DDPG seeds grouped per env; the invalid SMADDPG config alone, in spec order
    assert [len(t) for t in tasks] == [3, 1, 1, 1, 3, 1, 1, 1]
    assert {s.algo for s in tasks[0]} == {"ddpg"} and {s.env_id for s in tasks[0]} == {"FO-v0"}
    # the default SMADDPG and IDDPG configs are grouped too
    for algo in ("smaddpg", "iddpg"):
        same = [RunSpec("t", "MR-v0", algo, seed, episodes=2, eval_every=1) for seed in range(3)]
        assert [len(t) for t in make_tasks(same, lockstep_group_key)] == [3]
    assert sorted(x for t in labels for x in t) == sorted(s.label for s in specs)
    capped = make_tasks(specs, lockstep_group_key, max_group=2)
    assert [len(t) for t in capped][:3] == [2, 1, 1] and len(capped) == 10
    assert all(len(t) == 1 for t in make_tasks(specs, None))
    # env copies per seed (num_envs) are lockstep-trained too
    vec = RunSpec("t", "FO-v0", "ddpg", 0, 2, 1, train={"num_envs": 2})
    assert lockstep_group_key(vec) is not None


def test_bench_cli_lockstep_flag() -> None:
    from switched_marl.bench.cli import _lockstep_arg

    assert _lockstep_arg("on") is True and _lockstep_arg("OFF") is False
    assert _lockstep_arg("3") == 3
    for bad in ("0", "-2", "many"):
        with pytest.raises(argparse.ArgumentTypeError, match=repr(bad)):
            _lockstep_arg(bad)


@pytest.mark.slow
def test_lockstep_group_runs_store_one_row_per_seed_and_resume(tmp_path: Path) -> None:
    from switched_marl.bench.execute import execute_run

    kw = {
        "episodes": 1,
        "eval_every": 1,
        "overrides": {"actor_hidden": [16], "critic_hidden": [16]},
    }
    specs = [RunSpec("t", "FO-v0", "ddpg", s, config_hash="h", **kw) for s in (0, 1, 2)]
    with ResultsStore(tmp_path / "s.sqlite") as store:
        report = run_specs(specs[:2], store, workers=1, progress=False)
        assert (report.ok, report.failed) == (2, 0), report.failures
        # resumable: finished seeds are skipped, the new seed runs (alone in its group)
        again = run_specs(specs, store, workers=1, progress=False)
        assert (again.skipped, again.ok) == (2, 1)
        rows = {r.seed: r for r in store.runs()}
    assert sorted(rows) == [0, 1, 2] and all(r.status == "ok" for r in rows.values())
    assert rows[0].extra["lockstep"]["seeds"] == [0, 1]
    assert rows[2].extra["lockstep"] is None  # a group of one runs on the plain path
    # the training process's CPU seconds: a group's shared equally by its seeds
    cpu = {seed: r.extra["cpu_time_s"] for seed, r in rows.items()}
    assert cpu[0] == cpu[1] > 0 and cpu[2] > 0
    # same run as the plain path (float32: to rounding, amplified a little by 37 updates)
    plain = execute_run(specs[1])
    assert rows[1].final_J == pytest.approx(plain.final_J, rel=1e-3)
    assert rows[1].agent_stats == plain.agent_stats


def test_long_runs_are_started_first() -> None:
    from switched_marl.bench.runner import longest_first

    suite = load_suite("quick")
    tasks = [[spec] for spec in suite.runs()]
    ordered = longest_first(tasks)
    assert sorted(map(id, ordered)) == sorted(map(id, tasks))  # same tasks, reordered
    envs = [t[0].env_id for t in ordered]
    # MR-v0 (200 steps per episode) before FO-v0 (100), and the suite order kept within
    assert envs == ["MR-v0"] * 6 + ["FO-v0"] * 6
    assert [t[0].label for t in ordered[6:]] == [t[0].label for t in tasks[:6]]


def test_makespan_is_the_longest_first_schedule() -> None:
    from switched_marl.bench.runner import makespan

    # longest first on 2 workers: 5 | 4, then 3 -> the 4, then 2 -> the 5: loads 7 and 7
    assert makespan([2.0, 5.0, 3.0, 4.0], 2) == 7.0
    assert makespan([2.0, 5.0, 3.0, 4.0], 1) == 14.0
    assert makespan([3.0], 4) == 3.0
    assert makespan([], 2) == 0.0
    with pytest.raises(ValueError, match="workers must be >= 1"):
        makespan([1.0], 0)
