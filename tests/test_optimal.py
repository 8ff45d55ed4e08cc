"""Reference optimum: recomputation of the fast cases, paper numbers, replay of every card."""

from __future__ import annotations

import numpy as np
import pytest
from optimal_helpers import brute_force

from switched_marl.catalogue import env_ids, load_system
from switched_marl.optimal.continuous import continuous_one_switch
from switched_marl.optimal.qp import box_exit_cost, search_box
from switched_marl.optimal.scores import normalized_score, optimality_gap
from switched_marl.optimal.search import solve_discrete
from switched_marl.optimal.store import load_trajectory, replay_controls

COMPUTED = [e for e in env_ids() if load_system(e).reference.get("status", "pending") != "pending"]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("env_id", "tau", "J"), [("EX1-v0", "0.4694", "1.0209"), ("FO-v0", "0.3132", "6.5274")]
)
def test_paper_numbers(env_id: str, tau: str, J: str) -> None:
    cont = continuous_one_switch(load_system(env_id))
    assert f"{cont.tau:.4f}" == tau
    assert f"{cont.J:.4f}" == J


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["FO-v0", "EX1-v0", "MR-v0"])
def test_recompute_fast_cases(env_id: str) -> None:
    system = load_system(env_id)
    ref = system.reference
    opt = solve_discrete(system, time_limit=120.0)
    assert opt.status == "optimal"
    assert opt.J_upper == pytest.approx(ref["J_infimum"], rel=1e-9)
    assert opt.J_lower <= ref["J_star"] <= opt.J_upper * (1 + 1e-6)
    # the search box is justified: leaving it costs more than the optimum
    assert opt.exit_cost == pytest.approx(ref["box_exit_bound"], rel=1e-12)
    assert opt.exit_cost > opt.J_upper
    assert ref["status"] == "optimal"


@pytest.mark.parametrize("env_id", ["FO-v0", "EX1-v0", "MR-v0", "YOYO-v0"])
def test_box_exit_cost_bounds_trajectories_that_leave(env_id: str) -> None:
    system = load_system(env_id)
    bound = box_exit_cost(system)
    lo, hi = search_box(system)
    rng = np.random.default_rng(0)
    N, m = system.horizon, system.control_dim
    left = 0
    for scale in (1.0, 1e3):  # random controls, and bang-bang ones (clipped)
        for _ in range(20):
            u = np.clip(scale * rng.standard_normal((N, m)), system.u_low, system.u_high)
            roll = system.rollout(u)
            if np.any((roll["x"][1:] < lo) | (roll["x"][1:] > hi)):
                left += 1
                assert roll["J"] >= bound
    if bound == np.inf:
        assert left == 0


@pytest.mark.parametrize("env_id", COMPUTED)
def test_replay_matches_stored_optimum(env_id: str) -> None:
    ref = load_system(env_id).reference
    assert replay_controls(env_id) == pytest.approx(ref["J_star"], rel=1e-8)
    traj = load_trajectory(env_id)
    names = load_system(env_id).region_names
    seq = [name for name, n in ref["mode_sequence"] for _ in range(n)]
    assert [names[q] for q in traj["region"]] == seq
    assert ref["lower_bound"] <= ref["J_star"] < ref["J_zero"]
    # the state-domain restriction is stated, and the bound is the unrestricted one
    assert "searched in the box" in ref["method"]
    assert ref["lower_bound"] <= min(ref["lower_bound_in_box"], ref["box_exit_bound"]) + 1e-12
    if ref["status"] == "optimal":
        assert ref["box_exit_bound"] > ref["J_infimum"]
    if ref["status"] != "optimal":
        assert "UPPER BOUND" in ref["note"]


