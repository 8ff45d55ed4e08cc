"""The benchmark protocol: what presets may set, equal defaults, the leaderboard's block."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest

from switched_marl.algorithms.base import TrainConfig
from switched_marl.algorithms.ddpg import DDPGConfig, IDDPGConfig, SMADDPGConfig
from switched_marl.algorithms.offpolicy import ITD3Config, SMATD3Config, TD3Config
from switched_marl.algorithms.offpolicy.sac_config import ISACConfig, SACConfig, SMASACConfig
from switched_marl.algorithms.presets import default_preset_path, resolve
from switched_marl.catalogue import data_dir

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
CLASSES = {"ddpg": DDPGConfig, "smaddpg": SMADDPGConfig, "iddpg": IDDPGConfig}

# The paper's Table I (Zhou et al. 2023, arXiv 2312.04767, "Best hyperparameters for
# different environments"), typed in from the paper, not read from the presets. IDDPG is
# not in the paper; it takes SMADDPG's column (algorithms/iddpg.toml says so).
_SHARED = {"batch_size": 64, "actor_lr": 1e-4, "critic_lr": 2e-4, "noise": 0.05}
TABLE_I = {
    ("smaddpg", "FO-v0"): {"actor_hidden": (32, 32, 32), "critic_hidden": (32, 32), **_SHARED},
    ("ddpg", "FO-v0"): {"actor_hidden": (256, 256), "critic_hidden": (256, 256), **_SHARED},
    ("smaddpg", "MR-v0"): {"actor_hidden": (256, 256), "critic_hidden": (256, 256), **_SHARED},
    ("ddpg", "MR-v0"): {"actor_hidden": (256, 256, 256), "critic_hidden": (256, 256), **_SHARED},
}
TABLE_I.update({("iddpg", env): TABLE_I[("smaddpg", env)] for env in ("FO-v0", "MR-v0")})
# Algorithms beyond the paper (docs/protocol.md): the Table I column of their DDPG
# counterpart for DDPG's knobs; their own knobs are dataclass defaults from their paper.
COUNTERPART = {"td3": "ddpg", "smatd3": "smaddpg", "itd3": "iddpg"}
BEYOND = {"td3": TD3Config, "smatd3": SMATD3Config, "itd3": ITD3Config}
#: The SAC family: the same rule, without DDPG's exploration noise (SAC has none).
SAC_FAMILY = {"sac": SACConfig, "smasac": SMASACConfig, "isac": ISACConfig}
COUNTERPART.update({"sac": "ddpg", "smasac": "smaddpg", "isac": "iddpg"})
TABLE_I.update(
    {(a, env): TABLE_I[(c, env)] for a, c in COUNTERPART.items() for env in ("FO-v0", "MR-v0")}
)
#: The paper's training budget, and the evaluation cadence (scores only).
PAPER_TRAIN = {"episodes": 1000, "eval_every": 50}
#: The generic defaults (docs/protocol.md): what every algorithm gets on an unnamed card.
GENERIC = {"actor_hidden": (256, 256), "critic_hidden": (256, 256)}
#: Project-wide deviations from the paper: dataclass defaults, the same for every
#: algorithm, each documented once in docs/protocol.md.
DEVIATIONS = ("tau", "normalize_inputs", "value_scale", "value_max")
#: Fields that make the algorithm what it is (not hyperparameters).
IDENTITY = ("agents", "transitions")


def _as_tuple(v):
    return tuple(v) if isinstance(v, list) else v


def preset_violations(path: Path, algo: str) -> list[str]:
    """Every field a `paper` preset sets that is neither a Table I value (of its own
    algorithm and env), a generic default, the paper's budget, nor a project-wide
    deviation set alike in every algorithm's preset."""
    data = tomllib.loads(path.read_text())
    bad = []
    for name, value in data.get("defaults", {}).items():
        if name in DEVIATIONS:
            continue  # checked across the presets below
        if GENERIC.get(name) != _as_tuple(value):
            bad.append(f"{path.name} [defaults] {name} = {value!r}")
    for name, value in data.get("train", {}).items():
        if PAPER_TRAIN.get(name) != value:
            bad.append(f"{path.name} [train] {name} = {value!r}")
    for env_id, table in data.get("envs", {}).items():
        table = dict(table)
        for name, value in table.pop("train", {}).items():
            bad.append(f"{path.name} [envs.{env_id}.train] {name} = {value!r}")
        column = TABLE_I.get((algo, env_id), {})
        for name, value in table.items():
            if column.get(name) != _as_tuple(value):
                bad.append(f"{path.name} [envs.{env_id}] {name} = {value!r} (not Table I)")
    return bad


