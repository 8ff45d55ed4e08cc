"""The one training loop: budget, collection, divergence check, returns, evaluation cadence
and outputs, for 1..S seed slots trained side by side through an engine.

An engine (:class:`Engine`) holds what differs between ways of learning: the plain engine
(:mod:`~switched_marl.training.plain`) calls one algorithm's ``observe(batch)``, the row
engine (:mod:`~switched_marl.training.rows`) hands every batch to a row-native algorithm
that learns for S stacked rows at once. Everything else a run does is here, written once.

With ``checkpoint`` (engines that support it: the row engine), the loop writes the
whole training state at every evaluation on the cadence and resumes from that file when it
exists (:mod:`~switched_marl.training.checkpoint`).

A slot ends early, with ``summary["status"]`` recording why, on a non-finite loss
(``"nan_loss"``), a collected state beyond ``max_abs_state`` or non-finite
(``"diverged"``), an error raised by the env or the collector (``"env_error"``, every
running slot), an error raised by the algorithm's update (``"algorithm_error"``, every
running slot), or a callback's :meth:`Callbacks.stop_slot` (``"pruned"``).
"""

from __future__ import annotations

import dataclasses
import math
import random
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase

from switched_marl.algorithms.base import EnvLayout, TrainingStopped
from switched_marl.algorithms.evaluation import (
    Evaluation,
    evaluate,
    evaluate_batch,
    evaluate_last_iterate,
)
from switched_marl.training.env import next_observations
from switched_marl.training.outputs import (
    ProgressBar,
    TrainResult,
    curve_row,
    run_summary,
    write_curve,
    write_outputs,
)

__all__ = ["Callbacks", "Engine", "Slot", "StopSlot", "run_slots"]

#: ``stop(slot, status, message)``: end one slot early (its final evaluation is taken now).
StopSlot = Callable[[int, str, str], None]


class Engine(Protocol):
    """What the loop drives: the collection over every slot's env copies, and learning."""

    #: the env layout of the collected batches
    layout: EnvLayout
    #: env copies per slot (the run's ``num_envs``)
    copies: int

    def collector(self) -> Any:
        """The TorchRL collector over all slots' env copies (slot-major in batch dim 0)."""
        ...

    def observe(self, batch: TensorDictBase, stop: StopSlot) -> dict[str, float]:
        """Learn from a collected batch; metrics to log. Raise ``TrainingStopped`` to end
        every running slot, or call ``stop`` to end one."""
        ...

    def release(self, slot: int) -> None:
        """Slot ``slot`` has stopped: from now on its algorithm must not change."""
        ...

    def summary_extra(self, slot: int) -> dict[str, Any]:
        """Entries added to the slot's summary."""
        ...


class _AlgorithmFailed(Exception):
    """An exception raised inside the engine's ``observe`` (the algorithm), carried out of
    the collection loop so that it is not recorded as the env's."""


class Callbacks:
    """Hooks of the loop (no-ops here; subclass to measure, log or prune): called after
    each collected batch, after the engine observed it, after each evaluation, and
    (:meth:`stop_slot`) after each evaluation on the cadence to end a slot early."""

    def on_batch(self, batch: TensorDictBase) -> None:
        """A batch was collected (before the divergence check and ``observe``)."""

    def on_observed(self, metrics: dict[str, float]) -> None:
        """The engine has learnt from the latest batch."""

    def on_evaluated(self, slot: int, row: dict[str, Any]) -> None:
        """Slot ``slot`` was evaluated (``row``: its curve row)."""

    def stop_slot(self, slot: int, row: dict[str, Any]) -> bool:
        """After a cadence evaluation (every running slot has been evaluated, and
        :meth:`on_evaluated` called, before the first ``stop_slot`` of a checkpoint) of
        ``slot`` (``row``: its curve row): True ends the slot now, status ``"pruned"``."""
        return False

    def state(self) -> Any:
        """What these hooks must carry over a checkpoint (saved with it; None: nothing)."""
        return None

    def load_state(self, state: Any) -> None:
        """The run resumed from a checkpoint: :meth:`state` as it was saved there."""


@dataclass
class Slot:
    """One seed slot of a training group: its algorithm, outputs and bookkeeping."""

    seed: int
    algorithm: Any
    config: Any
    out: Path | None = None
    log: Any = None
    status: str = "running"
    message: str = ""
    curve: list[dict[str, Any]] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)
    #: the last iterate's latest evaluation (averaged policies only)
    last: Evaluation | None = None
    result: TrainResult | None = None


