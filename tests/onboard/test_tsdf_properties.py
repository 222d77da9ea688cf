"""Property tests (hypothesis) for LocalTsdf and binarize invariants."""

from __future__ import annotations

import json
import math

import numpy as np
import ouster.sdk.core as core
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from onboard.perception import LidarGeometry, LocalTsdf, TsdfConfig, binarize

SMALL = (16, 14, 8)


@pytest.fixture(scope="module")
def geom() -> LidarGeometry:
    info = core.SensorInfo.from_default(core.LidarMode("512x10"))
    meta = json.loads(info.to_json_string())
    meta["beam_intrinsics"]["beam_altitude_angles"] = list(np.linspace(22.5, -22.5, 64))
    return LidarGeometry.from_sensor_info(core.SensorInfo(json.dumps(meta)))


_SETTINGS = settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def _quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


@_SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    n_scans=st.integers(1, 4),
    max_weight=st.sampled_from([1.0, 3.0, 100.0, 10000.0]),
    carving=st.booleans(),
    dropoff=st.booleans(),
)
def test_distances_and_weights_stay_in_range(
    geom: LidarGeometry, seed: int, n_scans: int, max_weight: float, carving: bool, dropoff: bool
) -> None:
    cfg = TsdfConfig(
        grid_shape_xyz=SMALL, max_weight=max_weight, space_carving=carving, use_weight_dropoff=dropoff
    )
    rng = np.random.default_rng(seed)
    tsdf = LocalTsdf(cfg)
    for _ in range(n_scans):
        ranges = rng.uniform(0.0, 4.0, (geom.rows, geom.columns)).astype(np.float32)
        ranges[rng.random(ranges.shape) < 0.2] = 0.0
        pos = rng.uniform(-0.4, 0.4, 3)
        tsdf.recenter(pos)
        tsdf.integrate(ranges, geom, pos, _quat(rng))
    d, w = tsdf.distances_m(), tsdf.weights()
    assert np.all(np.isfinite(d)) and np.all(np.isfinite(w))
    assert np.all(np.abs(d) <= cfg.truncation_m + 1e-6)
    assert np.all(w >= 0.0) and np.all(w <= max_weight)
    # Unknown voxels keep the Voxblox default distance 0.
    assert np.all(d[w == 0] == 0.0)


@_SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    delta=st.tuples(st.integers(-20, 20), st.integers(-20, 20), st.integers(-10, 10)),
)
def test_translate_there_and_back_keeps_the_overlap(
    geom: LidarGeometry, seed: int, delta: tuple[int, int, int]
) -> None:
    rng = np.random.default_rng(seed)
    tsdf = LocalTsdf(TsdfConfig(grid_shape_xyz=SMALL))
    tsdf.integrate(
        rng.uniform(0.5, 4.0, (geom.rows, geom.columns)).astype(np.float32), geom, np.zeros(3), _quat(rng)
    )
    d0, w0 = tsdf.distances_m().copy(), tsdf.weights().copy()
    origin0 = tsdf.origin_index
    tsdf.translate_voxels(delta)
    tsdf.translate_voxels((-delta[0], -delta[1], -delta[2]))
    assert tsdf.origin_index == origin0
    nz, ny, nx = d0.shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    # A voxel survives iff its world position was inside the shifted window too: in the shifted grid (origin
    # + delta) it sits at index (i, j, k) - delta.
    survived = (
        (i - delta[0] >= 0) & (i - delta[0] < nx) & (j - delta[1] >= 0) & (j - delta[1] < ny)
        & (k - delta[2] >= 0) & (k - delta[2] < nz)
    )  # fmt: skip
    np.testing.assert_array_equal(tsdf.distances_m()[survived], d0[survived])
    np.testing.assert_array_equal(tsdf.weights()[survived], w0[survived])
    assert np.all(tsdf.weights()[~survived] == 0) and np.all(tsdf.distances_m()[~survived] == 0)


@_SETTINGS
@given(p=st.tuples(*[st.floats(-500.0, 500.0, allow_nan=False)] * 3))
def test_recenter_is_within_half_a_voxel_and_idempotent(p: tuple[float, float, float]) -> None:
    cfg = TsdfConfig(grid_shape_xyz=SMALL)
    tsdf = LocalTsdf(cfg)
    tsdf.recenter(p)
    centre = (np.asarray(tsdf.origin_index) + np.asarray(SMALL) // 2) * cfg.voxel_size_m
    assert np.all(np.abs(np.asarray(p) - centre) <= cfg.voxel_size_m / 2 + 1e-9 * (1 + np.abs(p)))
    assert tsdf.recenter(p) == (0, 0, 0)


@settings(max_examples=50, deadline=None)
@given(
    shape=st.tuples(st.integers(1, 6), st.integers(1, 6), st.integers(1, 6)),
    seed=st.integers(0, 2**32 - 1),
    threshold=st.floats(-1.0, 1.0),
)
def test_binarize_unobserved_is_all_occupied_and_matches_the_rule(
    shape: tuple[int, int, int], seed: int, threshold: float
) -> None:
    rng = np.random.default_rng(seed)
    d = rng.uniform(-1.0, 1.0, shape).astype(np.float32)
    assert np.all(binarize(d, np.zeros(shape, np.float32), threshold) == 1)
    w = np.where(rng.random(shape) < 0.3, 0.0, rng.uniform(1e-6, 100.0, shape)).astype(np.float32)
    expected = ((w == 0) | (d < threshold)).astype(np.uint8)
    np.testing.assert_array_equal(binarize(d, w, threshold), expected)


def test_fresh_grid_is_unknown_everywhere() -> None:
    tsdf = LocalTsdf()
    assert np.all(tsdf.occupancy() == 1)
    assert math.isclose(float(tsdf.weights().sum()), 0.0)
