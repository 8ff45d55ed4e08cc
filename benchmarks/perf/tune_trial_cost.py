"""What one tuning trial costs: ``train_lockstep`` of 3 tuning seeds in the paper regime.

Usage: ``python benchmarks/perf/tune_trial_cost.py EPISODES [OUT.json]``. Trains FO-v0 and
MR-v0 x DDPG, SMADDPG, IDDPG (each preset's widths, and FO SMADDPG at 256 x 256, the
widest per-region nets the search space allows at depth 2) on seeds 1000-1002 for
EPISODES episodes and writes the wall times with the machine record (docs/protocol.md).
"""

import json
import sys
import time

from switched_marl.machine import machine_summary
from switched_marl.training import train_lockstep

CASES = [
    ("FO-v0", "smaddpg", {}),
    ("FO-v0", "iddpg", {}),
    ("FO-v0", "ddpg", {}),
    ("FO-v0", "smaddpg", {"actor_hidden": [256, 256], "critic_hidden": [256, 256]}),
    ("MR-v0", "smaddpg", {}),
    ("MR-v0", "iddpg", {}),
    ("MR-v0", "ddpg", {}),
]


def main() -> None:
    episodes = int(sys.argv[1])
    path = sys.argv[2] if len(sys.argv) > 2 else f"tune_trial_cost_{episodes}.json"
    seeds = [1000, 1001, 1002]
    out = {"machine": machine_summary(), "episodes": episodes, "seeds": seeds, "rows": []}
    for env, algo, overrides in CASES:
        t0 = time.perf_counter()
        results = train_lockstep(
            env,
            algo,
            seeds=seeds,
            overrides=overrides,
            train_overrides={"episodes": episodes, "eval_every": episodes},
        )
        row = {
            "env": env,
            "algo": algo,
            "overrides": overrides,
            "wall_s": round(time.perf_counter() - t0, 1),
            "scores": [r.summary["final"].get("normalized_score") for r in results],
        }
        out["rows"].append(row)
        print(row, flush=True)
        with open(path, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
