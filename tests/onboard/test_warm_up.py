"""PilotCore.warm_up: every kernel of the scan and tick paths is ready before arming, and nothing else changes.

Whether the numba kernels compile in flight can only be seen in a process that has not compiled them yet (this
test session compiles them at start, tests/conftest.py), so that check runs in a fresh interpreter. Timings are
not asserted anywhere here (speed is measured by benchmarks and the timing check, not by unit tests).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from onboard.contract import NearFieldSpec
from onboard.control.jerk_limiter import JerkLimiter
from onboard.core import ConfigurationError, CoreConfig, PilotCore
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.policy import InferenceError, load_models
from onboard.testing_models import build_go_to_goal_agent
from sim_bridge import lidar as sim_lidar

REPO = Path(__file__).resolve().parents[2]

# Runs in a fresh interpreter: which numba dispatchers are compiled before and after the warm-up, and whether
# the first real scans and ticks after it compile (or load from numba's cache) anything.
_FRESH_PROCESS_CHECK = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from numba.core import event
    from onboard.core import CoreConfig, PilotCore
    from onboard.perception import near_field, occupancy, tsdf
    from onboard.perception.lidar_geometry import LidarGeometry
    from onboard.policy import load_models
    from sim_bridge import lidar as sim_lidar

    # Every numba function that the scan path calls from Python (the others are called from these).
    kernels = {
        "tsdf._integrate_serial": tsdf._integrate_serial,
        "tsdf._write_pose": tsdf._write_pose,
        "tsdf._write_column_poses": tsdf._write_column_poses,
        "tsdf._shift_in_place": tsdf._shift_in_place,
        "occupancy._binarize_kernel": occupancy._binarize_kernel,
    }
    if sys.argv[3] == "near-field":
        kernels["near_field._fill"] = near_field._fill
    geometry = LidarGeometry.from_metadata_json(sim_lidar.metadata_json(sim_lidar.make_sensor_info()))
    core = PilotCore(load_models(sys.argv[1], sys.argv[2]), geometry, CoreConfig(max_jerk_m_s3=40.0))
    before = {name: len(k.signatures) for name, k in kernels.items()}
    core.warm_up()
    after = {name: len(k.signatures) for name, k in kernels.items()}
    stats = {name: (dict(k.stats.cache_hits), dict(k.stats.cache_misses)) for name, k in kernels.items()}
    rng = np.random.default_rng(1)
    ranges = rng.uniform(0.5, 9.0, (geometry.rows, geometry.columns)).astype(np.float32)
    ranges[rng.random(ranges.shape) < 0.1] = 0.0
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    n = geometry.columns

    def frozen(a):
        # As in flight: LidarScan's range image is read-only (and numba compiles per array flavour).
        a = np.array(a, dtype=a.dtype if isinstance(a, np.ndarray) else np.float64)
        a.setflags(write=False)
        return a

    with event.install_recorder("numba:compiler_lock") as lock, event.install_recorder("numba:compile") as comp:
        for k, position in enumerate(([0.05, -0.02, 1.0], [0.31, 0.2, 1.27], [0.33, 0.21, 1.3])):
            position = np.asarray(position)
            core.deskew = k == 1  # per-column poses on the scan that also shifts the grid
            image = frozen(ranges) if k < 2 else ranges  # read-only as from the LiDAR, and writable
            core.integrate_scan(
                image, frozen(position), frozen(quat), frozen(np.tile(position, (n, 1))),
                frozen(np.tile(quat, (n, 1))),
            )
            core.act(position, np.array([0.4, 0.1, 0.0]), 0.0, np.array([6.0, 0.0, 1.5]))
            core.brake(np.array([0.4, 0.1, 0.0]), 0.0)
    print(json.dumps({
        "before": before,
        "after": after,
        "compiler_lock_events": len(lock.buffer),
        "compile_events": len(comp.buffer),
        "stats_unchanged": stats == {
            name: (dict(k.stats.cache_hits), dict(k.stats.cache_misses)) for name, k in kernels.items()
        },
        "scans_integrated": core.scans_integrated,
    }))
    """
)


@pytest.fixture(scope="module")
def geometry() -> LidarGeometry:
    return LidarGeometry.from_metadata_json(sim_lidar.metadata_json(sim_lidar.make_sensor_info()))


def _core(models: tuple[Path, Path], geometry: LidarGeometry) -> PilotCore:
    # Every stateful filter on (jerk limiter, guard, stuck recovery), so that the warm-up could disturb each.
    return PilotCore(load_models(*models), geometry, CoreConfig(max_jerk_m_s3=40.0))


