"""Hyperparameter presets: ``algorithms/<name>.toml`` overriding the config dataclass.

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

__all__ = ["PresetError", "build_config", "default_preset_path", "load_preset", "resolve"]


class PresetError(ValueError):
    """A preset file (or override) that does not fit the config dataclass."""


def default_preset_path(algo_name: str) -> Path | None:
    """``algorithms/<algo_name>.toml`` if it exists (built-ins ship one each)."""
    try:
        path = data_dir("algorithms") / f"{algo_name.lower()}.toml"
    except FileNotFoundError:
        return None
    return path if path.is_file() else None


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
        if key == "track" and value in ("paper", "tuned"):  # issue 19: the preset's track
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
    kwargs = {}
    for name, value in values.items():
        if name not in fields:
            raise PresetError(
                f"{where}: unknown field {name!r} = {value!r} for {cls.__name__} "
                f"(known fields: {', '.join(fields)})"
            )
        field = fields[name]
        default = (
            field.default if field.default is not dataclasses.MISSING else field.default_factory()  # type: ignore[misc]
        )
        kwargs[name] = _coerce(where, name, value, default)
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
