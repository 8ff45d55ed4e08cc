"""Time the reference-optimum computation per catalogue system.

    python benchmarks/perf/optimum.py [--time-limit S] [--write] [ENV_ID ...]

Writes ``benchmarks/results/perf/optimum.md`` (J*, lower bound, J_zero, status, seconds);
``--write`` also stores the results in the cards' ``[reference]`` tables.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

from switched_marl.catalogue import env_ids, load_system
from switched_marl.optimal.dp import grid_dp_1d
from switched_marl.optimal.store import compute_reference, write_reference

OUT = Path(__file__).resolve().parents[1] / "results" / "perf" / "optimum.md"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("env_ids", nargs="*")
    parser.add_argument("--time-limit", type=float, default=120.0)
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    rows = []
    for env_id in args.env_ids or env_ids():
        t0 = time.perf_counter()
        ref, arrays = compute_reference(env_id, time_limit=args.time_limit)
        seconds = time.perf_counter() - t0
        if args.write:
            write_reference(env_id, ref, arrays)
        dp = ""
        system = load_system(env_id)
        if system.state_dim == 1:
            xs = arrays["x"][:, 0]
            j_dp = grid_dp_1d(system, float(xs.min()) - 1.0, float(xs.max()) + 1.0)
            dp = f"{j_dp:.8g} ({j_dp / ref['J_star'] - 1:+.1e})"
        cont = ref.get("J_star_continuous")
        rows.append(
            f"| {env_id} | {ref['J_star']:.10g} | {ref['lower_bound']:.10g} | "
            f"{'' if cont is None else f'{cont:.6f}'} | {ref['J_zero']:.8g} | "
            f"{ref['status']} | {ref['nodes']} | {seconds:.1f} | {dp} |"
        )
        print(rows[-1], flush=True)
    head = [
        "# Reference optimum: time per system",
        "",
        f"Machine: {platform.machine()}, {platform.processor() or 'cpu'}; "
        f"budget {args.time_limit:.0f} s per system.",
        "",
        "| env | J* (discrete) | certified lower bound | J* continuous | J_zero | status "
        "| B&B nodes | seconds | grid DP cross-check (rel.) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text("\n".join(head + rows) + "\n", encoding="utf-8")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
