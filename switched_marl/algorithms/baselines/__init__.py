"""Model-based references: zero control, switching LQR and receding-horizon hybrid MPC.

They know the card's dynamics and costs (never its reference optimum), do not train, and
are labelled apart from the learners on every leaderboard ("model-based: knows the
dynamics"); ``switched-marl train`` / ``bench`` run one evaluation episode of each
(:func:`run_model_based`) and report its compute beside its J. The configs import without
torch; the controllers are imported on first use.
"""

from __future__ import annotations

from typing import Any

from switched_marl.algorithms.baselines.config import LQRConfig, MPCConfig, ZeroConfig

__all__ = [
    "LQR",
    "MPC",
    "LQRConfig",
    "MPCConfig",
    "ModelBasedController",
    "Zero",
    "ZeroConfig",
    "is_model_based",
    "riccati_gains",
    "run_model_based",
    "without_reference",
]

#: the torch-backed names and their modules, imported on first use (PEP 562)
_LAZY = {
    "LQR": "controllers",
    "ModelBasedController": "controllers",
    "Zero": "controllers",
    "riccati_gains": "controllers",
    "without_reference": "controllers",
    "MPC": "mpc",
    "is_model_based": "run",
    "run_model_based": "run",
}


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    globals()[name] = value
    return value
