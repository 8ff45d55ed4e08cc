"""The paper's Table I and claims beside the project's numbers on every committed track.

``python -m switched_marl.bench.paper_claims [--out FILE]`` reads the committed stores
(``benchmarks/results/<track>/bench.sqlite`` of the ``paper``, ``tuned`` and
``tuned_heldout`` suites) and writes markdown: per track, env and algorithm the final J
of the deterministic policy from x0 (mean, std and IQR across seeds, IQM gap), the
SMADDPG bootstrap rule of the rows (``own``: the paper's; ``next_region``: the one both
tuned presets chose), and the paper's two claims (Zhou et al. 2023, Sec. V: SMADDPG reaches
a higher reward, i.e. a lower J, and a lower variance across seeds than DDPG on FO and MR)
checked on each track: mean J, std of J and rliable's P(SMADDPG < DDPG in J) with its 95 %
stratified-bootstrap CI. The tuned presets' seeds 0-9 and 10-19 are pooled as one more row.
The paper states its claims on learning curves (episode rewards during training); these
tables hold the final policies' costs, the closest the stores have.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["TABLE_I", "bootstrap_rule", "claims_markdown", "main", "track_rows"]

#: Table I of the paper (actor, critic, batch, actor lr, critic lr, noise), per env and
#: algorithm, typed in from its LaTeX source (``tests/test_protocol.py`` holds the same).
TABLE_I = {
    ("FO-v0", "smaddpg"): ("(32,32,32)", "(32,32)", 64, 1e-4, 2e-4, 0.05),
    ("FO-v0", "ddpg"): ("(256,256)", "(256,256)", 64, 1e-4, 2e-4, 0.05),
    ("MR-v0", "smaddpg"): ("(256,256)", "(256,256)", 64, 1e-4, 2e-4, 0.05),
    ("MR-v0", "ddpg"): ("(256,256,256)", "(256,256)", 64, 1e-4, 2e-4, 0.05),
}

TRACKS = ("paper", "tuned", "tuned_heldout")
ENVS = ("FO-v0", "MR-v0")
ALGOS = ("ddpg", "smaddpg", "iddpg")
REPS = 2000


def _preset_path(preset: str | None, algo: str) -> Path | None:
    """The stored run's preset file at this checkout (stores name the path they ran with)."""
    from switched_marl.algorithms.presets import default_preset_path
    from switched_marl.catalogue import data_dir

    if preset is None:
        return default_preset_path(algo)
    path = Path(preset)
    if path.is_file():
        return path
    parts = path.parts
    if "algorithms" in parts:  # a checkout elsewhere: the same file under this one's data
        rel = Path(*parts[len(parts) - parts[::-1].index("algorithms") :])
        return data_dir("algorithms") / rel
    return None


def bootstrap_rule(run: Any) -> str:
    """The SMADDPG bootstrap rule of a stored run (its preset resolved at this checkout,
    which the run key ties to the run), or ``-`` for another algorithm."""
    if run.algo != "smaddpg":
        return "-"
    from switched_marl.algorithms.ddpg import SMADDPGConfig
    from switched_marl.algorithms.presets import resolve

    config, _ = resolve(
        SMADDPGConfig,
        run.env_id,
        _preset_path(run.config.get("preset"), run.algo),
        overrides=run.config.get("overrides") or {},
    )
    return str(config.bootstrap)


def _stats(js: np.ndarray, j_star: float) -> dict[str, float]:
    from switched_marl.bench.stats import iqm_ci

    q1, q3 = np.percentile(js, [25, 75])
    iqm, _ = iqm_ci(js, REPS, seed=0)
    return {
        "n": len(js),
        "mean": float(js.mean()),
        "std": float(js.std(ddof=1)) if len(js) > 1 else 0.0,
        "q1": float(q1),
        "q3": float(q3),
        "iqm_gap": iqm / j_star - 1.0,
    }


