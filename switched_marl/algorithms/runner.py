"""The training runner: env, collector, algorithm, evaluation, logging and outputs.

:func:`train` is what ``switched-marl train`` calls and what benchmarks call; it drives any
:class:`~switched_marl.algorithms.base.Algorithm` the same way. Outputs in ``out``:

- ``curve.csv`` / ``curve.json``: one row per evaluation (episode, env steps, updates,
  wall time, J, gap, normalised score, modes, switching times, mean training return);
- ``policy.pt``: ``algorithm.state_dicts()`` (load with ``torch.load(..., weights_only=True)``);
- ``summary.json``: configs, stop reason, final evaluation, per-agent counts, throughput;
- ``logs/``: TorchRL logger output (CSV by default).

A run ends early, with ``summary["status"]`` recording why, on a non-finite loss
(``"nan_loss"``), a collected state beyond ``max_abs_state`` or non-finite
(``"diverged"``), or an error raised by the env (``"env_error"``).
"""

from __future__ import annotations

import contextlib
import csv
import ctypes
import dataclasses
import json
import math
import random
import sys
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from switched_marl.algorithms.base import Algorithm, TrainingStopped
from switched_marl.algorithms.evaluation import Evaluation, evaluate, evaluate_last_iterate
from switched_marl.algorithms.presets import default_preset_path, resolve
from switched_marl.algorithms.registry import get_algorithm
from switched_marl.algorithms.transitions import EnvLayout
from switched_marl.catalogue import load_system
from switched_marl.systems.system import SwitchedSystem

__all__ = [
    "LOGGERS",
    "TrainResult",
    "curve_row",
    "denormals_flushed",
    "keep_heap",
    "make_env",
    "make_logger",
    "next_observations",
    "resolve_algorithm",
    "run_summary",
    "train",
    "training_numerics",
    "with_env_transforms",
    "write_outputs",
]

LOGGERS = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}


def make_env(
    env_id: str | SwitchedSystem,
    backend: str = "native",
    *,
    random_x0: bool = False,
    batch_size: tuple[int, ...] = (),
    seed: int | None = None,
    group_map: Any = "one_group_per_agent",
) -> Any:
    """The TorchRL env of ``env_id``: the fast native env or the PettingZoo AEC env.

    ``backend="pettingzoo"`` wraps the real AEC env in ``torchrl.envs.PettingZooWrapper``
    (same key layout, ~400 steps/s, unbatched only). ``"native"`` falls back to it, with a
    warning, while the native env module is not available.

    ``group_map`` picks the key layout of either backend: ``"one_group_per_agent"``
    (default: one group per region) or ``"all_in_one_group"`` (one group ``"agents"`` with
    an agent dimension, agent i = region i), or the ``torchrl.envs.utils.MarlGroupMapType``
    member of that name (passed to the wrapper as that member). Anything else raises
    ``ValueError``. ``EnvLayout.of(env, region_names)`` reads the layout back.
    """
    if backend not in ("native", "pettingzoo"):
        raise ValueError(f"backend must be 'native' or 'pettingzoo', got {backend!r}")
    from torchrl.envs.utils import MarlGroupMapType

    if isinstance(group_map, MarlGroupMapType):
        group_map = group_map.name.lower()
    if group_map not in ("one_group_per_agent", "all_in_one_group"):
        raise ValueError(
            f"{getattr(env_id, 'id', env_id)}: group_map must be 'one_group_per_agent', "
            f"'all_in_one_group' or a MarlGroupMapType member, got {group_map!r}"
        )
    env: Any = None
    if backend == "native":
        try:
            from switched_marl.envs.torchrl_env import SwitchedTorchEnv
        except ImportError as exc:
            warnings.warn(
                f"native TorchRL env unavailable ({exc}); using the PettingZoo backend",
                stacklevel=2,
            )
        else:
            env = SwitchedTorchEnv(
                env_id, batch_size=batch_size, random_x0=random_x0, group_map=group_map
            )
    if env is None:
        if batch_size:
            raise ValueError("the PettingZoo backend is unbatched; use batch_size=()")
        from torchrl.envs import PettingZooWrapper

        from switched_marl.envs import aec_env

        env = PettingZooWrapper(
            aec_env(env_id, random_x0=random_x0),
            use_mask=True,
            categorical_actions=False,
            group_map=MarlGroupMapType[group_map.upper()],
        )
    if seed is not None:
        env.set_seed(seed)
    return env


