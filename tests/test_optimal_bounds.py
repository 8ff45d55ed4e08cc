"""Node bounds of the branch and bound (issue 46): the terminal cost in perspective, the
branching rules; every bound checked against the enumerated optimum of tiny instances."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from optimal_helpers import brute_force

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from switched_marl.catalogue import card_path
from switched_marl.optimal.hull import HullRelaxation
from switched_marl.optimal.search import solve_discrete
from switched_marl.optimal.transition import TransitionRelaxation
from switched_marl.systems.card import parse_card

pytestmark = pytest.mark.slow  # brute force and trees: seconds each

MR3 = Path(__file__).parent / "cards" / "MR3-v0.toml"


def _tiny(source: str | Path, x0: list[float], terminal: float | None = None) -> object:
    """The card ``source`` (id or path) cut to 6 steps of dt = 0.1 from ``x0``, with a
    terminal weight ``terminal * I`` when given (brute force: M^5 sequences)."""
    path = Path(source) if str(source).endswith(".toml") else card_path(str(source))
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    data.update(dt=0.1, tf=0.6, x0=x0)
    if terminal is not None:
        data["terminal"] = {"P": (terminal * np.eye(len(x0))).tolist()}
    return parse_card(data, path)


CASES = [
    ("YOYO-v0", [0.05, -0.3], None),  # the card's own terminal weight 10
    ("YOYO-v0", [-0.02, 0.4], None),
    (MR3, [-3.3, -1.0, 0.4], 40.0),  # 3-D with a heavy terminal weight added
]


@pytest.mark.parametrize(("source", "x0", "terminal"), CASES)
def test_terminal_perspective_node_bounds_are_valid(source, x0, terminal) -> None:
    """At random nodes the transition relaxation (terminal cost per last transition, in
    perspective) is never above the least cost of the enumerated sequences the node
    allows, and at the root it is at or above the hull relaxation's bound."""
    system = _tiny(source, x0, terminal)
    assert system.terminal_P is not None
    every = brute_force(system)
    N, M = system.horizon, len(system.regions)
    q0 = int(system.region_of(np.asarray([system.x0]))[0])
    tr, hull = TransitionRelaxation(system), HullRelaxation(system)
    lb, ub = np.zeros((N, M)), np.ones((N, M))
    lb[0, q0], ub[0], ub[0, q0] = 1.0, 0.0, 1.0
    root, h = tr.solve(lb, ub), hull.solve(lb, ub)
    best = min(r.J for r in every.values())
    assert root.ok and h.ok
    assert h.lower - 1e-7 * (1 + abs(h.lower)) <= root.lower <= best * (1 + 1e-9)
    rng = np.random.default_rng(5)
    tails = list(every)
    checked = 0
    for _ in range(12):  # nodes that allow some feasible sequence: force or exclude modes
        seq = (q0, *tails[int(rng.integers(len(tails)))])
        lb2, ub2 = lb.copy(), ub.copy()
        for k in rng.choice(np.arange(1, N), size=2, replace=False):
            others = [q for q in range(M) if q != seq[k]]
            if rng.random() < 0.5 or not others:
                ub2[k], lb2[k, seq[k]], ub2[k, seq[k]] = 0.0, 1.0, 1.0
            else:
                ub2[k, others[int(rng.integers(len(others)))]] = 0.0
        allowed = [
            r.J
            for tail, r in every.items()
            if all(
                ub2[k, q] > 0 and lb2[k].sum() in (0.0, lb2[k, q])
                for k, q in enumerate((q0, *tail))
            )
        ]
        assert allowed  # the node allows seq at least
        res = tr.solve(lb2, ub2)
        assert res.ok, res.status
        assert res.lower <= min(allowed) * (1 + 1e-9) + 1e-9
        checked += 1
    assert checked >= 6


