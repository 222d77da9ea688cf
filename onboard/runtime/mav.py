"""The MAVLink numbers the runtime speaks (severities, landed states, the commands it answers)."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

# MAV_SEVERITY
SEV_CRITICAL = 2
SEV_WARNING = 4
SEV_NOTICE = 5
SEV_INFO = 6
# MAV_LANDED_STATE
ON_GROUND = 1
IN_AIR = 2
# MAV_CMD / MAV_RESULT of the operator's "resume" after an autopilot restart.
MAV_CMD_MISSION_START = 300
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_UNSUPPORTED = 3
MAV_CMD_DO_REPOSITION = mavlink2.MAV_CMD_DO_REPOSITION
# DEBUG_FLOAT_ARRAY array_id of the latent vector (ground-station contract).
LATENT_ARRAY_ID = 1
LATENT_ARRAY_NAME = "latent"