def run_slots(
    engine: Engine,
    slots: Sequence[Slot],
    *,
    system: Any,
    train_cfg: Any,
    meta: dict[str, Any],
    progress: bool = False,
    callbacks: Callbacks | None = None,
    checkpoint: Path | None = None,
) -> list[TrainResult]:
    """Train every slot to its budget (or its early stop); one result per slot, in order.

    ``meta``: the summary's ``name``, ``cls``, ``backend`` and ``preset``. ``progress``: a
    progress bar showing the first slot's evaluations. ``checkpoint``: a file to save the
    training state to at every cadence evaluation and to resume from (deleted when the
    run ends); an engine that cannot (its ``checkpoint_unsupported`` says why) trains
    without one, with a warning.
    """
    loop = _Loop(engine, list(slots), system, train_cfg, meta, progress, callbacks)
    if checkpoint is not None:
        reason = (
            engine.checkpoint_unsupported()
            if hasattr(engine, "checkpoint_unsupported")
            else f"the {type(engine).__name__} has no checkpoints"
        )
        if reason is None:
            loop.checkpoint = Path(checkpoint)
        else:  # the run trains as it would without one
            warnings.warn(f"{checkpoint}: not written: {reason}", stacklevel=2)
    return loop.run()


class _Loop:
    def __init__(
        self,
        engine: Engine,
        slots: list[Slot],
        system: Any,
        train_cfg: Any,
        meta: dict[str, Any],
        progress: bool,
        callbacks: Callbacks | None,
    ) -> None:
        self.engine, self.slots, self.system, self.cfg = engine, slots, system, train_cfg
        self.meta = meta
        self.callbacks = callbacks or Callbacks()
        self.bar = ProgressBar(train_cfg.episodes) if progress else None
        self.episodes = self.steps = 0
        self.eval_time = 0.0
        self.start = time.perf_counter()
        self.cpu_start = time.process_time()  # this process's CPU seconds (one thread)
        self.checkpoint: Path | None = None

    def running(self) -> list[int]:
        return [i for i, s in enumerate(self.slots) if s.status == "running"]

    def evaluations(self, indices: list[int]) -> list[Evaluation]:
        """Evaluate slots ``indices``: in one batched rollout when the engine acts for
        several slots at once (``act_rows``), else slot by slot; also each slot's last
        iterate (:attr:`Slot.last`)."""
        system, max_abs = self.system, self.cfg.max_abs_state
        t0 = time.perf_counter()
        act_rows = getattr(self.engine, "act_rows", None)
        if act_rows is None:
            evs = [evaluate(system, self.slots[i].algorithm, max_abs) for i in indices]
        else:
            act = lambda rows, obs, region: act_rows([indices[k] for k in rows], obs, region)  # noqa: E731
            evs = evaluate_batch(system, act, len(indices), max_abs)
        for i in indices:
            self.slots[i].last = evaluate_last_iterate(system, self.slots[i].algorithm, max_abs)
        self.eval_time += time.perf_counter() - t0
        return evs

    def record(self, indices: list[int], final: bool = False) -> list[Evaluation]:
        """Evaluate slots ``indices``, append their curve rows, write and log them."""
        evs = self.evaluations(indices)
        for i, ev in zip(indices, evs, strict=True):
            self._record_row(i, ev, final)
        return evs

    def _record_row(self, i: int, ev: Evaluation, final: bool) -> None:
        slot = self.slots[i]
        stats = slot.algorithm.agent_stats()
        wall_s = time.perf_counter() - self.start
        row = curve_row(ev, stats, self.episodes, self.steps, wall_s, slot.returns, slot.last)
        if not final or not slot.curve or slot.curve[-1]["episode"] != self.episodes:
            slot.curve.append(row)
        if slot.out is not None:  # rewritten at every evaluation, so long runs can be watched
            write_curve(slot.out, slot.curve)
        if slot.log is not None:
            for key in ("J", "gap", "normalized_score", "train_return"):
                if isinstance(row[key], float) and math.isfinite(row[key]):
                    slot.log.log_scalar(f"eval/{key}", row[key], step=self.steps)
            for agent, counts in stats.items():
                updates = counts.get("updates", 0)
                slot.log.log_scalar(f"agents/{agent}/updates", updates, step=self.steps)
        if self.bar is not None and i == 0:
            self.bar.show(self.episodes, ev)
        slot.returns.clear()
        self.callbacks.on_evaluated(i, row)

    def finish(self, i: int, status: str, message: str) -> None:
        """End slot ``i`` with ``status``: final evaluation, summary, outputs."""
        self.finish_all([i], status, message)

    def finish_all(self, indices: list[int], status: str, message: str) -> None:
        """End slots ``indices`` with ``status`` (their final evaluations batched)."""
        for i in indices:
            self.slots[i].status, self.slots[i].message = status, message
            self.engine.release(i)
        wall = time.perf_counter() - self.start
        cpu = time.process_time() - self.cpu_start
        for i, final in zip(indices, self.record(indices, final=True), strict=True):
            self._summarise(i, final, wall, cpu)

    def _summarise(self, i: int, final: Evaluation, wall: float, cpu: float) -> None:
        slot, status, message = self.slots[i], self.slots[i].status, self.slots[i].message
        summary = run_summary(
            system=self.system,
            seed=slot.seed,
            config=slot.config,
            train_cfg=self.cfg,
            status=status,
            message=message,
            episodes=self.episodes,
            steps=self.steps,
            wall=wall,
            train_wall=wall - self.eval_time,
            final=final,
            stats=slot.algorithm.agent_stats(),
            final_last=slot.last,
            **self.meta,
        )
        summary["cpu_time_s"] = round(cpu, 3)  # the process's, all its slots together
        summary.update(self.engine.summary_extra(i))
        slot.result = TrainResult(summary=summary, curve=slot.curve, algorithm=slot.algorithm)
        if slot.out is not None:
            write_outputs(slot.out, summary, slot.curve, slot.algorithm)
        log = slot.log
        if log is not None and hasattr(log, "experiment") and hasattr(log.experiment, "flush"):
            log.experiment.flush()

    def save(self, collector: Any, running: torch.Tensor, next_eval: int) -> None:
        """Write the training state to :attr:`checkpoint` (module docstring)."""
        from switched_marl.training.checkpoint import FORMAT, save_checkpoint

        slots = [
            {
                "status": s.status,
                "message": s.message,
                "curve": s.curve,
                "returns": s.returns,
                "last": None if s.last is None else dataclasses.asdict(s.last),
                "summary": None if s.result is None else s.result.summary,
            }
            for s in self.slots
        ]
        carrier = collector._carrier  # TorchRL's collector: the next step's input
        state = {
            "format": FORMAT,
            "fingerprint": self.engine.fingerprint(),
            "loop": {
                "episodes": self.episodes,
                "steps": self.steps,
                "next_eval": next_eval,
                "eval_time": self.eval_time,
                "elapsed": time.perf_counter() - self.start,
                "cpu_elapsed": time.process_time() - self.cpu_start,
                "running": running.clone(),
                "slots": slots,
            },
            "engine": self.engine.checkpoint_state(),
            "collector": {
                "carrier": carrier.to_dict(),
                "frames": collector._frames,
                "iter": collector._iter,
            },
            "rng": {"torch": torch.get_rng_state(), "python": random.getstate()},
            "callbacks": self.callbacks.state(),
        }
        if self.checkpoint is not None:
            save_checkpoint(self.checkpoint, state)

    def restore(self, collector: Any) -> tuple[torch.Tensor, int] | None:
        """Resume from :attr:`checkpoint` if it holds this run: ``(running returns, next
        evaluation)``, else None (a fresh run)."""
        from switched_marl.training.checkpoint import load_checkpoint

        if self.checkpoint is None:
            return None
        state = load_checkpoint(self.checkpoint, self.engine.fingerprint())
        if state is None:
            return None
        loop = state["loop"]
        self.episodes, self.steps = loop["episodes"], loop["steps"]
        self.eval_time = loop["eval_time"]
        self.start = time.perf_counter() - loop["elapsed"]
        self.cpu_start = time.process_time() - loop.get("cpu_elapsed", 0.0)
        self.engine.restore_state(state["engine"])
        for i, (slot, saved) in enumerate(zip(self.slots, loop["slots"], strict=True)):
            slot.status, slot.message = saved["status"], saved["message"]
            slot.curve, slot.returns = saved["curve"], saved["returns"]
            slot.last = None if saved["last"] is None else Evaluation(**saved["last"])
            if saved["summary"] is not None:
                slot.result = TrainResult(saved["summary"], slot.curve, slot.algorithm)
            elif slot.status != "running":  # pragma: no cover - finish() sets the result
                raise RuntimeError(f"{self.checkpoint}: slot {i} stopped without a result")
        saved = state["collector"]
        collector._carrier.update(saved["carrier"])
        collector._frames, collector._iter = saved["frames"], saved["iter"]
        torch.set_rng_state(state["rng"]["torch"])
        random.setstate(state["rng"]["python"])
        self.callbacks.load_state(state["callbacks"])
        return loop["running"], loop["next_eval"]

    def account(
        self, batch: TensorDictBase, running: torch.Tensor, group: str, copies: int
    ) -> torch.Tensor:
        """Count the batch's steps and finished episodes; per env copy, sum the training
        return (``running``, shape (slots, copies)) and hand finished ones to the slots.
        Returns the batch's done flags, shape (slots, copies, T)."""
        n = len(self.slots)
        reward = batch["next", group, "reward"][..., 0, 0].reshape(n, copies, -1)
        done = batch["next", "done"].reshape(n, copies, -1)
        self.steps += reward.shape[1] * reward.shape[2]
        for t in range(reward.shape[2]):
            running += reward[..., t].double()
            finished = done[..., t]
            if bool(finished.any()):
                if not bool(finished.all()):
                    raise RuntimeError("the env copies left step")
                for i in self.running():
                    self.slots[i].returns.extend(running[i].tolist())
                running.zero_()
                self.episodes += copies
        return done

    def start_or_resume(self, collector: Any, copies: int) -> tuple[torch.Tensor, int]:
        """Resume from the checkpoint, or evaluate the initial policies (the baseline every
        curve starts from): the running returns per env copy and the next evaluation."""
        self.start, self.cpu_start = time.perf_counter(), time.process_time()
        resumed = self.restore(collector)
        if resumed is not None:
            return resumed
        self.record(list(range(len(self.slots))))
        return torch.zeros(len(self.slots), copies, dtype=torch.float64), (
            self.cfg.eval_every or self.cfg.episodes
        )

    def run(self) -> list[TrainResult]:
        cfg, engine, n = self.cfg, self.engine, len(self.slots)
        collector = engine.collector()
        copies = int(engine.copies)
        dim = self.system.state_dim + 1
        running, next_eval = self.start_or_resume(collector, copies)
        group = engine.layout.groups[0]
        logged = any(slot.log is not None for slot in self.slots)
        try:
            for batch in collector:
                self.callbacks.on_batch(batch)
                x = next_observations(batch, engine.layout)
                # one check over all slots per batch; slot by slot only when it fails
                if not bool(torch.isfinite(x).all()) or bool(
                    x[..., :-1].abs().max() > cfg.max_abs_state
                ):
                    x = x.reshape(n, -1, dim)
                    bad = ~torch.isfinite(x).flatten(1).all(1)
                    bad |= x[..., :-1].abs().flatten(1).amax(1) > cfg.max_abs_state
                    for i in self.running():
                        if bool(bad[i]):
                            self.finish(i, "diverged", f"state left |x| <= {cfg.max_abs_state}")
                    if not self.running():
                        break
                try:
                    metrics = engine.observe(batch, self.finish)
                except TrainingStopped:
                    raise
                except Exception as exc:  # the algorithm's fault, not the env's
                    raise _AlgorithmFailed(f"{type(exc).__name__}: {exc}") from exc
                self.callbacks.on_observed(metrics)
                if not self.running():
                    break
                done = self.account(batch, running, group, copies)
                if metrics and logged and bool(done.any()):
                    for i in self.running():
                        if self.slots[i].log is not None:
                            for key, value in metrics.items():
                                self.slots[i].log.log_scalar(f"train/{key}", value, step=self.steps)
                if self.bar is not None:
                    self.bar.advance(self.episodes)
                if self.episodes >= cfg.episodes:
                    break
                if self.episodes >= next_eval:
                    # every slot is evaluated before any is asked about, so a callback can
                    # decide for a whole group (a tuner pruning a trial on its seeds' mean)
                    self.record(self.running())
                    for i in self.running():
                        if self.callbacks.stop_slot(i, self.slots[i].curve[-1]):
                            message = f"stopped by a callback after {self.episodes} episodes"
                            self.finish(i, "pruned", message)
                    if not self.running():
                        break
                    next_eval += cfg.eval_every or cfg.episodes
                    if self.checkpoint is not None:
                        self.save(collector, running, next_eval)
        except TrainingStopped as exc:
            self.finish_all(self.running(), exc.reason, str(exc))
        except _AlgorithmFailed as exc:
            self.finish_all(self.running(), "algorithm_error", str(exc))
        except (ValueError, RuntimeError) as exc:
            self.finish_all(self.running(), "env_error", f"{type(exc).__name__}: {exc}")
        finally:
            collector.shutdown()
        self.finish_all(self.running(), "completed", "")
        if self.checkpoint is not None:
            self.checkpoint.unlink(missing_ok=True)
        if self.bar is not None:
            self.bar.close()
        return [s.result for s in self.slots if s.result is not None]
