"""The catalogue cards: required documentation, validation errors, the region rule, costs."""

from __future__ import annotations

import copy
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from switched_marl.catalogue import card_path, data_dir, env_ids, load_system
from switched_marl.systems import CardError, load_card, parse_card
from switched_marl.systems.grid import GRID_SIZES, grid_card

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ALL_IDS = env_ids()
PAPER_IDS = ["FO-v0", "EX1-v0", "MR-v0", "MRSC-v0", "SEA-v0", "COULOMB-v0", "YOYO-v0"]


def raw(env_id: str) -> dict:
    return tomllib.loads(card_path(env_id).read_text())


def test_catalogue_is_complete() -> None:
    expected = PAPER_IDS + [f"GRID-{k}-v0" for k in GRID_SIZES]
    assert ALL_IDS == expected


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_card_documents_the_env(env_id: str) -> None:
    data = raw(env_id)
    system = load_system(env_id)
    assert system.id == env_id == data["id"]
    for section in ("## Dynamics", "## Regions", "## Cost", "## Observation"):
        assert section in data["description"], section
    for name in system.region_names:
        assert name in data["description"]
    assert data["source"]["citation"]
    assert data["history"][0]["version"] == system.version
    assert "status" in data["reference"]
    assert data["boundary_ownership"]


@pytest.mark.parametrize("k", GRID_SIZES)
def test_grid_cards_equal_the_generator(k: int) -> None:
    committed = raw(f"GRID-{k}-v0")
    generated = grid_card(k)
    committed.pop("reference")
    generated.pop("reference")
    assert committed == generated


def test_grid_is_deterministic_and_seeded() -> None:
    assert grid_card(4) == grid_card(4)
    assert grid_card(4, seed=1)["regions"] != grid_card(4)["regions"]
    with pytest.raises(ValueError, match="GRID size"):
        grid_card(9)


def _mutations() -> list[tuple[str, object, str, str]]:
    """(description, mutation, expected field, expected fragment of the message)."""

    def set_(path: list, value: object):
        def apply(d: dict) -> None:
            node = d
            for key in path[:-1]:
                node = node[key]
            node[path[-1]] = value

        return apply

    def drop(key: str):
        return lambda d: d.pop(key)

    def add_key(d: dict) -> None:
        d["colour"] = "blue"

    def overlap(d: dict) -> None:
        d["regions"][1]["cells"][0]["h"] = [1.5]  # R2: x <= 1.5 overlaps R1: x >= 1

    def gap(d: dict) -> None:
        d["regions"][1]["cells"][0]["h"] = [0.5]  # R2: x <= 0.5 leaves (0.5, 1) uncovered

    def dup(d: dict) -> None:
        d["regions"][1]["name"] = "R1"

    return [
        ("missing field", drop("dt"), "dt", "missing"),
        ("unknown key", add_key, "colour", "unknown key"),
        ("negative dt", set_(["dt"], -0.01), "dt", "-0.01"),
        ("tf not a multiple of dt", set_(["tf"], 1.005), "tf", "whole number"),
        ("bad id", set_(["id"], "FO"), "id", "'FO'"),
        ("wrong A shape", set_(["regions", 0, "A"], [[2.0, 0.0]]), "regions[0].A", "shape"),
        ("NaN in B", set_(["regions", 0, "B"], [[math.nan]]), "regions[0].B", "finite"),
        ("R not definite", set_(["regions", 1, "R"], [[0.0]]), "regions[1].R", "definite"),
        ("Q not PSD", set_(["regions", 0, "Q"], [[-1.0]]), "regions[0].Q", "semidefinite"),
        ("bounds low>=high", set_(["control", "low"], [20.0]), "control", "low must be < high"),
        ("x0 outside domain", set_(["x0"], [50.0]), "x0", "[50.0]"),
        ("x0 wrong length", set_(["x0"], [1.0, 2.0]), "x0", "shape (1,)"),
        ("overlapping regions", overlap, "regions", "overlap"),
        ("uncovered domain", gap, "regions", "cover only"),
        ("duplicate region", dup, "regions[1].name", "duplicate"),
        ("string number", set_(["dt"], "0.01"), "dt", "'0.01'"),
        (
            "zero G row",
            set_(["regions", 0, "cells", 0, "G"], [[0.0]]),
            "regions[0].cells[0].G",
            "zeros",
        ),
        ("empty cells", set_(["regions", 0, "cells"], []), "regions[0].cells", "non-empty"),
        (
            "bad distribution",
            set_(["x0_distribution", "kind"], "normal"),
            "x0_distribution.kind",
            "'normal'",
        ),
        ("no history", set_(["history"], []), "history", "non-empty"),
    ]


