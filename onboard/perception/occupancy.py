"""Binarised occupancy from a TSDF, exactly as the CVAE consumes it (thesis 3.5.1).

Rule: a voxel is occupied (1) if it was never observed (weight 0: unknown counts as occupied) or if its truncated
signed distance is below the threshold (0.1 m: the surface plus a safety padding, and everything just behind it);
otherwise it is free (0). Non-finite values also count as occupied, because a corrupted voxel must never read as
free space.

The array layout is the model contract's: axes (z, y, x), and the encoder input is this grid reshaped to
(1, 1, nz, ny, nx) = (1, 1, 16, 64, 64).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DEFAULT_OCCUPANCY_THRESHOLD_M",
    "FREE",
    "GRID_AXES",
    "OCCUPIED",
    "binarize",
]

GRID_AXES: tuple[str, str, str] = ("z", "y", "x")
"""Axis order of TSDF and occupancy arrays (the contract's ``grid_axes``)."""

OCCUPIED: int = 1
FREE: int = 0
DEFAULT_OCCUPANCY_THRESHOLD_M: float = 0.1


def binarize(
    distances_m: NDArray[np.floating],
    weights: NDArray[np.floating],
    occupancy_threshold_m: float = DEFAULT_OCCUPANCY_THRESHOLD_M,
    out: NDArray[np.uint8] | None = None,
) -> NDArray[np.uint8]:
    """Binarises a TSDF: 1 = occupied or unknown, 0 = free.

    Args:
        distances_m: truncated signed distances (m), any shape (normally (16, 64, 64), axes z, y, x).
        weights: matching accumulated weights; weight 0 means never observed.
        occupancy_threshold_m: voxels with distance below this are occupied (thesis: 0.1 m).
        out: optional preallocated uint8 array of the same shape (avoids an allocation per scan).

    Returns:
        uint8 array of the input's shape (``out`` if given).

    Raises:
        ValueError: if the shapes disagree or ``out`` has the wrong shape or dtype.
    """
    d = np.asarray(distances_m)
    w = np.asarray(weights)
    if d.shape != w.shape:
        raise ValueError(f"distances shape {d.shape} != weights shape {w.shape}")
    if out is None:
        out = np.empty(d.shape, dtype=np.uint8)
    elif out.shape != d.shape or out.dtype != np.uint8 or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous uint8 array of shape {d.shape}")
    if d.dtype != np.float32:
        d = d.astype(np.float32)
    if w.dtype != np.float32:
        w = w.astype(np.float32)
    _binarize_kernel(
        np.ascontiguousarray(d).reshape(-1),
        np.ascontiguousarray(w).reshape(-1),
        float(occupancy_threshold_m),
        out.reshape(-1),
    )
    return out


@numba.njit(cache=True, nogil=True)
def _binarize_kernel(
    d: NDArray[np.float32], w: NDArray[np.float32], threshold_m: float, out: NDArray[np.uint8]
) -> None:
    for n in range(d.shape[0]):
        # Written as "not (free condition)" so that NaN in either array lands on occupied.
        free = w[n] > 0.0 and d[n] >= threshold_m
        out[n] = FREE if free else OCCUPIED
