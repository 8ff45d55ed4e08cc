"""Algorithms: the DDPG core and its configurations, presets, evaluation, runner, CLI.

Budgets are tiny (a few episodes of FO-v0) so the file runs in well under a minute.
"""

from __future__ import annotations

import dataclasses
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
    DDPGCore,
    IDDPGConfig,
    SMADDPGConfig,
    input_maps,
)
from switched_marl.algorithms.ddpg.transitions import (
    Steps,
    TransitionBuilder,
    _transitions,
    read_steps,
)
from switched_marl.algorithms.evaluation import evaluate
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
    obs_map, _ = input_maps(run.algorithm.system)
    assert obs_map.loc[0].item() == pytest.approx(1.625)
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
    y = algo.losses[0].value_estimator.value_estimate(td).squeeze(-1)

    def q(agent, obs):
        actor, loss = algo.actors[agent].module, algo.losses[agent]
        # At construction the targets equal the online networks.
        return loss.value_network.module(obs, actor(obs)).squeeze(-1)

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
def test_batched_env_copies_and_advantage_critic():
    """num_envs copies: episodes and steps are counted per copy; the advantage critic runs."""
    result = train(
        "FO-v0",
        "smaddpg",
        seed=0,
        train_overrides={"episodes": 4, "eval_every": 2, "num_envs": 4},
        overrides={"frames_per_batch": 100, "updates_per_step": 0.5, "critic_advantage": 0.05},
    )
    s = result.summary
    assert s["status"] == "completed"
    assert (s["episodes"], s["env_steps"]) == (4, 400)
    assert sum(a["turns"] for a in s["agents"].values()) == 400
    assert s["updates"] == 200
    assert [row["episode"] for row in result.curve] == [0, 4]
    critic = result.algorithm.losses[0].value_network.module
    assert critic.value_net is not None and critic.advantage_scale == 0.05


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
    last = algo.actors[0].module[1][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(10.0)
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
        for p in algo.losses[0].value_network_params.values(True, True):
            p.fill_(float("nan"))
    result = train("FO-v0", "smaddpg", train_overrides=TINY, algorithm=algo)
    assert result.summary["status"] == "nan_loss"
    assert "non-finite loss" in result.summary["message"]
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
    assert {"R1/actor", "R2/actor", "R1/loss", "R2/loss"} <= set(policy)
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


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["smaddpg", "ddpg"])
def test_active_group_policy_is_the_same_algorithm(algo):
    """policy_groups='active' skips inactive groups' forwards but trains identically.

    Same seed, same random draws (noise included): every parameter bitwise equal.
    """
    over = {"batch_size": 16, "actor_hidden": [16], "critic_hidden": [16]}
    kw = {"seed": 2, "train_overrides": {**TINY, "random_x0": True}}
    runs = [
        train("MR-v0", algo, overrides={**over, "policy_groups": pg}, **kw)
        for pg in ("all", "active")
    ]
    assert runs[0].summary["updates"] > 0
    assert runs[0].summary["agents"] == runs[1].summary["agents"]
    a, b = (r.algorithm.state_dicts() for r in runs)
    for key in a:
        for name in a[key]:
            assert torch.equal(a[key][name], b[key][name]), (key, name)


def test_active_group_policy_writes_zeros_for_inactive_groups():
    from switched_marl.training.env import make_env

    system = load_system("MR-v0")
    torch.manual_seed(0)
    algo = SMADDPG(system, SMADDPGConfig(policy_groups="active"))
    env = make_env("MR-v0", "native", batch_size=(3,), seed=0, random_x0=True)
    td = algo.exploration_policy(env)(env.reset())
    acted = 0
    for g in system.region_names:
        mask = td[g, "mask"].reshape(-1)
        action = td[g, "action"].reshape(3, -1)
        if not bool(mask.any()):
            assert torch.equal(action, torch.zeros_like(action))
        else:
            acted += 1
            assert bool(action.abs().sum() > 0)
    assert acted >= 1
    env.step(td)  # the env accepts the layout
    with pytest.raises(ValueError, match="policy_groups"):
        SMADDPGConfig(policy_groups="some")


