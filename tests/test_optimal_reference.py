"""Trusted J* (issue 21): MIQP cross-checks, incumbents, cards by path, the optimal CLI."""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from switched_marl.catalogue import card_path, env_ids, load_system
from switched_marl.optimal.cli import main as optimal_main
from switched_marl.optimal.incumbent import Incumbents, check_run, improve, runs
from switched_marl.optimal.miqp import solve_miqp
from switched_marl.optimal.model import box_exit_cost, search_box
from switched_marl.optimal.search import solve_discrete
from switched_marl.optimal.store import as_card, load_trajectory, replay_controls
from switched_marl.systems import load_card
from switched_marl.systems.card import parse_card

# the fast subset (`pytest -m "not slow"`) leaves this module out: it solves the reference optimum of catalogue cards
pytestmark = pytest.mark.slow

NEW = Path(__file__).parent / "cards" / "NEW-v0.toml"
#: the suite's DDPG on NEW-v0 after 300 episodes (issue 21): it beat the old reference
DDPG_ON_NEW = 21.550


def _short(source: str | Path, tf: float, **fields: object) -> object:
    """The card ``source`` (id or path) cut to horizon ``tf`` (and other fields replaced)."""
    path = Path(source) if str(source).endswith(".toml") else card_path(str(source))
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    data.update(tf=tf, **fields)
    return parse_card(data, path)


@pytest.mark.parametrize(("source", "tf"), [("MR-v0", 0.2), ("GRID-3-v0", 0.1), ("FO-v0", 0.3)])
def test_miqp_and_branch_and_bound_agree(source: str, tf: float) -> None:
    """Short horizons: SCIP's MIQP and the custom search certify the same J* (1e-6)."""
    system = _short(source, tf)
    bnb = solve_discrete(system, time_limit=60.0)
    mi = solve_miqp(system, time_limit=60.0)
    assert bnb.status == "optimal" and mi.status == "optimal"
    assert abs(mi.J_upper - bnb.J_upper) <= 1e-6 * bnb.J_upper
    # each one's certified bound lies below the other's solution
    assert mi.J_lower <= bnb.J_upper * (1 + 1e-9)
    assert bnb.J_lower <= mi.J_upper * (1 + 1e-9)


def test_search_box_is_justified_on_every_card() -> None:
    """Leaving the search box costs more than the zero control: the box cannot hide J*."""
    for env_id in env_ids():
        system = load_system(env_id)
        assert box_exit_cost(system) > system.zero_control_cost(), env_id
        lo, hi = search_box(system)
        assert np.all(lo < system.domain_low) and np.all(hi > system.domain_high)


def test_new_card_by_path_beats_every_learner() -> None:
    """The issue's card, loaded by path: its stored reference replays and beats the DDPG run
    that beat the old reference; an upper bound states its lower bound and provenance."""
    system = as_card(NEW)
    ref = system.reference
    assert system.id == "NEW-v0" and ref["status"] in ("optimal", "upper_bound")
    assert replay_controls(NEW) == pytest.approx(ref["J_star"], rel=1e-8)
    assert ref["J_star"] < DDPG_ON_NEW
    assert ref["lower_bound"] <= ref["J_star"]
    assert ref["box_exit_bound"] > ref["J_zero"]
    if ref["status"] != "optimal":
        assert "UPPER BOUND" in ref["note"] and ref["incumbent_source"]
        assert ref["certified_by"] == "none"
    traj = load_trajectory(NEW)
    names = [system.region_names[q] for q in traj["region"]]
    assert runs(names) == ref["mode_sequence"]


def test_joint_switch_moves_escape_the_old_reference() -> None:
    """From the sequence of the old NEW-v0 reference (21.664, where the branch and bound's
    single-switch moves had stopped), the incumbent search finds a trajectory below the
    learner's 21.550."""
    system = load_card(NEW)
    N = system.horizon
    old = np.array([0] * 4 + [1] * 16 + [2] * 37 + [3] * (N - 57))
    inc = Incumbents(system)
    assert inc.evaluate(old, "old reference") == pytest.approx(21.66383813, rel=1e-6)
    improve(inc, 60.0)
    assert inc.J < DDPG_ON_NEW
    assert inc.source.startswith("old reference + ")


def test_check_run_flags_a_run_that_beats_the_card() -> None:
    """A run whose polished sequence beats J* is noticed, replayed, and explained; one that
    cannot beat the certified optimum is not flagged."""
    base = _short("MRSC-v0", 0.6, dt=0.1, x0=[-2.3, -2.1])
    true = solve_discrete(base, time_limit=30.0)
    assert true.status == "optimal"
    data = dict(base.card)
    # a card whose J* is a loose upper bound (its own certified lower bound beside it)
    data["reference"] = {
        "status": "upper_bound",
        "J_star": 1.05 * true.J_upper,
        "lower_bound": true.J_lower,
    }
    loose = parse_card(data)
    zero = np.zeros((loose.horizon, loose.control_dim))
    better = check_run(loose, zero, "DDPG seed 0 (store quick)", time_limit=5.0)
    assert better is not None
    assert better.J == pytest.approx(float(loose.rollout(better.u)["J"]), rel=1e-12)
    assert better.J < 1.05 * true.J_upper
    assert better.J >= true.J_lower * (1 - 1e-9)  # nothing beats the certified optimum
    msg = better.message("MRSC-v0")
    assert "DDPG seed 0" in msg and "--write" in msg
    data["reference"] = {"status": "optimal", "J_star": true.J_upper, "lower_bound": true.J_lower}
    assert check_run(parse_card(data), zero, "DDPG seed 0", time_limit=5.0) is None


