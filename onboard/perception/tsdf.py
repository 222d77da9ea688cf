"""Local, vehicle-centred projective TSDF for a spinning LiDAR (fast numba implementation).

The grid is world-axis-aligned and gravity-aligned (ENU, never rotated) and translates by whole voxels to follow
the vehicle, so content that leaves the field of view but stays in the grid is kept (object permanence, thesis
5.3.2). Each scan is integrated projectively (thesis 3.4.4; Voxblox's projective LiDAR integrator): every voxel
centre is transformed into the sensor frame, projected onto the nearest pixel of the destaggered range image, and
updated with Voxblox's weighted running average. ``tsdf_reference.TsdfReference`` implements the same semantics
plainly and is the specification this module is tested against.

Storage layout (the model contract's): ``distances_m()[k, j, i]`` is the voxel whose centre is at world
``(origin_index + (i, j, k) + 0.5) * voxel_size_m`` (ENU, m), i.e. axes (z, y, x).

Performance: the voxels are processed a row (along x) at a time in passes that LLVM vectorises, with only the
table lookups left scalar (``tsdf_kernels._integrate_serial``); the projection makes the same decisions as the
reference. No allocation per scan beyond a few small validation temporaries (and a copy of a read-only range
image). ``benchmarks/bench_tsdf.py`` times it beside the kernel it replaced; the figures are in
``docs/results/throughput.md``.
The kernels (``tsdf_kernels``) are compiled with ``cache=True``. Numba's on-disk cache tracks only the defining
file, so after editing ``lidar_geometry.atan2_poly`` (inlined there) delete ``onboard/perception/__pycache__/*.nb*``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.perception.lidar_geometry import LidarGeometry
from onboard.perception.occupancy import binarize
from onboard.perception.tsdf_kernels import (
    _integrate_parallel,
    _integrate_serial,
    _shift_in_place,
    _write_column_poses,
    _write_pose,
)

# Numba's OpenMP threads sleep between scans instead of spinning: a spinning worker took the core from the tick
# and the encoder (measured on 2 cores: scan -> setpoint p99 17.5 ms spinning, 6.9 ms passive, 7.4 single-threaded).
# libgomp reads this when numba starts its pool at the first parallel call, after this import; a user's setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "passive")

__all__ = ["LocalTsdf", "TsdfConfig", "recenter_origin_index"]

# Per-slice scratch rows of the integration kernel (float64 and int64), one value per voxel along x.
_SCRATCH_ROWS = 9
_ISCRATCH_ROWS = 2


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
        # Per-scan classified ranges (one per pixel, grown once per geometry) and the kernels' per-slice scratch
        # rows, so that integrating allocates nothing.
        self._meas = np.zeros(0, dtype=np.float32)
        nz, _, nx = shape
        self._scratch = np.zeros((nz, _SCRATCH_ROWS, nx), dtype=np.float64)
        self._iscratch = np.zeros((nz, _ISCRATCH_ROWS, nx), dtype=np.int64)
        self._voxel_x_m = np.zeros(nx, dtype=np.float64)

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
            range_m: (H, W) destaggered ranges in metres, 0 for no return; a float32, C-contiguous, writable
                array avoids a copy (a read-only one, as ``LidarScan.range_m``, is copied: see below).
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
        # The kernels get writable, C-contiguous arrays whatever the caller passes: numba compiles one machine
        # code per array flavour (read-only is a flavour), and a second compile in flight stalls the tick for
        # a second or more (PilotCore.warm_up compiles the one flavour). Copying a read-only range image
        # costs ~10 us.
        range_m = np.require(range_m, dtype=np.float32, requirements=["C", "W"])
        if self._poses.shape[0] != n_cols + 1:
            self._poses = np.zeros((n_cols + 1, 12), dtype=np.float64)
        pos = np.require(sensor_position_enu_m, dtype=np.float64, requirements=["C", "W"])
        quat = np.require(sensor_quat_enu, dtype=np.float64, requirements=["C", "W"])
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
            cpos = np.require(column_positions_enu_m, dtype=np.float64, requirements=["C", "W"])
            cquat = np.require(column_quats_enu, dtype=np.float64, requirements=["C", "W"])
            if cpos.shape != (n_cols, 3) or cquat.shape != (n_cols, 4):
                raise ValueError(f"per-column poses must have shapes ({n_cols}, 3) and ({n_cols}, 4)")
            bad = _write_column_poses(self._poses, cpos, cquat, rot_ls, t_ls)
            if bad >= 0:
                raise ValueError(f"per-column pose {bad} must be finite with a non-zero quaternion")
        if self._meas.shape[0] != n_rows * n_cols:
            self._meas = np.zeros(n_rows * n_cols, dtype=np.float32)
        cfg = self._config
        kernel = _integrate_serial
        if self._threads > 1:
            # Both settings are per calling thread in numba, so they are set on every call (a few microseconds).
            # One z-slice per chunk, handed out dynamically: a thread that the tick (or anything else) preempts
            # holds up the scan by at most its current slice, not by a fixed half of the grid.
            numba.set_num_threads(self._threads)
            numba.set_parallel_chunksize(1)
            kernel = _integrate_parallel
        return int(
            kernel(
                self._dist,
                self._weight,
                self._origin,
                range_m,
                self._meas,
                self._voxel_x_m,
                geometry.rays_lidar_table,
                geometry.row_lut_rank,
                geometry.row_boundary_sin,
                geometry.rank_azimuth_zero_columns,
                geometry.rank_pixel_offset,
                geometry.row_by_rank,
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
                self._scratch,
                self._iscratch,
            )
        )
