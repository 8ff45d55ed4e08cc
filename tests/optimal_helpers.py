"""Shared by the optimum tests: the enumeration of every mode sequence of a tiny system."""

from __future__ import annotations

import itertools

import numpy as np

from switched_marl.optimal.qp import SequenceQP


def brute_force(system) -> dict:
    """Every feasible mode sequence of ``system`` (step 0's mode fixed by x0, keyed by the
    tail of modes 1..N-1) and its QP optimum."""
    qp = SequenceQP(system)
    q0 = int(system.region_of(np.asarray([system.x0]))[0])
    out = {}
    for tail in itertools.product(range(len(system.regions)), repeat=system.horizon - 1):
        res = qp.solve(np.array((q0, *tail)))
        if res.ok:
            out[tail] = res
    return out
