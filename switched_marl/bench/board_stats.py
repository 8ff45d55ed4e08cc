"""Statistics of a board across cards, as rliable prescribes (Agarwal et al. 2021).

From final costs J per (card, algorithm, seed) and each card's reference (J*, J_zero and
whether J* is certified):

- per card and algorithm, the IQM of the optimality gap ``J / J* - 1`` with its 95 %
  stratified-bootstrap CI; on a card whose J* is only an upper bound the gap is to the
  best known trajectory, and the row says so;
- per algorithm across cards, the IQM of the normalised score
  ``(J_zero - J) / (J_zero - J*)`` (1 = optimal, 0 = zero control) over the runs x cards
  matrix, with its stratified-bootstrap CI (seeds resampled within each card);
- performance profiles: the fraction of runs whose normalised score exceeds each tau, with
  CIs (``rliable.library.create_performance_profile``);
- the probability of improvement P(X > Y) with CIs for every ordered pair of algorithms
  (within a family: switched vs single vs independent; and across families).

A run that diverged or failed counts with J = inf; both scores are then taken at the
normalised-score floor :data:`SCORE_FLOOR` (J = J_zero + (J_zero - J*)), so a single
divergence cannot make an IQM or a bootstrap infinite (the tuning objective's floor too).
An algorithm enters the cross-card statistics over the seeds it has on every card.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from switched_marl.bench.stats import bootstrap_seed, iqm_ci, poi_ci

__all__ = [
    "FAMILIES",
    "SCORE_FLOOR",
    "BoardStats",
    "CardReference",
    "board_stats",
    "card_reference",
    "family_of",
    "flattening",
    "records_of",
    "stats_markdown",
]

#: Lowest normalised score a run counts with (a diverged run, or J beyond the floor).
SCORE_FLOOR = -1.0

#: algorithm -> (family, variant). Unknown names (plug-ins) are a family of their own.
FAMILIES: dict[str, tuple[str, str]] = {
    "ddpg": ("DDPG", "single"),
    "smaddpg": ("DDPG", "switched"),
    "iddpg": ("DDPG", "independent"),
    "td3": ("TD3", "single"),
    "smatd3": ("TD3", "switched"),
    "itd3": ("TD3", "independent"),
    "sac": ("SAC", "single"),
    "smasac": ("SAC", "switched"),
    "isac": ("SAC", "independent"),
    "maddpg": ("MADDPG", "switched"),
    "ppo": ("PPO", "single"),
    "smappo": ("PPO", "switched"),
    "zero": ("model-based", "zero"),
    "lqr": ("model-based", "lqr"),
    "mpc": ("model-based", "mpc"),
}


def family_of(algo: str) -> tuple[str, str]:
    """(family, variant) of an algorithm name (:data:`FAMILIES`; a plug-in: its own)."""
    return FAMILIES.get(algo, (algo, "plug-in"))


@dataclass(frozen=True)
class CardReference:
    """What a card's scores need: J* (or the best known J), J_zero and J*'s status."""

    J_star: float
    J_zero: float
    certified: bool

    def __post_init__(self) -> None:
        if not (math.isfinite(self.J_star) and self.J_star > 0):
            raise ValueError(f"J_star must be finite and > 0, got {self.J_star!r}")
        if not (math.isfinite(self.J_zero) and self.J_zero > self.J_star):
            raise ValueError(f"J_zero must exceed J_star, got {self.J_zero!r} <= {self.J_star!r}")

    def floored(self, J: float) -> float:
        """J, capped where the normalised score reaches :data:`SCORE_FLOOR`."""
        cap = self.J_zero - SCORE_FLOOR * (self.J_zero - self.J_star)
        return cap if not math.isfinite(J) or cap < J else J

    def gap(self, J: float) -> float:
        """``J / J* - 1`` of the floored J."""
        return self.floored(J) / self.J_star - 1.0

    def score(self, J: float) -> float:
        """``(J_zero - J) / (J_zero - J*)`` of the floored J."""
        return (self.J_zero - self.floored(J)) / (self.J_zero - self.J_star)


@dataclass
class BoardStats:
    """What :func:`board_stats` returns (every interval a 95 % stratified bootstrap)."""

    #: (card, algo) -> {"iqm": gap IQM, "ci": (low, high), "n": seeds, "certified": bool}
    per_card: dict[tuple[str, str], dict[str, Any]]
    #: algo -> {"iqm": normalised-score IQM, "ci": (low, high), "seeds": n, "cards": [...]}
    aggregate: dict[str, dict[str, Any]]
    #: algo -> {"tau": [...], "fraction": [...], "ci": [[low...], [high...]]}
    profiles: dict[str, dict[str, Any]]
    #: (x, y) -> {"p": P(x > y), "ci": (low, high), "within_family": bool}
    poi: dict[tuple[str, str], dict[str, Any]]
    cards: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def card_reference(env_id: str) -> CardReference | None:
    """The card's stored reference (None while it has no J*: such a card is not scored)."""
    from switched_marl.catalogue import load_system

    system = load_system(env_id)
    ref = system.reference
    if ref.get("status") not in ("optimal", "upper_bound") or ref.get("J_star") is None:
        return None
    return CardReference(
        float(ref["J_star"]), system.zero_control_cost(), ref["status"] == "optimal"
    )


