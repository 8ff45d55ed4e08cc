"""Incumbents: upper bounds on J* from every feasible mode sequence, polished by the QP.

Any trajectory the env accepts is an upper bound on J*. :class:`Incumbents` keeps the best
mode sequence found, each candidate solved by the fixed-sequence QP
(:class:`~switched_marl.optimal.qp.SequenceQP`); candidates come from controls rolled out
in the simulator (a relaxation's, a learned policy's evaluation), switch moves (shift,
insert and delete a switch, change single steps) and random perturbations. The branch and
bound (:mod:`~switched_marl.optimal.search`) seeds its incumbent here, and
:func:`check_run` is the bench's test of a run against the card's J*: it polishes the run's
sequence and replays the result in the simulator (the env's exact semantics).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from switched_marl.optimal.model import modes_of
from switched_marl.optimal.qp import QPResult, SequenceQP
from switched_marl.systems import SwitchedSystem

__all__ = [
    "BetterIncumbent",
    "Incumbents",
    "check_run",
    "improve",
    "interior_solution",
    "polish_controls",
    "run_seeds",
    "runs",
    "runs_beating_reference",
    "runs_below_reference",
]


#: local moves: an incumbent they improve keeps the provenance of the one they started from
MOVES = ("switch shift", "single-step change", "switch move", "random perturbation")


def runs(labels: list[str]) -> list[list]:
    """Run-length encoding ``[[label, count], ...]`` of a label per step."""
    out: list[list] = []
    for lab in labels:
        if out and out[-1][0] == lab:
            out[-1][1] += 1
        else:
            out.append([lab, 1])
    return out


class Incumbents:
    """The best mode sequence found so far, each candidate polished by the sequence QP.

    ``source`` names where the best came from (its provenance); ``tried`` caches every
    sequence's QP value, so no sequence is solved twice.
    """

    def __init__(self, system: SwitchedSystem) -> None:
        """An empty pool for ``system``."""
        self.system = system
        self.source = ""
        self.qp = SequenceQP(system)
        self.modes = modes_of(system)
        self.best: QPResult | None = None
        self.seq: np.ndarray | None = None
        self.tried: dict[bytes, float] = {}

    @property
    def J(self) -> float:
        """The best QP value (closed cells), ``inf`` before any feasible sequence."""
        return np.inf if self.best is None else self.best.J

    def evaluate(self, seq: np.ndarray, source: str = "search") -> float:
        """The QP value of ``seq`` (``inf`` if infeasible); keeps it if it is the best."""
        key = seq.astype(np.int16).tobytes()
        if key in self.tried:
            return self.tried[key]
        res = self.qp.solve(seq)
        self.tried[key] = res.J if res.ok else np.inf
        if res.ok and res.J < self.J:
            if source in MOVES and self.source:  # a move keeps the origin it started from
                source = f"{self.source.split(' + ')[0]} + {source}"
            self.best, self.seq, self.source = res, seq.copy(), source
        return self.tried[key]

    def sequence_of_states(self, x: np.ndarray) -> np.ndarray:
        """Mode of each state x_0..x_{N-1} by the region rule (first cell containing it)."""
        regions = self.system.region_of(x[:-1])
        seq = np.empty(len(regions), dtype=np.int64)
        for k, (q, xk) in enumerate(zip(regions, x[:-1], strict=True)):
            cands = [j for j, md in enumerate(self.modes) if md.region == q]
            viol = [float(np.max(self.modes[j].G @ xk - self.modes[j].h)) for j in cands]
            seq[k] = cands[int(np.argmin(viol))]
        return seq

    def from_controls(self, u: np.ndarray, rounds: int = 5, source: str = "search") -> None:
        """Roll ``u`` out in the simulator and iterate sequence -> QP -> rollout."""
        for _ in range(rounds):
            roll = self.system.rollout(u)
            seq = self.sequence_of_states(roll["x"])
            key = seq.astype(np.int16).tobytes()
            if key in self.tried:
                break
            self.evaluate(seq, source)
            res = self.qp.solve(seq)
            if not res.ok or res.u is None:
                break
            u = res.u

    def local_search(self, deadline: float) -> None:
        """Move every switch of the incumbent by 8, 4, 2, 1 steps while J improves."""
        for step in (8, 4, 2, 1):
            improved = True
            while improved and self.seq is not None and time.process_time() < deadline:
                improved = False
                seq = self.seq
                switches = np.nonzero(seq[1:] != seq[:-1])[0] + 1
                for s_ in switches:
                    base = self.J
                    early, late = seq.copy(), seq.copy()
                    early[max(s_ - step, 1) : s_] = seq[s_]  # switch earlier
                    late[s_ : s_ + step] = seq[s_ - 1]  # switch later
                    for cand in (early, late):
                        if self.evaluate(cand, "switch shift") < base - 1e-12:
                            improved = True
                    if improved:
                        break
        self.flip_search(deadline)

    def flip_search(self, deadline: float, tail: int = 3, around: int = 2) -> None:
        """Change single steps (the last ``tail`` ones and those within ``around`` of a
        switch) to each mode the incumbent uses, while J improves."""
        improved = True
        while improved and self.seq is not None and time.process_time() < deadline:
            improved = False
            seq = self.seq
            N = len(seq)
            switches = np.nonzero(seq[1:] != seq[:-1])[0] + 1
            steps = set(range(max(N - tail, 1), N))
            for s_ in switches:
                steps.update(range(max(s_ - around, 1), min(s_ + around, N)))
            modes = np.unique(seq)
            base = self.J
            for k in sorted(steps):
                for j in modes:
                    if j == seq[k]:
                        continue
                    cand = seq.copy()
                    cand[k] = j
                    if self.evaluate(cand, "single-step change") < base - 1e-12:
                        improved = True
                if improved or time.process_time() > deadline:
                    break

    def insert_delete_search(self, deadline: float, spacing: int = 8) -> None:
        """Delete each run of the incumbent, and insert a run of each used mode, while J improves.

        A deleted run is replaced by its neighbours (the switch removed); an inserted run
        of ``spacing`` steps starts every ``spacing`` steps (a new switch pair).
        """
        improved = True
        while improved and self.seq is not None and time.process_time() < deadline:
            improved = False
            seq, base = self.seq, self.J
            N = len(seq)
            starts = [0, *list(np.nonzero(seq[1:] != seq[:-1])[0] + 1), N]
            cands = []
            for a, b in itertools.pairwise(starts[1:]):  # runs after the first
                for fill in {int(seq[a - 1]), int(seq[b % N]) if b < N else int(seq[a - 1])}:
                    c = seq.copy()
                    c[a:b] = fill
                    cands.append(c)
            for j in np.unique(seq):
                for k in range(1, N, spacing):
                    if np.all(seq[k : k + spacing] == j):
                        continue
                    c = seq.copy()
                    c[k : k + spacing] = j
                    cands.append(c)
            for c in cands:
                if time.process_time() > deadline:
                    break
                if self.evaluate(c, "switch move") < base - 1e-12:
                    improved = True
                    break

    def perturb(self, deadline: float, rng: np.random.Generator, tries: int = 60) -> None:
        """Shift every switch of the incumbent at once, each by a random amount.

        Single-switch moves stall where switches must move together; the amounts are
        drawn up to 1, 2, 4 and 10 steps in turn.
        """
        for t in range(tries):
            if self.seq is None or time.process_time() > deadline:
                return
            seq = self.seq
            switches = np.nonzero(seq[1:] != seq[:-1])[0] + 1
            if len(switches) == 0:
                return
            reach = (1, 2, 4, 10)[t % 4]
            c = seq.copy()
            for s_ in switches:
                d = int(rng.integers(-reach, reach + 1))
                a, b = sorted((max(int(s_), 1), max(int(s_) + d, 1)))
                c[a:b] = seq[s_ - 1] if d > 0 else seq[s_]
            self.evaluate(c, "random perturbation")


def improve(inc: Incumbents, time_limit: float, seed: int = 0) -> None:
    """Local search from ``inc``'s best: switch shifts, single steps, inserts and deletes,
    random perturbations, until nothing improves or ``time_limit`` seconds are spent."""
    deadline = time.process_time() + time_limit
    rng = np.random.default_rng(seed)
    last = np.inf
    while last - 1e-12 > inc.J and time.process_time() < deadline:
        last = inc.J
        inc.local_search(deadline)
        inc.insert_delete_search(deadline)
        inc.perturb(deadline, rng)


def polish_controls(
    system: SwitchedSystem, u: np.ndarray, time_limit: float = 10.0, source: str = "controls"
) -> Incumbents:
    """The incumbent pool seeded by the controls ``u`` (rolled out, polished, improved)."""
    inc = Incumbents(system)
    inc.from_controls(np.asarray(u, float).reshape(system.horizon, system.control_dim), 5, source)
    improve(inc, time_limit)
    return inc


@dataclass
class BetterIncumbent:
    """A trajectory, found from a run, that beats the card's J* (replayed in the simulator)."""

    J: float  # replayed in the simulator
    J_star: float  # the card's
    run_J: float  # the run's own evaluation
    provenance: str
    u: np.ndarray
    mode_sequence: list[list]

    def message(self, card: str, store: str | None = None) -> str:
        """One line for the user: what beat the card and how to update it."""
        seed = f" --seed-store {store}" if store else ""
        return (
            f"{card}: {self.provenance} reached J = {self.run_J:.8g} and its polished "
            f"sequence J = {self.J:.8g}, below the card's J* = {self.J_star:.8g}: the card's "
            f"reference is an upper bound to update (switched-marl optimal {card} --write{seed})"
        )


