"""Local, vehicle-centred projective TSDF for a spinning LiDAR (fast numba implementation).

The grid is world-axis-aligned and gravity-aligned (ENU, never rotated) and translates by whole voxels to follow
the vehicle, so content that leaves the field of view but stays in the grid is kept (object permanence, thesis
5.3.2). Each scan is integrated projectively (thesis 3.4.4; Voxblox's projective LiDAR integrator): every voxel
centre is transformed into the sensor frame, projected onto the nearest pixel of the destaggered range image, and
updated with Voxblox's weighted running average. ``tsdf_reference.TsdfReference`` implements the same semantics
plainly and is the specification this module is tested against.

Storage layout (the model contract's): ``distances_m()[k, j, i]`` is the voxel whose centre is at world
``(origin_index + (i, j, k) + 0.5) * voxel_size_m`` (ENU, m), i.e. axes (z, y, x).

Performance: one 64 x 512 scan into the 64 x 64 x 16 grid takes about 3-4 ms on one thread and about 1.5 times
less on two (see ``benchmarks/bench_tsdf.py``); no allocation per scan beyond a few small validation temporaries.
The kernels are compiled with ``cache=True``. Numba's on-disk cache tracks only the defining file, so after
editing ``lidar_geometry.project_lidar_vector`` (inlined here) delete ``onboard/perception/__pycache__/*.nb*``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.perception.lidar_geometry import LidarGeometry, project_lidar_vector
from onboard.perception.occupancy import binarize

# Numba's OpenMP threads sleep between scans instead of spinning: a spinning worker took the core from the tick
# and the encoder (measured on 2 cores: scan -> setpoint p99 17.5 ms spinning, 6.9 ms passive, 7.4 single-threaded).
# libgomp reads this when numba starts its pool at the first parallel call, after this import; a user's setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "passive")

__all__ = ["LocalTsdf", "TsdfConfig", "recenter_origin_index"]

# Voxblox skips an update whose fused weight would be below this (kFloatEpsilon).
_MIN_FUSED_WEIGHT = 1e-6
_QUAT_MIN_NORM = 1e-9


@dataclass(frozen=True)
class TsdfConfig:
    """Validated TSDF parameters. Defaults reproduce the thesis grid with Voxblox's ROS integration rules.

    Weight model: every voxel update from one scan carries the constant weight ``measurement_weight``.
    The thesis' eq. 3.6 weight ``1/z^2`` is Voxblox's camera model: z is the depth along a camera's optical axis,
    whose range noise grows roughly with z^2. On a spinning LiDAR the sensor-frame z axis is *vertical*, so 1/z^2
    would give near-horizontal beams unbounded weight, and a time-of-flight LiDAR's range noise is nearly
    independent of range anyway (OS1: about +-1.5 to 3 cm). A range-dependent "beams per voxel" weight (Voxblox's
    projective integrator) does not apply either: projective integration samples each voxel exactly once per
    scan (its nearest pixel). Voxblox's own projective LiDAR integrator insists on constant weights. So a voxel's
    weight counts the scans that observed it, minus the drop-off behind surfaces.

    Attributes:
        grid_shape_xyz: voxels along world x (east), y (north), z (up).
        voxel_size_m: voxel edge length.
        truncation_m: truncation distance delta; signed distances are clamped to [-delta, +delta]. Default is
            4 voxels, Voxblox's ROS default (the thesis' delta = 4 v).
        max_weight: cap on the accumulated weight. 100 (10 s of scans at 10 Hz) rather than Voxblox's 10000: with
            a cap W a new observation moves a voxel by at least 1/(W + 1) of the disagreement, so stale content
            (a wrong detection, a moved obstacle) is overwritten within O(W) scans instead of never, while a
            static scene is still averaged over enough scans to suppress range noise.
        measurement_weight: weight of one observation (constant weight model, see above).
        use_weight_dropoff: Voxblox's drop-off: behind the surface, the weight falls linearly from full at
            ``-dropoff_epsilon_m`` to zero at ``-truncation_m`` (thesis eq. 3.6 without the 1/z^2 factor).
        dropoff_epsilon_m: epsilon of the drop-off; None means one voxel (Voxblox: epsilon = voxel size).
        space_carving: voxels in front of the surface beyond the truncation band are updated as free
            (+truncation_m). Without it only the band around surfaces is updated (and no clearing happens).
        clear_no_return: treat pixels without a return (range 0 or non-finite) as free space up to
            ``max_range_m`` (Voxblox's ``use_missing_points_for_clearing``). Off by default: a missing return can
            also be a dark or specular surface, and carving that into free space is the dangerous error.
        min_range_m: returns closer than this are ignored (hits on the vehicle's own frame and propellers).
        max_range_m: voxels farther than this from the sensor are not updated; returns beyond it only clear
            (they prove the space up to ``max_range_m`` is free but are not trusted as surfaces).
        occupancy_threshold_m: binarisation threshold (thesis 3.5.1: 0.1 m).
    """

    grid_shape_xyz: tuple[int, int, int] = (64, 64, 16)
    voxel_size_m: float = 0.2
    truncation_m: float = 0.8
    max_weight: float = 100.0
    measurement_weight: float = 1.0
    use_weight_dropoff: bool = True
    dropoff_epsilon_m: float | None = None
    space_carving: bool = True
    clear_no_return: bool = False
    min_range_m: float = 0.3
    max_range_m: float = 20.0
    occupancy_threshold_m: float = 0.1

    def __post_init__(self) -> None:
        shape = tuple(self.grid_shape_xyz)
        if len(shape) != 3 or not all(
            isinstance(n, int | np.integer) and not isinstance(n, bool) for n in shape
        ):
            raise ValueError(f"grid_shape_xyz must be three integers, got {self.grid_shape_xyz!r}")
        if min(shape) < 1:
            raise ValueError(f"grid_shape_xyz must be positive, got {shape}")
        object.__setattr__(self, "grid_shape_xyz", tuple(int(n) for n in shape))
        for name in ("voxel_size_m", "truncation_m", "max_weight", "measurement_weight", "max_range_m"):
            value = float(getattr(self, name))
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if self.dropoff_epsilon_m is None:
            object.__setattr__(self, "dropoff_epsilon_m", float(self.voxel_size_m))
        eps = float(self.dropoff_epsilon_m)  # type: ignore[arg-type]
        if not math.isfinite(eps) or not 0.0 <= eps < self.truncation_m:
            raise ValueError(f"dropoff_epsilon_m must lie in [0, truncation_m), got {eps}")
        if self.measurement_weight > self.max_weight:
            raise ValueError("measurement_weight must not exceed max_weight")
        if not math.isfinite(self.min_range_m) or not 0.0 <= self.min_range_m < self.max_range_m:
            raise ValueError(
                f"need 0 <= min_range_m < max_range_m, got {self.min_range_m}, {self.max_range_m}"
            )
        if not math.isfinite(self.occupancy_threshold_m):
            raise ValueError("occupancy_threshold_m must be finite")
        # The threshold must sit inside the truncation band with a voxel to spare, otherwise a voxel at the
        # threshold distance could never be told apart from free space (research notes 5.2, item 4).
        if self.truncation_m < self.occupancy_threshold_m + self.voxel_size_m - 1e-9:
            raise ValueError(
                f"truncation_m ({self.truncation_m}) must be >= occupancy_threshold_m + voxel_size_m "
                f"({self.occupancy_threshold_m + self.voxel_size_m})"
            )

    @property
    def grid_shape_zyx(self) -> tuple[int, int, int]:
        """Array shape of the grid, (nz, ny, nx)."""
        nx, ny, nz = self.grid_shape_xyz
        return (nz, ny, nx)

    @property
    def truncation_voxels(self) -> float:
        """Truncation distance in voxels."""
        return self.truncation_m / self.voxel_size_m

    @property
    def dropoff_epsilon(self) -> float:
        """The resolved drop-off epsilon (m)."""
        assert self.dropoff_epsilon_m is not None  # resolved in __post_init__
        return float(self.dropoff_epsilon_m)


def recenter_origin_index(config: TsdfConfig, position_enu_m: ArrayLike) -> tuple[int, int, int]:
    """Grid origin (corner voxel index) that puts ``position_enu_m`` at the grid centre, to within half a voxel.

    The grid centre is the corner shared by the central voxels (index n // 2 along each axis), so the vehicle
    always lies inside one of the central voxels, at most half a voxel from the exact centre along each axis.

    Args:
        config: the grid configuration.
        position_enu_m: (3,) vehicle position, world ENU, m.

    Returns:
        The integer voxel index (i, j, k) of the grid's corner voxel in the world.
    """
    p = np.asarray(position_enu_m, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"position_enu_m must be 3 finite numbers, got {position_enu_m!r}")
    out = []
    for axis in range(3):
        # floor(x + 0.5): round half up, so a position exactly on a boundary always gives the same answer.
        nearest_corner = math.floor(float(p[axis]) / config.voxel_size_m + 0.5)
        out.append(int(nearest_corner - config.grid_shape_xyz[axis] // 2))
    return (out[0], out[1], out[2])


class LocalTsdf:
    """Vehicle-centred, world-axis-aligned projective TSDF (numba, no per-scan allocation).

    The integration splits the grid's z-slices over ``threads`` numba threads; every voxel is updated by
    exactly one thread, so the result does not depend on the thread count.

    Args:
        config: grid and integration parameters.
        origin_index: initial integer voxel index of the grid's corner in the world; default centres the grid
            on the world origin. Use :meth:`recenter` to follow the vehicle.
        threads: numba threads for the integration, at most numba's pool size (``NUMBA_NUM_THREADS``). The
            default is one, the conservative choice where the cores are shared (the SITL on 2 cores); more
            pays where the companion computer has cores to spare.

    Raises:
        ValueError: on a bad origin or thread count.
    """

    def __init__(
        self,
        config: TsdfConfig | None = None,
        origin_index: tuple[int, int, int] | None = None,
        threads: int = 1,
    ):
        self._config = config if config is not None else TsdfConfig()
        pool = int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]
        if not 1 <= threads <= pool:
            raise ValueError(f"threads must be in [1, {pool}] (NUMBA_NUM_THREADS), got {threads}")
        self._threads = int(threads)
        shape = self._config.grid_shape_zyx
        self._dist = np.zeros(shape, dtype=np.float32)
        self._weight = np.zeros(shape, dtype=np.float32)
        if origin_index is None:
            nx, ny, nz = self._config.grid_shape_xyz
            origin_index = (-(nx // 2), -(ny // 2), -(nz // 2))
        self._origin = np.array([int(v) for v in origin_index], dtype=np.int64)
        if self._origin.shape != (3,):
            raise ValueError("origin_index must have three components")
        # Per-scan pose table, grown once per LiDAR geometry: row p holds A (3x3, row-major) and b (3) with
        # p_lidar = A @ voxel_enu + b. Rows 0..W-1 are per-column poses, row W the nominal pose.
        self._poses = np.zeros((1, 12), dtype=np.float64)

    # ------------------------------------------------------------------ state access

    @property
    def threads(self) -> int:
        """Numba threads the integration runs on."""
        return self._threads

    @property
    def config(self) -> TsdfConfig:
        """The grid configuration."""
        return self._config

    @property
    def origin_index(self) -> tuple[int, int, int]:
        """Integer world voxel index (i, j, k) of the grid's corner voxel."""
        return (int(self._origin[0]), int(self._origin[1]), int(self._origin[2]))

    @property
    def origin_enu_m(self) -> NDArray[np.float64]:
        """World ENU position of the grid's outer corner (m): ``origin_index * voxel_size_m``."""
        return self._origin.astype(np.float64) * self._config.voxel_size_m

    def distances_m(self) -> NDArray[np.float32]:
        """Read-only (nz, ny, nx) view of the truncated signed distances (m); 0 where never observed.

        The view aliases live storage: later calls to :meth:`integrate` or :meth:`recenter` change it. Copy it
        to keep a snapshot.
        """
        view = self._dist.view()
        view.setflags(write=False)
        return view

    def weights(self) -> NDArray[np.float32]:
        """Read-only (nz, ny, nx) view of the accumulated weights; 0 means never observed (unknown)."""
        view = self._weight.view()
        view.setflags(write=False)
        return view

    def occupancy(self, out: NDArray[np.uint8] | None = None) -> NDArray[np.uint8]:
        """Binarised (nz, ny, nx) occupancy of the current grid (thesis 3.5.1, see ``occupancy.binarize``)."""
        return binarize(self._dist, self._weight, self._config.occupancy_threshold_m, out=out)

    def voxel_centers_enu_m(self) -> NDArray[np.float64]:
        """(nz, ny, nx, 3) world ENU voxel centres (m); allocates, meant for analysis and tests."""
        nz, ny, nx = self._config.grid_shape_zyx
        k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
        idx = np.stack([i, j, k], axis=-1) + self._origin
        return np.asarray((idx + 0.5) * self._config.voxel_size_m, dtype=np.float64)

    def reset(self) -> None:
        """Forgets everything: all voxels unknown (distance 0, weight 0); the origin is kept."""
        self._dist.fill(0.0)
        self._weight.fill(0.0)

    # ------------------------------------------------------------------ translation

    def translate_voxels(self, delta_ijk: tuple[int, int, int]) -> None:
        """Moves the grid by whole voxels: the new origin is ``origin_index + delta_ijk``.

        World-fixed content stays at its world position (object permanence); the slabs that enter the grid
        are unknown (weight 0, distance 0).

        Args:
            delta_ijk: voxel shift along world x, y, z.
        """
        di, dj, dk = (int(v) for v in delta_ijk)
        if di == 0 and dj == 0 and dk == 0:
            return
        _shift_in_place(self._dist, self._weight, di, dj, dk)
        self._origin += np.array([di, dj, dk], dtype=np.int64)

    def recenter(self, position_enu_m: ArrayLike) -> tuple[int, int, int]:
        """Translates the grid by whole voxels so that the vehicle sits in the central voxels.

        Args:
            position_enu_m: (3,) vehicle (or sensor) position, world ENU, m.

        Returns:
            The applied shift (di, dj, dk) in voxels, (0, 0, 0) if none was needed.
        """
        target = recenter_origin_index(self._config, position_enu_m)
        delta = (
            target[0] - int(self._origin[0]),
            target[1] - int(self._origin[1]),
            target[2] - int(self._origin[2]),
        )
        self.translate_voxels(delta)
        return delta

    # ------------------------------------------------------------------ integration

    def integrate(
        self,
        range_m: NDArray[np.floating],
        geometry: LidarGeometry,
        sensor_position_enu_m: ArrayLike,
        sensor_quat_enu: ArrayLike,
        column_positions_enu_m: NDArray[np.float64] | None = None,
        column_quats_enu: NDArray[np.float64] | None = None,
    ) -> int:
        """Integrates one destaggered range image projectively.

        For each voxel centre: transform into the lidar frame, project onto the nearest pixel, read its range.
        No return (0 or non-finite): skipped (or free, with ``clear_no_return``). Returns below ``min_range_m``:
        skipped. Returns beyond ``max_range_m``: free. Otherwise ``sdf = range - (v - o) . d`` with the pixel's
        SDK ray (origin o, unit direction d), i.e. distance along the ray (Voxblox). Voxels with
        ``sdf < -truncation`` are skipped (they stay unknown: solid behind walls); the rest are fused with
        Voxblox's weighted running average, ``sdf`` clamped to +-truncation *before* fusing (Voxblox clamps after
        fusing, which lets a single far-free ray dominate a surface voxel), weight drop-off behind the surface,
        weight capped at ``max_weight``. With space carving, voxels beyond the band in front of a surface are
        fused as +truncation (free).

        Motion de-skew: with per-column poses, each voxel is first projected with the nominal pose to find the
        column that saw it, then re-projected with that column's pose; the pixel found then supplies the range
        and the ray (evaluated in that column's frame). The residual error is the sensor's motion during the
        (usually zero to two) columns between the two projections, i.e. a fraction of a millisecond.

        Args:
            range_m: (H, W) destaggered ranges in metres, 0 for no return; float32 C-contiguous avoids a copy.
            geometry: the LiDAR's geometry (H, W must match ``range_m``).
            sensor_position_enu_m: (3,) sensor-frame origin in the world (ENU, m); nominal pose with per-column
                poses (use the pose at mid-scan).
            sensor_quat_enu: (4,) (w, x, y, z) rotating sensor-frame vectors into ENU.
            column_positions_enu_m: optional (W, 3) sensor position at the time each destaggered column was
                measured.
            column_quats_enu: optional (W, 4) matching orientations; required together with the positions.

        Returns:
            The number of voxels updated.

        Raises:
            ValueError: on mismatched shapes or non-finite poses.
        """
        n_rows, n_cols = geometry.rows, geometry.columns
        if range_m.shape != (n_rows, n_cols):
            raise ValueError(f"range image shape {range_m.shape} != geometry {(n_rows, n_cols)}")
        if range_m.dtype != np.float32 or not range_m.flags.c_contiguous:
            range_m = np.ascontiguousarray(range_m, dtype=np.float32)
        if self._poses.shape[0] != n_cols + 1:
            self._poses = np.zeros((n_cols + 1, 12), dtype=np.float64)
        pos = np.ascontiguousarray(sensor_position_enu_m, dtype=np.float64)
        quat = np.ascontiguousarray(sensor_quat_enu, dtype=np.float64)
        if pos.shape != (3,) or quat.shape != (4,):
            raise ValueError("sensor_position_enu_m must have shape (3,) and sensor_quat_enu shape (4,)")
        rot_ls = geometry.lidar_to_sensor_rotation
        t_ls = geometry.lidar_origin_sensor_m
        if not _write_pose(self._poses, n_cols, pos, quat, rot_ls, t_ls):
            raise ValueError("sensor pose must be finite with a non-zero quaternion")
        per_column = column_positions_enu_m is not None or column_quats_enu is not None
        if per_column:
            if column_positions_enu_m is None or column_quats_enu is None:
                raise ValueError("column_positions_enu_m and column_quats_enu must be given together")
            cpos = np.ascontiguousarray(column_positions_enu_m, dtype=np.float64)
            cquat = np.ascontiguousarray(column_quats_enu, dtype=np.float64)
            if cpos.shape != (n_cols, 3) or cquat.shape != (n_cols, 4):
                raise ValueError(f"per-column poses must have shapes ({n_cols}, 3) and ({n_cols}, 4)")
            bad = _write_column_poses(self._poses, cpos, cquat, rot_ls, t_ls)
            if bad >= 0:
                raise ValueError(f"per-column pose {bad} must be finite with a non-zero quaternion")
        cfg = self._config
        # Both settings are per calling thread in numba, so they are set on every call (a few microseconds).
        # One z-slice per chunk, handed out dynamically: a thread that the tick (or anything else) preempts
        # holds up the scan by at most its current slice, not by a fixed half of the grid.
        numba.set_num_threads(self._threads)
        numba.set_parallel_chunksize(1)
        return int(
            _integrate_kernel(
                self._dist,
                self._weight,
                self._origin,
                range_m,
                geometry.rays_lidar_table,
                geometry.row_by_rank,
                geometry.row_lut_rank,
                geometry.row_boundary_u,
                geometry.beam_azimuth_zero_rad,
                geometry.projection_params,
                n_cols,
                self._poses,
                per_column,
                cfg.voxel_size_m,
                cfg.truncation_m,
                1.0 / (cfg.truncation_m - cfg.dropoff_epsilon),
                cfg.use_weight_dropoff,
                cfg.max_weight,
                cfg.measurement_weight,
                cfg.space_carving,
                cfg.clear_no_return,
                cfg.min_range_m,
                cfg.max_range_m,
            )
        )


# ---------------------------------------------------------------------- numba kernels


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


@numba.njit(cache=True, nogil=True, parallel=True)
def _integrate_kernel(
    dist: NDArray[np.float32],
    weight: NDArray[np.float32],
    origin: NDArray[np.int64],
    range_m: NDArray[np.float32],
    rays: NDArray[np.float64],
    row_by_rank: NDArray[np.int32],
    row_lut_rank: NDArray[np.int32],
    row_boundary_u: NDArray[np.float64],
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
) -> int:
    """Integrates one scan; see ``LocalTsdf.integrate``. ``poses[n_cols]`` is the nominal pose.

    The per-voxel work is written out in this one loop on purpose: numba does not reliably inline helper
    functions that take arrays, and the reference-count traffic of calling one per voxel costs more than
    the whole update (measured ~4x slower). The z-slices are shared out between the threads (``prange``);
    nothing is written outside a thread's own slices except the reduction ``n_updated``.
    """
    nz, ny, nx = dist.shape
    max_range2 = max_range_m * max_range_m
    p = n_cols
    # Nominal pose in locals, and the terms that are constant along a voxel row hoisted out of the inner loop.
    a00, a01, a02, b0 = poses[p, 0], poses[p, 1], poses[p, 2], poses[p, 9]
    a10, a11, a12, b1 = poses[p, 3], poses[p, 4], poses[p, 5], poses[p, 10]
    a20, a21, a22, b2 = poses[p, 6], poses[p, 7], poses[p, 8], poses[p, 11]
    n_updated = 0
    for k in numba.prange(nz):
        vz = (origin[2] + k + 0.5) * voxel_m
        for j in range(ny):
            vy = (origin[1] + j + 0.5) * voxel_m
            cx = a01 * vy + a02 * vz + b0
            cy = a11 * vy + a12 * vz + b1
            cz = a21 * vy + a22 * vz + b2
            for i in range(nx):
                vx = (origin[0] + i + 0.5) * voxel_m
                x = a00 * vx + cx
                y = a10 * vx + cy
                z = a20 * vx + cz
                if per_column:
                    # The column that saw this voxel, from the nominal pose (rows clamped so that a voxel just
                    # outside the nominal FOV still finds its column); then that column's pose decides.
                    row, c = project_lidar_vector(
                        x, y, z, row_by_rank, row_lut_rank, row_boundary_u, azimuth_zero_rad, params,
                        n_cols, True,
                    )  # fmt: skip
                    if row < 0:
                        continue
                    x = poses[c, 0] * vx + poses[c, 1] * vy + poses[c, 2] * vz + poses[c, 9]
                    y = poses[c, 3] * vx + poses[c, 4] * vy + poses[c, 5] * vz + poses[c, 10]
                    z = poses[c, 6] * vx + poses[c, 7] * vy + poses[c, 8] * vz + poses[c, 11]
                if x * x + y * y + z * z > max_range2:
                    continue
                row, col = project_lidar_vector(
                    x, y, z, row_by_rank, row_lut_rank, row_boundary_u, azimuth_zero_rad, params,
                    n_cols, False,
                )  # fmt: skip
                if row < 0:
                    continue
                meas = float(range_m[row, col])
                if meas >= min_range_m and meas <= max_range_m:
                    pix = row * n_cols + col
                    along = x * rays[pix, 0] + y * rays[pix, 1] + z * rays[pix, 2] - rays[pix, 3]
                    sdf = meas - along
                    if sdf < -trunc_m:
                        continue
                    if sdf > trunc_m:
                        if not carving:
                            continue
                        sdf = trunc_m
                elif meas > max_range_m or (clear_no_return and not (meas > 0.0)):
                    # Clearing: a return beyond max range (+inf included), or a missing one when trusted.
                    if not carving:
                        continue
                    sdf = trunc_m
                else:
                    # No return (0 or NaN) without clearing, or a return inside min range (a self-hit).
                    continue
                w = meas_weight
                if use_dropoff:
                    # Linear ramp from 1 at -eps to 0 at -trunc; min() instead of a branch. It is exactly 1 for
                    # sdf >= -eps, because then (trunc + sdf) >= (trunc - eps), so the product is >= 1.
                    w = meas_weight * min(1.0, (trunc_m + sdf) * inv_dropoff_span)
                w_old = float(weight[k, j, i])
                w_new = w_old + w
                if w_new < _MIN_FUSED_WEIGHT:
                    continue
                dist[k, j, i] = (float(dist[k, j, i]) * w_old + sdf * w) / w_new
                weight[k, j, i] = min(w_new, max_weight)
                n_updated += 1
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
