"""The suite's two scores, defined once: optimality gap and normalised score."""

from __future__ import annotations

import math

__all__ = ["normalized_score", "optimality_gap"]


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def optimality_gap(J: float, J_star: float) -> float:
    """``J / J_star - 1`` (0 = optimal); needs ``J_star > 0``."""
    j, js = _finite("J", J), _finite("J_star", J_star)
    if js <= 0.0:
        raise ValueError(f"optimality_gap needs J_star > 0, got J_star={J_star!r}")
    return j / js - 1.0


def normalized_score(J: float, J_zero: float, J_star: float) -> float:
    """``(J_zero - J) / (J_zero - J_star)``: 1 = optimal, 0 = no better than zero control."""
    j, jz, js = _finite("J", J), _finite("J_zero", J_zero), _finite("J_star", J_star)
    if not jz > js:
        raise ValueError(
            f"normalized_score needs J_zero > J_star, got J_zero={J_zero!r}, J_star={J_star!r}"
        )
    return (jz - j) / (jz - js)
