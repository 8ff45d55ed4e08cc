"""Search spaces as data: ``algorithms/search/<algo>.toml``, one table per knob.

The format (every error names the file, the field and the value)::

    extends = "common"             # optional: start from another space file's params
    without = ["noise", "tau"]     # optional: the extended params this algorithm lacks
    [params.actor_lr]              # a config field of the algorithm
    kind = "float"                 # float | int | categorical | layers
    low = 1e-5
    high = 1e-3
    log = true
    [params.random_x0]
    kind = "categorical"
    choices = [false, true]
    target = "train"               # a TrainConfig field instead of an algorithm field
    [params.value_scale]
    kind = "float"
    low = 0.1
    high = 1.0
    unit = "J_zero"                # the sampled value times the card's zero-control cost
    [params.bootstrap]
    kind = "categorical"
    choices = ["own", "next_region"]
    specific = true                # this algorithm's own knob (not a common one)

``layers`` samples ``<name>_width`` from ``widths`` and ``<name>_depth`` from ``depths``
and gives a tuple of ``depth`` equal widths. A plug-in algorithm ships its own file in this
format and passes its path (``switched-marl tune --space FILE``).
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from switched_marl.catalogue import data_dir

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["Param", "SearchSpace", "SearchSpaceError", "load_search_space", "search_space_path"]

_KINDS = {
    "float": {"low", "high", "log"},
    "int": {"low", "high", "log"},
    "categorical": {"choices"},
    "layers": {"widths", "depths"},
}
_COMMON_KEYS = {"kind", "target", "unit", "specific"}
_UNITS = (None, "J_zero")


class SearchSpaceError(ValueError):
    """A search-space file that does not fit the format (see the module docstring)."""


@dataclass(frozen=True)
class Param:
    """One knob: an Optuna distribution over a config field (or a TrainConfig field)."""

    name: str
    kind: str
    spec: dict[str, Any]
    target: str = "algorithm"
    unit: str | None = None
    specific: bool = False

    def suggest(self, trial: Any) -> Any:
        """Draw this knob's value from an Optuna ``trial``."""
        s = self.spec
        if self.kind == "float":
            return trial.suggest_float(self.name, s["low"], s["high"], log=s.get("log", False))
        if self.kind == "int":
            return trial.suggest_int(self.name, s["low"], s["high"], log=s.get("log", False))
        if self.kind == "categorical":
            return trial.suggest_categorical(self.name, list(s["choices"]))
        width = trial.suggest_categorical(f"{self.name}_width", list(s["widths"]))
        depth = trial.suggest_categorical(f"{self.name}_depth", list(s["depths"]))
        return (int(width),) * int(depth)

    def optuna_params(self, value: Any) -> dict[str, Any] | None:
        """The Optuna params that give ``value`` (to enqueue it), or None if it is outside."""
        s = self.spec
        if self.kind == "layers":
            value = tuple(value)
            if len(set(value)) != 1 or value[0] not in s["widths"] or len(value) not in s["depths"]:
                return None
            return {f"{self.name}_width": value[0], f"{self.name}_depth": len(value)}
        if self.kind == "categorical":
            return {self.name: value} if value in s["choices"] else None
        return {self.name: value} if s["low"] <= value <= s["high"] else None


