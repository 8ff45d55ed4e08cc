#!/usr/bin/env bash
# The tables of the model-based references from the committed result files: in
# benchmarks/results/baselines/, mpc_horizon.md and .png (the five cards of the horizon
# study), catalogue.md (every cell), catalogue.png (gap and CPU per step against H), and
# the summary block of docs/baselines.md (zero, lqr, mpc at H = 10, 25, 50 on every card). Gaps and scores are to each card's [reference] J* now, so rerun
# this after a card's J* changes.
#
#   benchmarks/perf/mpc_catalogue_report.sh        # PYTHON=... to pick the interpreter
set -euo pipefail
cd "$(dirname "$0")/../.."
R=benchmarks/results/baselines
PY=${PYTHON:-python}
$PY benchmarks/perf/mpc_horizon.py report --out $R/references.json $R/mpc_horizon_*.json \
  --envs FO-v0 MR-v0 SEA-v0 COULOMB-v0 GRID-2-v0
$PY benchmarks/perf/mpc_horizon.py report --out $R/references.json $R/mpc_horizon_*.json \
  --md $R/catalogue.md --png $R/catalogue.png --doc docs/baselines.md