# ---- learning-rate schedule and critic activation ---------------------------------------
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("lr_schedule", "step"),
        ("lr_final", -0.1),
        ("lr_final", 1.5),
        ("noise_schedule", "exp"),
        ("noise_final", -0.1),
        ("noise_final", 1.5),
        ("critic_activation", "gelu"),
    ],
)
def test_schedule_and_activation_validation_names_field_and_value(field, value):
    with pytest.raises(ValueError, match=rf"{field}.*{value!r}".replace("(", r"\(")):
        SMADDPGConfig(**{field: value})


def test_schedule_and_activation_defaults_are_table_i():
    for cls in (DDPGConfig, SMADDPGConfig, IDDPGConfig):
        cfg = cls()
        assert (cfg.lr_schedule, cfg.critic_activation) == ("constant", "relu"), cls
        assert cfg.noise_schedule == "constant", cls
    critic = SMADDPG(load_system("FO-v0"), SMADDPGConfig()).losses[0].value_network.module
    assert critic.activation == "relu"
    assert any(isinstance(m, torch.nn.ReLU) for m in critic.net.modules())


def test_lr_factor_shapes():
    from switched_marl.algorithms.ddpg import lr_factor

    assert lr_factor("constant", 0.7, 0.0) == 1.0
    assert lr_factor("linear", 0.0, 0.1) == 1.0
    assert lr_factor("linear", 0.5, 0.0) == pytest.approx(0.5)
    assert lr_factor("linear", 1.0, 0.1) == pytest.approx(0.1)
    assert lr_factor("cosine", 0.5, 0.0) == pytest.approx(0.5)
    assert lr_factor("cosine", 1.0, 0.2) == pytest.approx(0.2)
    assert lr_factor("cosine", 0.25, 0.0) == pytest.approx((1 + math.cos(math.pi / 4)) / 2)


def _train_two_batches(cls: type, config: DDPGConfig, algo: str) -> DDPGCore:
    """Train ``cls(FO-v0, config)`` (as ``algo``) (``frames_per_batch = 100``) for 4 episodes on 2 env
    copies: two collected batches of 200 frames, the second from progress 0.5."""
    torch.manual_seed(0)
    learner = cls(load_system("FO-v0"), config)
    train_cfg = {"episodes": 4, "eval_every": 0, "num_envs": 2}
    result = train("FO-v0", algo, seed=0, train_overrides=train_cfg, algorithm=learner)
    assert result.summary["status"] == "completed"
    return learner


@pytest.mark.slow
@pytest.mark.parametrize("schedule", ["linear", "cosine"])
def test_lr_schedule_follows_training_progress(schedule):
    """Before each batch's updates every optimiser's lr = initial * f(frames before / total)."""
    from switched_marl.algorithms.ddpg import lr_factor

    overrides = {"frames_per_batch": 100, "lr_schedule": schedule, "lr_final": 0.1}
    seen: list[tuple[float, list[float]]] = []

    class Spy(SMADDPG):
        def observe(self, batch):
            out = super().observe(batch)
            lrs = [g["lr"] for opts in self.optimizers for o in opts for g in o.param_groups]
            seen.append((self.frames_seen - batch.numel(), lrs))
            return out

    algo = _train_two_batches(Spy, SMADDPGConfig(**overrides), "smaddpg")
    assert algo.total_frames == 400 and [f for f, _ in seen] == [0, 200]
    for frames, lrs in seen:
        k = lr_factor(schedule, frames / 400, 0.1)
        assert lrs == pytest.approx([1e-4 * k, 2e-4 * k] * 2)
    assert seen[1][1][0] < 1e-4  # the second batch really ran at a lower rate


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["stacked", "per_group"])
def test_noise_schedule_scales_the_collected_noise(layout):
    """With ``noise_schedule = "linear"`` to 0 the second of two batches is collected at
    half the noise: the TorchRL module's multiplier is 0.5 and the actions' deviations
    from the actor (the noise actually added) shrink to about half."""
    from switched_marl.algorithms.ddpg import lr_factor, noise_scale

    overrides = {"frames_per_batch": 100, "noise_schedule": "linear", "noise": 0.02}
    seen: list[tuple[int, list[float], float]] = []

    class Spy(DDPG):
        if layout == "per_group":
            group_map = "one_group_per_agent"

        def observe(self, batch):
            rows = read_steps(batch, self.batch_layout(batch))
            with torch.no_grad():
                mu = self.actors[0].module(rows.observation)
            dev = (rows.action - mu).std().item()
            scales = [float(noise_scale(m)) for m in self.noise_modules]
            seen.append((self.frames_seen, scales, dev))
            return super().observe(batch)

    algo = _train_two_batches(Spy, DDPGConfig(**overrides), "ddpg")
    assert [f for f, _, _ in seen] == [0, 200]
    assert len(algo.noise_modules) == (1 if layout == "stacked" else 2)
    for frames, scales, _ in seen:
        assert scales == [lr_factor("linear", frames / 400, 0.0)] * len(scales)
    std = 0.02 * 20.0  # noise * the FO control range
    assert seen[0][2] == pytest.approx(std, rel=0.2)
    assert seen[1][2] == pytest.approx(std / 2, rel=0.2)
    assert algo.apply_noise_schedule() == 0.0  # the end of the run
    with pytest.raises(RuntimeError, match="set_training_budget"):
        DDPG(load_system("FO-v0"), DDPGConfig(noise_schedule="cosine")).apply_noise_schedule()


