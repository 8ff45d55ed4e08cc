"""What each window's relaxation costs the MPC: the first K steps of the closed loop under
``MPCConfig.tighten`` = always / never / auto, and ``always`` seeded with the previous
plan shifted by one step (a warm start), on one card and horizon.

    python benchmarks/perf/mpc_window_relaxation.py ENV H K [--modes always never auto shifted]
        [--time-limit S] [--profile N]

Prints, per mode, the CPU seconds of the K control steps, the slowest step, the solver
counts and the largest difference of its controls from the first mode's (0 when every
window is certified: each mode certifies the same window optimum). ``--time-limit`` is
``MPCConfig.time_limit`` (CPU seconds per window): a short K with a short limit measures
what a catalogue cell costs per window before the whole episode is run; ``--profile N``
prints the N costliest calls (cProfile, cumulative) of each mode's K steps.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from typing import Any

import numpy as np

from switched_marl.algorithms.baselines import MPC, MPCConfig
from switched_marl.catalogue import load_system
from switched_marl.systems import SwitchedSystem


class ShiftedStart(MPC):
    """``tighten = always``, each window's tree seeded with the last plan's tail shifted
    by one step (its last control repeated to fill the window)."""

    def _solve_bnb(self, window: SwitchedSystem) -> Any:
        from switched_marl.optimal.search import solve_discrete

        seeds = None
        if self.plan is not None and self.plan.end > self.steps_seen:
            tail = self.plan.u[self.steps_seen - self.plan.k0 :]
            pad = np.repeat(tail[-1:], max(0, window.horizon - len(tail)), axis=0)
            seeds = [(np.vstack([tail, pad])[: window.horizon], "shifted plan")]
        cfg = self.config
        return solve_discrete(window, rel_tol=cfg.rel_tol, time_limit=cfg.time_limit, seeds=seeds)

    def control(self, x: np.ndarray, k: int, region: int) -> np.ndarray:
        self.steps_seen = k
        return super().control(x, k, region)


def closed_loop(
    env: str, H: int, K: int, mode: str, time_limit: float = 60.0
) -> tuple[np.ndarray, float, float, MPC]:
    """The first K controls of the closed loop, their CPU seconds and the slowest step."""
    s = load_system(env)
    cls = ShiftedStart if mode == "shifted" else MPC
    tighten = "always" if mode == "shifted" else mode
    mpc = cls(s, MPCConfig(horizon=H, tighten=tighten, time_limit=time_limit))
    sim, x, us, slowest = s.simulator("numpy"), np.array(s.x0, float)[None], [], 0.0
    start = time.process_time()
    for k in range(K):
        t = time.process_time()
        u = sim.clip(mpc.control(x[0], k, int(sim.region(x)[0]))[None])
        slowest = max(slowest, time.process_time() - t)
        x, _, _ = sim.step(x, u)
        us.append(u[0])
    return np.array(us), time.process_time() - start, slowest, mpc


def main(argv: list[str] | None = None) -> int:
    """Command line (module docstring)."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("env")
    p.add_argument("H", type=int)
    p.add_argument("K", type=int)
    p.add_argument("--modes", nargs="+", default=["always", "never", "auto", "shifted"])
    p.add_argument("--time-limit", type=float, default=60.0, help="CPU s per window")
    p.add_argument("--profile", type=int, default=0, help="print the N costliest calls")
    args = p.parse_args(argv)
    first = None
    for mode in args.modes:
        profile = cProfile.Profile() if args.profile else None
        if profile is not None:
            profile.enable()
        us, cpu, slowest, mpc = closed_loop(args.env, args.H, args.K, mode, args.time_limit)
        if profile is not None:
            profile.disable()
            pstats.Stats(profile).sort_stats("cumulative").print_stats(args.profile)
        first = us if first is None else first
        st = mpc.agent_stats()["all"]
        print(
            f"{args.env} H={args.H} K={args.K} limit {args.time_limit:g} s {mode:8s} "
            f"CPU {cpu:7.2f} s, slowest step "
            f"{slowest:6.2f} s, solves {st['solves']} (uncertified {st['uncertified_solves']}"
            f", plain trees certified {st['plain_tree_solves']}, failed "
            f"{st['plain_tree_failures']}), max|u - u_{args.modes[0]}| "
            f"{float(np.abs(us - first).max()):.1e}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
