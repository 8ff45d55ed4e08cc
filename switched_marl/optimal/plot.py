"""Plot of the reference optimum: u*(t), x*(t) and, for 2-D systems, the partition."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from switched_marl.systems import SwitchedSystem

__all__ = ["plot_optimum"]


def plot_optimum(system: SwitchedSystem, u: np.ndarray, x: np.ndarray, out: Path) -> Path:
    """Write ``out`` (PNG): controls and states over time, and the 2-D phase portrait."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(system.horizon + 1) * system.dt
    two_d = system.state_dim == 2
    fig, axes = plt.subplots(1, 3 if two_d else 2, figsize=(13 if two_d else 9, 3.6))
    axes[0].step(t[:-1], u[:, 0], where="post")
    axes[0].set(xlabel="t", ylabel="u*(t)", title=f"{system.id}: optimal control")
    for d in range(system.state_dim):
        axes[1].plot(t, x[:, d], label=f"x{d + 1}")
    axes[1].set(xlabel="t", ylabel="x*(t)", title="optimal state")
    axes[1].legend()
    if two_d:
        ax = axes[2]
        lo = np.minimum(system.domain_low, x.min(axis=0))
        hi = np.maximum(system.domain_high, x.max(axis=0))
        g1, g2 = np.meshgrid(np.linspace(lo[0], hi[0], 300), np.linspace(lo[1], hi[1], 300))
        q = system.region_of(np.stack([g1.ravel(), g2.ravel()], axis=1)).reshape(g1.shape)
        ax.pcolormesh(g1, g2, q, cmap="Pastel1", shading="auto")
        ax.plot(x[:, 0], x[:, 1], "k-", lw=1.5)
        ax.plot(x[0, 0], x[0, 1], "ko")
        ax.set(xlabel="x1", ylabel="x2", title="trajectory over the regions")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
