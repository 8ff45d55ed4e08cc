"""Every registered algorithm and the example plug-in, through ``train`` on FO-v0, MR-v0 and
a three-region card, and through ``bench`` (2 seeds: the stacked path where an algorithm
has one) on the three-region card (tiny networks, one episode: a smoke test)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from switched_marl.algorithms import registry
from switched_marl.algorithms.baselines.run import is_model_based, run_model_based
from switched_marl.bench.runner import run_specs
from switched_marl.bench.store import ResultsStore
from switched_marl.bench.suite import load_suite
from switched_marl.training import train

# every algorithm x three cards: minutes, so outside the fast subset
pytestmark = [pytest.mark.filterwarnings("ignore::UserWarning"), pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
TRI = str(ROOT / "tests" / "cards" / "TRI-v0.toml")
ENVS = ["FO-v0", "MR-v0", TRI]
EXAMPLE = "random_plugin:RandomPolicy"
#: every registered name (built-ins and installed plug-ins) and the example by module path
ALGOS = [*registry.algorithm_names(), EXAMPLE]
TINY = {"actor_hidden": [8, 8], "critic_hidden": [8, 8], "batch_size": 8}


def overrides(algo: str) -> dict:
    """Tiny networks for the actor-critics; the example's own defaults."""
    fields = {f for f in registry.get_config_class(algo).__dataclass_fields__}
    return {k: v for k, v in {**TINY, "frames_per_batch": 50}.items() if k in fields}


@pytest.fixture(autouse=True)
def example_importable(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "examples" / "random_plugin"))
    path = os.environ.get("PYTHONPATH", "")
    example = str(ROOT / "examples" / "random_plugin")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (example, path) if p))
    # the example by module path is a plug-in the user names (as `--plugin` does)
    monkeypatch.setenv(registry.PLUGINS_VARIABLE, EXAMPLE)


@pytest.mark.parametrize("env_id", ENVS, ids=["FO", "MR", "TRI"])
@pytest.mark.parametrize("algo", ALGOS)
def test_train(algo, env_id):
    # as `switched-marl train` does: a model-based reference runs one evaluation episode
    if is_model_based(algo):
        result = run_model_based(env_id, algo, seed=0, overrides=overrides(algo))
    else:
        result = train(
            env_id,
            algo,
            seed=0,
            overrides=overrides(algo),
            train_overrides={"episodes": 1, "eval_every": 0},
            logger=None,
        )
    assert result.summary["status"] == "completed", result.summary["message"]
    assert result.summary["final"]["J"] > 0


def test_bench(tmp_path):
    """One suite of every algorithm x the three-region card x 2 seeds through the runner
    (the stacked path where an algorithm has one), stored."""
    lines = [
        'name = "smoke"',
        'description = "every algorithm, tiny"',
        f"envs = [{TRI!r}]".replace("'", '"'),
        f"algorithms = {ALGOS!r}".replace("'", '"'),
        "seeds = 2",
        "episodes = 1",
        "eval_every = 0",
    ]
    for algo in ALGOS:
        inline = ", ".join(f"{k} = {v!r}".replace("'", '"') for k, v in overrides(algo).items())
        lines += [f'[algorithm."{algo}"]', f"overrides = {{ {inline} }}"]
    suite_file = tmp_path / "smoke.toml"
    suite_file.write_text("\n".join(lines) + "\n")
    store = ResultsStore(tmp_path / "bench.sqlite")
    run_specs(
        load_suite(suite_file).runs(), store, workers=2, progress=False, fresh_process_per_run=False
    )
    runs = store.runs("smoke", with_curves=False)
    assert len(runs) == len(ALGOS) * 2
    assert {r.status for r in runs} == {"ok"}, [
        (r.algo, r.env_id, r.message) for r in runs if r.status != "ok"
    ]
