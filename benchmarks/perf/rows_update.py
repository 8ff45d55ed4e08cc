"""CPU milliseconds of one update of R stacked learners, alone (no env, no collector).

Builds the ``paper`` preset's row-native core with ``--rows`` rows, fills every learner's
replay with random transitions and times ``--updates`` calls of ``update(None)`` (every
learner at once) after 5 warm-up calls, one thread, CPU time (``time.process_time``, so
a shared core's idle share does not count). ``--profile`` prints torch.profiler's op
table of the timed calls (by input shape): where an update's time goes beyond the
matmuls. It imports whichever ``switched_marl`` is first on ``PYTHONPATH``, so two trees
can be compared by running it once with each.

Usage: ``python benchmarks/perf/rows_update.py --env FO-v0 --algo ddpg --rows 10``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time

import torch


def filled_core(env: str, algo: str, rows: int, per_learner: int = 2000):
    """The preset's core over ``rows`` rows, every learner's replay holding
    ``per_learner`` random transitions."""
    from switched_marl.algorithms.presets import resolve
    from switched_marl.catalogue import load_system
    from switched_marl.training.api import resolve_algorithm

    cls, _, preset = resolve_algorithm(algo, "auto")
    config, _ = resolve(cls.config_class, env, preset)
    core = cls.from_rows(load_system(env), [config] * rows, list(range(rows)))
    g = torch.Generator().manual_seed(0)
    n = core.L * per_learner
    fields = {
        "obs": torch.randn(n, core.obs_dim, generator=g),
        "action": 0.1 * torch.rand(n, core.m, generator=g),
        "reward": -torch.rand(n, 1, generator=g),
        "next_obs": torch.randn(n, core.obs_dim, generator=g),
        "live": torch.ones(n, 1),
        "region": torch.zeros(n, 1),
        "obs_region": torch.zeros(n, 1),
    }
    learner = torch.arange(core.L).repeat_interleave(per_learner)
    core.replay.extend(learner, {k: v for k, v in fields.items() if k in core.replay.widths})
    return core


def main() -> None:
    """Command line (module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="FO-v0")
    ap.add_argument("--algo", default="ddpg")
    ap.add_argument("--rows", type=int, default=10)
    ap.add_argument("--updates", type=int, default=30)
    ap.add_argument("--profile", action="store_true", help="print the op table")
    args = ap.parse_args()
    torch.set_num_threads(1)
    core = filled_core(args.env, args.algo, args.rows)
    for _ in range(5):
        core.update(None)
    prof = None
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        prof = profile(activities=[ProfilerActivity.CPU], record_shapes=True)
    with prof if prof is not None else contextlib.nullcontext():
        c0 = time.process_time()
        for _ in range(args.updates):
            core.update(None)
        cpu = (time.process_time() - c0) / args.updates
    out = {"env": args.env, "algo": args.algo, "rows": args.rows, "updates": args.updates}
    out |= {"cpu_ms_per_update": round(1e3 * cpu, 3), "per_row": round(1e3 * cpu / args.rows, 3)}
    print(json.dumps(out), flush=True)
    if prof is not None:
        table = prof.key_averages(group_by_input_shape=True)
        print(table.table(sort_by="self_cpu_time_total", row_limit=20, max_name_column_width=30))


if __name__ == "__main__":
    main()
