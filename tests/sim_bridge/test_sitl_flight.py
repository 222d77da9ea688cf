"""End to end: the SITL server as a separate process, flown by a plain pymavlink client over loopback."""

from __future__ import annotations

import pytest

from hil.px4_client import Px4Client
from hil.sim_demo import fly_attitude_demo, start_sitl, stop_process

pytestmark = [pytest.mark.slow, pytest.mark.network]


def test_pymavlink_client_flies_the_sitl(udp_ports: dict[str, int], tmp_path) -> None:
    log = tmp_path / "sitl.log"
    sitl = start_sitl(
        "empty", 0, ports=udp_ports, extra=["--metadata", str(tmp_path / "meta.json")], log_path=log
    )
    client = Px4Client(port=udp_ports["onboard"])
    client.abort_reason = lambda: f"SITL exited ({sitl.returncode})" if sitl.poll() is not None else None
    try:
        report = fly_attitude_demo(client, altitude_m=1.5, hover_s=5.0)
    finally:
        client.close()
        code = stop_process(sitl)
    assert report.error == "", f"{report.error}\n{log.read_text()[-3000:]}"
    failed = [name for name, ok in report.checks.items() if not ok]
    assert not failed, f"failed checks: {failed}; report {report}"
    assert report.hover_altitude_error_max_m < 0.2
    assert report.failsafe_mode == "AUTO.LOITER"
    # COM_OF_LOSS_T is 1.0 s: the fallback may not come earlier, and should come soon after.
    assert 0.9 < report.failsafe_detect_s < 2.5
    # SIGTERM shuts the server down cleanly.
    assert code == 0, log.read_text()[-3000:]
