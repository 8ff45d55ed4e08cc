"""Model-based references (zero, switching LQR, hybrid MPC): what they compute, that they
never read the card's reference, that MPC over the whole horizon is the certified optimum,
and how ``train`` / ``bench`` / the leaderboards treat them."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from switched_marl.algorithms.base import MODEL_BASED, algorithm_kind
from switched_marl.algorithms.baselines import (
    LQR,
    MPC,
    LQRConfig,
    MPCConfig,
    Zero,
    ZeroConfig,
    riccati_gains,
    run_model_based,
)
from switched_marl.algorithms.registry import get_algorithm, get_config_class
from switched_marl.catalogue import load_system

# MPC solves and full-horizon episodes: seconds each, so outside the fast subset
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]


def test_registered_with_their_kind_and_torch_free_configs() -> None:
    for name, cls, config in (
        ("zero", Zero, ZeroConfig),
        ("lqr", LQR, LQRConfig),
        ("mpc", MPC, MPCConfig),
    ):
        assert get_algorithm(name) is cls and get_config_class(name) is config
        assert cls.config_class is config and algorithm_kind(cls) == MODEL_BASED
    assert algorithm_kind(get_algorithm("ddpg")) == "learner"


@pytest.mark.parametrize(
    "field, value",
    [
        ("horizon", 0),
        ("horizon", 2.5),
        ("solver", "cplex"),
        ("time_limit", -1.0),
        ("terminal_cost", "x"),
        ("tighten", "sometimes"),
        ("plain_nodes", -1),
        ("plain_skip", 1.5),
        ("reuse_tail", "yes"),
    ],
)
def test_mpc_config_errors_name_field_and_value(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=re.escape(f"{field} must")) as err:
        MPCConfig(**{field: value})
    assert repr(value) in str(err.value)


def test_zero_is_the_zero_control_cost() -> None:
    for env in ("FO-v0", "MR-v0"):
        summary = run_model_based(env, "zero").summary
        assert summary["final"]["J"] == pytest.approx(
            load_system(env).zero_control_cost(), rel=1e-12
        )
        assert summary["episodes"] == 0 and summary["kind"] == MODEL_BASED
        assert summary["compute"]["steps"] == load_system(env).horizon


def test_riccati_gains_are_the_unconstrained_optimum_of_one_region() -> None:
    """On a one-region affine copy of MR-v0 (an added drift c, a terminal cost, a control
    box that never binds) the LQR feedback's cost equals the least-squares optimum over the
    stacked open-loop controls."""
    s = load_system("MR-v0")
    reg = dataclasses.replace(s.regions[1], c=np.array([0.5, -0.3]))
    one = dataclasses.replace(s, regions=(reg,), horizon=40, terminal_P=2.0 * np.eye(2))
    K, kff = riccati_gains(one)
    n, N, dt = 2, one.horizon, one.dt
    F, Bd, cd = np.eye(n) + dt * reg.A, dt * reg.B, dt * reg.c
    x, J_lqr = np.array(s.x0, float), 0.0
    for k in range(N):
        u = -K[0, k] @ x - kff[0, k]
        J_lqr += 0.5 * dt * (x @ reg.Q @ x + u @ reg.R @ u)
        x = F @ x + Bd @ u + cd
    J_lqr += 0.5 * x @ one.terminal_P @ x
    # x_k = Phi_k x0 + d_k + Gamma_k u, so J(u) = 1/2 |A u - b|^2
    blocks, rhs = [], []
    Gam, xk = np.zeros((n, N)), np.array(s.x0, float)
    for k in range(N + 1):
        weight = (
            np.sqrt(dt) * np.linalg.cholesky(reg.Q).T
            if k < N
            else np.linalg.cholesky(one.terminal_P).T
        )
        blocks.append(weight @ Gam)
        rhs.append(-weight @ xk)
        if k < N:
            Gam = F @ Gam
            Gam[:, k] += Bd[:, 0]
            xk = F @ xk + cd
    A = np.vstack([*blocks, np.sqrt(dt * reg.R[0, 0]) * np.eye(N)])
    b = np.concatenate([*rhs, np.zeros(N)])
    u_opt = np.linalg.lstsq(A, b, rcond=None)[0]
    assert J_lqr == pytest.approx(0.5 * float(np.sum((A @ u_opt - b) ** 2)), rel=1e-9)
    assert np.abs(u_opt).max() < s.u_high[0]  # the box does not bind


def test_lqr_beats_zero_control_within_the_control_box() -> None:
    for env in ("FO-v0", "MR-v0", "COULOMB-v0"):
        final = run_model_based(env, "lqr").summary["final"]
        assert final["J"] < final["J_zero"]
        u = np.array(run_model_based(env, "lqr").summary["final"]["controls"])
        s = load_system(env)
        assert np.all(u >= s.u_low - 1e-12) and np.all(u <= s.u_high + 1e-12)


def _card_without_reference(tmp_path: Path, env: str) -> Path:
    text = (REPO / "envs" / f"{env}.toml").read_text()
    head, sep, _ = text.partition("\n[reference]")
    assert sep, f"{env} has a [reference] table"
    path = tmp_path / f"{env}.toml"
    path.write_text(head + '\n[reference]\nstatus = "pending"\n')  # no J*, nothing else
    return path


@pytest.mark.parametrize("algo, overrides", [("zero", {}), ("lqr", {}), ("mpc", {"horizon": 5})])
def test_references_never_read_the_cards_reference(
    tmp_path: Path, algo: str, overrides: dict
) -> None:
    """The same controls and J on a card copy whose [reference] table is removed, and the
    controller's own system has no reference at all."""
    bare = _card_without_reference(tmp_path, "FO-v0")
    assert load_system(bare).reference == {"status": "pending"}
    with_ref = run_model_based("FO-v0", algo, overrides=overrides)
    without = run_model_based(str(bare), algo, overrides=overrides)
    assert with_ref.algorithm.system.reference == {}
    assert without.summary["final"]["controls"] == with_ref.summary["final"]["controls"]
    assert without.summary["final"]["J"] == with_ref.summary["final"]["J"]
    assert without.summary["final"]["J_star"] is None and with_ref.summary["final"]["J_star"]


