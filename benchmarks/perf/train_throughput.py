"""Training throughput of DDPG / SMADDPG / IDDPG: updates/s, env steps/s, time split.

Runs short *real* training runs through :func:`switched_marl.training.train` (the
preset of each algorithm and env, Table I) and times the phases with ``time.perf_counter``:

- ``collect+loop``: wall time outside ``observe`` and evaluation (the Collector's env
  steps and policy forward, plus the runner's per-batch bookkeeping);
- ``store``: ``observe`` minus its updates (transition building, ``buffer.extend``);
- ``sample``: ``buffer.sample()``;
- ``loss_fwd``: ``DDPGLoss`` forward (targets included) and the sum of the loss terms;
- ``backward``: ``zero_grad`` and ``backward``;
- ``optim``: the two Adam steps;
- ``target``: ``SoftUpdate.step``;
- ``log``: the per-update metric conversion (``float(...)``) and counting;
- ``eval``: the runner's evaluations (start and end only here, ``eval_every = 0``).

It also reports the FLOP-based limit of one update: matmul FLOPs of actor and critic
forward/backward for the minibatch (``4 F_actor + 6 F_critic``, see :func:`update_flops`)
divided by this machine's sustained single-thread GEMM rate at the same shapes.

Each configuration runs every path of :data:`PATHS` (``plain``: Adam ``for_loop`` and
TorchRL's ``SoftUpdate``; ``foreach``: the default, Adam ``foreach`` and
``ListSoftUpdate``; ``fused``: opt-in fused Adam) and, where the algorithm supports it,
the lockstep engine (:func:`switched_marl.training.train_lockstep`, S seeds side
by side in one process, ``--lockstep 2 5 10``; its ms per update are per learner-update:
the group's update time over S x updates), alternately in one process; medians over
repeats. Usage::

    python benchmarks/perf/train_throughput.py --repeats 3 --episodes 5 \
        --out benchmarks/results/perf/train_throughput
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import time
from pathlib import Path
from typing import Any

import torch
from torchrl.objectives import SoftUpdate

from switched_marl.algorithms.presets import default_preset_path, resolve
from switched_marl.algorithms.registry import get_algorithm
from switched_marl.bench.runner import makespan
from switched_marl.catalogue import load_system
from switched_marl.training import Callbacks, train, train_lockstep

PHASES = ("collect+loop", "store", "sample", "loss_fwd", "backward", "optim", "target", "log")
ALGOS = ("ddpg", "smaddpg", "iddpg")
ENVS = ("FO-v0", "MR-v0")


def linear_flops(widths: list[int], batch: int) -> int:
    """Forward matmul FLOPs (2 per multiply-add) of an MLP with layer widths ``widths``."""
    return sum(2 * batch * a * b for a, b in itertools.pairwise(widths))


def update_flops(obs_dim: int, act_dim: int, config: Any) -> dict[str, int]:
    """Matmul FLOPs of one DDPG update for the config's actor and critic widths.

    Value loss: critic forward + backward (weights and inputs, 2x forward) = 3 F_c;
    target: target actor and target critic forwards = F_a + F_c; actor loss: actor and
    critic forward, backward through the critic to its input (F_c) and through the actor
    (2 F_a). Total ``4 F_a + 6 F_c`` (the Adam and soft-update element-wise work excluded).
    """
    b = int(config.batch_size)
    f_a = linear_flops([obs_dim, *config.actor_hidden, act_dim], b)
    f_c = linear_flops([obs_dim + act_dim, *config.critic_hidden, 1], b)
    if config.critic_advantage > 0:
        f_c += linear_flops([obs_dim, *config.critic_hidden, 1], b)
    return {"actor_fwd": f_a, "critic_fwd": f_c, "update": 4 * f_a + 6 * f_c}


def gemm_rate(m: int, k: int, n: int, seconds: float = 0.3) -> float:
    """Sustained single-thread FLOP/s of ``(m, k) @ (k, n)`` (median of 5 timed blocks)."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    out = torch.empty(m, n)
    for _ in range(20):
        torch.mm(a, b, out=out)
    reps = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(reps):
            torch.mm(a, b, out=out)
        if time.perf_counter() - t0 > seconds / 5:
            break
        reps *= 2
    rates = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(reps):
            torch.mm(a, b, out=out)
        rates.append(2 * m * k * n * reps / (time.perf_counter() - t0))
    return statistics.median(rates)


