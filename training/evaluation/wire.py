"""The wire-path evaluation, as training's harness uses it: ``hil.wire`` plus the side-by-side plot.

The episodes over the full SITL wire path (``latentpilot-sim`` and ``latentpilot-onboard`` as separate
processes) are flown by ``hil.wire``, in the layer below training; this module re-exports it under its old name
and keeps the plot, which draws the layouts with the harness's own helpers.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.wire import (
    WIRE_OUTCOMES,
    PathComparison,
    WireConfig,
    WireEpisode,
    compare,
    fly_wire_episode,
    hausdorff_m,
    max_time_aligned_distance_m,
    path_length_m,
    sitl_collisions,
    sitl_stats,
    wire_markdown,
)

__all__ = [
    "WIRE_OUTCOMES",
    "PathComparison",
    "WireConfig",
    "WireEpisode",
    "compare",
    "fly_wire_episode",
    "hausdorff_m",
    "max_time_aligned_distance_m",
    "path_length_m",
    "plot_wire_comparison",
    "sitl_collisions",
    "sitl_stats",
    "wire_markdown",
]


def plot_wire_comparison(
    rows: Sequence[dict[str, Any]],
    worlds: dict[tuple[str, int], Any],
    path: str | os.PathLike[str],
    title: str = "",
) -> Path:
    """Top view per wire episode: the layout, the in-process path (solid) and the wire path (dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from training.evaluation.harness import OUTCOME_COLOURS, _draw_world  # here: harness imports this module

    n = max(len(rows), 1)
    cols = min(n, 6)
    nrows = math.ceil(n / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(2.4 * cols + 0.5, 5.2 * nrows), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    for ax, r in zip(axes.ravel(), rows, strict=False):
        _draw_world(ax, worlds[(r["set"], r["layout_seed"])])
        p_in = np.asarray(r["positions_enu_m"]).reshape(-1, 3)
        p_w = np.asarray(r["wire"]["positions_enu_m"]).reshape(-1, 3)
        c_in = OUTCOME_COLOURS.get(r["comparison"]["in_process_outcome"], "k")
        c_w = OUTCOME_COLOURS.get(r["wire"]["outcome"], "k")
        ax.plot(p_in[:, 0], p_in[:, 1], "-", color=c_in, lw=1.3)
        ax.plot(p_w[:, 0], p_w[:, 1], "--", color=c_w, lw=1.3)
        ax.plot(*r["spawn_enu_m"][:2], "o", color="k", ms=3)
        ax.plot(*r["goal_enu_m"][:2], "*", color="k", ms=8)
        d = r["comparison"]["max_path_distance_m"]
        ax.set_title(
            f"{r['set']} {r['layout_seed']}: max {d:.2f} m"
            if math.isfinite(d)
            else f"{r['set']} {r['layout_seed']}",
            fontsize=8,
        )
        ax.tick_params(labelsize=6)
    handles = [
        Line2D([], [], color="k", ls="-", label="in process (true)"),
        Line2D([], [], color="k", ls="--", label="wire (estimate, GCS link)"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=2, fontsize=8)
    fig.suptitle(f"{title}: in process vs wire (colour: outcome; o spawn, * goal)", fontsize=9)
    fig.tight_layout(rect=(0, 0.04, 1, 0.97))
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
