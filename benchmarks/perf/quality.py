"""Quality benchmark (issue 4): final J and optimality gap of DDPG, SMADDPG and IDDPG.

Every run is ``switched_marl.training.train`` with the algorithm's preset
(``algorithms/<algo>.toml``: Table I plus the documented defaults) and the given budget;
the final deterministic evaluation from the card's x0 gives J, the gap ``J / J* - 1`` and
the normalised score. Runs go to ``--runs`` (one folder per env/algo/seed with
``summary.json``, ``curve.csv``, ``policy.pt``); a rerun skips every run whose
``summary.json`` exists (resumable), so the command can be interrupted and repeated.

    python benchmarks/perf/quality.py --envs FO-v0 MR-v0 --seeds 0 1 2 --workers 2

writes ``benchmarks/results/perf/quality.md`` (per env x algorithm: mean +- std of the
final J over seeds, gap, normalised score, wall time, updates/s; the machine; the command).
``--set FIELD=VALUE`` overrides a config field for every run (e.g. the update regime);
``--env-set ENV:FIELD=VALUE`` for one env only. An entry of ``--algos`` may carry its own
overrides, ``smaddpg+bootstrap=next_region`` (a variant, reported on its own row).
``--reference ENV=J`` supplies J* for an env whose card has none yet (e.g. a best known
upper bound); the report says so. All of it is recorded in the report.
``--lockstep N`` trains the seeds of each env x algorithm in groups of at most N in one
process (``train_lockstep``: the same runs per seed to floating-point tolerance, faster).
For an algorithm that evaluates an averaged policy (one with the optional
``last_iterate()`` method), the report also gives the gap of its last iterate, evaluated
alongside in the same run.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
REPORT = ROOT / "benchmarks" / "results" / "perf" / "quality.md"
ALGOS = ("ddpg", "smaddpg", "iddpg")


def _value(text: str) -> Any:
    import tomllib

    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _parse_sets(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set expects FIELD=VALUE, got {item!r}")
        out[key.strip()] = _value(value)
    return out


def _split_algo(spec: str) -> tuple[str, dict[str, Any]]:
    """``"smaddpg+bootstrap=next_region"`` -> ``("smaddpg", {"bootstrap": "next_region"})``."""
    name, *sets = spec.split("+")
    return name, _parse_sets(sets)


def _gap(J: float, J_star: float) -> float:
    return J / J_star - 1.0


def _run_one(job: dict[str, Any]) -> dict[str, Any]:
    """Train one (env, algo, seed) in this worker process; returns its summary."""
    import logging
    import warnings

    logging.getLogger("torchrl").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(1)
    from switched_marl.training.api import train

    overrides, train_overrides = _split_overrides(job)
    result = train(
        job["env"],
        job["algo"],
        seed=job["seed"],
        overrides=overrides,
        train_overrides=train_overrides,
        out=job["out"],
        logger=None,
        threads=1,
    )
    return {**result.summary, "label": job["label"]}


def _run_group(jobs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Train the seeds of ``jobs`` (one env x algorithm) in lockstep in this worker."""
    import logging
    import warnings

    logging.getLogger("torchrl").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore")
    from switched_marl.training.api import train_lockstep

    job = jobs[0]
    overrides, train_overrides = _split_overrides(job)
    results = train_lockstep(
        job["env"],
        job["algo"],
        seeds=[j["seed"] for j in jobs],
        overrides=overrides,
        train_overrides=train_overrides,
        outs=[j["out"] for j in jobs],
        threads=1,
    )
    return [{**r.summary, "label": job["label"]} for r in results]


