"""The onboard flight recorder: every tick and scan of a flight, in a rerun recording (``.rrd``).

``FlightRecorder`` (flying side: a bounded queue, never blocking) and its records live in ``recorder``; the
writer process in ``writer``; the entity paths and the viewer layout in ``layout``. rerun-sdk is needed only
when a recording is made (the ``record`` extra); importing this package does not import it.
"""

from onboard.recording.recorder import (
    EventRecord,
    FlightRecorder,
    RecorderConfig,
    RecorderError,
    RecorderStats,
    ScanRecord,
    StaticInfo,
    TickRecord,
    rerun_available,
)

__all__ = [
    "EventRecord",
    "FlightRecorder",
    "RecorderConfig",
    "RecorderError",
    "RecorderStats",
    "ScanRecord",
    "StaticInfo",
    "TickRecord",
    "rerun_available",
]
