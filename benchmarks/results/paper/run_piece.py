"""A piece of the paper suite (FO-v0 only, cheapest algorithms first, plain path) into the
committed paper store; the same run keys as `switched-marl bench --suite paper`."""

from switched_marl.bench.runner import run_specs
from switched_marl.bench.store import ResultsStore
from switched_marl.bench.suite import load_suite

#: a copy of benchmarks/suites/paper.toml restricted to FO-v0, with the cheaper algorithms
#: first; it must be named paper.toml (a suite's name is its file's stem)
PIECE = "/tmp/paperfo/paper.toml"


def main() -> None:
    full = {s.key for s in load_suite("paper").runs()}
    piece = load_suite(PIECE).runs()
    missing = [s.label for s in piece if s.key not in full]
    if missing:
        raise SystemExit(f"not runs of the paper suite: {missing}")
    with ResultsStore("/work/main/benchmarks/results/paper/bench.sqlite") as store:
        print(run_specs(piece, store, workers=2, progress=False, lockstep=False))


if __name__ == "__main__":
    main()
