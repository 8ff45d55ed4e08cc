"""``switched-marl train``: train an algorithm on one env and evaluate it.

Wired into the main CLI through :func:`add_train_parser` and :func:`run_train`; also
runnable alone as ``python -m switched_marl.algorithms.cli train ...``.

Example::

    switched-marl train --env FO-v0 --algo smaddpg --seed 0 --episodes 200 \\
        --out runs/fo-smaddpg-s0 --set batch_size=128 --set frames_per_batch=100
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import re
import sys
from collections.abc import Sequence
from typing import Any

__all__ = ["add_train_parser", "field_docs", "main", "run_train"]


_DESCRIPTION = """\
Train an algorithm on one env from its preset, evaluate the final policy from the card's
x0, and write summary.json, curve.csv, curve.json and policy.pt.

example:
  switched-marl train --env FO-v0 --algo smaddpg --seed 0 --episodes 200 \\
      --out runs/fo-smaddpg-s0 --set batch_size=128 --set frames_per_batch=100"""

_SECTION = re.compile(r"^(\s*)Attributes:\s*$")


def field_docs(cls: type) -> dict[str, str]:
    """The first sentence of each field's entry in the ``Attributes:`` sections of the
    docstrings of ``cls`` and its bases (the config dataclasses' one source of docs)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        entries: dict[str, list[str]] = {}
        lines = inspect.cleandoc(klass.__doc__ or "").splitlines()
        current: list[str] | None = None
        inside, indent = False, 0
        for line in lines:
            if _SECTION.match(line):
                inside, indent, current = True, -1, None
                continue
            if not inside or not line.strip():
                continue
            here = len(line) - len(line.lstrip())
            if indent < 0:
                indent = here
            if here < indent:
                inside = False
            elif here == indent and ":" in line:
                names, _, text = line.strip().partition(":")
                current = [text.strip()]
                for name in names.split(","):
                    entries[name.strip()] = current
            elif current is not None:
                current.append(line.strip())
        for name, words in entries.items():
            docs[name] = _first_sentence(" ".join(words).replace("``", ""))
    return docs


def _first_sentence(text: str, limit: int = 90) -> str:
    """``text`` up to its first ``.`` or ``;`` outside parentheses, at most about
    ``limit`` characters (cut at a word, with an ellipsis)."""
    depth = 0
    for i, ch in enumerate(text):
        depth += (ch == "(") - (ch == ")")
        if depth == 0 and ch in ".;" and (i + 1 == len(text) or text[i + 1] == " "):
            text = text[:i]
            break
    if len(text) > limit:
        text = text[:limit].rsplit(" ", 1)[0] + " ..."
    return text


def _fields_help(cls: type, title: str) -> list[str]:
    docs = field_docs(cls)
    lines = [title]
    for f in dataclasses.fields(cls):
        default = (
            f.default
            if f.default is not dataclasses.MISSING
            else (f.default_factory() if f.default_factory is not dataclasses.MISSING else "-")
        )
        lines.append(f"  {f.name} (default {default!r}): {docs.get(f.name, '')}".rstrip(": "))
    return lines


def _set_epilog() -> str:
    """The fields ``--set`` accepts, from the config dataclasses' docstrings."""
    from switched_marl.algorithms.base import TrainConfig
    from switched_marl.algorithms.registry import get_config_class

    lines = _fields_help(
        get_config_class("ddpg"),
        "--set fields of ddpg, smaddpg and iddpg (DDPGConfig; smaddpg and iddpg change\n"
        "agents, transitions and the layer widths, presets override some defaults; a\n"
        "plug-in's config class has its own fields):",
    )
    lines += ["", *_fields_help(TrainConfig, "--set fields of the run itself (TrainConfig):")]
    return "\n".join(lines)


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``train`` subcommand to an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "train",
        help="train an algorithm on one env; writes curve, policy and summary",
        description=_DESCRIPTION,
        epilog=_set_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--env", required=True, help="environment id (FO-v0) or path to a .toml card")
    p.add_argument(
        "--algo",
        default="smaddpg",
        help="smaddpg, ddpg, iddpg, a model-based reference (zero, lqr, mpc: one evaluation "
        "episode, no training), a plug-in name, or module:Class",
    )
    from switched_marl.algorithms.registry import add_plugin_argument

    add_plugin_argument(p)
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
        help="override a config field (TOML value), repeatable; the fields are listed below",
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
    import warnings

    # TorchRL's INFO logs are off by default (switched_marl/__init__.py); its PettingZoo
    # wrapper warns about a version it was not tested with (no functional problem).
    warnings.filterwarnings("ignore", message=".*tested using version.*")

    from switched_marl.algorithms.base import TrainConfig
    from switched_marl.algorithms.presets import PresetError
    from switched_marl.algorithms.registry import allow_plugins
    from switched_marl.training.api import train

    try:
        # --algo module:Class on the command line is the user's choice of module
        allow_plugins([*args.plugins, *([args.algo] if ":" in args.algo else [])])
        overrides = dict(_assignment(a) for a in args.overrides)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    problem = _argument_problem(args)
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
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
    except OSError as exc:  # a full disk, a read-only folder: the file and why, one line
        print(f"error: {exc.filename or out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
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


def _argument_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with ``--seed``, ``--episodes`` or ``--eval-every``, or None."""
    from switched_marl.limits import hint, limit

    if not 0 <= args.seed < 2**63:
        return f"--seed {args.seed}: must be an integer in 0 .. 2**63 - 1"
    if args.episodes is not None:
        most = limit("MAX_EPISODES")
        if not 1 <= args.episodes <= most:
            return f"--episodes {args.episodes}: must be 1 .. {most} " + hint("MAX_EPISODES")
    if args.eval_every is not None and args.eval_every < 0:
        return f"--eval-every {args.eval_every}: must be >= 0 (0: only at the end)"
    return None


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
