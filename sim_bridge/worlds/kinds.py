"""The world layouts and their registry: `make_world(kind, seed)`.

Layouts (ENU, metres, floor at z = 0):

* ``room`` (thesis 4.5.2): interior x in [-4, 4], y in [-11, 11] (8 m x 22 m), 10 m walls, no ceiling.
  Four floor-standing obstacles: "obstacle_cyl_large" (r 1.5 m, 8 m tall), "obstacle_cyl_small" (r 1 m,
  7 m tall), "obstacle_cuboid_a" and "obstacle_cuboid_b" (1 x 1 x 6 m, random yaw in [0, 90) deg). A seeded
  permutation assigns one obstacle to each of four bands centred at y = -5.5, -1.83, 1.83, 5.5 m (+-0.75 m
  jitter); their centres alternate sides of the centre line x = 0 by up to 0.75 m (a slalom), and layouts
  are redrawn until every obstacle-obstacle footprint gap is at least `ROOM_PASSAGE_M` (1.2 m; wall gaps are
  >= 1.75 m by construction). The bands sit where 6-7 m spawn-goal lines are densest, so that most lines
  are blocked (thesis 4.5.2): about 60 % on average at the vehicle's half width, over seeds.
* ``corridor`` (thesis 3.6.1, the CVAE data-collection world): interior x in [-4, 4], y in [0, 100]
  (8 m wide, 100 m long along +y), 6 m high, with a ceiling. 30-40 obstacles of random kind and size at random
  positions: cubes on the floor (edge 0.5-2 m, random yaw), floor-standing cylinders (r 0.25-1 m, 1.5-6 m
  tall) and spheres (r 0.3-1 m, anywhere in height). Every obstacle keeps `CORRIDOR_PASSAGE_M` from every
  other and from every wall horizontally, so the inflated obstacles are disjoint convex sets that touch no
  wall: a 1.2 m-wide body can reach every free region. A new seed is a reshuffle; the walls never change.
* ``baffles`` (harder than the thesis's layouts): the room's 8 m x 22 m interior with 10 m walls, no ceiling,
  crossed by three baffles, 0.3 m thick and 6 m tall, centred near y = -5.5, 0 and 5.5 m (+-0.75 m jitter),
  each running from one side wall to a gap of `BAFFLE_GAP_M` (1.8-2.6 m) at the other, the gaps alternating
  sides. The straight line from a spawn to a goal beyond a baffle usually meets it, and the way round lies at one
  end only, often metres away and away from the goal. A pull towards the goal through the onboard collision
  guard and its slide, which reaches 99 % of the room's validation episodes, reaches 30 % here (18 of 60
  episodes on validation layouts 0-19, `latentpilot-evaluate --policy go-to-goal --world baffles`; 35 % on
  validation layouts 20-39 and 45 % on test layouts with the stuck recovery, docs/results/baffles_dagger.md):
  the layout for telling a policy that plans from one that only avoids.
* ``hall``: a wide hall, interior x in [-w/2, w/2] with the width w drawn per seed in `HALL_WIDTH_M`
  (12-16 m), y in [-11, 11] like the room, 10 m walls, no ceiling. 6-10 (seeded) floor-standing obstacles of
  mixed kind and size, "obstacle_cyl_NN" (r 0.2-1.5 m) and "obstacle_box_NN" (half widths 0.2-1 m, random
  yaw), 4-8 m tall, scattered uniformly by random sequential addition with every footprint gap, to each other
  and to the walls, at least `HALL_PASSAGE_M` (1.2 m). Wider than anything the encoder's data had (the room
  and the corridor are 8 m wide): open space on both sides of an obstacle, and LiDAR returns from far walls.
* ``poles``: thin-pole clutter in the room's 8 m x 22 m interior, 10 m walls, no ceiling. A seeded target of
  18-30 floor-standing cylinders "pole_NN", radius 0.12-0.25 m, 6-8 m tall, placed by random sequential
  addition until the target is met or no pole fits (a crowded draw stops near 27-30), footprints within the
  middle 16 m of y (y in [-8, 8]) so that spawn-goal lines cross them, with footprint gaps of at least
  `POLE_PASSAGE_M` (1.2 m) between poles and from the walls. Small targets that the LiDAR sees with few
  beams, many of them at once.
* ``trap``: a concave trap in the room's interior (8 m x 22 m, 10 m walls, no ceiling). One or two U-shaped
  obstacles "trap_K_back", "trap_K_arm_west", "trap_K_arm_east", 6 m tall, each a back wall 2.5-4 m wide
  (outer width) and two arms 1.5-3 m deep (inside depth), all 0.2-0.3 m thick; the arms overlap the back
  wall's ends, so the U is closed on the north, east and west and open to -y. Trap 0's back wall is centred
  at y in [-2.5, -0.5] and trap 1's (when there is one) at y in [5.5, 8], each centred within 0.5 m of x = 0
  (footprint gaps to the walls and between traps >= 1.2 m by construction). ``default_spawn_enu_m`` lies on
  trap 0's axis, `TRAP_SPAWN_STANDOFF_M` (3 m) south of its mouth, at 1.5 m: flying straight north from there
  enters the cup. The layout for local minima: a pull towards a goal beyond the back wall, sliding along what
  it meets, stays in the cup; leaving needs flying away from the goal first. Its episodes pose exactly that
  task (``World.spawn_goal_regions_xy_m``): spawns within `TRAP_SPAWN_JITTER_M` of the default spawn, goals
  1-2.5 m north of trap 0's back wall and within 1.5 m of its axis.
* ``doorways``: two or three rooms in a row along y in the room's 8 m x 22 m interior (10 m walls, no
  ceiling), separated by cross walls 0.2-0.3 m thick and 10 m tall, centred near the even split of y (+-0.75 m
  jitter). Each cross wall K spans the full width as two boxes "cross_wall_K_west" and "cross_wall_K_east"
  (each at least 0.5 m long) either side of one doorway 1.2-2.0 m wide; consecutive doorways' centres differ
  in x by at least `DOORWAY_MIN_SHIFT_M` (2 m), so the straight line through one doorway usually meets the next
  wall. Each room holds 0-2 medium obstacles, "obstacle_cyl_NN" (r 0.3-0.6 m) or "obstacle_box_NN" (half
  widths 0.3-0.6 m, random yaw), 4-8 m tall, with footprint gaps >= 1.2 m to the walls, the cross walls and
  each other. The way to a goal in another room goes through a narrow opening, usually off the line.
* Test fixtures, closed rooms with interior x, y in [-10, 10], z in [0, 6], ceiling, and
  ``default_spawn_enu_m = (0, 0, 1.5)``. They ignore the seed for geometry (it is only recorded):
  ``empty`` has no obstacles (from the spawn, +y meets wall_north's face at y = 10); ``wall_ahead`` adds
  "wall_ahead", a 0.2 m slab across the full width and height whose south face is the plane y = 3.0;
  ``pillar`` adds "pillar", a floor-to-ceiling cylinder of radius 0.5 m on the axis x = 0, y = 4.0 (from the
  spawn, +y meets it at y = 3.5).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from sim_bridge.worlds.primitives import Box, Cylinder, FloatArray, Solid, Sphere, Vec3, primitive_gap_m
from sim_bridge.worlds.world import DEFAULT_ALTITUDE_M, World, enclosure_walls

ROOM_INTERIOR_MIN_ENU_M: Vec3 = (-4.0, -11.0, 0.0)
ROOM_INTERIOR_MAX_ENU_M: Vec3 = (4.0, 11.0, 10.0)
ROOM_PASSAGE_M = 1.2
"""Smallest footprint gap between room obstacles, and between an obstacle and a wall."""
ROOM_BAND_SPAN_Y_M = 5.5
"""The four obstacle bands are centred at y = -5.5, -1.83, 1.83 and 5.5 m."""
ROOM_BAND_JITTER_M = 0.75
"""How far an obstacle may move in y from the centre of its band."""
ROOM_MAX_X_OFFSET_M = 0.75
"""How far an obstacle's centre may be from the room's centre line x = 0."""

BAFFLE_CENTRES_Y_M = (-5.5, 0.0, 5.5)
BAFFLE_JITTER_M = 0.75
BAFFLE_GAP_M = (1.8, 2.6)
"""Range of the width of the gap that each baffle leaves at one side wall."""
BAFFLE_THICKNESS_M = 0.3
BAFFLE_HEIGHT_M = 6.0

CORRIDOR_INTERIOR_MIN_ENU_M: Vec3 = (-4.0, 0.0, 0.0)
CORRIDOR_INTERIOR_MAX_ENU_M: Vec3 = (4.0, 100.0, 6.0)
CORRIDOR_PASSAGE_M = 1.2
"""Smallest 3-D gap between corridor obstacles, and horizontal gap between an obstacle and a wall."""
CORRIDOR_OBSTACLE_COUNT = (30, 40)
"""Inclusive range of how many obstacles the corridor tries to place."""

HALL_WIDTH_M = (12.0, 16.0)
"""Range of the hall's interior width (x), drawn per seed; its length is the room's 22 m."""
HALL_PASSAGE_M = 1.2
"""Smallest footprint gap between hall obstacles, and between an obstacle and a wall."""
HALL_OBSTACLE_COUNT = (6, 10)
"""Inclusive range of how many obstacles the hall places."""

POLE_COUNT = (18, 30)
"""Inclusive range of the seeded target number of poles."""
POLE_RADIUS_M = (0.12, 0.25)
POLE_HEIGHT_M = (6.0, 8.0)
POLE_SPAN_Y_M = 8.0
"""Pole footprints lie within y in [-8, 8], the middle 16 m of the room."""
POLE_PASSAGE_M = 1.2
"""Smallest footprint gap between poles, and between a pole and a wall."""

TRAP_WIDTH_M = (2.5, 4.0)
"""Range of a trap's outer width (x): the length of its back wall."""
TRAP_DEPTH_M = (1.5, 3.0)
"""Range of a trap's inside depth (y): from the back wall's south face to the mouth."""
TRAP_THICKNESS_M = (0.2, 0.3)
TRAP_HEIGHT_M = 6.0
TRAP_BACK_Y_M = ((-2.5, -0.5), (5.5, 8.0))
"""Ranges of the back-wall centre y of trap 0 and trap 1."""
TRAP_MAX_X_OFFSET_M = 0.5
"""How far a trap's axis may be from the room's centre line x = 0."""
TRAP_SPAWN_STANDOFF_M = 3.0
"""How far south of trap 0's mouth the default spawn lies, on its axis."""
TRAP_SPAWN_JITTER_M = 0.5
"""Episode spawns lie within this of the default spawn, in x and in y."""
TRAP_GOAL_HALF_WIDTH_M = 1.5
"""Episode goals lie within this of trap 0's axis, in x ..."""
TRAP_GOAL_BEYOND_M = (1.0, 2.5)
"""... and this far north of its back wall's north face: the cup lies between every spawn and its goal."""

