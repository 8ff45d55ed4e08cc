"""The protocol block of a leaderboard: how its numbers were made (docs/protocol.md).

Track, evaluation seeds, per algorithm the preset's provenance (Table I, or the tuning
study with its budget), the training budget, the J* source, and the CPU models and library
versions of the runs, from the stored machine records. It says when runs of one table
came from different CPU models (per-seed float32 results differ between them), when the
algorithms' tuning budgets differ, and when runs were made under another configuration
than the suite's current presets (those are not runs of the suite's track).
"""

from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["preset_track", "protocol_block", "seed_ranges", "tuning_problems"]

_LIBRARIES = ("python", "torch", "torchrl", "tensordict", "numpy")
#: the kind a model-based reference's runs are stored with (``algorithms.base.MODEL_BASED``)
MB = "model-based"


def seed_ranges(seeds: Sequence[int]) -> str:
    """``[0, 1, 2, 5]`` as ``"0-2, 5"``."""
    out: list[str] = []
    for s in sorted(set(seeds)):
        if out and s == int(out[-1].split("-")[-1]) + 1:
            out[-1] = f"{out[-1].split('-')[0]}-{s}"
        else:
            out.append(str(s))
    return ", ".join(out) or "none"


def preset_track(path: Path | None) -> tuple[str, dict[str, dict[str, Any]]]:
    """``(track, {env: provenance})`` of a preset file: ``"tuned"`` for a file with
    ``track = "tuned"``, ``"paper"`` for a built-in `paper` preset, else ``"custom"``."""
    if path is None or not path.is_file():
        return "custom", {}
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    if data.get("track") == "tuned":
        envs = data.get("envs", {})
        return "tuned", {env: dict(t.get("provenance", {})) for env, t in envs.items()}
    if data.get("track") == "catalogue":  # issue 43: one preset for every card
        return "catalogue", {}
    from switched_marl.catalogue import data_dir

    builtin = path.resolve().parent == (data_dir("algorithms")).resolve()
    return ("paper" if builtin else "custom"), {}


def _suite(suite: Any) -> Any:
    """``suite`` loaded: a suite name or path (None if it does not load), or a loaded suite."""
    if suite is None:
        return None
    if hasattr(suite, "settings"):  # already loaded (a suite given by path keeps its path)
        return suite
    from switched_marl.bench.suite import SuiteError, load_suite

    try:
        return load_suite(suite, algorithms=lambda name: None)
    except (SuiteError, FileNotFoundError, KeyError, ValueError):
        return None


def _preset_of(loaded: Any, algo: str, env_id: str) -> Path | None:
    from switched_marl.algorithms.presets import default_preset_path

    value = loaded.settings(algo, env_id).get("preset") if loaded is not None else None
    return Path(value) if value else default_preset_path(algo)


def _provenance_text(track: str, prov: dict[str, Any]) -> str:
    """What a leaderboard says of one (algorithm, env) preset of ``track``."""
    if track == MB:  # issue 42: no preset, nothing trained
        return "model-based reference (knows the dynamics, never the optimum), no training"
    if track == "paper":
        return "paper preset (Table I + project-wide deviations), no tuning"
    if track == "catalogue":  # issue 43
        return "catalogue preset (one for every card, no tuning)"
    if track != "tuned":
        return "a custom preset (not a track of the protocol)"
    if not prov:
        return "NO tuned configuration (no study has written one)"
    b = prov.get("budget", {})
    complete = "" if prov.get("complete", True) else " (INCOMPLETE study)"
    return (
        f"study {prov.get('study')}, {prov.get('trials_run')} of "
        f"{b.get('trials')} trials run{complete}, best value {prov.get('best_value'):.4g}, "
        f"budget {b.get('trials')} trials x {b.get('seeds_per_trial')} seeds x "
        f"{b.get('episodes_per_trial')} episodes, tuning seeds "
        f"{seed_ranges(prov.get('tuning_seeds', []))}, switched-marl "
        f"{prov.get('package_version')}, {prov.get('date')}"
    )


def _provenance_lines(algo: str, texts: dict[str, str], all_envs: Sequence[str]) -> list[str]:
    """One line per distinct provenance of ``algo``, naming its envs (or "every env")."""
    by_text: dict[str, list[str]] = {}
    for env_id, text in texts.items():
        by_text.setdefault(text, []).append(env_id)
    lines = []
    for text, envs in by_text.items():
        where = f"every env ({len(envs)})" if len(envs) == len(all_envs) > 1 else ", ".join(envs)
        lines.append(f"{algo} on {where}: {text}")
    return lines


