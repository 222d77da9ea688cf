"""Where each recorded channel lives in a flight recording, and the viewer's default layout (blueprint).

One table of entity paths shared by the writer (``onboard.recording.writer``), the viewer
(``groundstation.viewer``) and the readers in the tests, so that a renamed channel cannot go unnoticed.
Everything under ``world/`` is in the ENU world frame of the state estimate, metres, z up; the vehicle's
``world/vehicle`` transform carries its body FLU frame. The timeline is ``flight_time`` (seconds since the
runtime started; scans at their middle time), plus the ``tick`` sequence for per-tick channels.
"""

from __future__ import annotations

from typing import Any

TIMELINE = "flight_time"
TICK_SEQUENCE = "tick"

WORLD = "world"
VEHICLE = "world/vehicle"
AIRFRAME = "world/vehicle/airframe"
PATH = "world/path"
GOAL = "world/goal"
GOALS = "world/goals"
LIDAR_POINTS = "world/lidar"
TSDF_OCCUPIED = "world/tsdf/occupied"
DECODED = "world/decoded"
VELOCITY_ARROW = "world/arrows/velocity"
AGENT_ARROW = "world/arrows/agent_accel"
FLOWN_ARROW = "world/arrows/flown_accel"
GUARD_CONSTRAINT = "world/guard/constraint"

TSDF_GRID = "perception/tsdf_grid"
GRID_ORIGIN = "perception/grid_origin_index"
LATENT = "perception/latent"

STATE = "state"
OBSERVATION = "agent/observation"
PLOT_AGENT_ACCEL = "plots/accel/agent"
PLOT_RECOVERY_ACCEL = "plots/accel/after_recovery"
PLOT_FLOWN_ACCEL = "plots/accel/flown"
PLOT_SPEED = "plots/speed_m_s"
PLOT_GOAL_DISTANCE = "plots/goal_distance_m"
PLOT_THRUST = "plots/setpoint/thrust_norm"
PLOT_TILT = "plots/setpoint/tilt_deg"
PLOT_FLAGS = "plots/flags"
PLOT_TIMING = "plots/perception_ms"
EVENTS = "events"

# Channels every recording of a flight has (the tests check a recording against this list).
TICK_CHANNELS: tuple[str, ...] = (
    VEHICLE,
    PATH,
    STATE,
    OBSERVATION,
    PLOT_AGENT_ACCEL,
    PLOT_RECOVERY_ACCEL,
    PLOT_FLOWN_ACCEL,
    PLOT_SPEED,
    PLOT_GOAL_DISTANCE,
    PLOT_THRUST,
    PLOT_TILT,
    PLOT_FLAGS,
    VELOCITY_ARROW,
    AGENT_ARROW,
    FLOWN_ARROW,
    GUARD_CONSTRAINT,
)
SCAN_CHANNELS: tuple[str, ...] = (LIDAR_POINTS, LATENT, PLOT_TIMING, GRID_ORIGIN)
VOXEL_CHANNELS: tuple[str, ...] = (TSDF_OCCUPIED, TSDF_GRID)


def blueprint(with_decoded: bool = True) -> Any:
    """The viewer layout: the world in 3-D (and the decoded latent beside it), time plots, the latent, events.

    Built without a display (rerun's blueprint is data); the recorder stores it in the file, so any rerun
    viewer of the same version opens a recording laid out this way.

    Args:
        with_decoded: add the 3-D view of the decoded latent (when the recording or its companion has it).
    """
    import rerun.blueprint as rrb

    everything_so_far = rrb.VisibleTimeRange(
        TIMELINE, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
    )
    world = rrb.Spatial3DView(
        name="world: LiDAR, TSDF, guard",
        origin=WORLD,
        contents=["+ /world/**", f"- /{DECODED}/**"],
        # The path is one point per tick: shown from the start of the flight up to the cursor.
        overrides={PATH: rrb.VisibleTimeRanges([everything_so_far])},
    )
    views_3d: list[Any] = [world]
    if with_decoded:
        views_3d.append(
            rrb.Spatial3DView(
                name="decoded latent (what the agent gets)",
                origin=WORLD,
                contents=[f"+ /{DECODED}/**", f"+ /{VEHICLE}/**", f"+ /{GOAL}", f"+ /{PATH}"],
                overrides={PATH: rrb.VisibleTimeRanges([everything_so_far])},
            )
        )
    plots = rrb.Vertical(
        rrb.TimeSeriesView(
            name="acceleration: agent, after recovery, flown (m/s^2)",
            origin="plots/accel",
        ),
        rrb.TimeSeriesView(
            name="speed (m/s), goal distance (m)",
            contents=[f"+ /{PLOT_SPEED}", f"+ /{PLOT_GOAL_DISTANCE}"],
        ),
        rrb.TimeSeriesView(name="setpoint", origin="plots/setpoint"),
        rrb.TimeSeriesView(name="guard / recovery / brake", origin=PLOT_FLAGS),
    )
    side = rrb.Vertical(
        rrb.BarChartView(name="latent", origin=LATENT),
        rrb.TensorView(name="TSDF grid: 0 free, 1 occupied, 2 unknown", origin=TSDF_GRID),
        rrb.TextLogView(name="events", origin=EVENTS),
    )
    layout = rrb.Horizontal(rrb.Vertical(*views_3d), plots, side, column_shares=[3, 2, 1])
    return rrb.Blueprint(layout, collapse_panels=False)