def test_lr_schedule_needs_the_budget_and_constant_is_untouched():
    system = load_system("FO-v0")
    algo = SMADDPG(system, SMADDPGConfig(lr_schedule="linear"))
    with pytest.raises(RuntimeError, match="set_training_budget"):
        algo.apply_lr_schedule()
    const = SMADDPG(system, SMADDPGConfig())
    assert const.apply_lr_schedule() == 1.0
    assert all("initial_lr" not in g for o in const.optimizers[0] for g in o.param_groups)


@pytest.mark.slow
def test_constant_schedule_is_bitwise_the_default_run():
    kw = {"seed": 2, "train_overrides": TINY}
    base = train("FO-v0", "smaddpg", overrides={"batch_size": 16}, **kw)
    same = train(
        "FO-v0", "smaddpg", overrides={"batch_size": 16, "lr_final": 0.3}, **kw
    )  # lr_final is ignored by the default "constant" schedule
    assert [r["J"] for r in base.curve] == [r["J"] for r in same.curve]
    a, b = base.algorithm.state_dicts(), same.algorithm.state_dicts()
    assert all(torch.equal(a[k][n], b[k][n]) for k in a for n in a[k])


@pytest.mark.slow
@pytest.mark.parametrize(("name", "cls"), [("elu", torch.nn.ELU), ("silu", torch.nn.SiLU)])
def test_critic_activation_is_used(name, cls):
    overrides = {"critic_activation": name, "critic_advantage": 0.05, "batch_size": 16}
    result = train("FO-v0", "smaddpg", seed=0, train_overrides=TINY, overrides=overrides)
    assert result.summary["status"] == "completed"
    critic = result.algorithm.losses[0].value_network.module
    for mlp in (critic.net, critic.value_net):
        kinds = {type(m) for m in mlp.modules()}
        assert cls in kinds and torch.nn.ReLU not in kinds
    actor_kinds = {type(m) for m in result.algorithm.actors[0].modules()}
    assert torch.nn.ReLU in actor_kinds and cls not in actor_kinds  # the actor keeps ReLU


# ---- env layouts and OU exploration -------------------------------------------------------
class _PerAgentSMADDPG(SMADDPG):
    """SMADDPG on the env layout of one group per region (the wrapper's default map)."""

    group_map = "one_group_per_agent"


class _PerAgentDDPG(DDPG):
    group_map = "one_group_per_agent"


class _PerAgentIDDPG(IDDPG):
    group_map = "one_group_per_agent"


