"""Onboard companion-computer runtime: LiDAR -> TSDF -> ONNX policy -> MAVLink setpoints."""
