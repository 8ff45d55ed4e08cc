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
