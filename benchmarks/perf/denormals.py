"""Denormal floats in training: how many there are, what they cost, what flushing changes.

A ReLU unit that stops receiving gradient leaves its Adam moments decaying
geometrically; float32 rounding then holds them at a few units of the smallest denormal
(``0.9 * 4 ulp`` rounds back to ``4 ulp``), and x86 does arithmetic on denormals through
a slow microcode path. :func:`switched_marl.training.numerics.training_numerics` turns on
flush-to-zero for training runs (the default). This script measures:

1. ``adam``: one fused Adam step over a (10 x 256 x 256) parameter whose moments are
   stuck denormal for a fraction of the entries, with flushing off and on (median ms).
2. ``run``: real training runs (``switched_marl.training.train``, or ``train_lockstep`` with
   ``--lockstep S``), the same seed with flushing on and off, one after the other in one
   process: wall time, the fraction of denormal Adam moments at the end of the run
   without flushing (plain path), and whether the two runs' final parameters and J are
   bitwise equal.

    python benchmarks/perf/denormals.py --env FO-v0 --algo ddpg --episodes 150 \
        --out benchmarks/results/perf/denormals
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from switched_marl.machine import machine_line, machine_summary
from switched_marl.training.api import train, train_lockstep

#: the smallest normal float32; nonzero values below it are denormal
TINY = torch.finfo(torch.float32).tiny


def adam_step_ms(fraction: float, flush: bool, repeats: int = 30) -> float:
    """Median ms of a fused Adam step whose moments are denormal on ``fraction``."""
    torch.set_flush_denormal(False)  # the moments below must be stored as denormals
    torch.manual_seed(0)
    p = torch.nn.Parameter(torch.randn(10 * 256 * 256))
    opt = torch.optim.Adam([p], lr=1e-4, fused=True)
    grad = torch.randn_like(p) * 1e-3
    k = int(fraction * p.numel())
    grad[:k] = 0.0  # dead units: no gradient
    p.grad = grad
    opt.step()
    state = opt.state[p]
    # where float32 rounding holds decaying moments (beta1 = 0.9, beta2 = 0.999)
    state["exp_avg"][:k] = 4 * 2.0**-149
    state["exp_avg_sq"][:k] = 499 * 2.0**-149
    torch.set_flush_denormal(flush)
    try:
        for _ in range(3):
            opt.step()
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            opt.step()
            times.append(time.perf_counter() - t)
    finally:
        torch.set_flush_denormal(False)
    return 1e3 * statistics.median(times)


def denormal_fraction(algorithm: Any) -> float | None:
    """Fraction of the Adam moments of ``algorithm``'s optimisers that are denormal."""
    optimizers = getattr(algorithm, "optimizers", None)
    if not optimizers:
        return None
    total = denormal = 0
    for per_learner in optimizers:
        for opt in per_learner:
            for state in opt.state.values():
                for name in ("exp_avg", "exp_avg_sq"):
                    value = state.get(name)
                    if value is None:
                        continue
                    total += value.numel()
                    denormal += int(((value.abs() < TINY) & (value != 0)).sum())
    return denormal / total if total else None


def one_run(args: argparse.Namespace, flush: bool) -> dict[str, Any]:
    """Train once; wall time, final J, parameters and the denormal fraction."""
    overrides = {"episodes": args.episodes, "eval_every": 0}
    t = time.perf_counter()
    if args.lockstep:
        results = train_lockstep(
            args.env,
            args.algo,
            seeds=list(range(args.lockstep)),
            train_overrides=overrides,
            flush_denormal=flush,
        )
    else:
        results = [
            train(
                args.env,
                args.algo,
                seed=0,
                train_overrides=overrides,
                logger=None,
                flush_denormal=flush,
            )
        ]
    wall = time.perf_counter() - t
    params = {
        f"{i}.{net}.{k}": v.detach().clone()
        for i, r in enumerate(results)
        for net, sd in r.algorithm.state_dicts().items()
        for k, v in sd.items()
    }
    return {
        "flush": flush,
        "wall_s": wall,
        "J": [r.summary["final"]["J"] for r in results],
        "updates": sum(int(r.summary["updates"]) for r in results),
        # the lockstep trainer steps its own stacked moments; the plain path's are read
        "denormal_fraction": None if args.lockstep else denormal_fraction(results[0].algorithm),
        "params": params,
    }


