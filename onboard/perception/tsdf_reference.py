"""Reference projective TSDF: the semantics of ``tsdf.LocalTsdf`` written plainly, for testing.

One Python loop over voxels, one voxel at a time, with direct trigonometry (``asin``, ``atan2``, an argmin
over the beam altitudes) instead of lookup tables, and the sensor-frame rays exactly as the SDK gives them.
It is slow (about a second per 64 x 64 x 16 scan) and meant to be obviously right, not fast.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.perception.lidar_geometry import LidarGeometry
from onboard.perception.occupancy import binarize
from onboard.perception.tsdf import TsdfConfig

__all__ = ["TsdfReference"]


def _rotation_from_quat_wxyz(quat: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


class TsdfReference:
    """Plain implementation of the local projective TSDF (same API as ``LocalTsdf``).

    Args:
        config: grid and integration parameters.
        origin_index: initial world voxel index of the grid's corner; default centres the grid on the origin.
    """

    def __init__(self, config: TsdfConfig | None = None, origin_index: tuple[int, int, int] | None = None):
        self._config = config if config is not None else TsdfConfig()
        nx, ny, nz = self._config.grid_shape_xyz
        self._dist = np.zeros((nz, ny, nx), dtype=np.float32)
        self._weight = np.zeros((nz, ny, nx), dtype=np.float32)
        if origin_index is None:
            origin_index = (-(nx // 2), -(ny // 2), -(nz // 2))
        self._origin = [int(v) for v in origin_index]

    @property
    def config(self) -> TsdfConfig:
        """The grid configuration."""
        return self._config

    @property
    def origin_index(self) -> tuple[int, int, int]:
        """World voxel index (i, j, k) of the grid's corner voxel."""
        return (self._origin[0], self._origin[1], self._origin[2])

    def distances_m(self) -> NDArray[np.float32]:
        """(nz, ny, nx) truncated signed distances (a copy)."""
        return self._dist.copy()

    def weights(self) -> NDArray[np.float32]:
        """(nz, ny, nx) accumulated weights (a copy)."""
        return self._weight.copy()

    def occupancy(self) -> NDArray[np.uint8]:
        """Binarised occupancy (unknown or distance < threshold = 1)."""
        return binarize(self._dist, self._weight, self._config.occupancy_threshold_m)

    # ------------------------------------------------------------------ translation

    def translate_voxels(self, delta_ijk: tuple[int, int, int]) -> None:
        """Moves the grid origin by ``delta_ijk`` voxels, keeping world-fixed content; new voxels unknown."""
        di, dj, dk = (int(v) for v in delta_ijk)
        nz, ny, nx = self._dist.shape
        new_dist = np.zeros_like(self._dist)
        new_weight = np.zeros_like(self._weight)
        for k in range(nz):
            for j in range(ny):
                for i in range(nx):
                    # New voxel (i, j, k) is the world voxel old (i + di, j + dj, k + dk).
                    si, sj, sk = i + di, j + dj, k + dk
                    if 0 <= si < nx and 0 <= sj < ny and 0 <= sk < nz:
                        new_dist[k, j, i] = self._dist[sk, sj, si]
                        new_weight[k, j, i] = self._weight[sk, sj, si]
        self._dist = new_dist
        self._weight = new_weight
        self._origin = [self._origin[0] + di, self._origin[1] + dj, self._origin[2] + dk]

    def recenter(self, position_enu_m: ArrayLike) -> tuple[int, int, int]:
        """Shifts the grid so that the position lies within half a voxel of the grid centre."""
        p = np.asarray(position_enu_m, dtype=np.float64)
        target = [
            math.floor(float(p[a]) / self._config.voxel_size_m + 0.5) - self._config.grid_shape_xyz[a] // 2
            for a in range(3)
        ]
        delta = (target[0] - self._origin[0], target[1] - self._origin[1], target[2] - self._origin[2])
        self.translate_voxels(delta)
        return delta

    # ------------------------------------------------------------------ integration

    @staticmethod
    def _project(p_lidar: NDArray[np.float64], geometry: LidarGeometry, clamp_rows: bool) -> tuple[int, int]:
        """Nearest pixel of a lidar-frame vector by direct trigonometry; (-1, -1) outside the vertical FOV."""
        rho = float(np.linalg.norm(p_lidar))
        if rho == 0.0:
            return -1, -1
        elevation = math.asin(max(-1.0, min(1.0, float(p_lidar[2]) / rho)))
        alt = geometry.beam_altitude_rad
        alt_sorted = np.sort(alt)
        # The FOV reaches half a beam spacing beyond the outermost beams.
        low = alt_sorted[0] - 0.5 * (alt_sorted[1] - alt_sorted[0])
        high = alt_sorted[-1] + 0.5 * (alt_sorted[-1] - alt_sorted[-2])
        if elevation < low or elevation > high:
            if not clamp_rows:
                return -1, -1
            elevation = min(max(elevation, low), high)
        row = int(np.argmin(np.abs(alt - elevation)))
        azimuth = math.atan2(float(p_lidar[1]), float(p_lidar[0]))
        # Column c of row r looks at azimuth az0[r] - 2 pi c / W (clockwise); take the nearest c.
        col_exact = (geometry.beam_azimuth_zero_rad[row] - azimuth) * geometry.columns / (2.0 * math.pi)
        col = math.floor(col_exact + 0.5) % geometry.columns
        return row, col

    def integrate(
        self,
        range_m: NDArray[np.floating],
        geometry: LidarGeometry,
        sensor_position_enu_m: ArrayLike,
        sensor_quat_enu: ArrayLike,
        column_positions_enu_m: NDArray[np.float64] | None = None,
        column_quats_enu: NDArray[np.float64] | None = None,
    ) -> int:
        """Integrates one destaggered range image; same contract as ``LocalTsdf.integrate``."""
        cfg = self._config
        trunc = cfg.truncation_m
        eps = cfg.dropoff_epsilon
        ranges = np.asarray(range_m, dtype=np.float32)
        rot_ls = geometry.lidar_to_sensor_rotation
        t_ls = geometry.lidar_origin_sensor_m
        nominal_rot = _rotation_from_quat_wxyz(sensor_quat_enu)
        nominal_pos = np.asarray(sensor_position_enu_m, dtype=np.float64)
        per_column = column_positions_enu_m is not None
        if per_column:
            assert column_quats_enu is not None
            col_rots = [_rotation_from_quat_wxyz(q) for q in np.asarray(column_quats_enu)]
            col_pos = np.asarray(column_positions_enu_m, dtype=np.float64)

        def to_frames(
            v_enu: NDArray[np.float64], rot: NDArray[np.float64], pos: NDArray[np.float64]
        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
            p_sensor = rot.T @ (v_enu - pos)
            p_lidar = rot_ls.T @ (p_sensor - t_ls)
            return p_sensor, p_lidar

        nz, ny, nx = self._dist.shape
        n_updated = 0
        for k in range(nz):
            for j in range(ny):
                for i in range(nx):
                    idx = np.array(
                        [self._origin[0] + i, self._origin[1] + j, self._origin[2] + k], dtype=np.float64
                    )
                    v_enu = (idx + 0.5) * cfg.voxel_size_m
                    p_sensor, p_lidar = to_frames(v_enu, nominal_rot, nominal_pos)
                    if per_column:
                        row, col = self._project(p_lidar, geometry, clamp_rows=True)
                        if row < 0:
                            continue
                        p_sensor, p_lidar = to_frames(v_enu, col_rots[col], col_pos[col])
                    if np.linalg.norm(p_lidar) > cfg.max_range_m:
                        continue
                    row, col = self._project(p_lidar, geometry, clamp_rows=False)
                    if row < 0:
                        continue
                    measured = float(ranges[row, col])
                    has_return = measured > 0.0 and math.isfinite(measured)
                    if has_return and cfg.min_range_m <= measured <= cfg.max_range_m:
                        # Distance along the pixel's own ray (origin o, unit direction d, sensor frame).
                        along = float(
                            np.dot(
                                p_sensor - geometry.ray_origins_sensor_m[row, col],
                                geometry.ray_directions_sensor[row, col],
                            )
                        )
                        sdf = measured - along
                        if sdf < -trunc:
                            continue  # far behind the surface: unobserved
                        if sdf > trunc:
                            if not cfg.space_carving:
                                continue
                            sdf = trunc
                    elif measured > cfg.max_range_m or (cfg.clear_no_return and not has_return):
                        if not cfg.space_carving:
                            continue
                        sdf = trunc  # free space up to max range
                    else:
                        continue  # no return, or a return inside min range
                    w = cfg.measurement_weight
                    if cfg.use_weight_dropoff and sdf < -eps:
                        w = cfg.measurement_weight * ((trunc + sdf) / (trunc - eps))
                    w_old = float(self._weight[k, j, i])
                    w_new = w_old + w
                    if w_new < 1e-6:
                        continue
                    self._dist[k, j, i] = (float(self._dist[k, j, i]) * w_old + sdf * w) / w_new
                    self._weight[k, j, i] = min(w_new, cfg.max_weight)
                    n_updated += 1
        return n_updated
