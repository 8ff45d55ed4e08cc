"""The plug-in interface, proved with the separate package ``examples/td3_plugin``.

The package is pip-installed (editable, no dependencies, no build isolation) into the
running interpreter's environment, then found through its entry point and run through the
same CLI and evaluation as the built-ins, with no edit to the library.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import json
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from switched_marl.algorithms.cli import main as cli_main
from switched_marl.algorithms.registry import ENTRY_POINT_GROUP, algorithm_names, get_algorithm

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

PLUGIN_DIR = Path(__file__).resolve().parents[1] / "examples" / "td3_plugin"


def _installed() -> bool:
    return any(ep.name == "td3" for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP))


@pytest.fixture(scope="module")
def td3_plugin():
    """Install the example package (once); skip with the pip output if that is impossible."""
    if not _installed():
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "pip",
                "install",
                "--no-deps",
                "--no-build-isolation",
                "-e",
                str(PLUGIN_DIR),
            ],
            capture_output=True,
            text=True,
            check=False,
        )
        if proc.returncode != 0:
            pytest.skip(f"cannot pip-install the example plug-in:\n{proc.stderr[-2000:]}")
        # The editable install works through a new .pth file, which this already running
        # interpreter has not read: process the site directories again.
        for directory in site.getsitepackages():
            site.addsitedir(directory)
        importlib.invalidate_caches()
    if not _installed():
        pytest.skip("plug-in installed but its entry point is not visible to this process")
    return get_algorithm("td3")


def test_entry_point_registers_td3(td3_plugin):
    assert td3_plugin.__module__ == "td3_plugin"
    assert "td3" in algorithm_names()
    assert get_algorithm("td3_plugin:TD3") is td3_plugin


def test_plugin_ships_its_own_preset(td3_plugin):
    from switched_marl.algorithms.presets import algorithm_file, default_preset_path
    from switched_marl.algorithms.registry import algorithm_package

    assert algorithm_package("td3") == "td3_plugin"
    assert algorithm_package("ddpg") is None
    path = default_preset_path("td3")
    assert path is not None and path.parent.name == "td3_plugin"
    assert algorithm_file("td3", "no_such_file.toml") is None
    assert default_preset_path("ddpg").parent.name == "algorithms"


@pytest.mark.slow
def test_td3_plugin_runs_through_the_cli_and_evaluation(td3_plugin, tmp_path, capsys):
    out = tmp_path / "td3"
    code = cli_main(
        [
            "train",
            "--env",
            "FO-v0",
            "--algo",
            "td3",
            "--episodes",
            "3",
            "--eval-every",
            "1",
            "--out",
            str(out),
            "--no-progress",
            "--set",
            "batch_size=16",
            "--set",
            "policy_delay=2",
        ]
    )
    assert code == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["algorithm_class"] == "td3_plugin:TD3"
    assert summary["config"]["policy_delay"] == 2
    # the plug-in's own preset, found in its package through the entry point
    assert summary["preset"].endswith("td3_plugin/td3.toml")
    assert summary["config"]["noise_clip"] == 0.5
    assert summary["status"] == "completed"
    # The same evaluation protocol as the built-ins: J from x0, modes, per-agent counts.
    assert summary["final"]["J"] > 0 and summary["final"]["modes"]
    assert summary["agents"]["R1"]["updates"] > 0
    assert len(json.loads((out / "curve.json").read_text())) == 4
    policy = torch.load(out / "policy.pt", weights_only=True)
    assert "R1/actor" in policy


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
    from switched_marl.algorithms.ddpg.networks import ACTIVATIONS
    from switched_marl.algorithms.registry import get_algorithm, get_config_class

    for name in ("ddpg", "SMADDPG", "iddpg"):
        assert get_config_class(name) is get_algorithm(name).config_class
    assert tuple(ACTIVATIONS) == CRITIC_ACTIVATIONS
    with pytest.raises(KeyError, match="unknown algorithm"):
        get_config_class("nope")