def records_of(runs: Iterable[Any]) -> list[tuple[str, str, int, float]]:
    """``(card, algo, seed, J)`` of stored runs (a store's ``RunRecord``, e.g. from
    ``leaderboard.suite_runs``); a failed run counts with J = inf."""
    out = []
    for r in runs:
        j = r.final_J if r.status == "ok" and r.final_J is not None else math.inf
        out.append((r.env_id, r.algo, int(r.seed), float(j)))
    return out


def _score_matrices(
    J: Mapping[tuple[str, str], Mapping[int, float]],
    refs: Mapping[str, CardReference],
    cards: list[str],
    algos: list[str],
    notes: list[str],
) -> dict[str, np.ndarray]:
    """algo -> (seeds x cards) normalised scores over the seeds it has on every card."""
    out = {}
    for algo in algos:
        per_card = [J.get((card, algo), {}) for card in cards]
        if not all(per_card):
            missing = [c for c, runs in zip(cards, per_card, strict=True) if not runs]
            notes.append(f"{algo}: left out of the cross-card statistics (no runs on {missing})")
            continue
        seeds = sorted(set.intersection(*(set(r) for r in per_card)))
        dropped = sum(len(r) for r in per_card) - len(seeds) * len(cards)
        if dropped:
            notes.append(f"{algo}: {dropped} runs left out (their seed is not on every card)")
        if not seeds:
            continue
        out[algo] = np.array(
            [[refs[c].score(per_card[i][s]) for i, c in enumerate(cards)] for s in seeds]
        )
    return out


