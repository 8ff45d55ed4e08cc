"""Algorithms: the DDPG family on the row-native core, presets, evaluation, runner, CLI.

Budgets are tiny (a few episodes of FO-v0) so the file runs in well under a minute.
"""

from __future__ import annotations

import json
import math

import pytest
import torch

from switched_marl.algorithms import get_algorithm
from switched_marl.algorithms.cli import main as cli_main
from switched_marl.algorithms.ddpg import (
    DDPG,
    IDDPG,
    SMADDPG,
    DDPGConfig,
    IDDPGConfig,
    SMADDPGConfig,
)
from switched_marl.algorithms.evaluation import evaluate
from switched_marl.algorithms.offpolicy.transitions import (
    Steps,
    TransitionBuilder,
    _transitions,
)
from switched_marl.algorithms.presets import PresetError, default_preset_path, resolve
from switched_marl.catalogue import load_system
from switched_marl.training.api import train
from switched_marl.training.outputs import make_logger

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

TINY = {"episodes": 2, "eval_every": 1}


# ---- registry and presets -------------------------------------------------------------
def test_registry_finds_builtins_and_module_paths():
    assert get_algorithm("smaddpg") is SMADDPG
    assert get_algorithm("DDPG") is DDPG
    assert get_algorithm("switched_marl.algorithms.ddpg:IDDPG") is IDDPG
    with pytest.raises(KeyError, match="did you mean smaddpg"):
        get_algorithm("smadpg")


def test_presets_hold_table_i():
    smaddpg_fo, train_cfg = resolve(SMADDPGConfig, "FO-v0", default_preset_path("smaddpg"))
    assert smaddpg_fo.actor_hidden == (32, 32, 32) and smaddpg_fo.critic_hidden == (32, 32)
    assert (smaddpg_fo.batch_size, smaddpg_fo.actor_lr, smaddpg_fo.critic_lr) == (64, 1e-4, 2e-4)
    assert train_cfg.episodes == 1000
    ddpg_mr, _ = resolve(DDPGConfig, "MR-v0", default_preset_path("ddpg"))
    assert ddpg_mr.actor_hidden == (256, 256, 256) and ddpg_mr.critic_hidden == (256, 256)
    assert ddpg_mr.agents == "single"
    iddpg, _ = resolve(IDDPGConfig, "MR-v0", default_preset_path("iddpg"))
    assert iddpg.transitions == "own_turn" and iddpg.agents == "per_region"


