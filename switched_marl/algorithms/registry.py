"""Finding algorithms by name: built-ins, the ``switched_marl.algorithms`` entry-point group,
or ``module:Class``.

A third-party package registers an algorithm with, in its ``pyproject.toml``::

    [project.entry-points."switched_marl.algorithms"]
    random = "random_plugin:RandomPolicy"

and is then available as ``switched-marl train --algo random`` with no edit to this library
(``examples/random_plugin``).

A ``module:Class`` name imports ``module``, so it is loaded only when the user chose it:
named on the command line (``--plugin module:Class``, or ``train --algo module:Class``,
which call :func:`allow_plugins`), the value of an installed entry point, or a class whose
module is already imported. A suite, store or preset file that names ``module:Class``
otherwise gets an error naming the flag: a data file never imports a module.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import os
import re
import sys
from importlib.metadata import entry_points
from typing import Any

from switched_marl.algorithms.base import Algorithm, AlgorithmConfig

__all__ = [
    "ENTRY_POINT_GROUP",
    "PLUGINS_VARIABLE",
    "add_plugin_argument",
    "algorithm_names",
    "algorithm_package",
    "allow_plugins",
    "get_algorithm",
    "get_config_class",
]

ENTRY_POINT_GROUP = "switched_marl.algorithms"

_BUILTINS = {
    "ddpg": "switched_marl.algorithms.offpolicy:DDPG",
    "smaddpg": "switched_marl.algorithms.offpolicy:SMADDPG",
    "iddpg": "switched_marl.algorithms.offpolicy:IDDPG",
    "td3": "switched_marl.algorithms.offpolicy:TD3",
    "smatd3": "switched_marl.algorithms.offpolicy:SMATD3",
    "itd3": "switched_marl.algorithms.offpolicy:ITD3",
    "sac": "switched_marl.algorithms.offpolicy.sac:SAC",
    "smasac": "switched_marl.algorithms.offpolicy.sac:SMASAC",
    "isac": "switched_marl.algorithms.offpolicy.sac:ISAC",
    "maddpg": "switched_marl.algorithms.offpolicy.maddpg:MADDPG",
    "ppo": "switched_marl.algorithms.onpolicy.variants:PPO",
    "smappo": "switched_marl.algorithms.onpolicy.variants:SMAPPO",
    # model-based references (kind "model-based", issue 42)
    "zero": "switched_marl.algorithms.baselines:Zero",
    "lqr": "switched_marl.algorithms.baselines:LQR",
    "mpc": "switched_marl.algorithms.baselines:MPC",
}
#: The built-ins' config classes, importable without torch (a test checks each equals its
#: algorithm's ``config_class``).
_BUILTIN_CONFIGS = {
    "ddpg": "switched_marl.algorithms.offpolicy.config:DDPGConfig",
    "smaddpg": "switched_marl.algorithms.offpolicy.config:SMADDPGConfig",
    "iddpg": "switched_marl.algorithms.offpolicy.config:IDDPGConfig",
    "td3": "switched_marl.algorithms.offpolicy.config:TD3Config",
    "smatd3": "switched_marl.algorithms.offpolicy.config:SMATD3Config",
    "itd3": "switched_marl.algorithms.offpolicy.config:ITD3Config",
    "sac": "switched_marl.algorithms.offpolicy.sac_config:SACConfig",
    "smasac": "switched_marl.algorithms.offpolicy.sac_config:SMASACConfig",
    "isac": "switched_marl.algorithms.offpolicy.sac_config:ISACConfig",
    "maddpg": "switched_marl.algorithms.offpolicy.maddpg_config:MADDPGConfig",
    "ppo": "switched_marl.algorithms.onpolicy.config:PPOConfig",
    "smappo": "switched_marl.algorithms.onpolicy.config:SMAPPOConfig",
    "zero": "switched_marl.algorithms.baselines.config:ZeroConfig",
    "lqr": "switched_marl.algorithms.baselines.config:LQRConfig",
    "mpc": "switched_marl.algorithms.baselines.config:MPCConfig",
}


#: the ``module:Class`` plug-ins the command line allowed (inherited by worker processes)
PLUGINS_VARIABLE = "SWITCHED_MARL_PLUGINS"
_TARGET = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")


def allow_plugins(targets: list[str] | tuple[str, ...]) -> None:
    """Let the ``module:Class`` plug-ins ``targets`` (given on the command line) be imported,
    here and in the worker processes this one starts. Raises ``ValueError`` for a target
    that is not ``module:Class``."""
    allowed = _allowed()
    for target in targets:
        if not _TARGET.fullmatch(target):
            raise ValueError(f"--plugin {target!r}: expected MODULE:CLASS (a dotted path)")
        allowed.add(target)
    os.environ[PLUGINS_VARIABLE] = ",".join(sorted(allowed))


def add_plugin_argument(parser: Any) -> None:
    """The ``--plugin MODULE:CLASS`` option (repeatable) of a command that loads algorithms."""
    parser.add_argument(
        "--plugin",
        dest="plugins",
        action="append",
        default=[],
        metavar="MODULE:CLASS",
        help="allow this module:Class algorithm (imports MODULE); repeatable. Suites name "
        "algorithms, they never import modules themselves",
    )


def _allowed() -> set[str]:
    return {t for t in os.environ.get(PLUGINS_VARIABLE, "").split(",") if t}


def _may_import(target: str) -> bool:
    """Whether loading ``target`` runs only code the user chose (module:Class docs above)."""
    module = target.partition(":")[0]
    return (
        target in _allowed()
        or module in sys.modules
        or any(ep.value.replace(" ", "") == target for ep in _entry_points().values())
    )


def _entry_points() -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def algorithm_names() -> list[str]:
    """Built-in names followed by every installed plug-in's entry-point name."""
    return list(_BUILTINS) + sorted(set(_entry_points()) - set(_BUILTINS))


