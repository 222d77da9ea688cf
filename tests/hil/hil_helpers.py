"""Helpers of the HIL tests: finding processes a harness left behind, waiting on conditions."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path


def processes_mentioning(marker: str) -> list[tuple[int, str]]:
    """Returns (pid, command line) of every live process whose command line contains ``marker``.

    The HIL harnesses put their output directory (a test's tmp_path) into each child's command line, so this
    finds exactly the children of one run, and nothing of the other tests running on the machine.
    """
    found = []
    me = os.getpid()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == me:
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        # A zombie has exited already; only its parent's wait is missing (not a process left running).
        if marker in cmdline and state != "Z":
            found.append((int(entry.name), cmdline))
    return found


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.1) -> None:
    """Polls ``predicate`` until it is true.

    Raises:
        AssertionError: naming ``what`` when it is still false after ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(poll_s)