def _timed_update(self: Any, i: int, timer: dict[str, float]) -> dict[str, float]:
    """:meth:`DDPGCore.update`, phase by phase, accumulating seconds into ``timer``."""
    pc = time.perf_counter
    t0 = pc()
    sample = self.buffers[i].sample()
    t1 = pc()
    out = self.losses[i](sample)
    total = sum(out[k] for k in self.loss_terms)
    self.check_finite(total, self.agent_names[i])
    t2 = pc()
    for opt in self.optimizers[i]:
        opt.zero_grad(set_to_none=True)
    total.backward()
    t3 = pc()
    for opt in self.optimizers[i]:
        opt.step()
    t4 = pc()
    self.updaters[i].step()
    t5 = pc()
    self.record_update(i)
    metrics = {k: float(out[k].detach()) for k in self.loss_terms}
    t6 = pc()
    for name, a, b in (
        ("sample", t0, t1),
        ("loss_fwd", t1, t2),
        ("backward", t2, t3),
        ("optim", t3, t4),
        ("target", t4, t5),
        ("log", t5, t6),
    ):
        timer[name] += b - a
    timer["update_total"] += t6 - t0
    return metrics


#: The benchmarked paths: (``DDPGConfig.adam_impl``, target updater).
PATHS = {
    "plain": ("for_loop", "SoftUpdate"),
    "foreach": ("foreach", "ListSoftUpdate"),
    "fused": ("fused", "ListSoftUpdate"),
}


def run_once(algo: str, env_id: str, episodes: int, seed: int, path: str) -> dict[str, Any]:
    """One short real training run of ``path`` (see :data:`PATHS`), every phase timed."""
    adam_impl, updater = PATHS[path]
    timer = dict.fromkeys((*PHASES, "observe", "eval", "update_total"), 0.0)
    cls = get_algorithm(algo)
    config, _ = resolve(
        cls.config_class, env_id, default_preset_path(algo), {"adam_impl": adam_impl}, None
    )

    class Timed(cls):  # type: ignore[misc, valid-type]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            if updater == "SoftUpdate":  # TorchRL's own: the plain path
                self.updaters = [SoftUpdate(loss, tau=self.config.tau) for loss in self.losses]

        def update(self, i: int) -> dict[str, float]:
            return _timed_update(self, i, timer)

        def observe(self, batch: Any) -> dict[str, float]:
            t0 = time.perf_counter()
            try:
                return super().observe(batch)
            finally:
                timer["observe"] += time.perf_counter() - t0

    t0 = time.perf_counter()
    res = train(
        env_id,
        Timed,
        seed=seed,
        preset=default_preset_path(algo),
        overrides={"adam_impl": adam_impl},
        train_overrides={"episodes": episodes, "eval_every": 0},
        logger=None,
        threads=1,
    )
    wall = time.perf_counter() - t0
    s = res.summary
    timer["eval"] = s["eval_wall_time_s"]
    train_wall = s["wall_time_s"] - timer["eval"]
    timer["store"] = timer["observe"] - timer["update_total"]
    timer["collect+loop"] = train_wall - timer["observe"]
    updates = s["updates"]
    return {
        "status": s["status"],
        "wall_s": wall,
        "train_wall_s": train_wall,
        "env_steps": s["env_steps"],
        "updates": updates,
        "updates_per_s": updates / train_wall,
        "env_steps_per_s": s["env_steps"] / train_wall,
        "ms_per_update": 1e3 * timer["update_total"] / max(updates, 1),
        "phases_s": {k: timer[k] for k in (*PHASES, "eval")},
        "final_J": s["final"]["J"],
        "config": config,
    }


class PhaseClock(Callbacks):
    """Loop hooks timing the engine's ``observe`` (store and updates) per collected batch."""

    def __init__(self) -> None:
        self.observe = 0.0
        self._t = 0.0

    def on_batch(self, batch: Any) -> None:
        """A batch was collected: the update phase starts."""
        self._t = time.perf_counter()

    def on_observed(self, metrics: dict[str, float]) -> None:
        """The engine has learnt from it."""
        self.observe += time.perf_counter() - self._t


