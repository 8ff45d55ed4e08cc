"""The plug-in interface, proved with the separate package ``examples/random_plugin`` (a
uniform random policy written from scratch, no code of the library's algorithms).

The package's entry point, read from its own ``pyproject.toml``, is made visible to the
registry (its folder on ``sys.path``, the entry point added to the group the registry
reads), then the algorithm is found by name and run through the same CLI and evaluation as
the built-ins, with no edit to the library. (Installing it, ``pip install -e
examples/random_plugin``, makes the same entry point visible; the tests do not install
into the shared environment.)
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
import torch

from switched_marl.algorithms import registry
from switched_marl.algorithms.cli import main as cli_main
from switched_marl.algorithms.registry import ENTRY_POINT_GROUP, algorithm_names, get_algorithm

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

PLUGIN_DIR = Path(__file__).resolve().parents[1] / "examples" / "random_plugin"


def declared_entry_points() -> dict[str, EntryPoint]:
    """The entry points the example package declares for the registry's group."""
    project = tomllib.loads((PLUGIN_DIR / "pyproject.toml").read_text())["project"]
    declared = project["entry-points"][ENTRY_POINT_GROUP]
    return {n: EntryPoint(n, v, ENTRY_POINT_GROUP) for n, v in declared.items()}


@pytest.fixture
def random_plugin(monkeypatch):
    """The example package importable and its declared entry point registered."""
    monkeypatch.syspath_prepend(str(PLUGIN_DIR))
    installed = registry._entry_points()
    monkeypatch.setattr(registry, "_entry_points", lambda: {**installed, **declared_entry_points()})
    return get_algorithm("random")


def test_entry_point_registers_the_random_policy(random_plugin):
    assert random_plugin.__module__ == "random_plugin"
    assert "random" in algorithm_names()
    assert get_algorithm("random_plugin:RandomPolicy") is random_plugin
    # written from scratch: nothing of the library's algorithm classes
    assert all(
        c.__module__.startswith(("random_plugin", "builtins")) for c in random_plugin.__mro__
    )


def test_plugin_ships_its_own_preset_and_search_space(random_plugin):
    from switched_marl.algorithms.presets import algorithm_file, default_preset_path
    from switched_marl.algorithms.registry import algorithm_package
    from switched_marl.tune.space import load_search_space

    assert algorithm_package("random") == "random_plugin"
    assert algorithm_package("ddpg") is None
    path = default_preset_path("random")
    assert path is not None and path.parent.name == "random_plugin"
    assert algorithm_file("random", "no_such_file.toml") is None
    assert default_preset_path("ddpg").parent.name == "algorithms"
    space = load_search_space(algorithm_file("random", "search.toml"))
    assert [p.name for p in space.params] == ["spread"]


@pytest.mark.slow
def test_random_plugin_runs_through_the_cli_and_evaluation(random_plugin, tmp_path, capsys):
    out = tmp_path / "random"
    code = cli_main(
        [
            "train", "--env", "FO-v0", "--algo", "random", "--episodes", "3",
            "--eval-every", "1", "--out", str(out), "--no-progress", "--set", "spread=0.5",
        ]
    )  # fmt: skip
    assert code == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["algorithm_class"] == "random_plugin:RandomPolicy"
    assert summary["config"]["spread"] == 0.5
    # the plug-in's own preset, found in its package through the entry point
    assert summary["preset"].endswith("random_plugin/random.toml")
    assert summary["config"]["frames_per_batch"] == 100
    assert summary["status"] == "completed"
    # The same evaluation protocol as the built-ins: J from x0, modes, per-agent counts.
    assert summary["final"]["J"] > 0 and summary["final"]["modes"]
    assert summary["agents"]["all"]["turns"] == 300
    assert len(json.loads((out / "curve.json").read_text())) == 4
    policy = torch.load(out / "policy.pt", weights_only=True)
    assert float(policy["all/box"]["high"][0]) == 5.0  # half the box [-10, 10]


def test_the_cli_parser_and_the_presets_load_without_torch() -> None:
    """``switched-marl --help`` and preset reading import neither torch nor tensordict (the
    algorithm configs need neither), so such commands start at once."""
    code = (
        "import sys\n"
        "from switched_marl.cli import build_parser\n"
        "from switched_marl.algorithms import presets, TrainConfig\n"
        "build_parser()\n"
        "TrainConfig()\n"
        "print(sorted(m for m in ('torch', 'tensordict', 'torchrl') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


@pytest.mark.slow
def test_a_leaderboard_loads_without_torch(tmp_path: Path) -> None:
    """A leaderboard hashes every run's resolved preset: the built-ins' config classes, and
    so a whole leaderboard of the ``paper`` suite, load with neither torch nor torchrl."""
    store = tmp_path / "paper.sqlite"
    shutil.copyfile(Path(__file__).parents[1] / "benchmarks/results/paper/bench.sqlite", store)
    code = (
        "import sys\n"
        "from switched_marl.algorithms.registry import get_config_class\n"
        "from switched_marl.bench.leaderboard import build_leaderboard\n"
        "from switched_marl.bench.render import render\n"
        "from switched_marl.bench.store import ResultsStore\n"
        f"board = build_leaderboard(ResultsStore({str(store)!r}), 'paper', reps=50)\n"
        "assert [s.env_id for s in board.sections] == ['FO-v0', 'MR-v0'], board.sections\n"
        "assert len(board.aggregate) == 3 and 'FO-v0' in render(board, 'md')\n"
        "print([get_config_class(n).__name__ for n in ('ddpg', 'smaddpg', 'iddpg')])\n"
        "print(sorted(m for m in ('torch', 'tensordict', 'torchrl') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    lines = out.stdout.strip().splitlines()
    assert lines == ["['DDPGConfig', 'SMADDPGConfig', 'IDDPGConfig']", "[]"], (
        out.stdout + out.stderr
    )


def test_the_builtin_config_classes_are_their_algorithms() -> None:
    """``get_config_class`` (torch-free) and ``get_algorithm(...).config_class`` agree, and
    the critic activations named in the config are exactly those the networks build."""
    from switched_marl.algorithms.ddpg.config import CRITIC_ACTIVATIONS
    from switched_marl.algorithms.offpolicy.stacked import ACTIVATIONS
    from switched_marl.algorithms.registry import get_algorithm, get_config_class

    for name in ("ddpg", "SMADDPG", "iddpg", "td3", "SMATD3", "itd3"):
        assert get_config_class(name) is get_algorithm(name).config_class
    assert tuple(ACTIVATIONS) == CRITIC_ACTIVATIONS
    with pytest.raises(KeyError, match="unknown algorithm"):
        get_config_class("nope")
