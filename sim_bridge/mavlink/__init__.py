"""The PX4 SITL MAVLink presentation: what MAVSDK, MAVROS, QGroundControl and pymavlink talk to."""

from sim_bridge.mavlink.autopilot import MavlinkAutopilot, SimLike
from sim_bridge.mavlink.config import MavlinkConfig, load_signing_key
from sim_bridge.mavlink.link import MavlinkLink

__all__ = ["MavlinkAutopilot", "MavlinkConfig", "MavlinkLink", "SimLike", "load_signing_key"]
