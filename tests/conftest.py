"""Shared test helpers."""

from __future__ import annotations

import socket

import pytest


def free_udp_ports(n: int) -> list[int]:
    """Returns ``n`` distinct UDP ports on 127.0.0.1 that were free a moment ago."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@pytest.fixture
def udp_ports() -> dict[str, int]:
    """Free loopback ports for one SITL instance (onboard, GCS, LiDAR and the bound sides)."""
    ports = free_udp_ports(5)
    return dict(zip(("onboard", "onboard_bind", "gcs", "gcs_bind", "lidar"), ports, strict=True))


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
