"""How far the DDPG and TD3 families are from this machine's FLOP limit per env step.

Usage: ``python benchmarks/perf/flop_limit.py --env FO-v0 --algos ddpg td3 --seeds 1 10
--episodes 3 --out benchmarks/results/perf/flop_limit``.

1. The peak: float32 GEMM FLOP/s of one thread (``torch.set_num_threads(1)``, what every
   bench worker uses) per CPU second (``time.process_time``, so a shared core's idle share
   does not count), at the algorithms' shapes (a batch of 64 through a 256-wide layer,
   the same stacked over 10 rows as the row-native engine does with ``bmm``, the first
   and last thin layers) and at 1024 x 1024 x 1024.
2. The work: the matmul FLOPs of one update of each algorithm, counted from its resolved
   config (layer widths, batch, twin critics, policy delay) as in
   ``benchmarks/perf/train_throughput.py``: a forward pass of a net costs
   F = 2 B sum(in x out); a backward pass 2 F; DDPG's update is the critic step
   (target actor and target critic forward, critic forward and backward: F_a + 4 F_c) and
   the actor step (actor forward and backward, critic forward and backward to the action:
   3 F_a + 2 F_c), 4 F_a + 6 F_c; TD3's critic step has two critics (F_a + 8 F_c) and its
   actor step runs once per ``policy_delay`` updates. Acting adds F_a at B = 1 per step.
3. The cost: CPU seconds per seed-step of short real runs (``train_lockstep`` of S seeds,
   the algorithm's paper preset, one thread, ``eval_every = 0``), the difference between
   a run of 2E episodes and one of E (so set-up and the first calls do not count, and the
   replay buffer holds a batch from the first episode on), so the limit per
   seed-step is the FLOPs per env step (updates per step x the update, plus acting) at the
   GEMM rate of the matching shape. The ratio cost / limit says how far from the FLOP
   limit each algorithm runs.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time
from pathlib import Path

import torch

from switched_marl.machine import machine_line, machine_summary
from switched_marl.training import train_lockstep


def gemm_rate(m: int, k: int, n: int, rows: int = 0, min_s: float = 0.3) -> float:
    """float32 FLOP/s per CPU second of ``(m x k) @ (k x n)`` (``rows`` > 0: a ``bmm`` of
    that many stacked products), the best of three timed blocks."""
    shape = (rows, m, k) if rows else (m, k)
    a = torch.randn(*shape)
    b = torch.randn(*((rows, k, n) if rows else (k, n)))
    flops = 2.0 * m * k * n * max(rows, 1)
    best = 0.0
    for _ in range(3):
        reps, cpu = 0, 0.0
        start = time.process_time()
        while cpu < min_s:
            for _ in range(10):
                torch.matmul(a, b)
            reps += 10
            cpu = time.process_time() - start
        best = max(best, flops * reps / cpu)
    return best


def net_flops(sizes: list[int], batch: int) -> float:
    """Matmul FLOPs of one forward pass of an MLP with layer widths ``sizes``."""
    return 2.0 * batch * sum(a * b for a, b in itertools.pairwise(sizes))


def update_flops(config: dict, obs: int, act: int, twin: bool) -> tuple[float, float]:
    """(FLOPs of one update, FLOPs of acting once) from a resolved config (module doc)."""
    batch = int(config["batch_size"])
    f_a = net_flops([obs, *config["actor_hidden"], act], batch)
    f_c = net_flops([obs + act, *config["critic_hidden"], 1], batch)
    if twin:
        delay = max(1, int(config.get("policy_delay", 1)))
        update = f_a + 8 * f_c + (3 * f_a + 2 * f_c) / delay
    else:
        update = 4 * f_a + 6 * f_c
    return update, net_flops([obs, *config["actor_hidden"], act], 1)


def _run(env: str, algo: str, seeds: int, episodes: int) -> tuple[float, float, int, int, dict]:
    """CPU and wall seconds, env steps and updates of one ``train_lockstep`` run; config."""
    cpu0, wall0 = time.process_time(), time.perf_counter()
    results = train_lockstep(
        env,
        algo,
        seeds=list(range(seeds)),
        train_overrides={"episodes": episodes, "eval_every": 0},
        threads=1,
    )
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    steps = sum(int(r.summary.get("env_steps", 0)) for r in results)
    updates = sum(int(r.summary.get("updates", 0)) for r in results)
    return cpu, wall, steps, updates, results[0].summary.get("config", {})


def measure(env: str, algo: str, seeds: int, episodes: int) -> dict:
    """CPU seconds, env steps and updates of 2E episodes less those of E, and the config."""
    load0 = os.getloadavg()[0]
    short = _run(env, algo, seeds, episodes)
    long = _run(env, algo, seeds, 2 * episodes)
    cpu, wall, steps, updates = (b - a for a, b in zip(short[:4], long[:4], strict=True))
    return {
        "cpu_s": round(cpu, 2),
        "wall_s": round(wall, 2),
        "env_steps": steps,
        "updates": updates,
        "config": long[4],
        "load_average": [round(load0, 2), round(os.getloadavg()[0], 2)],
    }


def write_md(out: dict, stem: Path) -> None:
    """The markdown table of the measured rows (rewritten after every row)."""
    rates = out["gemm"]
    lines = [
        "# Cost per env step against the FLOP limit (float32, one thread)",
        "",
        machine_line(out["machine"]),
        "",
        f"Command: `{out['command']}`",
        "",
        "GEMM FLOP/s per CPU second (one thread): "
        + ", ".join(f"{k} {v / 1e9:.1f} G" for k, v in rates.items())
        + ".",
        "",
        "| env | algo | seeds | nets (actor / critic), batch | MFLOP / update | updates / "
        "seed-step | CPU ms / seed-step | FLOP-limit ms / seed-step | cost / limit | load |",
        "|---|---|---:|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in out["rows"]:
        c = r["config"]
        nets = (
            f"{'x'.join(map(str, c['actor_hidden']))} / {'x'.join(map(str, c['critic_hidden']))}"
            f"{' (twin)' if r['twin'] else ''}, {c['batch_size']}"
        )
        lines.append(
            f"| {r['env']} | {r['algo']} | {r['seeds']} | {nets} | {r['mflop_per_update']:.1f} "
            f"| {r['updates_per_step']:.2f} | {r['cpu_ms_per_step']:.3f} | "
            f"{r['limit_ms_per_step']:.3f} | {r['ratio']:.1f}x | "
            f"{', '.join(f'{v:.1f}' for v in r['load_average'])} |"
        )
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")


def main() -> None:
    """Command line (module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="FO-v0")
    ap.add_argument("--algos", nargs="+", default=["ddpg", "td3"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 10])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--out", type=Path, required=True, help="output stem (.json and .md)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from switched_marl.catalogue import load_system

    system = load_system(args.env)
    obs, act = system.state_dim + 1, system.control_dim
    gemm = {
        "64x256@256x256": gemm_rate(64, 256, 256),
        "10 x 64x256@256x256 (bmm)": gemm_rate(64, 256, 256, rows=10),
        f"64x{obs + act}@{obs + act}x256": gemm_rate(64, obs + act, 256),
        "64x256@256x1": gemm_rate(64, 256, 1),
        "1024^3": gemm_rate(1024, 1024, 1024),
    }
    out = {"machine": machine_summary(), "gemm": gemm, "rows": []}
    out["command"] = (
        f"python benchmarks/perf/flop_limit.py --env {args.env} --algos {' '.join(args.algos)}"
        f" --seeds {' '.join(map(str, args.seeds))} --episodes {args.episodes} --out {args.out}"
    )
    for algo in args.algos:
        for seeds in args.seeds:
            m = measure(args.env, algo, seeds, args.episodes)
            twin = int(m["config"].get("critics", 1)) == 2
            update, acting = update_flops(m["config"], obs, act, twin)
            per_step = m["updates"] / max(1, m["env_steps"])
            # the bulk of the work is the 256-wide layers: their measured rate is the limit
            rate = gemm["10 x 64x256@256x256 (bmm)" if seeds > 1 else "64x256@256x256"]
            limit_s = (per_step * update + acting) / rate
            cost_s = m["cpu_s"] / max(1, m["env_steps"])
            row = {"env": args.env, "algo": algo, "seeds": seeds, "twin": twin, **m}
            row |= {
                "mflop_per_update": update / 1e6,
                "updates_per_step": per_step,
                "cpu_ms_per_step": 1000 * cost_s,
                "limit_ms_per_step": 1000 * limit_s,
                "ratio": cost_s / limit_s,
            }
            out["rows"].append(row)
            print({k: row[k] for k in ("algo", "seeds", "cpu_ms_per_step", "ratio")}, flush=True)
            args.out.with_suffix(".json").write_text(json.dumps(out, indent=1) + "\n")
            write_md(out, args.out)


if __name__ == "__main__":
    main()
