"""What one benchmark run is (:class:`RunSpec`) and what it produced (:class:`RunOutcome`).

These two dataclasses are the whole contract between the runner, the results store and an
executor (``execute_run`` in :mod:`switched_marl.bench.execute`, or any callable with the
same signature). They hold only plain values, so they pickle across worker processes.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["RunOutcome", "RunSpec", "canonical_json", "sha256_text"]


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace: the input of every hash in the suite."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)


def sha256_text(text: str) -> str:
    """Hex sha256 of ``text`` (UTF-8)."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class RunSpec:
    """One run of a suite: an algorithm trained on an env with one seed.

    Attributes:
        suite: name of the suite the run belongs to (part of the store's unique key).
        env_id: catalogue id (``"FO-v0"``).
        algo: algorithm name from the registry, or ``module:Class`` for a plug-in.
        seed: the run's seed.
        episodes: training budget in episodes.
        eval_every: evaluate the deterministic policy every this many episodes (and at the
            end); 0 evaluates only at the end.
        preset: name of the algorithm preset to start from (``None``: the algorithm's
            defaults plus its per-env overrides).
        overrides: config fields overriding the preset (plain TOML values).
        train: run settings (``TrainConfig`` fields such as ``num_envs``) besides the
            budget and the evaluation interval, which have their own attributes.
        config_hash: sha256 over everything that determines the run except the seed (set
            by the suite loader, see :func:`switched_marl.bench.suite.config_hash`).
    """

    suite: str
    env_id: str
    algo: str
    seed: int
    episodes: int
    eval_every: int
    preset: str | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    train: dict[str, Any] = field(default_factory=dict)
    config_hash: str = ""

    @property
    def key(self) -> tuple[str, str, str, int, str]:
        """The store's unique key ``(suite, env, algo, seed, config_hash)``."""
        return (self.suite, self.env_id, self.algo, self.seed, self.config_hash)

    @property
    def label(self) -> str:
        """Short human name (``FO-v0/smaddpg/s0``)."""
        return f"{self.env_id}/{self.algo}/s{self.seed}"

    def config(self) -> dict[str, Any]:
        """The run's configuration as plain values (stored as JSON next to the run)."""
        data = asdict(self)
        data.pop("config_hash")
        data.pop("suite")
        data.pop("seed")
        return data


@dataclass
class RunOutcome:
    """What a run produced. ``status`` is ``"ok"`` or ``"failed"`` (then ``reason`` says why).

    Attributes:
        status: ``"ok"`` or ``"failed"``.
        final_J: cost J of the final deterministic policy from the card's x0 (float64);
            ``None`` on every failed run (a J it reached goes to ``extra["J_at_failure"]``).
        curve: the evaluation curve ``[(episode, J), ...]`` (episode = training episodes done).
        wall_time_s: seconds the run took inside its worker.
        reason: short machine-readable failure word (``"diverged"``, ``"nan_loss"``,
            ``"exception"``, ``"worker_died"``, ...); empty when ok.
        message: the failure message (a traceback tail for exceptions).
        agent_stats: per agent (region name or ``"all"``): counts such as ``turns``,
            ``transitions``, ``updates``, ``skipped_updates``.
        extra: anything else the executor reports (mode sequence, switching times, ...);
            stored as JSON.
    """

    status: str
    final_J: float | None = None
    curve: list[tuple[int, float]] = field(default_factory=list)
    wall_time_s: float = 0.0
    reason: str = ""
    message: str = ""
    agent_stats: dict[str, dict[str, int]] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.status not in ("ok", "failed"):
            raise ValueError(f"RunOutcome.status must be 'ok' or 'failed', got {self.status!r}")
        if self.status == "ok" and (self.final_J is None or not math.isfinite(self.final_J)):
            # A non-finite cost is a divergence, never a result.
            self.status, self.reason = "failed", self.reason or "diverged"
            self.message = self.message or f"final J is {self.final_J!r}"
        if self.status == "failed" and self.final_J is not None:
            # a failed row has no final J (whoever made it): the J reached is kept apart
            self.extra = {
                **self.extra,
                "J_at_failure": self.extra.get("J_at_failure", self.final_J),
            }
            self.final_J = None

    @classmethod
    def failed(cls, reason: str, message: str, wall_time_s: float = 0.0) -> RunOutcome:
        """A failed outcome with ``reason`` and ``message``."""
        return cls(status="failed", reason=reason, message=message, wall_time_s=wall_time_s)