@pytest.mark.parametrize(
    ("what", "mutate", "field", "fragment"),
    _mutations(),
    ids=lambda v: v if isinstance(v, str) else "",
)
def test_malformed_cards_are_rejected_with_file_field_and_value(
    tmp_path: Path, what: str, mutate, field: str, fragment: str
) -> None:
    import tomli_w

    data = copy.deepcopy(raw("FO-v0"))
    mutate(data)
    path = tmp_path / "bad-card.toml"
    path.write_text(tomli_w.dumps(data))
    with pytest.raises(CardError) as info:
        load_card(path)
    message = str(info.value)
    assert str(path) in message, message
    assert f"field '{field}'" in message, message
    assert fragment in message, message
    assert info.value.field == field


def test_invalid_toml_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("id = \n")
    with pytest.raises(CardError, match="broken.toml.*not valid TOML"):
        load_card(path)


def test_overlap_message_names_both_regions_and_a_point() -> None:
    data = copy.deepcopy(raw("MR-v0"))
    data["regions"][3]["cells"][0]["h"] = [3.0, 3.0]  # R4 grows into R2 and R3
    with pytest.raises(CardError, match=r"region 'R\d'.*region 'R4'.*x = \["):
        parse_card(data, "mr-mutant.toml")


def test_boundary_ownership_rule() -> None:
    fo, mr, sea = load_system("FO-v0"), load_system("MR-v0"), load_system("SEA-v0")
    assert fo.region_of(np.array([[1.0], [1.0 + 1e-12], [1.0 - 1e-12]])).tolist() == [0, 0, 1]
    pts = [[-5, -7], [-7, -5], [-3, -3], [-2, 0], [0, -2], [-5, -5], [-2, -2]]
    # x2=-5 and x1=-5 -> R1; x1=x2 and x1=-2 -> R2; x2=-2 -> R3; corners to the first listed
    assert mr.region_of(np.array(pts, dtype=float)).tolist() == [0, 0, 1, 1, 2, 0, 1]
    # SEA: inner square border belongs to R1..R6, R7 elsewhere, including far outside
    pts = [[3, 5], [0, 0], [10, 10], [7, 2], [-1, 5], [100, -100]]
    assert sea.region_of(np.array(pts, dtype=float)).tolist() == [0, 3, 2, 4, 6, 6]


def _independent_cost(data: dict, controls: np.ndarray) -> float:
    """J by a plain loop over the raw TOML (no simulator code), for cross-checking."""
    dt, steps = data["dt"], round(data["tf"] / data["dt"])
    x = np.array(data["x0"], dtype=float)
    lo, hi = np.array(data["control"]["low"]), np.array(data["control"]["high"])
    total = 0.0
    for k in range(steps):
        owner = None
        for reg in data["regions"]:
            if any(np.all(np.array(c["G"]) @ x <= np.array(c["h"])) for c in reg["cells"]):
                owner = reg
                break
        if owner is None:  # outside every cell: the least violated region
            owner = min(
                data["regions"],
                key=lambda r: min(max(np.array(c["G"]) @ x - np.array(c["h"])) for c in r["cells"]),
            )
        u = np.clip(controls[k], lo, hi)
        a, b = np.array(owner["A"]), np.array(owner["B"])
        c = np.array(owner.get("c", [0.0] * len(x)))
        total += dt * 0.5 * (x @ np.array(owner["Q"]) @ x + u @ np.array(owner["R"]) @ u)
        x = x + dt * (a @ x + b @ u + c)
    if "terminal" in data:
        total += 0.5 * x @ np.array(data["terminal"]["P"]) @ x
    return total


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_rollout_cost_matches_an_independent_loop(env_id: str) -> None:
    system = load_system(env_id)
    rng = np.random.default_rng(0)
    span = system.u_high - system.u_low
    controls = rng.uniform(
        system.u_low - 0.2 * span, system.u_high + 0.2 * span, size=(system.horizon, 1)
    )
    result = system.rollout(controls)
    assert result["J"] == pytest.approx(_independent_cost(raw(env_id), controls), rel=1e-12)


def test_zero_control_cost_closed_form() -> None:
    # FO from x0 = 2 with u = 0 stays in R1: x_k = 2 * 1.02^k, J = 0.5 dt sum x_k^2.
    growth = (1 + 2 * 0.01) ** 2
    expected = 0.5 * 0.01 * 4.0 * (growth**100 - 1) / (growth - 1)
    assert load_system("FO-v0").zero_control_cost() == pytest.approx(expected, rel=1e-13)
    # EX1 with u = 0 does not move: J = 0.5 * 4 * tf.
    assert load_system("EX1-v0").zero_control_cost() == pytest.approx(2.0, rel=1e-13)


def test_data_folders_are_found() -> None:
    assert (data_dir("envs") / "FO-v0.toml").is_file()
    with pytest.raises(KeyError, match="did you mean FO-v0"):
        card_path("FO-v1")
