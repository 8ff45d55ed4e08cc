"""``rgb_array`` rendering: the region partition and the trajectory so far (matplotlib, Agg).

1-D systems are drawn as x(t) over horizontal bands coloured by region; 2-D systems as
the trajectory in the plane over the coloured partition; higher dimensions show the first
two state coordinates over the partition of the slice through the current state.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["PartitionRenderer"]


class PartitionRenderer:
    """Draws frames for one system; the partition image is computed once and reused."""

    def __init__(self, system: Any, size: tuple[int, int] = (480, 400)) -> None:
        import matplotlib

        matplotlib.use("Agg", force=False)
        self.system = system
        self.size = size
        self._background: np.ndarray | None = None

    def _partition(self, x: np.ndarray) -> np.ndarray:
        system = self.system
        sim = system.simulator("numpy")
        if system.state_dim == 1:
            grid = np.linspace(system.domain_low[0], system.domain_high[0], 400)[:, None]
            return sim.region(grid)[:, None]
        g1 = np.linspace(system.domain_low[0], system.domain_high[0], 300)
        g2 = np.linspace(system.domain_low[1], system.domain_high[1], 300)
        mesh = np.stack(np.meshgrid(g1, g2), axis=-1).reshape(-1, 2)
        pts = np.repeat(np.asarray(x, dtype=np.float64)[None, :], mesh.shape[0], axis=0)
        pts[:, :2] = mesh
        return sim.region(pts).reshape(300, 300)

    def frame(self, trajectory: list[np.ndarray]) -> np.ndarray:
        """An ``(H, W, 3)`` uint8 image of the partition and ``trajectory``."""
        import matplotlib.pyplot as plt

        system = self.system
        traj = np.asarray(trajectory, dtype=np.float64)
        if self._background is None or system.state_dim > 2:
            self._background = self._partition(traj[-1])
        width, height = self.size
        fig = plt.figure(figsize=(width / 100, height / 100), dpi=100)
        ax = fig.add_axes((0.12, 0.12, 0.83, 0.8))
        cmap = plt.get_cmap("tab20", max(system.n_regions, 2))
        lo, hi = system.domain_low, system.domain_high
        if system.state_dim == 1:
            t = np.arange(len(traj)) * system.dt
            ax.imshow(
                self._background,
                origin="lower",
                aspect="auto",
                extent=(0.0, system.tf, lo[0], hi[0]),
                cmap=cmap,
                vmin=0,
                vmax=max(system.n_regions - 1, 1),
                alpha=0.35,
            )
            ax.plot(t, traj[:, 0], color="black", lw=1.5)
            ax.set_xlabel("t")
            ax.set_ylabel("x")
        else:
            ax.imshow(
                self._background,
                origin="lower",
                extent=(lo[0], hi[0], lo[1], hi[1]),
                cmap=cmap,
                vmin=0,
                vmax=max(system.n_regions - 1, 1),
                alpha=0.35,
            )
            ax.plot(traj[:, 0], traj[:, 1], color="black", lw=1.5)
            ax.plot(traj[-1, 0], traj[-1, 1], "o", color="red", ms=4)
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_xlabel("x1")
            ax.set_ylabel("x2")
        region = system.region_names[int(system.region_of(traj[-1:])[0])]
        ax.set_title(f"{system.id}  t = {(len(traj) - 1) * system.dt:.2f}  region {region}")
        fig.canvas.draw()
        image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        plt.close(fig)
        return image
