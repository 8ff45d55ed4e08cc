"""Tuning studies: search-space files, seeds, budget, resume after a kill, tuned presets."""

from __future__ import annotations

import os
import statistics

import pytest

# the fast subset (`pytest -m "not slow"`) leaves this module out: it Optuna studies with real training trials
pytestmark = pytest.mark.slow

optuna = pytest.importorskip("optuna")

from switched_marl.algorithms.ddpg import DDPGConfig, SMADDPGConfig  # noqa: E402
from switched_marl.algorithms.presets import PresetError, resolve  # noqa: E402
from switched_marl.tune import study as study_mod  # noqa: E402
from switched_marl.tune.preset import PROVENANCE_KEYS, read_provenance  # noqa: E402
from switched_marl.tune.score import tuning_score  # noqa: E402
from switched_marl.tune.space import (  # noqa: E402
    SearchSpaceError,
    load_search_space,
    search_space_path,
)
from switched_marl.tune.study import (  # noqa: E402
    Budget,
    TuneError,
    aggregate,
    check_seeds_disjoint,
    run_study,
)
from switched_marl.tune.trainer import TrialRun, _run_of  # noqa: E402

J_ZERO = 10.0  # a zero-control cost for the reporter tests: J = J_ZERO * (1 - score)


def _fo_j_zero() -> float:
    from switched_marl.catalogue import load_system

    return load_system("FO-v0").zero_control_cost()


FO_J_ZERO = _fo_j_zero()


def as_row(episode: int, score: float, j_zero: float = J_ZERO) -> dict:
    """An evaluation row whose J has tuning score ``score`` (and a normalised score no
    tuning code may read)."""
    return {"episode": episode, "J": j_zero * (1.0 - score), "normalized_score": -99.0}


COMMON = {"actor_lr", "critic_lr", "lr_schedule", "noise", "noise_schedule", "tau"}
COMMON |= {"batch_size", "actor_hidden", "critic_hidden", "value_scale", "random_x0"}


def test_builtin_spaces_share_the_common_knobs():
    for algo in ("ddpg", "smaddpg", "iddpg"):
        space = load_search_space(search_space_path(algo))
        common = {p.name for p in space.params if not p.specific}
        specific = {p.name for p in space.params if p.specific}
        assert common == COMMON, algo
        assert specific == ({"bootstrap"} if algo == "smaddpg" else set()), algo


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ('[params.noise]\nkind = "gauss"\n', ["[params.noise].kind", "'gauss'"]),
        ('[params.noise]\nkind = "float"\nlow = 0.3\nhigh = 0.1\n', ["high", "0.1"]),
        ('[params.noise]\nkind = "float"\nlow = 0\nhigh = 1\nlog = true\n', ["low", "log"]),
        ('[params.noise]\nkind = "float"\nlow = 0.1\nhigh = 1\nstep = 2\n', ["step", "unknown"]),
        ('[params.bs]\nkind = "categorical"\nchoices = []\n', ["choices", "non-empty"]),
        ('[params.h]\nkind = "layers"\nwidths = [0]\ndepths = [2]\n', ["widths", ">= 1"]),
        ('extends = "nowhere"\n', ["extends", "no such space"]),
        ("paramz = 1\n", ["paramz", "unknown key"]),
    ],
)
def test_bad_search_space_names_field_and_value(tmp_path, body, words):
    path = tmp_path / "space.toml"
    path.write_text(body)
    with pytest.raises(SearchSpaceError) as info:
        load_search_space(path)
    assert str(path) in str(info.value)
    for w in words:
        assert w in str(info.value)


def test_space_fields_must_exist(tmp_path):
    path = tmp_path / "space.toml"
    path.write_text('extends = "common"\n[params.lr]\nkind = "float"\nlow = 0.1\nhigh = 1.0\n')
    space = load_search_space(path)  # extends the built-in common space from elsewhere
    assert "actor_lr" in space.names()
    with pytest.raises(SearchSpaceError, match=r"\[params.lr\] is not a field of DDPGConfig"):
        from switched_marl.algorithms.base import TrainConfig

        space.check_fields(DDPGConfig, TrainConfig)


def test_tuning_seeds_must_not_be_evaluation_seeds():
    check_seeds_disjoint([1000, 1001, 1002])
    with pytest.raises(TuneError, match=r"tuning seeds \[1\] are evaluation seeds of suite"):
        check_seeds_disjoint([1, 1000])
    with pytest.raises(TuneError, match="'paper'"):
        check_seeds_disjoint([9], suites=["paper"])
    with pytest.raises(TuneError, match="seeds_per_trial"):
        Budget(3, 0, 10)


