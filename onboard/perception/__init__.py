"""Perception: Ouster LiDAR geometry -> local projective TSDF -> binarised occupancy (the encoder's input)."""

from onboard.perception.lidar_geometry import LidarGeometry
from onboard.perception.occupancy import DEFAULT_OCCUPANCY_THRESHOLD_M, FREE, GRID_AXES, OCCUPIED, binarize
from onboard.perception.tsdf import LocalTsdf, TsdfConfig, recenter_origin_index

__all__ = [
    "DEFAULT_OCCUPANCY_THRESHOLD_M",
    "FREE",
    "GRID_AXES",
    "OCCUPIED",
    "LidarGeometry",
    "LocalTsdf",
    "TsdfConfig",
    "binarize",
    "recenter_origin_index",
]