def test_scores() -> None:
    assert optimality_gap(2.0, 1.0) == 1.0
    assert normalized_score(1.0, 3.0, 1.0) == 1.0
    assert normalized_score(3.0, 3.0, 1.0) == 0.0
    with pytest.raises(ValueError, match="J_star > 0"):
        optimality_gap(1.0, 0.0)
    with pytest.raises(ValueError, match="J_zero > J_star"):
        normalized_score(1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="finite"):
        optimality_gap(np.nan, 1.0)


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["MR-v0"])
def test_reachable_polygons_contain_cheap_rollouts(env_id: str) -> None:
    """Bound tightening is valid: rollouts with J <= J_max lie in their step's polygons."""
    from switched_marl.optimal.qp import modes_of
    from switched_marl.optimal.reach import reachable_polygons

    system = load_system(env_id)
    ref = system.reference
    rng = np.random.default_rng(1)
    N, m = system.horizon, system.control_dim
    base = load_trajectory(env_id)["u"] if "trajectory" in ref else np.zeros((N, m))
    rolls = []
    for scale in (0.0, 0.3, 1.0, 3.0):
        for _ in range(3):
            u = np.clip(base + scale * rng.standard_normal((N, m)), system.u_low, system.u_high)
            rolls.append(system.rollout(u))
    J_max = float(np.median([r["J"] for r in rolls]))
    reach = reachable_polygons(system, J_max=J_max)
    modes = modes_of(system)
    dirs = np.array([[np.cos(t), np.sin(t)] for t in np.linspace(0, 2 * np.pi, 24)])
    checked = 0
    for roll in rolls:
        if roll["J"] > J_max:
            continue
        for k in range(N):
            i = next(j for j, md in enumerate(modes) if md.region == roll["region"][k])
            assert reach.active(k, i)
            # x_k lies in the polygon: below its support in every direction
            sup = (reach.polys[k][i] @ dirs.T).max(axis=0)
            assert np.all(dirs @ roll["x"][k] <= sup + 1e-7)
        checked += 1
    assert checked > 0


def _tiny_mr(x0: list[float]) -> object:
    """MRSC-v0 cut to 6 steps of dt = 0.1 from ``x0`` (brute force: 4^5 sequences)."""
    import tomllib

    from switched_marl.catalogue import card_path
    from switched_marl.systems.card import parse_card

    data = tomllib.loads(card_path("MRSC-v0").read_text(encoding="utf-8"))
    data.update(dt=0.1, tf=0.6, x0=x0)
    return parse_card(data)


@pytest.mark.slow
@pytest.mark.parametrize("x0", [[-2.1, -2.6], [-5.1, -4.6], [-2.3, -2.1]])
def test_tiny_system_matches_brute_force(x0: list[float]) -> None:
    """The certified optimum (cut sweeps included) equals the enumerated one, and the cuts
    and tightened polygons keep every sequence's optimum with J <= J_max."""
    from switched_marl.optimal.miqp import solve_miqp
    from switched_marl.optimal.search import tightened_relaxation

    system = _tiny_mr(x0)
    every = brute_force(system)
    best = min(r.J for r in every.values())
    opt = solve_discrete(system, time_limit=30.0)
    assert opt.status == "optimal"
    assert opt.J_upper == pytest.approx(best, rel=1e-7)
    assert opt.J_lower <= best * (1 + 1e-9)
    # the independent MIQP (SCIP) certifies the same optimum
    mi = solve_miqp(system, time_limit=30.0)
    assert mi.status == "optimal"
    assert mi.J_upper == pytest.approx(best, rel=1e-7)
    assert mi.J_lower <= best * (1 + 1e-9)
    assert abs(mi.J_upper - opt.J_upper) <= 1e-6 * best
    # bound tightening with a looser cap: every trajectory below the cap survives it
    J_max = 1.3 * best
    N, M = system.horizon, len(system.regions)
    lb, ub = np.zeros((N, M)), np.ones((N, M))
    q0 = int(system.region_of(np.asarray([system.x0]))[0])
    lb[0, q0], ub[0], ub[0, q0] = 1.0, 0.0, 1.0
    reach, hull, root, ub = tightened_relaxation(system, J_max, lb, ub, sweeps=2)
    assert hull is not None and root is not None
    assert root.lower <= best * (1 + 1e-9)
    dirs = np.array([[np.cos(t), np.sin(t)] for t in np.linspace(0, 2 * np.pi, 24)])
    kept = 0
    for tail, res in every.items():
        if res.J > J_max:
            continue
        seq = (q0, *tail)
        for k in range(N):
            assert reach.active(k, seq[k]) and hull.active[k, seq[k]] and ub[k, seq[k]] > 0
            sup = (reach.polys[k][seq[k]] @ dirs.T).max(axis=0)
            assert np.all(dirs @ res.x[k] <= sup + 1e-7)
            for g, v in reach.cuts[k]:
                assert g @ res.x[k] >= v - 1e-7
        kept += 1
    assert kept >= 1
    assert sum(len(c) for c in reach.cuts) > 0  # the sweeps did cut