def test_objective_mean_and_iqm():
    assert aggregate([0.5, 1.0, None], "mean") == pytest.approx((0.5 + 1.0 - 1.0) / 3)
    assert aggregate([-5.0, 0.0], "mean") == pytest.approx(-0.5)  # floored at -1
    # rliable's IQM of 8 values: the mean of the middle 4
    assert aggregate([0, 0, 1, 2, 3, 4, 9, 9], "iqm") == pytest.approx(2.5)
    with pytest.raises(TuneError):
        aggregate([1.0], "median")


class FakeTrainer:
    """Stands in for the training adapter: a score from the config (best at actor_lr 1e-4,
    rising linearly over the episodes), no training; it drives the loop's callbacks as the
    loop does (every seed evaluated at a checkpoint, then each asked whether to stop)."""

    def __init__(self) -> None:
        self.calls: list[tuple[dict, tuple[int, ...]]] = []
        self.trained: list[int] = []  # episodes trained per trial

    def __call__(
        self,
        env_id,
        algo,
        configs,
        seeds,
        episodes,
        *,
        eval_every=0,
        callbacks=None,
        checkpoint=None,
        seal_key=None,
    ):
        out = []
        for c in configs:
            self.calls.append((dict(c.overrides), tuple(seeds)))
            base = 1.0 - abs(c.overrides["actor_lr"] - 1e-4) * 1e3

            def score(s: int, ep: int, base: float = base) -> float:
                return base * ep / episodes - 0.01 * (s - 1000)

            ep, status = eval_every, "completed"
            while callbacks is not None and eval_every and ep < episodes:
                for k, s in enumerate(seeds):
                    callbacks.on_evaluated(k, as_row(ep, score(s, ep), FO_J_ZERO))
                if any(callbacks.stop_slot(k, {"episode": ep}) for k in range(len(seeds))):
                    status = "pruned"
                    break
                ep += eval_every
            ep = min(ep, episodes)
            self.trained.append(ep)
            curve = [(0, 0.0), (ep, base * ep / episodes)]
            runs = [TrialRun(s, status, 7.0, score(s, ep), curve, 0.1) for s in seeds]
            out.append(runs)
        return out


def test_study_runs_resumes_and_writes_a_tuned_preset(tmp_path, monkeypatch):
    fake = FakeTrainer()
    monkeypatch.setattr(study_mod, "train_trials", fake)
    storage = tmp_path / "studies.sqlite"
    preset = tmp_path / "smaddpg.toml"
    budget = Budget(trials=6, seeds_per_trial=2, episodes_per_trial=10)
    kw = {"preset_out": preset, "prune": False}
    first = run_study("FO-v0", "smaddpg", budget, storage, max_trials=2, **kw)
    assert (first.trials_run, first.trials_this_call) == (2, 2)
    # the first trial is the paper preset (Table I, FO SMADDPG)
    assert fake.calls[0][0]["actor_hidden"] == (32, 32, 32) and fake.calls[0][0]["noise"] == 0.05
    assert all(seeds == (1000, 1001) for _, seeds in fake.calls)
    # a process killed mid-trial leaves it RUNNING: the next piece requeues its params
    name = study_mod.study_name("smaddpg", "FO-v0", budget)
    url = f"sqlite:///{storage}"
    killed = optuna.load_study(study_name=name, storage=url).ask()
    killed.suggest_float("actor_lr", 1e-5, 1e-3, log=True)
    lost_lr = killed.params["actor_lr"]
    second = run_study("FO-v0", "smaddpg", budget, storage, **kw)
    assert second.trials_run == 6 and second.trials_this_call == 4
    done = optuna.load_study(study_name=name, storage=url).get_trials()
    complete = [t for t in done if t.state.name == "COMPLETE"]
    assert len(complete) == 6
    assert any(t.params["actor_lr"] == lost_lr for t in complete)
    keys = [tuple(sorted(t.params.items())) for t in complete]
    assert len(set(keys)) == len(keys)  # nothing repeated
    assert run_study("FO-v0", "smaddpg", budget, storage, **kw).trials_this_call == 0
    # the preset: the best trial, with its provenance; the tuned track reads it
    prov = read_provenance(preset)["FO-v0"]
    assert set(PROVENANCE_KEYS) <= set(prov) and prov["trials_run"] == 6 and prov["complete"]
    assert prov["budget"] == {"trials": 6, "seeds_per_trial": 2, "episodes_per_trial": 10}
    assert prov["best_value"] == pytest.approx(second.best_value)
    cfg, _ = resolve(SMADDPGConfig, "FO-v0", preset)
    best = max(complete, key=lambda t: t.value)
    assert cfg.actor_lr == pytest.approx(best.params["actor_lr"])
    with pytest.raises(PresetError, match="no tuned configuration for 'MR-v0'"):
        resolve(SMADDPGConfig, "MR-v0", preset)
    # another budget is another study; the same study name with other settings is refused
    with pytest.raises(TuneError, match="objective"):
        run_study("FO-v0", "smaddpg", budget, storage, objective="iqm", **kw)


