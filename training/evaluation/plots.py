"""Top views of evaluated layouts: the obstacles, and each episode's path coloured by its outcome."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sim_bridge.worlds import Box, Cylinder, Sphere, World

if TYPE_CHECKING:
    from training.evaluation.harness import EpisodeResult


def draw_world(ax: Any, world: World) -> None:
    """Draws a layout's walls and obstacles (grey) from above on a matplotlib axis, framed on its interior."""
    import matplotlib.patches as mpatches

    for solid in (*world.walls, *world.obstacles):
        if isinstance(solid, Box):
            corners = np.asarray(solid.footprint_corners_enu_m())[:, :2]
            ax.add_patch(mpatches.Polygon(corners, closed=True, color="0.35"))
        elif isinstance(solid, Cylinder | Sphere):
            c = solid.center_enu_m
            ax.add_patch(mpatches.Circle((c[0], c[1]), solid.radius_m, color="0.35"))
    lo, hi = world.interior_min_enu_m, world.interior_max_enu_m
    ax.set_xlim(lo[0] - 0.5, hi[0] + 0.5)
    ax.set_ylim(lo[1] - 0.5, hi[1] + 0.5)
    ax.set_aspect("equal")


def plot_trajectories(
    results: Sequence[EpisodeResult],
    worlds: dict[tuple[str, int], World],
    split: str,
    path: str | os.PathLike[str],
    max_layouts: int = 12,
    title: str = "",
) -> Path:
    """Top view of each layout (obstacles grey) with its episodes' paths coloured by outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    # Here, not at the top: the harness imports this module.
    from training.evaluation.harness import OUTCOME_COLOURS, OUTCOME_TITLES

    seeds = list(dict.fromkeys(r.layout_seed for r in results))[:max_layouts]
    n = max(len(seeds), 1)
    cols = min(n, 6)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.2 * cols + 0.5, 5.0 * rows), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    for ax, seed in zip(axes.ravel(), seeds, strict=False):
        draw_world(ax, worlds[(split, seed)])
        for r in (r for r in results if r.layout_seed == seed):
            p = np.asarray(r.positions_enu_m).reshape(-1, 3)
            colour = OUTCOME_COLOURS[r.outcome]
            ax.plot(p[:, 0], p[:, 1], color=colour, lw=1.2)
            ax.plot(*r.spawn_enu_m[:2], "o", color=colour, ms=3)
            ax.plot(*r.goal_enu_m[:2], "*", color=colour, ms=7)
            if r.outcome != "goal" and r.outcome != "timeout" and len(p):
                ax.plot(p[-1, 0], p[-1, 1], "x", color="k", ms=5)
        ax.set_title(f"seed {seed}", fontsize=8)
        ax.tick_params(labelsize=6)
    present = list(dict.fromkeys(r.outcome for r in results))
    handles = [Line2D([], [], color=OUTCOME_COLOURS[o], label=OUTCOME_TITLES[o]) for o in present]
    if handles:
        fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8)
    fig.suptitle(f"{title}: {split} layouts (o spawn, * goal, x collision)", fontsize=9)
    fig.tight_layout(rect=(0, 0.04, 1, 0.97))
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
