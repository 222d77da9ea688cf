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

__all__ = ["LidarGeometry", "project_lidar_vector"]

# Two ranges (mm, the unit XYZLut takes) at which the SDK LUT is evaluated; their difference gives the
# direction, either one then gives the origin. Far apart so that the subtraction loses no precision.
_LUT_RANGE_NEAR_MM = 1_000
_LUT_RANGE_FAR_MM = 101_000

# The row lookup table is indexed by u = sin(el) |sin(el)|; its bins are this many times narrower than the
# narrowest row cell in u, so that a bin holds at most one row boundary and one comparison resolves it.
# A row cell [a, b] is at least (b - a)^2 / 2 wide in u, so the cap (4 MB of int32) allows beam spacings down
# to about 0.06 deg over a +-22.5 deg fan; finer fans are rejected rather than projected wrongly.
_ROW_LUT_OVERSAMPLING = 2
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
    """Per bin of u = sin(el) |sin(el)|: altitude rank of the row owning the bin's lower edge."""
    row_boundary_u: NDArray[np.float64] = field(repr=False)
    """(H,) u of the row boundaries (mid-angles between altitude-sorted neighbouring beams), ascending, then a
    +inf sentinel."""
    projection_params: NDArray[np.float64] = field(repr=False)
    """[u_fov_low, u_fov_high, lut_u0, lut_inv_bin, columns_per_rad, column_guard_columns]."""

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
        # Rows are decided on u = sin(el) |sin(el)| = z |z| / |v|^2, a monotonic function of the elevation
        # that the kernel gets with one division and no sqrt or asin.
        boundary_u = _signed_sin_sq(boundaries)
        u_low, u_high = float(_signed_sin_sq(fov_low)), float(_signed_sin_sq(fov_high))

        cells = np.diff(np.concatenate(([u_low], boundary_u, [u_high])))
        bin_width = float(np.min(cells)) / _ROW_LUT_OVERSAMPLING
        n_bins = math.ceil((u_high - u_low) / bin_width) + 1
        if n_bins > _ROW_LUT_MAX_BINS:
            raise ValueError(
                f"beam altitudes too closely spaced for the row lookup table ({n_bins} bins > {_ROW_LUT_MAX_BINS})"
            )
        bin_width = (u_high - u_low) / (n_bins - 1)
        bin_lower_edges = u_low + bin_width * np.arange(n_bins)
        # Rank owning each bin's lower edge: the number of boundaries at or below it.
        first_rank = np.searchsorted(boundary_u, bin_lower_edges, side="right").astype(np.int32)
        # The kernel's single comparison needs at most one boundary per bin (plus a rounding margin).
        per_bin = np.searchsorted(boundary_u, bin_lower_edges + 1.01 * bin_width, side="right") - first_rank
        if np.max(per_bin) > 1:
            raise ValueError("row lookup table has a bin with two row boundaries")

        origin_dot_dir = np.einsum("rck,rck->rc", origins_sensor_m - lidar_origin_sensor_m, directions_sensor)
        rays_lidar = np.empty((n_rows * n_cols, 4), dtype=np.float64)
        rays_lidar[:, :3] = dirs_lidar.reshape(-1, 3)
        # origin . direction in the lidar frame (dot products are frame-invariant once the lidar origin is
        # subtracted), so the kernel can evaluate (p - o) . d directly from lidar-frame coordinates.
        rays_lidar[:, 3] = origin_dot_dir.reshape(-1)
        cols_per_rad = n_cols / (2.0 * np.pi)
        column_guard = _COLUMN_GUARD_SAFETY * _ATAN_TABLE_MAX_ERR_RAD * cols_per_rad
        params = np.array([u_low, u_high, u_low, 1.0 / bin_width, cols_per_rad, column_guard])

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
            row_boundary_u=_readonly(np.append(boundary_u, np.inf)),
            projection_params=_readonly(params),
        )

    # ------------------------------------------------------------------ derived quantities

    @property
    def vertical_fov_rad(self) -> tuple[float, float]:
        """(lowest, highest) elevation, in the lidar frame, that projects onto a row."""
        u_low, u_high = float(self.projection_params[0]), float(self.projection_params[1])
        return (
            math.copysign(math.asin(math.sqrt(abs(u_low))), u_low),
            math.copysign(math.asin(math.sqrt(abs(u_high))), u_high),
        )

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
            self.row_boundary_u,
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


def _signed_sin_sq(angle_rad: float | NDArray[np.float64]) -> NDArray[np.float64]:
    sin = np.sin(angle_rad)
    return np.asarray(sin * np.abs(sin), dtype=np.float64)


