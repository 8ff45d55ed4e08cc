"""The marl-eval export against marl-eval's documented raw-data schema (issue 23).

marl-eval itself (id-marl-eval 0.0.4, the latest release) cannot be a test dependency: it
pins ``pandas==1.4.4``, which has no wheel for Python >= 3.11 and fails to build, and it
requires ``neptune``. So the schema its ``data_process_pipeline`` and
``create_matrices_for_rliable`` rely on is checked here, and marl-eval's own pipeline runs
too where it is importable (``test_marl_evals_own_pipeline``).
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from switched_marl.bench.export import marl_eval_data
from switched_marl.bench.store import RunRecord
from switched_marl.catalogue import load_system


class _Store:
    """What the export reads of a results store: ``runs(suite)``."""

    def __init__(self, runs: list[RunRecord]) -> None:
        self._runs = runs

    def runs(self, suite: str | None = None) -> list[RunRecord]:
        return list(self._runs)


def _run(i: int, env_id: str, algo: str, seed: int, curve: list, final: float) -> RunRecord:
    return RunRecord(
        id=i, suite="s", env_id=env_id, algo=algo, seed=seed, config_hash="h", config={},
        status="ok", reason="", message="", final_J=final, wall_time_s=1.0, episodes=20,
        agent_stats={}, extra={}, package_version="0", env_version=0, env_card_hash="c",
        git_commit=None, machine={}, finished_at=float(i), curve=curve,
    )  # fmt: skip


def _store() -> _Store:
    runs, i = [], 0
    for env_id in ("FO-v0", "MR-v0"):
        j_star = float(load_system(env_id).reference["J_star"])
        for algo in ("smaddpg", "ddpg"):
            for seed in (0, 1):
                i += 1
                curve = [(0, 3 * j_star), (10, 2 * j_star), (20, 1.5 * j_star)]
                if i == 2:  # a diverged evaluation: that step is left out for every run
                    curve[1] = (10, math.inf)
                if i == 3:  # an extra evaluation point that the others lack
                    curve.append((15, 1.7 * j_star))
                runs.append(_run(i, env_id, algo, seed, curve, (1.1 + 0.01 * i) * j_star))
    return _Store(runs)


def check_marl_eval_schema(data: dict[str, Any]) -> None:
    """The invariants of marl-eval's raw-data layout that its pipeline relies on."""
    (env,) = data.values()
    step_names, metrics = None, None
    for algos in env.values():
        for algo, runs in algos.items():
            assert "," not in algo
            for run_name, steps in runs.items():
                assert run_name.startswith("run_")
                # every run has the first run's steps (marl-eval indexes by those), and
                # absolute_metrics last
                names = list(steps)
                assert names[-1] == "absolute_metrics"
                step_names = step_names or names
                assert names == step_names
                counts = [steps[n]["step_count"] for n in names[:-1]]
                assert counts == sorted(counts) and all(isinstance(c, int) for c in counts)
                # the same metrics in every step, absolute_metrics included
                for name in names:
                    keys = set(steps[name]) - {"step_count"}
                    metrics = metrics or keys
                    assert keys == metrics, (run_name, name)
                    for key in keys:
                        values = steps[name][key]
                        assert isinstance(values, list) and values
                        assert all(math.isfinite(v) for v in values)
    # only higher-is-better metrics: no cost
    assert metrics <= {"return", "normalized_score"}


def test_export_follows_the_marl_eval_schema() -> None:
    data = marl_eval_data(_store())
    check_marl_eval_schema(data)
    run = data["switched_marl"]["FO-v0"]["smaddpg"]["run_0"]
    # steps 0 and 20 are common to every run; 10 (diverged once) and 15 (once) are not
    assert [run[f"step_{k}"]["step_count"] for k in range(2)] == [0, 20]
    j_star = float(load_system("FO-v0").reference["J_star"])
    assert run["absolute_metrics"]["return"] == [-1.11 * j_star]
    assert run["step_1"]["return"] == [-1.5 * j_star]
    assert 0.0 < run["absolute_metrics"]["normalized_score"][0] < 1.0


def test_normalized_score_is_exported_for_every_task_or_none() -> None:
    store = _store()
    refs = {"MR-v0": {"status": "pending", "J_zero": 1.0}}  # MR-v0 without a usable J*
    data = marl_eval_data(store, references=refs)
    check_marl_eval_schema(data)
    run = data["switched_marl"]["FO-v0"]["smaddpg"]["run_0"]
    assert "normalized_score" not in run["absolute_metrics"]


def test_algorithm_names_with_commas_are_refused() -> None:
    bad = _Store([_run(1, "FO-v0", "a,b", 0, [(0, 9.0)], 8.0)])
    with pytest.raises(ValueError, match="commas.*'a,b'"):
        marl_eval_data(bad)


def test_marl_evals_own_pipeline() -> None:
    utils = pytest.importorskip("marl_eval.utils.data_processing_utils")
    data = marl_eval_data(_store())
    processed = utils.data_process_pipeline(raw_data=data, metrics_to_normalize=[])
    matrices, curves = utils.create_matrices_for_rliable(
        data_dictionary=processed, environment_name="switched_marl", metrics_to_normalize=[]
    )
    assert set(matrices) == {"mean_return", "mean_normalized_score"}
    assert matrices["mean_return"]["smaddpg"].shape == (2, 2)  # runs x tasks