def _state_dicts_equal(a, b) -> None:
    sa, sb = a.algorithm.state_dicts(), b.algorithm.state_dicts()
    assert sa.keys() == sb.keys()
    for key in sa:
        for name in sa[key]:
            assert torch.equal(sa[key][name], sb[key][name]), (key, name)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("env_id", "stacked", "per_agent"),
    [
        ("FO-v0", SMADDPG, _PerAgentSMADDPG),
        ("FO-v0", DDPG, _PerAgentDDPG),
        ("MR-v0", IDDPG, _PerAgentIDDPG),
    ],
)
def test_stacked_layout_is_the_per_agent_run(env_id, stacked, per_agent):
    """The built-in default (one stacked group) trains exactly as one group per region.

    Unbatched with N * m < 16 noise values per step, torch draws the stacked layout's one
    (N, m) Gaussian sample value by value, as the per-agent layout's N draws: so the
    runs are bitwise the same (the paper regime's runs in the results stores stay valid).
    """
    assert stacked.group_map == "all_in_one_group"
    over = {"batch_size": 16, "actor_hidden": [16], "critic_hidden": [16]}
    kw = {"seed": 3, "overrides": over, "train_overrides": {**TINY, "random_x0": True}}
    a, b = train(env_id, stacked, **kw), train(env_id, per_agent, **kw)
    assert a.summary["updates"] > 0
    assert a.summary["agents"] == b.summary["agents"]
    assert [r["J"] for r in a.curve] == [r["J"] for r in b.curve]
    _state_dicts_equal(a, b)


def test_stacked_policy_writes_only_active_agents_then_noise():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from switched_marl.algorithms.ddpg import StackedGroupPolicy
    from switched_marl.training.env import make_env

    system = load_system("MR-v0")
    torch.manual_seed(0)
    algo = SMADDPG(system, SMADDPGConfig(policy_groups="active"))
    env = make_env(
        "MR-v0", "native", batch_size=(3,), seed=0, random_x0=True, group_map="all_in_one_group"
    )
    policy = algo.exploration_policy(env)
    assert isinstance(policy, StackedGroupPolicy)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = policy(env.reset())
    mask, action = td["agents", "mask"], td["agents", "action"]
    assert action.shape == (3, 4, 1)
    used = mask.any(0)
    assert bool(used.any())
    for i in range(4):
        if used[i]:
            expected = algo.actors[i].module(td["agents", "observation"][:, i])
            assert torch.equal(action[:, i], expected)
        else:
            assert torch.equal(action[:, i], torch.zeros_like(action[:, i]))
    td = policy(env.reset())  # exploration: every column gets its noise
    assert bool((td["agents", "action"] != 0).all())
    env.step(td)  # the env accepts the layout


def _ou_core(**kw):
    system = load_system("FO-v0")
    torch.manual_seed(0)
    return SMADDPG(system, SMADDPGConfig(exploration="ou", noise=0.05, **kw))


@pytest.mark.slow
def test_ou_exploration_is_time_correlated_and_restarts_each_episode():
    from torchrl.collectors import Collector
    from torchrl.envs import Compose, TransformedEnv

    from switched_marl.training.env import make_env

    def noise_of(core, transforms):
        env = make_env("FO-v0", batch_size=(4,), seed=0, group_map="all_in_one_group")
        if transforms:
            env = TransformedEnv(env, Compose(*transforms))
        col = Collector(
            env,
            core.exploration_policy(env),
            frames_per_batch=800,
            total_frames=800,
            auto_register_policy_transforms=False,
        )
        batch = next(iter(col))
        col.shutdown()
        obs = batch["agents", "observation"][..., 0, :]  # R1's column: R1 acts from x0 = 2
        with torch.no_grad():
            det = core.actors[0].module(obs)
        return (batch["agents", "action"][..., 0, :] - det)[..., 0], batch

    ou = _ou_core()
    assert [type(t).__name__ for t in ou.env_transforms()] == ["InitTracker"]
    n, batch = noise_of(ou, ou.env_transforms())
    lag1 = torch.corrcoef(torch.stack([n[:, :-1].flatten(), n[:, 1:].flatten()]))[0, 1]
    assert lag1 > 0.9
    # sigma = 0.05 * 20 = 1: one step of the process from 0 has std sigma sqrt(dt) = 0.1,
    # so the first noise of each episode (steps 0 and 100, where is_init is set) is small,
    # while it has wandered off by the end of the episode
    starts = batch["is_init"][..., 0]
    assert bool(starts[:, 0].all()) and bool(starts[:, 100].all()) and int(starts.sum()) == 8
    first = n[:, [0, 100]].abs()
    late = n[:, 60:100].abs().mean()
    assert float(first.max()) < 0.5 and float(late) > 2 * float(first.mean())
    gauss = SMADDPG(load_system("FO-v0"), SMADDPGConfig(noise=0.05))
    g, _ = noise_of(gauss, gauss.env_transforms())
    assert gauss.env_transforms() == []
    lag1_g = torch.corrcoef(torch.stack([g[:, :-1].flatten(), g[:, 1:].flatten()]))[0, 1]
    assert abs(float(lag1_g)) < 0.2


