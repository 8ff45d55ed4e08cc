"""SMATD3 seed 1 on FO-v0 (paper regime, 100 episodes, one row) with each of TD3's tricks
turned off in turn: the evaluation curve (every 20 episodes) of each variant::

    PYTHONPATH=. python benchmarks/results/maddpg/smatd3_seed1_ablation.py
"""

from __future__ import annotations

from switched_marl.training import train_lockstep

VARIANTS = ({}, {"target_noise": 0.0}, {"policy_delay": 1}, {"critics": 1})


def main() -> None:
    """Train each variant and print its curve."""
    for overrides in VARIANTS:
        result = train_lockstep(
            "FO-v0",
            "smatd3",
            seeds=[1],
            overrides=overrides,
            train_overrides={"episodes": 100, "eval_every": 20},
        )[0]
        print(overrides, [round(c["J"], 2) for c in result.curve], flush=True)


if __name__ == "__main__":
    main()
