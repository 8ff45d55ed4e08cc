#!/usr/bin/env bash
# The model-based cells of the catalogue not yet in benchmarks/results/baselines/ (mpc at
# H = 10, 25, 50 on every card), cheapest first, one cell per process; each cell resumes.
# The cells of mpc_horizon_e.json ran every window on the tightened relaxation (tighten =
# always); the cells added since run tighten = auto (a 10-node plain tree first, see
# MPCConfig), which certifies the same window optima at a different cost. Cells whose
# windows branch over many regions run with a shorter time limit per window (their own
# file, so the table says which limit each cell had).
set -euo pipefail
cd "$(dirname "$0")/../.."
R=benchmarks/results/baselines
PY=${PYTHON:-python}
cell() {  # env horizon time_limit out
  $PY benchmarks/perf/mpc_horizon.py run --algos mpc --envs "$1" --horizons "$2" \
    --time-limit "$3" --terminal-cost none --tighten auto --out "$4"
}
for c in "GRID-6-v0 10" "YOYO-v0 25" "GRID-5-v0 10" "GRID-7-v0 10" "GRID-8-v0 10" \
  "GRID-3-v0 25" "MRSC-v0 25" "YOYO-v0 50" "COULOMB-v0 50" "GRID-4-v0 25" "MRSC-v0 50"; do
  cell $c 60 $R/mpc_horizon_g.json
done
for c in "GRID-5-v0 25" "GRID-6-v0 25" "GRID-7-v0 25" "GRID-8-v0 25" "GRID-3-v0 50" \
  "GRID-4-v0 50" "GRID-5-v0 50" "GRID-6-v0 50" "GRID-7-v0 50" "GRID-8-v0 50" "SEA-v0 50"; do
  cell $c 5 $R/mpc_horizon_h.json
done