def test_a_storage_replaced_mid_study_gets_a_clear_error_and_resumes(tmp_path, monkeypatch):
    """A git checkout or stash of a tracked storage replaces the file under the open
    connection; SQLite then refuses every write. The study says so in one error naming the
    file, and the rerun goes on from the file now at the path."""
    storage = tmp_path / "studies.sqlite"
    fake = FakeTrainer()

    def replacing(*args, **kwargs):
        if len(fake.calls) == 1:  # the second trial: the file is swapped under the study
            copy = tmp_path / "checkout.tmp"
            copy.write_bytes(storage.read_bytes())
            os.replace(copy, storage)
        return fake(*args, **kwargs)

    monkeypatch.setattr(study_mod, "train_trials", replacing)
    budget = Budget(trials=3, seeds_per_trial=2, episodes_per_trial=10)
    with pytest.raises(TuneError, match="replaced or removed while it was open") as info:
        run_study("FO-v0", "smaddpg", budget, storage, preset_out=None)
    assert str(storage) in str(info.value) and "\n" not in str(info.value)
    lost = fake.calls[1][0]["actor_lr"]
    monkeypatch.setattr(study_mod, "train_trials", fake)
    again = run_study("FO-v0", "smaddpg", budget, storage, preset_out=None)
    assert again.trials_run == 3
    assert fake.calls[2][0]["actor_lr"] == lost  # the lost trial is tried again


def test_the_study_maximises_and_prunes_the_worse_trials_on_their_seeds_mean(tmp_path, monkeypatch):
    fake = FakeTrainer()
    monkeypatch.setattr(study_mod, "train_trials", fake)
    budget = Budget(trials=16, seeds_per_trial=3, episodes_per_trial=30)
    storage = tmp_path / "s.sqlite"
    report = run_study("FO-v0", "ddpg", budget, storage, prune=True, evaluations=5)
    name = study_mod.study_name("ddpg", "FO-v0", budget)
    study = optuna.load_study(study_name=name, storage=f"sqlite:///{storage}")
    assert study.direction == optuna.study.StudyDirection.MAXIMIZE
    trials = study.get_trials()
    states = [t.state.name for t in trials]
    assert states.count("COMPLETE") + states.count("PRUNED") == 16 and "PRUNED" in states
    # every trial trains its seeds together; a pruned one stops at a checkpoint past the
    # warm-up (a third of the episodes), never at the first
    assert all(seeds == (1000, 1001, 1002) for _, seeds in fake.calls)
    for t, trained in zip(trials, fake.trained, strict=True):
        if t.state.name == "COMPLETE":
            assert set(t.intermediate_values) == {6, 12, 18, 24} and trained == 30
            continue
        assert 10 <= trained < 30 and max(t.intermediate_values) == trained
        # reported: the mean over the three seeds (not the first seed's score) ...
        base = 1.0 - abs(t.params["actor_lr"] - 1e-4) * 1e3
        want = study_mod.aggregate([base * trained / 30 - 0.01 * k for k in range(3)], "mean")
        assert t.intermediate_values[trained] == pytest.approx(want)
        # ... and pruned for being below (not above) the earlier complete trials' median
        earlier = [u for u in trials[: t.number] if u.state.name == "COMPLETE"]
        assert want < statistics.median(u.intermediate_values[trained] for u in earlier)
    # the best trial is the highest score (a minimising study would pick the lowest)
    complete = [t for t in trials if t.state.name == "COMPLETE"]
    assert report.best_value == pytest.approx(max(t.value for t in complete))
    assert report.best_value > min(t.value for t in complete)


