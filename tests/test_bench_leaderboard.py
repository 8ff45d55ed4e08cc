"""The benchmark leaderboards from a results store: the tables, their reproducibility,
the one-run-per-seed rule, pruning, exports, reference flags and plots (the fixture
executor and suite helpers of ``test_bench``)."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from test_bench import BASE, FAKE_ALGOS, REPO, fixture_execute, write_suite

from switched_marl.bench.leaderboard import build_leaderboard, scores_module
from switched_marl.bench.render import render
from switched_marl.bench.runner import run_specs
from switched_marl.bench.store import ResultsStore
from switched_marl.bench.suite import load_suite
from switched_marl.catalogue import load_system


# -- leaderboard, export, plots -------------------------------------------------------------
@pytest.fixture(scope="module")
def filled_store(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    tmp = tmp_path_factory.mktemp("lb")
    body = BASE.replace('"alpha", "ddpg"', '"alpha", "beta", "ddpg"').replace(
        "seeds = 2", "seeds = 3"
    )
    body += "[algorithm.alpha]\noverrides = { gain = 1.0 }\n[algorithm.beta]\noverrides = { gain = 0.5 }\n"
    body += "[algorithm.ddpg]\noverrides = { gain = 0.2 }\n"
    suite = load_suite(write_suite(tmp, "lb", body), algorithms=FAKE_ALGOS)
    path = tmp / "lb.sqlite"
    with ResultsStore(path) as store:
        run_specs(
            suite.runs(),
            store,
            executor=fixture_execute,
            workers=1,
            progress=False,
            fresh_process_per_run=False,
        )
        refs = {}
        for env_id in suite.envs:
            j_zero = load_system(env_id).zero_control_cost()
            best = min(r.final_J for r in store.runs() if r.env_id == env_id)
            refs[env_id] = {"J_zero": j_zero, "J_star": 0.9 * best, "status": "optimal"}
    return path, refs


@pytest.mark.slow
def test_leaderboard_from_store(filled_store: tuple[Path, dict]) -> None:
    path, refs = filled_store
    with ResultsStore(path) as store:
        board = build_leaderboard(store, path.with_suffix(".toml"), references=refs, reps=200)
    assert [s.env_id for s in board.sections] == ["FO-v0", "MR-v0"]
    fo = board.sections[0]
    labels = [r.label for r in fo.rows]
    assert labels == ["alpha", "beta", "ddpg", "zero control", "optimum J* (optimal)"]
    alpha = fo.rows[0]
    assert alpha.n_ok == 3 and alpha.n_failed == 0
    assert alpha.J_ci[0] <= alpha.J_iqm <= alpha.J_ci[1]
    assert alpha.J_mean < fo.rows[2].J_mean  # the bigger gain is better on FO
    assert board.package_versions and fo.env_versions == [0] and len(fo.card_hashes) == 1
    agg = {a.algo: a for a in board.aggregate}
    assert agg["alpha"].poi is not None and agg["ddpg"].poi is None
    assert agg["alpha"].poi_ci[0] <= agg["alpha"].poi <= agg["alpha"].poi_ci[1] <= 1.0
    # per env: P(alpha improves over ddpg) on FO-v0's runs alone, all pairs of seeds
    with ResultsStore(path) as store:
        fo_j = {(r.algo, r.seed): r.final_J for r in store.runs() if r.env_id == "FO-v0"}
    xs = [j for (algo, _), j in fo_j.items() if algo == "alpha"]
    ys = [j for (algo, _), j in fo_j.items() if algo == "ddpg"]
    pairs = [(x < y) + 0.5 * (x == y) for x in xs for y in ys]  # lower J is better
    assert alpha.poi == pytest.approx(sum(pairs) / len(pairs))
    assert alpha.poi_ci[0] <= alpha.poi <= alpha.poi_ci[1] and fo.rows[2].poi is None
    assert alpha.J_mean_ci[0] <= alpha.J_mean <= alpha.J_mean_ci[1]
    if scores_module() is not None:
        assert alpha.gap is not None and fo.rows[3].score == pytest.approx(0.0)
        gap = scores_module().optimality_gap
        assert alpha.gap_ci[0] <= alpha.gap <= alpha.gap_ci[1]
        assert alpha.gap_mean == pytest.approx(gap(alpha.J_mean, fo.J_star))
        assert alpha.gap_mean_ci == pytest.approx([gap(j, fo.J_star) for j in alpha.J_mean_ci])
        assert fo.rows[0].score > fo.rows[2].score and fo.rows[4].score == pytest.approx(1.0)
        low, high = agg["alpha"].score_ci
        assert low <= agg["alpha"].score_iqm <= high and agg["alpha"].n_runs == 6
    else:
        assert any("scores" in n for n in board.notes)
    for fmt in ("table", "md", "csv", "latex"):
        text = render(board, fmt)
        assert "alpha" in text and "FO-v0" in text
    md = render(board, "md")
    assert "| alpha | 3 | 0 |" in md and "switched-marl 0." in md and "FO-v0 v0" in md


@pytest.mark.slow
def test_compare_puts_each_boards_own_leaderboard_side_by_side(
    filled_store: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``switched-marl compare SUITE=STORE ...``: per env, algorithm x board rows whose
    numbers are each board's own leaderboard's; the boards' protocol lines head it; a
    malformed board or a missing store is a one-line error."""
    from switched_marl.bench.compare import Board, render_comparison
    from switched_marl.bench.leaderboard import Leaderboard
    from switched_marl.cli import main

    path, _ = filled_store
    body = BASE + "[algorithm.alpha]\noverrides = { gain = 0.3 }\n"
    other = write_suite(tmp_path, "lb2", body)
    other_store = tmp_path / "lb2.sqlite"
    with ResultsStore(other_store) as store:
        run_specs(
            load_suite(other, algorithms=FAKE_ALGOS).runs(),
            store,
            executor=fixture_execute,
            workers=1,
            progress=False,
            fresh_process_per_run=False,
        )
    boards = [f"{path.with_suffix('.toml')}={path}", f"{other}={other_store}"]
    assert main(["compare", *boards, "--format", "md"]) == 0
    md = capsys.readouterr().out
    with ResultsStore(path) as store:
        own = build_leaderboard(store, path.with_suffix(".toml"))
    alpha = next(r for r in own.sections[1].rows if r.label == "alpha")  # MR-v0
    poi = f"{alpha.poi:.3g} [{alpha.poi_ci[0]:.3g}, {alpha.poi_ci[1]:.3g}]"
    mr = md.split("## MR-v0")[1].split("##")[0]
    assert "| alpha | lb | 3 | 0 | " in mr and mr.count("| alpha | lb2 | 2 | 0 |") == 1
    assert poi in next(line for line in mr.splitlines() if "| alpha | lb |" in line)
    assert "| beta | lb | 3 |" in mr and "| beta | lb2" not in mr  # lb2 has no beta
    rows = [line.split(" | ")[:2] for line in mr.splitlines() if line.startswith("| ")][1:]
    assert rows == [["| alpha", "lb"], ["| alpha", "lb2"], ["| beta", "lb"], ["| ddpg", "lb"],
                    ["| ddpg", "lb2"]]  # fmt: skip
    assert f"board `lb` ({path}): protocol: track" in md and "evaluation seeds: 0-2" in md
    assert "evaluation seeds: 0-1" in md and "WARNING" not in md
    with ResultsStore(other_store) as store:
        both = [Board("lb", path, own), Board("lb2", other_store, build_leaderboard(store, other))]
    assert "lb2" in render_comparison(both, "table") and poi in render_comparison(both, "table")
    csv_rows = [line.split(",") for line in render_comparison(both, "csv").splitlines()]
    mr_alpha = next(r for r in csv_rows if r[:4] == ["env", "MR-v0", "alpha", "lb"])
    assert [float(x) for x in mr_alpha[-3:]] == [alpha.poi, *alpha.poi_ci]
    assert main(["compare", boards[1], boards[1], "--format", "md"]) == 0  # told apart
    from switched_marl.escape import md_text  # a board's name is text: `_` in it escaped

    assert f"| alpha | {md_text(f'lb2@{other_store}')} |" in capsys.readouterr().out
    assert main(["compare", str(path)]) == 2
    assert "expected SUITE=STORE" in capsys.readouterr().err
    missing = tmp_path / "none.sqlite"
    assert main(["compare", f"{other}={missing}"]) == 1
    assert f"error: {missing}: no results store there" in capsys.readouterr().err
    two = [
        Board(n, Path(n), Leaderboard(n, [], [], [], [], protocol=[f"CPU: cpu {n} (4 runs)"]))
        for n in ("A", "B")
    ]
    assert "WARNING: the boards' runs came from 2 CPU models (cpu A; cpu B)" in (
        render_comparison(two, "md")
    )