def _tmp_card(tmp_path: Path, tf: float) -> Path:
    text = NEW.read_text(encoding="utf-8")
    text = re.sub(r"^tf = 2\.0$", f"tf = {tf}", text, count=1, flags=re.M)
    text = text[: text.index("\n[reference]\n")] + '\n[reference]\nstatus = "pending"\n'
    path = tmp_path / "mine" / "NEW-v0.toml"
    path.parent.mkdir()
    path.write_text(text, encoding="utf-8")
    return path


def test_cli_writes_reference_beside_a_path_card(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    path = _tmp_card(tmp_path, 0.1)
    assert optimal_main(["optimal", str(path)]) == 1
    assert "no reference optimum stored yet" in capsys.readouterr().out
    rc = optimal_main(
        ["optimal", str(path), "--write", "--time-limit", "20", "--out", str(tmp_path)]
    )
    assert rc == 0
    ref = load_card(path).reference
    assert ref["status"] == "optimal" and ref["certified_by"] == "branch and bound"
    assert ref["time_limit"] == 20.0 and ref["seconds"] > 0.0 and "clarabel" in ref["solver"]
    assert (path.parent / "reference" / "NEW-v0.npz").is_file()
    assert replay_controls(path) == pytest.approx(ref["J_star"], rel=1e-8)
    assert optimal_main(["optimal", str(path), "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "status: optimal" in out and "certified by: branch and bound" in out


def test_cli_time_limit_is_honoured_and_bad_input_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A 200-step 4-region card with a 2 s budget ends promptly with an honest status."""
    path = _tmp_card(tmp_path, 2.0)
    t0 = time.perf_counter()
    rc = optimal_main(
        ["optimal", str(path), "--write", "--time-limit", "2", "--out", str(tmp_path)]
    )
    assert rc == 0 and time.perf_counter() - t0 < 2.0 + 40.0
    ref = load_card(path).reference
    assert ref["time_limit"] == 2.0
    if ref["status"] != "optimal":
        assert "certified lower bound" in capsys.readouterr().out
    assert optimal_main(["optimal", str(tmp_path / "none.toml")]) == 1
    assert "none.toml: no such file" in capsys.readouterr().out
    bad = tmp_path / "BAD-v0.toml"
    bad.write_text(path.read_text(encoding="utf-8").replace("dt = 0.01", "dt = -1.0"))
    assert optimal_main(["optimal", str(bad)]) == 1
    assert "field 'dt'" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        optimal_main(["optimal", str(path), "--time-limit", "-1"])
    assert "positive finite number" in capsys.readouterr().err


def test_runs_beating_reference_notes_every_negative_gap() -> None:
    """The bench hook: a run below J* always gets a note; runs above it cost nothing."""
    from types import SimpleNamespace

    system = load_system("MRSC-v0")
    J_star = system.reference["J_star"]
    u = load_trajectory("MRSC-v0")["u"].tolist()

    def rec(final_J: float, controls: list | None) -> SimpleNamespace:
        extra = {"controls": controls} if controls is not None else {}
        return SimpleNamespace(
            env_id="MRSC-v0", status="ok", final_J=final_J, extra=extra,
            suite="quick", algo="ddpg", seed=3, id=7,
        )  # fmt: skip

    from switched_marl.optimal.incumbent import runs_beating_reference

    assert runs_beating_reference(system, [rec(J_star * 1.01, u)]) == []
    (note,) = runs_beating_reference(system, [rec(J_star * 0.99, u)], store="s.sqlite")
    assert "quick/ddpg seed 3 (run 7)" in note and "evaluation error" in note
    (note,) = runs_beating_reference(system, [rec(J_star * 0.99, None)])
    assert "not stored" in note and "--write" in note


def test_runs_below_reference_are_those_the_notes_explain() -> None:
    """The cheap test the leaderboard flags rows by picks the runs that get a note; runs of
    a card loaded by path are stored under the path, which the note's command names."""
    from types import SimpleNamespace

    from switched_marl.optimal.incumbent import runs_beating_reference, runs_below_reference

    system = load_system("MRSC-v0")
    J_star = system.reference["J_star"]

    def rec(final_J: float | None, env_id: str = "MRSC-v0", status: str = "ok") -> object:
        return SimpleNamespace(
            env_id=env_id, status=status, final_J=final_J, extra={},
            suite="s", algo="ddpg", seed=0, id=1,
        )  # fmt: skip

    records = [
        rec(J_star * 1.01),
        rec(J_star * 0.99),
        rec(None),
        rec(J_star * 0.5, status="failed"),
    ]
    assert runs_below_reference(records, J_star) == [records[1]]
    assert runs_below_reference(records, J_star, "other.toml") == []
    by_path = [rec(J_star * 0.99, env_id="my/MRSC-v0.toml")]
    assert runs_beating_reference(system, by_path) == []  # not stored under the card's id
    (note,) = runs_beating_reference(system, by_path, env_id="my/MRSC-v0.toml")
    assert "switched-marl optimal my/MRSC-v0.toml --write" in note
