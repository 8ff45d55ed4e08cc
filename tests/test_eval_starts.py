"""Evaluation start states: the documented draw, the stored optima, loading, scoring."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from switched_marl.catalogue import env_ids, load_system
from switched_marl.optimal.eval_starts import (
    N_STARTS,
    StartsError,
    draw_starts,
    load_starts,
    score_run_starts,
    score_starts,
    starts_path,
)


class Zero:
    """The zero-control policy (its cost from each start is that start's J_zero)."""

    def __init__(self, m: int) -> None:
        self.m = m

    def act(self, obs: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        return torch.zeros(obs.shape[0], self.m)


STORED = [e for e in env_ids() if starts_path(load_system(e)).is_file()]


def test_the_draw_is_fixed_stratified_and_per_card():
    fo, ex1 = load_system("FO-v0"), load_system("EX1-v0")
    a, b = draw_starts(fo), draw_starts(fo)
    assert a.shape == (N_STARTS, 1) and np.array_equal(a, b)
    # the same box, another card: other states
    assert not np.allclose(a, draw_starts(ex1))
    for env in ("FO-v0", "MR-v0", "GRID-3-v0"):
        system = load_system(env)
        low, high = (np.asarray(v) for v in system.x0_distribution)
        x = draw_starts(system)
        assert np.all(x >= low) and np.all(x <= high)
        # a Latin hypercube: per coordinate, one state in each of the N equal slices
        slices = np.floor((x - low) / (high - low) * N_STARTS).astype(int)
        for d in range(system.state_dim):
            assert sorted(slices[:, d]) == list(range(N_STARTS)), (env, d)


def test_the_paper_cards_have_their_start_states_stored():
    assert {"FO-v0", "EX1-v0"} <= set(STORED)


@pytest.mark.parametrize("env", STORED)
def test_stored_start_states_are_the_draw_and_consistent(env):
    system = load_system(env)
    data = load_starts(system)
    x0 = np.array([e["x0"] for e in data["starts"]])
    assert np.allclose(x0, draw_starts(system, len(x0)), rtol=0, atol=1e-12)
    for e in data["starts"]:
        # zero control is feasible, and the certified lower bound is below the best J
        assert e["lower_bound"] <= e["J_star"] * (1 + 1e-6) and e["J_star"] <= e["J_zero"] + 1e-9
        if e["status"] == "optimal":
            assert e["J_star"] - e["lower_bound"] <= 1e-5 * max(1.0, e["J_star"])
        # J_zero is the cost of u = 0 from that state, by the simulator
        zero = system.rollout(np.zeros((system.horizon, system.control_dim)), np.array(e["x0"]))
        assert float(zero["J"]) == pytest.approx(e["J_zero"], rel=1e-9)


def test_zero_control_scores_its_own_gap_from_every_state():
    system = load_system("FO-v0")
    starts = load_starts(system)
    out = score_starts(system, Zero(system.control_dim), starts)
    want = [e["J_zero"] / e["J_star"] - 1 for e in starts["starts"]]
    assert out["gap"] == pytest.approx(want, rel=1e-6)
    assert out["mean_gap"] == pytest.approx(np.mean(want), rel=1e-6) and out["n"] == N_STARTS
    pooled = sum(e["J_zero"] for e in starts["starts"]) / sum(e["J_star"] for e in starts["starts"])
    assert out["pooled_gap"] == pytest.approx(pooled - 1, rel=1e-6)


def _card_copy(tmp_path: Path, env: str = "FO-v0") -> tuple[Path, dict]:
    system = load_system(env)
    card = tmp_path / f"{env}.toml"
    shutil.copy(system.card_path, card)
    (tmp_path / "reference").mkdir()
    shutil.copy(
        Path(system.card_path).parent / system.reference["trajectory"], tmp_path / "reference"
    )
    data = json.loads(starts_path(system).read_text())
    return card, data


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("format", 9, "field format"),
        ("env_id", "MR-v0", "field env_id"),
        ("env_version", 7, "field env_version: stale"),
        ("x0_low", [0.5], "field x0_low: stale"),
        ("starts", [], "field starts"),
    ],
)
def test_a_bad_start_file_is_refused_naming_file_and_field(tmp_path, field, value, message):
    card, data = _card_copy(tmp_path)
    data[field] = value
    path = tmp_path / "reference" / "FO-v0.starts.json"
    path.write_text(json.dumps(data))
    with pytest.raises(StartsError, match=message) as err:
        load_starts(load_system(str(card)))
    assert str(path) in str(err.value)