def check_run(
    system: SwitchedSystem,
    controls: np.ndarray,
    provenance: str,
    time_limit: float = 10.0,
    rel_tol: float = 1e-9,
) -> BetterIncumbent | None:
    """Whether a run's evaluation controls beat the card's J*; the better trajectory if so.

    The run's controls are replayed, their mode sequence polished by the QP and improved
    by local search; the result is replayed with interior controls (the env's semantics).
    Returns ``None`` when neither the run nor its polish is below J* (relative ``rel_tol``).
    """
    ref = system.reference
    if ref.get("J_star") is None:
        return None
    J_star = float(ref["J_star"])
    u = np.asarray(controls, float).reshape(system.horizon, system.control_dim)
    run_J = float(system.rollout(u)["J"])
    inc = polish_controls(system, u, time_limit, provenance)
    best_J, best_u, best_regions = run_J, u, system.rollout(u)["region"]
    if inc.seq is not None:
        try:
            roll, _ = interior_solution(system, inc.seq)
        except RuntimeError:
            roll = None
        if roll is not None and float(roll["J"]) < best_J:
            best_J, best_u, best_regions = float(roll["J"]), roll["u"], roll["region"]
    if best_J >= J_star * (1.0 - rel_tol):
        return None
    names = [system.region_names[q] for q in best_regions]
    return BetterIncumbent(best_J, J_star, run_J, provenance, best_u, runs(names))