@dataclass(frozen=True)
class SearchSpace:
    """The knobs of one algorithm's study, read from ``path``."""

    path: Path
    params: tuple[Param, ...] = field(default_factory=tuple)

    def names(self) -> list[str]:
        """The config (or TrainConfig) fields the space sets."""
        return [p.name for p in self.params]

    def sample(self, trial: Any, j_zero: float) -> tuple[dict[str, Any], dict[str, Any]]:
        """``(algorithm overrides, train overrides)`` drawn from an Optuna ``trial``."""
        return self.to_overrides({p.name: p.suggest(trial) for p in self.params}, j_zero)

    def to_overrides(
        self, values: dict[str, Any], j_zero: float
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Knob values (by field name) as ``(algorithm overrides, train overrides)``."""
        algo: dict[str, Any] = {}
        train: dict[str, Any] = {}
        for p in self.params:
            if p.name not in values:
                continue
            value = values[p.name]
            if p.unit == "J_zero":
                value = float(value) * float(j_zero)
            (train if p.target == "train" else algo)[p.name] = value
        return algo, train

    def check_fields(self, config_class: type, train_class: type) -> None:
        """Raise :class:`SearchSpaceError` unless every knob names a field of its target."""
        for p in self.params:
            cls = train_class if p.target == "train" else config_class
            known = {f.name for f in dataclasses.fields(cls)}
            if p.name not in known:
                raise SearchSpaceError(
                    f"{self.path}: [params.{p.name}] is not a field of {cls.__name__}"
                )


def search_space_path(algo: str) -> Path:
    """The built-in search space of a registry name: ``algorithms/search/<algo>.toml``."""
    path = data_dir("algorithms") / "search" / f"{algo.lower()}.toml"
    if not path.is_file():
        raise SearchSpaceError(
            f"no search space for algorithm {algo!r} (looked at {path}); "
            "a plug-in passes its own file with --space"
        )
    return path


def _err(path: Path, where: str, value: Any, problem: str) -> SearchSpaceError:
    return SearchSpaceError(f"{path}: {where} = {value!r}: {problem}")


def _check_param(path: Path, name: str, table: Any) -> Param:
    where = f"[params.{name}]"
    if not isinstance(table, dict):
        raise _err(path, where, table, "must be a table")
    kind = table.get("kind")
    if kind not in _KINDS:
        raise _err(path, f"{where}.kind", kind, f"must be one of {', '.join(_KINDS)}")
    spec = {k: v for k, v in table.items() if k not in _COMMON_KEYS}
    unknown = set(spec) - _KINDS[kind]
    if unknown:
        key = sorted(unknown)[0]
        raise _err(path, f"{where}.{key}", spec[key], f"unknown key for kind {kind!r}")
    if kind in ("float", "int"):
        for key in ("low", "high"):
            if not isinstance(spec.get(key), int | float) or isinstance(spec.get(key), bool):
                raise _err(path, f"{where}.{key}", spec.get(key), "must be a number")
        if not spec["low"] < spec["high"]:
            raise _err(path, f"{where}.high", spec["high"], f"must be above low = {spec['low']}")
        if spec.get("log") and spec["low"] <= 0:
            raise _err(path, f"{where}.low", spec["low"], "must be > 0 with log = true")
    for key in {"choices", "widths", "depths"} & _KINDS[kind]:
        value = spec.get(key)
        if not isinstance(value, list) or not value:
            raise _err(path, f"{where}.{key}", value, "must be a non-empty list")
        if key != "choices" and not all(isinstance(v, int) and v >= 1 for v in value):
            raise _err(path, f"{where}.{key}", value, "must hold integers >= 1")
    target = table.get("target", "algorithm")
    if target not in ("algorithm", "train"):
        raise _err(path, f"{where}.target", target, "must be 'algorithm' or 'train'")
    unit = table.get("unit")
    if unit not in _UNITS:
        raise _err(path, f"{where}.unit", unit, "must be 'J_zero' or absent")
    specific = table.get("specific", False)
    if not isinstance(specific, bool):
        raise _err(path, f"{where}.specific", specific, "must be true or false")
    return Param(name, kind, spec, target, unit, specific)


def _read(path: Path, seen: tuple[Path, ...]) -> dict[str, Param]:
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SearchSpaceError(f"search space file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise SearchSpaceError(f"{path}: invalid TOML: {exc}") from None
    for key, value in data.items():
        if key not in ("extends", "without", "params"):
            raise _err(path, key, value, "unknown key (allowed: extends, without, [params.NAME])")
    params: dict[str, Param] = {}
    base = data.get("extends")
    if base is not None:
        if not isinstance(base, str):
            raise _err(path, "extends", base, "must be a space name or file")
        name = base if base.endswith(".toml") else f"{base}.toml"
        local = (path.parent / name).resolve()
        target = local if local.is_file() else data_dir("algorithms") / "search" / name
        if target in seen:
            raise _err(path, "extends", base, "extends itself (a cycle)")
        if not target.is_file():
            raise _err(path, "extends", base, f"no such space (looked at {local} and {target})")
        params.update(_read(target, (*seen, target)))
    without = data.get("without", [])
    if not isinstance(without, list) or not all(isinstance(n, str) for n in without):
        raise _err(path, "without", without, "must be a list of parameter names")
    for name in without:
        if name not in params:
            raise _err(path, "without", name, "names no parameter of the extended space")
        del params[name]
    table = data.get("params", {})
    if not isinstance(table, dict):
        raise _err(path, "params", table, "must be a table of [params.NAME] tables")
    for name, spec in table.items():
        params[name] = _check_param(path, name, spec)
    return params


def load_search_space(path: str | Path) -> SearchSpace:
    """Read and validate a search-space file (and the files it extends)."""
    path = Path(path).resolve()
    params = _read(path, (path,))
    if not params:
        raise SearchSpaceError(f"{path}: the search space has no [params.NAME] table")
    return SearchSpace(path=path, params=tuple(params.values()))
