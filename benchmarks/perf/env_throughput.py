"""Environment throughput (env-steps per second) of every adapter of one system.

Paths measured (random actions, uniform in the bounds; auto-reset at the horizon):

- raw AEC env (``aec_env``), numpy actions, PettingZoo loop;
- the AEC env through stock ``torchrl.envs.PettingZooWrapper`` and through
  ``FastPettingZooWrapper``, ``env.rollout(..., break_when_any_done=False)``;
- the native ``SwitchedTorchEnv`` at several batch sizes: plain rollout, and through
  ``torchrl.collectors.Collector`` (random policy);
- the Gymnasium env (``SwitchedControlEnv``), if present.

Each number is the median over ``--repeats`` timed runs (after one warm-up run), in
wall-clock time; the process CPU time is recorded beside it, since the 2-core machines
this runs on are often shared. Runs with ``torch.set_num_threads(1)`` and with torch's
default thread count.

    python benchmarks/perf/env_throughput.py --env MR-v0

writes ``benchmarks/results/perf/env_throughput.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parents[1] / "results" / "perf"


def _measure(run: Callable[[], int], repeats: int) -> dict[str, float]:
    """Median steps/s of ``run`` (which returns the env-steps it took) over repeats."""
    run()  # warm-up: caches, allocator, lazy imports
    walls, cpus, steps = [], [], 0
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        steps = run()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return {
        "steps_per_s": steps / statistics.median(walls),
        "steps_per_s_cpu": steps / statistics.median(cpus),
        "steps": steps,
    }


def _aec_loop(env_id: str, steps: int) -> Callable[[], int]:
    from switched_marl.envs.aec import aec_env

    env = aec_env(env_id)
    space = env.action_space(env.possible_agents[0])
    rng = np.random.default_rng(0)
    actions = rng.uniform(space.low, space.high, size=(steps, *space.shape)).astype(np.float32)

    def run() -> int:
        env.reset(seed=0)
        for k in range(steps):
            if env.truncations[env.agent_selection]:
                env.reset()
            env.step(actions[k])
        return steps

    return run


def _wrapped_rollout(env_id: str, fast: bool, steps: int) -> Callable[[], int]:
    from torchrl.envs import PettingZooWrapper

    from switched_marl.envs.aec import aec_env
    from switched_marl.envs.torchrl_wrap import FastPettingZooWrapper

    cls = FastPettingZooWrapper if fast else PettingZooWrapper
    env = cls(aec_env(env_id), use_mask=True, categorical_actions=False)

    def run() -> int:
        env.rollout(steps, break_when_any_done=False)
        return steps

    return run


def _native_rollout(env_id: str, batch: int, steps: int) -> Callable[[], int]:
    from switched_marl.envs.torchrl_env import SwitchedTorchEnv

    env = SwitchedTorchEnv(env_id, batch_size=(batch,))

    def run() -> int:
        env.rollout(steps, break_when_any_done=False)
        return steps * batch

    return run


def _native_collector(env_id: str, batch: int, steps: int) -> Callable[[], int]:
    from torchrl.collectors import Collector

    from switched_marl.envs.torchrl_env import SwitchedTorchEnv

    env = SwitchedTorchEnv(env_id, batch_size=(batch,))
    frames = steps * batch

    def run() -> int:
        collector = Collector(
            env,
            None,
            frames_per_batch=frames,
            total_frames=frames,
            auto_register_policy_transforms=False,
        )
        for _ in collector:
            pass
        collector.shutdown(close_env=False)
        return frames

    return run


def _gym_loop(env_id: str, steps: int) -> Callable[[], int] | None:
    try:
        from switched_marl.envs.gym_env import SwitchedControlEnv
    except ImportError:
        return None
    env = SwitchedControlEnv(env_id)
    rng = np.random.default_rng(0)
    space = env.action_space
    actions = rng.uniform(space.low, space.high, size=(steps, *space.shape)).astype(np.float32)

    def run() -> int:
        env.reset(seed=0)
        for k in range(steps):
            _, _, terminated, truncated, _ = env.step(actions[k])
            if terminated or truncated:
                env.reset()
        return steps

    return run


def _cases(env_id: str, batches: list[int], quick: bool) -> list[tuple[str, Any]]:
    s = 0.2 if quick else 1.0
    cases: list[tuple[str, Any]] = [
        ("raw AEC env (numpy actions)", lambda: _aec_loop(env_id, int(20000 * s))),
        ("AEC env + stock PettingZooWrapper", lambda: _wrapped_rollout(env_id, False, 400)),
        ("AEC env + FastPettingZooWrapper", lambda: _wrapped_rollout(env_id, True, 1000)),
        ("Gymnasium env", lambda: _gym_loop(env_id, int(20000 * s))),
    ]
    for b in batches:
        steps = max(200, int(200 * s)) if b >= 64 else 400
        cases.append(
            (
                f"native SwitchedTorchEnv, B={b}, rollout",
                lambda b=b, n=steps: _native_rollout(env_id, b, n),
            )
        )
        cases.append(
            (
                f"native SwitchedTorchEnv, B={b}, Collector",
                lambda b=b, n=steps: _native_collector(env_id, b, n),
            )
        )
    return cases


def _machine() -> dict[str, Any]:
    from switched_marl.machine import machine_summary

    return machine_summary()


def _markdown(env_id: str, machine: dict[str, Any], rows: list[dict[str, Any]], cmd: str) -> str:
    threads = sorted({r["threads"] for r in rows}, key=str)
    lines = [
        f"# Environment throughput: {env_id}",
        "",
        f"Command: `{cmd}`",
        "",
        f"Machine: {machine['cpu']}, {machine['cores']} cores; Python {machine['python']}, "
        f"torch {machine['torch']}, torchrl {machine['torchrl']}, "
        f"tensordict {machine['tensordict']}; {machine['date']}; "
        f"load average at start {machine['load_average']}.",
        "",
        "Env-steps per second (one step of one copy of the system), random actions, median "
        "of the repeats; *wall* is elapsed time, *cpu* the process CPU time (the machine is "
        "shared, so wall can be lower than what the code does on an idle machine).",
        "",
        "| path | " + " | ".join(f"threads={t} wall | threads={t} cpu" for t in threads) + " |",
        "|---|" + "---:|" * (2 * len(threads)),
    ]
    for name in dict.fromkeys(r["path"] for r in rows):
        cells = []
        for t in threads:
            r = next((r for r in rows if r["path"] == name and r["threads"] == t), None)
            if r is None or r.get("skipped"):
                cells += ["n/a", "n/a"]
            else:
                cells += [f"{r['steps_per_s']:,.0f}", f"{r['steps_per_s_cpu']:,.0f}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and write the markdown table and JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="MR-v0", help="catalogue id (default MR-v0)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per case")
    parser.add_argument("--batches", default="1,64,1024,4096", help="native batch sizes")
    parser.add_argument("--quick", action="store_true", help="shorter runs (smoke test)")
    parser.add_argument("--out", type=Path, default=RESULTS, help="output folder")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")
    batches = [int(b) for b in args.batches.split(",")]
    default_threads = torch.get_num_threads()
    machine = _machine()
    rows = []
    for threads in sorted({1, default_threads}):
        torch.set_num_threads(threads)
        for name, make in _cases(args.env, batches, args.quick):
            run = make()
            if run is None:
                rows.append({"path": name, "threads": threads, "skipped": True})
                print(f"[threads={threads}] {name}: skipped (not available)")
                continue
            res = _measure(run, args.repeats)
            rows.append({"path": name, "threads": threads, **res})
            print(
                f"[threads={threads}] {name}: {res['steps_per_s']:,.0f} steps/s wall, "
                f"{res['steps_per_s_cpu']:,.0f} cpu",
                flush=True,
            )
    torch.set_num_threads(default_threads)
    given = sys.argv[1:] if argv is None else argv
    cmd = " ".join(["python benchmarks/perf/env_throughput.py", *given])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "env_throughput.md").write_text(_markdown(args.env, machine, rows, cmd))
    payload = {"env": args.env, "repeats": args.repeats, "machine": machine, "rows": rows}
    (args.out / "env_throughput.json").write_text(json.dumps(payload, indent=2) + "\n")
    print(f"wrote {args.out / 'env_throughput.md'}")


if __name__ == "__main__":
    main()
