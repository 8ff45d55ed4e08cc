"""Compute, store and replay the reference optimum of a catalogue card.

The card's ``[reference]`` table is rewritten in place (the rest of the file is untouched);
the optimal trajectory goes to ``envs/reference/<ID>.npz`` (``u``, ``x``, ``region``).
"""

from __future__ import annotations

import datetime
import re
import time
from pathlib import Path
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

import numpy as np
import tomli_w

from switched_marl.catalogue import card_path, data_dir, load_system
from switched_marl.optimal.qp import solver_version
from switched_marl.optimal.search import interior_solution, runs, solve_discrete

__all__ = ["compute_reference", "load_trajectory", "replay_controls", "write_reference"]

METHOD = (
    "branch and bound over mode sequences: sharp (perspective convex-hull) relaxation "
    "bounds, fixed-sequence QP incumbents, switch local search; stored controls re-solved "
    "with cells shrunk by interior_margin so the env's region rule follows the sequence"
)


def load_trajectory(env_id: str) -> dict[str, np.ndarray]:
    """The stored optimal trajectory (``u`` (N, m), ``x`` (N+1, n), ``region`` (N,))."""
    system = load_system(env_id)
    rel = system.reference.get("trajectory")
    if not rel:
        raise KeyError(f"{env_id}: the card has no reference trajectory (status pending?)")
    with np.load(data_dir("envs") / rel) as f:
        return {k: f[k] for k in f.files}


def replay_controls(env_id: str) -> float:
    """J of the stored optimal controls replayed through the simulator (``rollout``)."""
    system = load_system(env_id)
    return float(system.rollout(load_trajectory(env_id)["u"])["J"])


def compute_reference(
    env_id: str, time_limit: float = 60.0, rel_tol: float = 1e-6
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Solve ``env_id`` and return (reference table, trajectory arrays)."""
    system = load_system(env_id)
    t0 = time.perf_counter()
    opt = solve_discrete(system, rel_tol=rel_tol, time_limit=time_limit)
    roll, margin = interior_solution(system, opt.sequence)
    seconds = time.perf_counter() - t0
    names = [system.region_names[q] for q in roll["region"]]
    seq_runs = runs(names)
    switch_steps = np.cumsum([n for _, n in seq_runs])[:-1]
    J_star = float(roll["J"])
    ref: dict[str, Any] = {
        "status": opt.status,
        "J_star": J_star,
        "J_zero": float(system.zero_control_cost()),
        "J_infimum": opt.J_upper,
        "lower_bound": opt.J_lower,
        "interior_margin": margin,
        "interior_gap": J_star - opt.J_upper,
        "mode_sequence": seq_runs,
        "switching_times": [round(float(k) * system.dt, 12) for k in switch_steps],
        "method": METHOD,
        "tolerance": rel_tol,
        "solver": solver_version(),
        "nodes": opt.nodes,
        "seconds": round(seconds, 2),
        "date": datetime.date.today().isoformat(),
        "trajectory": f"reference/{env_id}.npz",
    }
    if system.state_dim == 1 and system.n_regions == 2:
        from switched_marl.optimal.continuous import continuous_one_switch

        try:
            cont = continuous_one_switch(system)
        except ValueError:
            cont = None
        if cont is not None:
            ref["J_star_continuous"] = cont.J
            ref["switching_time_continuous"] = cont.tau
            ref["continuous_method"] = (
                "one-switch PMP: exact LQ phases by matrix exponential, switching time "
                "by bounded Brent search (xatol 1e-12)"
            )
    if opt.status != "optimal":
        ref["note"] = (
            "UPPER BOUND: the search budget ran out before the gap closed; J_star is the "
            "best trajectory found, lower_bound the certified bound."
        )
    arrays = {"u": roll["u"], "x": roll["x"], "region": roll["region"]}
    return ref, arrays


_REF_RE = re.compile(r"^\[reference\]\n.*?(?=^\[(?!reference)|\Z)", re.S | re.M)


def write_reference(env_id: str, ref: dict[str, Any], arrays: dict[str, np.ndarray]) -> Path:
    """Replace the card's ``[reference]`` table and write the trajectory file."""
    path = card_path(env_id)
    out = data_dir("envs") / ref["trajectory"]
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **arrays)
    text = path.read_text(encoding="utf-8")
    table = tomli_w.dumps({"reference": ref}, multiline_strings=True)
    if _REF_RE.search(text) is None:
        raise ValueError(f"{env_id}: card {path} has no [reference] table to replace")
    new = _REF_RE.sub(lambda _: table, text, count=1)
    tomllib.loads(new)  # still valid TOML
    path.write_text(new, encoding="utf-8")
    return path
