"""Compute, store and replay the reference optimum of a card (catalogue id or path).

The card's ``[reference]`` table is rewritten in place (the rest of the file is untouched);
the optimal trajectory goes to ``reference/<ID>.npz`` beside the card (``u``, ``x``,
``region``): ``envs/reference/<ID>.npz`` for the catalogue, the same layout for a user's
card anywhere.
"""

from __future__ import annotations

import datetime
import os
import time
from pathlib import Path
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

import numpy as np
import tomli_w

from switched_marl.catalogue import load_system
from switched_marl.optimal.qp import search_box, solver_version
from switched_marl.optimal.search import interior_solution, runs, solve_discrete
from switched_marl.systems import SwitchedSystem, load_card

__all__ = [
    "as_card",
    "compute_reference",
    "domain_text",
    "load_trajectory",
    "replay_controls",
    "write_reference",
]

METHOD = (
    "branch and bound over mode sequences: sharp (perspective convex-hull) relaxation "
    "bounds, fixed-sequence QP incumbents, switch local search; stored controls re-solved "
    "with cells shrunk by interior_margin so the env's region rule follows the sequence; "
    "for states of 2-D and up the relaxation is tightened by per-step reachable sets "
    "of the trajectories with J <= the first incumbent (2-D: per-mode polygons, "
    "switched_marl.optimal.reach; higher: template polyhedra with certified LP supports, "
    "switched_marl.optimal.template; unreachable step-mode pairs excluded, support rows "
    "on each mode's copy) and "
    "by optimisation-based cell-facet cuts (minimise g'x_k over the relaxation with the "
    "stage cost capped at that incumbent: g'x_k >= the certified minimum holds for every "
    "such trajectory; pairs whose cell lies beyond a cut are excluded; "
    "switched_marl.optimal.tighten.tightened_relaxation), so "
    "lower_bound_in_box = min(tree bound, best J) bounds every trajectory in the box; "
    "for states of 2-D and up a layered tree: children bounded by the hull relaxation, "
    "each re-bounded by the transition (mode-pair) relaxation with the same sets when it "
    "reaches the top of the heap (switched_marl.optimal.transition; the terminal cost in "
    "perspective per last transition; inexact solves bounded by their dual iterate), a "
    "child's bound at least its parent's, best bound first, branching on the BRANCHING; "
    "incumbents seeded by the stored reference, stored runs' evaluation controls and the "
    "switching LQR's closed loop (switched_marl.optimal.lqr), "
    "improved by switch shifts (single and joint random ones), single-step changes and "
    "run inserts and deletes, each polished by the sequence QP "
    "(switched_marl.optimal.incumbent)"
)

MIQP_METHOD = (
    "; then SCIP's branch and cut on the convex-hull MIQP of the same model "
    "(switched_marl.optimal.miqp), restricted by the same polygons and exclusions, started "
    "from the incumbent; its dual bound (min with that incumbent) is certified too, and "
    "lower_bound is the larger of the two"
)


def domain_text(exit_cost: float, J_upper: float, lo: np.ndarray, hi: np.ndarray) -> str:
    """The card's statement of the state-domain restriction and whether it is justified."""
    box = ", ".join(f"[{a:g}, {b:g}]" for a, b in zip(lo, hi, strict=True))
    text = (
        f"states x_1..x_N searched in the box {box} (the card's domain widened per side by "
        "the first of 0.5, 1, 2, 4, 8, 16 times its size whose box_exit_bound exceeds J_zero, "
        "switched_marl.optimal.model.search_pad; the env itself does not bound the state); box_exit_bound is a "
        "certified lower bound on J of every trajectory that leaves the box (Euler growth "
        "bound |x_k+1| <= f|x_k| + dt*beta over all modes and the bounded controls, and the "
        "least eigenvalue of the modes' Q; switched_marl.optimal.model.box_exit_cost), so "
        "lower_bound = min(lower_bound_in_box, box_exit_bound) holds for the unrestricted "
        "env problem"
    )
    if exit_cost > J_upper:
        return text + (
            f"; box_exit_bound {exit_cost:.6g} > best J {J_upper:.6g}: the restriction "
            "cannot exclude a better solution"
        )
    return text + (
        f"; box_exit_bound {exit_cost:.6g} <= best J {J_upper:.6g}: the restriction is NOT "
        "justified, lower_bound_in_box is conditional on the box"
    )


def as_card(env: str | Path | SwitchedSystem) -> SwitchedSystem:
    """A catalogue id, a path to a card (``*.toml``) or a loaded system, as a system."""
    if isinstance(env, SwitchedSystem):
        return env
    if isinstance(env, Path) or str(env).endswith(".toml"):
        path = Path(env)
        if not path.is_file():
            raise FileNotFoundError(f"card {path}: no such file")
        return load_card(path)
    return load_system(str(env))


def load_trajectory(env: str | Path | SwitchedSystem) -> dict[str, np.ndarray]:
    """The stored optimal trajectory (``u`` (N, m), ``x`` (N+1, n), ``region`` (N,))."""
    system = as_card(env)
    rel = system.reference.get("trajectory")
    if not rel:
        raise KeyError(f"{system.id}: the card has no reference trajectory (status pending?)")
    with np.load(Path(system.card_path).parent / rel) as f:
        return {k: f[k] for k in f.files}


