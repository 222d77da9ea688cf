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
