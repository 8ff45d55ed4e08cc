"""Seals on training checkpoints: a checkpoint is resumed from only if this store wrote it.

The name of a benchmark group's checkpoint (``<store>.checkpoints/<digest>.pt``) follows
from public run keys, so anyone who can write that folder could plant a file there for
the next ``bench`` to load. Each checkpoint therefore gets a seal beside it
(``<digest>.pt.seal``): the run keys it belongs to, the sha256 of its bytes, and an HMAC of
both under a secret kept in the store (``meta.checkpoint_key``; the tuner keeps its own in
the study). Before a run resumes, :func:`admit` checks the seal; a file without a valid
seal is moved aside unread, with a one-line warning, and the run starts from the
beginning. The file itself is read with ``torch.load(weights_only=True)`` in any case.

The training loop writes the checkpoint; :class:`SealingCallbacks` seals each new version
at the loop's next hook (the next batch), so a process killed between the two leaves an
unsealed file: that run starts again, nothing wrong is loaded.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import time
import warnings
from pathlib import Path
from typing import Any

from switched_marl.training.loop import Callbacks

__all__ = ["SealingCallbacks", "admit", "new_key", "seal_path", "verify", "write_seal"]


def new_key() -> str:
    """A fresh secret for sealing checkpoints (hex)."""
    return secrets.token_hex(32)


def seal_path(checkpoint: Path) -> Path:
    """Where the seal of ``checkpoint`` is kept."""
    return checkpoint.with_name(f"{checkpoint.name}.seal")


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _mac(key: str, owner: str, sha256: str) -> str:
    return hmac.new(bytes.fromhex(key), f"{owner}\n{sha256}".encode(), "sha256").hexdigest()


def write_seal(checkpoint: Path, owner: str, key: str) -> None:
    """Seal the current bytes of ``checkpoint`` as belonging to ``owner`` (its run keys)."""
    sha = _digest(checkpoint)
    body = json.dumps({"owner": owner, "sha256": sha, "mac": _mac(key, owner, sha)})
    target = seal_path(checkpoint)
    tmp = target.with_name(f"{target.name}.tmp{os.getpid()}")
    tmp.write_text(body, encoding="utf-8")
    os.replace(tmp, target)


def verify(checkpoint: Path, owner: str, key: str) -> str | None:
    """Why ``checkpoint`` may not be loaded for ``owner``, or None when its seal holds."""
    try:
        seal = json.loads(seal_path(checkpoint).read_text(encoding="utf-8"))
    except FileNotFoundError:
        return "it has no seal: this store did not write it"
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return f"its seal is unreadable ({type(exc).__name__})"
    if not isinstance(seal, dict) or not all(
        isinstance(seal.get(k), str) for k in ("owner", "sha256", "mac")
    ):
        return "its seal is not a seal"
    if not hmac.compare_digest(seal["mac"], _mac(key, seal["owner"], seal["sha256"])):
        return "its seal was not made with this store's key"
    if seal["owner"] != owner:
        return "it is sealed for other runs"
    if not hmac.compare_digest(seal["sha256"], _digest(checkpoint)):
        return "its content differs from what was sealed"
    return None


def admit(checkpoint: Path, owner: str, key: str) -> bool:
    """Before a run resumes from ``checkpoint``: True if it may (no file, or a valid seal);
    otherwise the file is moved aside unread with a one-line warning, and False."""
    if not checkpoint.exists():
        seal_path(checkpoint).unlink(missing_ok=True)
        return True
    why = verify(checkpoint, owner, key)
    if why is None:
        return True
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    aside = checkpoint.with_name(f"{checkpoint.name}.refused-{stamp}")
    os.replace(checkpoint, aside)
    seal_path(checkpoint).unlink(missing_ok=True)
    warnings.warn(
        f"{checkpoint}: refused, not loaded ({why}); moved aside to {aside.name}, "
        "the run starts from the beginning",
        stacklevel=2,
    )
    return False


class SealingCallbacks(Callbacks):
    """The loop's hooks ``inner`` (or none), sealing each new version of ``checkpoint``
    for ``owner`` at the next hook after the loop wrote it."""

    def __init__(self, inner: Callbacks | None, checkpoint: Path, owner: str, key: str) -> None:
        self.inner = inner if inner is not None else Callbacks()
        self.checkpoint, self.owner, self.key = checkpoint, owner, key
        self._sealed: tuple[int, int, int] | None = None

    def _seal(self) -> None:
        try:
            st = self.checkpoint.stat()
        except OSError:
            return
        version = (st.st_ino, st.st_size, st.st_mtime_ns)
        if version != self._sealed:
            write_seal(self.checkpoint, self.owner, self.key)
            self._sealed = version

    def on_batch(self, batch: Any) -> None:
        """Seal a checkpoint written since the last hook, then the inner hook."""
        self._seal()
        self.inner.on_batch(batch)

    def on_observed(self, metrics: dict[str, float]) -> None:
        """The inner hook."""
        self.inner.on_observed(metrics)

    def on_evaluated(self, slot: int, row: dict[str, Any]) -> None:
        """Seal a checkpoint written since the last hook, then the inner hook."""
        self._seal()
        self.inner.on_evaluated(slot, row)

    def stop_slot(self, slot: int, row: dict[str, Any]) -> bool:
        """The inner hook's answer."""
        return self.inner.stop_slot(slot, row)

    def state(self) -> Any:
        """The inner hook's state."""
        return self.inner.state()

    def load_state(self, state: Any) -> None:
        """The inner hook's state, loaded."""
        self.inner.load_state(state)
