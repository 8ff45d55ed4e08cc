"""A piece of the paper suite into the committed paper store, with the same run keys as
``switched-marl bench --suite paper --store benchmarks/results/paper/bench.sqlite``.

    python benchmarks/results/paper/run_piece.py --envs FO-v0 --algos smaddpg iddpg --workers 1

The piece is the paper suite restricted to ``--envs`` x ``--algos`` (a copy of
``benchmarks/suites/paper.toml`` in a temporary folder, named ``paper.toml`` because a
suite's name is its file's stem); every run of it must be a run of the full suite.
Lockstep grouping is the bench runner's default (``--lockstep off`` for the plain path).
"""

from __future__ import annotations

import argparse
import re
import tempfile
from pathlib import Path

from switched_marl.bench.runner import run_specs
from switched_marl.bench.store import ResultsStore
from switched_marl.bench.suite import load_suite

ROOT = Path(__file__).resolve().parents[3]
SUITE = ROOT / "benchmarks" / "suites" / "paper.toml"
STORE = ROOT / "benchmarks" / "results" / "paper" / "bench.sqlite"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", required=True)
    parser.add_argument("--algos", nargs="+", required=True)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--lockstep", choices=("on", "off"), default="on")
    parser.add_argument("--store", type=Path, default=STORE)
    args = parser.parse_args()
    text = SUITE.read_text()
    text = re.sub(r"(?m)^envs = .*$", f"envs = {args.envs!r}".replace("'", '"'), text)
    text = re.sub(r"(?m)^algorithms = .*$", f"algorithms = {args.algos!r}".replace("'", '"'), text)
    full = {s.key for s in load_suite("paper").runs()}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "paper.toml"
        path.write_text(text)
        piece = load_suite(path).runs()
    missing = [s.label for s in piece if s.key not in full]
    if missing:
        raise SystemExit(f"not runs of the paper suite: {missing}")
    with ResultsStore(args.store) as store:
        report = run_specs(
            piece, store, workers=args.workers, progress=False, lockstep=args.lockstep == "on"
        )
    print(report)


if __name__ == "__main__":
    main()
