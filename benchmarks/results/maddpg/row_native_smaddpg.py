"""The row-native core configured as SMADDPG (TD3's tricks off, the ``smaddpg`` preset),
FO-v0, seeds 0-2 stacked, 100 episodes in the paper's regime: the evaluation curve
(every 20 episodes) of each seed::

    PYTHONPATH=. python benchmarks/results/maddpg/row_native_smaddpg.py
"""

from __future__ import annotations

from pathlib import Path

from switched_marl.algorithms.offpolicy.core import RowActorCritic
from switched_marl.training import train_lockstep

ROOT = Path(__file__).resolve().parents[3]


def main() -> None:
    """Train the three rows and print each seed's curve."""
    results = train_lockstep(
        "FO-v0",
        RowActorCritic,
        seeds=[0, 1, 2],
        preset=ROOT / "algorithms" / "smaddpg.toml",
        overrides={"agents": "per_region"},
        train_overrides={"episodes": 100, "eval_every": 20},
    )
    for seed, result in enumerate(results):
        print(seed, [(c["episode"], round(c["J"], 3)) for c in result.curve])


if __name__ == "__main__":
    main()
