"""Stable-Baselines3 TD3 on a Gymnasium env of the suite, horizon as truncation vs termination.

Issue 23: the envs used to report the horizon t = tf as a time-limit truncation, so SB3's
replay buffer (``handle_timeout_termination=True``) bootstrapped past tf. This script trains
SB3's TD3 with its defaults except ``gamma`` (1 by default: the objective is undiscounted)
for the same seeds and budget with ``horizon_signal="truncated"`` (the old signal, still
available as an option) and ``"terminated"`` (the default now), then evaluates the
deterministic policy from the card's x0: J = -return, gap = J / J* - 1.

    nice python benchmarks/perf/sb3_td3.py --env FO-v0 --steps 10000 --seeds 0 1 2

prints one row per run and a mean per signal, as a Markdown table (``--out FILE`` also
writes it). Needs ``pip install stable-baselines3`` (in the ``test`` extra).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch


def evaluate(model: object, env_id: str) -> float:
    """J of the deterministic policy from the card's x0 (minus the episode's return)."""
    env = gym.make(f"switched_marl/{env_id}")
    obs, _ = env.reset(seed=0)
    total, done = 0.0, False
    while not done:
        action, _ = model.predict(obs, deterministic=True)  # type: ignore[attr-defined]
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        done = terminated or truncated
    return -total


def run(env_id: str, signal: str, seed: int, steps: int, gamma: float) -> dict[str, float]:
    """Train TD3 (SB3 defaults, ``gamma``) for ``steps`` steps; return J and wall time."""
    from stable_baselines3 import TD3

    env = gym.make(f"switched_marl/{env_id}", horizon_signal=signal)
    model = TD3("MlpPolicy", env, gamma=gamma, seed=seed, device="cpu", verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    return {"J": evaluate(model, env_id), "wall_s": time.perf_counter() - start}


def main() -> None:
    """Parse the arguments, run every (signal, seed) and print the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="FO-v0")
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--gamma", type=float, default=1.0)
    p.add_argument("--signals", nargs="+", default=["truncated", "terminated"])
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    import switched_marl.envs  # noqa: F401  (registers the Gymnasium ids)
    from switched_marl.catalogue import load_system

    j_star = float(load_system(args.env).reference["J_star"])
    lines = [
        f"SB3 TD3 on {args.env}, {args.steps} steps, gamma {args.gamma}, J* = {j_star:.6g}",
        "",
        "| horizon signal | seed | J | gap | wall s |",
        "|---|---|---|---|---|",
    ]
    summary = []
    for signal in args.signals:
        js = []
        for seed in args.seeds:
            r = run(args.env, signal, seed, args.steps, args.gamma)
            js.append(r["J"])
            gap = r["J"] / j_star - 1
            lines.append(
                f"| {signal} | {seed} | {r['J']:.4f} | {100 * gap:.1f} % | {r['wall_s']:.0f} |"
            )
            print(lines[-1], flush=True)
        mean = statistics.fmean(js)
        summary.append(
            f"| {signal} | mean of {len(js)} | {mean:.4f} | {100 * (mean / j_star - 1):.1f} % "
            f"(median {100 * (float(np.median(js)) / j_star - 1):.1f} %) | |"
        )
    lines += summary
    text = "\n".join(lines)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