def with_env_transforms(env: Any, algorithm: Any) -> Any:
    """``env`` with the algorithm's ``env_transforms()`` appended (an optional protocol
    method, e.g. TorchRL's ``InitTracker`` for OU noise), or ``env`` itself if none."""
    transforms = algorithm.env_transforms() if hasattr(algorithm, "env_transforms") else []
    if not transforms:
        return env
    from torchrl.envs import Compose, TransformedEnv

    return TransformedEnv(env, Compose(*transforms))


def next_observations(batch: TensorDictBase, layout: EnvLayout) -> torch.Tensor:
    """The next observations of every group (one per region) or agent (stacked) of a
    collected batch, stacked (the divergence check reads them all)."""
    if layout.is_stacked:
        return batch["next", layout.groups[0], "observation"]
    return torch.stack([batch["next", g, "observation"] for g in layout.groups], 1)


def make_logger(kind: str, log_dir: Path, name: str) -> Any:
    """A TorchRL logger (``csv``, ``tensorboard``, ``wandb``, ``mlflow``).

    Raises ``ImportError`` with an install hint when the logger's package is missing.
    """
    if kind not in LOGGERS:
        raise ValueError(f"logger must be one of {', '.join(LOGGERS)}, got {kind!r}")
    package = LOGGERS[kind]
    if package is not None:
        import importlib.util

        if importlib.util.find_spec(package) is None:
            raise ImportError(
                f"--logger {kind} needs the {package!r} package: pip install {package}"
            )
    from torchrl.record.loggers import get_logger

    return get_logger(kind, logger_name=str(log_dir), experiment_name=name)


@dataclass
class TrainResult:
    """What :func:`train` returns: the summary dict, the evaluation curve, the algorithm."""

    summary: dict[str, Any]
    curve: list[dict[str, Any]]
    algorithm: Any


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    return obj


def train(
    env_id: str,
    algo: str | type = "smaddpg",
    *,
    seed: int = 0,
    preset: str | Path | None = "auto",
    overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
    backend: str = "native",
    out: str | Path | None = None,
    logger: str | None = "csv",
    progress: bool = False,
    threads: int | None = 1,
    algorithm: Algorithm | None = None,
    flush_denormal: bool = True,
) -> TrainResult:
    """Train ``algo`` on ``env_id`` and evaluate it by the common protocol.

    Args:
        env_id: catalogue id, e.g. ``"FO-v0"``.
        algo: registry name, ``module:Class``, or an algorithm class.
        seed: seeds torch, Python and the env; the same seed gives the same run.
        preset: a preset file, ``"auto"`` (``algorithms/<algo>.toml`` if present), or None.
        overrides: algorithm config fields overriding the preset.
        train_overrides: :class:`~switched_marl.algorithms.base.TrainConfig` overrides.
        backend: ``"native"`` or ``"pettingzoo"`` (see :func:`make_env`).
        out: output folder (nothing is written when None).
        logger: TorchRL logger kind (used only with ``out``), or None.
        progress: show a rich progress bar with the latest J and gap.
        threads: torch intra-op threads during the run (1 is fastest for these small
            networks, especially on a shared machine); None leaves torch's setting.
        algorithm: an already built algorithm (its config is then taken as given).
        flush_denormal: flush denormal floats to zero during the run (see
            :func:`training_numerics`; the default, and the same results in practice).
    """
    cls, name, preset = resolve_algorithm(algo, preset)
    config, train_cfg = resolve(cls.config_class, env_id, preset, overrides, train_overrides)
    system = train_cfg.training_system(load_system(env_id))
    with training_numerics(threads, flush_denormal):
        random.seed(seed)
        torch.manual_seed(seed)
        if algorithm is None:
            algorithm = cls(system, config, seed=seed)
        else:
            config = algorithm.config  # type: ignore[attr-defined]
        return _run(
            system,
            name,
            cls,
            algorithm,
            config,
            train_cfg,
            seed,
            backend,
            out,
            logger,
            progress,
            preset,
        )


def denormals_flushed() -> bool:
    """Whether torch's CPU arithmetic on this thread flushes denormal floats to zero."""
    # with flushing on, the float32 product below (2^-139, a denormal) comes out as 0
    return float(torch.tensor([2.0**-140], dtype=torch.float32).mul(2.0)) == 0.0