@pytest.mark.parametrize("branching", ["earliest", "fractional"])
@pytest.mark.parametrize(("source", "x0", "terminal"), CASES)
def test_branching_rules_certify_the_enumerated_optimum(source, x0, terminal, branching) -> None:
    """Either branching rule, on every node relaxation (the layered tree included),
    certifies the enumerated optimum (1e-6), its bound never above it."""
    system = _tiny(source, x0, terminal)
    best = min(r.J for r in brute_force(system).values())
    for relaxation in ("hull", "transition", "layered"):
        opt = solve_discrete(
            system, time_limit=60.0, plain_share=0.0, relaxation=relaxation, branching=branching
        )
        assert opt.status == "optimal", opt.log
        if relaxation == "layered":  # the layered tree runs unless the hull root certifies
            ran = any("layered tree" in line for line in opt.log)
            assert ran or any("hull tree: 0 nodes" in line for line in opt.log), opt.log
            assert ran or source != MR3  # the 3-D case needs the tree
        assert abs(opt.J_upper - best) <= 1e-6 * best
        assert opt.J_lower <= best * (1 + 1e-9)


def test_unknown_branching_rule_is_one_line() -> None:
    """A branching rule that does not exist is refused with a one-line error naming it."""
    system = _tiny("YOYO-v0", [0.05, -0.3])
    with pytest.raises(ValueError, match="branching 'deepest'") as err:
        solve_discrete(system, time_limit=5.0, branching="deepest")
    assert "\n" not in str(err.value)


def test_search_trace_records_the_bound_as_the_tree_runs() -> None:
    """A stopped search keeps the tree's bound at 1, 2, 4, ... nodes and at its end (the
    end equal to its certified bound in the box), and an upper bound's note reports it."""
    from switched_marl.optimal.store import _upper_bound_note

    system = _tiny(MR3, [-3.3, -1.0, 0.4], 40.0)
    opt = solve_discrete(system, time_limit=60.0, plain_share=0.0, relaxation="hull", node_limit=5)
    nodes = [n for n, _, _ in opt.history]
    assert nodes == [1, 2, 4, opt.nodes] and opt.nodes == 5, opt.log
    times = [t for _, t, _ in opt.history]
    assert times == sorted(times) and times[-1] <= opt.seconds
    assert all(b <= opt.J_upper * (1 + 1e-12) for _, _, b in opt.history)
    assert opt.history[-1][2] == pytest.approx(opt.J_lower_box, rel=1e-12)
    assert opt.roots[0][0] == "hull root" and opt.roots[0][1] <= opt.history[0][2] + 1e-9
    note = _upper_bound_note(opt, 1e-6, 60.0)
    assert "after 5 nodes, budget 60 CPU s" in note and "at node 5" in note
    assert "nodes per CPU s" in note and f"{opt.J_upper:.10g} at the end" in note


def test_a_weak_transition_root_never_lowers_the_hull_root(monkeypatch) -> None:
    """A transition root solve stopped short (e.g. at the deadline, ``MaxTime``) may give a
    certified but far lower bound than the hull root: the tree keeps the larger, so a
    search that stops at its root still reports the hull's bound."""
    import dataclasses

    from switched_marl.optimal import search

    solve = search.TransitionRelaxation.solve

    def weak(self, lb, ub):  # the root's bound 1000 below what the solve proved
        res = solve(self, lb, ub)
        return dataclasses.replace(res, lower=res.lower - 1000.0, status="MaxTime")

    monkeypatch.setattr(search.TransitionRelaxation, "solve", weak)
    system = _tiny(MR3, [-3.3, -1.0, 0.4], 40.0)
    opt = solve_discrete(
        system, time_limit=60.0, plain_share=0.0, relaxation="layered", node_limit=0
    )
    assert any("transition root bound" in line and "MaxTime" in line for line in opt.log), opt.log
    assert opt.J_lower_box >= opt.roots[-1][1] - 1e-12 > -1.0, (opt.J_lower_box, opt.roots)
