#!/usr/bin/env bash
# The bench runner's cost per run with a fresh worker process per run (the default) and
# with worker processes kept across runs (--reuse-workers), side by side: the same four
# runs, one worker, no lockstep (one run per task), fresh stores; /usr/bin/time -v gives
# the wall time and the CPU time of the whole process tree.
set -euo pipefail
cd "$(dirname "$0")/../.."
SM=${SWITCHED_MARL:-switched-marl}
OUT=${1:-/tmp/worker_reuse}
mkdir -p "$OUT"
for mode in fresh reuse; do
  flag=""; [ "$mode" = reuse ] && flag="--reuse-workers"
  rm -f "$OUT/$mode.sqlite"
  uptime > "$OUT/$mode.uptime"
  /usr/bin/time -v $SM bench --suite benchmarks/perf/suites/worker_reuse.toml \
    --store "$OUT/$mode.sqlite" --workers 1 --lockstep off --no-plots --no-report \
    --no-progress $flag > "$OUT/$mode.log" 2> "$OUT/$mode.time"
  uptime >> "$OUT/$mode.uptime"
  grep -E "Elapsed|User time|System time" "$OUT/$mode.time" | sed "s/^/$mode: /"
done
