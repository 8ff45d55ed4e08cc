"""What a new user meets in the first hour (issue 44): well-formed CSV, names rendered as
text in every format, quiet library logs, ``train --help`` from the config docs, progress
off a terminal, ``store rekey`` with a venv inside the checkout, plots whose legends name
their lines, and ``bench`` over a suite given by path, through the plots."""

from __future__ import annotations

import csv
import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from switched_marl.bench.leaderboard import AggregateRow, EnvSection, Leaderboard, Row
from switched_marl.bench.render import CSV_COLUMNS, render
from switched_marl.bench.spec import RunSpec

REPO = Path(__file__).resolve().parents[1]

# a name of each kind of markup that an output format could interpret
HOSTILE = {
    "html": "<b>x</b><script>alert(1)</script>",
    "md": "*a*_b_`c`[l](http://e.x)|d",
    "latex": "50% $x^2$ & #1 \\\\ {y}_~",
    "rich": "[bold red]r[/bold red] [/]",
}


def _board(names: list[str]) -> Leaderboard:
    rows = [
        Row(
            label=n,
            kind="algo",
            n_ok=3,
            J_mean=7.0 + i,
            J_std=0.1,
            J_iqm=7.0 + i,
            J_ci=(6.9, 7.1 + i),
            gap=0.05,
            gap_ci=(0.01, 0.1),
            gap_mean=0.05,
            gap_mean_ci=(0.02, 0.09),
            score=0.9,
            poi=0.5,
            poi_ci=(0.2, 0.8),
        )
        for i, n in enumerate(names)
    ]
    rows += [Row(label="zero control", kind="zero", J_mean=25.0, gap=2.8, score=0.0)]
    section = EnvSection(names[0], [0], ["ab" * 32], 25.0, 6.6, "optimal", rows)
    agg = [AggregateRow(n, 1, 3, 0.9, (0.8, 0.95), 0.5, (0.2, 0.8)) for n in names]
    return Leaderboard(
        names[0], ["0.1.0"], [], [section], agg, notes=[f"note {names[0]}"], protocol=["p: 1"]
    )


def test_csv_leaderboard_rows_have_the_headers_fields_and_the_score_under_score() -> None:
    text = render(_board(["alpha", "beta"]), "csv")
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0] == CSV_COLUMNS
    assert all(len(r) == len(CSV_COLUMNS) for r in rows), {len(r) for r in rows}
    sections = {r[0] for r in rows[1:]}
    assert sections == {"env", "aggregate", "protocol", "note"}
    agg = [r for r in csv.DictReader(io.StringIO(text)) if r["section"] == "aggregate"]
    assert agg[0]["score"] == "0.9" and agg[0]["J_iqm"] == ""  # not under a J column
    assert (agg[0]["score_ci_low"], agg[0]["score_ci_high"]) == ("0.8", "0.95")


@pytest.mark.parametrize("kind", sorted(HOSTILE))
def test_names_with_markup_render_as_text_in_every_format(kind: str) -> None:
    name = HOSTILE[kind]
    board = _board([name, "ddpg"])
    table = render(board, "table")  # rich markup in a name once crashed it
    assert name in table
    rows = [r for r in csv.DictReader(io.StringIO(render(board, "csv")))]
    assert rows[0]["row"] == name and rows[0]["env"] == name
    md = render(board, "md")
    assert "<b>" not in md and "<script>" not in md and "[l](" not in md
    assert f"| {name} |" not in md
    latex = render(board, "latex")
    body = "\n".join(line for line in latex.splitlines() if not line.startswith("%"))
    from switched_marl.escape import tex_text

    assert tex_text(name) in body  # escaped exactly (the next test undoes the escapes)
    if any(c in name for c in "\\{}$&#^_%~<>|"):
        assert name not in body


def test_md_and_latex_escapes_read_back_as_the_name() -> None:
    """The escapes are exact: markdown's backslash escapes and LaTeX's undo to the name."""
    import re

    from switched_marl.escape import md_text, tex_text

    for name in HOSTILE.values():
        assert re.sub(r"\\(.)", r"\1", md_text(name)) == name
        undo = {
            r"\textbackslash{}": "\\",
            r"\textasciicircum{}": "^",
            r"\textasciitilde{}": "~",
            r"\textless{}": "<",
            r"\textgreater{}": ">",
            r"\textbar{}": "|",
        }
        text = tex_text(name)
        for a, b in undo.items():
            text = text.replace(a, b)
        assert re.sub(r"\\([{}$&#_%])", r"\1", text) == name


