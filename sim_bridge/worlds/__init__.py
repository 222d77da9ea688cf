"""Worlds as pure functions of (kind, seed): geometry for the MuJoCo SITL, the LiDAR and the expert.

``make_world(kind, seed)`` builds a `World`; ``WORLD_KINDS`` lists the kinds. Layouts are documented in
`sim_bridge.worlds.kinds`; train, validation and test layouts come from the disjoint `SEED_RANGES`.
"""

from sim_bridge.worlds.kinds import (
    CORRIDOR_PASSAGE_M,
    FIXTURE_SPAWN_ENU_M,
    PILLAR_CENTER_XY_M,
    PILLAR_RADIUS_M,
    ROOM_PASSAGE_M,
    WALL_AHEAD_FACE_Y_M,
    WORLD_KINDS,
    footprint_gap_m,
    make_world,
    wall_gap_m,
)
from sim_bridge.worlds.primitives import Box, Cylinder, Floor, Primitive, Solid, Sphere, primitive_gap_m
from sim_bridge.worlds.seeds import SEED_RANGES, seeds_for, split_of
from sim_bridge.worlds.world import (
    DEFAULT_ALTITUDE_M,
    DEFAULT_SPAWN_CLEARANCE_M,
    VEHICLE_BOUNDING_RADIUS_M,
    VEHICLE_HALF_WIDTH_M,
    VEHICLE_SIZE_M,
    WALL_THICKNESS_M,
    SpawnGoalSamplingError,
    World,
    enclosure_walls,
)

__all__ = [
    "CORRIDOR_PASSAGE_M",
    "DEFAULT_ALTITUDE_M",
    "DEFAULT_SPAWN_CLEARANCE_M",
    "FIXTURE_SPAWN_ENU_M",
    "PILLAR_CENTER_XY_M",
    "PILLAR_RADIUS_M",
    "ROOM_PASSAGE_M",
    "SEED_RANGES",
    "VEHICLE_BOUNDING_RADIUS_M",
    "VEHICLE_HALF_WIDTH_M",
    "VEHICLE_SIZE_M",
    "WALL_AHEAD_FACE_Y_M",
    "WALL_THICKNESS_M",
    "WORLD_KINDS",
    "Box",
    "Cylinder",
    "Floor",
    "Primitive",
    "Solid",
    "SpawnGoalSamplingError",
    "Sphere",
    "World",
    "enclosure_walls",
    "footprint_gap_m",
    "make_world",
    "primitive_gap_m",
    "seeds_for",
    "split_of",
    "wall_gap_m",
]