def replay_controls(env: str | Path | SwitchedSystem) -> float:
    """J of the stored optimal controls replayed through the simulator (``rollout``)."""
    system = as_card(env)
    return float(system.rollout(load_trajectory(system)["u"])["J"])


def _miqp_stage(system: SwitchedSystem, opt: Any, time_limit: float, rel_tol: float) -> str:
    """SCIP's MIQP after an uncertified branch and bound, from its incumbent and with its
    tightening; updates ``opt`` in place (better sequence, larger bound, status; the last
    log line then says who certified) and returns SCIP's version."""
    from switched_marl.optimal.miqp import scip_version, solve_miqp

    reach, exclude, J_max = opt.tightening or (None, None, np.inf)
    mi = solve_miqp(
        system,
        time_limit=time_limit,
        rel_tol=rel_tol,
        start=opt.sequence,
        reach=reach,
        exclude=exclude,
        J_max=J_max,
    )
    opt.log.append(
        f"SCIP MIQP: {mi.scip_status}, lower {mi.J_lower:.10g}, upper {mi.J_upper:.10g}, "
        f"{mi.nodes} nodes, {mi.seconds:.1f} s"
    )
    if mi.sequence is not None and mi.u is not None and mi.J_upper < opt.J_upper:
        opt.J_upper, opt.sequence, opt.source = mi.J_upper, mi.sequence, "SCIP MIQP"
        opt.u, opt.x = mi.u, mi.x
    tol = rel_tol * max(1.0, abs(opt.J_upper))
    bounds = (("branch and bound", opt.J_lower), ("SCIP MIQP", mi.J_lower))
    by = [name for name, lb in bounds if lb >= opt.J_upper - tol]
    opt.J_lower = max(opt.J_lower, mi.J_lower)
    opt.J_lower_box = max(opt.J_lower_box, mi.J_lower)
    if by:
        opt.status = "optimal"
        opt.log.append("certified by " + " and ".join(by))
    return scip_version()


def _continuous(system: SwitchedSystem) -> dict[str, Any]:
    """The continuous-time one-switch optimum of a 1-D two-region card (else nothing)."""
    if not (system.state_dim == 1 and system.n_regions == 2):
        return {}
    from switched_marl.optimal.continuous import continuous_one_switch

    try:
        cont = continuous_one_switch(system)
    except ValueError:
        return {}
    if cont is None:
        return {}
    return {
        "J_star_continuous": cont.J,
        "switching_time_continuous": cont.tau,
        "continuous_method": (
            "one-switch PMP: exact LQ phases by matrix exponential, switching time "
            "by bounded Brent search (xatol 1e-12)"
        ),
    }


def _upper_bound_note(opt: Any, rel_tol: float, time_limit: float) -> str:
    """Why an uncertified reference stops, for its ``note`` field: the gap, budget and
    nodes, and how the bound and the incumbent moved as the search ran (measured)."""
    if opt.J_lower_box < opt.J_upper * (1 - rel_tol) or opt.exit_cost > opt.J_upper:
        why = "the search budget ran out before the gap closed"
    else:
        why = "the gap closed only inside the search box, which is not justified"
    gap = (opt.J_upper - opt.J_lower) / opt.J_upper
    text = (
        f"UPPER BOUND: {why} (gap {100 * gap:.3g} % after {opt.nodes} nodes, budget "
        f"{time_limit:g} CPU s); J_star is the best trajectory found (feasible in the env), "
        "lower_bound the certified bound of the unrestricted problem "
        "(min of lower_bound_in_box and box_exit_bound)."
    )
    return text + _search_trace(opt)