#: glibc's ``mallopt`` parameters (``malloc.h``) and the values :func:`keep_heap` sets: the
#: largest mmap threshold glibc accepts on 64-bit systems, and a trim threshold well above
#: a training process's churn.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD = 32 * 1024 * 1024
_TRIM_THRESHOLD = 256 * 1024 * 1024
_heap_kept = False


def keep_heap() -> bool:
    """Keep freed memory in this process's heap (glibc ``mallopt``); True where applied.

    A training step allocates and frees the same few hundred tensors again and again,
    many of them 0.1-2 MB (a round's gathered parameter rows, activations, gradients).
    glibc serves those from fresh ``mmap`` pages or trims them off the heap top when they
    are freed, so the next step touches new pages, each a page fault (and, in a VM, an
    exit to the host): 5.1 million minor faults in a 10-episode MR-v0 SMADDPG lockstep
    run of 10 seeds, against 52 thousand with the heap kept, which took 48.9 s instead of
    56.0 s (``benchmarks/results/perf/lockstep_levers_mr_ddpg_smaddpg.md``; the gain
    differs by configuration, 0-13 % there). This sets glibc's mmap threshold to 32 MiB
    (its largest) and its trim threshold to 256 MiB, the effect of the
    ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` variables, for the rest of the
    process: the resident size stays near its peak (the same peak). No result changes.
    Elsewhere (no glibc) it does nothing and returns False.
    """
    global _heap_kept
    if _heap_kept:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD) == 1
    ok = mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1 and ok
    _heap_kept = ok
    return ok


@contextlib.contextmanager
def training_numerics(threads: int | None = 1, flush_denormal: bool = True) -> Iterator[None]:
    """torch's intra-op threads and denormal flushing for a training run; both restored.
    Also keeps freed memory in the heap (:func:`keep_heap`, process-wide, not undone).

    ``threads``: intra-op threads (None leaves torch's setting). ``flush_denormal``: turn
    on flush-to-zero for the run (``torch.set_flush_denormal``, on this thread: the
    training loop's, which with one intra-op thread is every op's); False leaves the
    thread's setting as it is.

    Why: a ReLU unit that stops receiving gradient (a dead unit) leaves its Adam moments
    decaying geometrically, and float32 rounding then holds them at a few units of the
    smallest denormal forever (``0.9 * 4 ulp`` rounds back to ``4 ulp``). Arithmetic on
    denormals takes a slow microcode path on x86: 13 % of the Adam moments of FO-v0
    DDPG were denormal after 6k updates, and a fused Adam step with 10 % denormal moments
    took 11x as long (``benchmarks/perf/denormals.py``). Flushing changes only values
    below 1.2e-38 (float32), whose contributions to the parameters are below their
    rounding: runs come out bitwise the same in the cases measured there and in
    ``tests/test_algorithms.py``.
    """
    old_threads = torch.get_num_threads()
    old_flush = denormals_flushed()
    keep_heap()
    if threads is not None:
        torch.set_num_threads(threads)
    if flush_denormal:
        torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_num_threads(old_threads)
        torch.set_flush_denormal(old_flush)


def resolve_algorithm(algo: str | type, preset: str | Path | None) -> tuple[type, str, Any]:
    """``(class, name, preset path)`` of ``algo`` as :func:`train` resolves them.

    ``preset="auto"`` becomes ``algorithms/<name>.toml`` for a registry name (None for a
    class or ``module:Class``).
    """
    cls = get_algorithm(algo) if isinstance(algo, str) else algo
    name = algo if isinstance(algo, str) else cls.__name__.lower()
    if preset == "auto":
        preset = default_preset_path(name) if isinstance(algo, str) and ":" not in algo else None
    return cls, name, preset


def curve_row(
    ev: Evaluation,
    stats: dict[str, dict[str, int]],
    episodes: int,
    steps: int,
    wall_s: float,
    returns: list[float],
    last: Evaluation | None = None,
) -> dict[str, Any]:
    """One ``curve.csv`` row: an evaluation ``ev`` after ``episodes`` episodes (and, for
    an algorithm that evaluates an averaged policy, ``J_last`` and ``gap_last`` of its
    last iterate ``last``)."""
    row = {
        "episode": episodes,
        "env_steps": steps,
        "updates": sum(s.get("updates", 0) for s in stats.values()),
        "wall_s": round(wall_s, 3),
        "J": ev.J,
        "gap": ev.gap,
        "normalized_score": ev.normalized_score,
        "modes": "-".join(ev.modes),
        "switching_times": " ".join(f"{t:g}" for t in ev.switching_times),
        "train_return": sum(returns) / len(returns) if returns else None,
    }
    if last is not None:
        row.update(J_last=last.J, gap_last=last.gap)
    return row


