"""The numba kernels of the local TSDF (``onboard.perception.tsdf``): poses, range classification, the
projective integration (serial and threaded) and the grid shift.

Compiled with ``cache=True``. Numba's on-disk cache tracks only the defining file, so after editing
``lidar_geometry.atan2_poly`` (inlined here) delete ``onboard/perception/__pycache__/*.nb*``.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from onboard.perception.lidar_geometry import atan2_poly

# Voxblox skips an update whose fused weight would be below this (kFloatEpsilon).
_MIN_FUSED_WEIGHT = 1e-6
_QUAT_MIN_NORM = 1e-9
# The integration kernels may fuse a multiply and an add into one FMA (a different rounding, never a different
# decision: the column's guard band and the row's boundaries are far wider than an ulp). No other fast-math
# flag: NaN and +-inf carry meaning in the kernels.
_FASTMATH = {"contract"}
# The fusion settings of ``_fuse``: truncation, 1 / dropoff span, use dropoff, max weight, weight, carving.
_Fusion = tuple[float, float, bool, float, float, bool]


@numba.njit(cache=True, nogil=True)
def _write_pose(
    poses: NDArray[np.float64],
    slot: int,
    pos_enu_m: NDArray[np.float64],
    quat_wxyz: NDArray[np.float64],
    rot_lidar_to_sensor: NDArray[np.float64],
    lidar_origin_sensor_m: NDArray[np.float64],
) -> bool:
    """Writes A, b with ``p_lidar = A @ v_enu + b`` into ``poses[slot]``; False for a non-finite/zero pose."""
    px, py, pz = pos_enu_m[0], pos_enu_m[1], pos_enu_m[2]
    qw, qx, qy, qz = quat_wxyz[0], quat_wxyz[1], quat_wxyz[2], quat_wxyz[3]
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if not (norm > _QUAT_MIN_NORM) or not math.isfinite(norm):
        return False
    if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)):
        return False
    qw /= norm
    qx /= norm
    qy /= norm
    qz /= norm
    # r: sensor -> ENU rotation of the unit quaternion (w, x, y, z), row-major.
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - qw * qz)
    r02 = 2.0 * (qx * qz + qw * qy)
    r10 = 2.0 * (qx * qy + qw * qz)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - qw * qx)
    r20 = 2.0 * (qx * qz - qw * qy)
    r21 = 2.0 * (qy * qz + qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    ls = rot_lidar_to_sensor
    # p_sensor = r^T (v - pos); p_lidar = ls^T (p_sensor - t)  =>  A = ls^T r^T = (r ls)^T, b = -A pos - ls^T t.
    for a in range(3):
        # Row a of A is column a of (r @ ls).
        a0 = r00 * ls[0, a] + r01 * ls[1, a] + r02 * ls[2, a]
        a1 = r10 * ls[0, a] + r11 * ls[1, a] + r12 * ls[2, a]
        a2 = r20 * ls[0, a] + r21 * ls[1, a] + r22 * ls[2, a]
        poses[slot, 3 * a + 0] = a0
        poses[slot, 3 * a + 1] = a1
        poses[slot, 3 * a + 2] = a2
        t_lidar = (
            ls[0, a] * lidar_origin_sensor_m[0]
            + ls[1, a] * lidar_origin_sensor_m[1]
            + ls[2, a] * lidar_origin_sensor_m[2]
        )
        poses[slot, 9 + a] = -(a0 * px + a1 * py + a2 * pz) - t_lidar
    return True


@numba.njit(cache=True, nogil=True)
def _write_column_poses(
    poses: NDArray[np.float64],
    positions_enu_m: NDArray[np.float64],
    quats_wxyz: NDArray[np.float64],
    rot_lidar_to_sensor: NDArray[np.float64],
    lidar_origin_sensor_m: NDArray[np.float64],
) -> int:
    """Writes the per-column poses into slots 0..W-1; returns the first invalid column, or -1."""
    for c in range(positions_enu_m.shape[0]):
        if not _write_pose(
            poses, c, positions_enu_m[c], quats_wxyz[c], rot_lidar_to_sensor, lidar_origin_sensor_m
        ):
            return c
    return -1


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _classify_ranges(
    range_m: NDArray[np.float32],
    meas_out: NDArray[np.float32],
    min_range_m: float,
    max_range_m: float,
    clear_no_return: bool,
) -> None:
    """Per pixel: the range if it is a surface, +inf if it clears (free up to max range), -inf if it is skipped.

    With these, ``sdf = meas - along`` needs no branch per voxel: +inf lands on the space-carving case (and
    on "skip" without carving), exactly like a return beyond max range; -inf is below -truncation, i.e. skipped.
    """
    n_rows, n_cols = range_m.shape
    for r in range(n_rows):
        for c in range(n_cols):
            m = range_m[r, c]
            if m >= min_range_m and m <= max_range_m:
                v = m
            elif m > max_range_m or (clear_no_return and not (m > 0.0)):
                # Clearing: a return beyond max range (+inf included), or a missing one (0, NaN) when trusted.
                v = np.float32(np.inf)
            else:
                # No return without clearing, or a return inside min range (a self-hit).
                v = np.float32(-np.inf)
            meas_out[r * n_cols + c] = v


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _sin_elevation_and_column(
    x: float, y: float, z: float, max_range2: float, columns_plus_half: float, cols_per_rad: float
) -> tuple[float, float]:
    """(s, c): s = sin(elevation), NaN beyond max range or at the origin; c = W + 1/2 - azimuth * W / 2pi.

    The nearest column of row r is then ``floor(az0[r] W / 2pi + c) mod W`` (the W keeps the sum positive).
    """
    r2 = x * x + y * y + z * z
    s = z / math.sqrt(r2)
    return (s if r2 <= max_range2 else np.nan), columns_plus_half - atan2_poly(y, x) * cols_per_rad


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _exact_column(az0_rad: float, y: float, x: float, cols_per_rad: float, n_cols: int) -> int:
    """The nearest column by libm's atan2, as ``project_lidar_vector``'s slow path (near column boundaries)."""
    col = math.floor((az0_rad - math.atan2(y, x)) * cols_per_rad + 0.5)
    if col < 0:
        col += n_cols
    if col >= n_cols:
        col -= n_cols
    return col


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _deskewed_positions(
    nx: int,
    vy: float,
    vz: float,
    a00: float,
    a10: float,
    a20: float,
    cx: float,
    cy: float,
    cz: float,
    voxel_x_m: NDArray[np.float64],
    xs: NDArray[np.float64],
    ys: NDArray[np.float64],
    zs: NDArray[np.float64],
    ss: NDArray[np.float64],
    cfs: NDArray[np.float64],
    row_lut_rank: NDArray[np.int32],
    row_boundary_sin: NDArray[np.float64],
    rank_az0_cols: NDArray[np.float64],
    row_by_rank: NDArray[np.int32],
    azimuth_zero_rad: NDArray[np.float64],
    params: NDArray[np.float64],
    n_cols: int,
    poses: NDArray[np.float64],
) -> None:
    """De-skew: the lidar-frame positions ``xs, ys, zs`` of a row of voxels, each in its own column's pose.

    The column that saw each voxel comes from the nominal pose (``a00, a10, a20``: its first column, ``cx, cy,
    cz``: the row's offset) with rows clamped, so that a voxel just outside the nominal FOV still finds its
    column; ``ss`` and ``cfs`` are scratch here. NaN at the sensor origin itself (no direction, no column).

    The one helper of ``_integrate_slice`` that takes arrays (see ``_integrate_serial``): every array is last
    used in the same loop, which is what lets numba's reference-count pruning drop their increments and
    decrements from the row loop (inlined, arrays that die at different points keep theirs).
    """
    s_low, s_high, lut_s0, lut_inv_bin, cols_per_rad, guard = (
        params[0], params[1], params[2], params[3], params[4], params[5],
    )  # fmt: skip
    n_bins = row_lut_rank.shape[0]
    cols_plus_half = n_cols + 0.5
    for i in range(nx):
        x = a00 * voxel_x_m[i] + cx
        y = a10 * voxel_x_m[i] + cy
        z = a20 * voxel_x_m[i] + cz
        ss[i], cfs[i] = _sin_elevation_and_column(x, y, z, np.inf, cols_plus_half, cols_per_rad)
        xs[i] = x
        ys[i] = y
    for i in range(nx):
        s = ss[i]
        vx = voxel_x_m[i]
        if math.isnan(s):  # the sensor origin itself: no direction, no column
            xs[i] = np.nan
            ys[i] = np.nan
            zs[i] = np.nan
            continue
        s = min(max(s, s_low), s_high)
        b = min(int((s - lut_s0) * lut_inv_bin), n_bins - 1)
        rank = row_lut_rank[np.uint64(b)]
        rank += 1 if s >= row_boundary_sin[np.uint64(rank)] else 0
        col_f = rank_az0_cols[np.uint64(rank)] + cfs[i]
        c = int(col_f)
        frac = col_f - c
        if frac < guard or frac > 1.0 - guard:
            row = row_by_rank[np.uint64(rank)]
            c = _exact_column(azimuth_zero_rad[np.uint64(row)], ys[i], xs[i], cols_per_rad, n_cols)
        if c >= n_cols:
            c -= n_cols
        if c >= n_cols:
            c -= n_cols
        xs[i] = poses[c, 0] * vx + poses[c, 1] * vy + poses[c, 2] * vz + poses[c, 9]
        ys[i] = poses[c, 3] * vx + poses[c, 4] * vy + poses[c, 5] * vz + poses[c, 10]
        zs[i] = poses[c, 6] * vx + poses[c, 7] * vy + poses[c, 8] * vz + poses[c, 11]


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _fuse(sdf: float, dist: np.float32, weight: np.float32, fusion: _Fusion) -> tuple[float, float, int]:
    """One voxel of pass 3: Voxblox's weighted running average (see LocalTsdf.integrate); scalars only.

    Returns the new distance, the new weight (both in float64) and 1 if the voxel was updated, else 0.
    """
    trunc_m, inv_dropoff_span, use_dropoff, max_weight, meas_weight, carving = fusion
    keep = (sdf >= -trunc_m) & (carving | (sdf <= trunc_m))
    sdf = min(sdf, trunc_m)
    w = meas_weight
    if use_dropoff:
        # Linear ramp from 1 at -eps to 0 at -trunc; min() instead of a branch. It is exactly 1 for
        # sdf >= -eps, because then (trunc + sdf) >= (trunc - eps), so the product is >= 1.
        w = meas_weight * min(1.0, (trunc_m + sdf) * inv_dropoff_span)
    w_old = np.float64(weight)
    d_old = np.float64(dist)
    w_sum = w_old + w
    update = keep & (w_sum >= _MIN_FUSED_WEIGHT)
    return (
        (d_old * w_old + sdf * w) / w_sum if update else d_old,
        min(w_sum, max_weight) if update else w_old,
        1 if update else 0,
    )


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)
def _integrate_slice(
    k: int,
    dist: NDArray[np.float32],
    weight: NDArray[np.float32],
    origin: NDArray[np.int64],
    meas: NDArray[np.float32],
    voxel_x_m: NDArray[np.float64],
    rays: NDArray[np.float64],
    row_lut_rank: NDArray[np.int32],
    row_boundary_sin: NDArray[np.float64],
    rank_az0_cols: NDArray[np.float64],
    rank_pixel_offset: NDArray[np.int64],
    row_by_rank: NDArray[np.int32],
    azimuth_zero_rad: NDArray[np.float64],
    params: NDArray[np.float64],
    n_cols: int,
    poses: NDArray[np.float64],
    per_column: bool,
    voxel_m: float,
    fusion: _Fusion,
    max_range2: float,
    scratch: NDArray[np.float64],
    iscratch: NDArray[np.int64],
) -> int:
    """Integrates z-slice ``k``; see ``_integrate_serial``. Returns the number of voxels updated."""
    _, ny, nx = dist.shape
    s_low, s_high, lut_s0, lut_inv_bin, cols_per_rad, guard = (
        params[0], params[1], params[2], params[3], params[4], params[5],
    )  # fmt: skip
    n_bins = row_lut_rank.shape[0]
    n_cols32 = np.int32(n_cols)
    cols_plus_half = n_cols + 0.5
    # Scratch rows (one value per voxel of the current row of voxels along x).
    xs, ys, zs, ss, cfs, azs, sdfs, d_new, w_new = (
        scratch[0], scratch[1], scratch[2], scratch[3], scratch[4], scratch[5], scratch[6], scratch[7], scratch[8],
    )  # fmt: skip
    pix_row, pixs = iscratch[0], iscratch[1]
    a00, a01, a02, b0 = poses[n_cols, 0], poses[n_cols, 1], poses[n_cols, 2], poses[n_cols, 9]
    a10, a11, a12, b1 = poses[n_cols, 3], poses[n_cols, 4], poses[n_cols, 5], poses[n_cols, 10]
    a20, a21, a22, b2 = poses[n_cols, 6], poses[n_cols, 7], poses[n_cols, 8], poses[n_cols, 11]
    vz = (origin[2] + k + 0.5) * voxel_m
    n_updated = 0
    for j in range(ny):
        vy = (origin[1] + j + 0.5) * voxel_m
        cx = a01 * vy + a02 * vz + b0
        cy = a11 * vy + a12 * vz + b1
        cz = a21 * vy + a22 * vz + b2
        if not per_column:
            # Pass 1 (vectorised): lidar-frame position, sin(elevation), azimuth in columns.
            for i in range(nx):
                x = a00 * voxel_x_m[i] + cx
                y = a10 * voxel_x_m[i] + cy
                z = a20 * voxel_x_m[i] + cz
                xs[i], ys[i], zs[i] = x, y, z
                ss[i], cfs[i] = _sin_elevation_and_column(x, y, z, max_range2, cols_plus_half, cols_per_rad)
        else:
            _deskewed_positions(
                nx, vy, vz, a00, a10, a20, cx, cy, cz, voxel_x_m, xs, ys, zs, ss, cfs, row_lut_rank,
                row_boundary_sin, rank_az0_cols, row_by_rank, azimuth_zero_rad, params, n_cols, poses,
            )  # fmt: skip
            for i in range(nx):
                ss[i], cfs[i] = _sin_elevation_and_column(
                    xs[i], ys[i], zs[i], max_range2, cols_plus_half, cols_per_rad
                )
        # Pass 2a (scalar, small tables): the row, as its first pixel and its azimuth offset in columns.
        for i in range(nx):
            s = ss[i]
            az_cols = 0.0
            first_pixel = -1
            if s >= s_low and s <= s_high:  # False for NaN: beyond max range, or the origin
                b = int((s - lut_s0) * lut_inv_bin)
                if b >= n_bins:  # s == s_high up to rounding
                    b = n_bins - 1
                # Bins are narrower than any row cell, so at most one boundary lies between the bin's lower
                # edge and s; the +inf sentinel keeps the top row in range.
                rank = row_lut_rank[np.uint64(b)]
                rank += 1 if s >= row_boundary_sin[np.uint64(rank)] else 0
                az_cols = rank_az0_cols[np.uint64(rank)]
                first_pixel = rank_pixel_offset[np.uint64(rank)]
            azs[i] = az_cols
            pix_row[i] = first_pixel
        # Pass 2b (vectorised): the column; decisions in the guard band of a column boundary are flagged here
        # and redone exactly below (a few per scan; an or-reduction: a counting one did not vectorise).
        any_near = np.int64(0)
        for i in range(nx):
            valid = pix_row[i] >= 0
            col_f = azs[i] + cfs[i] if valid else 0.5
            c32 = np.int32(col_f)  # col_f in (0, 2W + 1): truncation is floor
            frac = col_f - c32
            near = (frac < guard) | (frac > 1.0 - guard)
            c32 = c32 - n_cols32 if c32 >= n_cols32 else c32
            c32 = c32 - n_cols32 if c32 >= n_cols32 else c32
            pixs[i] = pix_row[i] + c32 if valid else -1
            any_near |= np.int64(near & valid)
        if any_near:
            for i in range(nx):
                if pix_row[i] >= 0:
                    col_f = azs[i] + cfs[i]
                    frac = col_f - math.floor(col_f)
                    if frac < guard or frac > 1.0 - guard:
                        az0 = azimuth_zero_rad[np.uint64(pix_row[i] // n_cols)]
                        pixs[i] = pix_row[i] + _exact_column(az0, ys[i], xs[i], cols_per_rad, n_cols)
        # Pass 2c (scalar gathers): signed distance along the pixel's own ray, -inf where nothing is fused.
        for i in range(nx):
            pix = pixs[i]
            sdf = -np.inf
            if pix >= 0:
                q = np.uint64(4 * pix)
                along = xs[i] * rays[q] + ys[i] * rays[q + np.uint64(1)] + zs[i] * rays[q + np.uint64(2)]
                sdf = meas[np.uint64(pix)] - (along - rays[q + np.uint64(3)])
            sdfs[i] = sdf
        # Pass 3 (vectorised): the running average (_fuse). The results go to scratch first: written straight
        # into the grid, the "unchanged" lanes became masked stores (slow).
        for i in range(nx):
            d_new[i], w_new[i], updated = _fuse(sdfs[i], dist[k, j, i], weight[k, j, i], fusion)
            n_updated += updated
        for i in range(nx):
            dist[k, j, i] = d_new[i]
            weight[k, j, i] = w_new[i]
    return n_updated


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _integrate_serial(
    dist: NDArray[np.float32],
    weight: NDArray[np.float32],
    origin: NDArray[np.int64],
    range_m: NDArray[np.float32],
    meas: NDArray[np.float32],
    voxel_x_m: NDArray[np.float64],
    rays: NDArray[np.float64],
    row_lut_rank: NDArray[np.int32],
    row_boundary_sin: NDArray[np.float64],
    rank_az0_cols: NDArray[np.float64],
    rank_pixel_offset: NDArray[np.int64],
    row_by_rank: NDArray[np.int32],
    azimuth_zero_rad: NDArray[np.float64],
    params: NDArray[np.float64],
    n_cols: int,
    poses: NDArray[np.float64],
    per_column: bool,
    voxel_m: float,
    trunc_m: float,
    inv_dropoff_span: float,
    use_dropoff: bool,
    max_weight: float,
    meas_weight: float,
    carving: bool,
    clear_no_return: bool,
    min_range_m: float,
    max_range_m: float,
    scratch: NDArray[np.float64],
    iscratch: NDArray[np.int64],
) -> int:
    """Integrates one scan on the calling thread; see ``LocalTsdf.integrate``. ``poses[n_cols]`` is the nominal pose.

    Each z-slice is processed a row of voxels (along x) at a time, in passes over that row, so that the
    arithmetic vectorises (4 doubles per AVX2 instruction) and only the table lookups stay scalar:

    1. lidar-frame position, s = sin(elevation) and the azimuth in columns (:func:`atan2_poly`), vectorised;
    2. the row from the s lookup table (scalar), the column (vectorised; decisions within the guard band of a
       column boundary are redone with libm), the signed distance along that pixel's ray (scalar gathers);
    3. the weighted running average, vectorised.

    The per-voxel work stays inside one function per slice on purpose: numba does not reliably inline helpers
    that take arrays, and the reference-count traffic of calling one per voxel costs more than the whole
    update. The helpers inlined into the row loop (``inline="always"``) take scalars only (``_fuse``), but for
    one (``_deskewed_positions``) whose arrays all die in the same loop: two or more that take arrays, or one
    whose arrays die at different points, leave NRT increments and decrements of their array arguments in the
    loop (the pruning pass gives up); called, they pay for the call. Either way the slice gets slower.
    ``error_model="numpy"`` (no ZeroDivisionError checks; every division here has a non-zero or a deliberately
    NaN-producing divisor) is what lets LLVM vectorise the loops.
    """
    _classify_ranges(range_m, meas, min_range_m, max_range_m, clear_no_return)
    nz, _, nx = dist.shape
    for i in range(nx):
        voxel_x_m[i] = (origin[0] + i + 0.5) * voxel_m
    rays_flat = rays.reshape(-1)
    max_range2 = max_range_m * max_range_m
    fusion = (trunc_m, inv_dropoff_span, use_dropoff, max_weight, meas_weight, carving)
    n_updated = 0
    for k in range(nz):
        n_updated += _integrate_slice(
            k, dist, weight, origin, meas, voxel_x_m, rays_flat, row_lut_rank, row_boundary_sin, rank_az0_cols,
            rank_pixel_offset, row_by_rank, azimuth_zero_rad, params, n_cols, poses, per_column, voxel_m,
            fusion, max_range2, scratch[k], iscratch[k],
        )  # fmt: skip
    return n_updated


@numba.njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def _integrate_parallel(
    dist: NDArray[np.float32],
    weight: NDArray[np.float32],
    origin: NDArray[np.int64],
    range_m: NDArray[np.float32],
    meas: NDArray[np.float32],
    voxel_x_m: NDArray[np.float64],
    rays: NDArray[np.float64],
    row_lut_rank: NDArray[np.int32],
    row_boundary_sin: NDArray[np.float64],
    rank_az0_cols: NDArray[np.float64],
    rank_pixel_offset: NDArray[np.int64],
    row_by_rank: NDArray[np.int32],
    azimuth_zero_rad: NDArray[np.float64],
    params: NDArray[np.float64],
    n_cols: int,
    poses: NDArray[np.float64],
    per_column: bool,
    voxel_m: float,
    trunc_m: float,
    inv_dropoff_span: float,
    use_dropoff: bool,
    max_weight: float,
    meas_weight: float,
    carving: bool,
    clear_no_return: bool,
    min_range_m: float,
    max_range_m: float,
    scratch: NDArray[np.float64],
    iscratch: NDArray[np.int64],
) -> int:
    """``_integrate_serial`` with the z-slices shared out between numba's threads (``prange``).

    Every voxel, and every scratch row, belongs to one slice, so nothing is written outside a thread's own
    slices except the reduction ``n_updated``, and the result does not depend on the thread count.
    """
    _classify_ranges(range_m, meas, min_range_m, max_range_m, clear_no_return)
    nz, _, nx = dist.shape
    for i in range(nx):
        voxel_x_m[i] = (origin[0] + i + 0.5) * voxel_m
    rays_flat = rays.reshape(-1)
    max_range2 = max_range_m * max_range_m
    fusion = (trunc_m, inv_dropoff_span, use_dropoff, max_weight, meas_weight, carving)
    n_updated = 0
    for k in numba.prange(nz):
        n_updated += _integrate_slice(
            k, dist, weight, origin, meas, voxel_x_m, rays_flat, row_lut_rank, row_boundary_sin, rank_az0_cols,
            rank_pixel_offset, row_by_rank, azimuth_zero_rad, params, n_cols, poses, per_column, voxel_m,
            fusion, max_range2, scratch[k], iscratch[k],
        )  # fmt: skip
    return n_updated


@numba.njit(cache=True, nogil=True)
def _shift_in_place(
    dist: NDArray[np.float32], weight: NDArray[np.float32], di: int, dj: int, dk: int
) -> None:
    """new[k, j, i] = old[k + dk, j + dj, i + di], unknown where the source is outside the grid.

    Each axis is walked in the direction of its shift, so every source cell is read before it is overwritten
    (the source is always ahead of the destination in walk order) and no scratch buffer is needed.
    """
    nz, ny, nx = dist.shape
    for kk in range(nz):
        k = kk if dk >= 0 else nz - 1 - kk
        sk = k + dk
        for jj in range(ny):
            j = jj if dj >= 0 else ny - 1 - jj
            sj = j + dj
            row_inside = 0 <= sk < nz and 0 <= sj < ny
            for ii in range(nx):
                i = ii if di >= 0 else nx - 1 - ii
                si = i + di
                if row_inside and 0 <= si < nx:
                    dist[k, j, i] = dist[sk, sj, si]
                    weight[k, j, i] = weight[sk, sj, si]
                else:
                    dist[k, j, i] = 0.0
                    weight[k, j, i] = 0.0
