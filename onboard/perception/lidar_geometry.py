"""Ouster LiDAR ray geometry for the destaggered range image, and its fast inverse projection.

Everything here is derived from the sensor's metadata (``ouster.sdk.core.SensorInfo``), never from constants:
the per-pixel rays come from ``core.XYZLut`` itself, so a point ``origin + range * direction`` is exactly the
point the SDK would produce for that pixel (including ``beam_to_lidar_transform`` and
``lidar_to_sensor_transform``, i.e. the beam-origin offset and the 180 degree lidar -> sensor rotation).

Frames (Ouster naming):
    * lidar frame: +x towards the connector, +z up, the frame in which the beam altitude/azimuth angles live.
    * sensor frame: the lidar frame rotated 180 deg about z and shifted up by ~36 mm (from
      ``lidar_to_sensor_transform``). All public arrays here are in the sensor frame unless named ``_lidar``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numba
import numpy as np
import ouster.sdk.core as core
from numpy.typing import NDArray

__all__ = ["ATAN2_POLY_MAX_ERR_RAD", "LidarGeometry", "atan2_poly", "project_lidar_vector"]

# Two ranges (mm, the unit XYZLut takes) at which the SDK LUT is evaluated; their difference gives the
# direction, either one then gives the origin. Far apart so that the subtraction loses no precision.
_LUT_RANGE_NEAR_MM = 1_000
_LUT_RANGE_FAR_MM = 101_000

# The row lookup table is indexed by s = sin(el) = z / |v|; its bins are this many times narrower than the
# narrowest row cell in s, so that a bin holds at most one row boundary and one comparison resolves it. With 16
# bins per cell only about one bin in 16 holds a boundary, so that comparison is nearly always predicted right
# (fewer bins per cell made the TSDF update measurably slower). A row cell [a, b] is about cos(el) (b - a) wide in
# s, so the cap (4 MB of int32) rejects only fans spaced more finely than ~0.001-0.002 deg (or beams within a
# few tenths of a degree of the poles) rather than projecting them wrongly.
_ROW_LUT_OVERSAMPLING = 16
_ROW_LUT_MAX_BINS = 1 << 20

# Tolerance (rad) for checking that the SDK rays have the structure the projection relies on.
_ANGLE_CHECK_TOL_RAD = 1e-7


_Scalar = TypeVar("_Scalar", bound=np.generic)


def _readonly(a: NDArray[_Scalar]) -> NDArray[_Scalar]:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class LidarGeometry:
    """Ray geometry of one Ouster sensor configuration, for its destaggered range image.

    Build it with :meth:`from_sensor_info` or :meth:`from_metadata_json`; the constructor takes the derived
    tables and is not meant to be called directly. All arrays are read-only.

    Attributes:
        rows: number of beams H (rows of the range image).
        columns: number of columns W per frame.
        ray_directions_sensor: (H, W, 3) float64 unit ray directions, sensor frame, destaggered layout.
        ray_origins_sensor_m: (H, W, 3) float64 ray origins in metres, sensor frame: the SDK point of pixel
            (r, c) with range ``rho`` (m) is ``ray_origins_sensor_m[r, c] + rho * ray_directions_sensor[r, c]``.
        beam_altitude_rad: (H,) elevation of each row's rays above the lidar-frame xy plane.
        beam_azimuth_zero_rad: (H,) lidar-frame azimuth (atan2(y, x)) of column 0 of each destaggered row;
            column c of row r points at ``beam_azimuth_zero_rad[r] - 2 pi c / W`` (Ouster columns sweep
            clockwise seen from above). The per-beam azimuth offsets are folded in here.
        lidar_to_sensor_rotation: (3, 3) rotation taking lidar-frame vectors into the sensor frame.
        lidar_origin_sensor_m: (3,) lidar-frame origin expressed in the sensor frame (m). Projection measures
            directions from this point.
        pixel_shift_by_row: (H,) the SDK's destagger shifts (staggered column + shift = destaggered column).
    """

    rows: int
    columns: int
    ray_directions_sensor: NDArray[np.float64]
    ray_origins_sensor_m: NDArray[np.float64]
    beam_altitude_rad: NDArray[np.float64]
    beam_azimuth_zero_rad: NDArray[np.float64]
    lidar_to_sensor_rotation: NDArray[np.float64]
    lidar_origin_sensor_m: NDArray[np.float64]
    pixel_shift_by_row: NDArray[np.int64]
    # Fast-projection tables (see project_lidar_vector). Kept as fields so the numba kernels can take them.
    rays_lidar_table: NDArray[np.float64] = field(repr=False)
    """(H * W, 4): [dx, dy, dz, origin . direction] per pixel, lidar frame, row-major (r * W + c)."""
    row_by_rank: NDArray[np.int32] = field(repr=False)
    """(H,) rows sorted by ascending altitude."""
    row_lut_rank: NDArray[np.int32] = field(repr=False)
    """Per bin of s = sin(el): altitude rank of the row owning the bin's lower edge."""
    row_boundary_sin: NDArray[np.float64] = field(repr=False)
    """(H,) sine of the row boundaries (mid-angles between altitude-sorted neighbouring beams), ascending, then
    a +inf sentinel."""
    rank_azimuth_zero_columns: NDArray[np.float64] = field(repr=False)
    """(H,) per altitude rank: ``beam_azimuth_zero_rad`` of that row times ``columns_per_rad``."""
    rank_pixel_offset: NDArray[np.int64] = field(repr=False)
    """(H,) per altitude rank: the row's first pixel in the row-major image, ``row * W``."""
    projection_params: NDArray[np.float64] = field(repr=False)
    """[s_fov_low, s_fov_high, lut_s0, lut_inv_bin, columns_per_rad, column_guard_columns]."""

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_metadata_json(cls, path_or_json: str | os.PathLike[str]) -> LidarGeometry:
        """Builds the geometry from an Ouster metadata JSON document.

        Args:
            path_or_json: a path to the metadata file, or the JSON text itself (recognised by a leading '{').

        Returns:
            The geometry of that sensor configuration.

        Raises:
            ValueError: if the metadata cannot be parsed or describes an unsupported geometry.
        """
        text = os.fspath(path_or_json)
        if not text.lstrip().startswith("{"):
            text = Path(text).read_text(encoding="utf-8")
        try:
            json.loads(text)  # the SDK's parser error messages are terse; fail on malformed JSON ourselves
            info = core.SensorInfo(text)
        except (ValueError, RuntimeError) as e:
            raise ValueError(f"cannot parse Ouster sensor metadata: {e}") from e
        return cls.from_sensor_info(info)

    @classmethod
    def from_sensor_info(cls, info: core.SensorInfo) -> LidarGeometry:
        """Builds the geometry from an ``ouster.sdk.core.SensorInfo``.

        The rays are obtained by evaluating ``core.XYZLut`` on constant range images at two ranges and
        destaggering the results with ``core.destagger``, so they agree with the SDK to rounding.

        Args:
            info: sensor metadata.

        Returns:
            The geometry of that sensor configuration.

        Raises:
            ValueError: if the rays do not have the structure the projection assumes (constant elevation
                per row, columns uniformly spaced in azimuth), or if fewer than two beams are present.
        """
        n_rows, n_cols = int(info.h), int(info.w)
        if n_rows < 2 or n_cols < 2:
            raise ValueError(f"need at least 2 beams and 2 columns, got {n_rows} x {n_cols}")
        lut = core.XYZLut(info, use_extrinsics=False)
        xyz_near_m = lut(np.full((n_rows, n_cols), _LUT_RANGE_NEAR_MM, dtype=np.uint32))
        xyz_far_m = lut(np.full((n_rows, n_cols), _LUT_RANGE_FAR_MM, dtype=np.uint32))
        # Destagger the point images (not the ranges): a constant range image is the same staggered or not,
        # but the pixel a ray belongs to moves with the per-row shift.
        xyz_near_m = np.asarray(core.destagger(info, np.ascontiguousarray(xyz_near_m)), dtype=np.float64)
        xyz_far_m = np.asarray(core.destagger(info, np.ascontiguousarray(xyz_far_m)), dtype=np.float64)
        span_m = (_LUT_RANGE_FAR_MM - _LUT_RANGE_NEAR_MM) * 1e-3
        directions = (xyz_far_m - xyz_near_m) / span_m
        norms = np.linalg.norm(directions, axis=2, keepdims=True)
        if not np.all(np.abs(norms - 1.0) < 1e-6):
            raise ValueError(
                "XYZLut directions are not unit vectors: lidar_to_sensor_transform is not rigid?"
            )
        directions = directions / norms
        origins_m = xyz_near_m - (_LUT_RANGE_NEAR_MM * 1e-3) * directions

        lidar_to_sensor = np.asarray(info.lidar_to_sensor_transform, dtype=np.float64)
        rot_ls = lidar_to_sensor[:3, :3].copy()
        lidar_origin_sensor_m = lidar_to_sensor[:3, 3] * 1e-3  # the SDK stores this translation in mm
        return cls._from_rays(
            directions, origins_m, rot_ls, lidar_origin_sensor_m, np.asarray(info.format.pixel_shift_by_row)
        )

    @classmethod
    def _from_rays(
        cls,
        directions_sensor: NDArray[np.float64],
        origins_sensor_m: NDArray[np.float64],
        lidar_to_sensor_rotation: NDArray[np.float64],
        lidar_origin_sensor_m: NDArray[np.float64],
        pixel_shift_by_row: NDArray[np.integer],
    ) -> LidarGeometry:
        n_rows, n_cols = directions_sensor.shape[:2]
        # Row-vector form of R^T d: directions in the lidar frame, where the beam angles are defined.
        dirs_lidar = directions_sensor @ lidar_to_sensor_rotation
        elev = np.arcsin(np.clip(dirs_lidar[..., 2], -1.0, 1.0))
        altitude_rad = elev[:, 0].copy()
        if np.max(np.abs(elev - altitude_rad[:, None])) > _ANGLE_CHECK_TOL_RAD:
            raise ValueError("ray elevation varies along a row; not a spinning-LiDAR geometry")
        azimuth = np.arctan2(dirs_lidar[..., 1], dirs_lidar[..., 0])
        col_angle = 2.0 * np.pi * np.arange(n_cols) / n_cols
        # Residual of the model azimuth = az0[r] - 2 pi c / W, averaged on the circle per row.
        resid = azimuth + col_angle[None, :]
        az0 = np.arctan2(np.sin(resid).mean(axis=1), np.cos(resid).mean(axis=1))
        err = np.angle(np.exp(1j * (resid - az0[:, None])))
        if np.max(np.abs(err)) > _ANGLE_CHECK_TOL_RAD:
            raise ValueError(
                "destaggered columns are not uniformly spaced in azimuth (clockwise, 2 pi / W); "
                f"max deviation {np.max(np.abs(err)):.3g} rad"
            )

        order = np.argsort(altitude_rad, kind="stable").astype(np.int32)
        alt_sorted = altitude_rad[order]
        gaps = np.diff(alt_sorted)
        if np.min(gaps) <= 1e-9:
            raise ValueError("two beams share the same altitude angle; nearest-row projection is ambiguous")
        boundaries = 0.5 * (alt_sorted[1:] + alt_sorted[:-1])
        # The vertical FOV extends half a beam spacing beyond the outermost beams.
        fov_low = max(alt_sorted[0] - 0.5 * gaps[0], -0.5 * np.pi)
        fov_high = min(alt_sorted[-1] + 0.5 * gaps[-1], 0.5 * np.pi)
        # Rows are decided on s = sin(el) = z / |v|, a monotonic function of the elevation on [-pi/2, pi/2]
        # (no asin; the sqrt is cheap in the TSDF's vectorised pass), whose row cells are nearly uniform.
        boundary_s = np.sin(boundaries)
        s_low, s_high = math.sin(fov_low), math.sin(fov_high)

        cells = np.diff(np.concatenate(([s_low], boundary_s, [s_high])))
        bin_width = float(np.min(cells)) / _ROW_LUT_OVERSAMPLING
        n_bins = math.ceil((s_high - s_low) / bin_width) + 1
        if n_bins > _ROW_LUT_MAX_BINS:
            raise ValueError(
                f"beam altitudes too closely spaced for the row lookup table ({n_bins} bins > {_ROW_LUT_MAX_BINS})"
            )
        bin_width = (s_high - s_low) / (n_bins - 1)
        bin_lower_edges = s_low + bin_width * np.arange(n_bins)
        # Rank owning each bin's lower edge: the number of boundaries at or below it.
        first_rank = np.searchsorted(boundary_s, bin_lower_edges, side="right").astype(np.int32)
        # The kernel's single comparison needs at most one boundary per bin (plus a rounding margin).
        per_bin = np.searchsorted(boundary_s, bin_lower_edges + 1.01 * bin_width, side="right") - first_rank
        if np.max(per_bin) > 1:
            raise ValueError("row lookup table has a bin with two row boundaries")

        origin_dot_dir = np.einsum("rck,rck->rc", origins_sensor_m - lidar_origin_sensor_m, directions_sensor)
        rays_lidar = np.empty((n_rows * n_cols, 4), dtype=np.float64)
        rays_lidar[:, :3] = dirs_lidar.reshape(-1, 3)
        # origin . direction in the lidar frame (dot products are frame-invariant once the lidar origin is
        # subtracted), so the kernel can evaluate (p - o) . d directly from lidar-frame coordinates.
        rays_lidar[:, 3] = origin_dot_dir.reshape(-1)
        cols_per_rad = n_cols / (2.0 * np.pi)
        column_guard = _COLUMN_GUARD_SAFETY * ATAN2_POLY_MAX_ERR_RAD * cols_per_rad
        params = np.array([s_low, s_high, s_low, 1.0 / bin_width, cols_per_rad, column_guard])

        return cls(
            rows=int(n_rows),
            columns=int(n_cols),
            ray_directions_sensor=_readonly(directions_sensor),
            ray_origins_sensor_m=_readonly(origins_sensor_m),
            beam_altitude_rad=_readonly(altitude_rad),
            beam_azimuth_zero_rad=_readonly(az0),
            lidar_to_sensor_rotation=_readonly(lidar_to_sensor_rotation),
            lidar_origin_sensor_m=_readonly(np.asarray(lidar_origin_sensor_m, dtype=np.float64)),
            pixel_shift_by_row=_readonly(np.asarray(pixel_shift_by_row, dtype=np.int64)),
            rays_lidar_table=_readonly(rays_lidar),
            row_by_rank=_readonly(order),
            row_lut_rank=_readonly(first_rank),
            row_boundary_sin=_readonly(np.append(boundary_s, np.inf)),
            rank_azimuth_zero_columns=_readonly(az0[order] * cols_per_rad),
            rank_pixel_offset=_readonly(order.astype(np.int64) * n_cols),
            projection_params=_readonly(params),
        )

    # ------------------------------------------------------------------ derived quantities

    @property
    def vertical_fov_rad(self) -> tuple[float, float]:
        """(lowest, highest) elevation, in the lidar frame, that projects onto a row."""
        s_low, s_high = float(self.projection_params[0]), float(self.projection_params[1])
        return (math.asin(s_low), math.asin(s_high))

    def points_sensor_m(self, range_m: NDArray[np.floating]) -> NDArray[np.float64]:
        """Returns the (H, W, 3) sensor-frame points of a destaggered range image (m); range 0 gives the origin.

        Args:
            range_m: (H, W) destaggered ranges in metres.
        """
        r = np.asarray(range_m, dtype=np.float64)
        if r.shape != (self.rows, self.columns):
            raise ValueError(f"range image shape {r.shape} != {(self.rows, self.columns)}")
        return self.ray_origins_sensor_m + r[..., None] * self.ray_directions_sensor

    # ------------------------------------------------------------------ inverse projection

    def project_sensor_directions(
        self, directions_sensor: NDArray[np.floating]
    ) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        """Finds, for each sensor-frame direction, the pixel whose ray it is nearest to.

        The row is the beam of nearest altitude (any altitude spacing), the column the nearest column of that
        row's azimuths (per-beam azimuth offsets included). Directions need not be normalised.

        Args:
            directions_sensor: (..., 3) directions in the sensor frame.

        Returns:
            (rows, columns), each of shape (...), int32; both -1 outside the vertical field of view (or for a
            zero vector).
        """
        d = np.asarray(directions_sensor, dtype=np.float64)
        if d.shape[-1] != 3:
            raise ValueError(f"directions must have a trailing axis of 3, got shape {d.shape}")
        flat_lidar = np.ascontiguousarray(d.reshape(-1, 3) @ self.lidar_to_sensor_rotation)
        rows = np.empty(flat_lidar.shape[0], dtype=np.int32)
        cols = np.empty(flat_lidar.shape[0], dtype=np.int32)
        _project_many(
            flat_lidar,
            self.row_by_rank,
            self.row_lut_rank,
            self.row_boundary_sin,
            self.beam_azimuth_zero_rad,
            self.projection_params,
            self.columns,
            rows,
            cols,
        )
        return rows.reshape(d.shape[:-1]), cols.reshape(d.shape[:-1])

    def project_sensor_points(
        self, points_sensor_m: NDArray[np.floating]
    ) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        """Like :meth:`project_sensor_directions`, for points: the direction is taken from the lidar origin.

        Args:
            points_sensor_m: (..., 3) points in the sensor frame (m).

        Returns:
            (rows, columns) int32 arrays, -1 outside the vertical field of view.
        """
        p = np.asarray(points_sensor_m, dtype=np.float64)
        return self.project_sensor_directions(p - self.lidar_origin_sensor_m)


