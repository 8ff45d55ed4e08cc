"""The evaluation start states of a card: a fixed draw from its x0 distribution, each with
its own reference optimum, and the score of a policy over them (the second score column).

The draw is deterministic: :data:`N_STARTS` states from the card's ``x0_distribution``
box by a Latin hypercube (scipy's ``qmc.LatinHypercube`` on
``numpy.random.default_rng([START_SEED, crc32(card id)])``): each state is uniform in the
box and, per coordinate, one state falls in each of N equal slices, so eight states cover
the box instead of clustering by chance (a plain uniform draw put seven of FO-v0's eight
in [1.9, 2.5] of [0, 3]). Every card has its own states, and they never change unless the
card's version or box does. The states are a property of the card (its start distribution), not of any learner
or of the optimum; no training or tuning setting reads them.

Each state's optimum is computed by the reference solver's public entry point
(:func:`switched_marl.optimal.store.compute_reference`) on the card with that x0. Where the
solver certifies it the status is ``optimal``; otherwise J* is the best trajectory found, an
``upper_bound`` (with its certified lower bound), and gaps against it are gaps to the best
known. The file is JSON, ``reference/<ID>.starts.json`` beside the card (next to the
trajectory ``reference/<ID>.npz``), read with :func:`load_starts`, which validates every
field; nothing in it is executed.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from switched_marl.systems import SwitchedSystem

__all__ = [
    "FORMAT",
    "N_STARTS",
    "START_SEED",
    "StartsError",
    "compute_starts",
    "draw_starts",
    "load_starts",
    "score_run_starts",
    "score_starts",
    "starts_path",
    "write_starts",
]

#: Start states per card.
N_STARTS = 8
#: The first word of every card's draw seed (the second is the crc32 of the card id).
START_SEED = 43
#: The file format's version (its ``format`` field).
FORMAT = 1


class StartsError(ValueError):
    """A start-state file that cannot be used (its message names the file and field)."""


def starts_path(system: SwitchedSystem) -> Path:
    """Where the card's start-state file lives: ``reference/<ID>.starts.json`` beside it."""
    return Path(system.card_path).parent / "reference" / f"{system.id}.starts.json"


def draw_starts(system: SwitchedSystem, n: int = N_STARTS) -> np.ndarray:
    """The card's ``n`` evaluation start states (``(n, state_dim)``, module docstring)."""
    if system.x0_distribution is None:
        raise StartsError(f"{system.card_path}: field x0_distribution: missing (no draw)")
    low, high = (np.asarray(b, dtype=np.float64) for b in system.x0_distribution)
    from scipy.stats import qmc

    rng = np.random.default_rng([START_SEED, zlib.crc32(system.id.encode())])
    unit = qmc.LatinHypercube(d=system.state_dim, rng=rng).random(n)
    return low + (high - low) * unit


def _with_x0(system: SwitchedSystem, x0: np.ndarray) -> SwitchedSystem:
    return dataclasses.replace(system, x0=np.asarray(x0, dtype=np.float64))


def compute_starts(
    system: SwitchedSystem,
    time_limit: float = 60.0,
    miqp_time_limit: float = 0.0,
    n: int = N_STARTS,
    progress: Any = None,
) -> dict[str, Any]:
    """Solve the card from each of its start states; return the file's content.

    ``time_limit`` and ``miqp_time_limit`` are per state (as ``switched-marl optimal``).
    ``progress``, if given, is called with each state's entry as it is solved.
    """
    from switched_marl.optimal.store import compute_reference

    entries = []
    for i, x0 in enumerate(draw_starts(system, n)):
        ref, _ = compute_reference(
            _with_x0(system, x0), time_limit=time_limit, miqp_time_limit=miqp_time_limit
        )
        entry = {
            "index": i,
            "x0": [float(v) for v in x0],
            "status": ref["status"],
            "J_star": float(ref["J_star"]),
            "lower_bound": float(ref["lower_bound"]),
            "J_zero": float(ref["J_zero"]),
            "certified_by": ref["certified_by"],
            "seconds": float(ref["seconds"]),
            "time_limit": float(ref["time_limit"]),
        }
        entries.append(entry)
        if progress is not None:
            progress(entry)
    low, high = system.x0_distribution  # draw_starts checked it exists
    return {
        "format": FORMAT,
        "env_id": system.id,
        "env_version": system.version,
        "x0_low": [float(v) for v in low],
        "x0_high": [float(v) for v in high],
        "draw": (
            f"{n} states by a Latin hypercube of the x0_distribution box, scipy "
            f"qmc.LatinHypercube on numpy default_rng([{START_SEED}, crc32(env_id)]) "
            "(switched_marl.optimal.eval_starts)"
        ),
        "solver": ref["solver"],
        "method": "switched_marl.optimal.store.compute_reference from each start state",
        "date": datetime.date.today().isoformat(),
        "starts": entries,
    }