# atan on [0, 1] by linear interpolation in a table: the error is at most h^2 / 8 * max|atan''| with
# h = 1 / _ATAN_TABLE_BINS and max|atan''| = 3 sqrt(3) / 8 (at 1 / sqrt 3), i.e. 7.7e-8 rad for 1024 bins.
_ATAN_TABLE_BINS = 1024
_ATAN_TABLE = np.arctan(np.linspace(0.0, 1.0, _ATAN_TABLE_BINS + 1))
_ATAN_TABLE_MAX_ERR_RAD = (1.0 / _ATAN_TABLE_BINS) ** 2 / 8.0 * (3.0 * math.sqrt(3.0) / 8.0) + 1e-15
# Column decisions closer than (this factor x the table's error bound, in columns) to a column boundary are
# redone with libm's atan2, so the table never changes which column is chosen. At W = 512 the guard is
# ~5e-5 columns: ~1e-4 of the voxels take the slow path.
_COLUMN_GUARD_SAFETY = 8.0


@numba.njit(cache=True, nogil=True, inline="always")
def _atan2_table(y: float, x: float) -> float:
    """atan2(y, x) to within ``_ATAN_TABLE_MAX_ERR_RAD``, without libm (~30-70 ns a call on the target VMs)."""
    ax = abs(x)
    ay = abs(y)
    swap = ay > ax
    if swap:
        t = ax / ay
    elif ax > 0.0:
        t = ay / ax
    else:
        return 0.0
    # Octant reduction: t in [0, 1], then undo the swap and the signs.
    u = t * _ATAN_TABLE_BINS
    b = int(u)
    if b >= _ATAN_TABLE_BINS:
        b = _ATAN_TABLE_BINS - 1
    a = _ATAN_TABLE[b] + (u - b) * (_ATAN_TABLE[b + 1] - _ATAN_TABLE[b])
    if swap:
        a = 0.5 * math.pi - a
    if x < 0.0:
        a = math.pi - a
    if y < 0.0:
        a = -a
    return a


@numba.njit(cache=True, nogil=True, inline="always")
def project_lidar_vector(
    x: float,
    y: float,
    z: float,
    row_by_rank: NDArray[np.int32],
    row_lut_rank: NDArray[np.int32],
    row_boundary_u: NDArray[np.float64],
    azimuth_zero_rad: NDArray[np.float64],
    params: NDArray[np.float64],
    n_cols: int,
    clamp_rows: bool,
) -> tuple[int, int]:
    """Nearest pixel of a lidar-frame vector (numba kernel shared by the geometry and the TSDF).

    The result is the nearest-altitude row and, within it, the nearest column: the same decision as
    ``row = argmin |asin(z/|v|) - altitude|`` and ``col = floor((az0[row] - atan2(y, x)) W / 2pi + 0.5) mod W``,
    computed faster:

    * elevation without sqrt or asin: u = z |z| / |v|^2 = sin(el) |sin(el)| is compared with the u of the
      row-boundary angles (u is monotonic in the elevation on [-pi/2, pi/2], so the decision is the same as
      comparing angles); a lookup table on u, with bins narrower than any row, leaves one comparison;
    * azimuth from an interpolated atan table, redone with libm's atan2 when within ``params[5]`` columns of
      a column boundary (several times the table's error bound), so the chosen column is the same.

    Args:
        x: lidar-frame x of the vector.
        y: lidar-frame y.
        z: lidar-frame z.
        row_by_rank: ``LidarGeometry.row_by_rank``.
        row_lut_rank: ``LidarGeometry.row_lut_rank``.
        row_boundary_u: ``LidarGeometry.row_boundary_u``.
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
    u = z * abs(z) / r2
    if u < params[0]:
        if not clamp_rows:
            return -1, -1
        u = params[0]
    elif u > params[1]:
        if not clamp_rows:
            return -1, -1
        u = params[1]
    b = int((u - params[2]) * params[3])
    n_bins = row_lut_rank.shape[0]
    if b >= n_bins:  # u == u_high up to rounding; b >= 0 always since u >= params[2]
        b = n_bins - 1
    # Bins are narrower than any row cell (checked when the table is built), so at most one boundary lies
    # between the bin's lower edge and u. (Deliberately no loop here: inlined into the TSDF kernel, a loop
    # made the whole voxel loop ~2x slower.) The +inf sentinel keeps the top row in range.
    rank = row_lut_rank[b]
    if u >= row_boundary_u[rank]:
        rank += 1
    row = row_by_rank[rank]
    col_f = (azimuth_zero_rad[row] - _atan2_table(y, x)) * params[4] + 0.5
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
    row_boundary_u: NDArray[np.float64],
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
            row_boundary_u,
            azimuth_zero_rad,
            params,
            n_cols,
            False,
        )
        rows_out[n] = r
        cols_out[n] = c