def interior_solution(
    system: SwitchedSystem, sequence: np.ndarray, margins: tuple[float, ...] = (1e-7, 1e-6, 1e-5)
) -> tuple[dict, float]:
    """Controls for ``sequence`` whose rollout stays strictly inside the intended cells.

    Re-solves the sequence QP with cells shrunk by each margin in turn until the
    simulator's rollout (the env's exact semantics) visits exactly the intended regions.
    Returns the rollout dict and the margin used.
    """
    qp = SequenceQP(system)
    modes = modes_of(system)
    want = np.array([modes[i].region for i in sequence])
    for margin in margins:
        res = qp.solve(sequence, margin=margin)
        if not res.ok or res.u is None:
            continue
        roll = system.rollout(res.u)
        if np.array_equal(roll["region"], want):
            return roll, margin
    raise RuntimeError(
        f"{system.id}: no interior solution follows the optimal mode sequence "
        f"(margins tried: {margins})"
    )


def _provenance(record: Any) -> str:
    """``suite/algo seed S (run id)`` of a results-store record."""
    return (
        f"{getattr(record, 'suite', '?')}/{getattr(record, 'algo', '?')} seed "
        f"{getattr(record, 'seed', '?')} (run {getattr(record, 'id', '?')})"
    )


def run_seeds(records: Iterable[Any], env_id: str) -> list[tuple[np.ndarray, str]]:
    """``(controls, provenance)`` of every stored run of ``env_id`` with evaluation controls.

    ``records`` are results-store rows (``env_id``, ``status``, ``extra["controls"]``, ...);
    the pairs seed :func:`~switched_marl.optimal.search.solve_discrete`'s incumbent.
    """
    out = []
    for r in records:
        controls = (getattr(r, "extra", None) or {}).get("controls")
        if r.env_id == env_id and r.status == "ok" and controls:
            out.append((np.asarray(controls, float), _provenance(r)))
    return out


