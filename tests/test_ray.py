"""The Ray backend on a real local Ray instance (loopback address, no dashboard; started by
the module fixture, shut down at its end): same results as the local executor, a worker
killed mid-run is retried, one that always dies is recorded failed, exceptions are not
retried, the CLI killed mid-suite and resumed, and the install hint without Ray.

The runs are made by ``test_bench.fixture_execute`` (real rollouts, no training) plus one
2-episode training through ``execute_run``. Ray workers find this folder through
``PYTHONPATH``, which the fixture sets before the instance starts.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from switched_marl.bench.runner import run_specs
from switched_marl.bench.spec import RunOutcome, RunSpec
from switched_marl.bench.store import ResultsStore
from switched_marl.bench.suite import load_suite

# the fast subset (`pytest -m "not slow"`) leaves this module out: it starts a local Ray cluster
pytestmark = pytest.mark.slow

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
FAKE_ALGOS = ("alpha", "beta", "ddpg")
SUITE = (
    'name = "rq"\ndescription = "ray test suite"\nenvs = ["FO-v0", "MR-v0"]\n'
    'algorithms = ["alpha", "ddpg"]\nseeds = 2\nepisodes = 10\neval_every = 5\n'
    "[algorithm.ddpg]\noverrides = { gain = 0.5 }\n"
)


# -- run functions for the workers (module level: Ray imports them by name) ---------------
def _attempt(spec: RunSpec) -> int:
    """Count this attempt in the spec's marker folder; returns the attempt number (1, 2...)."""
    folder = Path(spec.overrides["markers"])
    n = len(list(folder.glob(f"{spec.label.replace('/', '_')}.*"))) + 1
    (folder / f"{spec.label.replace('/', '_')}.{n}").touch()
    return n


def die_then_run(spec: RunSpec) -> RunOutcome:
    """SIGKILL its own worker on the first attempt; a normal fixture run afterwards."""
    from test_bench import fixture_execute

    if _attempt(spec) == 1:
        os.kill(os.getpid(), signal.SIGKILL)
    return fixture_execute(spec)


def always_die(spec: RunSpec) -> RunOutcome:
    """SIGKILL its own worker on every attempt."""
    _attempt(spec)
    os.kill(os.getpid(), signal.SIGKILL)
    raise AssertionError("unreachable")


def raise_always(spec: RunSpec) -> RunOutcome:
    """A genuine run failure (an exception): recorded, never retried."""
    _attempt(spec)
    raise RuntimeError(f"genuine failure in {spec.label}")


def hang_on_ray(spec: RunSpec) -> RunOutcome:
    """``overrides.hang``: write the worker's pid to ``overrides.pidfile``, then hang."""
    from test_bench import fixture_execute

    if spec.overrides.get("hang"):
        Path(spec.overrides["pidfile"]).write_text(str(os.getpid()))
        time.sleep(3600)
    return fixture_execute(spec)


# -- fixtures -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[Any]:
    """A local 2-CPU Ray instance through the backend's own ``init_ray``."""
    ray = pytest.importorskip(
        "ray", reason="Ray is not installed (pip install 'switched-marl[ray]')"
    )
    from switched_marl.bench.ray_backend import RayOptions, init_ray

    if ray.is_initialized():
        pytest.skip("this process is already connected to Ray")
    with pytest.MonkeyPatch.context() as mp:
        path = os.environ.get("PYTHONPATH")
        mp.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(TESTS), str(REPO), path) if p))
        mp.setenv("RAY_DEDUP_LOGS", "0")
        if not init_ray(RayOptions(num_cpus=2)):
            pytest.fail("init_ray did not start a local instance")
        try:
            node = ray.nodes()[0]
            if ray.cluster_resources().get("CPU") != 2 or not node["Alive"]:
                pytest.fail(f"unexpected local instance: {ray.cluster_resources()}")
            yield ray
        finally:
            ray.shutdown()


def _specs(tmp: Path) -> list[RunSpec]:
    path = tmp / "rq.toml"
    path.write_text(SUITE)
    return load_suite(path, algorithms=FAKE_ALGOS).runs()


def _results(store: ResultsStore) -> dict[tuple, tuple]:
    return {
        (r.env_id, r.algo, r.seed): (r.status, r.final_J, r.curve, r.extra) for r in store.runs()
    }


def _marked(tmp: Path, algo: str, n: int, **extra: Any) -> list[RunSpec]:
    markers = tmp / "markers"
    markers.mkdir(exist_ok=True)
    return [
        RunSpec("rk", "FO-v0", algo, seed, 10, 5, overrides={"markers": str(markers), **extra})
        for seed in range(n)
    ]