@pytest.mark.parametrize("algo", sorted(CLASSES) + sorted(BEYOND) + sorted(SAC_FAMILY))
def test_paper_presets_set_only_table_i_values(algo):
    assert preset_violations(default_preset_path(algo), algo) == []


def test_the_checker_catches_what_was_removed(tmp_path):
    """The FO-v0 settings of the old presets: the start box below the optimum's feedback
    jump, value_scale 5 and DDPG's lr and noise decays."""
    old = tmp_path / "ddpg.toml"
    old.write_text(
        '[envs."FO-v0"]\nactor_hidden = [256, 256]\nvalue_scale = 5.0\nnoise = 0.1\n'
        'lr_schedule = "linear"\n[envs."FO-v0".train]\nrandom_x0 = true\nx0_high = [2.1]\n'
    )
    found = " ".join(preset_violations(old, "ddpg"))
    for field in ("value_scale", "noise = 0.1", "lr_schedule", "random_x0", "x0_high"):
        assert field in found
    assert "actor_hidden" not in found


def test_deviations_are_the_same_for_every_algorithm_and_documented():
    docs = (ROOT / "docs" / "protocol.md").read_text()
    for name in DEVIATIONS:
        assert f"`{name}`" in docs, name
        defaults = {
            algo: next(f for f in dataclasses.fields(cls) if f.name == name).default
            for algo, cls in CLASSES.items()
        }
        assert len(set(defaults.values())) == 1, (name, defaults)
        sets = {
            algo: tomllib.loads(default_preset_path(algo).read_text()).get("defaults", {}).get(name)
            for algo in CLASSES
        }
        assert len(set(map(repr, sets.values()))) == 1, (name, sets)


def test_a_card_no_preset_names_gets_the_same_config_for_every_algorithm():
    configs = {}
    for algo, cls in CLASSES.items():
        config, train = resolve(cls, "EX1-v0", default_preset_path(algo))
        values = dataclasses.asdict(config)
        for name in IDENTITY:
            values.pop(name)
        configs[algo] = (values, dataclasses.asdict(train))
        assert (config.actor_hidden, config.critic_hidden) == ((256, 256), (256, 256))
        assert not train.random_x0 and train.x0_high is None, algo  # the card's x0
    assert configs["ddpg"] == configs["smaddpg"] == configs["iddpg"]


def test_algorithms_beyond_the_paper_share_ddpgs_configuration():
    """On every card, a TD3-family config equals its DDPG counterpart's on every field
    but TD3's own (the deviations included); its own fields are the TD3 paper's values."""
    own = {"critics", "policy_delay", "target_noise", "target_noise_clip", "loss_order"}
    ddpg_fields = {f.name for f in dataclasses.fields(DDPGConfig)} - own
    for algo, cls in BEYOND.items():
        for env_id in ("FO-v0", "MR-v0", "EX1-v0"):
            ours, _ = resolve(cls, env_id, default_preset_path(algo))
            theirs, _ = resolve(
                CLASSES[COUNTERPART[algo]], env_id, default_preset_path(COUNTERPART[algo])
            )
            shared = {f.name for f in dataclasses.fields(ours)} & ddpg_fields
            assert {n: getattr(ours, n) for n in shared} == {
                n: getattr(theirs, n) for n in shared
            }, (algo, env_id)
            assert (ours.critics, ours.policy_delay) == (2, 2)
            assert (ours.target_noise, ours.target_noise_clip) == (0.2, 0.5)
            assert (ours.loss_order, theirs.loss_order) == ("critic_first", "joint")


