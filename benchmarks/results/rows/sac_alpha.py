"""The entropy temperature a SAC-family run ends with, beside its J: one run per
(env, algorithm) at the quick suite's regime (the ``quick_sac.toml`` overrides), seed 0,
`paper` preset; one JSON line each.

    PYTHONPATH=. nice python benchmarks/results/rows/sac_alpha.py --algos sac smasac isac
"""

from __future__ import annotations

import argparse
import json

from switched_marl.training import train

#: the quick suite's update regime per env (benchmarks/results/rows/quick_sac.toml)
REGIME = {
    "FO-v0": {"frames_per_batch": 100, "updates_per_step": 0.25},
    "MR-v0": {"frames_per_batch": 200, "updates_per_step": 0.1},
}


def main() -> None:
    """Train each (env, algorithm) once and print its J and final temperatures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--algos", nargs="+", default=["sac", "smasac", "isac"])
    ap.add_argument("--envs", nargs="+", default=list(REGIME))
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    for env in args.envs:
        for algo in args.algos:
            result = train(
                env,
                algo,
                seed=args.seed,
                overrides=REGIME[env],
                train_overrides={"episodes": args.episodes, "eval_every": 0, "num_envs": 10},
                logger=None,
            )
            core = result.algorithm
            line = {
                "env": env,
                "algo": algo,
                "seed": args.seed,
                "J": result.summary["final"]["J"],
                "alpha": dict(zip(core.agent_names, core.alpha_row(0), strict=True)),
            }
            print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
