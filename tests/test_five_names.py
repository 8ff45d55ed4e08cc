"""The five names (zero, lqr, mpc, ppo, smappo) train and bench on the catalogue, with the
smoke settings of ``benchmarks/perf/five_names_smoke.py`` (whose committed output lists
every card x algorithm). In CI: zero on all 14 cards through ``train`` and ``bench``,
lqr on all 14 through ``train``; the rest through ``train`` on a 1-D card and a 2-D card
of 8 regions and through ``bench`` on the 1-D card (the whole product is minutes)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from perf_scripts import load_perf_script

from switched_marl.catalogue import env_ids, load_system

pytestmark = [pytest.mark.filterwarnings("ignore::UserWarning"), pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
CATALOGUE = env_ids()
#: the cards mpc, ppo and smappo run on in CI (1-D, and 2-D with 8 regions)
SUBSET = ["FO-v0", "GRID-2-v0"]


SMOKE = load_perf_script("five_names_smoke")


def test_the_catalogue_has_the_fourteen_cards() -> None:
    assert len(CATALOGUE) == 14 and {"FO-v0", "YOYO-v0", "GRID-8-v0"} <= set(CATALOGUE)


@pytest.mark.parametrize("env_id", CATALOGUE)
def test_references_train_on_every_card(env_id: str) -> None:
    """zero's J is the card's zero-control cost, lqr's a finite J, both completed."""
    zero = SMOKE.train_one(env_id, "zero")
    lqr = SMOKE.train_one(env_id, "lqr")
    assert zero["status"] == lqr["status"] == "completed"
    assert zero["J"] == pytest.approx(load_system(env_id).zero_control_cost(), rel=1e-9)
    assert np.isfinite(lqr["J"]) and lqr["J"] > 0


@pytest.mark.parametrize("algo", ["mpc", "ppo", "smappo"])
@pytest.mark.parametrize("env_id", SUBSET)
def test_learners_and_mpc_train(env_id: str, algo: str) -> None:
    run = SMOKE.train_one(env_id, algo)
    assert run["status"] == "completed" and np.isfinite(run["J"]) and run["J"] > 0
    if algo == "mpc":  # every closed loop is feasible, so no better than the optimum
        J_star = load_system(env_id).reference["J_star"]
        assert run["J"] >= J_star * (1 - 1e-9)


def test_bench_runs_zero_on_every_card() -> None:
    """A one-seed suite of zero x the catalogue through the runner and a results store:
    every run ok, its J the card's zero-control cost."""
    runs = SMOKE.bench_all(CATALOGUE, ["zero"])
    assert sorted(r["env"] for r in runs) == sorted(CATALOGUE)
    assert {r["status"] for r in runs} == {"ok"}, [r for r in runs if r["status"] != "ok"]
    for r in runs:
        assert r["J"] == pytest.approx(load_system(r["env"]).zero_control_cost(), rel=1e-9)


def test_bench_runs_the_other_four_on_fo() -> None:
    """lqr, mpc, ppo and smappo on FO-v0 through the runner (a bench run also scores the
    card's 8 start states: 9 MPC episodes): every run ok, and the deterministic
    references' J is the train path's."""
    runs = SMOKE.bench_all(["FO-v0"], ["lqr", "mpc", "ppo", "smappo"])
    assert len(runs) == 4
    assert {r["status"] for r in runs} == {"ok"}, [r for r in runs if r["status"] != "ok"]
    lqr = next(r for r in runs if (r["env"], r["algo"]) == ("FO-v0", "lqr"))
    assert lqr["J"] == pytest.approx(SMOKE.train_one("FO-v0", "lqr")["J"], rel=1e-9)


def test_suite_text_carries_the_smoke_settings() -> None:
    import tomllib

    text = SMOKE.suite_text(["FO-v0"], SMOKE.ALGOS)
    data = tomllib.loads(text)
    assert data["algorithms"] == SMOKE.ALGOS and data["episodes"] == SMOKE.EPISODES
    assert data["algorithm"]["mpc"]["overrides"]["horizon"] == 1  # the bench path's
    assert "zero" not in data.get("algorithm", {})  # nothing to override


def test_committed_output_lists_every_card_and_name() -> None:
    """The committed run of the script: every (card, algorithm) through both paths."""
    record = json.loads(
        (ROOT / "benchmarks" / "results" / "baselines" / "five_names_smoke.json").read_text()
    )
    pairs = {(r["env"], r["algo"], r["path"]) for r in record["runs"]}
    want = {(e, a, p) for e in CATALOGUE for a in SMOKE.ALGOS for p in ("train", "bench")}
    assert pairs == want
    assert {r["status"] for r in record["runs"]} <= {"ok", "completed"}


def test_a_one_step_window_is_the_exact_box_qp() -> None:
    """Windows of one step (H = 1, or the last step of an episode off the plan) are solved
    as the bounded least-squares problem of their one mode: without a terminal cost that
    is zero control (R > 0); with one (COULOMB-v0) the least of the window's cost over a
    fine grid of the control box, to the grid's resolution."""
    from switched_marl.algorithms.baselines import MPC, MPCConfig, run_model_based

    fo = run_model_based("FO-v0", "mpc", overrides={"horizon": 1}).summary["final"]
    assert fo["J"] == pytest.approx(load_system("FO-v0").zero_control_cost(), rel=1e-12)
    s = load_system("COULOMB-v0")
    mpc = MPC(s, MPCConfig(horizon=1))
    x, k = np.array([0.7, -0.4]), s.horizon - 1
    u = mpc.control(x, k, int(s.region_of(x[None])[0]))
    grid = np.linspace(s.u_low[0], s.u_high[0], 2001)[:, None]
    last = mpc._window(x, k)
    costs = [float(last.rollout(g[None])["J"]) for g in grid]
    best = grid[int(np.argmin(costs))]
    assert abs(u[0] - best[0]) <= (grid[1, 0] - grid[0, 0])
    assert float(last.rollout(u[None])["J"]) <= min(costs) + 1e-12
