"""The near-field observation: a min-pooled proximity grid of the observed obstacles around the vehicle.

The latent is a lossy summary of the whole 12.8 m grid; a pole 0.12 m in radius is one voxel column in it and
the encoder may drop it. The near field is exact where it matters most: for each direction cell around the
vehicle (``onboard.contract.NearFieldSpec``) it holds the proximity ``1 - r / range_m`` of the nearest
observed, occupied voxel centre, so a minimum over the cell keeps any obstacle, however thin (the min-pooled
range grid of ntnu-arl's rl_nav, DESIGN.md "Models"). It reads the same observed-obstacle points as the
collision guard (``PilotCore.observed_obstacles_enu_m``): unknown space is not an obstacle here, as for the
guard, because the latent already carries it.

Cells are computed per control tick from the newest scan's points and the vehicle's position at that tick, in
world-aligned ENU directions (the frame of the other observation slices).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from onboard.contract import NearFieldSpec

FloatArray = npt.NDArray[np.float64]


def near_field_proximity(
    points_enu_m: npt.ArrayLike,
    position_enu_m: npt.ArrayLike,
    spec: NearFieldSpec,
    out: npt.NDArray[np.float32] | None = None,
) -> npt.NDArray[np.float32]:
    """Fills the near-field vector from obstacle points.

    A point at offset ``d = point - position`` falls in azimuth sector
    ``floor((atan2(d_y, d_x) + w / 2) / w) mod azimuth_sectors`` with ``w = 2 pi / azimuth_sectors`` (sector 0 is
    centred on east) and in the elevation band ``[edge_i, edge_i+1)`` holding ``atan2(d_z, hypot(d_x, d_y))``
    (the top band includes +90 degrees). A point at the vehicle's own position is straight ahead, level.

    Args:
        points_enu_m: (N, 3) obstacle points (voxel centres), ENU.
        position_enu_m: (3,) vehicle position, ENU.
        spec: the cells.
        out: optional (spec.size,) float32 array to fill.

    Returns:
        (spec.size,) float32, band-major: ``1 - r / range_m`` of the nearest point in each cell, 0 for none.

    Raises:
        ValueError: wrong shapes.
    """
    pts = np.asarray(points_enu_m, dtype=np.float64).reshape(-1, 3)
    p = np.asarray(position_enu_m, dtype=np.float64)
    if p.shape != (3,):
        raise ValueError(f"position_enu_m must have shape (3,), got {p.shape}")
    if out is None:
        out = np.empty(spec.size, dtype=np.float32)
    elif out.shape != (spec.size,):
        raise ValueError(f"out must have shape ({spec.size},), got {out.shape}")
    r_min_m = np.full(spec.size, spec.range_m, dtype=np.float64)
    d = pts - p
    r_m = np.sqrt(np.einsum("ij,ij->i", d, d))
    near = r_m <= spec.range_m
    if np.any(near):
        d = d[near]
        r_m = r_m[near]
        width_rad = 2.0 * math.pi / spec.azimuth_sectors
        azimuth_rad = np.arctan2(d[:, 1], d[:, 0])
        sector = np.floor((azimuth_rad + 0.5 * width_rad) / width_rad).astype(np.int64) % spec.azimuth_sectors
        elevation_deg = np.degrees(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])))
        inner_edges = np.asarray(spec.elevation_edges_deg[1:-1], dtype=np.float64)
        band = np.searchsorted(inner_edges, elevation_deg, side="right")
        np.minimum.at(r_min_m, band * spec.azimuth_sectors + sector, r_m)
    np.subtract(1.0, r_min_m / spec.range_m, out=out, casting="same_kind")
    return out
