"""Fixtures shared by the test modules."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch


@pytest.fixture
def float64() -> Iterator[None]:
    """Run the test with torch's default dtype float64: in float32 the closed training loop
    amplifies batched-vs-single rounding to 1e-3..2e-2 in J, so parity tests compare in
    float64 (tests/test_train_throughput.py says what was measured)."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        yield
    finally:
        torch.set_default_dtype(old)


def _state(result) -> dict[str, torch.Tensor]:
    """Every network parameter of a run's result, by ``<agent>/<net>/<name>``."""
    return {
        f"{net}/{k}": v for net, sd in result.algorithm.state_dicts().items() for k, v in sd.items()
    }


def _rows_are_single_runs(env_id: str, algo: str, rows: list, kw: dict) -> list:
    """Train ``rows`` as one stacked group and each row alone; assert that each row is
    bitwise its run alone (curve, counts, every parameter); return the group's results."""
    from switched_marl.training import train, train_rows

    stacked = train_rows(env_id, algo, rows, **kw)
    for row, result in zip(rows, stacked, strict=True):
        own = {**kw, "overrides": {**kw.get("overrides", {}), **row.overrides}}
        alone = train(env_id, algo, seed=row.seed, logger=None, **own)
        assert [c["J"] for c in result.curve] == [c["J"] for c in alone.curve]
        assert result.algorithm.agent_stats() == alone.algorithm.agent_stats()
        a, b = _state(result), _state(alone)
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]), key
    return stacked


@pytest.fixture
def rows_are_single_runs():
    """``rows_are_single_runs(env_id, algo, rows, kw)``: the row-parity check of a
    row-native algorithm (each row of a stacked group is bitwise its run alone)."""
    return _rows_are_single_runs