def run_lockstep_once(algo: str, env_id: str, episodes: int, n_seeds: int) -> dict[str, Any]:
    """One short real lockstep run of ``n_seeds`` seeds (the default Adam), timed by the
    loop's hooks (:class:`PhaseClock`): ``store`` is the engine's whole ``observe`` (store and
    stacked updates); the finer update phases are not split (``nan``).

    Per-update times are per learner-update (the group's time over ``n_seeds`` x the
    updates of one seed); ``env_steps_per_s`` counts the env steps of all seeds.
    """
    clock = PhaseClock()
    t0 = time.perf_counter()
    results = train_lockstep(
        env_id,
        algo,
        seeds=list(range(n_seeds)),
        preset=default_preset_path(algo),
        train_overrides={"episodes": episodes, "eval_every": 0},
        threads=1,
        callbacks=clock,
    )
    wall = time.perf_counter() - t0
    s = results[0].summary
    train_wall = s["wall_time_s"] - s["eval_wall_time_s"]
    learner_updates = sum(r.summary["updates"] for r in results)
    steps = sum(r.summary["env_steps"] for r in results)
    phases = dict.fromkeys(PHASES, float("nan"))
    phases.update({"store": clock.observe, "collect+loop": train_wall - clock.observe})
    phases["eval"] = s["eval_wall_time_s"]
    cls = get_algorithm(algo)
    config, _ = resolve(cls.config_class, env_id, default_preset_path(algo), None, None)
    return {
        "status": ",".join(sorted({r.summary["status"] for r in results})),
        "wall_s": wall,
        "train_wall_s": train_wall,
        "env_steps": steps,
        "updates": learner_updates,
        "updates_per_s": learner_updates / train_wall,
        "env_steps_per_s": steps / train_wall,
        "ms_per_update": 1e3 * clock.observe / max(learner_updates, 1),
        "phases_s": phases,
        "final_J": statistics.median(r.summary["final"]["J"] for r in results),
        "config": config,
    }


def paper_projection(
    out: Path, envs: list[str], algos: list[str], episodes: int = 10, seeds: int = 10
) -> None:
    """Projected wall time of the ``paper`` suite (1000 episodes x 10 seeds per pair).

    Per (env, algorithm): a plain ``episodes``-episode run (seed 0) and, where supported,
    a lockstep run of ``seeds`` seeds, alternately in this process; wall time of the
    training loop (``summary["wall_time_s"]``, evaluation at start and end only).
    """
    from switched_marl.training.api import supports_lockstep

    rows = []
    info = machine()
    for env_id in envs:
        for algo in algos:
            kw = {"train_overrides": {"episodes": episodes, "eval_every": 0}}
            s = train(env_id, algo, seed=0, logger=None, threads=1, **kw).summary
            row: dict[str, Any] = {
                "env": env_id,
                "algo": algo,
                "plain_s_per_episode": s["wall_time_s"] / episodes,
                "plain_updates_per_s": s["updates_per_s"],
            }
            if supports_lockstep(algo, env_id):
                res = train_lockstep(env_id, algo, seeds=list(range(seeds)), threads=1, **kw)
                wall = res[0].summary["wall_time_s"]
                row["lockstep_seeds"] = seeds
                row["lockstep_wall_s"] = wall
                row["lockstep_s_per_seed_episode"] = wall / (seeds * episodes)
                row["lockstep_statuses"] = sorted({r.summary["status"] for r in res})
            rows.append(row)
            print(json.dumps(row), flush=True)
    info_end = machine()
    payload = {"machine": info, "load_average_end": info_end["load_average"], "rows": rows}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(payload, indent=2) + "\n")
    full = 1000 * 10  # episodes x seeds of the paper suite, per pair
    plain = sum(r["plain_s_per_episode"] for r in rows) * full
    lock = sum(r.get("lockstep_s_per_seed_episode", r["plain_s_per_episode"]) for r in rows)
    print(f"plain: {plain / 3600:.1f} h serial, {plain / 7200:.1f} h on 2 workers")
    # with lockstep, each pair's 10 seeds are one task: 2 workers take the longest first
    tasks = sorted(
        (
            r["lockstep_s_per_seed_episode"] * full
            if "lockstep_s_per_seed_episode" in r
            else r["plain_s_per_episode"] * 1000
        )
        for r in rows
        for _ in range(1 if "lockstep_s_per_seed_episode" in r else 10)
    )[::-1]
    print(
        f"lockstep: {lock * full / 3600:.1f} h serial, {makespan(tasks, 2) / 3600:.1f} h on 2 workers "
        f"(longest task first; longest task {tasks[0] / 3600:.1f} h)"
    )