@pytest.mark.slow
def test_training_start_box_replaces_the_cards_for_training_only(monkeypatch):
    """x0_low / x0_high: every training episode starts inside the box, the algorithm sees
    the box (its input maps follow it), evaluation still starts at the card's x0."""
    from switched_marl.envs.torchrl_env import SwitchedTorchEnv

    starts: list[torch.Tensor] = []
    reset = SwitchedTorchEnv._reset

    def spy(self, tensordict=None, **kwargs):
        out = reset(self, tensordict, **kwargs)
        starts.append(out["state"].reshape(-1).clone())
        return out

    monkeypatch.setattr(SwitchedTorchEnv, "_reset", spy)
    box = {"random_x0": True, "x0_low": [1.5], "x0_high": [1.75]}
    over = {"batch_size": 16, "actor_hidden": [16], "critic_hidden": [16]}
    run = train("FO-v0", "ddpg", seed=0, overrides=over, train_overrides={**TINY, **box})
    x = torch.cat(starts)
    assert len(starts) >= 2 and bool(((x >= 1.5) & (x <= 1.75)).all()), x
    low, high = run.algorithm.system.x0_distribution
    assert (low.tolist(), high.tolist()) == ([1.5], [1.75])
    assert load_system("FO-v0").x0_distribution[1].tolist() == [3.0]  # the card is untouched
    assert run.algorithm.obs_loc[0].item() == pytest.approx(1.625)
    # evaluation from the card's x0: the final J is the card system's evaluation
    card_eval = evaluate(load_system("FO-v0"), run.algorithm, 1e6)
    assert run.summary["final"]["J"] == card_eval.J
    # only the given corner changes
    _, cfg = resolve(
        DDPGConfig, "FO-v0", None, train_overrides={"random_x0": True, "x0_high": [2.0]}
    )
    low, high = cfg.training_system(load_system("FO-v0")).x0_distribution
    assert (low.tolist(), high.tolist()) == ([0.0], [2.0])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[defaults]\nbatchsize = 32\n", r"bad\.toml.*'batchsize' = 32"),
        ('[envs."FO-v0"]\nactor_hidden = "big"\n', r"bad\.toml.*'actor_hidden' = 'big'"),
        ('[envs."FO-v0".train]\nepisodez = 3\n', r"bad\.toml.*'episodez' = 3"),
        ("[optimizer]\nlr = 1\n", r"bad\.toml.*'optimizer'"),
        ('[defaults]\nagents = "every"\n', r"bad\.toml.*agents must be one of"),
        # the training-start box (TrainConfig.x0_low / x0_high)
        (
            '[envs."FO-v0".train]\nx0_high = [2.0]\n',
            r"bad\.toml.*x0_high = \[2\.0\] needs random_x0",
        ),
        (
            '[envs."FO-v0".train]\nrandom_x0 = true\nx0_high = [2.0, 1.0]\n',
            r"bad\.toml.*x0_high must have 1 entries",
        ),
        (
            '[envs."FO-v0".train]\nrandom_x0 = true\nx0_low = [2.5]\nx0_high = [2.0]\n',
            r"bad\.toml.*must be below",
        ),
        (
            '[envs."FO-v0".train]\nrandom_x0 = true\nx0_high = [30.0]\n',
            r"bad\.toml.*inside the card's domain",
        ),
        (
            '[envs."FO-v0".train]\nrandom_x0 = true\nx0_low = [nan]\n',
            r"bad\.toml.*x0_low must be a list of finite",
        ),
        (
            '[envs."FO-v0".train]\nrandom_x0 = true\nx0_low = "low"\n',
            r"bad\.toml.*x0_low must be a list of finite",
        ),
    ],
)
def test_preset_rejects_unknown_or_bad_fields(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(PresetError, match=match):
        resolve(SMADDPGConfig, "FO-v0", path)


def test_restated_defaults_finds_entries_that_only_repeat_the_dataclass(tmp_path):
    from switched_marl.algorithms.presets import restated_defaults

    path = tmp_path / "p.toml"
    path.write_text(
        "[defaults]\nbatch_size = 64\nnoise = 0.1\n[train]\neval_every = 50\n"
        '[envs."FO-v0"]\nactor_hidden = [32, 32, 32]\nnoise = 0.05\n'
        '[envs."MR-v0"]\nactor_hidden = [64]\n'
    )
    # noise = 0.05 in FO-v0 undoes [defaults]' 0.1: a difference, not a restatement
    assert restated_defaults(path, SMADDPGConfig) == [
        "[defaults] batch_size",
        "[train] eval_every",
        "[envs.'FO-v0'] actor_hidden",
    ]


# ---- transitions and targets ------------------------------------------------------------
def _steps(active, rewards, done_last=True):
    t = len(active)
    obs = torch.arange(t, dtype=torch.float32).reshape(1, t, 1).repeat(1, 1, 2)
    done = torch.zeros(1, t, dtype=torch.bool)
    done[0, -1] = done_last
    return Steps(
        observation=obs,
        action=torch.zeros(1, t, 1),
        active=torch.tensor([active]),
        reward=torch.tensor([rewards], dtype=torch.float32),
        next_observation=obs + 1,
        next_region=torch.tensor([[*active[1:], active[-1]]]),
        done=done,
    )


def test_own_turn_transitions_accrue_until_the_next_turn():
    builder = TransitionBuilder(2, "own_turn", gamma=1.0)
    # Turns: R1 at 0, 1, 3; R2 at 2, 4; horizon after step 4.
    out = builder(_steps([0, 0, 1, 0, 1], [1.0, 2.0, 4.0, 8.0, 16.0]))
    r1, r2 = out
    assert r1["observation"][:, 0].tolist() == [0.0, 1.0, 3.0]
    assert r1["next", "observation"][:, 0].tolist() == [1.0, 3.0, 5.0]
    assert r1["next", "reward"].squeeze(-1).tolist() == [1.0, 6.0, 24.0]
    assert r1["next", "terminated"].squeeze(-1).tolist() == [False, False, True]
    assert r2["next", "reward"].squeeze(-1).tolist() == [12.0, 16.0]
    assert r2["next", "terminated"].squeeze(-1).tolist() == [False, True]


def test_own_turn_discounts_by_the_turn_length():
    builder = TransitionBuilder(2, "own_turn", gamma=0.5)
    r1, _ = builder(_steps([0, 1, 1, 0], [1.0, 1.0, 1.0, 1.0]))
    assert r1["next", "reward"].squeeze(-1).tolist() == [1.75, 1.0]
    assert r1["next", "discount"].squeeze(-1).tolist() == [0.125, 0.5]


def test_step_transitions_go_to_the_acting_region():
    r1, r2 = TransitionBuilder(2, "step", gamma=1.0)(_steps([0, 1, 0], [1.0, 2.0, 3.0]))
    assert r1["next", "reward"].squeeze(-1).tolist() == [1.0, 3.0]
    assert r2["next", "reward"].squeeze(-1).tolist() == [2.0]
    (single,) = TransitionBuilder(1, "step", gamma=1.0)(_steps([0, 1, 0], [1.0, 2.0, 3.0]))
    assert single.shape[0] == 3


@pytest.mark.parametrize("value_max", [0.0, math.inf])
@pytest.mark.parametrize("bootstrap", ["own", "next_region"])
def test_finite_horizon_target(bootstrap, value_max):
    system = load_system("FO-v0")
    torch.manual_seed(0)
    algo = SMADDPG(system, SMADDPGConfig(bootstrap=bootstrap, value_max=value_max))
    n = 4
    next_obs = torch.tensor([[1.5, 0.3], [0.5, 0.4], [0.5, 0.99], [2.0, 1.0]])
    td = _transitions(
        torch.zeros(n, 2),
        torch.zeros(n, 1),
        torch.tensor([-1.0, -2.0, -3.0, -4.0]),
        next_obs,
        torch.tensor([False, False, False, True]),
        torch.ones(n),
        torch.tensor([0, 1, 1, 0]),
    )
    nxt = td["next"]
    batch = {
        "next_obs": nxt["observation"][None],
        "reward": nxt["reward"][None],
        "live": (nxt["discount"] * (~nxt["terminated"]).float())[None],
        "region": nxt["region"].reshape(1, -1, 1).float(),
    }
    y = algo.target(torch.zeros(1, dtype=torch.int64), batch)[0].squeeze(-1)

    def q(agent, obs):
        # At construction the targets equal the online networks.
        index = torch.tensor([agent])
        actor = [p[index] for p in algo.actor]
        critic = [p[index] for p in algo.critics[0]]
        scale = algo.value_scale[index]
        return algo.critic_forward(critic, scale, obs[None], algo.actor_forward(actor, obs[None]))[
            0
        ].squeeze(-1)

    owners = [0, 0, 0, 0] if bootstrap == "own" else [0, 1, 1, 0]
    for k in range(3):
        value = q(owners[k], next_obs[k : k + 1])[0].clamp(max=value_max)
        expected = td["next", "reward"][k, 0] + value
        assert y[k].item() == pytest.approx(expected.item(), rel=1e-5)
    assert y[3].item() == -4.0  # the horizon: no bootstrap


# ---- training runs -----------------------------------------------------------------------
@pytest.mark.slow
def test_smaddpg_learns_on_fo():
    """A few hundred paper-regime updates clearly improve J over the initial policy.

    The control run (learning rates 0, same budget and seed) shows that the check can
    fail: without learning J stays where it started.
    """
    budget = {"episodes": 6, "eval_every": 0}
    result = train("FO-v0", "smaddpg", seed=0, train_overrides=budget)
    j0, j_final = result.curve[0]["J"], result.curve[-1]["J"]
    assert result.summary["status"] == "completed"
    assert result.summary["updates"] >= 400
    assert j_final < 0.8 * j0, (j0, j_final)
    frozen = train(
        "FO-v0",
        "smaddpg",
        seed=0,
        train_overrides=budget,
        overrides={"actor_lr": 0.0, "critic_lr": 0.0},
    )
    assert frozen.curve[-1]["J"] == pytest.approx(frozen.curve[0]["J"])
    assert not frozen.curve[-1]["J"] < 0.8 * frozen.curve[0]["J"]


@pytest.mark.slow
def test_batched_env_copies():
    """num_envs copies: episodes and steps are counted per copy."""
    result = train(
        "FO-v0",
        "smaddpg",
        seed=0,
        train_overrides={"episodes": 4, "eval_every": 2, "num_envs": 4},
        overrides={"frames_per_batch": 100, "updates_per_step": 0.5},
    )
    s = result.summary
    assert s["status"] == "completed"
    assert (s["episodes"], s["env_steps"]) == (4, 400)
    assert sum(a["turns"] for a in s["agents"].values()) == 400
    assert s["updates"] == 200
    assert [row["episode"] for row in result.curve] == [0, 4]


@pytest.mark.slow
def test_same_seed_same_run():
    runs = [
        train("FO-v0", "iddpg", seed=3, train_overrides=TINY, overrides={"batch_size": 16})
        for _ in range(2)
    ]
    assert [r["J"] for r in runs[0].curve] == [r["J"] for r in runs[1].curve]
    a, b = (r.algorithm.state_dicts() for r in runs)
    assert a.keys() == b.keys()
    for key in a:
        for name in a[key]:
            assert torch.equal(a[key][name], b[key][name]), (key, name)
    other = train("FO-v0", "iddpg", seed=4, train_overrides=TINY, overrides={"batch_size": 16})
    assert other.curve[-1]["J"] != runs[0].curve[-1]["J"]


@pytest.mark.slow
def test_agent_that_never_acts_is_reported_not_updated():
    """FO from x0 = 2 with u = +10 never leaves R1: R2 gets no transitions, no updates."""
    system = load_system("FO-v0")
    torch.manual_seed(0)
    algo = SMADDPG(system, SMADDPGConfig(noise=0.0, actor_lr=0.0, batch_size=16))
    with torch.no_grad():  # R1's actor (learner 0): u = tanh(10) of the bound, whatever x
        algo.actor[-2][0].zero_()
        algo.actor[-1][0].fill_(10.0)
    result = train("FO-v0", "smaddpg", seed=0, train_overrides=TINY, algorithm=algo)
    stats = result.summary["agents"]
    assert result.summary["status"] == "completed"
    assert stats["R2"] == {"turns": 0, "transitions": 0, "updates": 0, "skipped_updates": 0}
    assert stats["R1"]["turns"] == 200 and stats["R1"]["updates"] > 0
    assert stats["R1"]["skipped_updates"] == 15  # before the buffer held a batch
    assert result.summary["final"]["modes"] == ["R1"]


@pytest.mark.slow
def test_pettingzoo_backend_gives_the_same_run():
    # From the card's x0: the FO preset trains from random starts, which the two backends
    # draw from different generators.
    train_cfg = {**TINY, "random_x0": False}
    kw = {"seed": 1, "train_overrides": train_cfg, "overrides": {"batch_size": 16}}
    native = train("FO-v0", "smaddpg", backend="native", **kw)
    pz = train("FO-v0", "smaddpg", backend="pettingzoo", **kw)
    assert pz.summary["backend"] == "pettingzoo"
    assert pz.summary["agents"] == native.summary["agents"]
    for a, b in zip(native.curve, pz.curve, strict=True):
        assert a["J"] == pytest.approx(b["J"], rel=1e-4)


def test_ddpg_is_one_agent_and_episode_regime_works():
    result = train(
        "FO-v0",
        "ddpg",
        seed=0,
        train_overrides=TINY,
        overrides={"actor_hidden": [16], "critic_hidden": [16], "frames_per_batch": 100},
    )
    assert list(result.summary["agents"]) == ["all"]
    assert result.summary["agents"]["all"]["turns"] == 200
    # Each 100-step batch is stored first, then its 100 updates run (buffer >= 64 already).
    assert result.summary["updates"] == 200


def test_nan_loss_and_divergence_end_the_run_with_a_reason():
    system = load_system("FO-v0")
    torch.manual_seed(0)
    algo = SMADDPG(system, SMADDPGConfig(batch_size=8))
    with torch.no_grad():
        for p in algo.critics[0]:
            p[0].fill_(float("nan"))
    result = train("FO-v0", "smaddpg", train_overrides=TINY, algorithm=algo)
    assert result.summary["status"] == "nan_loss"
    assert "R1: non-finite critic loss" in result.summary["message"]
    diverged = train("FO-v0", "smaddpg", train_overrides={**TINY, "max_abs_state": 2.5})
    assert diverged.summary["status"] == "diverged"
    # The evaluation applies the same bound: it reports the divergence, J = inf.
    assert diverged.summary["final"]["diverged"] and diverged.summary["final"]["J"] == math.inf


def test_evaluation_is_exact_float64():
    """Zero control through the protocol reproduces the card's J_zero exactly."""
    system = load_system("MR-v0")

    class Zero:
        def act(self, obs, region):
            return torch.zeros(obs.shape[0], system.control_dim)

    ev = evaluate(system, Zero())
    assert ev.J == system.zero_control_cost()
    assert sum(ev.visits.values()) == system.horizon
    assert len(ev.switching_times) == len(ev.modes) - 1


def test_last_iterate_is_evaluated_when_an_algorithm_offers_one():
    """An algorithm evaluating another policy than its last iterate (a plug-in's averaged
    actor) offers the last one through ``last_iterate()``; others get None."""
    from switched_marl.algorithms.evaluation import evaluate_last_iterate

    system = load_system("FO-v0")

    class Constant:
        def __init__(self, u):
            self.u = u

        def act(self, obs, region):
            return torch.full((obs.shape[0], system.control_dim), self.u)

    class Averaged(Constant):
        def last_iterate(self):
            return Constant(-1.0)

    last = evaluate_last_iterate(system, Averaged(0.0))
    assert last is not None and last.J == evaluate(system, Constant(-1.0)).J
    assert last.J != evaluate(system, Averaged(0.0)).J
    assert evaluate_last_iterate(system, Constant(0.0)) is None


# ---- command line -------------------------------------------------------------------------
@pytest.mark.slow
def test_cli_train_writes_curve_policy_and_summary(tmp_path, capsys):
    out = tmp_path / "run"
    code = cli_main(
        [
            "train",
            "--env",
            "FO-v0",
            "--algo",
            "smaddpg",
            "--episodes",
            "2",
            "--eval-every",
            "1",
            "--out",
            str(out),
            "--no-progress",
            "--set",
            "batch_size=16",
            "--backend",
            "pettingzoo",
        ]
    )
    assert code == 0
    report = json.loads(capsys.readouterr().out.splitlines()[0])
    assert report["status"] == "completed" and report["J"] > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["batch_size"] == 16 and summary["train"]["episodes"] == 2
    assert len(json.loads((out / "curve.json").read_text())) == 3  # episodes 0, 1, 2
    assert (out / "curve.csv").read_text().startswith("episode,")
    policy = torch.load(out / "policy.pt", weights_only=True)
    assert {"R1/actor", "R2/actor", "R1/critic0", "R2/critic0"} <= set(policy)
    assert any((out / "logs").rglob("*.csv"))


def test_cli_rejects_unknown_override(tmp_path, capsys):
    code = cli_main(["train", "--env", "FO-v0", "--out", str(tmp_path), "--set", "lr=1"])
    assert code == 2
    assert "unknown field 'lr'" in capsys.readouterr().err


def test_missing_logger_package_gives_install_hint(tmp_path):
    import importlib.util

    if importlib.util.find_spec("wandb") is not None:
        pytest.skip("wandb is installed")
    with pytest.raises(ImportError, match="pip install wandb"):
        make_logger("wandb", tmp_path, "x")


def test_row_policy_writes_only_active_agents_then_noise():
    """The collection policy writes the active region's action (its actor's, plus noise
    under exploration) and zeros for the others, which the env ignores."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from switched_marl.training.env import make_env

    system = load_system("MR-v0")
    algo = SMADDPG(system, SMADDPGConfig(), seed=0)
    env = make_env(
        "MR-v0", "native", batch_size=(3,), seed=0, random_x0=True, group_map="all_in_one_group"
    )
    policy = algo.exploration_policy(env)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = policy(env.reset())
    mask, action = td["agents", "mask"], td["agents", "action"]
    assert action.shape == (3, 4, 1)
    obs = td["agents", "observation"][:, 0]
    active = mask.to(torch.int64).argmax(-1)
    assert torch.equal(action[torch.arange(3), active], algo.act(obs, active))
    others = ~torch.nn.functional.one_hot(active, 4).bool()
    assert bool((action[others] == 0).all())
    noisy = policy(td.clone())  # the same states, with exploration: the noise is added
    assert not torch.equal(
        noisy["agents", "action"][torch.arange(3), active], algo.act(obs, active)
    )
    env.step(noisy)  # the env accepts the layout
    with pytest.raises(ValueError, match="all_in_one_group"):
        algo.exploration_policy(make_env("MR-v0", "native", group_map="one_group_per_agent"))
