#!/usr/bin/env bash
# The model-based cells of the catalogue not yet in benchmarks/results/baselines/ (mpc at
# H = 10, 25, 50 on every card), cheapest first, one cell per process; each cell resumes.
# Cells whose windows branch over many regions run with a shorter time limit per window
# (their own file, so the table says which limit each cell had).
set -euo pipefail
cd "$(dirname "$0")/../.."
R=benchmarks/results/baselines
PY=${PYTHON:-python}
cell() {  # env horizon time_limit out
  $PY benchmarks/perf/mpc_horizon.py run --algos mpc --envs "$1" --horizons "$2" \
    --time-limit "$3" --terminal-cost none --out "$4"
}
for c in "EX1-v0 10" "EX1-v0 25" "EX1-v0 50" "YOYO-v0 10" "MRSC-v0 10" \
  "GRID-3-v0 10" "GRID-4-v0 10" "GRID-5-v0 10" "GRID-6-v0 10" "GRID-7-v0 10" \
  "GRID-8-v0 10" "YOYO-v0 25" "MRSC-v0 25" "COULOMB-v0 50" "MRSC-v0 50" "YOYO-v0 50"; do
  cell $c 60 $R/mpc_horizon_e.json
done
for c in "SEA-v0 50" "GRID-3-v0 25" "GRID-4-v0 25" "GRID-5-v0 25" "GRID-6-v0 25" \
  "GRID-7-v0 25" "GRID-8-v0 25" "GRID-3-v0 50" "GRID-4-v0 50" "GRID-5-v0 50" \
  "GRID-6-v0 50" "GRID-7-v0 50" "GRID-8-v0 50"; do
  cell $c 5 $R/mpc_horizon_f.json
done
