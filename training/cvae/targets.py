"""Collision-relevant training targets and voxel weights for the CVAE.

Inflated occupancy (after Deep Collision Encoding, Kulkarni & Alexis): a voxel is "inflated occupied" when
its centre lies within ``inflation_m`` of the centre of a voxel that is occupied in the binarised grid (1 =
occupied or unknown, the onboard convention). Inflating by the airframe's bounding radius plus a margin turns
a 0.2 m pole, one or two voxels across, into a column five or six voxels across: an obstacle the size of the
space the vehicle cannot enter, which a 50-number latent loses far less easily than a single voxel column.
The default 0.4 m is the bounding radius of the 0.4 x 0.4 x 0.11 m airframe (0.29 m,
``sim_bridge.worlds.world.VEHICLE_BOUNDING_RADIUS_M``) rounded up to whole voxels.

Near weights (after seVAE, which up-weights what matters most for collision): every voxel's cross-entropy
term is multiplied by ``1 + near_gain * exp(-d / near_scale_m)``, with ``d`` the distance of the voxel's
centre from the grid centre, where the vehicle is. ``near_gain = 0`` gives the thesis's uniform weights.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F

VOXEL_SIZE_M = 0.2
INFLATION_M = 0.4


@functools.cache
def ball_offsets(radius_m: float, voxel_size_m: float = VOXEL_SIZE_M) -> tuple[tuple[int, int, int], ...]:
    """Voxel offsets (dz, dy, dx) whose centres lie within ``radius_m`` of the origin voxel's centre."""
    if radius_m < 0:
        raise ValueError(f"radius_m must be >= 0, got {radius_m}")
    r = math.floor(radius_m / voxel_size_m + 1e-9)
    limit = (radius_m / voxel_size_m) ** 2 + 1e-9
    return tuple(
        (dz, dy, dx)
        for dz in range(-r, r + 1)
        for dy in range(-r, r + 1)
        for dx in range(-r, r + 1)
        if dz * dz + dy * dy + dx * dx <= limit
    )


def inflate(
    occupied: torch.Tensor, radius_m: float = INFLATION_M, voxel_size_m: float = VOXEL_SIZE_M
) -> torch.Tensor:
    """Dilates a batch of occupancy grids by a Euclidean ball (exact, on voxel centres).

    Args:
        occupied: (..., Z, Y, X) occupancy, nonzero = occupied (uint8, bool or float).
        radius_m: inflation radius.
        voxel_size_m: voxel edge.

    Returns:
        uint8 tensor of the same shape: 1 where a voxel centre is within ``radius_m`` of an occupied voxel's
        centre. Voxels outside the grid count as free (nothing is known there).
    """
    occ = (occupied != 0).to(torch.uint8)
    offsets = ball_offsets(radius_m, voxel_size_m)
    r = max((max(abs(c) for c in o) for o in offsets), default=0)
    if r == 0:
        return occ
    *lead, nz, ny, nx = occ.shape
    padded = F.pad(occ.reshape(-1, nz, ny, nx), (r, r, r, r, r, r))
    out = torch.zeros((padded.shape[0], nz, ny, nx), dtype=torch.uint8, device=occ.device)
    # A max over shifted views: 33 passes over uint8 data for 0.4 m, far cheaper than a float 3-D convolution.
    for dz, dy, dx in offsets:
        shifted = padded[:, r + dz : r + dz + nz, r + dy : r + dy + ny, r + dx : r + dx + nx]
        torch.maximum(out, shifted, out=out)
    return out.reshape(*lead, nz, ny, nx)


@functools.cache
def _near_weights(
    grid_shape: tuple[int, int, int], gain: float, scale_m: float, voxel_size_m: float
) -> torch.Tensor:
    axes = [(torch.arange(n, dtype=torch.float64) + 0.5 - n / 2.0) * voxel_size_m for n in grid_shape]
    dz, dy, dx = torch.meshgrid(*axes, indexing="ij")
    d = torch.sqrt(dz**2 + dy**2 + dx**2)
    return (1.0 + gain * torch.exp(-d / scale_m)).to(torch.float32)


def near_weights(
    grid_shape: tuple[int, int, int],
    gain: float,
    scale_m: float = 1.5,
    voxel_size_m: float = VOXEL_SIZE_M,
) -> torch.Tensor:
    """Per-voxel weights ``1 + gain * exp(-d / scale_m)``, (Z, Y, X) float32 (cached; do not modify)."""
    if gain < 0 or scale_m <= 0:
        raise ValueError(f"need gain >= 0 and scale_m > 0, got {gain}, {scale_m}")
    return _near_weights(tuple(grid_shape), float(gain), float(scale_m), float(voxel_size_m))


def training_targets(
    x: torch.Tensor, outputs: int, inflation_m: float = INFLATION_M, voxel_size_m: float = VOXEL_SIZE_M
) -> torch.Tensor:
    """The decoder's targets for a batch: raw occupancy, and the inflated occupancy when ``outputs`` is 2.

    Args:
        x: (N, 1, Z, Y, X) binarised grids.
        outputs: the decoder's output channels (1 or 2).
        inflation_m: inflation radius of the second channel.
        voxel_size_m: voxel edge.

    Returns:
        (N, outputs, Z, Y, X) targets in {0, 1}, the dtype of ``x``.
    """
    if outputs == 1:
        return x
    if outputs != 2:
        raise ValueError(f"outputs must be 1 or 2, got {outputs}")
    inflated = inflate(x[:, 0], inflation_m, voxel_size_m).unsqueeze(1).to(device=x.device, dtype=x.dtype)
    return torch.cat([x, inflated], dim=1)
