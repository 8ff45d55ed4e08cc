"""Benchmarks: suites, the local runner, the SQLite results store, leaderboards, plots.

Data flows one way: suite file -> :class:`~switched_marl.bench.spec.RunSpec` per run ->
executor (:func:`switched_marl.bench.execute.execute_run`, the only module that knows the
algorithms package) -> :class:`~switched_marl.bench.spec.RunOutcome` -> results store ->
leaderboard, export and plots. The command line is :mod:`switched_marl.bench.cli`.
"""

from switched_marl.bench.spec import RunOutcome, RunSpec
from switched_marl.bench.store import ResultsStore
from switched_marl.bench.suite import Suite, SuiteError, load_suite

__all__ = ["ResultsStore", "RunOutcome", "RunSpec", "Suite", "SuiteError", "load_suite"]