def test_the_sac_family_shares_ddpgs_configuration_but_the_noise():
    """On every card, a SAC-family config equals its DDPG counterpart's on every field
    DDPG has but the exploration noise (0: SAC's policy explores); its own fields are SAC
    v2's values as TorchRL's sota-implementations set them."""
    ddpg_fields = {f.name for f in dataclasses.fields(DDPGConfig)}
    noise = {"noise", "noise_schedule", "noise_final"}
    for algo, cls in SAC_FAMILY.items():
        for env_id in ("FO-v0", "MR-v0", "EX1-v0"):
            ours, our_train = resolve(cls, env_id, default_preset_path(algo))
            theirs, their_train = resolve(
                CLASSES[COUNTERPART[algo]], env_id, default_preset_path(COUNTERPART[algo])
            )
            own = {"critics", "loss_order"}  # SAC v2's twin critics; its losses on one state
            shared = {f.name for f in dataclasses.fields(ours)} & ddpg_fields - noise - own
            assert {n: getattr(ours, n) for n in shared} == {
                n: getattr(theirs, n) for n in shared
            }, (algo, env_id)
            assert dataclasses.asdict(our_train) == dataclasses.asdict(their_train)
            assert (ours.noise, ours.critics, ours.policy_delay) == (0.0, 2, 1)
            assert ours.loss_order == theirs.loss_order == "joint"
            assert (ours.alpha_init, ours.alpha_lr, ours.fixed_alpha) == (1.0, 3e-4, False)
            assert (ours.target_entropy, ours.policy_scale_min) == (-1.0, 0.1)


def test_paper_track_trains_from_the_cards_x0_for_every_algorithm():
    for algo, cls in CLASSES.items():
        for env_id in ("FO-v0", "MR-v0"):
            config, train = resolve(cls, env_id, default_preset_path(algo))
            assert not train.random_x0 and train.x0_low is None and train.x0_high is None
            assert config.value_scale == 0.0 and config.lr_schedule == "constant"
            assert config.noise_schedule == "constant" and config.bootstrap == "own"


def test_tuned_presets_hold_only_study_outputs():
    """Every tuned env table: knobs of the algorithm's search space and the study's
    provenance; the same budget for every algorithm on one env."""
    pytest.importorskip("optuna")
    from switched_marl.tune.preset import PROVENANCE_KEYS
    from switched_marl.tune.space import load_search_space, search_space_path

    budgets: dict[str, set[str]] = {}
    for algo in CLASSES:
        path = data_dir("algorithms") / "tuned" / f"{algo}.toml"
        data = tomllib.loads(path.read_text())
        assert data.get("track") == "tuned" and set(data) <= {"track", "envs"}, path
        space = set(load_search_space(search_space_path(algo)).names())
        for env_id, table in data.get("envs", {}).items():
            table = dict(table)
            prov = table.pop("provenance")
            assert set(PROVENANCE_KEYS) <= set(prov), (path, env_id)
            assert set(table.pop("train", {})) | set(table) <= space, (path, env_id)
            budgets.setdefault(env_id, set()).add(repr(sorted(prov["budget"].items())))
    assert all(len(b) == 1 for b in budgets.values()), budgets


def test_train_config_has_the_fields_the_tuned_track_sets():
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    assert {"random_x0", "episodes", "eval_every"} <= names


# ---- the leaderboard's protocol block ----------------------------------------------------
def _records(suite_name, *, cpus=("cpu A",), stale=False):
    from types import SimpleNamespace

    from switched_marl.bench.suite import load_suite

    specs = load_suite(suite_name, algorithms=lambda name: None).runs()
    machine = {"torch": "2.13.0+cpu", "python": "3.11.7"}
    return [
        SimpleNamespace(
            suite=s.suite,
            env_id=s.env_id,
            algo=s.algo,
            seed=s.seed,
            config_hash="old" if stale else s.config_hash,
            config=s.config(),
            machine={**machine, "cpu": cpus[i % len(cpus)]},
            extra={"kind": "model-based"} if s.algo in ("zero", "lqr", "mpc") else {},
        )
        for i, s in enumerate(specs)
    ]


