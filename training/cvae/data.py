"""The CVAE's data: what the trainer consumes, an in-memory dataset, synthetic grids, batches as tensors."""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
import torch


@runtime_checkable
class OccupancyDataset(Protocol):
    """What the trainer consumes: N binarised grids, fetched by batches of indices.

    A ``numpy`` uint8 array or ``np.memmap`` of shape (N, Z, Y, X) satisfies it as is; a bit-packed store
    only needs to unpack in ``__getitem__``. Values: 1 = occupied or unknown, 0 = free.
    """

    def __len__(self) -> int:
        """Number of grids."""
        ...

    def __getitem__(self, index: npt.NDArray[np.intp]) -> npt.NDArray[np.uint8]:
        """Returns the grids at ``index`` (sorted, unique), uint8 (len(index), Z, Y, X)."""
        ...


@runtime_checkable
class ObservedMaskDataset(Protocol):
    """Optional extra: datasets that know which voxels were observed (for the object recall)."""

    def observed_mask(self, index: npt.NDArray[np.intp]) -> npt.NDArray[np.bool_]:
        """Returns True where the voxel was observed, (len(index), Z, Y, X)."""
        ...


class ArrayDataset:
    """An in-memory or memory-mapped dataset, optionally with an observed mask.

    Args:
        grids: uint8 (N, Z, Y, X).
        observed: optional bool (N, Z, Y, X), True where observed.
    """

    def __init__(self, grids: npt.NDArray[np.uint8], observed: npt.NDArray[np.bool_] | None = None) -> None:
        if grids.ndim != 4 or grids.dtype != np.uint8:
            raise ValueError(f"grids must be uint8 (N, Z, Y, X), got {grids.dtype} {grids.shape}")
        if observed is not None and observed.shape != grids.shape:
            raise ValueError(f"observed {observed.shape} must match grids {grids.shape}")
        self.grids = grids
        self.observed = observed

    def __len__(self) -> int:
        """Number of grids."""
        return int(self.grids.shape[0])

    def __getitem__(self, index: npt.NDArray[np.intp]) -> npt.NDArray[np.uint8]:
        """Grids at ``index``."""
        return np.asarray(self.grids[index])

    def observed_mask(self, index: npt.NDArray[np.intp]) -> npt.NDArray[np.bool_]:
        """Observed mask at ``index`` (all True when none was given)."""
        if self.observed is None:
            return np.ones((len(index), *self.grids.shape[1:]), dtype=bool)
        return np.asarray(self.observed[index])


def synthetic_grids(
    n: int,
    seed: int,
    grid_shape: tuple[int, int, int] = (16, 64, 64),
    vertical_fov_deg: float = 22.5,
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.bool_]]:
    """Random scenes rasterised the way the onboard binarisation sees them (unknown = occupied).

    Each scene: an optional floor slab and side wall, and 1-5 boxes or vertical cylinders, none closer than
    3 voxels to the vehicle at the grid centre. Unknown voxels: the horizontal shadow behind each obstacle (as
    seen from the centre, up to the obstacle's top), the cones above and below the centre outside the LiDAR's
    vertical field of view, and sometimes a fresh slab at one edge (the grid just scrolled). This is a
    stand-in for the simulator data of ``training/dataset`` with the same statistics in spirit, not in detail.

    Args:
        n: number of grids.
        seed: seed (the grids are a pure function of (n, seed, grid_shape)).
        grid_shape: (Z, Y, X).
        vertical_fov_deg: half vertical field of view of the simulated LiDAR.

    Returns:
        (grids uint8 (n, Z, Y, X), observed bool (n, Z, Y, X)).
    """
    rng = np.random.default_rng(seed)
    nz, ny, nx = grid_shape
    zc, yc, xc = nz / 2.0, ny / 2.0, nx / 2.0
    z = np.arange(nz)[:, None, None] + 0.5 - zc
    y = np.arange(ny)[None, :, None] + 0.5 - yc
    x = np.arange(nx)[None, None, :] + 0.5 - xc
    r_xy = np.sqrt(y**2 + x**2)  # (1, Y, X)
    az = np.arctan2(y, x)  # (1, Y, X)
    scale = max(min(ny, nx) / 64.0, 0.25)  # obstacle sizes scale with the grid (tests use small grids)
    fov_unknown = np.abs(z) > np.tan(np.radians(vertical_fov_deg)) * r_xy + 0.5  # (Z, Y, X)
    grids = np.zeros((n, *grid_shape), dtype=np.uint8)
    observed = np.zeros((n, *grid_shape), dtype=bool)
    for i in range(n):
        occ = np.zeros(grid_shape, dtype=bool)
        unknown = fov_unknown.copy()
        if rng.random() < 0.5:
            occ[: rng.integers(1, 3)] = True  # floor
        if rng.random() < 0.4:  # a side wall, parallel to x, on one side
            w = int(rng.integers(ny // 2 + max(2, ny // 10), ny - 1))
            if rng.random() < 0.5:
                occ[:, w:, :] = True
            else:
                occ[:, : ny - w, :] = True
        for _ in range(int(rng.integers(1, 6))):
            top = int(nz if rng.random() < 0.6 else rng.integers(nz // 4, nz))
            for _attempt in range(10):
                cy, cx = rng.uniform(-yc, yc), rng.uniform(-xc, xc)
                if rng.random() < 0.5:
                    hy, hx = rng.uniform(1.0, 6.0 * scale + 1), rng.uniform(1.0, 6.0 * scale + 1)
                    foot = (np.abs(y - cy) <= hy) & (np.abs(x - cx) <= hx)
                else:
                    foot = (y - cy) ** 2 + (x - cx) ** 2 <= rng.uniform(1.5, 7.0 * scale + 1.5) ** 2
                if not np.any(foot & (r_xy < 3.0)):
                    break
            else:
                continue
            occ[:top] |= foot[0]
            # Shadow: columns behind the obstacle within its azimuth span, up to its top.
            rel = np.angle(np.exp(1j * (az - math.atan2(cy, cx))))
            span = np.abs(rel[foot])
            r_min = float(np.min(r_xy[foot]))
            shadow = (np.abs(rel) <= span.max()) & (r_xy > r_min) & ~foot
            unknown[:top] |= shadow[0]
        if rng.random() < 0.3:  # the grid scrolled: a fresh, unknown slab at one edge
            k = int(rng.integers(1, 5))
            edge = (
                (slice(None), slice(0, k)),
                (slice(None), slice(ny - k, ny)),
                (slice(None), slice(None), slice(0, k)),
                (slice(None), slice(None), slice(nx - k, nx)),
            )[int(rng.integers(4))]
            unknown[edge] = True
        grids[i] = occ | unknown
        observed[i] = ~unknown
    return grids, observed


def batch_tensor(
    data: OccupancyDataset,
    index: npt.NDArray[np.intp],
    channels_last: bool = False,
    device: torch.device | None = None,
) -> torch.Tensor:
    """The grids at ``index`` as a float32 (B, 1, Z, Y, X) tensor on ``device`` (sorted: memory-map order)."""
    grids = np.ascontiguousarray(data[np.sort(index)])
    x = torch.from_numpy(grids).unsqueeze(1)
    # uint8 over the bus, float on the device: a quarter of the bytes to copy.
    x = (x if device is None else x.to(device, non_blocking=True)).to(torch.float32)
    return x.contiguous(memory_format=torch.channels_last_3d) if channels_last else x