def run_summary(
    *,
    system: Any,
    name: str,
    cls: type,
    seed: int,
    backend: str,
    preset: Any,
    config: Any,
    train_cfg: Any,
    status: str,
    message: str,
    episodes: int,
    steps: int,
    wall: float,
    train_wall: float,
    final: Evaluation,
    stats: dict[str, dict[str, int]],
    final_last: Evaluation | None = None,
) -> dict[str, Any]:
    """The ``summary.json`` dict of one run (see the module docstring)."""
    updates = sum(s.get("updates", 0) for s in stats.values())
    train_wall = max(train_wall, 1e-9)
    out = {
        "env": system.id,
        "algorithm": name,
        "algorithm_class": f"{cls.__module__}:{cls.__qualname__}",
        "seed": seed,
        "backend": backend,
        "preset": str(preset) if preset else None,
        "config": dataclasses.asdict(config),
        "train": dataclasses.asdict(train_cfg),
        "status": status,
        "message": message,
        "episodes": episodes,
        "env_steps": steps,
        "updates": updates,
        "wall_time_s": round(wall, 3),
        "updates_per_s": round(updates / train_wall, 2),
        "env_steps_per_s": round(steps / train_wall, 2),
        "final": final.to_dict(),
        "agents": stats,
        "versions": _versions(),
    }
    if final_last is not None:  # the last iterate of an averaged policy (evaluation.py)
        out["final_last_iterate"] = final_last.to_dict()
    return out


