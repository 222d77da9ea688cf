"""The fast paths inside the TSDF's projection: the polynomial atan2, its guard band, the exact fallback.

The projection decides columns with ``atan2_poly`` and redoes with libm's atan2 every decision within a guard
band of a column boundary. These tests check the polynomial's error bound, that the decisions near column
boundaries are libm's, and that the TSDF kernel's fast and exact column paths give the same grid.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numba
import numpy as np
import ouster.sdk.core as core
import pytest

from onboard.perception import LidarGeometry, LocalTsdf, TsdfConfig
from onboard.perception.lidar_geometry import ATAN2_POLY_MAX_ERR_RAD, atan2_poly


@numba.njit(cache=False)
def _atan2_poly_many(y: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    for i in range(y.shape[0]):
        out[i] = atan2_poly(y[i], x[i])


def _geometry(uniform: bool) -> LidarGeometry:
    info = core.SensorInfo.from_default(core.LidarMode("512x10"))
    if uniform:
        meta = json.loads(info.to_json_string())
        meta["beam_intrinsics"]["beam_altitude_angles"] = list(np.linspace(22.5, -22.5, 64))
        meta["beam_intrinsics"]["beam_azimuth_angles"] = [0.0] * 64
        info = core.SensorInfo(json.dumps(meta))
    return LidarGeometry.from_sensor_info(info)


def test_atan2_poly_is_within_its_error_bound_everywhere() -> None:
    # A fine sweep of the circle (every octant, both sides of each octant boundary) at several magnitudes.
    angle = np.linspace(-math.pi, math.pi, 2_000_001)
    for radius in (1e-3, 1.0, 37.0):
        y, x = radius * np.sin(angle), radius * np.cos(angle)
        got = np.empty_like(angle)
        _atan2_poly_many(y, x, got)
        err = np.angle(np.exp(1j * (got - np.arctan2(y, x))))
        assert np.max(np.abs(err)) <= ATAN2_POLY_MAX_ERR_RAD
    got = np.empty(1)
    _atan2_poly_many(np.zeros(1), np.zeros(1), got)
    assert got[0] == 0.0


@pytest.mark.parametrize("uniform", [True, False], ids=["sim", "os1"])
def test_column_decisions_next_to_a_boundary_are_libm_s(uniform: bool) -> None:
    geom = _geometry(uniform)
    w = geom.columns
    assert geom.projection_params[5] >= 4.0 * ATAN2_POLY_MAX_ERR_RAD * w / (2 * math.pi)
    rng = np.random.default_rng(5)
    rows = rng.integers(0, geom.rows, 400)
    cols = rng.integers(0, w, 400)
    # Offsets from the boundary between column c - 1 and c: inside the polynomial's error, inside the guard
    # band, and outside it.
    offsets = np.array([-3e-6, -1e-7, -3e-8, -1e-8, 1e-8, 3e-8, 1e-7, 3e-6])
    az_boundary = geom.beam_azimuth_zero_rad[rows] - 2 * math.pi * (cols - 0.5) / w
    az = (az_boundary[:, None] + offsets[None, :]).reshape(-1)
    el = np.repeat(geom.beam_altitude_rad[rows], offsets.size)
    d_lidar = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    got_rows, got_cols = geom.project_sensor_directions(d_lidar @ geom.lidar_to_sensor_rotation.T)
    np.testing.assert_array_equal(got_rows, np.repeat(rows, offsets.size))
    # The decision libm's atan2 makes, from the same lidar-frame vector the kernel sees.
    d_back = (d_lidar @ geom.lidar_to_sensor_rotation.T) @ geom.lidar_to_sensor_rotation
    az_libm = np.arctan2(d_back[:, 1], d_back[:, 0])
    row_az0 = geom.beam_azimuth_zero_rad[got_rows]
    want = np.floor((row_az0 - az_libm) * (w / (2 * math.pi)) + 0.5).astype(np.int64) % w
    np.testing.assert_array_equal(got_cols, want)
    # Counter-clockwise of the boundary is column c - 1, clockwise column c (columns sweep clockwise).
    expected = np.where(offsets[None, :] > 0, cols[:, None] - 1, cols[:, None]) % w
    np.testing.assert_array_equal(got_cols, expected.reshape(-1))


@pytest.mark.parametrize("uniform", [True, False], ids=["sim", "os1"])
def test_the_kernel_s_exact_column_path_gives_the_same_grid(uniform: bool) -> None:
    geom = _geometry(uniform)
    # A guard band of 0.49 columns sends nearly every decision down libm's path.
    params = np.array(geom.projection_params)
    params[5] = 0.49
    params.setflags(write=False)
    exact = dataclasses.replace(geom, projection_params=params)
    rng = np.random.default_rng(8)
    cfg = TsdfConfig(grid_shape_xyz=(40, 36, 12))
    fast, slow = LocalTsdf(cfg), LocalTsdf(cfg)
    n = geom.columns
    for scan in range(4):
        pos = rng.uniform(-0.5, 0.5, 3)
        yaw = rng.uniform(-math.pi, math.pi)
        quat = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        ranges = rng.uniform(0.5, 6.0, (geom.rows, n)).astype(np.float32)
        ranges[rng.random(ranges.shape) < 0.1] = 0.0
        col_pos = col_quat = None
        if scan % 2:  # per-column poses: the de-skew pass decides columns too
            col_pos = pos + np.outer(np.linspace(-0.5, 0.5, n), [0.3, -0.2, 0.0])
            col_quat = np.tile(quat, (n, 1))
        fast.recenter(pos)
        slow.recenter(pos)
        updated = fast.integrate(ranges, geom, pos, quat, col_pos, col_quat)
        assert slow.integrate(ranges, exact, pos, quat, col_pos, col_quat) == updated
        assert updated > 1000
        np.testing.assert_array_equal(fast.weights(), slow.weights())
        np.testing.assert_array_equal(fast.distances_m(), slow.distances_m())
