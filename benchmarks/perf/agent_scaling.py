"""SMADDPG cost per env step and memory vs the number of agents (GRID-k, k^2 agents).

For every k in ``--ks`` (GRID-k-v0 has k x k regions, one agent each: 4 to 64 agents for
k = 2..8) a fresh subprocess builds SMADDPG (its preset defaults) and trains it for
``--episodes`` episodes in the paper's regime (one update of the acting agent per env
step, ``frames_per_batch = 1``) from random starts (``random_x0``, so many agents get
turns), one torch thread. It reports:

- env steps/s and updates/s of the training loop (evaluation excluded), and µs per env
  step split into the update part (the measured time of ``DDPGCore.update`` calls) and
  the rest (Collector: env step and every group's policy module; transition store);
- memory: resident set size after imports (baseline), after building the agents, and the
  peak over training (``ru_maxrss``); the analytic bytes of the agents' parameters
  (actor, critic, their targets) plus Adam's two moments, and of the replay storage.

Usage::

    python benchmarks/perf/agent_scaling.py --ks 2 3 4 5 6 7 8 --episodes 4 \
        --out benchmarks/results/perf/agent_scaling
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any


def _rss_mib() -> float:
    """Current resident set size of this process in MiB (Linux /proc)."""
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def worker(k: int, episodes: int, seed: int, policy_groups: str, group_map: str) -> dict[str, Any]:
    """Train SMADDPG on GRID-k-v0 in this process and measure it (see module docstring)."""
    import torch

    from switched_marl import training
    from switched_marl.algorithms.ddpg import DDPGCore
    from switched_marl.algorithms.presets import default_preset_path, resolve
    from switched_marl.algorithms.registry import get_algorithm
    from switched_marl.catalogue import load_system

    torch.set_num_threads(1)
    env_id = f"GRID-{k}-v0"
    system = load_system(env_id)
    # the env layout: the class attribute the runner reads (DDPGCore.group_map)
    cls = type("SMADDPG", (get_algorithm("smaddpg"),), {"group_map": group_map})
    overrides = {"frames_per_batch": 1, "updates_per_step": 1.0, "policy_groups": policy_groups}
    train_over = {"episodes": episodes, "eval_every": 0, "random_x0": True}
    config, _ = resolve(
        cls.config_class, env_id, default_preset_path("smaddpg"), overrides, train_over
    )
    rss_base = _rss_mib()
    torch.manual_seed(seed)
    algorithm = cls(system, config, seed=seed)
    rss_built = _rss_mib()

    update_time = [0.0]
    original = DDPGCore.update

    def timed_update(self: DDPGCore, i: int) -> dict[str, float]:
        t0 = time.perf_counter()
        try:
            return original(self, i)
        finally:
            update_time[0] += time.perf_counter() - t0

    DDPGCore.update = timed_update  # type: ignore[method-assign]
    try:
        res = training.train(
            env_id,
            "smaddpg",
            seed=seed,
            overrides=overrides,
            train_overrides=train_over,
            logger=None,
            algorithm=algorithm,
        )
    finally:
        DDPGCore.update = original  # type: ignore[method-assign]
    s = res.summary
    params = 0
    for loss in algorithm.losses:
        params += sum(p.numel() for p in loss.parameters())  # actor, critic and targets
    trainable = sum(
        p.numel()
        for opts in algorithm.optimizers
        for o in opts
        for g in o.param_groups
        for p in g["params"]
    )
    storage = 0
    for buf in algorithm.buffers:
        st = buf.storage
        if len(st) and getattr(st, "_storage", None) is not None:
            storage += sum(t.numel() * t.element_size() for t in st._storage.values(True, True))
    steps = s["env_steps"]
    train_s = steps / s["env_steps_per_s"] if s["env_steps_per_s"] else float("nan")
    visited = sum(1 for a in s["agents"].values() if a["turns"] > 0)
    return {
        "k": k,
        "policy_groups": policy_groups,
        "group_map": group_map,
        "agents": len(algorithm.agent_names),
        "agents_visited": visited,
        "episodes": s["episodes"],
        "env_steps": steps,
        "updates": s["updates"],
        "env_steps_per_s": s["env_steps_per_s"],
        "updates_per_s": s["updates_per_s"],
        "us_per_step": 1e6 * train_s / steps,
        "us_update_per_step": 1e6 * update_time[0] / steps,
        "us_rest_per_step": 1e6 * (train_s - update_time[0]) / steps,
        "us_per_update": 1e6 * update_time[0] / max(s["updates"], 1),
        "rss_base_mib": rss_base,
        "rss_built_mib": rss_built,
        "rss_peak_mib": _peak_rss_mib(),
        "model_mib": (params + 2 * trainable) * 4 / 2**20,  # float32 params + Adam m, v
        "replay_mib": storage / 2**20,
        "status": s["status"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ks", type=int, nargs="+", default=[2, 3, 4, 5, 6, 7, 8])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy-groups", nargs="+", default=["active"], choices=["all", "active"])
    ap.add_argument(
        "--group-maps",
        nargs="+",
        default=["one_group_per_agent", "all_in_one_group"],
        choices=["one_group_per_agent", "all_in_one_group"],
        help="env layouts: one group per region, or one stacked group (the default layout)",
    )
    ap.add_argument("--out", type=Path, default=None, help="write OUT.md and OUT.json")
    ap.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker is not None:
        out = worker(
            args.worker, args.episodes, args.seed, args.policy_groups[0], args.group_maps[0]
        )
        print(json.dumps(out))
        return

    from switched_marl.machine import machine_summary

    rows: list[dict[str, Any]] = []
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for k in args.ks:
        variants = [(gm, pg) for gm in args.group_maps for pg in args.policy_groups]
        reps: dict[tuple[str, str], list[dict[str, Any]]] = {v: [] for v in variants}
        for _ in range(args.repeats):
            for gm, pg in variants:  # alternated, so load drift hits all alike
                cmd = [sys.executable, __file__, "--worker", str(k)]
                cmd += ["--episodes", str(args.episodes), "--seed", str(args.seed)]
                cmd += ["--policy-groups", pg, "--group-maps", gm]
                proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
                if proc.returncode != 0:
                    raise SystemExit(f"GRID-{k}-v0 worker failed:\n{proc.stderr[-3000:]}")
                reps[gm, pg].append(json.loads(proc.stdout.strip().splitlines()[-1]))
        for (gm, pg), runs in reps.items():
            row = dict(runs[0])
            for key in (
                "env_steps_per_s",
                "updates_per_s",
                "us_per_step",
                "us_update_per_step",
                "us_rest_per_step",
                "us_per_update",
                "rss_peak_mib",
            ):
                row[key] = statistics.median(r[key] for r in runs)
            rows.append(row)
            print(
                f"GRID-{k} ({gm}, {pg}): {row['agents']} agents, {row['us_per_step']:.0f} us/step "
                f"(update {row['us_update_per_step']:.0f}, rest {row['us_rest_per_step']:.0f}), "
                f"peak RSS {row['rss_peak_mib']:.0f} MiB",
                flush=True,
            )
    if args.out is None:
        return
    cmd = (
        "python benchmarks/perf/agent_scaling.py "
        + " ".join(
            f"--{k} {' '.join(map(str, v)) if isinstance(v, list) else v}"
            for k, v in (
                ("ks", args.ks),
                ("episodes", args.episodes),
                ("repeats", args.repeats),
                ("policy-groups", args.policy_groups),
                ("group-maps", args.group_maps),
            )
        )
        + f" --out {args.out}"
    )
    lines = [
        "# SMADDPG scaling in the number of agents (GRID-k-v0, k x k agents)",
        "",
        f"Machine: {machine_summary()}.",
        "",
        f"Command: `{cmd}`",
        "",
        "Paper regime (one update of the acting agent per env step), SMADDPG preset "
        "defaults, random starts, 1 torch thread, one fresh process per k. `rest` = the "
        "training loop minus the updates (Collector env step, the policy, transition "
        "store). `group_map`: the env layout, one group per region or one stacked group "
        "with an agent dimension (TorchRL's ALL_IN_ONE_GROUP, the default). RSS in MiB: after imports, after building the agents, "
        "peak over training; model = parameters (actor, critic, targets) + Adam moments "
        "(float32); replay = allocated replay storage. Medians over repeats.",
        "",
        "| env | group_map | policy_groups | agents | visited | env steps | env steps/s | µs/step | update µs/step | "
        "rest µs/step | µs/update | RSS base | RSS built | RSS peak | model MiB | replay MiB |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| GRID-{r['k']}-v0 | {r['group_map']} | {r['policy_groups']} | {r['agents']} | {r['agents_visited']} | {r['env_steps']} | "
            f"{r['env_steps_per_s']:.0f} | {r['us_per_step']:.0f} | "
            f"{r['us_update_per_step']:.0f} | {r['us_rest_per_step']:.0f} | {r['us_per_update']:.0f} | "
            f"{r['rss_base_mib']:.0f} | {r['rss_built_mib']:.0f} | {r['rss_peak_mib']:.0f} | "
            f"{r['model_mib']:.2f} | {r['replay_mib']:.2f} |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    args.out.with_suffix(".json").write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