# -- tests --------------------------------------------------------------------------------
def test_same_results_as_local_executor(ray_cluster: Any, tmp_path: Path) -> None:
    from test_bench import fixture_execute

    from switched_marl.bench.execute import execute_run
    from switched_marl.bench.ray_backend import RayOptions, run_specs_ray

    specs = _specs(tmp_path)
    with ResultsStore(tmp_path / "local.sqlite") as store:
        run_specs(
            specs,
            store,
            executor=fixture_execute,
            workers=1,
            progress=False,
            fresh_process_per_run=False,
        )
        local = _results(store)
    with ResultsStore(tmp_path / "ray.sqlite") as store:
        opts = RayOptions(fresh_process_per_run=False)
        report = run_specs_ray(specs, store, executor=fixture_execute, options=opts, progress=False)
        assert (report.ok, report.failed, report.skipped) == (8, 0, 0)
        remote = _results(store)
        assert all(r.machine.get("executor") == "ray" for r in store.runs())
        again = run_specs_ray(specs, store, executor=fixture_execute, options=opts, progress=False)
        assert (again.ok, again.failed, again.skipped) == (0, 0, 8)  # resume: nothing redone
    assert remote == local and len(local) == 8

    # one real training run (2 episodes): the same numbers as execute_run in this process
    spec = RunSpec("rt", "FO-v0", "smaddpg", 3, 2, 1, overrides={"frames_per_batch": 100})
    with ResultsStore(tmp_path / "train.sqlite") as store:
        report = run_specs_ray([spec], store, options=RayOptions(), progress=False)
        assert report.ok == 1, report.failures
        (rec,) = store.runs()
    here = execute_run(spec)
    assert rec.final_J == here.final_J and rec.curve == [tuple(p) for p in here.curve]


def test_killed_worker_is_retried_and_dead_one_recorded(ray_cluster: Any, tmp_path: Path) -> None:
    from switched_marl.bench.ray_backend import RayOptions, run_specs_ray

    opts = RayOptions(max_retries=1)
    with ResultsStore(tmp_path / "k.sqlite") as store:
        report = run_specs_ray(
            _marked(tmp_path, "alpha", 2),
            store,
            executor=die_then_run,
            options=opts,
            progress=False,
        )
        assert (report.ok, report.failed) == (2, 0), report.failures
        report = run_specs_ray(
            _marked(tmp_path, "beta", 1), store, executor=always_die, options=opts, progress=False
        )
        assert (report.ok, report.failed) == (0, 1)
        report = run_specs_ray(
            _marked(tmp_path, "ddpg", 1), store, executor=raise_always, options=opts, progress=False
        )
        assert (report.ok, report.failed) == (0, 1)
        rows = {(r.algo, r.seed): r for r in store.runs()}
    markers = sorted(p.name for p in (tmp_path / "markers").iterdir())
    # killed once, then succeeded on the retry
    assert {"FO-v0_alpha_s0.1", "FO-v0_alpha_s0.2", "FO-v0_alpha_s1.2"} <= set(markers)
    assert rows["alpha", 0].status == rows["alpha", 1].status == "ok"
    # always killed: 1 + max_retries attempts, then failed with the reason
    assert [m for m in markers if "beta" in m] == ["FO-v0_beta_s0.1", "FO-v0_beta_s0.2"]
    dead = rows["beta", 0]
    assert dead.status == "failed" and dead.reason == "worker_died"
    assert "2 attempts" in dead.message and "WorkerCrashedError" in dead.message
    # an exception is a genuine failure: recorded once, not retried
    assert [m for m in markers if "ddpg" in m] == ["FO-v0_ddpg_s0.1"]
    failed = rows["ddpg", 0]
    assert failed.reason == "exception" and "genuine failure" in failed.message


def _stored(path: Path) -> int:
    if not path.exists():
        return 0
    try:
        with sqlite3.connect(path, timeout=5) as conn:
            return conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
    except sqlite3.OperationalError:  # the schema is not there yet
        return 0


