"""Shared test helpers."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from hil.sim_demo import free_udp_ports

__all__ = ["free_udp_ports", "pillar_voxel_centres", "signed_encoder", "signing_ticks"]

# MAVLink 2 signing timestamps count 10 us ticks since 2015-01-01 00:00:00 UTC.
_SIGNING_EPOCH_UNIX_S = 1420070400


def pillar_voxel_centres(centre_y_m: float, radius_m: float, voxel_m: float) -> np.ndarray:
    """Voxel centres filling a vertical cylinder at (0, centre_y), z in [-1, 1] m: a pillar as the TSDF sees it."""
    xs = np.arange(-1.0, 1.0, voxel_m) + 0.5 * voxel_m
    xx, yy, zz = np.meshgrid(xs, xs + centre_y_m, xs, indexing="ij")
    inside = xx**2 + (yy - centre_y_m) ** 2 <= radius_m**2
    return np.stack([xx[inside], yy[inside], zz[inside]], axis=1)


def signing_ticks(offset_s: float = 0.0) -> int:
    """The MAVLink 2 signing timestamp of now (plus ``offset_s``), from the wall clock."""
    return int((time.time() + offset_s - _SIGNING_EPOCH_UNIX_S) * 100_000)


def signed_encoder(
    sysid: int, compid: int, key: bytes | None, link_id: int = 1, offset_s: float = 0.0
) -> Any:
    """A pymavlink encoder for (sysid, compid) that signs with ``key`` on ``link_id`` (None: unsigned)."""
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.link_id = link_id
        mav.signing.timestamp = signing_ticks(offset_s)
        mav.signing.sign_outgoing = True
    return mav


@pytest.fixture
def udp_ports() -> dict[str, int]:
    """Free loopback ports for one SITL instance (onboard, GCS, LiDAR and the bound sides)."""
    ports = free_udp_ports(5)
    return dict(zip(("onboard", "onboard_bind", "gcs", "gcs_bind", "lidar"), ports, strict=True))


@pytest.fixture(scope="session")
def models(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(encoder.onnx, agent.onnx): the fixed-weight test encoder and the analytic go-to-goal agent (3 m/s^2)."""
    from onboard.testing_models import build_go_to_goal_agent, build_test_encoder

    d = tmp_path_factory.mktemp("models")
    build_test_encoder(d / "encoder.onnx")
    build_go_to_goal_agent(d / "agent.onnx", a_max_m_s2=3.0)
    return d / "encoder.onnx", d / "agent.onnx"


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels() -> None:
    """Compiles the numba kernels once, in this process, before any test runs.

    numba writes them to its on-disk cache, so the SITL and onboard processes the end-to-end tests start load
    them in a second instead of compiling for many seconds on a fresh clone (where the first test to need
    them would otherwise see a stalled autopilot).
    """
    try:
        import numpy as np

        from onboard.perception.lidar_geometry import LidarGeometry
        from onboard.perception.tsdf import LocalTsdf
        from sim_bridge.lidar import make_sensor_info, metadata_json
        from sim_bridge.px4.control import warm_up
    except ImportError:  # a partial install (e.g. the onboard extra only) runs what it can
        return
    warm_up()
    geometry = LidarGeometry.from_metadata_json(metadata_json(make_sensor_info()))
    tsdf = LocalTsdf()
    ranges = np.full((geometry.rows, geometry.columns), 3.0, dtype=np.float32)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    tsdf.integrate(ranges, geometry, np.zeros(3), q)
    cols = geometry.columns
    tsdf.integrate(ranges, geometry, np.zeros(3), q, np.zeros((cols, 3)), np.tile(q, (cols, 1)))
    tsdf.recenter(np.array([0.3, 0.3, 0.3]))
    tsdf.occupancy()