def test_a_bad_entry_and_a_broken_file_are_refused(tmp_path):
    card, data = _card_copy(tmp_path)
    path = tmp_path / "reference" / "FO-v0.starts.json"
    data["starts"][3]["J_star"] = "7"
    path.write_text(json.dumps(data))
    with pytest.raises(StartsError, match=r"starts\[3\].J_star"):
        load_starts(load_system(str(card)))
    path.write_text("{not json")
    with pytest.raises(StartsError, match="not a readable JSON"):
        load_starts(load_system(str(card)))
    # a run on such a card still stands: its record says why there is no second score
    out = score_run_starts(str(card), Zero(1))
    assert "not a readable JSON" in out["error"]


def test_a_card_without_start_states_scores_none(tmp_path):
    system = load_system("FO-v0")
    card = tmp_path / "FO-v0.toml"
    shutil.copy(system.card_path, card)
    assert load_starts(load_system(str(card))) is None
    assert score_run_starts(str(card), Zero(1)) is None


def test_a_finished_run_records_its_start_set_score():
    from types import SimpleNamespace

    from switched_marl.bench.execute import _outcome
    from switched_marl.bench.spec import RunSpec

    spec = RunSpec("t", "FO-v0", "ddpg", 0, episodes=2, eval_every=1)
    final = {"J": 25.0, "J_zero": 25.49, "modes": [], "controls": []}
    result = SimpleNamespace(
        summary={"status": "completed", "final": final},
        curve=[{"episode": 2, "J": 25.0}],
        algorithm=Zero(1),
    )
    out = _outcome(spec, result, 1.0).extra["start_set"]
    starts = load_starts(load_system("FO-v0"))["starts"]
    assert out["n"] == N_STARTS
    assert out["J"] == pytest.approx([e["J_zero"] for e in starts], rel=1e-6)


def start_set_execute(spec):
    """A test executor: a fixed J and a start-set pooled gap of 0.1 * (seed + 1) (the mean of
    per-state gaps set apart, 10 times larger, so a column reading it would fail)."""
    from switched_marl.bench.spec import RunOutcome

    g = 0.1 * (spec.seed + 1)
    extra = {"start_set": {"pooled_gap": g, "mean_gap": 10 * g, "upper_bounds": 2, "n": 8}}
    if spec.algo == "iddpg":  # a run of an older store: no start-set score
        extra = {}
    return RunOutcome(
        status="ok", final_J=7.0 + spec.seed, curve=[(1, 8.0)], wall_time_s=0.1, extra=extra
    )


def test_the_leaderboard_reads_the_start_set_column_and_the_cpu_record(tmp_path):
    from switched_marl.bench.leaderboard import build_leaderboard
    from switched_marl.bench.runner import run_specs
    from switched_marl.bench.spec import RunSpec
    from switched_marl.bench.store import ResultsStore

    specs = [
        RunSpec("t", "FO-v0", a, s, episodes=2, eval_every=1)
        for a in ("ddpg", "iddpg")
        for s in range(4)
    ]
    with ResultsStore(tmp_path / "s.sqlite") as store:
        run_specs(
            specs,
            store,
            executor=start_set_execute,
            workers=1,
            progress=False,
            fresh_process_per_run=False,
        )
        board = build_leaderboard(store, reps=50)
        stored = store.runs("t")
    rows = {r.label: r for r in board.sections[0].rows}
    # gaps 0.1, 0.2, 0.3, 0.4: IQM = mean of the middle two = 0.25
    assert rows["ddpg"].start_gap == pytest.approx(0.25) and rows["ddpg"].start_upper_bounds == 2
    assert rows["iddpg"].start_gap is None  # backward compatible: no record, no column
    # every run carries the CPU record; made here, every row should reproduce bitwise here
    assert all(r.machine["cpu_record"]["torch_capability"] for r in stored)
    line = next(x for x in board.protocol if x.startswith("reproduce bitwise on this machine"))
    assert "FO-v0 ddpg" in line and "FO-v0 iddpg" in line