def _load_target(target: str) -> Any:
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise KeyError(f"cannot import algorithm module {module_name!r}: {exc}") from exc
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise KeyError(f"module {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def _check(cls: Any, name: str) -> type:
    config_class = getattr(cls, "config_class", None)
    if not isinstance(cls, type) or config_class is None:
        raise TypeError(f"algorithm {name!r} is not a class with a config_class attribute")
    if not (dataclasses.is_dataclass(config_class) and issubclass(config_class, AlgorithmConfig)):
        raise TypeError(
            f"algorithm {name!r}: config_class must be a dataclass subclassing AlgorithmConfig"
        )
    missing = [
        m
        for m in ("exploration_policy", "observe", "act", "agent_stats", "state_dicts")
        if not callable(getattr(cls, m, None))
    ]
    if missing:
        raise TypeError(f"algorithm {name!r} lacks the Algorithm methods {missing}")
    return cls


def algorithm_package(name: str) -> str | None:
    """The top-level package that ships algorithm ``name``: None for a built-in, else the
    package of its entry point's module (or of ``module`` in ``module:Class``); None
    for an unknown name. Plug-ins keep their presets and search spaces there."""
    if ":" in name:
        return name.partition(":")[0].split(".")[0]
    key = name.lower()
    if key in _BUILTINS:
        return None
    eps = _entry_points()
    ep = eps.get(key, eps.get(name))
    return None if ep is None else ep.value.partition(":")[0].split(".")[0]


def get_algorithm(name: str) -> type[Algorithm]:
    """The algorithm class called ``name`` (built-in, entry point, or ``module:Class``).

    Raises ``KeyError`` with the known names (and close matches) when nothing matches.
    """
    if ":" in name:
        if not _may_import(name):
            raise KeyError(
                f"{name!r} names a module to import: give it on the command line "
                f"(--plugin {name}) or install it as an entry point; a suite or store "
                "names algorithms, it does not import modules"
            )
        return _check(_load_target(name), name)
    key = name.lower()
    if key in _BUILTINS:
        return _check(_load_target(_BUILTINS[key]), name)
    eps = _entry_points()
    if key in eps or name in eps:
        return _check(eps.get(key, eps.get(name)).load(), name)
    known = algorithm_names()
    close = difflib.get_close_matches(key, known, n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    raise KeyError(
        f"unknown algorithm {name!r}{hint} (known: {', '.join(known)}; or give module:Class)"
    )


def get_config_class(name: str) -> type[AlgorithmConfig]:
    """The config dataclass of algorithm ``name``; for a built-in without importing torch
    (what reading presets and suites needs), for a plug-in via its algorithm class."""
    key = name.lower()
    if ":" not in name and key in _BUILTIN_CONFIGS:
        return _load_target(_BUILTIN_CONFIGS[key])
    return get_algorithm(name).config_class