def test_protocol_block_names_track_seeds_budget_cpu_and_j_star():
    from switched_marl.bench.protocol import protocol_block

    lines = protocol_block(_records("paper"), "paper")
    text = "\n".join(lines)
    assert "track paper" in text and "evaluation seeds: 0-9" in text
    assert "ddpg on every env (2): paper preset" in text and "1000 episodes" in text
    assert "J* source: FO-v0: J* = 6.59" in text and "CPU: cpu A (60 runs)" in text
    assert "torch 2.13.0+cpu" in text and "WARNING" not in text
    two = "\n".join(protocol_block(_records("paper", cpus=("cpu A", "cpu B")), "paper"))
    assert "WARNING: runs came from 2 CPU models" in two
    stale = "\n".join(protocol_block(_records("paper", stale=True), "paper"))
    assert "WARNING: 60 of 60 runs were made under another configuration" in stale
    assert "not paper-track runs" in stale


def test_protocol_block_of_the_catalogue_names_each_preset_once_and_the_model_based_apart():
    """Model-based rows are recognised by their runs' stored kind, as the leaderboard's
    block is (no algorithm is imported)."""
    from switched_marl.algorithms.base import MODEL_BASED
    from switched_marl.bench.protocol import MB, protocol_block

    assert MB == MODEL_BASED

    lines = protocol_block(_records("catalogue"), "catalogue")
    presets = [line for line in lines if line.startswith("preset: ")]
    assert "protocol: track catalogue (docs/protocol.md)" in lines  # model-based: no track
    assert len(presets) == 14  # one line per algorithm: the same preset on all 14 cards
    assert (
        "preset: sac on every env (14): catalogue preset (one for every card, no tuning)" in lines
    )
    assert "preset: lqr on every env (14): model-based reference (knows the dynamics" in (
        "\n".join(lines)
    )


def _tuned_suite(tmp_path, files):
    """A suite of FO-v0 and MR-v0 x the three algorithms, each with its preset ``files[algo]``."""
    suite = tmp_path / "t.toml"
    body = 'name = "t"\ndescription = "d"\nenvs = ["FO-v0", "MR-v0"]\n'
    body += 'algorithms = ["ddpg", "smaddpg", "iddpg"]\nseeds = 2\nepisodes = 5\neval_every = 5\n'
    for algo, path in files.items():
        body += f'[algorithm.{algo}]\npreset = "{path}"\n'
    suite.write_text(body)
    return suite


def test_protocol_block_of_the_tuned_track_prints_each_budget(tmp_path, monkeypatch):
    pytest.importorskip("optuna")
    from switched_marl.bench.protocol import protocol_block
    from switched_marl.tune.preset import write_tuned_preset

    def prov(trials):
        budget = {"trials": trials, "seeds_per_trial": 3, "episodes_per_trial": 300}
        return {"study": f"s{trials}", "trials_run": trials, "best_value": 0.9, "budget": budget}

    files = {}
    for algo, trials in (("ddpg", 40), ("smaddpg", 40), ("iddpg", 30)):
        files[algo] = tmp_path / f"{algo}.toml"
        for env_id in ("FO-v0", "MR-v0"):
            write_tuned_preset(files[algo], algo, env_id, {"noise": 0.1}, {}, prov(trials))
    suite = _tuned_suite(tmp_path, files)
    text = "\n".join(protocol_block(_records(str(suite)), str(suite)))
    assert "track tuned" in text
    assert "smaddpg on every env (2): study s40, 40 of 40 trials run" in text
    assert "40 trials x 3 seeds x 300 episodes, tuning seeds" in text
    assert "WARNING: the algorithms' tuning budgets differ on FO-v0, MR-v0" in text