def test_a_minimising_study_is_refused(tmp_path):
    budget = Budget(trials=2, seeds_per_trial=1, episodes_per_trial=10)
    storage = tmp_path / "old.sqlite"
    name = study_mod.study_name("ddpg", "FO-v0", budget)
    optuna.create_study(study_name=name, storage=f"sqlite:///{storage}")  # minimise
    with pytest.raises(TuneError, match="minimises its objective"):
        run_study("FO-v0", "ddpg", budget, storage)


def test_tune_cli_refuses_a_bad_budget(capsys):
    from switched_marl.cli import main

    with pytest.raises(SystemExit, match="episodes_per_trial"):
        args = "tune --env FO-v0 --algo ddpg --trials 2 --seeds-per-trial 1 --episodes 0"
        main([*args.split(), "--storage", "/tmp/x.sqlite"])


@pytest.mark.parametrize(
    ("flag", "value", "words"),
    [("--max-trials", "-1", "max_trials must be >= 0"), ("--max-hours", "nan", "max_hours")],
)
def test_tune_cli_refuses_a_bad_piece_size(tmp_path, flag, value, words):
    from switched_marl.cli import main

    storage = tmp_path / "x.sqlite"
    args = "tune --env FO-v0 --algo ddpg --trials 2 --seeds-per-trial 1 --episodes 4"
    with pytest.raises(SystemExit, match=words):
        main([*args.split(), "--storage", str(storage), flag, value])
    assert not storage.exists()  # refused before the storage is made


def test_summary_reads_back_the_studies_and_refuses_other_files(tmp_path, monkeypatch, capsys):
    import sqlite3

    from switched_marl.cli import main
    from switched_marl.tune.summary import format_summaries, study_summaries

    monkeypatch.setattr(study_mod, "train_trials", FakeTrainer())
    storage = tmp_path / "s.sqlite"
    budget = Budget(trials=8, seeds_per_trial=2, episodes_per_trial=30)
    report = run_study("FO-v0", "ddpg", budget, storage, preset_out=None)
    (summary,) = study_summaries(storage)
    assert summary["trials_run"] == 8 and summary["best_value"] == pytest.approx(report.best_value)
    states = summary["states"]
    assert states["COMPLETE"] + states["PRUNED"] == 8 and states["FAIL"] == 0
    assert summary["machines"] and summary["seed_episodes"] == sum(
        t["episodes"] * 2 for t in summary["trials"]
    )
    assert summary["trials"][0]["start"] == "paper preset"
    text = format_summaries([summary])
    assert "ddpg-FO-v0-t8-s2-e30" in text and f"{report.best_value:.4g}" in text
    main(["tune-summary", str(storage)])
    assert "## ddpg-FO-v0-t8-s2-e30" in capsys.readouterr().out
    assert "| CPU s | CPU |" not in text  # one CPU model: no per-trial CPU column
    # trials that ran on two CPU models: each trial's row says which
    import switched_marl.machine as machine_mod

    cpus = iter(["CPU A", "CPU B"] * 8)
    real = machine_mod.machine_summary
    monkeypatch.setattr(machine_mod, "machine_summary", lambda: {**real(), "cpu": next(cpus)})
    mixed = run_study("FO-v0", "ddpg", Budget(4, 2, 30), tmp_path / "m.sqlite", preset_out=None)
    (summary,) = study_summaries(tmp_path / "m.sqlite")
    assert mixed.trials_run == 4 and summary["machines"] == ["CPU A", "CPU B"]
    rows = format_summaries([summary]).split("| CPU s | CPU |")[1].splitlines()[2:]
    assert [r.split(" | ")[6] for r in rows] == ["CPU A", "CPU B", "CPU A", "CPU B"]
    # a SQLite file that is not an Optuna storage (a bench store) is refused, untouched
    other = tmp_path / "bench.sqlite"
    with sqlite3.connect(other) as db:
        db.execute("CREATE TABLE runs (key TEXT)")
    before = other.read_bytes()
    with pytest.raises(SystemExit, match=r"bench\.sqlite: not an Optuna storage"):
        main(["tune-summary", str(other)])
    with pytest.raises(TuneError, match=r"bench\.sqlite: not an Optuna storage.*own file"):
        run_study("FO-v0", "ddpg", budget, other)
    assert other.read_bytes() == before


class RecordingTrial:
    """An Optuna trial that records its reports and answers ``should_prune`` with ``prune``."""

    def __init__(self, prune: bool = True) -> None:
        self.reports: list[tuple[float, int]] = []
        self.prune = prune

    def report(self, value: float, step: int) -> None:
        self.reports.append((value, step))

    def should_prune(self) -> bool:
        return self.prune


