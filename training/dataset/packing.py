"""Bit-packing of binarised occupancy grids: one bit per voxel, 8 KiB per 16 x 64 x 64 grid.

The grids are 0/1 uint8 (z, y, x), the model contract's layout. ``np.packbits`` over the flattened grid (C
order, big-endian bit order within a byte, numpy's default) gives 16 * 64 * 64 / 8 = 8192 bytes per grid, 8x
smaller than uint8 storage: the thesis-scale set (120 000 grids) is 0.98 GB instead of 7.9 GB.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

GRID_SHAPE_ZYX: tuple[int, int, int] = (16, 64, 64)
"""The contract's occupancy grid, axes (z, y, x)."""


def packed_size(grid_shape: tuple[int, int, int] = GRID_SHAPE_ZYX) -> int:
    """Bytes of one packed grid (a partial last byte is padded with zero bits)."""
    return math.ceil(math.prod(grid_shape) / 8)


def pack_grids(grids: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """Packs binarised grids to one bit per voxel.

    Args:
        grids: uint8 (N, Z, Y, X) with values in {0, 1}.

    Returns:
        uint8 (N, ceil(Z * Y * X / 8)).

    Raises:
        ValueError: wrong dtype or rank, or a value other than 0 or 1 (packbits would silently map any
            non-zero value to 1, hiding an upstream bug).
    """
    if grids.dtype != np.uint8 or grids.ndim != 4:
        raise ValueError(f"grids must be uint8 (N, Z, Y, X), got {grids.dtype} {grids.shape}")
    if grids.size and int(grids.max()) > 1:
        raise ValueError("grids must be binary (0 = free, 1 = occupied or unknown)")
    return np.packbits(grids.reshape(grids.shape[0], -1), axis=1)


def unpack_grids(
    packed: npt.NDArray[np.uint8],
    grid_shape: tuple[int, int, int] = GRID_SHAPE_ZYX,
    out: npt.NDArray[np.uint8] | None = None,
) -> npt.NDArray[np.uint8]:
    """Inverse of :func:`pack_grids`.

    Args:
        packed: uint8 (N, packed_size(grid_shape)); a memory-mapped array works (rows are read once).
        grid_shape: (Z, Y, X).
        out: optional uint8 (N, Z, Y, X) destination.

    Returns:
        uint8 (N, Z, Y, X) of 0/1.

    Raises:
        ValueError: the row length does not match the grid shape.
    """
    if packed.ndim != 2 or packed.shape[1] != packed_size(grid_shape):
        raise ValueError(
            f"packed rows must be {packed_size(grid_shape)} bytes for {grid_shape}, got {packed.shape}"
        )
    bits = np.unpackbits(np.asarray(packed), axis=1, count=math.prod(grid_shape))
    grids = bits.reshape(packed.shape[0], *grid_shape)
    if out is None:
        return grids
    out[...] = grids
    return out