def _run(
    system,
    name,
    cls,
    algorithm,
    config,
    train_cfg,
    seed,
    backend,
    out,
    logger_kind,
    progress,
    preset,
) -> TrainResult:
    from torchrl.collectors import Collector

    out_dir = Path(out) if out is not None else None
    log = None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        if logger_kind:
            log = make_logger(logger_kind, out_dir / "logs", f"{system.id}-{name}-s{seed}")
    n_envs = int(train_cfg.num_envs)
    env = make_env(
        system,
        backend,
        random_x0=train_cfg.random_x0,
        batch_size=(n_envs,) if n_envs > 1 else (),
        seed=seed,
        group_map=getattr(algorithm, "group_map", "one_group_per_agent"),
    )
    env = with_env_transforms(env, algorithm)
    layout = EnvLayout.of(env, system.region_names)
    frames = int(config.frames_per_batch) * n_envs
    total = -(-train_cfg.episodes // n_envs) * n_envs * system.horizon
    total_frames = -(-total // frames) * frames
    if hasattr(algorithm, "set_training_budget"):  # optional: progress-driven schedules
        algorithm.set_training_budget(total_frames)
    collector = Collector(
        env,
        algorithm.exploration_policy(env),
        frames_per_batch=frames,
        total_frames=total_frames,
        auto_register_policy_transforms=False,
    )
    curve: list[dict[str, Any]] = []
    status, message = "completed", ""
    episodes = steps = 0
    returns: list[float] = []
    running = torch.zeros(n_envs, dtype=torch.float64)
    next_eval = train_cfg.eval_every or train_cfg.episodes
    start = time.perf_counter()
    eval_time = 0.0
    bar = _Progress(train_cfg.episodes) if progress else None

    final_last: Evaluation | None = None  # the last iterate, for an averaged policy

    def record(final: bool = False) -> Evaluation:
        nonlocal eval_time, final_last
        t0 = time.perf_counter()
        ev = evaluate(system, algorithm, train_cfg.max_abs_state)
        final_last = evaluate_last_iterate(system, algorithm, train_cfg.max_abs_state)
        eval_time += time.perf_counter() - t0
        stats = algorithm.agent_stats()
        wall_s = time.perf_counter() - start
        row = curve_row(ev, stats, episodes, steps, wall_s, returns, final_last)
        if not final or not curve or curve[-1]["episode"] != episodes:
            curve.append(row)
        if out_dir is not None:  # rewritten at every evaluation, so long runs can be watched
            _write_curve(out_dir, curve)
        if log is not None:
            for key in ("J", "gap", "normalized_score", "train_return"):
                if isinstance(row[key], float) and math.isfinite(row[key]):
                    log.log_scalar(f"eval/{key}", row[key], step=steps)
            for agent, counts in stats.items():
                log.log_scalar(f"agents/{agent}/updates", counts.get("updates", 0), step=steps)
        if bar is not None:
            bar.show(episodes, ev)
        returns.clear()
        return ev

    record()  # the initial policy: the baseline every learning curve starts from
    try:
        for batch in collector:
            next_obs = next_observations(batch, layout)
            if not bool(torch.isfinite(next_obs).all()) or bool(
                next_obs[..., :-1].abs().max() > train_cfg.max_abs_state
            ):
                raise TrainingStopped("diverged", f"state left |x| <= {train_cfg.max_abs_state}")
            metrics = algorithm.observe(batch)
            # Per-episode training returns, one running sum per env copy: (copies, T).
            reward = batch["next", layout.groups[0], "reward"][..., 0, 0].reshape(n_envs, -1)
            done = batch["next", "done"].reshape(n_envs, -1)
            steps += reward.numel()
            for t in range(reward.shape[1]):
                running += reward[:, t].double()
                finished = done[:, t]
                if bool(finished.any()):
                    returns.extend(running[finished].tolist())
                    running[finished] = 0.0
                    episodes += int(finished.sum())
            if log is not None and metrics and bool(done.any()):
                for key, value in metrics.items():
                    log.log_scalar(f"train/{key}", value, step=steps)
            if bar is not None:
                bar.advance(episodes)
            if episodes >= train_cfg.episodes:
                break
            if episodes >= next_eval:
                record()
                next_eval += train_cfg.eval_every or train_cfg.episodes
    except TrainingStopped as exc:
        status, message = exc.reason, str(exc)
    except (ValueError, RuntimeError) as exc:
        status, message = "env_error", f"{type(exc).__name__}: {exc}"
    finally:
        collector.shutdown()
    wall = time.perf_counter() - start
    final = record(final=True)
    if bar is not None:
        bar.close()
    summary = run_summary(
        system=system,
        name=name,
        cls=cls,
        seed=seed,
        backend=backend,
        preset=preset,
        config=config,
        train_cfg=train_cfg,
        status=status,
        message=message,
        episodes=episodes,
        steps=steps,
        wall=wall,
        train_wall=wall - eval_time,
        final=final,
        stats=algorithm.agent_stats(),
        final_last=final_last,
    )
    if out_dir is not None:
        write_outputs(out_dir, summary, curve, algorithm)
    if log is not None and hasattr(log, "experiment") and hasattr(log.experiment, "flush"):
        log.experiment.flush()
    return TrainResult(summary=summary, curve=curve, algorithm=algorithm)


def _versions() -> dict[str, str]:
    import torchrl

    import switched_marl

    return {
        "switched_marl": getattr(switched_marl, "__version__", "unknown"),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
    }


def _write_curve(out_dir: Path, curve: list[dict]) -> None:
    (out_dir / "curve.json").write_text(json.dumps(_jsonable(curve), indent=2) + "\n")
    with open(out_dir / "curve.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(curve[0]) if curve else ["episode"])
        writer.writeheader()
        writer.writerows(curve)


def write_outputs(out_dir: Path, summary: dict, curve: list[dict], algorithm: Any) -> None:
    """Write ``summary.json``, ``curve.csv``/``.json`` and ``policy.pt`` into ``out_dir``."""
    (out_dir / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2) + "\n")
    _write_curve(out_dir, curve)
    torch.save(algorithm.state_dicts(), out_dir / "policy.pt")


class _Progress:
    """A rich progress bar over episodes that shows the latest evaluation's J and gap."""

    def __init__(self, episodes: int) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._bar = Progress(
            TextColumn("[bold]train"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[score]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
        )
        self._task = self._bar.add_task("train", total=episodes, score="J=?")
        self._bar.start()

    def advance(self, episodes: int) -> None:
        self._bar.update(self._task, completed=episodes)

    def show(self, episodes: int, ev: Evaluation) -> None:
        gap = f" gap={100 * ev.gap:.2f}%" if ev.gap is not None else ""
        self._bar.update(self._task, completed=episodes, score=f"J={ev.J:.4f}{gap}")

    def close(self) -> None:
        self._bar.stop()
