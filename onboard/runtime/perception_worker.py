"""The perception thread: integrates and encodes each registered scan off the tick's path.

The TSDF kernels and onnxruntime release the GIL, so a scan's integration and encoding run beside the ticks;
the tick only reads the latent the worker published last (``PilotCore.latent``) and its time.
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from onboard.core import PilotCore, ScanUpdate
from onboard.messages import LidarScan
from onboard.recording.taps import scan_record
from onboard.runtime.ports import RecorderPort
from onboard.runtime.timing import TimingRing


@dataclass(frozen=True, slots=True)
class ScanJob:
    """One registered scan: the ranges, the pose at its middle column and at each column, its local time."""

    scan: LidarScan
    mid_position_enu_m: npt.NDArray[np.float64]
    mid_quat_enu_flu: npt.NDArray[np.float64]
    column_positions_enu_m: npt.NDArray[np.float64]
    column_quats_enu_flu: npt.NDArray[np.float64]
    local_time_s: float


class PerceptionWorker:
    """Integrates and encodes scans on a thread; the tick only reads the published latent.

    With ``threaded=False`` there is no thread: ``submit`` processes the scan at once, in the caller's (the
    tick's) thread. That is deterministic, for unit tests and offline replays; flights use the thread.
    """

    def __init__(
        self, core: PilotCore, clock: Callable[[], float] = time.monotonic, threaded: bool = True
    ) -> None:
        self._core = core
        self._threaded = threaded
        self._jobs: queue.Queue[ScanJob | None] = queue.Queue(maxsize=1)
        self._thread = threading.Thread(target=self._run, name="perception", daemon=True)
        self.latent_time_s = -math.inf
        self.dropped_busy = 0
        self.integrated = 0
        self.errors = 0
        self.last_error = ""
        self.tsdf_s = TimingRing()
        self.encode_s = TimingRing()
        self.scan_to_latent_s = TimingRing()
        self._clock = clock
        # Set by the runtime when a flight recorder is attached: scans go to it from this thread.
        self.recorder: RecorderPort | None = None
        self.time_origin_s = 0.0
        self.record_errors = 0

    def start(self) -> None:
        if self._threaded:
            self._thread.start()

    def submit(self, job: ScanJob) -> None:
        if not self._threaded:
            self.process(job)
            return
        try:
            self._jobs.put_nowait(job)
        except queue.Full:
            # The newest scan wins: drop the one still waiting (the worker is busy with an older one).
            try:
                self._jobs.get_nowait()
                self.dropped_busy += 1
            except queue.Empty:
                pass
            self._jobs.put_nowait(job)

    def stop(self) -> None:
        if not self._thread.is_alive():
            return
        with contextlib.suppress(queue.Full):
            self._jobs.put(None, timeout=0.5)
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            self.process(job)

    def process(self, job: ScanJob) -> None:
        """Integrates and encodes one scan and publishes its latent (errors are counted, never raised)."""
        try:
            upd = self._core.integrate_scan(
                job.scan.range_m,
                job.mid_position_enu_m,
                job.mid_quat_enu_flu,
                job.column_positions_enu_m,
                job.column_quats_enu_flu,
            )
        except Exception as exc:  # an uncaught error would end the thread, and with it every later latent
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return
        self.tsdf_s.add(upd.tsdf_s)
        self.encode_s.add(upd.encode_s)
        self.integrated += 1
        self.latent_time_s = job.local_time_s
        self.scan_to_latent_s.add(self._clock() - job.scan.received_monotonic_s)
        if self.recorder is not None:
            self._record(job, upd)

    def _record(self, job: ScanJob, upd: ScanUpdate) -> None:
        assert self.recorder is not None
        try:
            every = self.recorder.config.voxels_every_n_scans
            self.recorder.scan(
                scan_record(
                    job.local_time_s - self.time_origin_s,
                    job.scan.range_m,
                    self._core,
                    job.mid_position_enu_m,
                    job.mid_quat_enu_flu,
                    upd,
                    with_voxels=(self.integrated - 1) % every == 0,
                )
            )
        except Exception:  # a recording must never cost a latent
            self.record_errors += 1