def track_rows(root: Path) -> dict[str, dict[tuple[str, str], dict[str, Any]]]:
    """Per track (and the pooled tuned seeds 0-19): (env, algo) -> J per seed and rule."""
    from switched_marl.bench.leaderboard import suite_runs
    from switched_marl.bench.store import ResultsStore

    out: dict[str, dict[tuple[str, str], dict[str, Any]]] = {}
    for track in TRACKS:
        with ResultsStore(root / track / "bench.sqlite", readonly=True) as store:
            runs = suite_runs(store, track)
        cells: dict[tuple[str, str], dict[str, Any]] = {}
        for r in runs:
            if r.status != "ok" or r.final_J is None or not math.isfinite(r.final_J):
                continue
            cell = cells.setdefault((r.env_id, r.algo), {"J": {}, "rules": set()})
            cell["J"][r.seed] = r.final_J
            cell["rules"].add(bootstrap_rule(r))
        out[track] = cells
    pooled: dict[tuple[str, str], dict[str, Any]] = {}
    for key in set(out["tuned"]) & set(out["tuned_heldout"]):
        a, b = out["tuned"][key], out["tuned_heldout"][key]
        pooled[key] = {"J": {**a["J"], **b["J"]}, "rules": a["rules"] | b["rules"]}
    out["tuned, seeds 0-19 pooled"] = pooled
    return out


def _claims(cells: dict[tuple[str, str], dict[str, Any]], env: str) -> str:
    from switched_marl.bench.stats import poi_ci

    sm, dd = cells.get((env, "smaddpg")), cells.get((env, "ddpg"))
    if not sm or not dd:
        return "-"
    js, jd = np.array(list(sm["J"].values())), np.array(list(dd["J"].values()))
    reward = "yes" if js.mean() < jd.mean() else "no"
    variance = "yes" if js.std(ddof=1) < jd.std(ddof=1) else "no"
    n = min(len(js), len(jd))  # rliable's P(X > Y) on -J, one task
    p, (lo, hi) = poi_ci(-js[:n, None], -jd[:n, None], REPS, seed=2)
    return f"higher reward: {reward}; lower variance: {variance}; P = {p:.2f} [{lo:.2f}, {hi:.2f}]"


def claims_markdown(root: Path) -> str:
    """The whole document (module docstring) from the stores under ``root``."""
    from switched_marl.catalogue import load_system

    rows = track_rows(root)
    lines = [
        "# The paper's Table I and claims beside the project's tracks",
        "",
        "Generated by `python -m switched_marl.bench.paper_claims --out "
        "docs/paper_claims.md` from the committed stores (do not edit by hand). J is the "
        "final deterministic policy's cost from the card's x0; IQR is [Q1, Q3] across seeds; "
        "P is rliable's probability that SMADDPG's J is below DDPG's (95 % stratified "
        "bootstrap CI). The paper states its claims on learning curves (Sec. V: 'SMADDPG "
        "has a higher reward', 'lower variance'); here they are checked on the final costs.",
        "",
        "## Table I (the paper)",
        "",
        "| env | algorithm | actor | critic | batch | actor lr | critic lr | noise |",
        "|---|---|---|---|---:|---:|---:|---:|",
    ]
    for (env, algo), (a, c, b, alr, clr, noise) in TABLE_I.items():
        name = "VDDPG" if algo == "ddpg" else "SMADDPG"
        lines.append(f"| {env} | {name} | {a} | {c} | {b} | {alr:g} | {clr:g} | {noise:g} |")
    for track, cells in rows.items():
        lines += ["", f"## Track `{track}`", ""]
        lines.append(
            "| env (J*) | algorithm | SMADDPG bootstrap | seeds | J mean | J std | J IQR | "
            "IQM gap |"
        )
        lines.append("|---|---|---|---:|---:|---:|---|---:|")
        for env in ENVS:
            j_star = float(load_system(env).reference["J_star"])
            for algo in ALGOS:
                cell = cells.get((env, algo))
                if not cell:
                    continue
                s = _stats(np.array(list(cell["J"].values())), j_star)
                rule = "/".join(sorted(cell["rules"]))
                lines.append(
                    f"| {env} ({j_star:.5g}) | {algo} | {rule} | {s['n']} | {s['mean']:.4f} "
                    f"| {s['std']:.4f} | [{s['q1']:.4f}, {s['q3']:.4f}] "
                    f"| {100 * s['iqm_gap']:.2f} % |"
                )
        lines.append("")
        for env in ENVS:
            lines.append(
                f"- {env}, the paper's claims for SMADDPG over DDPG: {_claims(cells, env)}"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Write the document (to ``--out``, else stdout)."""
    ap = argparse.ArgumentParser(description="the paper's Table I and claims beside the tracks")
    ap.add_argument("--root", type=Path, default=Path("benchmarks/results"))
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    text = claims_markdown(args.root)
    if args.out is None:
        print(text, end="")
    else:
        args.out.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
