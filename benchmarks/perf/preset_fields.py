"""Do the DDPG family's presets mean the same in two trees? Resolve every preset file under
``algorithms/`` (paper, ``tuned/``, ``catalogue/``) of ``ddpg``, ``smaddpg`` and ``iddpg``
for every card, once with an older tree's code and files and once with this checkout's,
and print every field whose value differs (fields only one side has are listed apart)::

    git archive 2d18187 | tar -x -C /tmp/old41
    python benchmarks/perf/preset_fields.py /tmp/old41
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
_DUMP = """
import dataclasses, json, sys
from pathlib import Path
from switched_marl.algorithms.presets import resolve
from switched_marl.algorithms.registry import get_config_class
root, out = Path(sys.argv[1]), {}
for sub in ("", "tuned", "catalogue"):
    for algo in ("ddpg", "smaddpg", "iddpg"):
        preset = root / "algorithms" / sub / f"{algo}.toml"
        if not preset.is_file():
            continue
        for env in sorted(p.stem for p in (root / "envs").glob("*.toml")):
            try:
                config, train = resolve(get_config_class(algo), env, preset)
            except Exception as exc:
                out[f"{sub or 'paper'}/{algo}/{env}"] = type(exc).__name__
                continue
            out[f"{sub or 'paper'}/{algo}/{env}"] = {
                **dataclasses.asdict(config), **{f"train.{k}": v for k, v in dataclasses.asdict(train).items()}
            }
print(json.dumps(out, default=str))
"""


def dump(tree: Path) -> dict:
    """Every resolved preset of ``tree`` (its code on the path)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run(
        [sys.executable, "-c", _DUMP, str(tree)], env=env, cwd=tree, capture_output=True, text=True
    )
    if done.returncode != 0:
        raise SystemExit(f"{tree}: {done.stderr[-2000:]}")
    return json.loads(done.stdout)


def main() -> None:
    """Compare an older tree's resolved presets with this checkout's."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("old", type=Path, help="the older tree (an exported commit)")
    args = ap.parse_args()
    old, new = dump(args.old), dump(ROOT)
    if old.keys() != new.keys():
        raise SystemExit(f"different preset x card combinations: {sorted(old.keys() ^ new.keys())}")
    only_old, only_new, diffs, resolved = {}, {}, [], 0
    for key, a in old.items():
        b = new[key]
        if isinstance(a, str) or isinstance(b, str):
            if a != b:
                diffs.append(f"{key}: {a} -> {b}")
            continue
        resolved += 1
        for f in a.keys() - b.keys():
            only_old.setdefault(f, set()).add(repr(a[f]))
        for f in b.keys() - a.keys():
            only_new.setdefault(f, set()).add(repr(b[f]))
        diffs += [f"{key}: {f} {a[f]!r} -> {b[f]!r}" for f in a.keys() & b.keys() if a[f] != b[f]]
    print(f"{len(old)} preset x card combinations, {resolved} resolved in both trees")
    print("only in the old tree (values):", {k: sorted(v) for k, v in sorted(only_old.items())})
    print("only in this tree (values):", {k: sorted(v) for k, v in sorted(only_new.items())})
    print(f"{len(diffs)} differences", *diffs, sep="\n")


if __name__ == "__main__":
    main()