def _search_trace(opt: Any) -> str:
    """The measured course of a search: root bounds, the tree's bound at 1, 2, 4, ...
    nodes, the share of the gap its last half of the nodes closed, the incumbent's move."""
    hist = list(getattr(opt, "history", []))
    if not hist:
        return ""
    roots = ", ".join(f"{name} {value:.6g}" for name, value in getattr(opt, "roots", []))
    steps = ", ".join(f"{b:.6g} at node {n} ({t:.0f} s)" for n, t, b in hist)
    n_end, t_end, b_end = hist[-1]
    rate = (n_end - hist[0][0]) / (t_end - hist[0][1]) if t_end > hist[0][1] else 0.0
    half = [h for h in hist if h[0] <= max(1, n_end // 2)][-1]
    left = opt.J_upper - half[2]
    closed = (b_end - half[2]) / left if left > 0 else 1.0
    first = getattr(opt, "first_J", np.nan)
    return (
        f" Measured (CPU s since the solve began): {roots}; tree bound {steps}; "
        f"{rate:.3g} nodes per CPU s in the tree; from node {half[0]} to node {n_end} the "
        f"bound closed {100 * closed:.3g} % of the gap left; the incumbent was "
        f"{first:.10g} before the tree and is {opt.J_upper:.10g} at the end."
    )


def compute_reference(
    env: str | Path | SwitchedSystem,
    time_limit: float = 60.0,
    rel_tol: float = 1e-6,
    miqp_time_limit: float = 0.0,
    seeds: list[tuple[np.ndarray, str]] | None = None,
    branching: str = "fractional",
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Solve the card ``env`` (id, path or system); return (reference table, trajectory).

    ``branching``: the tree's branching rule (:func:`~switched_marl.optimal.search.
    solve_discrete`); the method text names the one used.

    The branch and bound runs first (``time_limit`` s, incumbent seeded by ``seeds``); if it
    does not certify and ``miqp_time_limit`` > 0, SCIP's MIQP
    (:func:`~switched_marl.optimal.miqp.solve_miqp`) runs from its incumbent. Both lower
    bounds are certified, so the larger holds; the better sequence is kept.
    """
    system = as_card(env)
    env_id = system.id
    seeds = list(seeds or [])
    try:  # the stored reference seeds the incumbent: a recomputation never ends worse
        stored = load_trajectory(system)["u"]
        seeds.append((stored, f"stored reference of {system.reference.get('date', '?')}"))
    except (KeyError, FileNotFoundError, ValueError):
        pass
    t0 = time.process_time()
    opt = solve_discrete(
        system, rel_tol=rel_tol, time_limit=time_limit, seeds=seeds, branching=branching
    )
    certified_by = "branch and bound" if opt.status == "optimal" else "none"
    solver = solver_version()
    rule = "earliest fractional step" if branching == "earliest" else "most fractional step"
    budget, method = float(time_limit), METHOD.replace("BRANCHING", rule)
    if opt.status != "optimal" and miqp_time_limit > 0.0:
        budget += float(miqp_time_limit)
        method += MIQP_METHOD
        solver += "; " + _miqp_stage(system, opt, miqp_time_limit, rel_tol)
        if opt.status == "optimal":
            certified_by = opt.log[-1].removeprefix("certified by ")
    roll, margin = interior_solution(system, opt.sequence)
    seconds = time.process_time() - t0
    names = [system.region_names[q] for q in roll["region"]]
    seq_runs = runs(names)
    switch_steps = np.cumsum([n for _, n in seq_runs])[:-1]
    J_star = float(roll["J"])
    box_lo, box_hi = search_box(system)
    ref: dict[str, Any] = {
        "status": opt.status,
        "J_star": J_star,
        "J_zero": float(system.zero_control_cost()),
        "J_infimum": opt.J_upper,
        "lower_bound": opt.J_lower,
        "lower_bound_in_box": opt.J_lower_box,
        "search_box": [[float(v) for v in box_lo], [float(v) for v in box_hi]],
        "box_exit_bound": opt.exit_cost,
        "interior_margin": margin,
        "interior_gap": max(0.0, J_star - opt.J_upper),  # >= 0 but for rounding
        "mode_sequence": seq_runs,
        "switching_times": [round(float(k) * system.dt, 12) for k in switch_steps],
        "method": method + "; " + domain_text(opt.exit_cost, opt.J_upper, box_lo, box_hi),
        "tolerance": rel_tol,
        "solver": solver,
        "certified_by": certified_by,
        "incumbent_source": opt.source,
        "time_limit": budget,
        "nodes": opt.nodes,
        "seconds": round(seconds, 2),
        "clock": "cpu",  # time_limit and seconds are CPU seconds of the solving process
        "date": datetime.date.today().isoformat(),
        "trajectory": f"reference/{env_id}.npz",
    }
    ref.update(_continuous(system))
    if opt.status != "optimal":
        ref["note"] = _upper_bound_note(opt, rel_tol, budget)
    arrays = {"u": roll["u"], "x": roll["x"], "region": roll["region"]}
    return ref, arrays


def write_reference(
    env: str | Path | SwitchedSystem, ref: dict[str, Any], arrays: dict[str, np.ndarray]
) -> Path:
    """Replace the card's ``[reference]`` table and write the trajectory file beside it:
    the table found as TOML reads it, both files moved into place only once both are ready
    (:mod:`~switched_marl.optimal.card_write`), so a failure replaces nothing."""
    import io

    from switched_marl.optimal.card_write import replace_table, write_atomically

    system = as_card(env)
    env_id, path = system.id, Path(system.card_path)
    out = path.parent / ref["trajectory"]
    text = path.read_text(encoding="utf-8")
    table = tomli_w.dumps({"reference": ref}, multiline_strings=True)
    expected = tomllib.loads(table)["reference"]
    try:
        new = replace_table(text, "reference", table, expected)
    except ValueError as exc:
        raise ValueError(f"{env_id}: card {path}: {exc}; nothing was written") from None
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    out.parent.mkdir(parents=True, exist_ok=True)
    staged: list[tuple[Path, Path]] = []
    try:
        staged.append((write_atomically(out, buf.getvalue()), out))
        staged.append((write_atomically(path, new.encode("utf-8")), path))
    except OSError:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        raise
    for tmp, target in staged:
        os.replace(tmp, target)
    return path