@pytest.mark.slow
def test_ou_training_is_deterministic_and_policy_groups_agree():
    over = {
        "exploration": "ou",
        "noise": 0.1,
        "batch_size": 16,
        "actor_hidden": [16],
        "critic_hidden": [16],
    }
    kw = {"seed": 4, "train_overrides": {**TINY, "random_x0": True}}
    runs = [
        train("MR-v0", "smaddpg", overrides={**over, "policy_groups": pg}, **kw)
        for pg in ("all", "active", "active")
    ]
    assert runs[0].summary["updates"] > 0
    _state_dicts_equal(runs[0], runs[1])
    _state_dicts_equal(runs[1], runs[2])
    gauss = train("MR-v0", "smaddpg", overrides={**over, "exploration": "gaussian"}, **kw)
    assert gauss.curve[-1]["J"] != runs[0].curve[-1]["J"]


def test_ou_exploration_needs_the_stacked_layout_and_valid_settings():
    from switched_marl.training.env import make_env
    from switched_marl.training.lockstep import lockstep_unsupported

    system = load_system("FO-v0")
    core = _PerAgentSMADDPG(system, SMADDPGConfig(exploration="ou"))
    env = make_env("FO-v0", group_map="one_group_per_agent")
    with pytest.raises(ValueError, match="stacked env layout"):
        core.exploration_policy(env)
    with pytest.raises(ValueError, match="exploration"):
        SMADDPGConfig(exploration="brownian")
    with pytest.raises(ValueError, match="ou_theta"):
        SMADDPGConfig(exploration="ou", ou_theta=0.0)
    assert lockstep_unsupported(SMADDPG, SMADDPGConfig(exploration="ou"), None) is None


# ---- n-step transitions ---------------------------------------------------------------------
def _toy_steps(n_envs: int = 2, horizon: int = 7, done_at: int = 4) -> Steps:
    obs = torch.arange(n_envs * horizon * 2, dtype=torch.float32).reshape(n_envs, horizon, 2)
    done = torch.zeros(n_envs, horizon, dtype=torch.bool)
    done[:, done_at] = True
    return Steps(
        observation=obs,
        action=torch.arange(n_envs * horizon, dtype=torch.float32).reshape(n_envs, horizon, 1),
        active=(torch.arange(horizon) % 2).expand(n_envs, horizon).clone(),
        reward=torch.arange(n_envs * horizon, dtype=torch.float32).reshape(n_envs, horizon),
        next_observation=obs + 100,
        next_region=torch.ones(n_envs, horizon, dtype=torch.int64),
        done=done,
    )


def test_n_step_transitions_sum_rewards_and_stop_at_the_horizon():
    td, agent, copy = TransitionBuilder(2, "step", 0.5, n_steps=3).build(_toy_steps())
    # copy 0: rewards 0..6, the horizon is reached at step 4; steps 4..6 wait for 2 more
    assert copy.tolist() == [0, 0, 0, 0, 1, 1, 1, 1]
    assert agent.tolist() == [0, 1, 0, 1] * 2  # the agent acting at each window's start
    c0 = td[:4]
    assert c0["next", "reward"].flatten().tolist() == [1.0, 2.75, 4.5, 5.0]
    assert c0["next", "discount"].flatten().tolist() == [0.125, 0.125, 0.125, 0.25]
    assert c0["next", "terminated"].flatten().tolist() == [False, False, True, True]
    assert c0["next", "observation"][:, 0].tolist() == [104.0, 106.0, 108.0, 108.0]
    assert c0["observation"][:, 0].tolist() == [0.0, 2.0, 4.0, 6.0]
    one = TransitionBuilder(2, "step", 0.5).build(_toy_steps())[0]
    assert one.shape[0] == 14 and bool((one["next", "discount"] == 0.5).all())