@pytest.mark.slow  # it writes an HTML report, plots included
def test_every_rendering_shows_the_start_set_column(tmp_path):
    """Terminal, md, csv, LaTeX and the HTML report carry the start-set gap: the IQM and
    CI with the count of upper-bound start states, ``-`` for runs without a score."""
    import csv
    import io

    from switched_marl.bench.leaderboard import build_leaderboard
    from switched_marl.bench.render import START_COL, render
    from switched_marl.bench.report import write_report
    from switched_marl.bench.runner import run_specs
    from switched_marl.bench.spec import RunSpec
    from switched_marl.bench.store import ResultsStore

    specs = [
        RunSpec("t", "FO-v0", a, s, episodes=2, eval_every=1)
        for a in ("ddpg", "iddpg")
        for s in range(4)
    ]
    with ResultsStore(tmp_path / "s.sqlite") as store:
        run_specs(specs, store, executor=start_set_execute, workers=1, progress=False,
                  fresh_process_per_run=False)  # fmt: skip
        board = build_leaderboard(store, reps=50)
        page = write_report(store, None, tmp_path / "site", reps=50, curve_reps=20)
        html = page.read_text("utf-8")
    ddpg = next(r for r in board.sections[0].rows if r.label == "ddpg")
    low, high = (f"{100 * x:.2f}%" for x in ddpg.start_gap_ci)
    cell = f"25.00% [{low}, {high}] (2 UB)"
    for fmt, point in (("table", "25.00%"), ("md", "25.00%"), ("latex", "25.00\\%")):
        text = render(board, fmt)
        assert START_COL.split(" IQM")[0] in text and point in text and "(2 UB)" in text, fmt
    md = render(board, "md")
    assert START_COL in md and cell in md
    iddpg_line = next(line for line in md.splitlines() if line.startswith("| iddpg |"))
    header = next(line for line in md.splitlines() if START_COL in line)
    cols = [c.strip() for c in header.split("|")]
    assert iddpg_line.split("|")[cols.index(START_COL)].strip() == "-"
    table = csv.DictReader(io.StringIO(render(board, "csv")))
    rows = {r["row"]: r for r in table if r["section"] == "env"}
    assert float(rows["ddpg"]["start_gap"]) == pytest.approx(0.25)
    assert float(rows["ddpg"]["start_gap_ci_low"]) == pytest.approx(ddpg.start_gap_ci[0])
    assert rows["ddpg"]["start_upper_bounds"] == "2" and rows["iddpg"]["start_gap"] == ""
    assert f'<th scope="col">{START_COL}</th>' in html and cell in html
    assert 'data-sort="0.25"' in html  # the column sorts by the gap itself


def test_rows_reproduce_only_within_cis_on_another_cpu_or_without_a_record():
    from types import SimpleNamespace

    from switched_marl.bench.reproducibility import reproducibility_lines, row_reproducibility
    from switched_marl.machine import cpu_key, machine_summary

    here = machine_summary()
    other = {**here, "cpu_record": {**here["cpu_record"], "stepping": "99"}}
    runs = [
        SimpleNamespace(env_id="FO-v0", algo="ddpg", machine=here),
        SimpleNamespace(env_id="FO-v0", algo="ddpg", machine=other),  # one seed elsewhere
        SimpleNamespace(env_id="MR-v0", algo="ddpg", machine=here),
        SimpleNamespace(env_id="MR-v0", algo="iddpg", machine={"cpu": "old store"}),
    ]
    rows = row_reproducibility(runs, cpu_key(here))
    assert rows == {("FO-v0", "ddpg"): "CI", ("MR-v0", "ddpg"): "bitwise", ("MR-v0", "iddpg"): "CI"}
    lines = reproducibility_lines(runs, here)
    assert any("no CPU record" in x for x in lines)
    assert any(x.endswith("MR-v0 ddpg") and "bitwise" in x for x in lines)
    # another torch version is another record too
    assert cpu_key({**here, "torch": "0.0"}) != cpu_key(here)


def test_the_starts_command_prints_stored_states_or_the_draw(tmp_path, capsys):
    from switched_marl.cli import main

    assert main(["starts", "FO-v0"]) == 0
    out = capsys.readouterr().out
    assert "FO-v0: 8 states by a Latin hypercube" in out and out.count("J* ") == N_STARTS
    card = tmp_path / "FO-v0.toml"
    shutil.copy(load_system("FO-v0").card_path, card)
    assert main(["starts", str(card)]) == 0
    assert "no start states stored (use --write)" in capsys.readouterr().out
    assert main(["starts", "NOPE-v0"]) == 1
    assert "error:" in capsys.readouterr().out
