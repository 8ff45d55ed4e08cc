"""MPC under a time limit per window: the limit is the process's CPU seconds and part of
the controller, a window that spends it applies its best plan, and the catalogue tables
(``benchmarks/perf/mpc_horizon.py``) name each cell's limit with its clock and keep cells
of different limits apart."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from perf_scripts import load_perf_script

from switched_marl.algorithms.baselines import MPC, MPCConfig
from switched_marl.algorithms.baselines.mpc import solver_name
from switched_marl.catalogue import load_system

#: a solver line of the cells run before the budgets moved to CPU time (wall clock)
WALL_LINE = (
    "branch and bound over mode sequences (tightened), clarabel 0.11 (Python API); "
    "time limit 60 s per window, rel_tol 1e-06"
)


SWEEP = load_perf_script("mpc_horizon")


def test_the_solver_line_names_the_cpu_clock_and_the_tables_read_it() -> None:
    new = {"algo": "mpc", "solver": solver_name(MPCConfig(time_limit=0.5))}
    old = {"algo": "mpc", "solver": WALL_LINE}
    assert "time limit 0.5 CPU s per window" in new["solver"]
    assert SWEEP._limit_key(new) == ("0.5", "CPU") and SWEEP._limit_text(new) == "0.5 s CPU"
    assert SWEEP._limit_key(old) == ("60", "wall") and SWEEP._limit_text(old) == "60 s wall"
    assert SWEEP._limit_text({"algo": "lqr", "solver": None}) == "-"


def test_a_cell_of_another_limit_is_run_and_a_finished_one_skipped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The resume key of ``mpc_horizon.py run`` holds the window limit and its clock: a
    file with the cell at 60 s wall still runs it at 0.5 s CPU, and then not again."""
    out = tmp_path / "cells.json"
    old = {"env": "FO-v0", "algo": "mpc", "H": 5, "H_asked": 5, "terminal_cost": "none",
           "tighten": "auto", "solver": WALL_LINE}  # fmt: skip
    out.write_text(json.dumps([old]))
    calls: list[tuple] = []

    def fake_cell(env: str, algo: str, horizon: int, limit: float, *rest: Any) -> dict:
        calls.append((env, algo, horizon, limit))
        cfg = MPCConfig(horizon=horizon, time_limit=limit)
        return {**old, "solver": solver_name(cfg), "J": 1.0, "gap": None, "cpu_s_per_step": 0.1}

    monkeypatch.setattr(SWEEP, "_cell", fake_cell)
    args = argparse.Namespace(envs=["FO-v0"], algos=["mpc"], horizons=[5], time_limit=0.5,
                              terminal_cost="none", tighten="auto", out=out)  # fmt: skip
    SWEEP.run(args)
    SWEEP.run(args)
    assert calls == [("FO-v0", "mpc", 5, 0.5)]
    assert [SWEEP._clock(r) for r in json.loads(out.read_text())] == ["wall", "CPU"]


def test_a_window_whose_plain_tree_spent_the_budget_applies_its_incumbent(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``tighten = auto``: when the plain tree neither certifies nor leaves time, the
    tightened tree is not started; the plain tree's plan is applied, counted uncertified."""
    import switched_marl.optimal.search as search

    trees: list[bool] = []
    real = search.solve_discrete

    def counted(system: Any, **kw: Any) -> Any:
        trees.append(bool(kw.get("tighten", True)))
        return real(system, **kw)

    monkeypatch.setattr(search, "solve_discrete", counted)
    s = load_system("GRID-5-v0")  # its 25-step window from x0 needs more than 10 nodes
    mpc = MPC(s, MPCConfig(horizon=25, tighten="auto", time_limit=1e-3))
    u = mpc.control(np.array(s.x0, float), 0, int(s.region_of(np.array([s.x0]))[0]))
    stats = mpc.agent_stats()["all"]
    assert trees == [False]
    assert stats["plain_tree_failures"] == 1 and stats["uncertified_solves"] == 1
    assert np.all(u >= s.u_low) and np.all(u <= s.u_high)
    assert mpc.plan is not None and mpc.plan.u.shape == (25, s.control_dim)