@pytest.mark.slow
def test_torchrl_info_logs_are_off_by_default_and_a_users_level_wins() -> None:
    code = (
        "import switched_marl\n"
        "import torch\n"
        "from tensordict import TensorDict\n"
        "from torchrl.data import LazyTensorStorage, ReplayBuffer\n"
        "ReplayBuffer(storage=LazyTensorStorage(10)).extend(TensorDict({'a': torch.zeros(3)}, [3]))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "RL_LOGGING_LEVEL"}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert quiet.returncode == 0, quiet.stderr
    assert "Initialized" not in quiet.stdout + quiet.stderr
    env["RL_LOGGING_LEVEL"] = "INFO"
    loud = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert "Initialized LazyTensorStorage" in loud.stdout + loud.stderr


def test_train_help_lists_the_set_fields_with_their_docs(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from switched_marl.algorithms.base import TrainConfig
    from switched_marl.algorithms.cli import field_docs
    from switched_marl.algorithms.ddpg.config import DDPGConfig
    from switched_marl.cli import main

    docs = field_docs(DDPGConfig)
    assert docs["actor_lr"] == "actor Adam learning rate (0 freezes the actor)"
    assert docs["frames_per_batch"] == "env steps per collected batch (1 = update after every step)"
    from switched_marl.algorithms.base import AlgorithmConfig

    base = field_docs(AlgorithmConfig)["frames_per_batch"]  # a subclass's entry wins
    assert base.startswith("environment steps collected between two calls of")
    assert field_docs(TrainConfig)["x0_high"] == field_docs(TrainConfig)["x0_low"]
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    assert "Wired into the main CLI" not in out and ":func:" not in out  # no developer docs
    import dataclasses

    for cls in (DDPGConfig, TrainConfig):
        for f in dataclasses.fields(cls):
            line = next(x for x in out.splitlines() if x.startswith(f"  {f.name} (default "))
            assert field_docs(cls)[f.name][:40] in line, f.name


def test_bench_prints_a_line_per_finished_run_off_a_terminal() -> None:
    from switched_marl.bench.progress import Progress

    spec = RunSpec("s", "FO-v0", "[red]x[/red]", 0, episodes=1, eval_every=1)
    out = io.StringIO()
    shown = Progress(True, total=2, skipped=0, stream=out)
    shown.started(spec)
    shown.finished(spec, 0, "ok, J = 7, 1.0 s")
    shown.finished(RunSpec("s", "FO-v0", "b", 1, episodes=1, eval_every=1), 1, "failed (timeout)")
    shown.close()
    assert out.getvalue().splitlines() == [
        f"[1/2] {spec.label}: ok, J = 7, 1.0 s (0 failed)",
        "[2/2] FO-v0/b/s1: failed (timeout) (1 failed)",
    ]


def test_a_running_job_in_the_terminal_display_is_not_labelled_failed() -> None:
    from rich.console import Console

    from switched_marl.bench.progress import Progress

    shown = Progress(True, total=1, skipped=0, stream=io.StringIO(), live=True)
    shown.started(RunSpec("s", "FO-v0", "[bold]m[/bold]", 0, episodes=1, eval_every=1))
    table = shown._progress.make_tasks_table(shown._progress.tasks)
    console = Console(file=io.StringIO(), width=200, record=True)
    console.print(table)
    lines = console.export_text().splitlines()
    shown.close()
    run = next(line for line in lines if "FO-v0/" in line)
    assert "running" in run and "failed" not in run and "[bold]m[/bold]" in run
    assert "0 failed" in next(line for line in lines if "suite" in line)


def test_train_progress_off_a_terminal_is_one_flushed_line_per_evaluation() -> None:
    from switched_marl.training.outputs import ProgressBar

    class Ev:
        J, gap = 7.25, 0.1

    out = io.StringIO()
    bar = ProgressBar(10, stream=out)
    bar.advance(3)
    bar.show(5, Ev())
    bar.close()
    assert out.getvalue() == "train 5/10 episodes: J=7.2500 gap=10.00%\n"


def test_rekey_maps_an_installed_preset_inside_the_checkout_to_its_place(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the venv inside the checkout (as the README makes it), the installed copy of a
    preset is ``algorithms/<file>``, not ``.venv/...``."""
    from switched_marl import catalogue
    from switched_marl.bench.store_cli import _relative

    repo = tmp_path / "repo"
    installed = repo / ".venv" / "lib" / "switched_marl" / "_data"
    for kind in ("envs", "algorithms"):
        (installed / kind).mkdir(parents=True)
    preset = installed / "algorithms" / "ddpg.toml"
    preset.write_text("", encoding="utf-8")
    monkeypatch.setattr(catalogue, "data_dir", lambda kind: installed / kind)
    assert _relative(preset, repo) == "algorithms/ddpg.toml"
    mine = repo / "cards" / "MY-v0.toml"
    mine.parent.mkdir()
    mine.write_text("", encoding="utf-8")
    assert _relative(mine, repo) == "cards/MY-v0.toml" and _relative(tmp_path, repo) is None


def _legend(ax):
    leg = ax.get_legend()
    return [t.get_text() for t in leg.get_texts()], leg.legend_handles


@pytest.mark.slow
def test_every_plot_gives_an_algorithm_one_colour_and_legends_name_their_lines(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The performance-profile legend once named the lines in drawing order (CI bands
    included), so a line was labelled with another algorithm's name."""
    from matplotlib.colors import to_hex
    from matplotlib.lines import Line2D
    from test_bench import fixture_execute, write_suite

    from switched_marl.bench import plots
    from switched_marl.bench.runner import run_specs
    from switched_marl.bench.store import ResultsStore
    from switched_marl.bench.suite import load_suite

    body = 'envs = ["MR-v0"]\nalgorithms = ["alpha", "beta", "ddpg"]\nseeds = 3\n'
    body += "episodes = 20\neval_every = 5\n[algorithm.alpha]\noverrides = { gain = 1.0 }\n"
    body += "[algorithm.beta]\noverrides = { gain = 0.3 }\n"
    body += "[algorithm.ddpg]\noverrides = { gain = 0.05 }\n"
    suite = load_suite(write_suite(tmp_path, "col", body), algorithms=("alpha", "beta", "ddpg"))
    figures = {}
    monkeypatch.setattr(plots, "_save", lambda fig, out, stem: figures.setdefault(stem, fig) and [])
    with ResultsStore(tmp_path / "s.sqlite") as store:
        run_specs(suite.runs(), store, executor=fixture_execute, workers=1, progress=False,
                  fresh_process_per_run=False)  # fmt: skip
        refs = {}
        for e in suite.envs:
            best = min(r.final_J for r in store.runs() if r.env_id == e)
            refs[e] = {"J_zero": 30.0, "J_star": 0.9 * best, "status": "optimal"}
        plots.plot_all(store, tmp_path / "p", suite, references=refs)
        finals: dict[str, list[float]] = {}
        for r in store.runs():
            finals.setdefault(r.algo, []).append(r.final_J)
    colors = plots.algo_colors(["alpha", "beta", "ddpg"])
    assert len(set(colors.values())) == 3 and "performance_profile" in figures
    for stem, fig in figures.items():
        for ax in fig.axes:
            if ax.get_legend() is None:
                continue
            texts, handles = _legend(ax)
            for text, handle in zip(texts, handles, strict=True):
                assert isinstance(handle, Line2D), (stem, text, handle)  # a line, not a band
                algo = text.split(" ")[0]
                if algo in colors:  # one colour per algorithm, in every plot
                    assert to_hex(handle.get_color()) == colors[algo], (stem, text)
    ax = figures["performance_profile"].axes[0]
    texts, handles = _legend(ax)
    assert sorted(texts) == ["alpha", "beta", "ddpg"]
    lines = {line.get_label(): np.asarray(line.get_ydata()) for line in ax.get_lines()}
    area = {t: float(lines[t].mean()) for t in texts}  # ~ the mean score (taus span [0, 1])
    j_star, j_zero = refs["MR-v0"]["J_star"], refs["MR-v0"]["J_zero"]
    mean_score = {a: float(np.mean([(j_zero - j) / (j_zero - j_star) for j in js]))
                  for a, js in finals.items()}  # fmt: skip
    ranked = sorted(mean_score, key=mean_score.get)
    assert min(np.diff([mean_score[a] for a in ranked])) > 0.05, mean_score  # told apart
    assert sorted(area, key=area.get) == ranked, (area, mean_score)
    for text, handle in zip(texts, handles, strict=True):  # the legend's key is the line's
        line = next(x for x in ax.get_lines() if x.get_label() == text)
        assert to_hex(handle.get_color()) == to_hex(line.get_color()) == colors[text]


@pytest.mark.slow
def test_bench_with_a_suite_given_by_path_goes_through_every_step(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from test_bench import write_suite

    from switched_marl.bench.cli import main

    suite = write_suite(
        tmp_path,
        "mine",
        'envs = ["FO-v0"]\nalgorithms = ["alpha"]\nseeds = 1\nepisodes = 4\neval_every = 2\n',
    )
    argv = ["bench", "--suite", str(suite), "--store", str(tmp_path / "s.sqlite")]
    argv += ["--executor", "test_bench:fixture_execute", "--workers", "1"]
    assert main(argv) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "[1/1] FO-v0/alpha/s0: ok, J = " in out
    assert "plots: " in out and (tmp_path / "plots" / "mine" / "curves_FO-v0.png").is_file()
    index = tmp_path / "report" / "mine" / "index.html"
    assert out.splitlines()[-1] == f"report: {index}" and index.is_file()  # its last line