def test_cli_driver_killed_then_resumed(
    ray_cluster: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The CLI in a subprocess (its own local Ray instance) is SIGKILLed mid-suite; the same
    command, rerun, does only the missing runs and rewrites none."""
    from switched_marl.bench.cli import main

    suite = tmp_path / "rq.toml"
    suite.write_text(SUITE.replace("gain = 0.5 }", "gain = 0.5, sleep = 0.4 }"))
    store = tmp_path / "cli.sqlite"
    argv = [
        "bench",
        "--suite",
        str(suite),
        "--store",
        str(store),
        "--executor",
        "test_bench:fixture_execute",
        "--backend",
        "ray",
        "--reuse-workers",
        "--no-plots",
        "--no-progress",
    ]
    path = os.pathsep.join([str(TESTS), str(REPO), os.environ.get("PYTHONPATH", "")])
    proc = subprocess.Popen(
        [sys.executable, "-m", "switched_marl.bench.cli", *argv, "--ray-num-cpus", "1"],
        env={**os.environ, "PYTHONPATH": path},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its Ray processes too: cleaned up below
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None and _stored(store) < 2:
            time.sleep(0.05)
        assert proc.poll() is None, proc.stdout.read().decode()  # killed while still running
        proc.send_signal(signal.SIGKILL)  # the driver alone
        proc.wait(10)
    finally:
        # Ray's per-node agents outlive a SIGKILLed driver for a minute or two; don't leave
        # them behind.
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.stdout.close()
    with ResultsStore(store) as results:
        before = _results(results)
    assert 2 <= len(before) < 8

    assert main(argv) == 0  # the rerun (on this module's Ray instance)
    out = capsys.readouterr().out
    assert f"{len(before)} already in" in out and f"done: {8 - len(before)} ok, 0 failed" in out
    with ResultsStore(store) as results:
        after = _results(results)
        assert results.count() == 8
    assert len(after) == 8 and all(after[k] == v for k, v in before.items())
    assert all(status == "ok" for status, *_ in after.values())

    with pytest.raises(SystemExit, match="is a backend .* use --backend ray"):
        main([*argv[:7], "--executor", "ray"])
    with pytest.raises(SystemExit, match="--address.*only with --backend ray"):
        main([*argv[:7], "--address", "auto"])


def test_a_hung_ray_task_times_out_and_its_worker_is_ended(
    ray_cluster: Any, tmp_path: Path
) -> None:
    from switched_marl.bench.ray_backend import RayOptions, run_specs_ray

    pidfile = tmp_path / "hung.pid"
    specs = [
        RunSpec(
            "rh", "FO-v0", "alpha", 0, 10, 5, overrides={"hang": True, "pidfile": str(pidfile)}
        ),
        RunSpec("rh", "FO-v0", "ddpg", 0, 10, 5),
    ]
    start = time.monotonic()
    with ResultsStore(tmp_path / "h.sqlite") as store:
        opts = RayOptions(fresh_process_per_run=False)
        report = run_specs_ray(
            specs, store, executor=hang_on_ray, options=opts, progress=False, timeout_s=8
        )
        rows = {r.algo: r for r in store.runs()}
    assert time.monotonic() - start < 90  # before: waited for ever
    assert (report.ok, report.failed) == (1, 1)
    assert (rows["alpha"].status, rows["alpha"].reason) == ("failed", "timeout")
    assert "timeout of 8 s" in rows["alpha"].message and rows["ddpg"].status == "ok"
    pid = int(pidfile.read_text())
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.2)
    else:
        pytest.fail(f"the hung Ray worker {pid} is still alive")


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (from /proc)."""
    parents: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
                parents.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the raylet through /proc")
def test_runs_not_started_when_the_raylet_dies_stay_pending(tmp_path: Path) -> None:
    """The CLI's own local Ray instance loses its raylet mid-suite: the runs without a
    result are left pending (exit 130), and the rerun does them."""
    suite = tmp_path / "rl.toml"
    suite.write_text(
        SUITE.replace("gain = 0.5 }", "gain = 0.5, sleep = 1.0 }").replace('"rq"', '"rl"')
    )
    store = tmp_path / "rl.sqlite"
    path = os.pathsep.join([str(TESTS), str(REPO), os.environ.get("PYTHONPATH", "")])
    cmd = [
        sys.executable, "-m", "switched_marl.bench.cli", "bench", "--suite", str(suite),
        "--store", str(store), "--executor", "test_bench:fixture_execute", "--backend", "ray",
        "--ray-num-cpus", "1", "--reuse-workers", "--no-plots", "--no-progress",
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": path}
    proc = subprocess.Popen(
        cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None and _stored(store) < 2:
            time.sleep(0.05)
        assert proc.poll() is None, proc.stdout.read().decode()
        raylets = [
            p
            for p in _descendants(proc.pid)
            if "raylet" in Path(f"/proc/{p}/cmdline").read_bytes().decode(errors="replace")[:400]
        ]
        assert raylets
        for pid in raylets:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=120)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, out.decode()[-3000:]
    assert b"the Ray cluster was lost" in out
    with ResultsStore(store) as results:
        rows = results.runs()
    assert 2 <= len(rows) < 8 and all(r.status == "ok" for r in rows)  # before: worker_died rows
    again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    assert again.returncode == 0, again.stdout + again.stderr
    assert f"{len(rows)} already in" in again.stdout
    with ResultsStore(store) as results:
        assert results.count() == 8 and all(r.status == "ok" for r in results.runs())


def test_without_ray_the_hint_comes_at_once(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from switched_marl.bench.cli import main

    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` raise ImportError
    code = main(
        ["bench", "--suite", "nope", "--store", str(tmp_path / "s.sqlite"), "--backend", "ray"]
    )
    assert code == 2
    assert 'pip install "switched-marl[ray]"' in capsys.readouterr().err
    assert not (tmp_path / "s.sqlite").exists()
