"""Benchmark suites: ``benchmarks/suites/<name>.toml`` files, validated like env cards.

A suite is the cartesian product envs x algorithms x seeds, with a training budget and the
evaluation interval. The format (every key but ``algorithm`` is required)::

    name = "quick"                       # must equal the file's stem
    description = "What the suite is for and what it costs."
    envs = ["FO-v0", "MR-v0"]            # catalogue ids
    algorithms = ["ddpg", "smaddpg"]     # registry names or module:Class plug-ins
    seeds = 2                            # n (seeds 0..n-1) or an explicit list [0, 7]
    episodes = 200                       # training budget per run
    eval_every = 20                      # evaluation interval in episodes (0: only the end)
    timeout = 3600                       # optional: wall-clock limit per run in s (0: none;
                                         # default: from the budget, runner.default_timeout)

    [algorithm.smaddpg]                  # optional, one table per listed algorithm
    preset = "paper"                     # preset to start from
    overrides = { frames_per_batch = 1 } # config fields on top of the preset
    train = { num_envs = 10 }            # run settings (TrainConfig fields)
    episodes = 300                       # this algorithm's own budget (optional)

    [env."MR-v0"]                        # optional, one table per listed env
    overrides = { updates_per_step = 0.1 }  # on top of every algorithm's overrides
    train = { num_envs = 5 }             # likewise for run settings
    episodes = 100                       # this env's own budget (wins over the others)

A run's settings are the top level, then its ``[algorithm.<name>]`` table, then its
``[env."<id>"]`` table (``overrides`` and ``train`` merged key by key).

Algorithm names are case-insensitive: registry names are stored lower-case (``"DDPG"`` is
``ddpg``), and a name listed twice in any spelling is an error. A suite has at most
:data:`MAX_SEEDS` seeds and :data:`MAX_RUNS` runs (raise them with the environment
variables ``SWITCHED_MARL_MAX_SEEDS`` / ``SWITCHED_MARL_MAX_RUNS``), checked before any run
is built, so a typo such as ``seeds = 100000000`` fails at once.

Every error (:class:`SuiteError`) names the file, the field and the value, and is raised by
:func:`load_suite` before anything runs.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import sys
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from switched_marl.bench.spec import RunSpec, canonical_json, sha256_text
from switched_marl.limits import LIMITS, hint, limit

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "CARD_DOC_FIELDS",
    "MAX_RUNS",
    "MAX_SEEDS",
    "Suite",
    "SuiteError",
    "canonical_algorithm",
    "card_config_hash",
    "card_run_content",
    "config_hash",
    "load_suite",
    "preset_file",
    "preset_run_content",
    "preset_tables_for",
    "suite_path",
    "suites_dir",
]

_PACKAGE = Path(__file__).resolve().parents[1]
_TOP_KEYS = {"name", "description", "envs", "algorithms", "seeds", "episodes", "eval_every"}
_ALGO_KEYS = {"preset", "overrides", "train", "episodes", "eval_every"}
_ENV_KEYS = {"overrides", "train", "episodes", "eval_every"}
_OPTIONAL_TOP_KEYS = {"timeout"}

#: The most seeds and runs (envs x algorithms x seeds) of one suite
#: (:mod:`switched_marl.limits`).
MAX_SEEDS = LIMITS["MAX_SEEDS"][0]
MAX_RUNS = LIMITS["MAX_RUNS"][0]


def canonical_algorithm(name: str) -> str:
    """An algorithm name as stored: registry names lower-case (the registry ignores case),
    ``module:Class`` plug-ins as written."""
    return name if ":" in name else name.lower()


class SuiteError(ValueError):
    """A suite file is invalid; the message names the file, the field and the value."""


def suites_dir() -> Path:
    """The folder of the built-in suites (``benchmarks/suites`` of a source checkout)."""
    for candidate in (_PACKAGE / "_data" / "suites", _PACKAGE.parent / "benchmarks" / "suites"):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"no benchmarks/suites folder next to {_PACKAGE}")


def suite_path(name_or_path: str | Path) -> Path:
    """Resolve a suite name (``quick``) or a path to a ``.toml`` file."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.is_file():
        if not path.is_file():
            raise SuiteError(f"{path}: suite file not found")
        return path
    folder = suites_dir()
    candidate = folder / f"{name_or_path}.toml"
    if not candidate.is_file():
        known = sorted(p.stem for p in folder.glob("*.toml"))
        close = difflib.get_close_matches(str(name_or_path), known, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise SuiteError(
            f"unknown suite {str(name_or_path)!r}{hint} (known: {', '.join(known)}; "
            "or pass a path to a .toml file)"
        )
    return candidate


# Card fields that document a system without changing it: editing them (a version-history
# line, a description) must not orphan the runs already done.
CARD_DOC_FIELDS = ("reference", "history", "name", "summary", "description", "source",
                   "boundary_ownership")  # fmt: skip


def card_run_content(data: dict[str, Any]) -> dict[str, Any]:
    """The parts of a parsed card that determine a run: all but its documentation
    (:data:`CARD_DOC_FIELDS`, region descriptions) and its ``reference`` table."""
    out = {k: v for k, v in data.items() if k not in CARD_DOC_FIELDS}
    if isinstance(out.get("regions"), list):
        out["regions"] = [
            {k: v for k, v in r.items() if k != "description"} if isinstance(r, dict) else r
            for r in out["regions"]
        ]
    return out


def card_config_hash(env_id: str) -> str:
    """sha256 of :func:`card_run_content` of an env card (filling in J* or documenting the
    card later does not invalidate runs already done; the store also keeps the sha256 of
    the whole card file)."""
    from switched_marl.catalogue import card_path

    path = card_path(env_id)
    return _card_hash(str(path), path.stat().st_mtime_ns)


@functools.cache
def _card_hash(path: str, mtime_ns: int) -> str:
    data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    return sha256_text(canonical_json(card_run_content(data)))


def preset_tables_for(data: dict[str, Any], env_id: str) -> dict[str, Any]:
    """The part of a parsed preset file that configures runs on ``env_id``: every table
    but ``envs``, and of ``envs`` only the env's own table (what
    :func:`switched_marl.algorithms.presets.resolve` reads for that env)."""
    tables = {key: value for key, value in data.items() if key != "envs"}
    envs = data.get("envs", {})
    if isinstance(envs, dict) and env_id in envs:
        tables["envs"] = {env_id: envs[env_id]}
    return tables


def preset_run_content(path: Path, algo: str, env_id: str) -> dict[str, Any]:
    """What a preset file sets for runs of ``algo`` on ``env_id``: the full algorithm and
    train configs it resolves to (dataclass defaults included), so restating a default or
    moving a value between tables changes nothing, while changing a default does. For an
    algorithm whose config class cannot be loaded, its parsed tables for the env."""
    from switched_marl.algorithms.presets import PresetError, resolve
    from switched_marl.algorithms.registry import get_config_class

    try:
        cls = get_config_class(algo)
    except (KeyError, ValueError, TypeError, ImportError, AttributeError):
        cls = None
    if cls is None:
        text = path.read_text(encoding="utf-8")
        try:
            return preset_tables_for(tomllib.loads(text), env_id)
        except tomllib.TOMLDecodeError as exc:
            raise SuiteError(f"{path}: preset file is not valid TOML: {exc}") from exc
    try:
        config, train = resolve(cls, env_id, path)
    except PresetError as exc:
        raise SuiteError(str(exc)) from None
    return {"algorithm": dataclasses.asdict(config), "train": dataclasses.asdict(train)}


def preset_file(spec: RunSpec) -> Path | None:
    """The run's preset file: the suite's ``preset``, else the algorithm's default
    ``algorithms/<algo>.toml`` (``None`` when there is none)."""
    if spec.preset is not None:
        path: Path | None = Path(spec.preset)
    else:
        from switched_marl.catalogue import data_dir

        try:
            path = data_dir("algorithms") / f"{spec.algo.lower()}.toml"
        except FileNotFoundError:
            path = None
    return path if path is not None and path.is_file() else None


def _preset_file_hash(spec: RunSpec) -> str | None:
    """sha256 of :func:`preset_run_content` of the run's preset file (``None`` without one)."""
    path = preset_file(spec)
    if path is None:
        return None
    return sha256_text(canonical_json(preset_run_content(path, spec.algo, spec.env_id)))


def config_hash(spec: RunSpec) -> str:
    """sha256 over everything that determines a run except its seed and suite.

    Inputs: the run config (env, algorithm, budget, evaluation interval, overrides), the
    parsed content of the preset file's tables for the run's env (not its path, so the
    hash does not depend on where the checkout lives, nor on its comments, nor on the
    tables of other envs) and :func:`card_config_hash` of the env. A change to any of them
    makes a new run key, so a rerun never mixes configurations.
    """
    config = spec.config()
    config["preset"] = None if spec.preset is None else Path(spec.preset).name
    payload = {
        "config": config,
        "card": card_config_hash(spec.env_id),
        "preset_file": _preset_file_hash(spec),
    }
    return sha256_text(canonical_json(payload))


def resolve_preset(suite_file: Path, value: str) -> Path:
    """A suite's ``preset`` value as a file: a path relative to the suite file, or a bare
    name looked up as ``algorithms/<name>.toml``."""
    candidate = (suite_file.parent / value).resolve()
    if candidate.is_file():
        return candidate
    from switched_marl.catalogue import data_dir

    named = data_dir("algorithms") / (value if value.endswith(".toml") else f"{value}.toml")
    if named.is_file():
        return named
    raise _err(
        suite_file, "preset", value, f"no such preset file (looked at {candidate} and {named})"
    )


@dataclass(frozen=True)
class Suite:
    """A validated suite (see the module docstring for the file format)."""

    name: str
    description: str
    envs: tuple[str, ...]
    algorithms: tuple[str, ...]
    seeds: tuple[int, ...]
    episodes: int
    eval_every: int
    path: Path
    per_algorithm: dict[str, dict[str, Any]] = field(default_factory=dict)
    per_env: dict[str, dict[str, Any]] = field(default_factory=dict)
    timeout_s: float | None = None  # per run; None: from the budget; 0: none

    def settings(self, algo: str, env_id: str) -> dict[str, Any]:
        """The ``[algorithm.<algo>]`` table with the ``[env."<env_id>"]`` table on top."""
        return merge_settings(self.per_algorithm.get(algo, {}), self.per_env.get(env_id, {}))

    def runs(self) -> list[RunSpec]:
        """Every run of the suite (env-major order), each with its config hash."""
        from dataclasses import replace

        specs = []
        for env_id in self.envs:
            for algo in self.algorithms:
                extra = self.settings(algo, env_id)
                first = RunSpec(
                    suite=self.name,
                    env_id=env_id,
                    algo=algo,
                    seed=self.seeds[0],
                    episodes=int(extra.get("episodes", self.episodes)),
                    eval_every=int(extra.get("eval_every", self.eval_every)),
                    preset=extra.get("preset"),
                    overrides=dict(extra.get("overrides", {})),
                    train=dict(extra.get("train", {})),
                )
                h = config_hash(first)  # the same for every seed (the seed is not hashed)
                specs.extend(replace(first, seed=seed, config_hash=h) for seed in self.seeds)
        return specs

    def select(
        self,
        envs: Collection[str] | None = None,
        algorithms: Collection[str] | None = None,
        seeds: Collection[int] | None = None,
    ) -> list[RunSpec]:
        """The runs of a subset of the suite (the same run keys as in the full suite).

        Raises :class:`SuiteError` for a name or seed that the suite does not have.
        """
        chosen = []
        for what, given, have in (
            ("envs", envs, self.envs),
            ("algorithms", algorithms, self.algorithms),
            ("seeds", seeds, self.seeds),
        ):
            if given is None:
                chosen.append(set(have))
                continue
            if what == "algorithms":
                given = [canonical_algorithm(str(a)) for a in given]
            unknown = [g for g in given if g not in have]
            if unknown:
                raise SuiteError(
                    f"{self.path}: {what} {unknown} not in the suite "
                    f"(it has: {', '.join(map(str, have))})"
                )
            chosen.append(set(given))
        env_set, algo_set, seed_set = chosen
        return [s for s in replace_suite(self, env_set, algo_set).runs() if s.seed in seed_set]


def replace_suite(suite: Suite, envs: Collection[str], algorithms: Collection[str]) -> Suite:
    """``suite`` restricted to ``envs`` and ``algorithms`` (in the suite's order)."""
    from dataclasses import replace

    return replace(
        suite,
        envs=tuple(e for e in suite.envs if e in envs),
        algorithms=tuple(a for a in suite.algorithms if a in algorithms),
    )


def merge_settings(algo_table: dict[str, Any], env_table: dict[str, Any]) -> dict[str, Any]:
    """An algorithm's suite table with an env's table on top (dicts merged key by key)."""
    out = dict(algo_table)
    for key, value in env_table.items():
        if key in ("overrides", "train"):
            out[key] = {**out.get(key, {}), **value}
        else:
            out[key] = value
    return out


def _err(path: Path, field_name: str, value: Any, problem: str) -> SuiteError:
    return SuiteError(f"{path}: field {field_name!r} = {value!r}: {problem}")


def _int(path: Path, name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise _err(path, name, value, f"must be an integer >= {minimum}")
    return value


def _names(path: Path, name: str, value: Any, canonical: Callable[[str], str] = str) -> list[str]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise _err(path, name, value, "must be a non-empty list of strings")
    names = [canonical(v) for v in value]
    for i, v in enumerate(names):
        first = names.index(v)
        if first != i:
            same = "" if value[first] == value[i] else f" (as {value[first]!r}; names ignore case)"
            raise _err(path, f"{name}[{i}]", value[i], f"listed twice{same}")
    return names


def _seeds(path: Path, value: Any) -> tuple[int, ...]:
    most = limit("MAX_SEEDS")
    too_many = f"more than the {most} seeds a suite may have " + hint("MAX_SEEDS")
    if isinstance(value, int) and not isinstance(value, bool):
        if value > most:
            raise _err(path, "seeds", value, too_many)
        return tuple(range(_int(path, "seeds", value, 1)))
    if not isinstance(value, list) or not value:
        raise _err(path, "seeds", value, "must be a count n >= 1 or a non-empty list of integers")
    if len(value) > most:
        raise _err(path, "seeds", f"<list of {len(value)}>", too_many)
    seeds = tuple(_int(path, f"seeds[{i}]", s, 0) for i, s in enumerate(value))
    if len(set(seeds)) != len(seeds):
        raise _err(path, "seeds", value, "a seed is listed twice")
    return seeds


def _check_envs(path: Path, envs: list[str]) -> None:
    """Every env entry must be something the catalogue resolves (and loads)."""
    from switched_marl.catalogue import card_path, load_system
    from switched_marl.systems.card import CardError

    for i, env_id in enumerate(envs):
        try:
            card_path(env_id)
        except (KeyError, FileNotFoundError, ValueError) as exc:
            raise _err(path, f"envs[{i}]", env_id, str(exc).strip("'\"")) from None
        try:
            load_system(env_id)
        except CardError as exc:
            raise _err(path, f"envs[{i}]", env_id, f"its card is invalid: {exc}") from None


def _check_algorithms(
    path: Path, algos: list[str], check: Callable[[str], None] | Collection[str] | None
) -> None:
    if check is None:
        from switched_marl.bench.execute import check_algorithm

        check = check_algorithm
    for i, algo in enumerate(algos):
        if callable(check):
            try:
                check(algo)
            except (KeyError, ValueError, ImportError, AttributeError) as exc:
                raise _err(path, f"algorithms[{i}]", algo, str(exc).strip("'\"")) from exc
        elif algo not in check:
            raise _err(
                path, f"algorithms[{i}]", algo, f"unknown algorithm (known: {', '.join(check)})"
            )


def _check_configs(
    path: Path,
    envs: list[str],
    algos: list[str],
    per_algorithm: dict[str, dict[str, Any]],
    per_env: dict[str, dict[str, Any]],
) -> None:
    """Build every (algorithm, env) config now, so a bad preset or override fails first."""
    from switched_marl.bench.execute import check_config

    for algo in algos:
        for env_id in envs:
            extra = merge_settings(per_algorithm.get(algo, {}), per_env.get(env_id, {}))
            try:
                check_config(
                    algo, env_id, extra.get("preset"), extra.get("overrides"), extra.get("train")
                )
            except (KeyError, ValueError, TypeError) as exc:
                value = extra.get("overrides", extra.get("preset"))
                where = f"algorithm.{algo}" + (f' / env."{env_id}"' if env_id in per_env else "")
                raise _err(path, where, value, f"for {env_id}: {exc}") from exc


def _tables(
    path: Path, table: Any, section: str, names: list[str], listed_in: str, keys: set[str]
) -> dict[str, dict[str, Any]]:
    """The ``[<section>.<name>]`` tables: each name listed, known keys, valid values."""
    if not isinstance(table, dict):
        raise _err(path, section, table, f"must be a table of [{section}.<name>] tables")
    out: dict[str, dict[str, Any]] = {}
    for given, sub in table.items():
        name = canonical_algorithm(given) if section == "algorithm" else given
        where = f'{section}."{given}"' if section == "env" else f"{section}.{given}"
        if name in out:
            raise _err(path, where, given, f"a second [{section}] table for {name!r}")
        if name not in names:
            raise _err(path, where, name, f"not in '{listed_in}' ({', '.join(names)})")
        if not isinstance(sub, dict):
            raise _err(path, where, sub, "must be a table")
        for key in sub:
            if key not in keys:
                raise _err(
                    path, f"{where}.{key}", sub[key], f"unknown key (allowed: {sorted(keys)})"
                )
        if "preset" in sub:
            if not isinstance(sub["preset"], str):
                raise _err(path, f"{where}.preset", sub["preset"], "must be a string")
            sub = {**sub, "preset": str(resolve_preset(path, sub["preset"]))}
        _check_table_values(path, where, sub)
        out[name] = dict(sub)
    return out


def _check_table_values(path: Path, where: str, sub: dict[str, Any]) -> None:
    """The ``overrides`` / ``train`` / ``episodes`` / ``eval_every`` entries of a table."""
    if "overrides" in sub and not isinstance(sub["overrides"], dict):
        raise _err(path, f"{where}.overrides", sub["overrides"], "must be a table")
    if "train" in sub:
        if not isinstance(sub["train"], dict):
            raise _err(path, f"{where}.train", sub["train"], "must be a table")
        for key in ("episodes", "eval_every"):
            if key in sub["train"]:
                raise _err(
                    path,
                    f"{where}.train.{key}",
                    sub["train"][key],
                    f"set '{key}' in [{where}] or at the top, not in 'train'",
                )
    if "episodes" in sub:
        _int(path, f"{where}.episodes", sub["episodes"], 1)
    if "eval_every" in sub:
        _int(path, f"{where}.eval_every", sub["eval_every"], 0)


def load_suite(
    name_or_path: str | Path,
    algorithms: Callable[[str], None] | Collection[str] | None = None,
) -> Suite:
    """Load and validate a suite by name (``quick``) or path.

    Args:
        name_or_path: a built-in suite name or a path to a suite TOML file.
        algorithms: how to validate algorithm names: a callable raising ``KeyError`` /
            ``ValueError`` / ``ImportError`` for an unknown name, or a collection of known
            names. ``None`` (the default) asks the algorithms registry
            (:func:`switched_marl.bench.execute.check_algorithm`).

    Raises:
        SuiteError: naming the file, the field and the value, for any invalid entry.
    """
    path = suite_path(name_or_path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise SuiteError(f"{path}: not valid TOML: {exc}") from exc
    for key in data:
        if key not in _TOP_KEYS | _OPTIONAL_TOP_KEYS | {"algorithm", "env"}:
            allowed = sorted(_TOP_KEYS | _OPTIONAL_TOP_KEYS | {"algorithm", "env"})
            raise _err(path, key, data[key], f"unknown key (allowed: {', '.join(allowed)})")
    for key in sorted(_TOP_KEYS):
        if key not in data:
            raise SuiteError(f"{path}: missing required field {key!r}")
    name = data["name"]
    if not isinstance(name, str) or name != path.stem:
        raise _err(path, "name", name, f"must be a string equal to the file's stem {path.stem!r}")
    if not isinstance(data["description"], str) or not data["description"].strip():
        raise _err(path, "description", data["description"], "must be a non-empty string")
    envs = _names(path, "envs", data["envs"])
    algos = _names(path, "algorithms", data["algorithms"], canonical_algorithm)
    seeds = _seeds(path, data["seeds"])
    most = limit("MAX_RUNS")
    n_runs = len(envs) * len(algos) * len(seeds)
    if n_runs > most:
        raise _err(
            path,
            "seeds",
            data["seeds"],
            f"{len(envs)} envs x {len(algos)} algorithms x {len(seeds)} seeds = {n_runs} runs, "
            f"more than the {most} a suite may have " + hint("MAX_RUNS"),
        )
    timeout_s = None
    if "timeout" in data:
        raw = data["timeout"]
        if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not raw >= 0:
            raise _err(path, "timeout", raw, "must be a number of seconds >= 0 (0: no timeout)")
        if raw == float("inf"):
            raise _err(path, "timeout", raw, "must be finite (0 turns the timeout off)")
        timeout_s = float(raw)
    _check_envs(path, envs)
    _check_algorithms(path, algos, algorithms)
    per_algorithm = _tables(
        path, data.get("algorithm", {}), "algorithm", algos, "algorithms", _ALGO_KEYS
    )
    per_env = _tables(path, data.get("env", {}), "env", envs, "envs", _ENV_KEYS)
    if algorithms is None:
        _check_configs(path, envs, algos, per_algorithm, per_env)
    from switched_marl.bench.budget import check_budgets

    check_budgets(path, envs, algos, len(seeds), data, per_algorithm, per_env)
    return Suite(
        name=name,
        description=data["description"].strip(),
        envs=tuple(envs),
        algorithms=tuple(algos),
        seeds=seeds,
        episodes=_int(path, "episodes", data["episodes"], 1),
        eval_every=_int(path, "eval_every", data["eval_every"], 0),
        path=path,
        per_algorithm=per_algorithm,
        per_env=per_env,
        timeout_s=timeout_s,
    )