def test_n_step_transitions_span_collected_batches():
    """One step per collected batch (the paper's regime) gives the same transitions as
    the whole trajectory at once (TorchRL's MultiStepTransform keeps the window)."""
    steps = _toy_steps(horizon=12, done_at=6)
    whole = TransitionBuilder(1, "step", 0.9, n_steps=4).build(steps)[0]
    builder = TransitionBuilder(1, "step", 0.9, n_steps=4)
    parts = []
    for t in range(12):
        one = Steps(*(getattr(steps, f)[:, t : t + 1] for f in Steps.__dataclass_fields__))
        td = builder.build(one)[0]
        if td is not None:
            parts.append(td)
    # per step: copy 0 then copy 1, so order by copy to compare with the whole batch
    got = torch.cat(parts)
    order = torch.cat([torch.arange(0, got.shape[0], 2), torch.arange(1, got.shape[0], 2)])
    assert (got[order] == whole).all()


def test_n_step_validation():
    with pytest.raises(ValueError, match="n_steps"):
        SMADDPGConfig(n_steps=0)
    with pytest.raises(ValueError, match="transitions='step'"):
        IDDPGConfig(n_steps=3)
    with pytest.raises(ValueError, match="own_turn"):
        TransitionBuilder(2, "own_turn", 1.0, n_steps=2)


@pytest.mark.slow
def test_denormals_are_flushed_during_training_only_and_change_no_run(monkeypatch):
    from switched_marl.algorithms import ddpg as ddpg_module
    from switched_marl.training import lockstep
    from switched_marl.training.api import train_lockstep
    from switched_marl.training.numerics import denormals_flushed, training_numerics

    if not torch.set_flush_denormal(False):
        pytest.skip("this CPU cannot flush denormals")
    # the magnitude where float32 holds a decaying Adam moment: 0.9 * 4 ulp rounds to 4 ulp
    stuck = torch.tensor([4 * 2.0**-149])
    assert torch.equal(stuck * 0.9, stuck)
    with training_numerics(None, True):
        assert float(torch.tensor([4 * 2.0**-149]) * 0.9) == 0.0
    assert not denormals_flushed()

    seen: list[bool] = []
    observe = ddpg_module.DDPGCore.observe
    update = lockstep.StackedEngine.update

    def spy_observe(self, *args, **kwargs):
        seen.append(denormals_flushed())
        return observe(self, *args, **kwargs)

    def spy_update(self, *args, **kwargs):
        seen.append(denormals_flushed())
        return update(self, *args, **kwargs)

    monkeypatch.setattr(ddpg_module.DDPGCore, "observe", spy_observe)
    monkeypatch.setattr(lockstep.StackedEngine, "update", spy_update)
    kwargs = {"train_overrides": TINY, "overrides": {"batch_size": 16}}
    runs = {}
    for flush in (True, False):
        seen.clear()
        plain = train("FO-v0", "ddpg", seed=1, flush_denormal=flush, **kwargs)
        grouped = train_lockstep("FO-v0", "ddpg", seeds=[1, 2], flush_denormal=flush, **kwargs)
        assert seen and set(seen) == {flush}
        assert not denormals_flushed()  # restored after each run
        runs[flush] = [r.algorithm.state_dicts() for r in (plain, *grouped)]
    for on, off in zip(runs[True], runs[False], strict=True):
        for net in on:
            for name in on[net]:
                assert torch.equal(on[net][name], off[net][name]), (net, name)


# ---- averaged evaluation policy (actor_average) -----------------------------------------
def test_warm_ema_is_the_running_mean_then_an_ema():
    from torch.optim.swa_utils import AveragedModel

    from switched_marl.algorithms.ddpg import warm_ema_multi_avg_fn

    horizon = 4
    net = torch.nn.Linear(3, 2)
    avg = AveragedModel(net, multi_avg_fn=warm_ema_multi_avg_fn(horizon), use_buffers=False)
    gen = torch.Generator().manual_seed(0)
    expected = None
    for n in range(10):
        with torch.no_grad():
            net.weight.copy_(torch.randn(2, 3, generator=gen))
        avg.update_parameters(net)
        w = net.weight.detach().double()
        # the mean of the first `horizon` iterates, then weight 1 / horizon per iterate
        expected = (
            w if expected is None else expected + max(1 / (n + 1), 1 / horizon) * (w - expected)
        )
        assert torch.allclose(avg.module.weight.double(), expected, atol=1e-6), n
    assert int(avg.n_averaged) == 10
    for bad in (0, -3, 2.5):
        with pytest.raises(ValueError, match="horizon"):
            warm_ema_multi_avg_fn(bad)
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="actor_average"):
            DDPGConfig(actor_average=bad)


