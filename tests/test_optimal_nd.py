"""Certified J* beyond the plane (issue 46): template reachable sets, 3-D and 4-D cards."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from optimal_helpers import brute_force

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from switched_marl.optimal.miqp import solve_miqp
from switched_marl.optimal.model import modes_of
from switched_marl.optimal.search import solve_discrete, tightened_relaxation
from switched_marl.optimal.template import _certified_max, _PolyLP, reachable_templates
from switched_marl.optimal.transition import transition_root_bound
from switched_marl.systems.card import parse_card

# branch-and-bound certifications in 3-D and 4-D: seconds each, so outside the fast subset
pytestmark = pytest.mark.slow

CARDS = Path(__file__).parent / "cards"
MR3 = CARDS / "MR3-v0.toml"  # 3-D, three regions
QUAD4 = CARDS / "QUAD4-v0.toml"  # 4-D, four regions


def _short(path: Path, tf: float, **fields: object) -> object:
    """The card at ``path`` cut to horizon ``tf`` (and other fields replaced)."""
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    data.update(tf=tf, **fields)
    return parse_card(data, path)


def test_certified_support_and_emptiness() -> None:
    """The LP supports are upper bounds for any multipliers, exact at HiGHS's; an empty set
    is proved empty, a thin nonempty one is not."""
    A = np.array([[1.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
    b = np.array([1.0, 0.0, 0.0, 2.0])
    lo, hi = np.full(3, -10.0), np.full(3, 10.0)
    lp = _PolyLP(A, b, lo, hi)
    assert lp.max(np.array([1.0, 2.0, 1.0])) == pytest.approx(4.0, abs=1e-7)
    assert lp.max(np.array([0.0, 0.0, -1.0])) == pytest.approx(10.0, abs=1e-7)
    rng = np.random.default_rng(0)
    for _ in range(20):  # any w >= 0 bounds the maximum from above
        w = rng.uniform(0.0, 2.0, 4)
        assert _certified_max(np.array([1.0, 2.0, 1.0]), A, b, lo, hi, w) >= 4.0 - 1e-9
    empty = _PolyLP(np.vstack([A, [[1.0, 0.0, 0.0]]]), np.r_[b, -0.5], lo, hi)
    assert empty.max(np.array([1.0, 0.0, 0.0])) == -np.inf
    assert _PolyLP(A, np.r_[b[:3], -np.inf], lo, hi).max(np.ones(3)) == -np.inf
    thin = _PolyLP(np.vstack([A, [[-1.0, -1.0, 0.0]]]), np.r_[b, -1.0], lo, hi)
    assert thin.max(np.array([1.0, 0.0, 0.0])) == pytest.approx(1.0, abs=1e-7)


@pytest.mark.parametrize(("path", "tf"), [(MR3, 0.4), (QUAD4, 0.4)])
def test_templates_contain_cheap_rollouts(path: Path, tf: float) -> None:
    """Bound tightening is valid in 3-D and 4-D: rollouts with J <= J_max lie in every
    step's template polyhedron, in a mode it keeps active, inside that mode's box."""
    system = _short(path, tf)
    rng = np.random.default_rng(1)
    N, m = system.horizon, system.control_dim
    rolls = []
    for scale in (0.0, 0.5, 2.0, 10.0):
        for _ in range(4):
            u = np.clip(scale * rng.standard_normal((N, m)), system.u_low, system.u_high)
            rolls.append(system.rollout(u))
    J_max = float(np.median([r["J"] for r in rolls]))
    reach = reachable_templates(system, J_max=J_max)
    modes = modes_of(system)
    assert not reach.ok[1:].all()  # the cost ball or the cells removed some pairs
    checked = 0
    for roll in rolls:
        if roll["J"] > J_max:
            continue
        for k in range(N + 1):
            x = roll["x"][k]
            q = int(system.region_of(x[None])[0])
            i = next(j for j, md in enumerate(modes) if md.region == q)
            assert reach.active(k, i), (k, i)
            dirs, sup = reach.support_rows(k, i)
            assert np.all(dirs @ x <= sup + 1e-7), k
            lo, hi, _ = reach.mode_bounds(k, i)
            assert np.all(lo - 1e-7 <= x) and np.all(x <= hi + 1e-7)
        checked += 1
    assert checked > 0


def test_tiny_3d_system_matches_brute_force() -> None:
    """3-D, 6 steps: the branch and bound (template tightening and cut sweeps included),
    SCIP's MIQP and the enumeration of all 3^5 sequences give the same optimum, and the
    tightening keeps every sequence whose optimum is below its cap."""
    system = _short(MR3, 0.6, dt=0.1, x0=[-3.3, -1.0, 0.4])
    every = brute_force(system)
    best = min(r.J for r in every.values())
    opt = solve_discrete(system, time_limit=30.0, plain_share=0.0)  # the tightened tree only
    assert opt.status == "optimal"
    assert opt.J_upper == pytest.approx(best, rel=1e-7)
    plain = solve_discrete(system, time_limit=30.0, tighten=False)
    assert plain.status == "optimal"
    assert plain.J_upper == pytest.approx(best, rel=1e-7)
    assert opt.J_lower <= best * (1 + 1e-9)
    mi = solve_miqp(system, time_limit=30.0)
    assert mi.status == "optimal"
    assert abs(mi.J_upper - opt.J_upper) <= 1e-6 * best
    # SCIP given the tightened formulation (templates, exclusions) agrees too
    assert opt.tightening is not None
    reach, exclude, cap = opt.tightening
    tight = solve_miqp(system, time_limit=30.0, reach=reach, exclude=exclude, J_max=cap)
    assert tight.status == "optimal"
    assert abs(tight.J_upper - best) <= 1e-6 * best
    J_max = 1.3 * best
    N, M = system.horizon, len(system.regions)
    lb, ub = np.zeros((N, M)), np.ones((N, M))
    q0 = int(system.region_of(np.asarray([system.x0]))[0])
    lb[0, q0], ub[0], ub[0, q0] = 1.0, 0.0, 1.0
    reach, hull, root, ub = tightened_relaxation(system, J_max, lb, ub, sweeps=2)
    assert hull is not None and root is not None
    assert root.lower <= best * (1 + 1e-9)
    kept = 0
    for tail, res in every.items():
        if res.J > J_max:
            continue
        seq = (q0, *tail)
        for k in range(N):
            assert reach.active(k, seq[k]) and hull.active[k, seq[k]] and ub[k, seq[k]] > 0
            dirs, sup = reach.support_rows(k, seq[k])
            assert np.all(dirs @ res.x[k] <= sup + 1e-7)
            for g, v in reach.cuts[k]:
                assert g @ res.x[k] >= v - 1e-7
        kept += 1
    assert kept >= 1
    assert len(every) > kept  # the cap removed some sequences


@pytest.mark.parametrize(
    ("path", "tf", "fields"),
    [(MR3, 0.2, {}), (QUAD4, 0.6, {"dt": 0.1, "x0": [-0.3, 1.5, 1.0, -0.3]})],
)
def test_miqp_and_branch_and_bound_agree_in_3d_and_4d(path: Path, tf: float, fields) -> None:
    """Short horizons in 3-D and 4-D: SCIP's MIQP and the custom search agree to 1e-6
    (the 4-D instance at dt = 0.1: with dt = 0.01 SCIP's bound stalls 1e-3 short)."""
    system = _short(path, tf, **fields)
    bnb = solve_discrete(system, time_limit=60.0)
    mi = solve_miqp(system, time_limit=60.0)
    assert bnb.status == "optimal" and mi.status == "optimal"
    assert abs(mi.J_upper - bnb.J_upper) <= 1e-6 * bnb.J_upper
    assert mi.J_lower <= bnb.J_upper * (1 + 1e-9)
    assert bnb.J_lower <= mi.J_upper * (1 + 1e-9)


@pytest.mark.parametrize(
    ("path", "x0"), [(MR3, [-3.5, -2.0, 1.0]), (QUAD4, [-0.2, 1.5, 1.0, -0.3])]
)
def test_3d_and_4d_cards_are_certified(path: Path, x0: list[float]) -> None:
    """A 3-D and a 4-D card, cut to 30 steps from a start near a switching surface, are
    certified; the template tightening alone raises the root bound above the plain
    relaxation's."""
    system = _short(path, 0.3, x0=x0)
    opt = solve_discrete(system, time_limit=60.0)
    assert opt.status == "optimal", opt.log
    assert opt.J_lower <= opt.J_upper <= opt.J_lower * (1 + 1e-6)
    assert len(set(opt.sequence.tolist())) > 1  # the optimum switches
    plain = solve_discrete(system, time_limit=60.0, tighten=False, node_limit=0, relaxation="hull")
    tight = solve_discrete(
        system, time_limit=60.0, plain_share=0.0, node_limit=0, relaxation="hull"
    )
    assert plain.J_lower < tight.J_lower <= opt.J_upper * (1 + 1e-9)


@pytest.mark.parametrize(
    ("path", "x0"), [(MR3, [-3.3, -1.0, 0.4]), (QUAD4, [-0.3, 1.5, 1.0, -0.3])]
)
def test_transition_relaxation_bounds_the_optimum_above_the_hull(path: Path, x0) -> None:
    """6 steps of dt = 0.1: the transition relaxation's bound lies below the enumerated
    optimum and at or above the hull relaxation's root bound."""
    from switched_marl.optimal.hull import HullRelaxation

    system = _short(path, 0.6, dt=0.1, x0=x0)
    best = min(r.J for r in brute_force(system).values())
    tr = transition_root_bound(system)
    assert tr.ok, tr.status
    N, M = system.horizon, len(system.regions)
    lb, ub = np.zeros((N, M)), np.ones((N, M))
    q0 = int(system.region_of(np.asarray([system.x0]))[0])
    lb[0, q0], ub[0], ub[0, q0] = 1.0, 0.0, 1.0
    hull = HullRelaxation(system).solve(lb, ub)
    assert hull.lower - 1e-7 <= tr.lower <= best * (1 + 1e-9)


def _node_cases(system, rng: np.random.Generator, count: int) -> list:
    """Random node fixings (step 0 fixed by x0; some steps forced, some modes excluded)."""
    N, M = system.horizon, len(system.regions)
    q0 = int(system.region_of(np.asarray([system.x0]))[0])
    cases = []
    for _ in range(count):
        lb, ub = np.zeros((N, M)), np.ones((N, M))
        lb[0, q0], ub[0], ub[0, q0] = 1.0, 0.0, 1.0
        for k in rng.choice(np.arange(1, N), size=2, replace=False):
            if rng.random() < 0.5:
                i = int(rng.integers(M))
                ub[k], lb[k, i], ub[k, i] = 0.0, 1.0, 1.0
            else:
                ub[k, int(rng.integers(M))] = 0.0
        cases.append((lb, ub))
    return cases


@pytest.mark.parametrize(
    ("path", "x0"), [(MR3, [-3.3, -1.0, 0.4]), (QUAD4, [-0.3, 1.5, 1.0, -0.3])]
)
def test_transition_node_bounds_are_valid(path: Path, x0) -> None:
    """At random nodes (forced and excluded step-mode pairs), the transition relaxation's
    certified bound is at or above the hull's and never above the least cost of the
    enumerated sequences the node allows; infeasible only where none is allowed."""
    from switched_marl.optimal.hull import HullRelaxation
    from switched_marl.optimal.transition import TransitionRelaxation

    system = _short(path, 0.6, dt=0.1, x0=x0)
    every = brute_force(system)
    q0 = int(system.region_of(np.asarray([system.x0]))[0])
    hull, tr = HullRelaxation(system), TransitionRelaxation(system)
    checked = 0
    for lb, ub in _node_cases(system, np.random.default_rng(3), 12):
        allowed = [
            r.J
            for tail, r in every.items()
            if all(
                ub[k, q] > 0 and lb[k].sum() in (0.0, lb[k, q]) for k, q in enumerate((q0, *tail))
            )
        ]
        res = tr.solve(lb, ub)
        if not allowed:
            assert not res.ok or res.lower >= 0.0
            continue
        assert res.ok, res.status
        assert res.lower <= min(allowed) * (1 + 1e-9) + 1e-9
        h = hull.solve(lb, ub)
        assert h.ok and h.lower - 1e-7 * (1 + abs(h.lower)) <= res.lower
        checked += 1
    assert checked >= 6


def test_transition_tree_agrees_with_miqp_and_brute_force_in_3d() -> None:
    """3-D, 6 steps: the branch and bound on the transition relaxation alone (with the
    template sets), SCIP's MIQP and the enumeration agree to 1e-6."""
    system = _short(MR3, 0.6, dt=0.1, x0=[-3.3, -1.0, 0.4])
    best = min(r.J for r in brute_force(system).values())
    opt = solve_discrete(system, time_limit=60.0, plain_share=0.0, relaxation="transition")
    assert opt.status == "optimal", opt.log
    assert any("transition tree" in line for line in opt.log)
    assert abs(opt.J_upper - best) <= 1e-6 * best
    assert opt.J_lower <= best * (1 + 1e-9)
    mi = solve_miqp(system, time_limit=30.0)
    assert mi.status == "optimal"
    assert abs(mi.J_upper - opt.J_upper) <= 1e-6 * best


def test_transition_tree_agrees_with_miqp_in_3d_20_steps() -> None:
    """3-D, 20 steps of dt = 0.01: the transition tree and SCIP's MIQP agree to 1e-6."""
    system = _short(MR3, 0.2)
    opt = solve_discrete(system, time_limit=60.0, relaxation="transition")
    mi = solve_miqp(system, time_limit=60.0)
    assert opt.status == "optimal" and mi.status == "optimal", opt.log
    assert abs(mi.J_upper - opt.J_upper) <= 1e-6 * opt.J_upper