# atan on [0, 1] as t * P(t^2), P of degree 7 (a least-squares fit on Chebyshev nodes): about 20 flops, no
# table and no branch, so that the TSDF's per-voxel loop vectorises. Its error is 4.31e-8 rad at most (checked
# on a fine grid in tests/onboard/test_tsdf_kernels.py); the bound below leaves a margin for rounding.
ATAN2_POLY_MAX_ERR_RAD = 5e-8
_ATAN_P0 = 0.9999992490880174
_ATAN_P1 = -0.33329538038522805
_ATAN_P2 = 0.19943081188139317
_ATAN_P3 = -0.13892041200847055
_ATAN_P4 = 0.09601656395254879
_ATAN_P5 = -0.055381697869454
_ATAN_P6 = 0.021509254242373974
_ATAN_P7 = -0.003960257233006234
# Column decisions closer than (this factor x the polynomial's error bound, in columns) to a column boundary are
# redone with libm's atan2, so the approximation never changes which column is chosen. At W = 512 the guard is
# ~3e-5 columns: ~7e-5 of the voxels take the slow path.
_COLUMN_GUARD_SAFETY = 8.0


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def atan2_poly(y: float, x: float) -> float:
    """atan2(y, x) to within ``ATAN2_POLY_MAX_ERR_RAD``, branch-free (selects only), 0 for x = y = 0.

    Inlined into the callers (numba IR inlining), so it vectorises inside their loops.
    """
    ax = abs(x)
    ay = abs(y)
    # Octant reduction: t in [0, 1], then undo the swap and the signs.
    t = min(ax, ay) / max(max(ax, ay), 1e-300)
    t2 = t * t
    p = _ATAN_P7
    p = p * t2 + _ATAN_P6
    p = p * t2 + _ATAN_P5
    p = p * t2 + _ATAN_P4
    p = p * t2 + _ATAN_P3
    p = p * t2 + _ATAN_P2
    p = p * t2 + _ATAN_P1
    p = p * t2 + _ATAN_P0
    a = t * p
    a = 0.5 * math.pi - a if ay > ax else a
    a = math.pi - a if x < 0.0 else a
    return -a if y < 0.0 else a


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def project_lidar_vector(
    x: float,
    y: float,
    z: float,
    row_by_rank: NDArray[np.int32],
    row_lut_rank: NDArray[np.int32],
    row_boundary_sin: NDArray[np.float64],
    azimuth_zero_rad: NDArray[np.float64],
    params: NDArray[np.float64],
    n_cols: int,
    clamp_rows: bool,
) -> tuple[int, int]:
    """Nearest pixel of a lidar-frame vector (scalar numba kernel; the TSDF has its own vectorised passes).

    The result is the nearest-altitude row and, within it, the nearest column: the same decision as
    ``row = argmin |asin(z/|v|) - altitude|`` and ``col = floor((az0[row] - atan2(y, x)) W / 2pi + 0.5) mod W``,
    computed faster:

    * elevation without asin: s = z / |v| = sin(el) is compared with the sine of the row-boundary angles (s is
      monotonic in the elevation on [-pi/2, pi/2], so the decision is the same as comparing angles); a lookup
      table on s, with bins narrower than any row, leaves one comparison;
    * azimuth from :func:`atan2_poly`, redone with libm's atan2 when within ``params[5]`` columns of a column
      boundary (several times the polynomial's error bound), so the chosen column is the same.

    Args:
        x: lidar-frame x of the vector.
        y: lidar-frame y.
        z: lidar-frame z.
        row_by_rank: ``LidarGeometry.row_by_rank``.
        row_lut_rank: ``LidarGeometry.row_lut_rank``.
        row_boundary_sin: ``LidarGeometry.row_boundary_sin``.
        azimuth_zero_rad: ``LidarGeometry.beam_azimuth_zero_rad``.
        params: ``LidarGeometry.projection_params``.
        n_cols: W.
        clamp_rows: if True, elevations outside the FOV map to the outermost row instead of -1.

    Returns:
        (row, column), or (-1, -1) outside the vertical FOV (when not clamping) or for a zero vector.
    """
    r2 = x * x + y * y + z * z
    if not (r2 > 0.0):
        return -1, -1
    s = z / math.sqrt(r2)
    if s < params[0]:
        if not clamp_rows:
            return -1, -1
        s = params[0]
    elif s > params[1]:
        if not clamp_rows:
            return -1, -1
        s = params[1]
    b = int((s - params[2]) * params[3])
    n_bins = row_lut_rank.shape[0]
    if b >= n_bins:  # s == s_high up to rounding; b >= 0 always since s >= params[2]
        b = n_bins - 1
    # Bins are narrower than any row cell (checked when the table is built), so at most one boundary lies
    # between the bin's lower edge and s. The +inf sentinel keeps the top row in range.
    rank = row_lut_rank[b]
    if s >= row_boundary_sin[rank]:
        rank += 1
    row = row_by_rank[rank]
    col_f = (azimuth_zero_rad[row] - atan2_poly(y, x)) * params[4] + 0.5
    col_floor = math.floor(col_f)
    frac = col_f - col_floor
    guard = params[5]
    if frac < guard or frac > 1.0 - guard:
        col_floor = math.floor((azimuth_zero_rad[row] - math.atan2(y, x)) * params[4] + 0.5)
    # (az0 - az) * W / 2pi lies within (-W, 2W): wrap with compares, not an integer division.
    col = int(col_floor)
    if col < 0:
        col += n_cols
    elif col >= n_cols:
        col -= n_cols
    if col >= n_cols:
        col -= n_cols
    return row, col


@numba.njit(cache=True, nogil=True)
def _project_many(
    vecs_lidar: NDArray[np.float64],
    row_by_rank: NDArray[np.int32],
    row_lut_rank: NDArray[np.int32],
    row_boundary_sin: NDArray[np.float64],
    azimuth_zero_rad: NDArray[np.float64],
    params: NDArray[np.float64],
    n_cols: int,
    rows_out: NDArray[np.int32],
    cols_out: NDArray[np.int32],
) -> None:
    for n in range(vecs_lidar.shape[0]):
        r, c = project_lidar_vector(
            vecs_lidar[n, 0],
            vecs_lidar[n, 1],
            vecs_lidar[n, 2],
            row_by_rank,
            row_lut_rank,
            row_boundary_sin,
            azimuth_zero_rad,
            params,
            n_cols,
            False,
        )
        rows_out[n] = r
        cols_out[n] = c
