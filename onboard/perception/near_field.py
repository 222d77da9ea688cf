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

import numba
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
    pts = np.ascontiguousarray(points_enu_m, dtype=np.float64).reshape(-1, 3)
    p = np.asarray(position_enu_m, dtype=np.float64)
    if p.shape != (3,):
        raise ValueError(f"position_enu_m must have shape (3,), got {p.shape}")
    if out is None:
        out = np.empty(spec.size, dtype=np.float32)
    elif out.shape != (spec.size,) or out.dtype != np.float32:
        raise ValueError(f"out must be a float32 array of shape ({spec.size},), got {out.dtype} {out.shape}")
    inner_edges_deg = np.asarray(spec.elevation_edges_deg[1:-1], dtype=np.float64)
    _fill(
        pts, float(p[0]), float(p[1]), float(p[2]), spec.azimuth_sectors, inner_edges_deg, spec.range_m, out
    )
    return out


@numba.njit(cache=True, nogil=True)
def _fill(
    points: FloatArray,
    x_m: float,
    y_m: float,
    z_m: float,
    sectors: int,
    inner_edges_deg: FloatArray,
    range_m: float,
    out: npt.NDArray[np.float32],
) -> None:
    # One pass over the points, no temporaries: this runs on every control tick (timings in
    # docs/results/learned_policy_by_family.md).
    r_min = np.full(out.shape[0], range_m)
    width_rad = 2.0 * math.pi / sectors
    range2 = range_m * range_m
    deg_per_rad = 180.0 / math.pi
    for n in range(points.shape[0]):
        dx = points[n, 0] - x_m
        dy = points[n, 1] - y_m
        dz = points[n, 2] - z_m
        horizontal2 = dx * dx + dy * dy
        r2 = horizontal2 + dz * dz
        if r2 > range2:
            continue
        r = math.sqrt(r2)
        sector = math.floor((math.atan2(dy, dx) + 0.5 * width_rad) / width_rad) % sectors
        elevation_deg = math.atan2(dz, math.sqrt(horizontal2)) * deg_per_rad
        band = 0
        while band < inner_edges_deg.shape[0] and elevation_deg >= inner_edges_deg[band]:
            band += 1
        k = band * sectors + sector
        if r < r_min[k]:
            r_min[k] = r
    for k in range(out.shape[0]):
        out[k] = 1.0 - r_min[k] / range_m
