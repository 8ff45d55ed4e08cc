"""Hyperparameter presets: ``algorithms/<name>.toml`` (a plug-in's: ``<name>.toml`` in its
own package, :func:`algorithm_file`) overriding the config dataclass.

Defaults and their documentation live in the config dataclass only; a preset holds
overrides, in four optional tables::

    [defaults]            # algorithm config fields, every env
    [train]               # TrainConfig fields (episodes, eval_every, ...), every env
    [envs."FO-v0"]        # algorithm config fields for one env (e.g. the paper's Table I)
    [envs."FO-v0".train]  # TrainConfig fields for one env

Precedence (later wins): dataclass defaults, ``[defaults]``, ``[envs.ID]``, explicit
overrides (e.g. the command line). Unknown tables or fields, and values of the wrong type,
raise :class:`PresetError` naming the file, the field and the value. An explicit
``random_x0 = false`` also turns off the preset's training-start box (``x0_low`` /
``x0_high``, which only shape random starts), unless the same overrides give a box.

A tuned-track preset (written by ``switched-marl tune``, docs/protocol.md) also has a
top-level ``track = "tuned"`` and an ``[envs."ID".provenance]`` table per env (read by
``switched_marl.tune``, not a config field); it configures only the envs it names.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

from switched_marl.algorithms.base import AlgorithmConfig, TrainConfig
from switched_marl.catalogue import data_dir

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "PresetError",
    "algorithm_file",
    "build_config",
    "default_preset_path",
    "load_preset",
    "resolve",
    "restated_defaults",
]


class PresetError(ValueError):
    """A preset file (or override) that does not fit the config dataclass."""


def algorithm_file(algo_name: str, relative: str) -> Path | None:
    """The data file ``relative`` (e.g. ``"td3.toml"``) of algorithm ``algo_name``, or None:
    for a built-in in the library's ``algorithms/`` folder, for a plug-in in its own
    package (:func:`~switched_marl.algorithms.registry.algorithm_package`, found through
    its entry point), so a plug-in ships presets and search spaces as package data."""
    from switched_marl.algorithms.registry import algorithm_package

    package = algorithm_package(algo_name)
    if package is None:
        try:
            path = data_dir("algorithms") / relative
        except FileNotFoundError:
            return None
    else:
        import importlib.resources

        try:
            path = Path(str(importlib.resources.files(package) / relative))
        except (ModuleNotFoundError, TypeError):
            return None
    return path if path.is_file() else None


def default_preset_path(algo_name: str) -> Path | None:
    """The preset ``<algo_name>.toml`` (:func:`algorithm_file`) if it exists (built-ins ship
    one each)."""
    return algorithm_file(algo_name, f"{algo_name.lower()}.toml")


def load_preset(path: str | Path) -> dict[str, Any]:
    """Parse a preset file and check its table layout (not yet its fields)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise PresetError(f"preset file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise PresetError(f"{path}: invalid TOML: {exc}") from None
    for key, value in data.items():
        if key == "track" and value in ("paper", "tuned", "catalogue"):  # the preset's track
            continue
        if key not in ("defaults", "train", "envs"):
            raise PresetError(
                f"{path}: unknown table or key {key!r} = {value!r} "
                '(allowed: [defaults], [train], [envs."ID"])'
            )
        if not isinstance(value, dict):
            raise PresetError(f"{path}: {key!r} must be a table, got {value!r}")
    return data


def _coerce(where: str, name: str, value: Any, default: Any) -> Any:
    """Check ``value`` against the type of the field's default; lists become tuples."""
    bad = PresetError(
        f"{where}: field {name!r} = {value!r} has the wrong type "
        f"(expected {type(default).__name__}, like the default {default!r})"
    )
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise bad
    elif isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad
        value = float(value)
    elif isinstance(default, str):
        if not isinstance(value, str):
            raise bad
    elif isinstance(default, tuple):
        if not isinstance(value, list | tuple) or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in value
        ):
            raise bad
        value = tuple(value)
    return value