def test_a_checkpoint_is_reported_over_the_seeds_evaluated_at_it():
    trial = RecordingTrial()
    hooks = study_mod._CheckpointReporter(trial, "mean", prune=False, j_zero=J_ZERO).callbacks
    # one by one (no lockstep): seed 0 reaches episode 60 first; the others count later
    hooks.on_evaluated(0, as_row(60, 0.5))
    assert hooks.stop_slot(0, {"episode": 60}) is False  # prune=False: report only
    hooks.on_evaluated(1, as_row(60, 0.9))
    hooks.stop_slot(1, {"episode": 60})
    # side by side: both seeds evaluated, then one report; a non-finite score is the floor
    hooks.on_evaluated(0, {"episode": 120, "J": float("nan"), "normalized_score": 0.9})
    hooks.on_evaluated(1, as_row(120, 0.6))
    hooks.stop_slot(0, {"episode": 120})
    hooks.stop_slot(1, {"episode": 120})
    assert trial.reports == [(0.5, 60), (pytest.approx(-0.2), 120)]


def test_the_tuners_reporter_carries_its_reports_over_a_checkpoint():
    first = study_mod._CheckpointReporter(RecordingTrial(prune=False), "mean", True, J_ZERO)
    for episode, scores in ((60, (0.5, 0.7)), (120, (0.6, 0.8))):
        for slot, score in enumerate(scores):
            first.callbacks.on_evaluated(slot, as_row(episode, score))
        first.callbacks.stop_slot(0, {"episode": episode})
    saved = first.callbacks.state()
    again = study_mod._CheckpointReporter(RecordingTrial(prune=False), "mean", True, J_ZERO)
    again.callbacks.load_state(saved)
    assert (
        again.trial.reports
        == first.trial.reports
        == [
            (pytest.approx(0.6), 60),
            (pytest.approx(0.7), 120),
        ]
    )
    assert again.latest == pytest.approx({0: 0.6, 1: 0.8}) and again.decided == {
        60: False,
        120: False,
    }


class _Result:
    def __init__(self, J: float, J_star: float, J_zero: float = J_ZERO) -> None:
        def ev(j: float) -> dict:
            return {
                "J": j,
                "J_zero": J_zero,
                "J_star": J_star,
                "normalized_score": (J_zero - j) / (J_zero - J_star),
            }

        self.summary = {"status": "completed", "final": ev(J)}
        self.curve = [{"episode": 0, **ev(J + 1.0)}, {"episode": 10, **ev(J)}]


def test_the_tuning_score_reads_no_optimum():
    # the same runs under two different J*: the trial scores and curves are the same
    a, b = (
        _run_of(1000, _Result(4.0, J_star=2.0), 1.0),
        _run_of(1000, _Result(4.0, J_star=3.5), 1.0),
    )
    assert a.score == b.score == pytest.approx(0.6) and a.curve == b.curve
    assert a.curve == [(0, pytest.approx(0.5)), (10, pytest.approx(0.6))]
    # the reporter ranks by J alone: a row's normalised score is never read
    hooks = study_mod._CheckpointReporter(RecordingTrial(), "mean", prune=False, j_zero=10.0)
    hooks.callbacks.on_evaluated(0, {"episode": 5, "J": 3.0, "normalized_score": 123.0})
    assert hooks.latest == {0: pytest.approx(0.7)}
    assert tuning_score(float("inf"), 10.0) is None and tuning_score(None, 10.0) is None
    # a diverged-like J far above J_zero is floored at -1 whatever J* is
    assert aggregate([tuning_score(50.0, 10.0)], "mean") == -1.0


def test_a_study_made_with_the_optimum_relative_score_is_refused_on_resume(tmp_path, monkeypatch):
    fake = FakeTrainer()
    monkeypatch.setattr(study_mod, "train_trials", fake)
    storage = tmp_path / "s.sqlite"
    budget = Budget(trials=2, seeds_per_trial=1, episodes_per_trial=10)
    run_study("FO-v0", "smaddpg", budget, storage, max_trials=1, prune=False)
    name = study_mod.study_name("smaddpg", "FO-v0", budget)
    old = optuna.load_study(study_name=name, storage=f"sqlite:///{storage}")
    old.set_user_attr("score", "normalized score")  # as a study of an older version stored it
    with pytest.raises(TuneError, match="score"):
        run_study("FO-v0", "smaddpg", budget, storage, prune=False)
