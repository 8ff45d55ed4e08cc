"""The lockstep trainer's speed levers, each measured against the code without it.

Levers (``switched_marl.training``):

- ``loss``: the stacked ``DDPGLoss`` as ``torch.vmap`` over the rows (``vmap``, the old
  path) or as one call on a row-wise copy of the loss module whose linear layers multiply
  every row at once (``rowwise``, the default). The two give bitwise equal runs
  (``tests/test_train_throughput.py``), so only time differs.
- ``heap``: glibc's default malloc (``default``) or
  :func:`~switched_marl.training.numerics.keep_heap` (``kept``, the default: freed memory stays in the heap, so a step's
  tensors do not fault in fresh pages). Process-wide, so every measurement runs in a
  fresh subprocess; the ``default`` ones replace ``keep_heap`` by a no-op before training.

Each (env, algorithm) runs ``train_lockstep`` with S seeds for ``--episodes`` episodes
(the paper's regime: the Table I presets, one update of the acting learner per env step,
``eval_every = 0``), once per variant per repeat, the variants alternated so that load
drift hits them alike. Reported per variant: the median training wall time
(``summary["wall_time_s"]``), ms per learner-update (wall time over the seeds' updates),
the process's minor page faults during training (``getrusage``), and the ratio to the
``vmap + default`` variant measured in the same run. Usage::

    python benchmarks/perf/lockstep_levers.py --envs MR-v0 FO-v0 --seeds 10 \
        --episodes 10 --repeats 3 --out benchmarks/results/perf/lockstep_levers
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

from switched_marl.machine import machine_line

#: (loss, heap) variants; the first is the baseline the ratios are taken against
VARIANTS = (("vmap", "default"), ("rowwise", "default"), ("rowwise", "kept"))
ALGOS = ("ddpg", "smaddpg", "iddpg")

_CHILD = """
import json, resource, sys
import torch
from switched_marl.training import numerics
from switched_marl.training.api import train_lockstep
env_id, algo, seeds, episodes, loss, heap = json.loads(sys.argv[1])
if heap == "default":
    numerics.keep_heap = lambda: False  # training_numerics calls it by this name
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
res = train_lockstep(
    env_id, algo, seeds=list(range(seeds)), loss=loss,
    train_overrides={"episodes": episodes, "eval_every": 0},
)
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
s = res[0].summary
print(json.dumps({
    "wall_s": s["wall_time_s"],
    "updates": sum(r.summary["updates"] for r in res),
    "statuses": sorted({r.summary["status"] for r in res}),
    "minor_faults": faults,
    "J": [r.summary["final"]["J"] for r in res],
}))
"""


def measure(env_id: str, algo: str, seeds: int, episodes: int, loss: str, heap: str) -> dict:
    """One variant in a fresh process (the heap setting is process-wide)."""
    args = json.dumps([env_id, algo, seeds, episodes, loss, heap])
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, args], capture_output=True, text=True, check=False
    )
    if out.returncode != 0:
        raise RuntimeError(f"{env_id} {algo} {loss}/{heap} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    """Measure every variant of every (env, algorithm); write ``<out>.json`` and ``.md``."""
    from switched_marl.machine import machine_summary

    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--envs", nargs="+", default=["MR-v0", "FO-v0"])
    ap.add_argument("--algos", nargs="+", default=list(ALGOS))
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/results/perf/lockstep_levers")
    args = ap.parse_args()
    info = machine_summary()
    rows: list[dict[str, Any]] = []
    for env_id in args.envs:
        for algo in args.algos:
            runs: dict[tuple[str, str], list[dict]] = {v: [] for v in VARIANTS}
            for rep in range(args.repeats):
                for variant in VARIANTS:
                    r = measure(env_id, algo, args.seeds, args.episodes, *variant)
                    runs[variant].append(r)
                    print(
                        f"{env_id} {algo} {'+'.join(variant)} rep {rep}: {r['wall_s']:.1f} s "
                        f"{1e3 * r['wall_s'] / r['updates']:.3f} ms/learner-update "
                        f"{r['minor_faults']} faults",
                        flush=True,
                    )
            base = statistics.median(r["wall_s"] for r in runs[VARIANTS[0]])
            for (loss, heap), rs in runs.items():
                wall = statistics.median(r["wall_s"] for r in rs)
                same = all(r["J"] == runs[VARIANTS[0]][i]["J"] for i, r in enumerate(rs))
                rows.append(
                    {
                        "env": env_id,
                        "algo": algo,
                        "loss": loss,
                        "heap": heap,
                        "seeds": args.seeds,
                        "episodes": args.episodes,
                        "repeats": args.repeats,
                        "wall_s": wall,
                        "walls_s": [r["wall_s"] for r in rs],
                        "ms_per_learner_update": 1e3 * wall / rs[0]["updates"],
                        "minor_faults": statistics.median(r["minor_faults"] for r in rs),
                        "ratio_to_baseline": wall / base,
                        "same_final_J_as_baseline": same,
                        "statuses": sorted({s for r in rs for s in r["statuses"]}),
                    }
                )
    cmd = (
        f"python benchmarks/perf/lockstep_levers.py --envs {' '.join(args.envs)} "
        f"--algos {' '.join(args.algos)} --seeds {args.seeds} --episodes {args.episodes} "
        f"--repeats {args.repeats} --out {args.out}"
    )
    payload = {
        "machine": info,
        "load_average_end": machine_summary()["load_average"],
        "command": cmd,
        "rows": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(payload, indent=2) + "\n")
    out.with_suffix(".md").write_text(render(payload))
    print(render(payload))


def render(payload: dict[str, Any]) -> str:
    """The markdown report of a run's payload."""
    m = payload["machine"]
    lines = [
        "# Lockstep speed levers, each against the code without it",
        "",
        f"{machine_line(m)} Load average at end {payload['load_average_end']}. One torch "
        "thread per process.",
        "",
        f"Command: `{payload['command']}`",
        "",
        "Each row: medians over the repeats of `train_lockstep` (S seeds, the paper's "
        "regime, no evaluation but the final one), the variants alternated, each in a fresh "
        "process. `ratio`: wall time over the `vmap + default` variant's of the same "
        "(env, algorithm). `same J`: every seed's final J equal to the baseline's "
        "(bitwise, as floats).",
        "",
        "| env | algo | loss | heap | S | episodes | wall s | ms / learner-update | "
        "minor page faults | ratio | same J |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in payload["rows"]:
        lines.append(
            f"| {r['env']} | {r['algo']} | {r['loss']} | {r['heap']} | {r['seeds']} | "
            f"{r['episodes']} | {r['wall_s']:.1f} | {r['ms_per_learner_update']:.3f} | "
            f"{r['minor_faults']:.0f} | {r['ratio_to_baseline']:.3f} | "
            f"{'yes' if r['same_final_J_as_baseline'] else 'no'} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