def test_bench_refuses_an_unfinished_or_unequal_tuned_comparison(tmp_path, capsys):
    """A tuned-track bench whose studies are unfinished, or whose algorithms had different
    tuning budgets, is refused before anything trains (one line per problem, naming the
    preset file, field and value), unless --allow-unfinished-tuning is given."""
    pytest.importorskip("optuna")
    from switched_marl.cli import main
    from switched_marl.tune.preset import write_tuned_preset

    def prov(trials, run):
        budget = {"trials": trials, "seeds_per_trial": 3, "episodes_per_trial": 300}
        return {
            "study": f"s{trials}",
            "trials_run": run,
            "complete": run == trials,
            "best_value": 0.9,
            "budget": budget,
        }

    files = {}
    for algo, (trials, run) in (("ddpg", (20, 20)), ("smaddpg", (20, 7)), ("iddpg", (30, 30))):
        files[algo] = tmp_path / f"{algo}.toml"
        write_tuned_preset(files[algo], algo, "FO-v0", {"noise": 0.1}, {}, prov(20, 20))
        write_tuned_preset(files[algo], algo, "MR-v0", {"noise": 0.1}, {}, prov(trials, run))
    suite = _tuned_suite(tmp_path, files)
    store = tmp_path / "bench.sqlite"
    args = ["bench", "--suite", str(suite), "--store", str(store), "--dry-run"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"{files['smaddpg']}: envs.MR-v0.provenance.complete = false (7 of 20" in err
    assert "envs.MR-v0: the algorithms' tuning budgets differ (ddpg: 20 trials" in err
    assert "iddpg: 30 trials x 3 seeds x 300 episodes" in err and "FO-v0" not in err
    assert not store.exists()
    assert main([*args, "--envs", "FO-v0"]) == 0  # FO-v0's studies are finished and equal
    assert "6 to do" in capsys.readouterr().out
    assert main([*args, "--allow-unfinished-tuning"]) == 0
    assert "12 to do" in capsys.readouterr().out
    # the runs of a finished study may start while another algorithm's study goes on, but
    # only when the budgets are equal: here iddpg's differs, so MR-v0 stays refused
    assert main([*args, "--envs", "MR-v0", "--algos", "ddpg"]) == 2
    err = capsys.readouterr().err
    assert "budgets differ" in err and "complete = false" not in err
    write_tuned_preset(files["iddpg"], "iddpg", "MR-v0", {"noise": 0.1}, {}, prov(20, 20))
    assert main([*args, "--envs", "MR-v0", "--algos", "ddpg", "iddpg"]) == 0
    assert "4 to do" in capsys.readouterr().out
    assert main([*args, "--envs", "MR-v0", "--algos", "ddpg", "smaddpg"]) == 2
    err = capsys.readouterr().err
    assert f"{files['smaddpg']}: envs.MR-v0.provenance.complete = false (7 of 20" in err


def test_every_leaderboard_format_carries_the_protocol_block():
    from switched_marl.bench.leaderboard import Leaderboard
    from switched_marl.bench.render import render

    board = Leaderboard(None, [], [], [], [], protocol=["protocol: track paper"])
    for fmt in ("md", "csv", "latex", "table"):
        assert "protocol: track paper" in render(board, fmt), fmt


def test_protocol_block_without_a_suite_names_no_track():
    from switched_marl.bench.protocol import protocol_block

    text = "\n".join(protocol_block(_records("paper"), None))
    assert "track unknown" in text and "preset:" not in text and "CPU: cpu A" in text


def test_protocol_block_of_a_suite_given_by_path_names_its_track(tmp_path, monkeypatch):
    """A suite file outside the suites folder, with a card given by path (issue 21's new
    card): the leaderboard's protocol names the track of its presets, not "unknown"."""
    from switched_marl.bench.protocol import protocol_block
    from switched_marl.bench.suite import load_suite

    monkeypatch.chdir(
        Path(__file__).resolve().parents[1]
    )  # the suite names its card relative to the repository root
    path = tmp_path / "new_card.toml"
    path.write_text(
        'name = "new_card"\ndescription = "the new card"\nenvs = ["tests/cards/NEW-v0.toml"]\nalgorithms = ["ddpg"]\n'
        "seeds = 2\nepisodes = 3\neval_every = 1\n"
    )
    suite = load_suite(str(path), algorithms=lambda name: None)
    records = _records(str(path))
    text = "\n".join(protocol_block(records, suite))
    assert "protocol: track paper" in text, text
    assert "unknown" not in "\n".join(protocol_block(records, str(path)))
