"""Onboard I/O: the Ouster LiDAR packet receiver (``lidar_receiver``) and the MAVLink autopilot link
(``autopilot_link``). Import the submodules directly, so a process needing one does not load the other's
dependencies (ouster-sdk, pymavlink).
"""
