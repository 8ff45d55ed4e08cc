"""The most a stacked group can gain per row: a single run's cost S against its FLOP floor F.

A stacked row still does all of its own matrix products, so it can never cost less than
F, the matmul FLOPs of one seed-step at the machine's GEMM rate, and 10 stacked rows can
gain at most S / F per row over single runs. For each ``--env`` x ``--algos`` this script
runs one single run of the ``paper`` preset (``--episodes``, one thread, one update per
env step as ``rows_speed.py`` runs it) to read its env steps and updates, counts the FLOPs
from the resolved config, and divides by the GEMM rate of one thread per CPU second
measured here as a 10-row ``bmm`` at 64x256@256x256 (``flop_limit.gemm_rate``). S is the
single run's CPU ms per env step from a ``rows_speed.py`` JSON-lines file (``--speed``,
the lines of ``--tree``, by default this checkout).

FLOPs (``flop_limit.py``'s accounting: a forward pass of a net is F = 2 B sum(in x out), a
backward pass 2 F, a backward pass to the inputs only F), per update of one learner with
F_a, F_c its actor and critic at the batch B and c critics:

- DDPG / TD3 core: target F_a + c F_c (times A with ``bootstrap = "next_region"``), the
  critic step 3 c F_c, every ``policy_delay``-th update the actor step 3 F_a + 2 F_c;
- SAC: target F_a + c F_c, critics 3 c F_c, actor 3 F_a + 2 c F_c (F_a of 2m outputs);
- MADDPG (N actors, every one evaluated on the batch): 4 N F_a + 6 F_c;
- PPO (A actors, every one evaluated on the minibatch): 3 A F_a + 3 F_v per minibatch,
  ``epochs x frames // batch_size`` minibatches per rollout, plus 2 F_v per collected frame;

plus acting, every learner's actor at B = 1 per env step.

Usage: ``python benchmarks/perf/rows_floor.py --speed benchmarks/results/perf/rows_speed_wave3.jsonl
--envs FO-v0 MR-v0 --algos ddpg sac``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flop_limit import gemm_rate, net_flops

ROOT = Path(__file__).resolve().parents[2]


def update_flops(cls: type, config, obs: int, m: int, regions: int) -> tuple[float, float]:
    """(FLOPs of one update of one learner, FLOPs of acting once per env step)."""
    from switched_marl.algorithms.offpolicy.maddpg import MADDPG
    from switched_marl.algorithms.offpolicy.sac import SAC
    from switched_marl.algorithms.onpolicy.core import RowPPO

    b = int(config.batch_size)
    learners = regions if config.agents == "per_region" else 1
    if issubclass(cls, RowPPO):
        f_a = net_flops([obs, *config.actor_hidden, m], b)
        f_v = net_flops([obs, *config.critic_hidden, 1], b)
        return 3 * learners * f_a + 3 * f_v, learners * net_flops([obs, *config.actor_hidden, m], 1)
    if issubclass(cls, MADDPG):
        f_a = net_flops([obs, *config.actor_hidden, m], b)
        f_c = net_flops([obs + regions + m, *config.critic_hidden, 1], b)
        return 4 * regions * f_a + 6 * f_c, regions * net_flops([obs, *config.actor_hidden, m], 1)
    out = 2 * m if issubclass(cls, SAC) else m
    f_a = net_flops([obs, *config.actor_hidden, out], b)
    f_c = net_flops([obs + m, *config.critic_hidden, 1], b)
    c = int(config.critics)
    acting = learners * net_flops([obs, *config.actor_hidden, out], 1)
    if issubclass(cls, SAC):
        return f_a + c * f_c + 3 * c * f_c + 3 * f_a + 2 * c * f_c, acting
    target = (f_a + c * f_c) * (learners if config.bootstrap == "next_region" else 1)
    delay = max(1, int(config.policy_delay))
    return target + 3 * c * f_c + (3 * f_a + 2 * f_c) / delay, acting


def floor(env: str, algo: str, episodes: int) -> dict:
    """Env steps, updates and FLOPs per env step of one single run of ``algo``."""
    from switched_marl.algorithms.onpolicy.core import RowPPO
    from switched_marl.algorithms.presets import resolve
    from switched_marl.catalogue import load_system
    from switched_marl.training import train
    from switched_marl.training.api import resolve_algorithm

    cls, _, preset = resolve_algorithm(algo, "auto")
    config, _ = resolve(cls.config_class, env, preset)
    system = load_system(env)
    obs, m, regions = system.state_dim + 1, system.control_dim, len(system.region_names)
    run = train(env, algo, logger=None, train_overrides={"episodes": episodes, "eval_every": 0})
    steps = int(run.summary["env_steps"])
    update, acting = update_flops(cls, config, obs, m, regions)
    if issubclass(cls, RowPPO):  # every rollout: epochs x minibatches, values of every frame
        frames = int(config.frames_per_batch)
        updates = steps // frames * int(config.epochs) * (frames // int(config.batch_size))
        acting += 2 * net_flops([obs, *config.critic_hidden, 1], 1)
    else:
        updates = int(run.summary["updates"])
    return {
        "env_steps": steps,
        "updates": updates,
        "flop_per_step": (updates * update) / steps + acting,
    }


def main() -> None:
    """Command line (module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed", type=Path, required=True, help="rows_speed.py JSON lines")
    ap.add_argument("--tree", default=str(ROOT), help="the lines' tree (default: this one)")
    ap.add_argument("--envs", nargs="+", default=["FO-v0", "MR-v0"])
    ap.add_argument("--algos", nargs="+", required=True)
    ap.add_argument("--episodes", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rate = gemm_rate(64, 256, 256, rows=10)
    lines = [json.loads(s) for s in args.speed.read_text().splitlines() if s.startswith("{")]
    speed = {
        (d["env"], d["algo"]): d
        for d in lines
        if d.get("tree", args.tree) == args.tree and d.get("regime", "paper") == "paper"
    }
    for env in args.envs:
        for algo in args.algos:
            line = speed.get((env, algo))
            if line is None:
                raise SystemExit(f"{args.speed}: no paper-regime line of {env} {algo}")
            f = floor(env, algo, args.episodes)
            floor_ms = 1e3 * f["flop_per_step"] / rate
            s_ms = float(line["single_cpu_ms_per_step"])
            out = {"env": env, "algo": algo, "gemm_gflops": round(rate / 1e9, 1), **f}
            out |= {
                "floor_ms_per_step": round(floor_ms, 3),
                "single_cpu_ms_per_step": s_ms,
                "stacked_cpu_ms_per_step_per_row": line["stacked_cpu_ms_per_step_per_row"],
                "max_speedup_per_row": round(s_ms / floor_ms, 2),
            }
            print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