@pytest.mark.slow
@pytest.mark.parametrize("tight", [False, True])
def test_inexact_relaxation_gives_a_valid_bound(tight: bool, monkeypatch) -> None:
    """A hull relaxation stopped short of convergence (Clarabel's MaxIterations, like the
    InsufficientProgress of YOYO-v0's nodes) still gives a lower bound, from its dual
    iterate made feasible: never above the best sequence of the node (brute force), and
    near the converged relaxation's value at the last iterations."""
    from switched_marl.optimal import hull, qp
    from switched_marl.optimal.reach import reachable_polygons

    system = _tiny_mr([-2.1, -2.6])
    every = brute_force(system)
    N, M = system.horizon, len(system.regions)
    reach = reachable_polygons(system, J_max=1.3 * min(r.J for r in every.values()))
    lb, ub = np.zeros((N, M)), np.ones((N, M))
    q0 = int(system.region_of(np.asarray([system.x0]))[0])
    ub[0], lb[0, q0], ub[0, q0] = 0.0, 1.0, 1.0
    lb_node, ub_node = lb.copy(), ub.copy()
    ub_node[2, q0] = 0.0  # a node: step 2 off the start mode
    best_root = min(r.J for r in every.values())
    best_node = min(r.J for t, r in every.items() if t[1] != q0)
    for lo_, hi_, best in ((lb, ub, best_root), (lb_node, ub_node, best_node)):
        exact = hull.HullRelaxation(system, reach if tight else None).solve(lo_, hi_)
        if not exact.ok:
            pytest.fail(f"the converged relaxation did not solve ({exact.status})")
        inexact = []
        for iters in range(2, 40):
            monkeypatch.setitem(qp.CLARABEL_SETTINGS, "max_iter", iters)
            res = hull.HullRelaxation(system, reach if tight else None).solve(lo_, hi_)
            if res.status in ("Solved", "AlmostSolved"):
                break
            assert res.ok, f"max_iter {iters}: {res.status} gave no bound"
            assert res.lower <= best * (1 + 1e-9), (iters, res.lower, best)
            inexact.append(res.lower)
        monkeypatch.setitem(qp.CLARABEL_SETTINGS, "max_iter", 400)
        assert len(inexact) >= 3
        assert exact.J - 0.1 * (1.0 + abs(exact.J)) <= inexact[-1] <= exact.J + 1e-6


@pytest.mark.slow
def test_inexact_transition_relaxation_gives_a_valid_bound(monkeypatch) -> None:
    """The transition relaxation stopped short of convergence still gives a lower bound
    (its dual iterate over the implied variable box): never above the best sequence of
    the node (brute force), and near the converged value at the last iterations."""
    from switched_marl.optimal import qp
    from switched_marl.optimal.transition import TransitionRelaxation

    system = _tiny_mr([-2.1, -2.6])
    every = brute_force(system)
    N, M = system.horizon, len(system.regions)
    lb, ub = np.zeros((N, M)), np.ones((N, M))
    q0 = int(system.region_of(np.asarray([system.x0]))[0])
    ub[0], lb[0, q0], ub[0, q0] = 0.0, 1.0, 1.0
    lb_node, ub_node = lb.copy(), ub.copy()
    ub_node[2, q0] = 0.0
    best_root = min(r.J for r in every.values())
    best_node = min(r.J for t, r in every.items() if t[1] != q0)
    for lo_, hi_, best in ((lb, ub, best_root), (lb_node, ub_node, best_node)):
        exact = TransitionRelaxation(system).solve(lo_, hi_)
        assert exact.ok, exact.status
        assert exact.lower <= best * (1 + 1e-9)
        inexact = []
        for iters in range(2, 40):
            monkeypatch.setitem(qp.CLARABEL_SETTINGS, "max_iter", iters)
            res = TransitionRelaxation(system).solve(lo_, hi_)
            if res.status in ("Solved", "AlmostSolved"):
                break
            if res.ok:
                assert res.lower <= best * (1 + 1e-9), (iters, res.lower, best)
                inexact.append(res.lower)
        monkeypatch.setitem(qp.CLARABEL_SETTINGS, "max_iter", 400)
        assert len(inexact) >= 3
        assert exact.J - 0.1 * (1.0 + abs(exact.J)) <= inexact[-1] <= exact.J + 1e-6
