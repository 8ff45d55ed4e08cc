"""Export the results store: ``csv`` (one row per run) or ``json`` (marl-eval layout).

The JSON is the raw-data layout that marl-eval's ``data_process_pipeline`` and
``create_matrices_for_rliable`` read (marl-eval 0.0.4), one file for all runs::

    {
      "switched_marl": {                      # environment name (the suite's family)
        "FO-v0": {                            # task name (the env id)
          "smaddpg": {                        # algorithm name
            "run_0": {                        # "run_<seed>"
              "step_0":   {"step_count": 0,  "return": [-21.1], "normalized_score": [0.2]},
              "step_1":   {"step_count": 10, "return": [-14.2], "normalized_score": [0.6]},
              ...                             # one per evaluation (step_count = episodes)
              "absolute_metrics": {"return": [-3.02], "normalized_score": [0.97]}
            }
          }
        }
      }
    }

What marl-eval needs, and this layout guarantees:

- **the same metrics in every step** (``absolute_metrics`` included): marl-eval reads each
  absolute metric's ``mean_<metric>`` in every step. ``normalized_score`` is exported for
  all tasks or for none (only when every exported env has a usable reference J* and
  :mod:`switched_marl.optimal.scores` is available).
- **higher is better**: marl-eval treats every metric so. The cost J is therefore
  exported as ``return`` = -J only (J itself is in the CSV).
- **the same steps in every run**: marl-eval indexes every run by the first run's step
  names, so only the evaluation points (``step_count``) that every exported run has are
  exported, numbered ``step_0, step_1, ...`` alike in every run.
- algorithm names without commas (marl-eval rejects them: ``ValueError`` here).

marl-eval min/max-normalises a metric listed in ``metrics_to_normalize`` by the smallest
and largest value over the runs it is given, not by J*: pass ``metrics_to_normalize=[]``
and read ``normalized_score`` (``(J_zero - J) / (J_zero - J*)``, 1 = optimal) for scores
comparable across papers. Failed runs are left out of the JSON (they have no final
policy) and are in the CSV with their reason. Every list holds one value: the evaluation
protocol runs one deterministic episode from the card's x0. The JSON holds one run per
seed, as the leaderboard counts them (the current configuration's when the store also
holds older ones); the CSV holds every stored run, with its ``config_hash``.

Model-based references (zero, LQR, MPC: runs stored with ``kind = "model-based"``) are
learners' comparators, not learners: the CSV labels them in its ``kind`` column with their
compute per episode and per step; the marl-eval JSON leaves them out (they have one
evaluation at episode 0, which would cut every run's steps down to that one).
"""

from __future__ import annotations

import csv
import io
import json
import math
from typing import Any

from switched_marl.bench.store import ResultsStore

__all__ = ["CSV_COLUMNS", "export_csv", "export_json", "marl_eval_data"]

CSV_COLUMNS = [
    "suite",
    "env_id",
    "algo",
    "seed",
    "status",
    "reason",
    "final_J",
    "episodes",
    "wall_time_s",
    "config_hash",
    "env_version",
    "env_card_hash",
    "package_version",
    "git_commit",
    "finished_at",
    "curve_episodes",
    "curve_J",
    "agent_stats",
    "config",
    "message",
    "kind",
    "compute_s_per_episode",
    "compute_s_per_step",
]


def export_csv(store: ResultsStore, suite: str | None = None) -> str:
    """One CSV row per stored run; the curve as space-separated episodes and Js."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS)
    writer.writeheader()
    for r in store.runs(suite):
        writer.writerow(
            {
                "suite": r.suite,
                "env_id": r.env_id,
                "algo": r.algo,
                "seed": r.seed,
                "status": r.status,
                "reason": r.reason,
                "final_J": r.final_J,
                "episodes": r.episodes,
                "wall_time_s": r.wall_time_s,
                "config_hash": r.config_hash,
                "env_version": r.env_version,
                "env_card_hash": r.env_card_hash,
                "package_version": r.package_version,
                "git_commit": r.git_commit,
                "finished_at": r.finished_at,
                "curve_episodes": " ".join(str(e) for e, _ in r.curve),
                "curve_J": " ".join(repr(j) for _, j in r.curve),
                "agent_stats": json.dumps(r.agent_stats, sort_keys=True),
                "config": json.dumps(r.config, sort_keys=True),
                "message": r.message,
                "kind": r.extra.get("kind", "learner"),
                "compute_s_per_episode": (r.extra.get("compute") or {}).get("seconds_per_episode"),
                "compute_s_per_step": (r.extra.get("compute") or {}).get("seconds_per_step"),
            }
        )
    return buf.getvalue()


def _score(env_id: str, j: float, refs: dict[str, Any]) -> float | None:
    from switched_marl.bench.leaderboard import reference_of, scores_module, usable_j_star

    scores = scores_module()
    if scores is None:
        return None
    if env_id not in refs:
        refs[env_id] = reference_of(env_id)
    j_star = usable_j_star(refs[env_id])
    if j_star is None:
        return None
    return float(scores.normalized_score(j, float(refs[env_id]["J_zero"]), j_star))


def marl_eval_data(
    store: ResultsStore, suite: str | None = None, references: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The ok runs in the marl-eval raw-data layout (see the module docstring), one per
    seed (:func:`~switched_marl.bench.leaderboard.suite_runs`)."""
    from switched_marl.bench.leaderboard import suite_runs

    refs: dict[str, Any] = dict(references or {})
    runs = [
        r
        for r in suite_runs(store, suite)
        if r.status == "ok" and r.final_J is not None and r.extra.get("kind") != "model-based"
    ]
    for r in runs:
        if "," in r.algo:
            raise ValueError(f"marl-eval rejects algorithm names with commas: {r.algo!r}")
    curves = [
        {int(e): float(j) for e, j in r.curve if j is not None and math.isfinite(j)} for r in runs
    ]
    common = sorted(set.intersection(*(set(c) for c in curves))) if curves else []
    scores: dict[int, list[float | None]] = {}
    for i, (r, curve) in enumerate(zip(runs, curves, strict=True)):
        js = [curve[e] for e in common] + [float(r.final_J)]
        scores[i] = [_score(r.env_id, j, refs) for j in js]
    with_score = bool(scores) and all(v is not None for s in scores.values() for v in s)
    tasks: dict[str, Any] = {}
    for i, (r, curve) in enumerate(zip(runs, curves, strict=True)):
        run: dict[str, Any] = {}
        for k, episode in enumerate(common):
            step: dict[str, Any] = {"step_count": episode, "return": [-curve[episode]]}
            if with_score:
                step["normalized_score"] = [scores[i][k]]
            run[f"step_{k}"] = step
        absolute: dict[str, list[Any]] = {"return": [-float(r.final_J)]}
        if with_score:
            absolute["normalized_score"] = [scores[i][-1]]
        run["absolute_metrics"] = absolute
        tasks.setdefault(r.env_id, {}).setdefault(r.algo, {})[f"run_{r.seed}"] = run
    return {"switched_marl": tasks}


def export_json(
    store: ResultsStore, suite: str | None = None, references: dict[str, Any] | None = None
) -> str:
    """:func:`marl_eval_data` as indented JSON text."""
    return json.dumps(marl_eval_data(store, suite, references), indent=2) + "\n"