def test_leaderboard_header_keeps_a_commits_dirty_mark() -> None:
    from switched_marl.bench.leaderboard import Leaderboard

    board = Leaderboard("s", ["0.1.0"], ["a" * 40 + "-dirty", "b" * 40], [], [])
    for fmt in ("md", "table"):
        assert "git aaaaaaaaaaaa-dirty, bbbbbbbbbbbb" in render(board, fmt)


@pytest.mark.slow
def test_leaderboard_is_reproducible_from_its_store(filled_store: tuple[Path, dict]) -> None:
    path, refs = filled_store

    def board_md(global_seed: int | None = None) -> str:
        if global_seed is not None:
            np.random.seed(global_seed)  # rliable resamples from numpy's global generator
        with ResultsStore(path) as store:
            board = build_leaderboard(store, path.with_suffix(".toml"), references=refs, reps=200)
        return render(board, "md")

    np.random.seed(123)
    expected_next = np.random.random()
    first = board_md(0)
    assert board_md(1) == first  # the CIs do not depend on the global generator's state
    np.random.seed(123)
    board_md()
    assert np.random.random() == expected_next  # and leave that state as it was


@pytest.mark.slow
def test_leaderboard_counts_one_run_per_seed_the_current_configurations(
    tmp_path: Path,
) -> None:
    from dataclasses import replace

    specs = [r for r in load_suite("quick").runs() if r.env_id == "FO-v0" and r.algo == "ddpg"]
    assert [r.seed for r in specs] == [0, 1]
    older = [replace(r, config_hash="0" * 64, overrides={"gain": 0.3}) for r in specs]
    with ResultsStore(tmp_path / "s.sqlite") as store:
        # seed 0: an older configuration, then the current one; seed 1: only an older one
        kw = {"executor": fixture_execute, "workers": 1, "progress": False}
        run_specs([older[0], older[1]], store, fresh_process_per_run=False, **kw)
        run_specs([specs[0]], store, fresh_process_per_run=False, **kw)
        by_seed = {(r.seed, r.config_hash): r.final_J for r in store.runs("quick")}
        board = build_leaderboard(store, "quick", reps=50)
    row = next(r for r in board.sections[0].rows if r.label == "ddpg")
    assert row.n_ok == 2  # not 3: seed 0's older run is left out
    expected = [by_seed[0, specs[0].config_hash], by_seed[1, "0" * 64]]
    assert row.J_mean == pytest.approx(np.mean(expected), rel=1e-12)
    assert any("1 of 2 runs are from an older configuration" in n for n in board.notes)
    assert any("1 stored runs left out" in n for n in board.notes)


