"""MuJoCo quadrotor SITL: a PX4-mimic autopilot on MAVLink and a simulated Ouster OS1-64 on UDP.

This package stands in for hardware. It imports nothing from ``onboard`` (DESIGN.md): its frame and
control math is its own, so that a sign error on one side cannot cancel the same error on the other.
"""
