#!/usr/bin/env bash
# The model-based cells of the catalogue (mpc at H = 10, 25, 50 on every card) not in the
# files of the first sweeps, cheapest first, one cell per process; a finished cell is
# skipped on a rerun (a cell cut off restarts from its first window).
#
#   benchmarks/perf/mpc_catalogue_sweep.sh [a|b]     # no argument: a, then b
#
# a: everything but GRID-3..8 at H = 50 (into mpc_horizon_h.json); b: those six (into
# mpc_horizon_i.json), so two processes can run the two lists at once, each writing its
# own file.
#
# The time limit per window is CPU seconds of the process (MPCConfig.time_limit) and part
# of the controller: 60 s on MRSC-v0 (MR-v0's windows, all certified within it), 10 s on
# COULOMB-v0 and YOYO-v0 at H = 50, 0.5 s on the GRID cards and SEA-v0, whose windows
# branch over many regions (a window stopped by its limit applies its best plan and counts
# as uncertified). The cells of mpc_horizon_a..e.json and _g.json ran before the solvers'
# budgets moved to CPU time: their 60 s limit was wall-clock (the tables say which clock).
# Every cell here runs tighten = auto (a 10-node plain tree first, see MPCConfig).
set -euo pipefail
cd "$(dirname "$0")/../.."
R=benchmarks/results/baselines
PY=${PYTHON:-python}
cell() {  # env horizon time_limit out
  $PY benchmarks/perf/mpc_horizon.py run --algos mpc --envs "$1" --horizons "$2" \
    --time-limit "$3" --terminal-cost none --tighten auto --out "$4"
}
a() {
  cell MRSC-v0 25 60 $R/mpc_horizon_h.json
  cell YOYO-v0 50 10 $R/mpc_horizon_h.json
  cell COULOMB-v0 50 10 $R/mpc_horizon_h.json
  for c in "GRID-7-v0 10" "GRID-8-v0 10" "GRID-5-v0 10" "GRID-3-v0 25" "GRID-4-v0 25" \
    "GRID-5-v0 25" "GRID-6-v0 25" "GRID-7-v0 25" "GRID-8-v0 25"; do
    cell $c 0.5 $R/mpc_horizon_h.json
  done
  cell MRSC-v0 50 60 $R/mpc_horizon_h.json
  cell SEA-v0 50 0.5 $R/mpc_horizon_h.json
}
b() {
  for c in "GRID-3-v0 50" "GRID-7-v0 50" "GRID-4-v0 50" "GRID-5-v0 50" "GRID-6-v0 50" \
    "GRID-8-v0 50"; do
    cell $c 0.5 $R/mpc_horizon_i.json
  done
}
case "${1:-all}" in
  a) a ;;
  b) b ;;
  all) a && b ;;
  *) echo "mpc_catalogue_sweep.sh: unknown list ${1} (expected a or b)" >&2; exit 2 ;;
esac