def _scan(geometry: LidarGeometry, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ranges = rng.uniform(0.5, 9.0, (geometry.rows, geometry.columns)).astype(np.float32)
    ranges[rng.random(ranges.shape) < 0.1] = 0.0
    return ranges


def _snapshot(core: PilotCore) -> dict[str, object]:
    assert core.guard is not None
    return {
        "distances": core.tsdf.distances_m().copy(),
        "weights": core.tsdf.weights().copy(),
        "origin": core.tsdf.origin_index,
        "occupancy": core.occupancy.copy(),
        "latent": core.latent.copy(),
        "latents": core.latents.copy(),
        "scans": core.scans_integrated,
        "deskew": core.deskew,
        "guard_points": core.guard._points_enu_m.copy(),
        "objects": (core.tsdf, core.guard, core.recovery, core._jerk, core.latents, core.latent),
    }


def _assert_same_snapshot(a: dict[str, object], b: dict[str, object]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if key == "objects":
            assert all(x is y for x, y in zip(a[key], b[key], strict=True))  # type: ignore[call-overload]
        elif isinstance(a[key], np.ndarray):
            np.testing.assert_array_equal(a[key], b[key])  # type: ignore[arg-type]
        else:
            assert a[key] == b[key], key


@pytest.mark.parametrize("agent", ["plain", "near-field"])
def test_warm_up_compiles_every_kernel_so_that_the_first_scans_compile_nothing(
    models: tuple[Path, Path], agent: str, tmp_path: Path
) -> None:
    agent_path = models[1]
    if agent == "near-field":
        agent_path = tmp_path / "near_field_agent.onnx"
        build_go_to_goal_agent(agent_path, near_field=NearFieldSpec())
    res = subprocess.run(
        [sys.executable, "-c", _FRESH_PROCESS_CHECK, str(models[0]), str(agent_path), agent],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    # A fresh process has compiled nothing (so the check below has teeth) ...
    assert all(n == 0 for n in out["before"].values()), out["before"]
    # ... the warm-up compiles (or loads from numba's cache) every kernel of the scan path ...
    assert all(n >= 1 for n in out["after"].values()), out["after"]
    # ... and three real scans and ticks afterwards (with a grid shift and per-column poses) neither compile
    # nor load anything: no dispatcher takes numba's compiler lock, its cache counters stand still.
    assert out["compiler_lock_events"] == 0 and out["compile_events"] == 0
    assert out["stats_unchanged"]
    assert out["scans_integrated"] == 3


def test_warm_up_leaves_the_core_as_it_was(models: tuple[Path, Path], geometry: LidarGeometry) -> None:
    core = _core(models, geometry)
    empty = _snapshot(core)
    assert core.warm_up_s is None
    seconds = core.warm_up()
    assert seconds > 0.0 and core.warm_up_s == seconds
    _assert_same_snapshot(empty, _snapshot(core))
    assert np.all(core.tsdf.weights() == 0) and core.scans_integrated == 0
    # Also in the middle of a flight: a grid with content, latents, a guard with obstacles, de-skew on.
    core.deskew = True
    position = np.array([0.3, -0.1, 1.2])
    core.integrate_scan(_scan(geometry, 2), position, (1.0, 0.0, 0.0, 0.0))
    core.act(position, np.array([0.5, 0.0, 0.0]), 0.0, np.array([6.0, 0.0, 1.5]))
    flying = _snapshot(core)
    assert np.any(core.tsdf.weights() > 0)
    core.warm_up()
    _assert_same_snapshot(flying, _snapshot(core))


def test_a_warmed_up_core_flies_exactly_like_one_that_was_not(
    models: tuple[Path, Path], geometry: LidarGeometry
) -> None:
    warm, cold = _core(models, geometry), _core(models, geometry)
    warm.warm_up()
    assert isinstance(warm._jerk, JerkLimiter)
    velocity = np.array([0.8, 0.3, 0.0])
    goal = np.array([6.0, 1.0, 1.5])
    for k in range(4):
        position = np.array([0.1 + 0.3 * k, 0.05 * k, 1.0])
        ranges = _scan(geometry, 10 + k)
        a = warm.integrate_scan(ranges, position, (1.0, 0.0, 0.0, 0.0))
        b = cold.integrate_scan(ranges, position, (1.0, 0.0, 0.0, 0.0))
        np.testing.assert_array_equal(a.latent, b.latent)
        assert a.voxels_updated == b.voxels_updated
        np.testing.assert_array_equal(warm.tsdf.distances_m(), cold.tsdf.distances_m())
        for _ in range(5):
            x, y = warm.act(position, velocity, 0.2, goal), cold.act(position, velocity, 0.2, goal)
            np.testing.assert_array_equal(x.accel_enu_m_s2, y.accel_enu_m_s2)
            np.testing.assert_array_equal(x.command.quat_enu_flu, y.command.quat_enu_flu)
            assert x.command.thrust_norm == y.command.thrust_norm
            assert (x.guarded, x.recovering) == (y.guarded, y.recovering)


def test_a_failing_warm_up_refuses_the_configuration_and_restores_the_core(
    models: tuple[Path, Path], geometry: LidarGeometry, monkeypatch: pytest.MonkeyPatch
) -> None:
    core = _core(models, geometry)
    before = _snapshot(core)

    def broken(*_args: object) -> None:
        raise InferenceError("agent: onnxruntime failed")

    monkeypatch.setattr(core.policy, "act", broken)
    with pytest.raises(ConfigurationError, match=r"warm-up failed.*InferenceError"):
        core.warm_up()
    _assert_same_snapshot(before, _snapshot(core))
    assert core.warm_up_s is None
