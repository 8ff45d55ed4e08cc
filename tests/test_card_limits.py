"""Cards that passed validation but hung, blew up or meant something else (issue 22):
limits that fail fast, the ``[reference]`` table, the id and the file name, reserved
region names, strict numbers, coverage witnesses and non-text card files."""

from __future__ import annotations

import copy
import json
import math
import time
from pathlib import Path

import pytest
import tomli_w

from switched_marl.catalogue import card_path
from switched_marl.systems import CardError, load_card, parse_card
from switched_marl.systems.card import RESERVED_REGION_NAMES

try:
    import tomllib
except ImportError:  # pragma: no cover
    import tomli as tomllib


def fo() -> dict:
    return tomllib.loads(card_path("FO-v0").read_text())


def write(tmp: Path, data: dict, name: str | None = None) -> Path:
    path = tmp / f"{name or data['id']}.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def box_card(n: int, gap: float = 0.0) -> dict:
    """An n-D card: the box [-1, 1]^n split at x_0 = 0 (a gap of ``gap`` between halves)."""
    data = fo()
    eye = [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
    row = [1.0] + [0.0] * (n - 1)
    data.update(
        id="BOX-v0",
        state_dim=n,
        x0=[0.5] * n,
        domain={"low": [-1.0] * n, "high": [1.0] * n},
        reference={"status": "pending"},
    )
    data.pop("x0_distribution")
    base = {"A": eye, "B": [[1.0]] + [[0.0]] * (n - 1), "Q": eye, "R": [[1.0]]}
    data["regions"] = [
        {"name": "R1", **base, "cells": [{"G": [[-v for v in row]], "h": [-gap]}]},
        {"name": "R2", **base, "cells": [{"G": [row], "h": [0.0]}]},
    ]
    return data


# -- limits ---------------------------------------------------------------------------------
def test_a_50_dim_card_loads_in_seconds_with_the_sampled_check(tmp_path: Path) -> None:
    start = time.perf_counter()
    system = load_card(write(tmp_path, box_card(50)))
    assert system.state_dim == 50
    assert time.perf_counter() - start < 20  # before: never returned


def test_a_gap_above_the_exact_limit_names_a_point_and_the_limit(tmp_path: Path) -> None:
    with pytest.raises(CardError) as info:
        load_card(write(tmp_path, box_card(12, gap=0.2)))
    message = str(info.value)
    assert "is in no region" in message and "SWITCHED_MARL_EXACT_PARTITION_MAX_DIM" in message
    witness = json.loads(message.split("x = ")[1].split(" is in")[0])
    assert len(witness) == 12 and 0.0 < witness[0] < 0.2


def test_a_thin_gap_names_a_point_that_no_region_covers(tmp_path: Path) -> None:
    data = fo()
    data["regions"][1]["cells"][0]["h"] = [1.0 - 1e-5]  # R2: x <= 1 - 1e-5; R1: x >= 1
    with pytest.raises(CardError) as info:
        load_card(write(tmp_path, data))
    message = str(info.value)
    assert "cover only 99.99997" in message and "is in no region" in message
    x = json.loads(message.split("x = ")[1].split(" is in")[0])[0]
    assert 1.0 - 1e-5 < x < 1.0  # before: "cover only 100.0000%" and no point


@pytest.mark.parametrize("steps", [10**7, 10**12])
def test_a_huge_horizon_is_refused_at_once(tmp_path: Path, steps: int) -> None:
    data = fo()
    data["tf"] = steps * data["dt"]
    start = time.perf_counter()
    with pytest.raises(CardError) as info:
        load_card(write(tmp_path, data))
    assert time.perf_counter() - start < 5  # before: minutes, or a 7 TiB MemoryError
    message = str(info.value)
    assert "field 'tf'" in message and "SWITCHED_MARL_MAX_HORIZON_STEPS" in message
    assert "more than the 1000000" in message


def test_the_horizon_limit_can_be_raised(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = fo()
    data["tf"] = 20.0  # 2000 steps
    monkeypatch.setenv("SWITCHED_MARL_MAX_HORIZON_STEPS", "1000")
    with pytest.raises(CardError, match="2000 steps, more than the 1000"):
        load_card(write(tmp_path, data))
    monkeypatch.setenv("SWITCHED_MARL_MAX_HORIZON_STEPS", "5000")
    assert load_card(write(tmp_path, data)).horizon == 2000


# -- the [reference] table --------------------------------------------------------------------
@pytest.mark.parametrize(
    ("change", "field", "fragment"),
    [
        ({"J_star": "six"}, "reference.J_star", "expected a number, got 'six'"),
        ({"J_star": -1.0}, "reference.J_star", ">= 0"),
        ({"J_star": math.nan}, "reference.J_star", "finite"),
        ({"J_star": True}, "reference.J_star", "expected a number"),
        ({"J_star": 30.0}, "reference.J_star", "exceeds J_zero"),
        ({"status": "guessed"}, "reference.status", "optimal, upper_bound, pending"),
        ({"lower_bound": 7.0}, "reference.lower_bound", "exceeds J_star"),
        ({"J_str": 1.0}, "reference.J_str", "did you mean 'J_star'"),
        ({"nodes": 1.5}, "reference.nodes", "integer"),
        ({"method": 3}, "reference.method", "expected a string"),
    ],
)
def test_the_reference_table_is_validated(
    tmp_path: Path, change: dict, field: str, fragment: str
) -> None:
    data = fo()
    data["reference"].update(change)
    with pytest.raises(CardError) as info:
        load_card(write(tmp_path, data))
    assert info.value.field == field and fragment in str(info.value), str(info.value)


def test_reference_keeps_provenance_fields(tmp_path: Path) -> None:
    data = fo()
    data["reference"].update(status="upper_bound", solver_version="2.1", new_field=1.0)
    assert load_card(write(tmp_path, data)).reference["new_field"] == 1.0


# -- id, names, numbers, files ----------------------------------------------------------------
def test_the_card_id_must_match_its_file_name(tmp_path: Path) -> None:
    data = fo()
    data["id"] = "OTHER-v3"
    with pytest.raises(CardError) as info:
        load_card(write(tmp_path, data, name="MISMATCH-v0"))
    assert info.value.field == "id" and "'OTHER-v3'" in str(info.value)
    assert "MISMATCH-v0.toml" in str(info.value)


@pytest.mark.parametrize("name", ["next", "done", "reward", "mask", "_private"])
def test_reserved_region_names_are_refused(name: str) -> None:
    data = fo()
    data["regions"][0]["name"] = name
    with pytest.raises(CardError) as info:
        parse_card(data, "FO-v0.toml")
    assert info.value.field == "regions[0].name" and "reserved" in str(info.value)
    assert {"next", "done", "terminated", "truncated", "action", "observation", "state"} <= set(
        RESERVED_REGION_NAMES
    )


@pytest.mark.parametrize(
    ("path", "value"),
    [
        (("regions", 0, "A"), [["1.5"]]),
        (("regions", 0, "B"), [[True]]),
        (("x0",), ["2.0"]),
        (("control", "high"), [True]),
        (("regions", 0, "cells", 0, "h"), ["-1"]),
    ],
)
def test_numbers_given_as_strings_or_bools_are_refused(path: tuple, value: object) -> None:
    data = copy.deepcopy(fo())
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    with pytest.raises(CardError, match="expected numbers"):
        parse_card(data, "FO-v0.toml")


def test_non_text_card_files_give_the_card_error(tmp_path: Path) -> None:
    text = card_path("FO-v0").read_text()
    utf16 = tmp_path / "FO-v0.toml"
    utf16.write_text(text, encoding="utf-16")
    binary = tmp_path / "bin" / "FO-v0.toml"
    binary.parent.mkdir()
    binary.write_bytes(bytes(range(256)) * 4)
    latin = tmp_path / "latin" / "FO-v0.toml"
    latin.parent.mkdir()
    latin.write_bytes(b"name = '\xe9'\n")
    folder = tmp_path / "dir" / "FO-v0.toml"
    folder.mkdir(parents=True)
    for path, fragment in [
        (utf16, "not a text file"),
        (binary, "not a text file"),
        (latin, "not UTF-8"),
        (folder, "is a folder"),
    ]:
        with pytest.raises(CardError) as info:
            load_card(path)
        assert str(path) in str(info.value) and fragment in str(info.value)


def test_envs_lists_the_good_cards_and_names_the_bad_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import switched_marl.catalogue as catalogue
    from switched_marl.cli import main as cli_main

    (tmp_path / "envs").mkdir()
    write(tmp_path / "envs", fo())
    bad = fo()
    bad["id"] = "BAD-v0"
    bad["reference"]["J_star"] = "six"
    write(tmp_path / "envs", bad)
    monkeypatch.setattr(catalogue, "data_dir", lambda kind: tmp_path / kind)
    assert cli_main(["envs", "--format", "json"]) == 1  # before: a traceback for them all
    captured = capsys.readouterr()
    assert "BAD-v0.toml: field 'reference.J_star'" in captured.err
    assert [row["id"] for row in json.loads(captured.out)] == ["FO-v0"]