DOORWAY_ROOM_COUNT = (2, 3)
"""Inclusive range of how many rooms the cross walls make."""
DOORWAY_WIDTH_M = (1.2, 2.0)
DOORWAY_WALL_THICKNESS_M = (0.2, 0.3)
DOORWAY_WALL_JITTER_M = 0.75
"""How far a cross wall may move in y from the even split of the interior."""
DOORWAY_MIN_JAMB_M = 0.5
"""Shortest length of a cross wall's box either side of its doorway."""
DOORWAY_MIN_SHIFT_M = 2.0
"""Smallest x distance between the centres of consecutive doorways."""
DOORWAY_OBSTACLES_PER_ROOM = (0, 2)
DOORWAY_PASSAGE_M = 1.2
"""Smallest footprint gap between a room's obstacles, its walls and its cross walls."""

FIXTURE_INTERIOR_MIN_ENU_M: Vec3 = (-10.0, -10.0, 0.0)
FIXTURE_INTERIOR_MAX_ENU_M: Vec3 = (10.0, 10.0, 6.0)
FIXTURE_SPAWN_ENU_M: Vec3 = (0.0, 0.0, DEFAULT_ALTITUDE_M)
WALL_AHEAD_FACE_Y_M = 3.0
PILLAR_CENTER_XY_M = (0.0, 4.0)
PILLAR_RADIUS_M = 0.5