def board_stats(
    records: Iterable[tuple[str, str, int, float]],
    refs: Mapping[str, CardReference],
    reps: int = 2000,
    seed: int = 0,
    taus: Iterable[float] | None = None,
) -> BoardStats:
    """The board's statistics (module docstring) from ``(card, algo, seed, J)`` records.

    ``refs`` holds every card's reference; a record of a card without one is refused.
    ``reps`` bootstrap resamples with the fixed ``seed``; ``taus`` the performance
    profile's thresholds (default 0 to 1 in steps of 0.05).
    """
    J: dict[tuple[str, str], dict[int, float]] = {}
    for card, algo, s, j in records:
        if card not in refs:
            raise ValueError(f"card {card!r}: no reference (J*, J_zero) to score it against")
        J.setdefault((card, algo), {})[int(s)] = float(j)
    cards = list(dict.fromkeys(c for c, _ in J))
    algos = list(dict.fromkeys(a for _, a in J))
    per_card = {}
    for (card, algo), runs in J.items():
        ref = refs[card]
        gaps = np.array([ref.gap(v) for v in runs.values()])
        point, ci = iqm_ci(gaps, reps, seed)
        per_card[(card, algo)] = {
            "iqm": point,
            "ci": ci,
            "n": len(gaps),
            "certified": ref.certified,
        }
    notes: list[str] = []
    mats = _score_matrices(J, refs, cards, algos, notes)
    aggregate = {}
    for algo, m in mats.items():
        point, ci = iqm_ci(m, reps, seed)
        aggregate[algo] = {"iqm": point, "ci": ci, "seeds": m.shape[0], "cards": cards}
    tau = np.asarray(list(taus) if taus is not None else np.linspace(0.0, 1.0, 21))
    profiles = {}
    if mats:
        from rliable import library

        with bootstrap_seed(seed):
            dist, dist_ci = library.create_performance_profile(mats, tau, reps=reps)
        for algo in mats:
            profiles[algo] = {
                "tau": tau.tolist(),
                "fraction": np.asarray(dist[algo]).tolist(),
                "ci": np.asarray(dist_ci[algo]).tolist(),
            }
    poi = {}
    for x in mats:
        for y in mats:
            if x == y:
                continue
            p, ci = poi_ci(mats[x], mats[y], reps, seed)
            same = family_of(x)[0] == family_of(y)[0]
            poi[(x, y)] = {"p": p, "ci": ci, "within_family": same}
    uncertified = [c for c in cards if not refs[c].certified]
    if uncertified:
        notes.append(
            "J* is an upper bound (best known) on " + ", ".join(uncertified) + ": gaps there "
            "are to the best known trajectory, and a learner may beat it"
        )
    return BoardStats(per_card, aggregate, profiles, poi, cards, notes)


def _ci(ci: tuple[float, float], pct: bool = False) -> str:
    f = (lambda v: f"{100 * v:.2f} %") if pct else (lambda v: f"{v:.3f}")
    return f"[{f(ci[0])}, {f(ci[1])}]"


def stats_markdown(st: BoardStats) -> str:
    """The statistics as markdown tables (per card, across cards, P(X > Y))."""
    lines = ["| card | algorithm | IQM gap [95 % CI] | seeds |", "|---|---|---|---:|"]
    for (card, algo), row in st.per_card.items():
        mark = "" if row["certified"] else " (upper bound: gap to best known)"
        lines.append(
            f"| {card}{mark} | {algo} | {100 * row['iqm']:.2f} % {_ci(row['ci'], True)} "
            f"| {row['n']} |"
        )
    lines += ["", "| algorithm | family | IQM normalised score [95 % CI] | seeds x cards |"]
    lines.append("|---|---|---|---:|")
    for algo, row in sorted(st.aggregate.items(), key=lambda kv: -kv[1]["iqm"]):
        fam = "/".join(family_of(algo))
        lines.append(
            f"| {algo} | {fam} | {row['iqm']:.3f} {_ci(row['ci'])} "
            f"| {row['seeds']} x {len(row['cards'])} |"
        )
    if st.poi:
        lines += ["", "| X | Y | P(X > Y) [95 % CI] | within family |", "|---|---|---|---|"]
        for (x, y), row in st.poi.items():
            lines.append(
                f"| {x} | {y} | {row['p']:.3f} {_ci(row['ci'])} "
                f"| {'yes' if row['within_family'] else 'no'} |"
            )
    lines += [""] + [f"- {note}" for note in st.notes]
    return "\n".join(lines).rstrip() + "\n"


