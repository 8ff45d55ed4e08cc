"""What a tuning study did, read back from its Optuna storage: per study the budget, the
trials by state, the best trial, the CPU time and machines, and one row per trial
(``switched-marl tune-summary``; committed next to the studies as their summary)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from switched_marl.tune.study import check_storage

__all__ = ["format_summaries", "study_summaries"]

_STATES = ("COMPLETE", "PRUNED", "FAIL", "RUNNING", "WAITING")


def _episodes_trained(trial: Any, budget: dict[str, int]) -> int | None:
    """Episodes each of the trial's seeds trained: the budget, or the pruning checkpoint."""
    if trial.state.name == "COMPLETE":
        return int(budget["episodes_per_trial"])
    if trial.state.name == "PRUNED" and trial.intermediate_values:
        return int(max(trial.intermediate_values))
    return None


def study_summaries(storage: str | Path) -> list[dict[str, Any]]:
    """One summary per study in the SQLite ``storage`` (a file that is not an Optuna
    storage raises ``ValueError`` naming it)."""
    import optuna

    path = Path(storage)
    if not path.is_file():
        raise ValueError(f"{path}: no such storage file")
    check_storage(path)
    url = f"sqlite:///{path.resolve()}"
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    names = optuna.get_all_study_names(storage=url)
    out = []
    for name in names:
        study = optuna.load_study(study_name=name, storage=url)
        attrs = study.user_attrs
        budget = attrs.get("budget", {})
        trials = study.get_trials(deepcopy=False)
        counts = {s: sum(t.state.name == s for t in trials) for s in _STATES}
        complete = [t for t in trials if t.state.name == "COMPLETE"]
        best = max(complete, key=lambda t: t.value) if complete else None
        rows, cpu_s, seed_episodes, machines = [], 0.0, 0, set()
        for t in trials:
            episodes = _episodes_trained(t, budget)
            wall = t.user_attrs.get("wall_s")
            if isinstance(wall, int | float):
                cpu_s += float(wall)
            if episodes is not None:
                seed_episodes += episodes * len(t.user_attrs.get("scores") or [])
            machine = t.user_attrs.get("machine") or {}
            if machine.get("cpu"):
                machines.add(str(machine["cpu"]))
            rows.append(
                {
                    "number": t.number,
                    "state": t.state.name,
                    "value": t.value,
                    "episodes": episodes,
                    "scores": t.user_attrs.get("scores"),
                    "wall_s": wall,
                    "cpu": machine.get("cpu"),
                    "retry_of": t.user_attrs.get("retry_of"),
                    "start": t.user_attrs.get("start"),
                    "params": dict(t.params),
                }
            )
        out.append(
            {
                "study": name,
                "storage": str(path),
                "env": attrs.get("env"),
                "algorithm": attrs.get("algorithm"),
                "budget": budget,
                "objective": attrs.get("objective"),
                # studies made before the J*-free tuning score stored none: theirs was the
                # normalised score
                "score": attrs.get("score", "normalized score"),
                "tuning_seeds": attrs.get("tuning_seeds"),
                "pruner": attrs.get("pruner"),
                "search_space": attrs.get("search_space"),
                "trials_run": counts["COMPLETE"] + counts["PRUNED"],
                "states": counts,
                "best_trial": None if best is None else best.number,
                "best_value": None if best is None else float(best.value),
                "best_params": None if best is None else dict(best.params),
                "wall_s": round(cpu_s, 1),
                "seed_episodes": seed_episodes,
                "machines": sorted(machines),
                "trials": rows,
            }
        )
    return out


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        return f"{value:.4g}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return str(value)


def format_summaries(summaries: list[dict[str, Any]]) -> str:
    """Markdown: a table of the studies, then each study's trials."""
    lines = [
        "# Tuning studies",
        "",
        "Read back from their Optuna storages by `switched-marl tune-summary`; the protocol: "
        "docs/protocol.md. CPU s: the sum of the trials' wall times.",
        "",
        "| study | trials run / budget | complete | pruned | failed (requeued) | best trial | "
        "best value | CPU s | seed-episodes | CPU |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for s in summaries:
        c = s["states"]
        lines.append(
            f"| {s['study']} | {s['trials_run']} / {s['budget'].get('trials')} | "
            f"{c['COMPLETE']} | {c['PRUNED']} | {c['FAIL']} | {_fmt(s['best_trial'])} | "
            f"{_fmt(s['best_value'])} | {s['wall_s']:.0f} | {s['seed_episodes']} | "
            f"{'; '.join(s['machines']) or 'not recorded'} |"
        )
    for s in summaries:
        params = sorted({k for t in s["trials"] for k in t["params"]})
        # a study whose trials ran on more than one CPU model says which ran where
        by_cpu = len(s["machines"]) > 1
        lines += [
            "",
            f"## {s['study']}",
            "",
            f"{s['env']} x {s['algorithm']}; budget {s['budget']}; objective: {s['objective']} "
            f"of {s['score']} over tuning seeds {s['tuning_seeds']}; pruner: {s['pruner']}; "
            f"search space {s['search_space']}; storage `{s['storage']}`.",
            "",
            "| # | state | value | episodes | scores | CPU s | "
            + ("CPU | " if by_cpu else "")
            + " | ".join(params)
            + " |",
            "|---:|---|---:|---:|---|---:|" + "---|" * (len(params) + by_cpu),
        ]
        for t in s["trials"]:
            note = t["state"]
            if t["retry_of"] is not None:
                note += f" (retry of {t['retry_of']})"
            if t["start"]:
                note += f" ({t['start']})"
            cells = [
                str(t["number"]),
                note,
                _fmt(t["value"]),
                _fmt(t["episodes"]),
                _fmt(t["scores"]),
                _fmt(t["wall_s"]),
                *([_fmt(t["cpu"]) or "not recorded"] if by_cpu else []),
                *(_fmt(t["params"].get(k)) for k in params),
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
