"""Onboard I/O: the Ouster LiDAR packet receiver (``lidar_receiver``) and the MAVLink autopilot link
(``autopilot_link``, built of ``link_types``, ``link_telemetry``, ``link_commands``, ``link_statustext``,
``link_signing``, with PX4's mode table in ``px4_modes``). Import the submodules directly, so a process needing
one does not load the other's dependencies (ouster-sdk, pymavlink); ``px4_modes`` needs neither (the ground
station and hil import it too).
"""
