"""Loading and validating environment cards (``envs/*.toml``).

A card is the single description of a versioned switched system: its equations, regions,
costs, horizon and documentation. :func:`load_card` parses one file into a validated
:class:`~switched_marl.systems.system.SwitchedSystem`; every problem found raises
:class:`CardError`, whose message names the file, the field and the offending value.
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from switched_marl.limits import LIMITS, hint, limit

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

__all__ = [
    "CARD_KEYS",
    "MAX_HORIZON_STEPS",
    "REFERENCE_STATUSES",
    "RESERVED_REGION_NAMES",
    "CardError",
    "load_card",
    "parse_card",
]

#: The most steps (tf / dt) a card's horizon may have (:mod:`switched_marl.limits`):
#: J_zero alone costs one simulator step per horizon step, and the envs keep per-episode
#: arrays of that length.
MAX_HORIZON_STEPS = LIMITS["MAX_HORIZON_STEPS"][0]

#: Names a region may not have: the keys of the TorchRL env's tensordicts (a region is a
#: group there), and ``all``, the agent name of the single-agent algorithms' statistics.
RESERVED_REGION_NAMES = frozenset(
    {
        "next",
        "done",
        "terminated",
        "truncated",
        "reward",
        "action",
        "action_mask",
        "observation",
        "mask",
        "state",
        "info",
        "agents",
        "step",
        "region",
        "params",
        "episode_reward",
        "all",
    }
)

#: Allowed ``[reference] status`` values (``pending``: no J* yet).
REFERENCE_STATUSES = ("optimal", "upper_bound", "pending")

# The [reference] fields this library reads or writes, by kind. Other keys are allowed (the
# solvers add provenance), but must be plain values, and a near miss of a known key is
# refused as a likely typo.
_REF_COSTS = (
    "J_star",
    "J_zero",
    "J_infimum",
    "lower_bound",
    "lower_bound_in_box",
    "box_exit_bound",
    "J_star_continuous",
)
# Lower bounds that may be +inf: no trajectory can leave the search box within the horizon.
_REF_UNBOUNDED = ("box_exit_bound",)
_REF_NONNEG = ("tolerance", "seconds", "time_limit", "interior_margin", "interior_gap")
_REF_NUMBERS = ("switching_time_continuous",)
_REF_STRINGS = (
    "status",
    "method",
    "solver",
    "certified_by",
    "incumbent_source",
    "date",
    "trajectory",
    "continuous_method",
    "note",
    "clock",
)
_REF_LISTS = ("search_box", "mode_sequence", "switching_times")
_REF_INTS = ("nodes",)

#: Allowed top-level keys, with whether they are required.
CARD_KEYS: dict[str, bool] = {
    "id": True,
    "name": True,
    "summary": True,
    "description": True,
    "state_dim": True,
    "control_dim": True,
    "dt": True,
    "tf": True,
    "x0": True,
    "control": True,
    "domain": True,
    "regions": True,
    "source": True,
    "history": True,
    "reference": True,
    "boundary_ownership": True,
    "x0_distribution": False,
    "terminal": False,
    "generator": False,
}
_REGION_KEYS = {"name": True, "A": True, "B": True, "c": False, "Q": True, "R": True}
_REGION_KEYS |= {"cells": True, "description": False}
_ID_RE = re.compile(r"^[A-Za-z][A-Za-z0-9-]*-v(\d+)$")


class CardError(ValueError):
    """A malformed environment card. The message names the file, the field and the value."""

    def __init__(self, path: str | Path, field: str, message: str) -> None:
        self.path = str(path)
        self.field = field
        super().__init__(f"{self.path}: field '{field}': {message}")


def _fmt(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 120 else text[:117] + "..."


class _Reader:
    """Field accessors that raise :class:`CardError` with the right field path."""

    def __init__(self, path: str | Path) -> None:
        self.path = path

    def error(self, field: str, message: str) -> CardError:
        return CardError(self.path, field, message)

    def check_keys(self, table: Any, allowed: Mapping[str, bool], field: str) -> None:
        where = field or "top level"
        if not isinstance(table, dict):
            raise self.error(field, f"expected a table, got {_fmt(table)}")
        for key in table:
            if key not in allowed:
                raise self.error(
                    f"{field}.{key}" if field else key,
                    f"unknown key in {where} (allowed: {', '.join(sorted(allowed))})",
                )
        for key, required in allowed.items():
            if required and key not in table:
                raise self.error(f"{field}.{key}" if field else key, f"missing in {where}")

    def string(self, value: Any, field: str) -> str:
        if not isinstance(value, str) or not value.strip():
            raise self.error(field, f"expected a non-empty string, got {_fmt(value)}")
        return value

    def integer(self, value: Any, field: str, minimum: int = 1) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise self.error(field, f"expected an integer >= {minimum}, got {_fmt(value)}")
        return value

    def positive(self, value: Any, field: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(field, f"expected a number, got {_fmt(value)}")
        if not math.isfinite(value) or value <= 0:
            raise self.error(field, f"expected a finite number > 0, got {_fmt(value)}")
        return float(value)

    def array(self, value: Any, field: str, shape: tuple[int, ...]) -> np.ndarray:
        if not _all_numbers(value):
            raise self.error(field, f"expected numbers of shape {shape}, got {_fmt(value)}")
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            msg = f"expected numbers of shape {shape}, got {_fmt(value)}"
            raise self.error(field, msg) from None
        if isinstance(value, bool) or arr.dtype == object:
            raise self.error(field, f"expected numbers of shape {shape}, got {_fmt(value)}")
        if arr.shape != shape:
            raise self.error(field, f"expected shape {shape}, got shape {arr.shape}: {_fmt(value)}")
        if not np.all(np.isfinite(arr)):
            raise self.error(field, f"all entries must be finite, got {_fmt(value)}")
        return arr

    def matrix_rows(self, value: Any, field: str, cols: int) -> np.ndarray:
        rows = len(value) if isinstance(value, list) else -1
        if rows < 1:
            raise self.error(field, f"expected a non-empty list of rows, got {_fmt(value)}")
        return self.array(value, field, (rows, cols))

    def box(self, table: Any, field: str, dim: int) -> tuple[np.ndarray, np.ndarray]:
        self.check_keys(table, {"low": True, "high": True}, field)
        low = self.array(table["low"], f"{field}.low", (dim,))
        high = self.array(table["high"], f"{field}.high", (dim,))
        if np.any(low >= high):
            raise self.error(
                field,
                f"low must be < high in every entry, got low={low.tolist()}, high={high.tolist()}",
            )
        return low, high

    def symmetric(self, value: Any, field: str, dim: int, definite: bool) -> np.ndarray:
        mat = self.array(value, field, (dim, dim))
        if not np.allclose(mat, mat.T, atol=1e-12):
            raise self.error(field, f"must be symmetric, got {_fmt(value)}")
        eig = np.linalg.eigvalsh(mat)
        if definite and eig.min() <= 0:
            raise self.error(field, f"must be positive definite (eigenvalues {eig.tolist()})")
        if eig.min() < -1e-12:
            raise self.error(field, f"must be positive semidefinite (eigenvalues {eig.tolist()})")
        return mat


def _all_numbers(value: Any) -> bool:
    """Whether ``value`` is a number or nested lists of numbers (no bools, no strings)."""
    if isinstance(value, list):
        return all(_all_numbers(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def load_card(path: str | Path) -> Any:
    """Read and validate the card at ``path``; return a ``SwitchedSystem``.

    The card's ``id`` must be the file's name (``FO-v0.toml`` holds ``id = "FO-v0"``).

    Raises:
        CardError: on any malformed field (the message names file, field and value), or a
            path that is not a UTF-8 text file.
        FileNotFoundError: if ``path`` does not exist.
    """
    path = Path(path)
    if path.is_dir():
        raise CardError(path, "<file>", "is a folder, not a card file")
    raw = path.read_bytes()
    if b"\x00" in raw:
        raise CardError(path, "<file>", "is not a text file (it holds NUL bytes: binary or UTF-16)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CardError(path, "<file>", f"is not UTF-8 text ({exc})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CardError(path, "<toml>", f"not valid TOML: {exc}") from None
    system = parse_card(data, path)
    if system.id != path.stem:
        raise CardError(
            path,
            "id",
            f"{system.id!r} does not match the file name {path.name!r} (an env is served "
            f"under its file's name: rename the file to {system.id}.toml or fix the id)",
        )
    return system


def _horizon(rd: _Reader, data: dict[str, Any]) -> tuple[float, float, int]:
    """``(dt, tf, steps)``: tf / dt a whole number of steps, at most the card limit."""
    dt = rd.positive(data["dt"], "dt")
    tf = rd.positive(data["tf"], "tf")
    steps = round(tf / dt)
    if steps < 1 or abs(steps * dt - tf) > 1e-9 * max(1.0, tf):
        raise rd.error("tf", f"tf / dt must be a whole number of steps, got tf={tf}, dt={dt}")
    most = limit("MAX_HORIZON_STEPS")
    if steps > most:
        raise rd.error(
            "tf",
            f"tf / dt = {steps} steps, more than the {most} a card may have "
            + hint("MAX_HORIZON_STEPS"),
        )
    return dt, tf, steps


def _x0_distribution(
    rd: _Reader, data: dict[str, Any], n: int, d_low: np.ndarray, d_high: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """The optional ``[x0_distribution]`` box (uniform, inside the domain)."""
    if "x0_distribution" not in data:
        return None
    table = data["x0_distribution"]
    rd.check_keys(table, {"kind": True, "low": True, "high": True}, "x0_distribution")
    if table["kind"] != "uniform":
        raise rd.error(
            "x0_distribution.kind", f"only 'uniform' is supported, got {_fmt(table['kind'])}"
        )
    lo, hi = rd.box({"low": table["low"], "high": table["high"]}, "x0_distribution", n)
    if np.any(lo < d_low) or np.any(hi > d_high):
        raise rd.error("x0_distribution", "the box must lie inside the domain box")
    return lo, hi


def _region(rd: _Reader, reg: Any, f: str, n: int, m: int, names: set[str]) -> Any:
    """One ``[[regions]]`` table (``f`` names it in messages); its name joins ``names``."""
    from switched_marl.systems.system import Cell, Region

    rd.check_keys(reg, _REGION_KEYS, f)
    name = rd.string(reg["name"], f"{f}.name")
    if name in RESERVED_REGION_NAMES or name.startswith("_"):
        raise rd.error(
            f"{f}.name",
            f"{_fmt(name)} is reserved (a key of the TorchRL env's tensordicts, or "
            f"starts with '_'); reserved: {', '.join(sorted(RESERVED_REGION_NAMES))}",
        )
    if name in names:
        raise rd.error(f"{f}.name", f"duplicate region name {_fmt(name)}")
    names.add(name)
    a_mat = rd.array(reg["A"], f"{f}.A", (n, n))
    b_mat = rd.array(reg["B"], f"{f}.B", (n, m))
    c_vec = rd.array(reg.get("c", [0.0] * n), f"{f}.c", (n,))
    q_mat = rd.symmetric(reg["Q"], f"{f}.Q", n, definite=False)
    r_mat = rd.symmetric(reg["R"], f"{f}.R", m, definite=True)
    cells_raw = reg["cells"]
    if not isinstance(cells_raw, list) or not cells_raw:
        raise rd.error(f"{f}.cells", f"expected a non-empty array, got {_fmt(cells_raw)}")
    cells = []
    for j, cell in enumerate(cells_raw):
        cf = f"{f}.cells[{j}]"
        rd.check_keys(cell, {"G": True, "h": True}, cf)
        g_mat = rd.matrix_rows(cell["G"], f"{cf}.G", n)
        h_vec = rd.array(cell["h"], f"{cf}.h", (g_mat.shape[0],))
        if np.any(np.all(g_mat == 0.0, axis=1)):
            raise rd.error(f"{cf}.G", f"a row is all zeros: {_fmt(cell['G'])}")
        cells.append(Cell(G=g_mat, h=h_vec))
    return Region(
        name=name,
        A=a_mat,
        B=b_mat,
        c=c_vec,
        Q=q_mat,
        R=r_mat,
        cells=tuple(cells),
        description=str(reg.get("description", "")),
    )


def parse_card(data: dict[str, Any], path: str | Path = "<card>") -> Any:
    """Validate an already parsed card ``data`` (from ``path``, for messages)."""
    from switched_marl.systems.geometry import check_partition
    from switched_marl.systems.system import SwitchedSystem

    rd = _Reader(path)
    rd.check_keys(data, CARD_KEYS, "")
    env_id = rd.string(data["id"], "id")
    match = _ID_RE.match(env_id)
    if match is None:
        raise rd.error("id", f"expected a versioned id like 'NAME-v0', got {_fmt(env_id)}")
    for key in ("name", "summary", "description", "boundary_ownership"):
        rd.string(data[key], key)
    n = rd.integer(data["state_dim"], "state_dim")
    m = rd.integer(data["control_dim"], "control_dim")
    dt, tf, steps = _horizon(rd, data)
    u_low, u_high = rd.box(data["control"], "control", m)
    d_low, d_high = rd.box(data["domain"], "domain", n)
    x0 = rd.array(data["x0"], "x0", (n,))
    if np.any(x0 < d_low) or np.any(x0 > d_high):
        raise rd.error("x0", f"must lie in the domain box, got {x0.tolist()}")
    x0_dist = _x0_distribution(rd, data, n, d_low, d_high)
    terminal = None
    if "terminal" in data:
        rd.check_keys(data["terminal"], {"P": True}, "terminal")
        terminal = rd.symmetric(data["terminal"]["P"], "terminal.P", n, definite=False)
    regions_raw = data["regions"]
    if not isinstance(regions_raw, list) or not regions_raw:
        raise rd.error("regions", f"expected a non-empty array of tables, got {_fmt(regions_raw)}")
    names: set[str] = set()
    regions = [_region(rd, reg, f"regions[{i}]", n, m, names) for i, reg in enumerate(regions_raw)]
    _check_docs(rd, data)
    system = SwitchedSystem(
        id=env_id,
        version=int(match.group(1)),
        name=data["name"],
        summary=data["summary"],
        state_dim=n,
        control_dim=m,
        dt=dt,
        tf=tf,
        horizon=steps,
        x0=x0,
        x0_distribution=x0_dist,
        u_low=u_low,
        u_high=u_high,
        domain_low=d_low,
        domain_high=d_high,
        regions=tuple(regions),
        terminal_P=terminal,
        card=data,
        card_path=Path(path),
    )
    check_partition(system, rd.error)
    _check_zero_control(system, rd)
    return system


def _check_zero_control(system: Any, rd: _Reader) -> None:
    """The zero-control trajectory from x0 (J_zero, the score's zero point) must stay finite:
    dynamics that overflow float64 within the horizon are refused here, at load, naming the
    region whose dynamics ran away, not later as a NaN score or a traceback."""
    n_steps = system.horizon
    try:
        with np.errstate(all="ignore"):
            roll = system.rollout(np.zeros((n_steps, system.control_dim)))
    except (ValueError, IndexError, FloatingPointError, OverflowError) as exc:
        raise rd.error("regions", f"the zero-control trajectory from x0 fails: {exc}") from None
    x, costs, regions = roll["x"], roll["stage_cost"], roll["region"]
    bad = ~np.isfinite(x).all(axis=1)
    bad[1:] |= ~np.isfinite(costs)
    if not bad.any() and np.isfinite(roll["J"]):
        return
    k = int(np.argmax(bad)) if bad.any() else n_steps
    region = int(regions[max(k - 1, 0)])
    raise rd.error(
        f"regions[{region}].A",
        f"the zero-control trajectory from x0 overflows float64 at step {k} of {n_steps} "
        f"(t = {k * system.dt:g}; J_zero would be {float(roll['J'])!r}): the dynamics grow "
        "too fast for this horizon",
    )


def _check_docs(rd: _Reader, data: dict[str, Any]) -> None:
    src = data["source"]
    rd.check_keys(src, {"citation": True, "url": False, "notes": False}, "source")
    rd.string(src["citation"], "source.citation")
    hist = data["history"]
    if not isinstance(hist, list) or not hist:
        raise rd.error("history", f"expected a non-empty array of tables, got {_fmt(hist)}")
    for i, item in enumerate(hist):
        rd.check_keys(item, {"version": True, "date": True, "change": True}, f"history[{i}]")
    _check_reference(rd, data["reference"])
    if "generator" in data and not isinstance(data["generator"], dict):
        raise rd.error("generator", f"expected a table, got {_fmt(data['generator'])}")


def _check_reference(rd: _Reader, ref: Any) -> None:
    """The ``[reference]`` table: typed, finite, non-negative costs, J* <= J_zero, a known
    status; other keys must be plain values and no near miss of a known key."""
    import difflib

    if not isinstance(ref, dict):
        raise rd.error("reference", f"expected a table, got {_fmt(ref)}")
    known = _REF_COSTS + _REF_NONNEG + _REF_NUMBERS + _REF_STRINGS + _REF_LISTS + _REF_INTS
    for key, value in ref.items():
        field = f"reference.{key}"
        if key in _REF_COSTS + _REF_NONNEG + _REF_NUMBERS:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise rd.error(field, f"expected a number, got {_fmt(value)}")
            # a bound on every trajectory leaving the search box is +inf when none can
            if not math.isfinite(value) and not (key in _REF_UNBOUNDED and value == math.inf):
                raise rd.error(field, f"expected a finite number, got {_fmt(value)}")
            if key not in _REF_NUMBERS and value < 0:
                raise rd.error(field, f"expected a number >= 0 (a cost), got {_fmt(value)}")
        elif key in _REF_INTS:
            rd.integer(value, field, minimum=0)
        elif key in _REF_STRINGS:
            if not isinstance(value, str):
                raise rd.error(field, f"expected a string, got {_fmt(value)}")
        elif key in _REF_LISTS:
            if not isinstance(value, list):
                raise rd.error(field, f"expected an array, got {_fmt(value)}")
        else:
            close = difflib.get_close_matches(key, known, n=1, cutoff=0.8)
            if close:
                raise rd.error(field, f"unknown key; did you mean {close[0]!r}?")
            if isinstance(value, dict):
                raise rd.error(field, f"expected a plain value, got a table {_fmt(value)}")
    status = ref.get("status", "pending")
    if status not in REFERENCE_STATUSES:
        raise rd.error(
            "reference.status",
            f"expected one of {', '.join(REFERENCE_STATUSES)}, got {_fmt(status)}",
        )
    if status != "pending" and "J_star" not in ref:
        raise rd.error("reference.J_star", f"missing (status is {status!r})")
    j_star, j_zero = ref.get("J_star"), ref.get("J_zero")
    if j_star is not None and j_zero is not None and j_star > j_zero * (1 + 1e-9) + 1e-12:
        raise rd.error(
            "reference.J_star",
            f"J_star = {j_star!r} exceeds J_zero = {j_zero!r}: zero control would beat the optimum",
        )
    lower = ref.get("lower_bound")
    if lower is not None and j_star is not None and lower > j_star * (1 + 1e-9) + 1e-12:
        raise rd.error(
            "reference.lower_bound", f"lower_bound = {lower!r} exceeds J_star = {j_star!r}"
        )
