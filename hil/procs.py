"""Child processes of the loop harnesses: start one in its own process group, stop it, find free UDP ports.

Every harness (the demo, the fault campaign, the HIL run, the endurance flight, the wire-path evaluation)
starts the simulator and the onboard runtime with these, so a stopped run leaves no process behind.
"""

from __future__ import annotations

import signal
import socket
import subprocess
from collections.abc import Sequence
from pathlib import Path


def spawn(cmd: Sequence[str], log_path: Path | None) -> subprocess.Popen[bytes]:
    """Starts ``cmd`` in its own process group (so it can be stopped whole), output to ``log_path``."""
    if log_path is None:
        return subprocess.Popen(
            list(cmd), stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, start_new_session=True
        )
    # The child keeps its own copy of the descriptor; ours can close at once.
    with open(log_path, "wb") as log:
        return subprocess.Popen(list(cmd), stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int:
    """SIGTERM, then SIGKILL after ``timeout_s``; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def free_udp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """Returns ``n`` distinct UDP ports on ``host`` that were free a moment ago (OS-assigned)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind((host, 0))
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()
