"""``switched-marl train``: train an algorithm on one env and evaluate it.

Wired into the main CLI through :func:`add_train_parser` and :func:`run_train`; also
runnable alone as ``python -m switched_marl.algorithms.cli train ...``.

Example::

    switched-marl train --env FO-v0 --algo smaddpg --seed 0 --episodes 200 \\
        --out runs/fo-smaddpg-s0 --set batch_size=128 --set frames_per_batch=100
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

__all__ = ["add_train_parser", "main", "run_train"]


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``train`` subcommand to an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "train",
        help="train an algorithm on one env; writes curve, policy and summary",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--env", required=True, help="environment id (FO-v0) or path to a .toml card")
    p.add_argument(
        "--algo",
        default="smaddpg",
        help="smaddpg, ddpg, iddpg, a model-based reference (zero, lqr, mpc: one evaluation "
        "episode, no training), a plug-in name, or module:Class",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=None, help="training episodes (preset: 1000)")
    p.add_argument("--eval-every", type=int, default=None, help="evaluate every N episodes")
    p.add_argument(
        "--preset",
        default="auto",
        help="preset TOML file; 'auto' = the algorithm's own (algorithms/<algo>.toml, or a "
        "plug-in's <algo>.toml in its package); 'none' = dataclass defaults",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a config field (TOML value), repeatable",
    )
    p.add_argument("--out", default=None, help="output folder (default runs/<env>-<algo>-s<seed>)")
    p.add_argument("--logger", default="csv", choices=["csv", "tensorboard", "wandb", "mlflow"])
    p.add_argument("--backend", default="native", choices=["native", "pettingzoo"])
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_train)
    return p


def run_train(args: argparse.Namespace) -> int:
    """Run ``train`` from parsed arguments; prints the final evaluation; exit status."""
    import logging
    import warnings

    # TorchRL logs every replay-buffer allocation at INFO, and its PettingZoo wrapper warns
    # about a version it was not tested with (no functional problem): noise on a CLI.
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message=".*tested using version.*")

    from switched_marl.algorithms.base import TrainConfig
    from switched_marl.algorithms.presets import PresetError
    from switched_marl.training.api import train

    try:
        overrides = dict(_assignment(a) for a in args.overrides)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    train_fields = {f for f in TrainConfig.__dataclass_fields__}
    train_overrides = {k: overrides.pop(k) for k in list(overrides) if k in train_fields}
    if args.episodes is not None:
        train_overrides["episodes"] = args.episodes
    if args.eval_every is not None:
        train_overrides["eval_every"] = args.eval_every
    preset = None if args.preset == "none" else args.preset
    from switched_marl.catalogue import env_label

    out = args.out or f"runs/{env_label(args.env)}-{args.algo.replace(':', '.')}-s{args.seed}"
    try:
        from switched_marl.algorithms.baselines.run import is_model_based, run_model_based

        # a model-based reference does not train: one evaluation episode (its compute timed)
        runner = run_model_based if is_model_based(args.algo) else train
        kwargs: dict[str, Any] = (
            {}
            if runner is run_model_based
            else dict(logger=args.logger, progress=not args.no_progress, threads=args.threads)
        )
        result = runner(
            args.env,
            args.algo,
            seed=args.seed,
            preset=preset,
            overrides=overrides,
            train_overrides=train_overrides,
            backend=args.backend,
            out=out,
            **kwargs,
        )
    except (KeyError, PresetError, ImportError, TypeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    s = result.summary
    final = s["final"]
    keys = ("J", "J_star", "gap", "normalized_score", "modes", "switching_times")
    report = {"status": s["status"], **{k: final[k] for k in keys}}
    report.update(
        updates=s["updates"], wall_time_s=s["wall_time_s"], updates_per_s=s["updates_per_s"]
    )
    if "compute" in s:  # a model-based reference: its compute beside its J
        report["compute"] = s["compute"]
    print(json.dumps(report))
    print(f"wrote {out}/summary.json, curve.csv, curve.json, policy.pt")
    if s["status"] != "completed":
        print(f"run stopped: {s['status']}: {s['message']}", file=sys.stderr)
        return 1
    return 0


def _assignment(text: str) -> tuple[str, Any]:
    """``FIELD=VALUE`` with a TOML value (``64``, ``1e-4``, ``[32, 32]``; bare words as strings)."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"--set expects FIELD=VALUE, got {text!r}")
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value  # a bare word such as own or next_region
    return key.strip(), parsed


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone entry: ``python -m switched_marl.algorithms.cli train ...``."""
    parser = argparse.ArgumentParser(prog="switched-marl")
    sub = parser.add_subparsers(dest="command", required=True)
    add_train_parser(sub)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
