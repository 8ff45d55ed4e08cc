"""The board's cross-card statistics against small cases computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("rliable")

from switched_marl.bench.board_stats import (
    CardReference,
    board_stats,
    family_of,
    stats_markdown,
)

# card A: J* = 2, J_zero = 10 (score = (10 - J) / 8); card B: J* = 1 (best known), J_zero = 5
REFS = {"A": CardReference(2.0, 10.0, True), "B": CardReference(1.0, 5.0, False)}


def records(algo: str, a: list[float], b: list[float]) -> list[tuple[str, str, int, float]]:
    return [("A", algo, s, j) for s, j in enumerate(a)] + [
        ("B", algo, s, j) for s, j in enumerate(b)
    ]


def test_scores_and_the_floor_by_hand():
    ref = REFS["A"]
    assert ref.gap(3.0) == pytest.approx(0.5) and ref.score(6.0) == pytest.approx(0.5)
    # the floor: score -1 at J = J_zero + (J_zero - J*) = 18; a divergence counts there
    assert ref.score(math.inf) == ref.score(100.0) == -1.0 and ref.gap(math.inf) == 8.0
    with pytest.raises(ValueError, match="J_zero"):
        CardReference(2.0, 1.0, True)


def test_per_card_iqm_gap_and_the_upper_bound_mark():
    # gaps on A: 0, 0.5, 1, 1.5 -> IQM = mean of the middle two = 0.75
    st = board_stats(records("ddpg", [2.0, 3.0, 4.0, 5.0], [1.0, 1.0, 1.0, 1.0]), REFS, reps=200)
    row = st.per_card[("A", "ddpg")]
    assert row["iqm"] == pytest.approx(0.75) and row["n"] == 4 and row["certified"]
    assert row["ci"][0] <= 0.75 <= row["ci"][1]
    assert st.per_card[("B", "ddpg")]["certified"] is False
    assert any("upper bound" in n and "B" in n for n in st.notes)
    assert "B (upper bound: gap to best known)" in stats_markdown(st)


def test_cross_card_iqm_of_normalised_scores():
    # A scores (10 - J) / 8: J = 2, 6, 10, 10 -> 1, 0.5, 0, 0; B scores (5 - J) / 4:
    # J = 1, 3, 5, 5 -> 1, 0.5, 0, 0. Eight entries, IQM = mean of the middle four
    # (sorted 0, 0, 0, 0, 0.5, 0.5, 1, 1 -> 0, 0, 0.5, 0.5) = 0.25
    st = board_stats(records("smaddpg", [2, 6, 10, 10], [1, 3, 5, 5]), REFS, reps=200)
    agg = st.aggregate["smaddpg"]
    assert agg["iqm"] == pytest.approx(0.25) and agg["seeds"] == 4
    lo, hi = agg["ci"]
    assert 0.0 <= lo <= 0.25 <= hi <= 1.0
    # performance profile: fraction of the 8 runs with score > tau
    prof = st.profiles["smaddpg"]
    at = dict(zip(np.round(prof["tau"], 2), prof["fraction"], strict=True))
    assert at[0.0] == pytest.approx(4 / 8) and at[0.5] == pytest.approx(2 / 8)
    assert at[1.0] == pytest.approx(0.0)


def test_probability_of_improvement_within_and_across_families():
    # on A only: x's scores (1, 0.5) against y's (0.75, 0): pairs x > y: 1>0.75, 1>0,
    # 0.5>0, 0.5<0.75 -> 3 of 4 = 0.75
    refs = {"A": REFS["A"]}
    recs = [("A", "smaddpg", 0, 2.0), ("A", "smaddpg", 1, 6.0)]
    recs += [("A", "ddpg", 0, 4.0), ("A", "ddpg", 1, 10.0), ("A", "mpc", 0, 2.0)]
    recs += [("A", "mpc", 1, 2.0)]
    st = board_stats(recs, refs, reps=200)
    assert st.poi[("smaddpg", "ddpg")]["p"] == pytest.approx(0.75)
    assert st.poi[("ddpg", "smaddpg")]["p"] == pytest.approx(0.25)
    assert st.poi[("smaddpg", "ddpg")]["within_family"] is True
    # ties count half: mpc's (1, 1) against smaddpg's (1, 0.5): 0.5 + 1 + 0.5 + 1 = 3 of 4
    assert st.poi[("mpc", "smaddpg")]["p"] == pytest.approx(0.75)
    assert st.poi[("mpc", "smaddpg")]["within_family"] is False
    assert family_of("smaddpg") == ("DDPG", "switched") and family_of("my.mod:X")[1] == "plug-in"


def test_an_algorithm_counts_only_seeds_it_has_on_every_card_and_a_missing_card_is_noted():
    recs = records("ddpg", [2, 3, 4], [1, 1])  # seed 2 only on A
    recs += [("A", "iddpg", 0, 2.0)]  # no run on B
    st = board_stats(recs, REFS, reps=100)
    assert st.aggregate["ddpg"]["seeds"] == 2 and "iddpg" not in st.aggregate
    assert any("iddpg" in n and "B" in n for n in st.notes)
    assert any("1 runs left out" in n for n in st.notes)
    with pytest.raises(ValueError, match="card 'C'"):
        board_stats([("C", "ddpg", 0, 1.0)], REFS)


def test_a_divergence_is_finite_and_worst():
    st = board_stats(records("ddpg", [2, 2, 2, math.inf], [1, 1, 1, 1]), REFS, reps=100)
    assert math.isfinite(st.aggregate["ddpg"]["iqm"]) and st.aggregate["ddpg"]["iqm"] == 1.0


def test_the_budget_check_reads_the_best_learners_curves():
    from types import SimpleNamespace

    from switched_marl.bench.board_stats import flattening

    def run(algo, seed, curve, env="A"):
        return SimpleNamespace(
            env_id=env, algo=algo, seed=seed, status="ok", final_J=curve[-1][1], curve=curve
        )

    eps = (800, 850, 900, 950, 1000)
    flat = [(e, 10.0) for e in eps]  # no change at all
    falling = [(e, 10.0 + (1000 - e) / 50) for e in eps]  # 14, 13, 12, 11, 10: still learning
    worse = [(e, 30.0 - (1000 - e) / 10) for e in eps]  # the worst learner: not checked
    runs = [run("ddpg", s, flat) for s in range(3)] + [run("smaddpg", s, falling) for s in range(3)]
    runs += [run("iddpg", s, worse) for s in range(3)] + [run("mpc", 0, falling)]
    out = flattening(runs)["A"]
    assert set(out["learners"]) == {"ddpg", "smaddpg"}  # the two best; mpc never learns
    assert out["learners"]["ddpg"]["change"] == 0.0 and out["learners"]["ddpg"]["flat"]
    # mean of 14, 13, 12, 11 = 12.5 against 10: a change of 25 % of itself
    assert out["learners"]["smaddpg"]["change"] == pytest.approx(0.25)
    assert out["pass"] is False
    assert flattening([run("ddpg", 0, flat)])["A"]["pass"] is True


def test_the_budget_check_prints_per_card_and_learner():
    from types import SimpleNamespace

    from switched_marl.bench.board_stats import flattening, flattening_markdown

    eps = (800, 850, 900, 950, 1000)
    runs = [
        SimpleNamespace(
            env_id="A", algo=a, seed=s, status="ok", final_J=j, curve=[(e, j) for e in eps]
        )
        for a, j in (("ddpg", 10.0), ("td3", 12.0))
        for s in range(3)
    ]
    runs += [SimpleNamespace(env_id="A", algo="sac", seed=0, status="ok", final_J=11.0,
                             curve=[(e, 11.0 + (1000 - e) / 50) for e in eps])]  # fmt: skip
    text = flattening_markdown(flattening(runs))
    rows = [line for line in text.splitlines() if line.startswith("| A |")]
    # the two best by final IQM: ddpg (flat) and sac (mean 13.5 against 11: 22.73 %): fails
    assert [r.split("|")[2].strip() for r in rows] == ["ddpg", "sac"]
    assert rows[0].rstrip().endswith("| 0.00 % | no |")
    assert "| 22.73 % | no |" in rows[1]
    assert flattening_markdown({}) == ""
