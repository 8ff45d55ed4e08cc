"""The stored evaluation start states of cards, one table row per card.

Usage: ``python benchmarks/perf/starts_summary.py CARD ...`` (from the repository root);
prints markdown from ``envs/reference/<ID>.starts.json`` (docs/optimum.md).
"""

import json
import sys
from pathlib import Path

print(
    "| card | certified of 8 | J* range over the states | largest (J* - lower) / J* | solve s per state (max, sum) |"
)
print("|---|---:|---|---:|---|")
for e in sys.argv[1:]:
    p = Path(f"envs/reference/{e}.starts.json")
    if not p.is_file():
        continue
    d = json.loads(p.read_text())
    st = d["starts"]
    ok = sum(s["status"] == "optimal" for s in st)
    js = [s["J_star"] for s in st]
    gap = max((s["J_star"] - s["lower_bound"]) / s["J_star"] for s in st)
    sec = [s["seconds"] for s in st]
    print(
        f"| {e} | {ok} | {min(js):.4g} - {max(js):.4g} | {100 * gap:.2g} % | {max(sec):.0f}, {sum(sec):.0f} |"
    )