def flattening(
    runs: Iterable[Any],
    checkpoints: tuple[int, ...] = (800, 850, 900, 950, 1000),
    tol: float = 0.01,
    top: int = 2,
) -> dict[str, dict[str, Any]]:
    """The catalogue protocol's budget check (docs/protocol.md): per card, the ``top``
    learners with the lowest IQM of final J, and for each the IQM over seeds of its
    evaluated J at ``checkpoints``; the card passes when, for each, the last differs from
    the mean of the others by less than ``tol`` of itself. Reads only the learners' own
    costs (no J*). Model-based rows do not learn and are left out."""
    from switched_marl.bench.stats import aggregate_iqm

    cells: dict[tuple[str, str], list[Any]] = {}
    for r in runs:
        if r.status == "ok" and r.final_J is not None and family_of(r.algo)[0] != "model-based":
            cells.setdefault((r.env_id, r.algo), []).append(r)
    out: dict[str, dict[str, Any]] = {}
    for card in dict.fromkeys(c for c, _ in cells):
        algos = [a for c, a in cells if c == card]
        final = {a: aggregate_iqm(np.array([r.final_J for r in cells[(card, a)]])) for a in algos}
        learners = {}
        for algo in sorted(algos, key=final.__getitem__)[:top]:
            at = [dict(r.curve) for r in cells[(card, algo)]]
            iqm = []
            for ep in checkpoints:
                js = [c[ep] for c in at if c.get(ep) is not None and math.isfinite(c[ep])]
                iqm.append(aggregate_iqm(np.array(js)) if js else math.nan)
            change = abs(iqm[-1] - float(np.mean(iqm[:-1]))) / abs(iqm[-1])
            learners[algo] = {"iqm": iqm, "change": change, "flat": bool(change < tol)}
        out[card] = {
            "pass": all(v["flat"] for v in learners.values()),
            "learners": learners,
            "checkpoints": list(checkpoints),
        }
    return out


def flattening_markdown(result: dict[str, dict[str, Any]]) -> str:
    """The budget check of :func:`flattening` as a markdown table: per card and learner the
    IQM over seeds of J at each checkpoint, the last one's change against the mean of the
    others, and whether the card passes."""
    if not result:
        return ""
    cps = next(iter(result.values()))["checkpoints"]
    head = " | ".join(f"J IQM @ {c}" for c in cps)
    lines = [
        "Budget check (docs/protocol.md: the two learners with the lowest final IQM per card; "
        "the card passes when each one's IQM at the last checkpoint is within 1 % of the "
        "mean of the earlier ones):",
        "",
        f"| card | learner | {head} | change | card passes |",
        "|---|---|" + "---:|" * len(cps) + "---:|---|",
    ]
    for card, res in result.items():
        for algo, v in res["learners"].items():
            js = " | ".join("-" if math.isnan(j) else f"{j:.4g}" for j in v["iqm"])
            change = "-" if math.isnan(v["change"]) else f"{100 * v['change']:.2f} %"
            verdict = "yes" if res["pass"] else "no"
            lines.append(f"| {card} | {algo} | {js} | {change} | {verdict} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """``python -m switched_marl.bench.board_stats --store S [--suite X] [--out F]``: the
    statistics of a store's runs (one per seed, ``leaderboard.suite_runs``) as markdown."""
    import argparse
    from pathlib import Path

    from switched_marl.bench.leaderboard import suite_runs
    from switched_marl.bench.store import ResultsStore

    ap = argparse.ArgumentParser(description="cross-card statistics of a results store")
    ap.add_argument("--store", type=Path, required=True)
    ap.add_argument("--suite", default=None)
    ap.add_argument("--reps", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if not args.store.is_file():
        print(f"error: results store {args.store}: no such file")
        return 1
    with ResultsStore(args.store, readonly=True) as store:
        runs = suite_runs(store, args.suite)
    records = records_of(runs)
    refs = {}
    for card in dict.fromkeys(c for c, *_ in records):
        ref = card_reference(card)
        if ref is not None:
            refs[card] = ref
    kept = [r for r in records if r[0] in refs]
    text = stats_markdown(board_stats(kept, refs, reps=args.reps))
    text += "\n" + flattening_markdown(flattening(runs))
    if len(kept) < len(records):
        text += f"- {len(records) - len(kept)} runs left out: their card has no J* yet\n"
    if args.out is None:
        print(text, end="")
    else:
        args.out.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
