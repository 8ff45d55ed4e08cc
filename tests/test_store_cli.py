"""``switched-marl store merge | rekey | prune | accounting`` (the tools that were scripts in
``benchmarks/results/paper/``), through the store API on real SQLite stores."""

from __future__ import annotations

import subprocess
from dataclasses import replace
from pathlib import Path

import pytest
from test_bench import REPO, fixture_execute

from switched_marl.bench import runner
from switched_marl.bench.runner import run_specs
from switched_marl.bench.store import ResultsStore
from switched_marl.bench.suite import load_suite
from switched_marl.cli import main as cli_main

KW = {"executor": fixture_execute, "workers": 1, "progress": False, "fresh_process_per_run": False}


def _quick_fo_ddpg() -> list:
    return [s for s in load_suite("quick").runs() if s.env_id == "FO-v0" and s.algo == "ddpg"]


@pytest.mark.slow
def test_merge_copies_a_piece_with_its_curves_and_keeps_what_is_there(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    specs = _quick_fo_ddpg()
    older = replace(specs[1], config_hash="0" * 64)
    piece, target = tmp_path / "piece.sqlite", tmp_path / "target.sqlite"
    with ResultsStore(piece) as s:
        run_specs([*specs, older], s, **KW)
        source_runs = {(r.seed, r.config_hash): r for r in s.runs()}
    with ResultsStore(target) as s:
        run_specs([specs[0]], s, **KW)
        kept = s.runs()[0]
    argv = ["store", "merge", str(piece), "--suite", "quick", "--store", str(target)]
    assert cli_main(argv) == 0
    out = capsys.readouterr().out
    assert "keep FO-v0/ddpg/s0" in out and "copy FO-v0/ddpg/s1" in out and "skip" in out
    assert "1 copied, 0 replaced, 1 kept, 1 not runs of the current suite" in out
    with ResultsStore(target) as s:
        assert s.count() == 1  # a dry run
    assert cli_main([*argv, "--write"]) == 0
    with ResultsStore(target) as s:
        runs = {(r.seed, r.config_hash): r for r in s.runs()}
    assert set(runs) == {(0, specs[0].config_hash), (1, specs[1].config_hash)}
    assert runs[0, specs[0].config_hash].finished_at == kept.finished_at  # kept, not replaced
    copied, original = runs[1, specs[1].config_hash], source_runs[1, specs[1].config_hash]
    for name in (
        "final_J",
        "curve",
        "wall_time_s",
        "finished_at",
        "git_commit",
        "machine",
        "extra",
    ):
        assert getattr(copied, name) == getattr(original, name), name


def test_rekey_gives_unchanged_runs_the_current_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # The runs are recorded at this checkout's HEAD, whether the package is installed
    # editable (where the runner finds the checkout) or not (as in CI, where it finds none).
    head = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    monkeypatch.setattr(runner, "_git_commit", lambda: head)
    specs = _quick_fo_ddpg()
    path = tmp_path / "s.sqlite"
    stale = [replace(s, config_hash=f"{i}" * 64) for i, s in enumerate(specs)]
    changed = replace(stale[1], overrides={"gain": 0.1})  # a different run config
    with ResultsStore(path) as s:
        run_specs([stale[0], changed], s, **KW)
    argv = ["store", "rekey", "--suite", "quick", "--store", str(path), "--repo", str(REPO)]
    assert cli_main([*argv, "--write"]) == 0
    out = capsys.readouterr().out
    assert "FO-v0/ddpg/s0 (run 1): same configuration" in out
    assert "FO-v0/ddpg/s1 (run 2): its run config differs" in out and "1 runs re-keyed" in out
    with ResultsStore(path) as s:
        keys = {r.seed: r.config_hash for r in s.runs()}
    assert keys == {0: specs[0].config_hash, 1: "1" * 64}


def test_accounting_of_the_committed_paper_store(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    store = tmp_path / "paper.sqlite"  # a copy: the committed store is never opened here
    store.write_bytes((REPO / "benchmarks" / "results" / "paper" / "bench.sqlite").read_bytes())
    out = tmp_path / "acc.md"
    argv = ["store", "accounting", "--store", str(store), "--suite", "paper", "--output", str(out)]
    assert cli_main(argv) == 0
    text = out.read_text()
    # the committed store's measured times (benchmarks/results/paper/accounting.md): the
    # MR-v0 processes as the replaced script counted them, the FO-v0 paper-track rerun
    assert "Serial sum of the processes' wall times: **38241 s (10.62 h)**" in text
    assert "2 workers, longest first: **19458 s (5.40 h)**" in text
    # (their runs predate the recorded CPU time: "-")
    assert "| paper | FO-v0 | ddpg | lockstep S=5 | 0-4 | 6086 | 1217 | - | - | 0 |" in text
    assert "| paper | MR-v0 | smaddpg | lockstep S=10 | 0-9 | 6858 | 686 | - | - | 0 |" in text
    assert "over the 0 of" in text
    assert cli_main(["store", "accounting", "--store", str(tmp_path / "none.sqlite")]) == 1