_LAYOUT_TRIES = 2000
# Sampled-surface gap checks overestimate the gap by up to about the sample spacing; check against more.
_GAP_SAMPLE_SPACING_M = 0.1

_RGBA_CYL = (0.25, 0.45, 0.7, 1.0)
_RGBA_BOX = (0.75, 0.5, 0.25, 1.0)
_RGBA_SPHERE = (0.6, 0.3, 0.55, 1.0)


# --------------------------------------------------------------------------- footprints (room obstacles)


def _point_segment_distance_m(p: FloatArray, a: FloatArray, b: FloatArray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def _polygon_gap_m(p: FloatArray, q: FloatArray) -> float:
    """Exact gap between two convex polygons (vertices in order); minus the penetration when they overlap."""
    # Separating-axis test on the edge normals: the smallest overlap over all axes is the penetration.
    min_overlap = math.inf
    for poly in (p, q):
        for i in range(len(poly)):
            edge = poly[(i + 1) % len(poly)] - poly[i]
            axis = np.array([-edge[1], edge[0]]) / np.linalg.norm(edge)
            pa, qa = p @ axis, q @ axis
            overlap = min(pa.max(), qa.max()) - max(pa.min(), qa.min())
            if overlap <= 0.0:
                min_overlap = -1.0
                break
            min_overlap = min(min_overlap, overlap)
        if min_overlap < 0.0:
            break
    if min_overlap > 0.0:
        return -min_overlap
    # Disjoint convex polygons: the closest pair always involves a vertex of one and an edge of the other.
    best = math.inf
    for verts, other in ((p, q), (q, p)):
        for v in verts:
            for i in range(len(other)):
                best = min(best, _point_segment_distance_m(v, other[i], other[(i + 1) % len(other)]))
    return best


def _box_footprint_sd_m(box: Box, xy: FloatArray) -> float:
    """Exact 2-D signed distance from a point to a box's footprint rectangle."""
    c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    dx, dy = xy[0] - box.center_enu_m[0], xy[1] - box.center_enu_m[1]
    q = np.abs([c * dx + s * dy, -s * dx + c * dy]) - np.asarray(box.half_size_m[:2])
    return float(np.linalg.norm(np.maximum(q, 0.0)) + min(q.max(), 0.0))


def footprint_gap_m(a: Box | Cylinder, b: Box | Cylinder) -> float:
    """Returns the exact horizontal gap between two footprints (negative when they overlap).

    For floor-standing prisms (every room obstacle) this is also their 3-D gap.
    """
    if isinstance(a, Cylinder) and isinstance(b, Cylinder):
        centre_m = math.dist(a.center_enu_m[:2], b.center_enu_m[:2])
        return centre_m - a.radius_m - b.radius_m
    if isinstance(a, Box) and isinstance(b, Box):
        return _polygon_gap_m(a.footprint_corners_enu_m(), b.footprint_corners_enu_m())
    box, cyl = (a, b) if isinstance(a, Box) else (b, a)
    assert isinstance(box, Box) and isinstance(cyl, Cylinder)
    return _box_footprint_sd_m(box, np.asarray(cyl.center_enu_m[:2])) - cyl.radius_m


def horizontal_half_extents_m(obstacle: Solid) -> tuple[float, float]:
    """Returns how far an obstacle reaches from its centre along world x and y."""
    if isinstance(obstacle, Box):
        c, s = abs(math.cos(obstacle.yaw_rad)), abs(math.sin(obstacle.yaw_rad))
        hx, hy, _ = obstacle.half_size_m
        return (c * hx + s * hy, s * hx + c * hy)
    return (obstacle.radius_m, obstacle.radius_m)


def wall_gap_m(obstacle: Solid, interior_min_enu_m: Vec3, interior_max_enu_m: Vec3) -> float:
    """Returns the smallest horizontal gap between an obstacle and the interior's side faces."""
    ex, ey = horizontal_half_extents_m(obstacle)
    x, y, _ = obstacle.center_enu_m
    return min(
        x - ex - interior_min_enu_m[0],
        interior_max_enu_m[0] - x - ex,
        y - ey - interior_min_enu_m[1],
        interior_max_enu_m[1] - y - ey,
    )


def _with_default_spawn(world: World, rng: np.random.Generator) -> World:
    spawn, _ = world.sample_spawn_goal(rng)
    return dataclasses.replace(world, default_spawn_enu_m=(float(spawn[0]), float(spawn[1]), float(spawn[2])))


# ---------------------------------------------------------------------------------------------- room


def _room_obstacle(index: int, xy: tuple[float, float], yaw_rad: float) -> Box | Cylinder:
    x, y = xy
    if index == 0:
        return Cylinder("obstacle_cyl_large", (x, y, 4.0), 1.5, 4.0, rgba=_RGBA_CYL)
    if index == 1:
        return Cylinder("obstacle_cyl_small", (x, y, 3.5), 1.0, 3.5, rgba=_RGBA_CYL)
    name = "obstacle_cuboid_a" if index == 2 else "obstacle_cuboid_b"
    return Box(name, (x, y, 3.0), (0.5, 0.5, 3.0), yaw_rad=yaw_rad, rgba=_RGBA_BOX)


def make_room(seed: int) -> World:
    """Builds the thesis 4.5.2 evaluation room for a seed (see the module docstring for the geometry)."""
    rng = np.random.default_rng(seed)
    lo, hi = ROOM_INTERIOR_MIN_ENU_M, ROOM_INTERIOR_MAX_ENU_M
    band_centres_y_m = np.linspace(-ROOM_BAND_SPAN_Y_M, ROOM_BAND_SPAN_Y_M, 4)
    for _ in range(_LAYOUT_TRIES):
        order = rng.permutation(4)
        first_side = float(rng.choice([-1.0, 1.0]))
        placed: list[Box | Cylinder] = []
        for band, index in enumerate(order):
            yaw_rad = float(rng.uniform(0.0, 0.5 * math.pi))
            ex, ey = horizontal_half_extents_m(_room_obstacle(int(index), (0.0, 0.0), yaw_rad))
            # Alternate sides of the centre line (a slalom), so consecutive obstacles shadow different
            # strips of the room and a line that misses one tends to meet the next.
            side = first_side if band % 2 == 0 else -first_side
            x_lim = min(ROOM_MAX_X_OFFSET_M, hi[0] - ROOM_PASSAGE_M - ex)
            y_mid = float(band_centres_y_m[band])
            y_lo = max(y_mid - ROOM_BAND_JITTER_M, lo[1] + ROOM_PASSAGE_M + ey)
            y_hi = min(y_mid + ROOM_BAND_JITTER_M, hi[1] - ROOM_PASSAGE_M - ey)
            xy = (side * float(rng.uniform(0.0, x_lim)), float(rng.uniform(y_lo, y_hi)))
            placed.append(_room_obstacle(int(index), xy, yaw_rad))
        if all(
            footprint_gap_m(placed[i], placed[j]) >= ROOM_PASSAGE_M
            for i in range(len(placed))
            for j in range(i + 1, len(placed))
        ):
            break
    else:  # pragma: no cover - the bands leave ample room; reaching this is a layout-constant bug
        raise RuntimeError(f"room seed {seed}: no layout with {ROOM_PASSAGE_M} m passages found")
    obstacles = tuple(sorted(placed, key=lambda o: o.name))
    world = World("room", seed, lo, hi, enclosure_walls(lo, hi), obstacles, has_ceiling=False)
    return _with_default_spawn(world, rng)


# ------------------------------------------------------------------------------------------ baffles


def make_baffles(seed: int) -> World:
    """Builds the room crossed by three alternating baffles for a seed (see the module docstring)."""
    rng = np.random.default_rng(seed)
    lo, hi = ROOM_INTERIOR_MIN_ENU_M, ROOM_INTERIOR_MAX_ENU_M
    first_side = float(rng.choice([-1.0, 1.0]))
    baffles = []
    for i, centre_y_m in enumerate(BAFFLE_CENTRES_Y_M):
        gap_side = first_side if i % 2 == 0 else -first_side  # +1: the gap is at the east wall
        gap_m = float(rng.uniform(*BAFFLE_GAP_M))
        y_m = centre_y_m + float(rng.uniform(-BAFFLE_JITTER_M, BAFFLE_JITTER_M))
        # From the wall opposite the gap to the gap's edge.
        x_from, x_to = (lo[0], hi[0] - gap_m) if gap_side > 0 else (lo[0] + gap_m, hi[0])
        baffles.append(
            Box(
                f"baffle_{i}",
                (0.5 * (x_from + x_to), y_m, 0.5 * BAFFLE_HEIGHT_M),
                (0.5 * (x_to - x_from), 0.5 * BAFFLE_THICKNESS_M, 0.5 * BAFFLE_HEIGHT_M),
                rgba=_RGBA_BOX,
            )
        )
    world = World("baffles", seed, lo, hi, enclosure_walls(lo, hi), tuple(baffles), has_ceiling=False)
    return _with_default_spawn(world, rng)


# ------------------------------------------------------------------------------------------ corridor


def _corridor_candidate(rng: np.random.Generator, index: int) -> Solid:
    lo, hi = CORRIDOR_INTERIOR_MIN_ENU_M, CORRIDOR_INTERIOR_MAX_ENU_M
    height_m = hi[2] - lo[2]
    shape = int(rng.integers(3))
    x = float(rng.uniform(lo[0], hi[0]))
    y = float(rng.uniform(lo[1], hi[1]))
    if shape == 0:
        half_m = 0.5 * float(rng.uniform(0.5, 2.0))
        yaw_rad = float(rng.uniform(0.0, 0.5 * math.pi))
        return Box(
            f"obstacle_cube_{index:02d}", (x, y, half_m), (half_m,) * 3, yaw_rad=yaw_rad, rgba=_RGBA_BOX
        )
    if shape == 1:
        radius_m = float(rng.uniform(0.25, 1.0))
        half_h_m = 0.5 * float(rng.uniform(1.5, height_m))
        return Cylinder(f"obstacle_cyl_{index:02d}", (x, y, half_h_m), radius_m, half_h_m, rgba=_RGBA_CYL)
    radius_m = float(rng.uniform(0.3, 1.0))
    z = float(rng.uniform(radius_m, height_m - radius_m))
    return Sphere(f"obstacle_sphere_{index:02d}", (x, y, z), radius_m, rgba=_RGBA_SPHERE)


def _gap_at_least(a: Solid, b: Solid, gap_m: float) -> bool:
    centre_m = math.dist(a.center_enu_m, b.center_enu_m)
    if centre_m - a.bounding_radius_m - b.bounding_radius_m >= gap_m:
        return True
    if isinstance(a, Box | Cylinder) and isinstance(b, Box | Cylinder):
        # Both stand on the floor, so their z ranges overlap and the footprint gap is exact in 3-D.
        return footprint_gap_m(a, b) >= gap_m
    return primitive_gap_m(a, b, _GAP_SAMPLE_SPACING_M) >= gap_m + _GAP_SAMPLE_SPACING_M


def make_corridor(seed: int) -> World:
    """Builds the 100 m obstacle corridor for a seed (see the module docstring for the geometry)."""
    rng = np.random.default_rng(seed)
    lo, hi = CORRIDOR_INTERIOR_MIN_ENU_M, CORRIDOR_INTERIOR_MAX_ENU_M
    target = int(rng.integers(CORRIDOR_OBSTACLE_COUNT[0], CORRIDOR_OBSTACLE_COUNT[1] + 1))
    placed: list[Solid] = []
    for _ in range(_LAYOUT_TRIES):
        if len(placed) == target:
            break
        candidate = _corridor_candidate(rng, len(placed))
        if wall_gap_m(candidate, lo, hi) < CORRIDOR_PASSAGE_M:
            continue
        if all(_gap_at_least(candidate, other, CORRIDOR_PASSAGE_M) for other in placed):
            placed.append(candidate)
    world = World("corridor", seed, lo, hi, enclosure_walls(lo, hi), tuple(placed), has_ceiling=True)
    return _with_default_spawn(world, rng)


# ------------------------------------------------------------------------------ scattered prisms


def _random_prism(
    rng: np.random.Generator,
    index: int,
    xy: tuple[float, float],
    radius_m: tuple[float, float],
    half_width_m: tuple[float, float],
    height_m: tuple[float, float],
) -> Box | Cylinder:
    """Draws a floor-standing cylinder or yawed box (even odds) centred at xy."""
    half_h_m = 0.5 * float(rng.uniform(*height_m))
    if rng.random() < 0.5:
        r_m = float(rng.uniform(*radius_m))
        return Cylinder(f"obstacle_cyl_{index:02d}", (*xy, half_h_m), r_m, half_h_m, rgba=_RGBA_CYL)
    hx_m, hy_m = (float(v) for v in rng.uniform(*half_width_m, size=2))
    yaw_rad = float(rng.uniform(0.0, 0.5 * math.pi))
    return Box(
        f"obstacle_box_{index:02d}", (*xy, half_h_m), (hx_m, hy_m, half_h_m), yaw_rad=yaw_rad, rgba=_RGBA_BOX
    )


def _scatter(
    draw: Callable[[int], Box | Cylinder],
    target: int,
    lo: Vec3,
    hi: Vec3,
    gap_m: float,
    first_index: int = 0,
) -> list[Box | Cylinder]:
    """Random sequential addition: keeps drawn prisms gap_m from the walls of [lo, hi] and each other.

    Args:
        draw: Returns a candidate given its name index.
        target: How many prisms to place.
        lo: Lower corner of the box whose side faces the prisms keep gap_m from.
        hi: Upper corner of that box.
        gap_m: Smallest footprint gap.
        first_index: Name index of the first prism.

    Returns:
        The placed prisms; fewer than target when `_LAYOUT_TRIES` candidates did not fit them all.
    """
    placed: list[Box | Cylinder] = []
    for _ in range(_LAYOUT_TRIES):
        if len(placed) == target:
            break
        candidate = draw(first_index + len(placed))
        if wall_gap_m(candidate, lo, hi) >= gap_m and all(
            footprint_gap_m(candidate, other) >= gap_m for other in placed
        ):
            placed.append(candidate)
    return placed


# ---------------------------------------------------------------------------------------------- hall


def make_hall(seed: int) -> World:
    """Builds the wide hall with scattered mixed obstacles for a seed (see the module docstring)."""
    rng = np.random.default_rng(seed)
    half_w_m = 0.5 * float(rng.uniform(*HALL_WIDTH_M))
    lo: Vec3 = (-half_w_m, ROOM_INTERIOR_MIN_ENU_M[1], 0.0)
    hi: Vec3 = (half_w_m, ROOM_INTERIOR_MAX_ENU_M[1], ROOM_INTERIOR_MAX_ENU_M[2])
    target = int(rng.integers(HALL_OBSTACLE_COUNT[0], HALL_OBSTACLE_COUNT[1] + 1))

    def draw(index: int) -> Box | Cylinder:
        xy = rng.uniform(np.asarray(lo[:2]) + HALL_PASSAGE_M, np.asarray(hi[:2]) - HALL_PASSAGE_M)
        return _random_prism(rng, index, (float(xy[0]), float(xy[1])), (0.2, 1.5), (0.2, 1.0), (4.0, 8.0))

    placed = _scatter(draw, target, lo, hi, HALL_PASSAGE_M)
    if len(placed) < HALL_OBSTACLE_COUNT[0]:  # pragma: no cover - the hall has room for far more
        raise RuntimeError(f"hall seed {seed}: placed only {len(placed)} obstacles")
    world = World("hall", seed, lo, hi, enclosure_walls(lo, hi), tuple(placed), has_ceiling=False)
    return _with_default_spawn(world, rng)


# --------------------------------------------------------------------------------------------- poles


def make_poles(seed: int) -> World:
    """Builds the room cluttered with thin poles for a seed (see the module docstring)."""
    rng = np.random.default_rng(seed)
    lo, hi = ROOM_INTERIOR_MIN_ENU_M, ROOM_INTERIOR_MAX_ENU_M
    target = int(rng.integers(POLE_COUNT[0], POLE_COUNT[1] + 1))

    def draw(index: int) -> Cylinder:
        r_m = float(rng.uniform(*POLE_RADIUS_M))
        half_h_m = 0.5 * float(rng.uniform(*POLE_HEIGHT_M))
        x_m = float(rng.uniform(lo[0] + POLE_PASSAGE_M + r_m, hi[0] - POLE_PASSAGE_M - r_m))
        y_m = float(rng.uniform(-POLE_SPAN_Y_M + r_m, POLE_SPAN_Y_M - r_m))
        return Cylinder(f"pole_{index:02d}", (x_m, y_m, half_h_m), r_m, half_h_m, rgba=_RGBA_CYL)

    placed = _scatter(draw, target, lo, hi, POLE_PASSAGE_M)
    if len(placed) < POLE_COUNT[0]:  # pragma: no cover - the poles' area fits well over 18
        raise RuntimeError(f"poles seed {seed}: placed only {len(placed)} poles")
    world = World("poles", seed, lo, hi, enclosure_walls(lo, hi), tuple(placed), has_ceiling=False)
    return _with_default_spawn(world, rng)


# ---------------------------------------------------------------------------------------------- trap


def _trap(
    index: int, centre_x_m: float, back_y_m: float, width_m: float, depth_m: float, t_m: float
) -> list[Box]:
    """Builds one U of three boxes: a back wall centred at (centre_x_m, back_y_m), arms reaching to -y."""
    half_h_m = 0.5 * TRAP_HEIGHT_M
    arm_len_m = depth_m + t_m  # from the mouth to the back wall's north face: the arms overlap its ends
    arm_y_m = back_y_m + 0.5 * t_m - 0.5 * arm_len_m
    arm_x_m = 0.5 * (width_m - t_m)
    return [
        Box(
            f"trap_{index}_back",
            (centre_x_m, back_y_m, half_h_m),
            (0.5 * width_m, 0.5 * t_m, half_h_m),
            rgba=_RGBA_BOX,
        ),
        *(
            Box(
                f"trap_{index}_arm_{side}",
                (centre_x_m + sign * arm_x_m, arm_y_m, half_h_m),
                (0.5 * t_m, 0.5 * arm_len_m, half_h_m),
                rgba=_RGBA_BOX,
            )
            for side, sign in (("west", -1.0), ("east", 1.0))
        ),
    ]


def make_trap(seed: int) -> World:
    """Builds the room with one or two concave U traps open to -y for a seed (see the module docstring)."""
    rng = np.random.default_rng(seed)
    lo, hi = ROOM_INTERIOR_MIN_ENU_M, ROOM_INTERIOR_MAX_ENU_M
    n_traps = int(rng.integers(1, 3))
    boxes: list[Box] = []
    spawn_xy_m = (0.0, 0.0)
    spawn_region = goal_region = (0.0, 0.0, 0.0, 0.0)  # set by trap 0, which every layout has
    for index in range(n_traps):
        width_m = float(rng.uniform(*TRAP_WIDTH_M))
        depth_m = float(rng.uniform(*TRAP_DEPTH_M))
        t_m = float(rng.uniform(*TRAP_THICKNESS_M))
        # The room's walls stay ROOM_PASSAGE_M away: 4 - 2 - 0.5 >= 1.2 for the widest trap.
        x_m = float(rng.uniform(-TRAP_MAX_X_OFFSET_M, TRAP_MAX_X_OFFSET_M))
        back_y_m = float(rng.uniform(*TRAP_BACK_Y_M[index]))
        boxes += _trap(index, x_m, back_y_m, width_m, depth_m, t_m)
        if index == 0:
            spawn_xy_m = (x_m, back_y_m - 0.5 * t_m - depth_m - TRAP_SPAWN_STANDOFF_M)
            j = TRAP_SPAWN_JITTER_M
            spawn_region = (x_m - j, spawn_xy_m[1] - j, x_m + j, spawn_xy_m[1] + j)
            north_face_y_m = back_y_m + 0.5 * t_m
            goal_region = (
                x_m - TRAP_GOAL_HALF_WIDTH_M,
                north_face_y_m + TRAP_GOAL_BEYOND_M[0],
                x_m + TRAP_GOAL_HALF_WIDTH_M,
                north_face_y_m + TRAP_GOAL_BEYOND_M[1],
            )
    return World(
        "trap",
        seed,
        lo,
        hi,
        enclosure_walls(lo, hi),
        tuple(boxes),
        has_ceiling=False,
        default_spawn_enu_m=(*spawn_xy_m, DEFAULT_ALTITUDE_M),
        spawn_goal_regions_xy_m=(spawn_region, goal_region),
    )


# ------------------------------------------------------------------------------------------ doorways


def make_doorways(seed: int) -> World:
    """Builds two or three rooms in a row joined by offset doorways for a seed (see the module docstring)."""
    rng = np.random.default_rng(seed)
    lo, hi = ROOM_INTERIOR_MIN_ENU_M, ROOM_INTERIOR_MAX_ENU_M
    n_rooms = int(rng.integers(DOORWAY_ROOM_COUNT[0], DOORWAY_ROOM_COUNT[1] + 1))
    half_h_m = 0.5 * hi[2]
    walls: list[Box] = []
    room_ys_m = [lo[1]]  # y of each room's south face, then the interior's north face
    door_x_m: float | None = None
    for k in range(n_rooms - 1):
        t_m = float(rng.uniform(*DOORWAY_WALL_THICKNESS_M))
        width_m = float(rng.uniform(*DOORWAY_WIDTH_M))
        y_m = lo[1] + (k + 1) * (hi[1] - lo[1]) / n_rooms
        y_m += float(rng.uniform(-DOORWAY_WALL_JITTER_M, DOORWAY_WALL_JITTER_M))
        x_lim = (lo[0] + DOORWAY_MIN_JAMB_M + 0.5 * width_m, hi[0] - DOORWAY_MIN_JAMB_M - 0.5 * width_m)
        for _ in range(_LAYOUT_TRIES):
            x_m = float(rng.uniform(*x_lim))
            if door_x_m is None or abs(x_m - door_x_m) >= DOORWAY_MIN_SHIFT_M:
                break
        else:  # pragma: no cover - the doorway's range is over twice the shift
            raise RuntimeError(f"doorways seed {seed}: no doorway {DOORWAY_MIN_SHIFT_M} m from the last")
        door_x_m = x_m
        for side, (x_from, x_to) in (
            ("west", (lo[0], x_m - 0.5 * width_m)),
            ("east", (x_m + 0.5 * width_m, hi[0])),
        ):
            walls.append(
                Box(
                    f"cross_wall_{k}_{side}",
                    (0.5 * (x_from + x_to), y_m, half_h_m),
                    (0.5 * (x_to - x_from), 0.5 * t_m, half_h_m),
                    rgba=_RGBA_BOX,
                )
            )
        room_ys_m += [y_m - 0.5 * t_m, y_m + 0.5 * t_m]
    room_ys_m.append(hi[1])
    obstacles: list[Box | Cylinder] = []
    for room in range(n_rooms):
        room_lo: Vec3 = (lo[0], room_ys_m[2 * room], 0.0)
        room_hi: Vec3 = (hi[0], room_ys_m[2 * room + 1], hi[2])

        def draw(index: int, room_lo: Vec3 = room_lo, room_hi: Vec3 = room_hi) -> Box | Cylinder:
            margin_m = DOORWAY_PASSAGE_M
            xy = rng.uniform(np.asarray(room_lo[:2]) + margin_m, np.asarray(room_hi[:2]) - margin_m)
            return _random_prism(rng, index, (float(xy[0]), float(xy[1])), (0.3, 0.6), (0.3, 0.6), (4.0, 8.0))

        target = int(rng.integers(DOORWAY_OBSTACLES_PER_ROOM[0], DOORWAY_OBSTACLES_PER_ROOM[1] + 1))
        obstacles += _scatter(draw, target, room_lo, room_hi, DOORWAY_PASSAGE_M, len(obstacles))
    world = World("doorways", seed, lo, hi, enclosure_walls(lo, hi), (*walls, *obstacles), has_ceiling=False)
    return _with_default_spawn(world, rng)


# ------------------------------------------------------------------------------------------ fixtures


def _fixture(kind: str, seed: int, obstacles: tuple[Solid, ...]) -> World:
    lo, hi = FIXTURE_INTERIOR_MIN_ENU_M, FIXTURE_INTERIOR_MAX_ENU_M
    return World(
        kind,
        seed,
        lo,
        hi,
        enclosure_walls(lo, hi),
        obstacles,
        has_ceiling=True,
        default_spawn_enu_m=FIXTURE_SPAWN_ENU_M,
    )


def make_empty(seed: int) -> World:
    """A closed 20 x 20 x 6 m room with no obstacles; the seed is recorded but unused."""
    return _fixture("empty", seed, ())


def make_wall_ahead(seed: int) -> World:
    """The empty room plus a full-width, full-height slab whose south face is the plane y = 3.0."""
    lo, hi = FIXTURE_INTERIOR_MIN_ENU_M, FIXTURE_INTERIOR_MAX_ENU_M
    thickness_m = 0.2
    wall = Box(
        "wall_ahead",
        (0.5 * (lo[0] + hi[0]), WALL_AHEAD_FACE_Y_M + 0.5 * thickness_m, 0.5 * (lo[2] + hi[2])),
        (0.5 * (hi[0] - lo[0]), 0.5 * thickness_m, 0.5 * (hi[2] - lo[2])),
        rgba=_RGBA_BOX,
    )
    return _fixture("wall_ahead", seed, (wall,))


def make_pillar(seed: int) -> World:
    """The empty room plus a floor-to-ceiling cylinder, radius 0.5 m, on the vertical line (0, 4)."""
    half_h_m = 0.5 * FIXTURE_INTERIOR_MAX_ENU_M[2]
    pillar = Cylinder("pillar", (*PILLAR_CENTER_XY_M, half_h_m), PILLAR_RADIUS_M, half_h_m, rgba=_RGBA_CYL)
    return _fixture("pillar", seed, (pillar,))


# ------------------------------------------------------------------------------------------ registry

WORLD_KINDS: dict[str, Callable[[int], World]] = {
    "room": make_room,
    "corridor": make_corridor,
    "baffles": make_baffles,
    "hall": make_hall,
    "poles": make_poles,
    "trap": make_trap,
    "doorways": make_doorways,
    "empty": make_empty,
    "wall_ahead": make_wall_ahead,
    "pillar": make_pillar,
}
"""World kind name -> factory taking the seed."""


def make_world(kind: str, seed: int) -> World:
    """Builds a world; a pure function of (kind, seed).

    Args:
        kind: A key of `WORLD_KINDS`.
        seed: Non-negative integer seed (see `SEED_RANGES` for the train/val/test split).

    Returns:
        The world.

    Raises:
        ValueError: For an unknown kind or a seed that is not a non-negative integer.
    """
    factory = WORLD_KINDS.get(kind)
    if factory is None:
        raise ValueError(f"unknown world kind {kind!r}; known kinds: {', '.join(sorted(WORLD_KINDS))}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return factory(int(seed))
