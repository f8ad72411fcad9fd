"""The paper's Figures 2-3 for one mission: the 3-D trajectory over the obstacles, and the
projection of the explored voxels on the floor as a colour map. Needs matplotlib (the
``plot`` extra)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sitl.world import World


def plot_mission(world: World, result: Any, path: str | Path) -> Path:
    """Draw ``result`` (a :class:`sitl.mission.MissionResult`) flown in ``world`` to ``path``
    (any format matplotlib writes). Raises ``ValueError`` if matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ValueError("--plot needs matplotlib: pip install 'tacflight[plot]'") from exc
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    vmap = result.guidance.map
    pos = result.track.positions_enu_m
    fig = plt.figure(figsize=(13, 5.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    lo_b, hi_b = world.box_arrays
    for lo, hi in zip(lo_b, hi_b, strict=True):
        x0, y0, z0 = lo
        x1, y1, z1 = hi
        faces = [[(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0)],
                 [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],
                 [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],
                 [(x0, y1, z0), (x1, y1, z0), (x1, y1, z1), (x0, y1, z1)],
                 [(x0, y0, z0), (x0, y1, z0), (x0, y1, z1), (x0, y0, z1)],
                 [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)]]
        ax.add_collection3d(Poly3DCollection(faces, facecolor="0.7", edgecolor="0.4",
                                             alpha=0.25, linewidth=0.3))
    ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], color="tab:red", linewidth=1.2)
    ax.scatter(*pos[0], color="tab:green", s=20)
    ax.set_xlim(world.bounds_min_m[0], world.bounds_max_m[0])
    ax.set_ylim(world.bounds_min_m[1], world.bounds_max_m[1])
    ax.set_zlim(world.bounds_min_m[2], world.bounds_max_m[2])
    ax.set_xlabel("x (East) [m]")
    ax.set_ylabel("y (North) [m]")
    ax.set_zlabel("z [m]")
    ax.set_title("trajectory")
    ax2 = fig.add_subplot(1, 2, 2)
    explored = np.asarray(vmap.explored).sum(axis=2)
    grid = vmap.grid
    extent = (grid.origin[0], grid.max_corner[0], grid.origin[1], grid.max_corner[1])
    im = ax2.imshow(explored.T, origin="lower", extent=extent, cmap="viridis")
    ax2.plot(pos[:, 0], pos[:, 1], color="tab:red", linewidth=0.8)
    fig.colorbar(im, ax=ax2, label="explored voxels in the column")
    ax2.set_xlabel("x (East) [m]")
    ax2.set_ylabel("y (North) [m]")
    f = result.figures
    ax2.set_title(f"explored, projected on the floor (coverage {f['coverage']:.3f})")
    fig.suptitle(f"{f['world']}  {f['preset']}  {f['planner']}")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return out
