"""Hard inputs, third round (issue 45), items 6 and 7 on cards, the reference optimum, run
outcomes and the env adapters. Each test fails on the code before the issue."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from test_card_limits import fo, write

from switched_marl.bench.spec import RunOutcome
from switched_marl.catalogue import card_path
from switched_marl.envs import SwitchedControlEnv, aec_env, parallel_env
from switched_marl.systems import CardError, load_card

REPO = Path(__file__).resolve().parents[1]


def test_a_card_whose_dynamics_overflow_is_refused_at_load(tmp_path: Path) -> None:
    """``A = [[1e6]]``: before, the card loaded with J_zero = nan and failed later."""
    data = fo()
    data["id"] = "OVF-v0"
    for region in data["regions"]:
        region["A"] = [[1e6]]
    path = write(tmp_path, data)
    with pytest.raises(CardError) as info:
        load_card(path)
    message = str(info.value)
    assert str(path) in message and "'regions[0].A'" in message and "overflows" in message
    assert "\n" not in message


def test_optimal_on_a_card_copied_without_its_trajectory_is_one_line(tmp_path: Path) -> None:
    card = tmp_path / "FO-v0.toml"
    shutil.copyfile(card_path("FO-v0"), card)
    cmd = [sys.executable, "-m", "switched_marl.cli", "optimal", str(card), "--out", str(tmp_path)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    (line,) = (proc.stdout + proc.stderr).strip().splitlines()
    assert "reference/FO-v0.npz" in line and "--write" in line


# a description holding a line "[reference]": the old regex took it for the table
DESCRIPTION = '''description = """
A copy of FO-v0 whose description quotes a card:
[reference]
J_star = 0.0
"""
'''


def _card_with_tricky_description(tmp_path: Path) -> Path:
    """A copy of FO-v0 (with its trajectory) whose description holds a ``[reference]`` line."""
    text = card_path("FO-v0").read_text(encoding="utf-8")
    start = text.index('description = """')
    end = text.index("\n", text.index('"""', start + len('description = """'))) + 1
    path = tmp_path / "FO-v0.toml"
    path.write_text(text[:start] + DESCRIPTION + text[end:], encoding="utf-8")
    (tmp_path / "reference").mkdir()
    npz = card_path("FO-v0").parent / "reference" / "FO-v0.npz"
    shutil.copyfile(npz, tmp_path / "reference" / "FO-v0.npz")
    return path


def test_write_reference_finds_the_table_as_toml_does(tmp_path: Path) -> None:
    from switched_marl.optimal.store import load_trajectory, write_reference

    path = _card_with_tricky_description(tmp_path)
    system = load_card(path)
    ref = dict(system.reference)
    ref["seconds"] = 1.5
    arrays = load_trajectory(system)
    write_reference(system, ref, arrays)  # before: TOMLDecodeError, trajectory already replaced
    again = load_card(path)
    assert again.reference["seconds"] == 1.5
    assert "[reference]\nJ_star = 0.0" in again.card["description"]


def test_write_reference_replaces_nothing_when_it_fails(tmp_path: Path) -> None:
    from switched_marl.optimal.store import load_trajectory, write_reference

    path = _card_with_tricky_description(tmp_path)
    npz = tmp_path / "reference" / "FO-v0.npz"
    card_before, npz_before = path.read_bytes(), npz.read_bytes()
    system = load_card(path)
    ref = dict(system.reference, J_star=math.nan)  # cannot read back as written
    arrays = {k: v + 1.0 for k, v in load_trajectory(system).items()}
    with pytest.raises(ValueError, match="nothing was written"):
        write_reference(system, ref, arrays)
    assert path.read_bytes() == card_before and npz.read_bytes() == npz_before
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["FO-v0.npz", "FO-v0.toml", "reference"]


def test_a_plug_in_executors_diverged_row_has_no_final_j() -> None:
    """docs/robustness.md: final_J is empty on every failed row; before, an executor's
    ``RunOutcome("ok", final_J=inf)`` was stored failed with final_J = inf."""
    out = RunOutcome(status="ok", final_J=math.inf)
    assert (out.status, out.reason, out.final_J) == ("failed", "diverged", None)
    assert out.extra["J_at_failure"] == math.inf
    failed = RunOutcome(status="failed", reason="x", final_J=3.0)
    assert failed.final_J is None and failed.extra["J_at_failure"] == 3.0


@pytest.mark.parametrize("action", ["1.5", True, 1 + 2j, [True], np.array(["0.1"]), None, {"u": 1}])
def test_the_adapters_refuse_actions_that_are_not_real_numbers(action) -> None:
    gym = SwitchedControlEnv("FO-v0")
    gym.reset(seed=0)
    aec = aec_env("FO-v0")
    aec.reset(seed=0)
    par = parallel_env("FO-v0")
    par.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # before: ComplexWarning, and the step was taken
        for step in (gym.step, aec.step, lambda a: par.step({par.acting_agent: a})):
            if action is None and step is not gym.step:
                continue  # None is the AEC's "leaving" action; refused there for the actor
            with pytest.raises(ValueError, match="real numbers"):
                step(action)


def test_the_adapters_wrong_inputs_are_value_errors_naming_them() -> None:
    aec, par, gym = aec_env("FO-v0"), parallel_env("FO-v0"), SwitchedControlEnv("FO-v0")
    par.reset(seed=0)
    with pytest.raises(ValueError, match=r"no agent 'nope' \(agents: R1, R2\)"):
        aec.observation_space("nope")  # before: KeyError: 'nope'
    with pytest.raises(ValueError, match="no agent"):
        par.action_space("nope")
    with pytest.raises(ValueError, match="actions must be a dict"):
        par.step([0.0])  # before: a list was searched for the agent's name
    with pytest.raises(ValueError, match="actions must be a dict"):
        par.step(None)  # before: TypeError
    with pytest.raises(ValueError, match="options must be a dict"):
        gym.reset(options=[1])  # before: AttributeError
    with pytest.raises(ValueError, match=r"options\['x0'\] must be"):
        gym.reset(options={"x0": "a"})  # before: numpy's own message, no env id