def test_mpc_over_the_whole_horizon_reaches_fo_j_star_through_the_cli(tmp_path: Path) -> None:
    """``switched-marl train --algo mpc --env FO-v0 --set horizon=100 --episodes 1``."""
    from switched_marl.cli import main

    out = tmp_path / "run"
    argv = ["train", "--algo", "mpc", "--env", "FO-v0", "--set", "horizon=100"]
    assert main([*argv, "--episodes", "1", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    J_star = load_system("FO-v0").reference["J_star"]
    assert abs(summary["final"]["J"] - J_star) <= 1e-6 * J_star
    assert summary["episodes"] == 0 and summary["kind"] == MODEL_BASED
    assert (
        summary["compute"]["seconds_per_episode"] > 0 and "clarabel" in summary["compute"]["solver"]
    )
    curve = json.loads((out / "curve.json").read_text())
    assert [row["episode"] for row in curve] == [0]  # one evaluation, no learning curve


def test_mpc_over_the_whole_horizon_reaches_mr_j_star() -> None:
    """The closed loop's J is the card's certified J* (the solver's own certificate needs
    more than its time limit, so it is not asserted)."""
    result = run_model_based("MR-v0", "mpc", overrides={"horizon": 200})
    J_star = load_system("MR-v0").reference["J_star"]
    assert abs(result.summary["final"]["J"] - J_star) <= 1e-6 * J_star
    assert result.summary["agents"]["all"]["solves"] == 1  # then the plan's tail, reused


def test_a_short_horizon_mpc_is_no_better_than_the_optimum() -> None:
    """Every closed-loop trajectory is feasible, so J >= J* (to the card's tolerance)."""
    final = run_model_based("FO-v0", "mpc", overrides={"horizon": 10}).summary["final"]
    assert final["J"] >= final["J_star"] * (1 - 1e-9)


def _execute(spec: Any) -> Any:
    """The runner's executor: zero and lqr for real, the learners by test_bench's fixture."""
    from test_bench import fixture_execute

    from switched_marl.bench.execute import execute_run

    return execute_run(spec) if spec.algo in ("zero", "lqr") else fixture_execute(spec)


def test_bench_stores_references_with_their_compute_and_boards_show_them_apart(
    tmp_path: Path,
) -> None:
    """A suite of two learners (the test executor) and zero / lqr (run for real): the
    references' runs store their kind and compute; every board shows them in their own
    block and leaves them out of the probabilities of improvement and the aggregate."""
    from test_bench import write_suite

    from switched_marl.bench.export import export_csv, marl_eval_data
    from switched_marl.bench.leaderboard import build_leaderboard
    from switched_marl.bench.render import MB_TITLE, render
    from switched_marl.bench.report import write_report
    from switched_marl.bench.runner import run_specs
    from switched_marl.bench.store import ResultsStore
    from switched_marl.bench.suite import load_suite

    body = (
        'envs = ["FO-v0"]\nalgorithms = ["alpha", "ddpg", "zero", "lqr"]\nseeds = 2\n'
        "episodes = 20\neval_every = 10\n[algorithm.ddpg]\noverrides = { gain = 0.2 }\n"
    )
    suite_path = write_suite(tmp_path, "mb", body)
    suite = load_suite(suite_path, algorithms=("alpha", "ddpg", "zero", "lqr"))
    path = tmp_path / "mb.sqlite"
    with ResultsStore(path) as store:
        run_specs(suite.runs(), store, executor=_execute, workers=1, progress=False,
                  fresh_process_per_run=False)  # fmt: skip
        runs = store.runs()
        board = build_leaderboard(store, suite_path, reps=200)
        html = write_report(store, suite_path, tmp_path / "site", reps=50, curve_reps=20)
        exported = list(csv.DictReader(io.StringIO(export_csv(store))))
        marl_eval = marl_eval_data(store, str(suite_path))["switched_marl"]["FO-v0"]
    kinds = {row["algo"]: row["kind"] for row in exported}
    assert kinds == {"alpha": "learner", "ddpg": "learner", "zero": MODEL_BASED, "lqr": MODEL_BASED}
    assert float(next(r for r in exported if r["algo"] == "lqr")["compute_s_per_step"]) > 0
    assert sorted(marl_eval) == ["alpha", "ddpg"]  # references are not learners
    assert len(marl_eval["alpha"]["run_0"]) == 3 + 1  # episodes 0, 10, 20 and the final
    zero_runs = [r for r in runs if r.algo == "zero"]
    assert len(zero_runs) == 2 and all(r.status == "ok" for r in zero_runs)
    assert zero_runs[0].extra["kind"] == MODEL_BASED and zero_runs[0].curve == [
        (0, zero_runs[0].final_J)
    ]
    assert zero_runs[0].extra["compute"]["seconds_per_step"] > 0
    (fo,) = board.sections
    assert [r.label for r in fo.rows][:2] == ["alpha", "ddpg"]
    assert [r.label for r in fo.model_based] == ["zero", "lqr"]
    zero = fo.model_based[0]
    assert zero.kind == MODEL_BASED and zero.J_mean == pytest.approx(fo.J_zero, rel=1e-12)
    assert zero.compute_s_per_step > 0 and zero.poi is None
    assert [a.algo for a in board.aggregate] == ["alpha", "ddpg"]
    for fmt in ("table", "md", "latex"):
        text = render(board, fmt)
        assert MB_TITLE in text and "compute s/step" in text
    md = render(board, "md")
    assert md.index("| alpha |") < md.index(MB_TITLE) < md.index("| lqr |")
    csv_rows = list(csv.reader(io.StringIO(render(board, "csv"))))
    header = csv_rows[0]
    lqr = next(r for r in csv_rows if r[2] == "lqr")
    assert lqr[header.index("kind")] == MODEL_BASED
    assert float(lqr[header.index("compute_s_per_step")]) > 0
    assert all(len(r) == len(header) for r in csv_rows)
    # the HTML report: the references in their own table, with their compute columns
    page = html.read_text("utf-8").split('<table class="model-based">')
    assert len(page) == 2 and '<th scope="col">compute s/step</th>' in page[1].split("</table>")[0]
    assert '<td class="name">lqr</td>' in page[1] and '<td class="name">lqr</td>' not in page[0]


def test_both_window_solvers_give_the_same_closed_loop() -> None:
    """SCIP on the convex-hull MIQP and the branch and bound find the same window optima,
    so the closed loops (controls re-solved on the same mode sequences) coincide."""
    runs = {
        solver: run_model_based("FO-v0", "mpc", overrides={"horizon": 5, "solver": solver})
        for solver in ("miqp", "bnb")
    }
    assert runs["miqp"].summary["final"]["J"] == pytest.approx(
        runs["bnb"].summary["final"]["J"], rel=1e-9
    )
    assert "SCIP" in runs["miqp"].summary["compute"]["solver"]
    assert runs["miqp"].summary["agents"]["all"]["uncertified_solves"] == 0


def test_a_reference_refuses_to_be_trained_by_the_loop() -> None:
    with pytest.raises(TypeError, match="run_model_based"):
        Zero(load_system("FO-v0"), ZeroConfig()).exploration_policy(None)


def test_reference_lqr_seed_is_the_lqr_baselines_closed_loop() -> None:
    """The switching-LQR controls that seed the reference search
    (``switched_marl.optimal.lqr.lqr_controls``) are the LQR baseline's episode: the
    same controls (to float32 rounding) and the same J in the simulator."""
    from switched_marl.optimal.lqr import lqr_controls

    for env in ("MR-v0", "GRID-3-v0"):
        s = load_system(env)
        final = run_model_based(env, "lqr").summary["final"]
        u = lqr_controls(s)
        assert np.allclose(u, np.array(final["controls"]).reshape(u.shape), atol=1e-4)
        assert float(s.rollout(u)["J"]) == pytest.approx(final["J"], rel=1e-4)


def _closed_loop(env: str, config: MPCConfig, steps: int) -> tuple[np.ndarray, MPC]:
    """The first ``steps`` controls of the MPC closed loop (float64 simulator)."""
    s = load_system(env)
    mpc, sim = MPC(s, config), s.simulator("numpy")
    x, out = np.array(s.x0, float)[None], []
    for k in range(steps):
        u = sim.clip(mpc.control(x[0], k, int(sim.region(x)[0]))[None])
        x, _, _ = sim.step(x, u)
        out.append(u[0])
    return np.array(out), mpc


def test_every_window_relaxation_gives_the_same_closed_loop() -> None:
    """tighten = auto, always and never certify the same window optima, so the closed
    loops coincide; auto's plain trees are counted (here they certify every window)."""
    loops = {
        mode: _closed_loop("YOYO-v0", MPCConfig(horizon=10, tighten=mode), 8)
        for mode in ("always", "never", "auto")
    }
    for mode in ("never", "auto"):
        assert np.allclose(loops[mode][0], loops["always"][0], rtol=0, atol=1e-9)
    stats = loops["auto"][1].agent_stats()["all"]
    assert stats["plain_tree_solves"] + stats["plain_tree_failures"] >= 1
    assert stats["plain_tree_solves"] + stats["plain_tree_failures"] <= stats["solves"]
    assert loops["always"][1].agent_stats()["all"]["plain_tree_solves"] == 0
    assert "plain tree of 10 nodes" in loops["auto"][1].solver
