"""The two MPC window solvers side by side: one window from the card's x0, and a whole
closed-loop episode.

    python benchmarks/perf/mpc_solvers.py window ENV H     # one H-step window from x0
    python benchmarks/perf/mpc_solvers.py episode ENV H    # mpc with each solver

``window`` solves the card's problem over its first H steps with SCIP's convex-hull MIQP
and with the branch and bound (time limit 60 s each) and prints status, J, lower bound
and wall seconds; ``episode`` runs ``mpc`` at horizon H with each solver and prints J,
the stats and the CPU seconds.
"""

from __future__ import annotations

import dataclasses
import sys
import time


def window(env: str, H: int) -> None:
    """Both solvers on the first H-step window from x0."""
    from switched_marl.catalogue import load_system
    from switched_marl.optimal.miqp import solve_miqp
    from switched_marl.optimal.search import solve_discrete

    s = load_system(env)
    w = dataclasses.replace(s, horizon=H, tf=H * s.dt)
    for name, solve in (("miqp", solve_miqp), ("bnb", solve_discrete)):
        t = time.perf_counter()
        r = solve(w, time_limit=60.0)
        print(f"{name} {env} H={H}: {r.status} J={r.J_upper:.10g} lower={r.J_lower:.10g} "
              f"{time.perf_counter() - t:.3f} s wall")  # fmt: skip


def episode(env: str, H: int) -> None:
    """``mpc`` at horizon H with each solver."""
    from switched_marl.algorithms.baselines import run_model_based

    for solver in ("miqp", "bnb"):
        t = time.process_time()
        s = run_model_based(env, "mpc", overrides={"horizon": H, "solver": solver}).summary
        print(f"{solver} {env} H={H}: J={s['final']['J']!r} {s['agents']['all']} "
              f"{time.process_time() - t:.2f} CPU s")  # fmt: skip


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] not in ("window", "episode"):
        sys.exit(__doc__)
    {"window": window, "episode": episode}[sys.argv[1]](sys.argv[2], int(sys.argv[3]))