def write_starts(system: SwitchedSystem, content: dict[str, Any]) -> Path:
    """Write ``content`` (from :func:`compute_starts`) to :func:`starts_path`; validated
    first, so a file on disk always loads."""
    path = starts_path(system)
    _validate(content, system, path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content, indent=2) + "\n", encoding="utf-8")
    return path


def _field(path: Path, name: str, value: Any, why: str) -> StartsError:
    return StartsError(f"{path}: field {name}: {why}, got {value!r}")


def _number(path: Path, name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise _field(path, name, value, "expected a finite number")
    return float(value)


def _vector(path: Path, name: str, value: Any, dim: int) -> list[float]:
    if not isinstance(value, list) or len(value) != dim:
        raise _field(path, name, value, f"expected a list of {dim} numbers")
    return [_number(path, f"{name}[{i}]", v) for i, v in enumerate(value)]


def _validate(data: Any, system: SwitchedSystem, path: Path) -> None:
    if not isinstance(data, dict):
        raise StartsError(f"{path}: expected a JSON object, got {type(data).__name__}")
    if data.get("format") != FORMAT:
        raise _field(path, "format", data.get("format"), f"expected {FORMAT}")
    if data.get("env_id") != system.id:
        raise _field(path, "env_id", data.get("env_id"), f"expected {system.id!r}")
    if data.get("env_version") != system.version:
        raise _field(
            path, "env_version", data.get("env_version"), f"stale: the card is v{system.version}"
        )
    low, high = system.x0_distribution or (None, None)
    n = system.state_dim
    for name, card in (("x0_low", low), ("x0_high", high)):
        stored = _vector(path, name, data.get(name), n)
        if card is None or not np.allclose(stored, card, rtol=0, atol=1e-12):
            raise _field(path, name, stored, "stale: the card's x0_distribution differs")
    starts = data.get("starts")
    if not isinstance(starts, list) or not starts:
        raise _field(path, "starts", starts, "expected a non-empty list")
    for i, entry in enumerate(starts):
        where = f"starts[{i}]"
        if not isinstance(entry, dict):
            raise _field(path, where, entry, "expected an object")
        _vector(path, f"{where}.x0", entry.get("x0"), n)
        if entry.get("status") not in ("optimal", "upper_bound"):
            raise _field(
                path, f"{where}.status", entry.get("status"), "expected optimal|upper_bound"
            )
        j_star = _number(path, f"{where}.J_star", entry.get("J_star"))
        if j_star <= 0:
            raise _field(path, f"{where}.J_star", j_star, "expected > 0 (the gap divides by it)")
        for key in ("lower_bound", "J_zero"):
            _number(path, f"{where}.{key}", entry.get(key))


def load_starts(system: SwitchedSystem) -> dict[str, Any] | None:
    """The card's validated start-state file, or None when it has none (not computed)."""
    path = starts_path(system)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StartsError(f"{path}: not a readable JSON file: {exc}") from None
    _validate(data, system, path)
    return data


def score_starts(
    system: SwitchedSystem, algorithm: Any, starts: dict[str, Any], max_abs_state: float = 1e6
) -> dict[str, Any]:
    """The deterministic policy's cost from every start state, each state's gap
    ``J / J*_s - 1``, their mean and the pooled gap ``sum J / sum J* - 1`` (``inf`` if
    the policy diverged from any state).

    The same protocol as :func:`switched_marl.algorithms.evaluation.evaluate` (float64
    simulator, float32 observations), from each stored x0 in turn.
    """
    from switched_marl.algorithms.evaluation import evaluate

    J, gaps = [], []
    for entry in starts["starts"]:
        ev = evaluate(_with_x0(system, np.asarray(entry["x0"])), algorithm, max_abs_state)
        J.append(ev.J)
        gaps.append(ev.J / entry["J_star"] - 1.0 if math.isfinite(ev.J) else math.inf)
    total = sum(e["J_star"] for e in starts["starts"])
    return {
        "J": J,
        "gap": gaps,
        "mean_gap": float(np.mean(gaps)),
        # sum J / sum J* - 1: the states weighted by their cost (a state with a tiny J*
        # cannot dominate it as it can the mean of relative gaps)
        "pooled_gap": float(sum(J) / total - 1.0) if all(map(math.isfinite, J)) else math.inf,
        "upper_bounds": sum(e["status"] != "optimal" for e in starts["starts"]),
        "n": len(gaps),
    }


def score_run_starts(env: Any, algorithm: Any, max_abs_state: float = 1e6) -> dict[str, Any] | None:
    """:func:`score_starts` of a trained ``algorithm`` on card ``env`` (id, path or system)
    for a run's record: None while the card has no start-state file; a file that does not
    load gives ``{"error": ...}`` (the run itself stands)."""
    from switched_marl.optimal.store import as_card

    system = as_card(env)
    try:
        starts = load_starts(system)
    except StartsError as exc:
        return {"error": str(exc)}
    if starts is None:
        return None
    out = score_starts(system, algorithm, starts, max_abs_state)
    out["file_date"] = starts.get("date")
    return out