@pytest.mark.slow
def test_prune_deletes_only_runs_that_a_current_run_replaces(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``switched-marl prune``: seed 0 has an older and a current run, seed 1 only an
    older one; only seed 0's older run goes, with its curve, and only with --write."""
    from dataclasses import replace

    from switched_marl.cli import main as cli_main

    specs = [r for r in load_suite("quick").runs() if r.env_id == "FO-v0" and r.algo == "ddpg"]
    older = [replace(r, config_hash="0" * 64, overrides={"gain": 0.3}) for r in specs]
    path = tmp_path / "s.sqlite"
    with ResultsStore(path) as store:
        kw = {"executor": fixture_execute, "workers": 1, "progress": False}
        run_specs([older[0], older[1], specs[0]], store, fresh_process_per_run=False, **kw)
    argv = ["prune", "--suite", "quick", "--store", str(path)]
    assert cli_main(argv) == 0
    assert "would drop FO-v0/ddpg/s0 (000000000000)" in capsys.readouterr().out
    with ResultsStore(path) as store:
        assert len(store.runs("quick")) == 3  # a dry run
    assert cli_main([*argv, "--write"]) == 0
    assert "1 superseded runs of suite 'quick' (deleted)" in capsys.readouterr().out
    with ResultsStore(path) as store:
        left = {(r.seed, r.config_hash) for r in store.runs("quick")}
        assert store.drop_superseded("quick", {s.key for s in specs}) == []
    assert left == {(0, specs[0].config_hash), (1, "0" * 64)}
    con = sqlite3.connect(path)
    orphans = con.execute("SELECT count(*) FROM curves WHERE run_id NOT IN (SELECT id FROM runs)")
    assert orphans.fetchone()[0] == 0
    con.close()


def test_export_formats(filled_store: tuple[Path, dict]) -> None:
    from switched_marl.bench.export import CSV_COLUMNS, export_csv, marl_eval_data

    path, refs = filled_store
    with ResultsStore(path) as store:
        lines = export_csv(store, "lb").splitlines()
        data = marl_eval_data(store, path.with_suffix(".toml"), refs)
    assert lines[0].split(",") == CSV_COLUMNS and len(lines) == 1 + 18
    run = data["switched_marl"]["FO-v0"]["alpha"]["run_0"]
    assert run["step_0"]["step_count"] == 0 and run["step_4"]["step_count"] == 20
    assert "cost_J" not in run["absolute_metrics"]  # J is exported as return = -J
    json.dumps(data)


@pytest.mark.slow
def test_a_run_below_the_cards_reference_flags_its_row_until_the_card_is_updated(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 21: a card loaded by path whose reference J* a run beats. The run's row is
    flagged in every format and a note gives the polished J and the command; `bench`
    prints them; that command (`optimal CARD --write --seed-store STORE`) is seeded by the
    path card's runs, and the updated card leaves no row flagged."""
    import csv
    import io
    import re

    from switched_marl.bench.cli import main as bench_main
    from switched_marl.optimal.cli import main as optimal_main

    text = (REPO / "tests" / "cards" / "NEW-v0.toml").read_text(encoding="utf-8")
    text = re.sub(r"^tf = 2\.0$", "tf = 0.1", text, count=1, flags=re.M)  # 10 steps
    text = text[: text.index("\n[reference]\n")] + '\n[reference]\nstatus = "pending"\n'
    card = tmp_path / "NEW-v0.toml"
    card.write_text(text, encoding="utf-8")
    body = f'envs = ["{card}"]\nalgorithms = ["alpha", "ddpg"]\nseeds = 2\nepisodes = 10\n'
    body += "eval_every = 5\n[algorithm.alpha]\noverrides = { gain = 0.05 }\n"
    body += "[algorithm.ddpg]\noverrides = { gain = 0.0 }\n"  # zero control
    suite_file = write_suite(tmp_path, "nc", body)
    store_path = tmp_path / "nc.sqlite"
    with ResultsStore(store_path) as store:
        kw = {"executor": fixture_execute, "workers": 1, "progress": False}
        suite = load_suite(suite_file, algorithms=FAKE_ALGOS)
        run_specs(suite.runs(), store, fresh_process_per_run=False, **kw)
        J = {(r.algo, r.seed): r.final_J for r in store.runs()}
    alpha, zero = max(J["alpha", 0], J["alpha", 1]), min(J["ddpg", 0], J["ddpg", 1])
    assert alpha < zero
    j_star = (alpha + zero) / 2  # a loose upper bound: both alpha runs beat it
    card.write_text(
        text.replace('status = "pending"', f'status = "upper_bound"\nJ_star = {j_star!r}'),
        encoding="utf-8",
    )
    with ResultsStore(store_path) as store:
        board = build_leaderboard(store, suite_file, reps=50)
    rows = {r.label: r for r in board.sections[0].rows}
    assert rows["alpha"].below_reference and not rows["ddpg"].below_reference
    command = f"switched-marl optimal {card} --write --seed-store {store_path}"
    polished = [n for n in board.notes if "polished sequence J = " in n]
    assert len(polished) == 2 and all(command in n for n in polished)
    md = render(board, "md")
    assert re.search(r"\| alpha \|.*\| -\d+\.\d\d%† \[", md)
    assert not re.search(r"\| ddpg \|.*†", md) and "- † on a gap" in md
    table = render(board, "table")
    assert re.search(r"alpha .*-\d+\.\d\d%†", table) and "note: † on a gap" in table
    assert "\\%\\dag{}" in render(board, "latex")  # the mark on alpha's gap, in TeX
    lines = list(csv.DictReader(io.StringIO(render(board, "csv"))))
    flags = {r["row"]: r["below_reference"] for r in lines if r["section"] == "env"}
    assert flags["alpha"] == "True" and flags["ddpg"] == "False"
    assert any(r["section"] == "note" and command in r["row"] for r in lines)
    # `bench` itself says so after a suite (here every run is already stored)
    argv = ["bench", "--suite", str(suite_file), "--store", str(store_path), "--workers", "1"]
    argv += ["--executor", "test_bench:fixture_execute", "--no-plots", "--no-progress"]
    capsys.readouterr()
    assert bench_main(argv) == 0
    out = " ".join(capsys.readouterr().out.split())  # the terminal wraps notes at its width
    assert "0 to do" in out and "%†" in out and out.count("polished sequence J") == 2
    # the suggested command: the runs stored under the card's path seed its incumbent
    argv = ["optimal", str(card), "--write", "--seed-store", str(store_path)]
    assert optimal_main([*argv, "--time-limit", "10", "--out", str(tmp_path)]) == 0
    assert "4 stored runs seed the incumbent" in capsys.readouterr().out
    with ResultsStore(store_path) as store:
        board = build_leaderboard(store, suite_file, reps=50)
    assert load_system(card).reference["J_star"] <= alpha
    assert not any(r.below_reference for r in board.sections[0].rows)
    assert "†" not in render(board, "md")


@pytest.mark.slow
def test_plots(filled_store: tuple[Path, dict], tmp_path: Path) -> None:
    from switched_marl.bench.plots import plot_all

    path, refs = filled_store
    with ResultsStore(path) as store:
        files = plot_all(store, tmp_path, path.with_suffix(".toml"), references=refs)
    names = {f.name for f in files}
    assert {"curves_FO-v0.png", "curves_FO-v0.pdf", "controls_MR-v0.png"} <= names
    if scores_module() is not None:
        assert "performance_profile.png" in names
    assert all(f.stat().st_size > 1000 for f in files)
    with ResultsStore(path) as store:  # the same store gives the same files, byte for byte
        again = plot_all(store, tmp_path / "again", path.with_suffix(".toml"), references=refs)
    assert [f.name for f in again] == [f.name for f in files]
    assert all(a.read_bytes() == f.read_bytes() for a, f in zip(again, files, strict=True))