@pytest.mark.slow
def test_actor_average_is_what_is_evaluated_and_saved_and_training_is_unchanged(monkeypatch):
    """``actor_average``: the same training run bitwise; the evaluated and saved policy is
    the warm EMA of the actor's iterates; the last iterate is evaluated alongside."""
    from switched_marl.algorithms import ddpg as ddpg_module

    horizon = 25
    kwargs = {
        "train_overrides": TINY,
        "overrides": {"batch_size": 16, "actor_hidden": [32, 32], "critic_hidden": [32, 32]},
    }
    base = train("FO-v0", "ddpg", seed=1, **kwargs)
    iterates: list[dict[str, torch.Tensor]] = []
    update = ddpg_module.DDPGCore.update

    def spy_update(self, i):
        out = update(self, i)
        iterates.append(
            {k: v.detach().double().clone() for k, v in self.actors[i].module.state_dict().items()}
        )
        return out

    monkeypatch.setattr(ddpg_module.DDPGCore, "update", spy_update)
    kwargs["overrides"]["actor_average"] = horizon
    run = train("FO-v0", "ddpg", seed=1, **kwargs)
    n_updates = run.summary["updates"]
    assert n_updates == base.summary["updates"] == len(iterates) > 2 * horizon
    policy, plain = run.algorithm.state_dicts(), base.algorithm.state_dicts()
    # training is untouched: the last iterate and every critic/target tensor are bitwise equal
    assert (
        plain["all/actor"].keys() == policy["all/actor_last"].keys() == policy["all/actor"].keys()
    )
    for key, value in plain["all/actor"].items():
        assert torch.equal(policy["all/actor_last"][key], value), key
    for key, value in plain["all/loss"].items():
        assert torch.equal(policy["all/loss"][key], value), key
    # the saved policy is the warm EMA of the iterates (float64 reference)
    expected: dict[str, torch.Tensor] = {}
    for n, it in enumerate(iterates):
        w = max(1 / (n + 1), 1 / horizon)
        expected = (
            dict(it) if not expected else {k: v + w * (it[k] - v) for k, v in expected.items()}
        )
    moved = 0
    for key, value in expected.items():
        got = policy["all/actor"][f"module.{key}"].double()
        assert torch.allclose(got, value, atol=1e-5), key
        moved += not torch.equal(got, policy["all/actor_last"][f"module.{key}"].double())
    assert moved  # the average is not the last iterate
    # J is the averaged policy's, J_last the last iterate's (= the plain run's J)
    assert [r["J_last"] for r in run.curve] == [r["J"] for r in base.curve]
    assert run.summary["final_last_iterate"]["J"] == base.summary["final"]["J"]
    assert run.summary["final"]["J"] != base.summary["final"]["J"]
    # the saved "actor" loads into a plain actor and is the policy that J was measured on
    fresh = DDPG(load_system("FO-v0"), dataclasses.replace(run.algorithm.config, actor_average=0))
    fresh.actors[0].load_state_dict(policy["all/actor"])
    assert evaluate(load_system("FO-v0"), fresh).J == run.summary["final"]["J"]


@pytest.mark.slow
def test_actor_average_follows_each_learners_updates():
    run = train(
        "FO-v0",
        "smaddpg",
        seed=0,
        train_overrides={**TINY, "random_x0": True},
        overrides={"batch_size": 16, "actor_average": 10},
    )
    algo = run.algorithm
    updates = [algo.agent_stats()[name]["updates"] for name in algo.agent_names]
    assert [int(avg.n_averaged) for avg in algo.averages] == updates
    assert any(updates)
    assert set(algo.state_dicts()) == {
        f"{name}/{part}" for name in algo.agent_names for part in ("actor", "actor_last", "loss")
    }