def runs_below_reference(
    records: Iterable[Any], J_star: float, env_id: str | None = None
) -> list[Any]:
    """The ok runs (of ``env_id`` when given) whose evaluation J is below ``J_star``.

    The cheap half of :func:`runs_beating_reference` (no polishing): what the leaderboard
    flags its rows by, so a row and its note come from the same test.
    """
    return [
        r
        for r in records
        if (env_id is None or r.env_id == env_id)
        and r.status == "ok"
        and r.final_J is not None
        and float(r.final_J) < J_star * (1.0 - 1e-9)
    ]


def runs_beating_reference(
    system: SwitchedSystem,
    records: Iterable[Any],
    store: str | None = None,
    polish_time: float = 5.0,
    env_id: str | None = None,
) -> list[str]:
    """One note per run of ``system`` whose evaluation J is below the card's J*.

    The bench's check: such a run is polished (:func:`check_run`) and the note gives the
    polished J, the provenance and the command that updates the card. Runs above J* cost
    nothing (no polishing), so a leaderboard can call this on every section. ``store``
    (the results store's path) goes into the suggested command; ``env_id`` is the id or
    card path the runs were stored under (default ``system.id``; a card loaded by path is
    stored under its path, which is also what the command needs).
    """
    ref = system.reference
    if ref.get("J_star") is None:
        return []
    J_star = float(ref["J_star"])
    card = env_id or system.id
    notes = []
    for r in runs_below_reference(records, J_star, card):
        controls = (getattr(r, "extra", None) or {}).get("controls")
        what = _provenance(r)
        if not controls:
            notes.append(
                f"{card}: {what} reached J = {float(r.final_J):.8g}, below the card's J* "
                f"= {J_star:.8g} ({ref.get('status')}); its controls are not stored, so it "
                "cannot be polished: its gap is negative because the reference is an upper "
                f"bound to recompute (switched-marl optimal {card} --write)"
            )
            continue
        u = np.asarray(controls, float)
        better = check_run(system, u, what, polish_time)
        if better is not None:
            notes.append(better.message(card, store))
        else:
            replay = float(system.rollout(u.reshape(system.horizon, -1))["J"])
            notes.append(
                f"{card}: {what} reports J = {float(r.final_J):.8g}, below the card's "
                f"J* = {J_star:.8g}, but its stored controls replay (float64) to J = "
                f"{replay:.8g} and their polish does not beat J*: the negative gap is the "
                "run's evaluation error, not a better trajectory"
            )
    return notes