def build_config(cls: type, values: dict[str, Any], where: str) -> Any:
    """``cls(**values)`` after checking every name and type; errors name ``where``."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    defaults = _field_defaults(cls)
    kwargs = {}
    for name, value in values.items():
        if name not in fields:
            raise PresetError(
                f"{where}: unknown field {name!r} = {value!r} for {cls.__name__} "
                f"(known fields: {', '.join(fields)})"
            )
        kwargs[name] = _coerce(where, name, value, defaults[name])
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise PresetError(f"{where}: {exc}") from None


def resolve(
    config_class: type[AlgorithmConfig],
    env_id: str,
    preset: str | Path | None,
    overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
) -> tuple[AlgorithmConfig, TrainConfig]:
    """The algorithm config and train config for ``env_id`` (see the module docstring)."""
    algo_values: dict[str, Any] = {}
    train_values: dict[str, Any] = {}
    where = "overrides"
    if preset is not None:
        data = load_preset(preset)
        where = str(preset)
        algo_values.update(data.get("defaults", {}))
        train_values.update(data.get("train", {}))
        if data.get("track") == "tuned" and env_id not in data.get("envs", {}):
            raise PresetError(  # issue 19: a tuned track never falls back to defaults
                f"{preset}: no tuned configuration for {env_id!r} (tuned: "
                f"{', '.join(data.get('envs', {})) or 'none'}); run `switched-marl tune`"
            )
        env_table = dict(data.get("envs", {}).get(env_id, {}))
        env_table.pop("provenance", None)  # issue 19: a tuning study's record, not a field
        train_values.update(env_table.pop("train", {}))
        algo_values.update(env_table)
        # Validate every env's table, not only the one used, so typos never hide.
        for other, table in data.get("envs", {}).items():
            table = dict(table)
            table.pop("provenance", None)
            build_config(TrainConfig, table.pop("train", {}), f"{preset} [envs.{other!r}.train]")
            build_config(config_class, table, f"{preset} [envs.{other!r}]")
    algo_values.update(overrides or {})
    explicit = dict(train_overrides or {})
    if explicit.get("random_x0") is False:
        # fixed starts: the preset's start box has nothing to shape
        for corner in ("x0_low", "x0_high"):
            if corner not in explicit:
                train_values.pop(corner, None)
    train_values.update(explicit)
    config = build_config(config_class, algo_values, where)
    train_cfg = build_config(TrainConfig, train_values, where)
    if train_cfg.x0_low is not None or train_cfg.x0_high is not None:
        from switched_marl.catalogue import load_system

        try:
            train_cfg.training_system(load_system(env_id))
        except ValueError as exc:
            raise PresetError(f"{where}: {exc}") from None
    return config, train_cfg


def _field_defaults(cls: type) -> dict[str, Any]:
    return {
        f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        for f in dataclasses.fields(cls)
    }


def restated_defaults(preset: str | Path, config_class: type[AlgorithmConfig]) -> list[str]:
    """The entries of ``preset`` that only restate a default (``"[table] field"``): a field
    of ``[defaults]`` / ``[train]`` equal to the dataclass default, or of an env table equal
    to it where ``[defaults]`` / ``[train]`` does not set the field. Presets should hold
    differences only (the dataclass is the one source of defaults)."""
    data = load_preset(preset)
    algo, train = _field_defaults(config_class), _field_defaults(TrainConfig)

    def same(value: Any, default: Any) -> bool:
        return (tuple(value) if isinstance(value, list) else value) == default

    out = [f"[defaults] {k}" for k, v in data.get("defaults", {}).items() if same(v, algo.get(k))]
    out += [f"[train] {k}" for k, v in data.get("train", {}).items() if same(v, train.get(k))]
    for env, table in data.get("envs", {}).items():
        table = dict(table)
        for k, v in table.pop("train", {}).items():
            if k not in data.get("train", {}) and same(v, train.get(k)):
                out.append(f"[envs.{env!r}.train] {k}")
        for k, v in table.items():
            if k not in data.get("defaults", {}) and same(v, algo.get(k)):
                out.append(f"[envs.{env!r}] {k}")
    return out