def _split_overrides(job: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """A job's (config overrides, train overrides with its budget and eval interval)."""
    from switched_marl.algorithms.base import TrainConfig

    overrides = dict(job["overrides"])
    train_fields = set(TrainConfig.__dataclass_fields__)
    train_overrides = {k: overrides.pop(k) for k in list(overrides) if k in train_fields}
    train_overrides["episodes"] = job["episodes"]
    train_overrides["eval_every"] = job["eval_every"]
    return overrides, train_overrides


def _last_gap(summary: dict[str, Any], j_star: float | None) -> float | None:
    """The gap of the last iterate of an averaged-policy run (None for other runs)."""
    last = summary.get("final_last_iterate")
    if last is None or j_star is None:
        return None
    return _gap(float(last["J"]), float(j_star))


def _machine() -> dict[str, Any]:
    from switched_marl.machine import machine_summary

    return machine_summary()


def _fmt(values: list[float], digits: int = 4, pct: bool = False) -> str:
    if not values:
        return "-"
    k = 100.0 if pct else 1.0
    mean = statistics.fmean(values) * k
    std = statistics.stdev(values) * k if len(values) > 1 else 0.0
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def write_report(
    summaries: list[dict[str, Any]],
    args: argparse.Namespace,
    loads: list[tuple[float, ...]],
    references: dict[str, float],
) -> str:
    """The markdown report of the finished runs (also written to ``args.report``)."""
    from switched_marl.catalogue import load_system

    machine = _machine()
    lines = [
        "# Quality benchmark: final J and optimality gap (issue 4)",
        "",
        "Generated by `benchmarks/perf/quality.py`; do not edit by hand. Every number is",
        "measured: the final deterministic evaluation from the card's x0 after training",
        "(J in float64, gap = J / J* - 1, score = (J_zero - J) / (J_zero - J*)).",
        "",
        "Command:",
        "",
        "    " + " ".join(["python", "benchmarks/perf/quality.py", *sys.argv[1:]]),
        "",
        "| env | algorithm | seeds | episodes | updates/run | final J (mean ± std) "
        "| gap % (mean ± std) | best gap % | score | last-iterate gap % | wall s/run "
        "| updates/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    best: dict[str, tuple[float, str]] = {}
    for env in args.envs:
        system = load_system(env)
        j_zero = system.zero_control_cost()
        ref = system.reference
        j_star = references.get(env, ref.get("J_star"))
        for algo in args.algos:
            runs = [s for s in summaries if s["env"] == env and s["label"] == algo]
            if not runs:
                continue
            ok = [s for s in runs if s["status"] == "completed"]
            js = [float(s["final"]["J"]) for s in ok]
            gaps = [_gap(j, float(j_star)) for j in js] if j_star is not None else []
            scores = [(j_zero - j) / (j_zero - float(j_star)) for j in js] if gaps else []
            failed = len(runs) - len(ok)
            seeds = f"{len(ok)}" + (f" (+{failed} stopped)" if failed else "")
            lasts = [g for g in (_last_gap(r, j_star) for r in ok) if g is not None]
            last = _fmt(lasts, 2, pct=True) if lasts else "-"
            mean_gap = statistics.fmean(gaps) if gaps else float("inf")
            if env not in best or mean_gap < best[env][0]:
                best[env] = (mean_gap, algo)
            lines.append(
                f"| {env} | {algo} | {seeds} | {runs[0]['episodes']} "
                f"| {statistics.fmean(s['updates'] for s in runs):.0f} | {_fmt(js)} "
                f"| {_fmt(gaps, 2, pct=True)} | {100 * min(gaps):.2f} "
                f"| {_fmt(scores, 3)} | {last} "
                f"| {statistics.fmean(s['wall_time_s'] for s in runs):.0f} "
                f"| {statistics.fmean(s['updates_per_s'] for s in runs):.0f} |"
                if gaps
                else f"| {env} | {algo} | {seeds} | - | - | - | - | - | - | - | - | - |"
            )
        status = ref.get("status", "?")
        if env in references:
            status = f"--reference, card: {status}"
        lines.append(
            f"| {env} | J* ({status}) | | | | {j_star if j_star is not None else '-'} "
            f"| J_zero = {j_zero:.4f} | | | | | |"
        )
    lines += ["", "Best algorithm per env (mean gap over seeds):", ""]
    for env, (gap, algo) in best.items():
        target = "meets" if gap <= 0.02 else "misses"
        lines.append(f"- {env}: {algo}, {100 * gap:.2f}% ({target} the 2% target)")
    lines += [
        "",
        "Per run:",
        "",
        "| env | algorithm | seed | status | J | gap % | last-iterate gap % | modes "
        "| switching times | wall s | updates | updates/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in sorted(summaries, key=lambda s: (s["env"], s["label"], s["seed"])):
        f = s["final"]
        j_star = references.get(s["env"], f.get("J_star"))
        gap = f"{100 * _gap(float(f['J']), float(j_star)):.2f}" if j_star is not None else "-"
        last_gap = _last_gap(s, j_star)
        last = "-" if last_gap is None else f"{100 * last_gap:.2f}"
        lines.append(
            f"| {s['env']} | {s['label']} | {s['seed']} | {s['status']} "
            f"| {float(f['J']):.4f} | {gap} | {last} | {'-'.join(f['modes'])} "
            f"| {' '.join(f'{t:g}' for t in f['switching_times'])} | {s['wall_time_s']:.0f} "
            f"| {s['updates']} | {s['updates_per_s']:.0f} |"
        )
    cfg_keys = (
        "actor_hidden", "critic_hidden", "batch_size", "actor_lr", "critic_lr", "noise",
        "tau", "gamma", "bootstrap", "transitions", "frames_per_batch", "updates_per_step",
        "warmup", "normalize_inputs", "value_scale", "value_max", "exploration", "n_steps",
        "lr_schedule", "lr_final", "noise_schedule", "noise_final", "critic_activation",
        "critics", "policy_delay", "target_noise", "loss_order",
    )  # fmt: skip
    lines += ["", "Configs (from the presets plus the command's overrides):", ""]
    seen: set[tuple[str, str]] = set()
    for s in summaries:
        key = (s["env"], s["label"])
        if key in seen:
            continue
        seen.add(key)
        cfg = {k: s["config"].get(k) for k in cfg_keys if k in s["config"]}
        train_keys = ("num_envs", "random_x0", "x0_low", "x0_high")
        cfg.update({k: s["train"][k] for k in train_keys if s["train"].get(k) is not None})
        lines.append(f"- {key[0]} {key[1]}: `{json.dumps(cfg)}`")
    lines += [
        "",
        "Machine: "
        + ", ".join(f"{k} {v}" for k, v in machine.items())
        + f". Processes in parallel: {args.workers}, 1 torch thread each"
        + (f"; seeds in lockstep groups of at most {args.lockstep}." if args.lockstep else "."),
        "Load average (1/5/15 min) at the start and end of this invocation (runs it "
        "skipped as finished ran earlier, under their own load): "
        + "; ".join("/".join(f"{v:.1f}" for v in la) for la in loads)
        + ". The machine is shared with other jobs, so wall times and updates/s are",
        "lower than on an idle machine.",
        f"Generated {datetime.datetime.now().isoformat(timespec='seconds')}.",
        "",
    ]
    text = "\n".join(lines)
    Path(args.report).parent.mkdir(parents=True, exist_ok=True)
    Path(args.report).write_text(text)
    return text


def main(argv: list[str] | None = None) -> int:
    """Run the missing runs (in parallel), then write the report."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--envs", nargs="+", default=["FO-v0", "MR-v0"])
    p.add_argument("--algos", nargs="+", default=list(ALGOS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=1000, help="the paper's budget: 1000")
    p.add_argument("--eval-every", type=int, default=100)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--env-set", dest="env_sets", action="append", default=[],
                   metavar="ENV:FIELD=VALUE")  # fmt: skip
    p.add_argument("--reference", action="append", default=[], metavar="ENV=J",
                   help="J* for an env whose card has none (say where it comes from)")  # fmt: skip
    p.add_argument("--runs", default=str(ROOT / "results" / "quality"), help="run folders")
    p.add_argument("--report", default=str(REPORT))
    p.add_argument("--report-only", action="store_true", help="only rewrite the report")
    p.add_argument(
        "--lockstep",
        type=int,
        default=0,
        metavar="N",
        help="train each env x algorithm's seeds in lockstep, N per process",
    )
    args = p.parse_args(argv)

    common = _parse_sets(args.sets)
    per_env: dict[str, dict[str, Any]] = {}
    for item in args.env_sets:
        env, sep, rest = item.partition(":")
        if not sep:
            raise SystemExit(f"--env-set expects ENV:FIELD=VALUE, got {item!r}")
        per_env.setdefault(env, {}).update(_parse_sets([rest]))
    references = {k: float(v) for k, v in _parse_sets(args.reference).items()}
    loads = [os.getloadavg()]
    jobs, summaries = [], []
    for env in args.envs:
        for label in args.algos:
            algo, own = _split_algo(label)
            folder = label.replace("+", "_").replace("=", "-")
            for seed in args.seeds:
                out = Path(args.runs) / f"{env}-{folder}-s{seed}"
                done = out / "summary.json"
                if done.exists():
                    summaries.append({**json.loads(done.read_text()), "label": label})
                    continue
                jobs.append(
                    {
                        "env": env,
                        "algo": algo,
                        "label": label,
                        "seed": seed,
                        "episodes": args.episodes,
                        "eval_every": args.eval_every,
                        "overrides": {**common, **per_env.get(env, {}), **own},
                        "out": str(out),
                    }
                )
    print(f"{len(summaries)} runs finished earlier, {len(jobs)} to run", flush=True)
    if jobs and not args.report_only:
        # MR runs first: they are the longest, so the pool finishes evenly.
        jobs.sort(key=lambda j: (j["env"] != "MR-v0", j["seed"]))
        tasks: list[list[dict[str, Any]]] = [[job] for job in jobs]
        if args.lockstep:
            by_key: dict[tuple[str, str], list[dict[str, Any]]] = {}
            for job in jobs:
                by_key.setdefault((job["env"], job["label"]), []).append(job)
            tasks = [
                group[i : i + args.lockstep]
                for group in by_key.values()
                for i in range(0, len(group), args.lockstep)
            ]
        with cf.ProcessPoolExecutor(max_workers=args.workers) as pool:
            futures = {
                (
                    pool.submit(_run_group, task)
                    if args.lockstep
                    else pool.submit(_run_one, task[0])
                ): task
                for task in tasks
            }
            for fut in cf.as_completed(futures):
                task = futures[fut]
                t = time.strftime("%H:%M:%S")
                try:
                    out = fut.result()
                except Exception as exc:  # report it and go on with the other runs
                    seeds = " ".join(f"s{j['seed']}" for j in task)
                    print(f"{t} {task[0]['env']} {task[0]['label']} {seeds}: FAILED {exc!r}")
                    continue
                for s in out if isinstance(out, list) else [out]:
                    summaries.append(s)
                    f = s["final"]
                    print(
                        f"{t} {s['env']} {s['label']} s{s['seed']}: {s['status']} "
                        f"J={f['J']:.4f} wall={s['wall_time_s']:.0f}s "
                        f"updates/s={s['updates_per_s']:.0f}",
                        flush=True,
                    )
                loads.append(os.getloadavg())
                write_report(summaries, args, [loads[0], loads[-1]], references)
    loads.append(os.getloadavg())
    print(write_report(summaries, args, [loads[0], loads[-1]], references))
    return 0


if __name__ == "__main__":
    sys.exit(main())
