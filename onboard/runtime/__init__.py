"""The onboard flight loop: a fixed-rate control tick around the perception and policy core.

Every tick (default 50 Hz, monotonic clock): read the autopilot's telemetry and the LiDAR packets, predict
the state at tick time, run the agent on the newest latent, convert and send SET_ATTITUDE_TARGET. A new LiDAR
frame is registered at its own timestamps here and integrated + encoded on a worker thread, off the tick's
path (the TSDF kernels release the GIL, onnxruntime does too). Missed deadlines are counted, never absorbed.

The loop never raises. Stale LiDAR or state, non-finite numbers and inference errors give a brake-and-hover
setpoint and a STATUSTEXT; if that persists the autopilot is asked for Hold, and later for Land. Once the inputs
are good again in that Hold, setpoints stream again (PX4 ignores them outside Offboard), so the operator can
resume the mission with an Offboard switch; the runtime never takes the vehicle back by itself.

Restarts (docs/reliability.md, "Fault injection"):

* the onboard runtime started while the vehicle is already armed and in the air (a restart in flight) does not
  arm or take off: it streams once its inputs are good and waits for the operator's Offboard switch;
* the autopilot restarted (its boot clock went back): whatever the phase, the runtime stops commanding and
  waits; it arms and flies again only when told, by a COMMAND_LONG MAV_CMD_MISSION_START addressed to this
  component (answered with COMMAND_ACK), or follows an operator who arms, takes off and switches to Offboard.

Retasking in flight (new goals from the ground station, addressed to this component; README "Retasking in
flight"):

* MAV_CMD_DO_REPOSITION (192) as COMMAND_INT, in MAV_FRAME_LOCAL_NED (x, y metres * 1e4, z metres down) or
  MAV_FRAME_LOCAL_ENU, or in a global frame once the autopilot's GPS_GLOBAL_ORIGIN is known; as COMMAND_LONG
  (params 5-7: latitude, longitude, altitude AMSL) likewise only with that origin (``onboard.goal_input``). The
  goal replaces the remaining goals; speed, flags and yaw (params 1-4) are ignored (the agent chooses the
  speed, the heading stays held). An identical resend (a lost ACK) changes nothing and is accepted again.
* A mission upload (MISSION_COUNT / MISSION_ITEM_INT, ``onboard.mission_upload``) replaces the whole goal list;
  MISSION_REQUEST_LIST downloads it. The mission's end behaviour (land or hold) stays as configured.
* Every goal must be finite, inside the mission map's bounds and outside its keep-out boxes (when a map is
  configured: ``mission_map``), and within ``RuntimeConfig.max_goal_range_m`` of the vehicle; a refused one
  gets MAV_RESULT_DENIED (or its MAV_MISSION_RESULT) and a STATUSTEXT with the reason; nothing changes.
* Phases: in MISSION the new goals are flown at once; in HOVER_END (at the last goal, before the Land or Hold
  is asked for) they are flown too, back in MISSION; in WAIT_AUTOPILOT, WAIT_READY, ARMING, TAKEOFF,
  ENTER_OFFBOARD, OPERATOR, WAIT_OPERATOR and FAILSAFE_HOLD they only replace the goals, which are flown once the
  mission (re)starts. LANDING, FAILSAFE_LAND, DONE, and HOVER_END once its Land or Hold is requested, refuse
  them with MAV_RESULT_TEMPORARILY_REJECTED (MAV_MISSION_DENIED), as does a missing position estimate (the
  range cannot be checked without one).

Where things are (one concern a module):

* ``loop``: ``OnboardRuntime``, the tick loop (timing, inputs, commands, error handling, recording);
* ``phases``: the mission phases as explicit states, ``TRANSITIONS`` (every phase change, in one place);
* ``failsafe``: ``Fault`` and ``FailsafeEscalation`` (brake -> Hold -> Land, and the way back);
* ``setpoints``: the agent's setpoint or a brake, judged and sent; ``health``: STATUSTEXT notes and the
  NAMED_VALUE_FLOAT health figures; ``perception_worker``: the scan integration thread; ``restarts``: telling
  an autopilot reboot; ``ports``: the Protocols of the link, LiDAR, estimator and recorder the loop talks to;
  ``config``: ``RuntimeConfig`` and ``RunSummary``; ``mav``: the MAVLink numbers.
"""

from onboard.flight_phase import Phase
from onboard.runtime.config import RunSummary, RuntimeConfig
from onboard.runtime.failsafe import FailsafeActions, FailsafeEscalation, Fault
from onboard.runtime.health import HealthReporter
from onboard.runtime.loop import OnboardRuntime
from onboard.runtime.mav import (
    LATENT_ARRAY_ID,
    LATENT_ARRAY_NAME,
    MAV_CMD_DO_REPOSITION,
    MAV_CMD_MISSION_START,
)
from onboard.runtime.phases import TRANSITIONS, MissionPhases, PhaseTransitionError
from onboard.runtime.ports import AutopilotPort, EstimatorPort, LidarPort, RecorderPort

__all__ = [
    "LATENT_ARRAY_ID",
    "LATENT_ARRAY_NAME",
    "MAV_CMD_DO_REPOSITION",
    "MAV_CMD_MISSION_START",
    "TRANSITIONS",
    "AutopilotPort",
    "EstimatorPort",
    "FailsafeActions",
    "FailsafeEscalation",
    "Fault",
    "HealthReporter",
    "LidarPort",
    "MissionPhases",
    "OnboardRuntime",
    "Phase",
    "PhaseTransitionError",
    "RecorderPort",
    "RunSummary",
    "RuntimeConfig",
]
