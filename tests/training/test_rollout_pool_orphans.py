"""RolloutPool's worker processes leave when the process that started them is killed outright."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# Starts a 2-worker pool, makes both workers start (one short episode each), prints their pids, then waits to
# be killed: SIGKILL leaves the pool no chance to shut its workers down.
_PARENT = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from onboard.testing_models import build_go_to_goal_agent, build_test_encoder
    from sim_bridge.worlds import make_world
    from training.agent.rollout import EpisodeSpec, RolloutConfig
    from training.agent.rollout_pool import ModelFiles, RolloutPool

    d = sys.argv[1]
    build_test_encoder(d + "/encoder.onnx")
    build_go_to_goal_agent(d + "/agent.onnx")
    models = ModelFiles.of(d + "/encoder.onnx", d + "/agent.onnx", None)
    spec = EpisodeSpec(make_world("empty", 0), np.array([0.0, 0.0, 1.5]), np.array([0.0, 5.0, 1.5]), 1, 2)
    pool = RolloutPool(RolloutConfig(max_time_s=0.5), workers=2)
    list(pool.fly_each(models, [spec, spec], 0.0, False))
    print(" ".join(str(p) for p in pool._pool._processes), flush=True)
    time.sleep(600)
    """
)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie that init has not reaped yet has exited too.
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split(") ")[-1][0] != "Z"


def test_workers_exit_when_their_parent_is_killed(tmp_path: Path) -> None:
    parent = subprocess.Popen(
        [sys.executable, "-c", _PARENT, str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    try:
        assert parent.stdout is not None
        workers = [int(p) for p in parent.stdout.readline().split()]
        assert len(workers) == 2 and all(_alive(p) for p in workers)
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
    # Bounded: a few of the workers' one-second checks.
    deadline = time.monotonic() + 20.0
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_alive(p) for p in workers)