def tuning_problems(
    suite: Any, envs: Sequence[str], algos: Sequence[str], running: Sequence[str] | None = None
) -> list[str]:
    """Why ``envs`` x ``algos`` of ``suite`` (loaded) are not a fair tuned-track comparison
    yet, one line each naming the preset file, the field and its value: a tuned preset whose
    study is unfinished (``complete = false``) or whose env no study has tuned, and an env on
    which the algorithms' tuning budgets differ. Empty for other tracks, or when fair.

    ``running``: the algorithms whose runs are asked for (default: all of ``algos``). Only
    their presets must be final; the budgets are compared over all of ``algos``, so a
    finished study's runs can start while another algorithm's equal-budget study goes on.
    """
    problems: list[str] = []
    running = list(algos) if running is None else list(running)
    for env_id in envs:
        budgets: dict[str, str] = {}
        for algo in algos:
            path = _preset_of(suite, algo, env_id)
            track, provs = preset_track(path)
            if track != "tuned":
                continue
            prov = provs.get(env_id)
            if not prov:
                if algo in running:
                    problems.append(f"{path}: no envs.{env_id}.provenance: no study has tuned it")
                continue
            if algo in running and not prov.get("complete", True):
                b = prov.get("budget", {})
                problems.append(
                    f"{path}: envs.{env_id}.provenance.complete = false ({prov.get('trials_run')}"
                    f" of {b.get('trials')} trials run): the study is unfinished"
                )
            budget = prov.get("budget", {})
            budgets[algo] = (
                f"{budget.get('trials')} trials x {budget.get('seeds_per_trial')} seeds x "
                f"{budget.get('episodes_per_trial')} episodes"
            )
        if len(set(budgets.values())) > 1:
            problems.append(
                f"envs.{env_id}: the algorithms' tuning budgets differ ("
                + "; ".join(f"{a}: {b}" for a, b in budgets.items())
                + ")"
            )
    return problems


def protocol_block(runs: Sequence[Any], suite: Any) -> list[str]:
    """The protocol lines of a leaderboard over ``runs`` (store records) of ``suite`` (a
    name, a path or a loaded :class:`~switched_marl.bench.suite.Suite`)."""
    loaded = _suite(suite)
    order = (list(loaded.envs), list(loaded.algorithms)) if loaded is not None else ([], [])
    envs = sorted(
        {r.env_id for r in runs},
        key=lambda e: (e not in order[0], order[0].index(e) if e in order[0] else 0, e),
    )
    algos = sorted(
        {r.algo for r in runs},
        key=lambda a: (a not in order[1], order[1].index(a) if a in order[1] else 0, a),
    )
    lines: list[str] = []
    tracks: dict[str, str] = {}
    prov_lines: list[str] = []
    budgets: dict[str, set[str]] = {}
    # the runs' stored kind, as the leaderboard's model-based block reads it (torch-free)
    model_based = {r.algo for r in runs if (getattr(r, "extra", None) or {}).get("kind") == MB}
    for algo in algos if loaded is not None else []:  # no suite: no presets to name
        texts = {}
        for env_id in envs:
            track, provs = preset_track(_preset_of(loaded, algo, env_id))
            track = MB if algo in model_based else track
            tracks[f"{algo}/{env_id}"] = track
            prov = provs.get(env_id, {})
            texts[env_id] = _provenance_text(track, prov)
            if track == "tuned" and prov:
                budgets.setdefault(env_id, set()).add(repr(sorted(prov["budget"].items())))
        prov_lines += _provenance_lines(algo, texts, envs)
    kinds = sorted(set(tracks.values()) - {MB}) or sorted(set(tracks.values()))
    track_text = ", ".join(kinds) or "unknown (no suite: runs of any configuration)"
    lines.append(f"protocol: track {track_text} (docs/protocol.md)")
    lines.append(f"evaluation seeds: {seed_ranges([r.seed for r in runs])}")
    lines += [f"preset: {p}" for p in prov_lines]
    unequal = [env for env, b in budgets.items() if len(b) > 1]
    if unequal:
        lines.append(f"WARNING: the algorithms' tuning budgets differ on {', '.join(unequal)}")
    budget = Counter(
        f"{r.config.get('episodes')} episodes, eval every {r.config.get('eval_every')}"
        + (f", overrides {r.config['overrides']}" if r.config.get("overrides") else "")
        for r in runs
    )
    lines.append("training budget: " + "; ".join(f"{k} ({n} runs)" for k, n in budget.items()))
    lines += [f"J* source: {_j_star_source(env_id)}" for env_id in envs]
    cpus = Counter(str(r.machine.get("cpu", "unknown")) for r in runs)
    lines.append("CPU: " + "; ".join(f"{cpu} ({n} runs)" for cpu, n in cpus.items()))
    if len(cpus) > 1:
        lines.append(
            f"WARNING: runs came from {len(cpus)} CPU models; per-seed float32 results "
            "differ between CPU models, so compare across them only through the CIs"
        )
    libs = Counter(
        ", ".join(f"{k} {r.machine.get(k)}" for k in _LIBRARIES if r.machine.get(k)) for r in runs
    )
    lines.append("libraries: " + "; ".join(f"{k} ({n} runs)" for k, n in libs.items()))
    from switched_marl.bench.reproducibility import reproducibility_lines  # issue 43

    lines += reproducibility_lines(runs)
    if loaded is not None:
        keys = {spec.key for spec in loaded.runs()}
        stale = [r for r in runs if (r.suite, r.env_id, r.algo, r.seed, r.config_hash) not in keys]
        if stale:
            lines.append(
                f"WARNING: {len(stale)} of {len(runs)} runs were made under another "
                f"configuration than the suite's current presets: they are not "
                f"{'/'.join(kinds)}-track runs; rerun the suite to replace them"
            )
    return lines


def _j_star_source(env_id: str) -> str:
    from switched_marl.catalogue import load_system

    ref = load_system(env_id).reference
    method = str(ref.get("method", "")).split(":")[0].split(";")[0]
    return (
        f"{env_id}: J* = {ref.get('J_star')} ({ref.get('status', 'pending')}; "
        f"{method or 'no method recorded'}; {ref.get('date', 'no date')}); scores only"
    )
