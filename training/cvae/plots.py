"""Input-versus-reconstruction slice plots and loss curves (PNG, matplotlib's Agg canvas).

The figures are drawn on ``matplotlib.figure.Figure`` with an explicit Agg canvas, so importing this module
never changes the global pyplot backend and works headless.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

if TYPE_CHECKING:
    from training.cvae.train import EpochRecord


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=100)
    return path


def plot_reconstruction(
    target: npt.NDArray[np.generic],
    prob: npt.NDArray[np.generic],
    path: str | os.PathLike[str],
    z_slices: Sequence[int] | None = None,
    threshold: float = 0.5,
    title: str = "",
) -> Path:
    """One grid: input, reconstruction probability and thresholded errors at a few heights, plus top views.

    Rows: input (1 = occupied/unknown), reconstruction probability, errors (red = missed obstacle, blue =
    phantom obstacle). Columns: the chosen z slices (default: 4 evenly spaced) and a top-down mean over z
    (the fraction of each column's voxels). The vehicle sits at the centre of every panel.

    Args:
        target: (Z, Y, X) occupancy.
        prob: (Z, Y, X) reconstruction probabilities.
        path: PNG file.
        z_slices: heights to show.
        threshold: occupancy threshold of the error row.
        title: figure title.

    Returns:
        The path written.
    """
    t = np.asarray(target, dtype=np.float32)
    p = np.asarray(prob, dtype=np.float32)
    nz = t.shape[0]
    zs = list(z_slices) if z_slices is not None else [int(v) for v in np.linspace(0, nz - 1, 4).round()]
    cols = len(zs) + 1
    fig = Figure(figsize=(2.4 * cols, 7.2))
    axes = fig.subplots(3, cols, squeeze=False)
    pred = p >= threshold
    occ = t > 0
    for j in range(cols):
        if j < len(zs):
            k = zs[j]
            a, b, e_miss, e_phantom, label = t[k], p[k], occ[k] & ~pred[k], ~occ[k] & pred[k], f"z = {k}"
        else:
            # Column means, not maxima: with a floor or the unknown cones above and below the vehicle every
            # column holds some occupied voxel, and a max projection would be uniformly black.
            a, b = t.mean(axis=0), p.mean(axis=0)
            e_miss, e_phantom = (occ & ~pred).mean(axis=0), (~occ & pred).mean(axis=0)
            label = "mean over z"
        err = np.zeros((*a.shape, 3), dtype=np.float32)
        err[..., 0] = e_miss
        err[..., 2] = e_phantom
        for row, (img, kw) in enumerate(
            ((a, {"cmap": "gray_r", "vmin": 0, "vmax": 1}), (b, {"cmap": "viridis", "vmin": 0, "vmax": 1}))
        ):
            axes[row][j].imshow(img, origin="lower", interpolation="nearest", **kw)
        axes[2][j].imshow(err, origin="lower", interpolation="nearest")
        axes[0][j].set_title(label, fontsize=9)
        for row in range(3):
            axes[row][j].set_xticks([])
            axes[row][j].set_yticks([])
    for row, name in enumerate(("input", "reconstruction", "missed / phantom")):
        axes[row][0].set_ylabel(name, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_reconstructions(
    targets: npt.NDArray[np.generic],
    probs: npt.NDArray[np.generic],
    out_dir: str | os.PathLike[str],
    threshold: float = 0.5,
) -> list[Path]:
    """Writes ``sample_000.png``, ... for a batch of grids.

    Args:
        targets: (B, Z, Y, X) occupancy.
        probs: (B, Z, Y, X) reconstruction probabilities.
        out_dir: output directory.
        threshold: occupancy threshold of the error row.

    Returns:
        The paths written.
    """
    out = Path(out_dir)
    return [
        plot_reconstruction(t, p, out / f"sample_{i:03d}.png", threshold=threshold, title=f"sample {i}")
        for i, (t, p) in enumerate(zip(targets, probs, strict=True))
    ]


def plot_history(history: Sequence[EpochRecord], path: str | os.PathLike[str]) -> Path:
    """Training and validation loss (and validation F1) per epoch.

    Args:
        history: the epoch records of a run.
        path: PNG file.

    Returns:
        The path written.
    """
    epochs = [r.epoch for r in history]
    fig = Figure(figsize=(9, 3.5))
    ax_loss, ax_f1 = fig.subplots(1, 2)
    ax_loss.plot(epochs, [r.train_loss for r in history], label="train")
    ax_loss.plot(epochs, [r.val["loss"] for r in history], label="validation")
    ax_loss.set_xlabel("epoch")
    ax_loss.set_ylabel("loss per grid")
    ax_loss.legend()
    ax_f1.plot(epochs, [r.val["f1"] for r in history], label="F1")
    ax_f1.plot(epochs, [r.val["object_recall"] for r in history], label="object recall")
    ax_f1.set_xlabel("epoch")
    ax_f1.legend()
    fig.tight_layout()
    return _save(fig, Path(path))