def render(payload: dict[str, Any]) -> str:
    """The markdown report."""
    m = payload["machine"]
    lines = [
        "# Denormal floats in training (flush-to-zero on / off)",
        "",
        f"{machine_line(m)} 1 torch thread.",
        "",
        f"Command: `{payload['command']}`",
        "",
        "## One fused Adam step, 10 x 256 x 256 parameters (median ms)",
        "",
        "| moments stuck denormal | flush off | flush on | off / on |",
        "|---:|---:|---:|---:|",
    ]
    for row in payload["adam"]:
        lines.append(
            f"| {100 * row['fraction']:.0f} % | {row['off_ms']:.3f} | {row['on_ms']:.3f} | "
            f"{row['off_ms'] / row['on_ms']:.1f}x |"
        )
    r = payload["run"]
    lines += [
        "",
        f"## Training run: {r['env']} {r['algo']}, {r['episodes']} episodes, "
        + (f"lockstep S={r['lockstep']}" if r["lockstep"] else "plain path, seed 0"),
        "",
        "| flush | wall s | updates | final J | denormal Adam moments at the end |",
        "|---|---:|---:|---|---:|",
    ]
    for row in r["rows"]:
        frac = row["denormal_fraction"]
        lines.append(
            f"| {'on' if row['flush'] else 'off'} | {row['wall_s']:.1f} | {row['updates']} | "
            f"{', '.join(f'{j:.6f}' for j in row['J'])} | "
            f"{'-' if frac is None else f'{100 * frac:.1f} %'} |"
        )
    lines += [
        "",
        f"- Wall time off / on: **{r['speedup']:.2f}x**.",
        f"- Final parameters bitwise equal: **{r['params_equal']}**; final J bitwise equal: "
        f"**{r['J_equal']}**.",
        "- The runs ran one after the other in one process on a shared machine: the ratio "
        "is what carries over, within the noise of the load.",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="FO-v0")
    parser.add_argument("--algo", default="ddpg")
    parser.add_argument("--episodes", type=int, default=150)
    parser.add_argument("--lockstep", type=int, default=0, help="seeds in lockstep (0: plain)")
    parser.add_argument("--fractions", type=float, nargs="+", default=[0.0, 0.01, 0.1, 0.3])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    command = "python benchmarks/perf/denormals.py " + " ".join(
        f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
        for k, v in vars(args).items()
        if v is not None
    )
    payload: dict[str, Any] = {"machine": machine_summary(), "command": command, "adam": []}
    for fraction in args.fractions:
        row = {
            "fraction": fraction,
            "off_ms": adam_step_ms(fraction, False),
            "on_ms": adam_step_ms(fraction, True),
        }
        payload["adam"].append(row)
        print(json.dumps(row), flush=True)
    rows = []
    for flush in (True, False):
        row = one_run(args, flush)
        rows.append(row)
        print({k: v for k, v in row.items() if k != "params"}, flush=True)
    on, off = rows
    payload["run"] = {
        "env": args.env,
        "algo": args.algo,
        "episodes": args.episodes,
        "lockstep": args.lockstep,
        "rows": [{k: v for k, v in row.items() if k != "params"} for row in rows],
        "speedup": off["wall_s"] / on["wall_s"],
        "params_equal": on["params"].keys() == off["params"].keys()
        and all(torch.equal(on["params"][k], off["params"][k]) for k in on["params"]),
        "J_equal": on["J"] == off["J"],
    }
    text = render(payload)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".json").write_text(json.dumps(payload, indent=2) + "\n")
        args.out.with_suffix(".md").write_text(text)


if __name__ == "__main__":
    main()
