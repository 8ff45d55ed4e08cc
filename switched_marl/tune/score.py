"""The score a tuning study ranks a run by: relative to zero control, never to J*."""

from __future__ import annotations

import math
from typing import Any

__all__ = ["TUNING_SCORE", "tuning_score"]

#: The score a trial's seeds are tuned on, stored with every study (a study made with
#: another score is refused on resume).
TUNING_SCORE = "1 - J / J_zero (the card's zero-control cost; no J*)"


def tuning_score(J: Any, J_zero: float) -> float | None:
    """A run's tuning score ``1 - J / J_zero``: 0 = zero control, 1 = J = 0 (None for a
    missing or non-finite J). It reads only the card's zero-control cost, never J* (the
    normalised score's floor and the pruner's medians would otherwise depend on it), and
    ranks the runs of one env exactly as their cost J does."""
    if isinstance(J, bool) or not isinstance(J, int | float) or not math.isfinite(J):
        return None
    return 1.0 - float(J) / J_zero