def machine() -> dict[str, Any]:
    """A short machine summary (runs are single-threaded)."""
    from switched_marl.machine import machine_summary

    return {**machine_summary(), "threads": 1}


def main() -> None:
    """Run the grid and write ``<out>.json`` and ``<out>.md``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--algos", nargs="+", default=list(ALGOS))
    ap.add_argument("--envs", nargs="+", default=list(ENVS))
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--paths", nargs="+", default=list(PATHS), choices=list(PATHS))
    ap.add_argument(
        "--lockstep",
        nargs="*",
        type=int,
        default=[2, 5, 10],
        help="seed counts of the lockstep path (where the algorithm supports it)",
    )
    ap.add_argument("--out", default="benchmarks/results/perf/train_throughput")
    ap.add_argument("--render", help="only rewrite <out>.md from this JSON file")
    ap.add_argument(
        "--paper-projection",
        metavar="JSON",
        help="instead: time 10-episode runs of the paper suite's (env, algorithm) pairs, "
        "plain (seed 0) and lockstep (10 seeds), write JSON, print the projection",
    )
    args = ap.parse_args()
    if args.paper_projection:
        torch.set_num_threads(1)
        paper_projection(Path(args.paper_projection), args.envs, args.algos)
        return
    if args.render:
        payload = json.loads(Path(args.render).read_text())
        Path(args.out).with_suffix(".md").write_text(render(payload))
        return
    torch.set_num_threads(1)
    info = machine()
    gemm = {
        "64x256@256x256": gemm_rate(64, 256, 256),
        "64x32@32x32": gemm_rate(64, 32, 32),
        "1024x1024@1024x1024": gemm_rate(1024, 1024, 1024),
    }
    print("GEMM FLOP/s (1 thread):", {k: f"{v / 1e9:.1f} G" for k, v in gemm.items()})
    rows: list[dict[str, Any]] = []
    for env_id in args.envs:
        for algo in args.algos:
            from switched_marl.training.api import supports_lockstep

            lock = args.lockstep if supports_lockstep(algo, env_id) else []
            names = [*args.paths, *(f"lockstep S={n}" for n in lock)]
            runs: dict[str, list[dict[str, Any]]] = {p: [] for p in names}
            for rep in range(args.repeats):
                for path in names:  # alternate, so load drift hits every path alike
                    if path.startswith("lockstep"):
                        n_seeds = int(path.split("=")[1])
                        r = run_lockstep_once(algo, env_id, args.episodes, n_seeds)
                    else:
                        r = run_once(algo, env_id, args.episodes, seed=rep, path=path)
                    runs[path].append(r)
                    print(
                        f"{env_id} {algo} {path} rep {rep}: {r['updates_per_s']:.0f} upd/s "
                        f"{r['env_steps_per_s']:.0f} steps/s {r['ms_per_update']:.2f} ms/upd",
                        flush=True,
                    )
            for path, rs in runs.items():
                cfg = rs[0]["config"]
                system = load_system(env_id)
                obs_dim, act_dim = system.state_dim + 1, system.control_dim
                flops = update_flops(obs_dim, act_dim, cfg)
                wide = max((*cfg.actor_hidden, *cfg.critic_hidden)) >= 128
                rate = gemm["64x256@256x256"] if wide else gemm["64x32@32x32"]
                med = {
                    k: statistics.median(r[k] for r in rs)
                    for k in ("updates_per_s", "env_steps_per_s", "ms_per_update", "train_wall_s")
                }
                per_update_phase = {
                    k: statistics.median(1e3 * r["phases_s"][k] / max(r["updates"], 1) for r in rs)
                    for k in (*PHASES, "eval")
                }
                rows.append(
                    {
                        "env": env_id,
                        "algo": algo,
                        "path": path,
                        "actor_hidden": list(cfg.actor_hidden),
                        "critic_hidden": list(cfg.critic_hidden),
                        "episodes": args.episodes,
                        "repeats": args.repeats,
                        "updates": rs[0]["updates"],
                        "env_steps": rs[0]["env_steps"],
                        **med,
                        "phase_ms_per_update": per_update_phase,
                        "phase_share": {
                            k: statistics.median(
                                r["phases_s"][k] / max(r["train_wall_s"], 1e-9) for r in rs
                            )
                            for k in PHASES
                        },
                        "update_flops": flops["update"],
                        "flop_limit_ms_per_update": 1e3 * flops["update"] / rate,
                        "statuses": sorted({r["status"] for r in rs}),
                    }
                )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = "python benchmarks/perf/train_throughput.py " + " ".join(
        f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
        for k, v in vars(args).items()
        if k != "render" and v is not None
    )
    payload = {"machine": info, "gemm_flops_per_s": gemm, "command": cmd, "rows": rows}
    out.with_suffix(".json").write_text(json.dumps(payload, indent=2) + "\n")
    out.with_suffix(".md").write_text(render(payload))
    print(render(payload))


def render(payload: dict[str, Any]) -> str:
    """The markdown report."""
    m, g = payload["machine"], payload["gemm_flops_per_s"]
    lines = [
        "# Training throughput (1 thread)",
        "",
        f"Machine: {m['cpu']}, {m['cores']} logical CPUs (shared with another job; "
        f"load average at start {m['load_average']}), Python {m['python']}, "
        f"torch {m['torch']}, torchrl {m['torchrl']}, torch threads = 1.",
        "",
        "Command: `" + payload["command"] + "`",
        "",
        "Sustained single-thread GEMM: "
        + ", ".join(f"{k} {v / 1e9:.1f} GFLOP/s" for k, v in g.items())
        + ".",
        "",
        "Short real training runs (`switched_marl.training.train`, the Table I preset of each algorithm, "
        "`eval_every = 0`, 1 env copy, paper regime: one update per env step of the "
        "acting learner), medians over repeats, the paths alternated in one process. "
        "`path`: `plain` = Adam `for_loop` (torch's CPU default) and TorchRL's "
        "`SoftUpdate`; `foreach` = the new default, Adam `foreach` and `ListSoftUpdate` "
        "(bitwise equal to plain, tests/test_train_throughput.py); `fused` = fused Adam "
        "and `ListSoftUpdate`, opt-in, not bitwise equal (see notes); `lockstep S=k` = "
        "`train_lockstep` with k seeds in one process (its default fused Adam), whose "
        "updates/s, env steps/s and ms columns count every seed's learner-updates and "
        "steps (ms per learner-update). "
        "Phase columns: ms per update (collection and store amortised over updates). "
        "FLOP limit: matmul FLOPs of one update (4 F_actor + 6 F_critic, batch 64) at "
        "the GEMM rate of the matching shape.",
        "",
        "| env | algo | nets (actor / critic) | path | updates/s | env steps/s | ms/update "
        "(update only) | collect+loop | store | sample | loss fwd | backward | optim | "
        "target | log | FLOP limit ms | MFLOP/update |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in payload["rows"]:
        p = r["phase_ms_per_update"]
        nets = f"{'x'.join(map(str, r['actor_hidden']))} / {'x'.join(map(str, r['critic_hidden']))}"
        lines.append(
            f"| {r['env']} | {r['algo']} | {nets} | {r['path']} | {r['updates_per_s']:.0f} | "
            f"{r['env_steps_per_s']:.0f} | {r['ms_per_update']:.2f} | "
            + " | ".join(f"{p[k]:.2f}" for k in PHASES)
            + f" | {r['flop_limit_ms_per_update']:.3f} | {r['update_flops'] / 1e6:.1f} |"
        )
    lines += ["", *lockstep_table(payload["rows"]), *notes(payload["rows"]), ""]
    return "\n".join(lines)


def lockstep_table(rows: list[dict[str, Any]]) -> list[str]:
    """Plain (default ``foreach`` path, one seed per process) against lockstep S seeds."""
    by = {(r["env"], r["algo"], r["path"]): r for r in rows}
    sizes = sorted({int(r["path"].split("=")[1]) for r in rows if r["path"].startswith("lock")})
    if not sizes:
        return []
    head = " | ".join(f"S={n}" for n in sizes)
    out = [
        "## Plain vs lockstep (median; lockstep ms are per learner-update)",
        "",
        "`plain` = the default path (`foreach`), one seed per process; `lockstep S=k` = "
        "`train_lockstep` with k seeds in one process. env steps/s counts every seed's "
        "steps: it is the rate at which one process turns out paper-regime training.",
        "",
        f"| env | algo | ms/update plain | {head} | env steps/s plain | {head} | "
        f"speed-up (env steps/s) {head} |",
        "|---|---|---|" + "---|" * (3 * len(sizes) + 1),
    ]
    for env, algo in dict.fromkeys((r["env"], r["algo"]) for r in rows):
        plain = by.get((env, algo, "foreach"))
        locks = [by.get((env, algo, f"lockstep S={n}")) for n in sizes]
        if plain is None or all(r is None for r in locks):
            continue

        def cell(r: dict[str, Any] | None, key: str, fmt: str) -> str:
            return "-" if r is None else format(r[key], fmt)

        out.append(
            f"| {env} | {algo} | {plain['ms_per_update']:.2f} | "
            + " | ".join(cell(r, "ms_per_update", ".2f") for r in locks)
            + f" | {plain['env_steps_per_s']:.0f} | "
            + " | ".join(cell(r, "env_steps_per_s", ".0f") for r in locks)
            + " | "
            + " | ".join(
                "-" if r is None else f"{r['env_steps_per_s'] / plain['env_steps_per_s']:.2f}x"
                for r in locks
            )
            + " |"
        )
    return [*out, ""]


def notes(rows: list[dict[str, Any]]) -> list[str]:
    """Before/after per configuration (median ms per update, plain vs the others)."""
    out = [
        "## Before / after (update phase only, median ms per update)",
        "",
        "| env | algo | plain | foreach (default) | fused (opt-in) | optim plain -> foreach "
        "| target plain -> foreach | FLOP limit |",
        "|---|---|---|---|---|---|---|---|",
    ]
    by = {(r["env"], r["algo"], r["path"]): r for r in rows}
    for env, algo in dict.fromkeys((r["env"], r["algo"]) for r in rows):
        plain, fast, fused = (by.get((env, algo, p)) for p in ("plain", "foreach", "fused"))
        if plain is None or fast is None:
            continue

        def ms(r: dict[str, Any] | None) -> str:
            return "-" if r is None else f"{r['ms_per_update']:.2f}"

        pp, fp = plain["phase_ms_per_update"], fast["phase_ms_per_update"]
        out.append(
            f"| {env} | {algo} | {ms(plain)} | {ms(fast)} | {ms(fused)} | "
            f"{pp['optim']:.2f} -> {fp['optim']:.2f} | {pp['target']:.2f} -> "
            f"{fp['target']:.2f} | {plain['flop_limit_ms_per_update']:.3f} |"
        )
    out += ["", "## Notes", "", *_notes_text(rows)]
    return out


def _notes_text(rows: list[dict[str, Any]]) -> list[str]:
    """The notes under the tables; the numbers in them are read from ``rows``."""
    by = {(r["env"], r["algo"], r["path"]): r for r in rows}
    sizes = sorted({int(r["path"].split("=")[1]) for r in rows if r["path"].startswith("lock")})
    target: list[str] = []
    big = sizes[-1] if sizes else None
    for env in dict.fromkeys(r["env"] for r in rows):
        plain, lock = by.get((env, "ddpg", "foreach")), by.get((env, "ddpg", f"lockstep S={big}"))
        if plain is None or lock is None:
            continue
        a, b = lock["ms_per_update"], plain["ms_per_update"]
        nets = "x".join(map(str, plain["actor_hidden"]))
        target.append(
            f"{env} (actor {nets}): {a:.2f} ms against {b:.2f} plain ({a / b:.2f}; "
            + ("meets" if a <= 2.5 else "misses")
            + " 2.5 ms)"
        )
    out = [
        "- Lockstep (`switched_marl.training.train_lockstep`, the bench runner's default "
        "where the config supports it): S seeds side by side in one process through the "
        "lockstep engine of the one training loop (docs/training.md); each row's run "
        "equals its own plain run to floating-point tolerance (tests/test_train_throughput.py, "
        "float64). Its phases are split by the loop's callbacks only: `store` is the "
        "engine's whole observe (store and stacked updates), the finer phases are `nan`.",
        "- Against the issue-7 target (DDPG, batch 64, 256x256 actor and critic: <= 2.5 "
        f"ms per learner-update), lockstep S={big}: " + "; ".join(target) + ".",
        "- `foreach` (the default) is bitwise equal to `plain` (Adam `for_loop`, TorchRL "
        "`SoftUpdate`); `fused` is faster on the 256-wide nets but rounds differently "
        "(docs/performance.md).",
        "- Noise: the machine is shared (load average in the header); the paths were "
        "alternated in one process so drift hits them alike: compare ratios within one "
        "table, medians of the repeats.",
    ]
    return out


if __name__ == "__main__":
    main()
