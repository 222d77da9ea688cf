"""Tests for the hall, poles, trap and doorways world kinds in sim_bridge.worlds.

Expected values come from the documented layout ranges and from hand geometry on the primitives' parameters
(or MuJoCo's own ray caster), never from the layout code under test.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections import deque

import mujoco
import numpy as np
import pytest

from sim_bridge.worlds import WORLD_KINDS, Box, Cylinder, World, footprint_gap_m, make_world

NEW_KINDS = ("hall", "poles", "trap", "doorways")
SEEDS = tuple(range(20))
ALTITUDE_M = 1.5

# ----------------------------------------------------------------------------------------------- helpers


@functools.cache
def _worlds(kind: str) -> tuple[World, ...]:
    return tuple(make_world(kind, seed) for seed in SEEDS)


def _compile(world: World) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{world.mjcf_worldbody()}</worldbody></mujoco>")


def _footprint_bounds_xy(obstacle: Box | Cylinder) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of a footprint, from the primitive's parameters."""
    if isinstance(obstacle, Cylinder):
        (x, y, _), r = obstacle.center_enu_m, obstacle.radius_m
        return (x - r, x + r, y - r, y + r)
    corners = obstacle.footprint_corners_enu_m()
    return (corners[:, 0].min(), corners[:, 0].max(), corners[:, 1].min(), corners[:, 1].max())


def _wall_gaps_m(world: World, obstacle: Box | Cylinder) -> float:
    x0, x1, y0, y1 = _footprint_bounds_xy(obstacle)
    (lx, ly, _), (hx, hy, _) = world.interior_min_enu_m, world.interior_max_enu_m
    return min(x0 - lx, hx - x1, y0 - ly, hy - y1)


def _prisms(world: World) -> list[Box | Cylinder]:
    prisms = [o for o in world.obstacles if isinstance(o, Box | Cylinder)]
    assert len(prisms) == len(world.obstacles)
    return prisms


def _free_cells_connected(world: World, altitude_m: float, margin_m: float, cell_m: float = 0.1) -> bool:
    """Flood-fills the free cells of a horizontal slice and reports whether they form one region."""
    (x0, y0, _), (x1, y1, _) = world.interior_min_enu_m, world.interior_max_enu_m
    xs = np.arange(x0 + cell_m / 2, x1, cell_m)
    ys = np.arange(y0 + cell_m / 2, y1, cell_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    free = world.is_free(np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, altitude_m)]), margin_m)
    free = free.reshape(gx.shape)
    start = tuple(int(v) for v in np.argwhere(free)[0])
    seen = np.zeros_like(free)
    seen[start] = True
    queue = deque([start])
    while queue:
        i, j = queue.popleft()
        for ni, nj in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if 0 <= ni < free.shape[0] and 0 <= nj < free.shape[1] and free[ni, nj] and not seen[ni, nj]:
                seen[ni, nj] = True
                queue.append((ni, nj))
    return bool(np.array_equal(seen, free))


# -------------------------------------------------------------------------------- every new kind


def test_new_kinds_are_registered_and_validated_like_the_others() -> None:
    assert set(NEW_KINDS) <= set(WORLD_KINDS)
    for kind in NEW_KINDS:
        with pytest.raises(ValueError, match="non-negative integer"):
            make_world(kind, -1)
    with pytest.raises(ValueError, match=r"unknown world kind 'Hall'.*doorways.*hall.*poles.*trap"):
        make_world("Hall", 0)


@pytest.mark.parametrize("kind", NEW_KINDS)
def test_same_seed_gives_the_same_world_and_different_seeds_differ(kind: str) -> None:
    worlds = _worlds(kind)
    for seed, world in zip(SEEDS, worlds, strict=True):
        again = make_world(kind, seed)
        assert again == world
        assert again.mjcf_worldbody() == world.mjcf_worldbody()
        assert (world.kind, world.seed) == (kind, seed)
    assert len({w.obstacles for w in worlds}) == len(SEEDS)
    assert len({w.mjcf_worldbody() for w in worlds}) == len(SEEDS)


@pytest.mark.parametrize("kind", NEW_KINDS)
def test_obstacles_stand_on_the_floor_inside_the_open_topped_interior(kind: str) -> None:
    for world in _worlds(kind):
        assert not world.has_ceiling
        assert world.interior_max_enu_m[2] == 10.0
        assert all(w.z_range_m == (0.0, 10.0) for w in world.walls)
        names = world.geom_names()
        assert len(set(names)) == len(names)
        for obstacle in _prisms(world):
            assert obstacle.rgba[3] == 1.0
            assert _wall_gaps_m(world, obstacle) >= -1e-9, obstacle.name
            z_lo, z_hi = obstacle.z_range_m
            assert z_lo == pytest.approx(0.0, abs=1e-12)
            assert z_hi <= world.interior_max_enu_m[2] + 1e-12


@pytest.mark.parametrize("kind", NEW_KINDS)
def test_spawn_goal_sampling_succeeds_with_the_usual_margins(kind: str) -> None:
    for seed, world in zip(SEEDS, _worlds(kind), strict=True):
        spawns, goals = world.sample_spawn_goals(np.random.default_rng(seed), 30)
        spawn, goal = world.sample_spawn_goal(np.random.default_rng(seed + 1))
        spawns, goals = np.vstack([spawns, spawn]), np.vstack([goals, goal])
        dist_m = np.linalg.norm(goals - spawns, axis=1)
        if kind != "trap":  # trap episodes come from their regions (the test above), not the distance rule
            assert np.all((dist_m >= 6.0 - 1e-9) & (dist_m <= 7.0 + 1e-9))
        (x0, y0, _), (x1, y1, _) = world.interior_min_enu_m, world.interior_max_enu_m
        for pts in (spawns, goals):
            assert np.all(pts[:, 2] == ALTITUDE_M)
            to_wall = np.min(
                np.column_stack([pts[:, 0] - x0, x1 - pts[:, 0], pts[:, 1] - y0, y1 - pts[:, 1]]), 1
            )
            assert np.all(to_wall >= 1.0 - 1e-9)
            for obstacle in world.obstacles:
                assert np.all(obstacle.signed_distance(pts) >= 0.5 - 1e-9)
        default = np.asarray(world.default_spawn_enu_m)
        assert default[2] == ALTITUDE_M
        assert world.is_free(default, 0.5)[0]
        assert world.in_interior(default, 1.0)[0]


@pytest.mark.parametrize("kind", NEW_KINDS)
def test_mjcf_compiles_with_every_geom_visible_and_uniquely_named(kind: str) -> None:
    for world in _worlds(kind)[:5]:
        model = _compile(world)
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(model.ngeom)]
        assert names == world.geom_names()
        assert np.all(model.geom_rgba[:, 3] == 1.0)


@pytest.mark.parametrize("kind", NEW_KINDS)
def test_free_space_is_one_connected_region(kind: str) -> None:
    """Every gap is wide enough that a vehicle (0.3 m margin) can reach all free space at 1.5 m."""
    for world in _worlds(kind)[:2]:
        assert _free_cells_connected(world, ALTITUDE_M, 0.3)


# ---------------------------------------------------------------------------------------------- hall


def test_hall_is_12_to_16_m_wide_with_mixed_obstacles_1_2_m_apart() -> None:
    shapes: set[type] = set()
    for world in _worlds("hall"):
        (x0, y0, _), (x1, y1, _) = world.interior_min_enu_m, world.interior_max_enu_m
        assert 12.0 <= x1 - x0 <= 16.0 and x0 == -x1
        assert (y0, y1) == (-11.0, 11.0)
        prisms = _prisms(world)
        assert 6 <= len(prisms) <= 10
        for obstacle in prisms:
            shapes.add(type(obstacle))
            assert 4.0 <= obstacle.z_range_m[1] <= 8.0
            if isinstance(obstacle, Cylinder):
                assert obstacle.name.startswith("obstacle_cyl_") and 0.2 <= obstacle.radius_m <= 1.5
            else:
                assert obstacle.name.startswith("obstacle_box_")
                assert all(0.2 <= h <= 1.0 for h in obstacle.half_size_m[:2])
            assert _wall_gaps_m(world, obstacle) >= 1.2 - 1e-9
        for i, a in enumerate(prisms):
            for b in prisms[i + 1 :]:
                assert footprint_gap_m(a, b) >= 1.2 - 1e-9
    assert shapes == {Box, Cylinder}


# --------------------------------------------------------------------------------------------- poles


def test_poles_are_thin_1_2_m_apart_and_in_the_middle_16_m() -> None:
    for world in _worlds("poles"):
        assert world.interior_min_enu_m == (-4.0, -11.0, 0.0)
        assert world.interior_max_enu_m == (4.0, 11.0, 10.0)
        poles = world.obstacles
        assert 18 <= len(poles) <= 30
        centres = []
        for pole in poles:
            assert isinstance(pole, Cylinder) and pole.name.startswith("pole_")
            assert 0.12 <= pole.radius_m <= 0.25
            assert 6.0 <= pole.z_range_m[1] <= 8.0
            x, y, _ = pole.center_enu_m
            assert y - pole.radius_m >= -8.0 and y + pole.radius_m <= 8.0
            assert x - pole.radius_m >= -4.0 + 1.2 - 1e-9 and x + pole.radius_m <= 4.0 - 1.2 + 1e-9
            centres.append((x, y, pole.radius_m))
        for i, (xa, ya, ra) in enumerate(centres):
            for xb, yb, rb in centres[i + 1 :]:
                assert math.hypot(xa - xb, ya - yb) - ra - rb >= 1.2 - 1e-9
        # Spawn-goal lines cross the clutter: most of them pass within the vehicle's half width of a pole.
        assert world.fraction_blocked(np.random.default_rng(world.seed), 100) >= 0.4


# ---------------------------------------------------------------------------------------------- trap


def _trap_geometry(world: World, index: int) -> tuple[float, float, float, float, float]:
    """(axis x, back wall's south face y, back wall's north face y, mouth y, outer half width) of a trap."""
    by_name = {o.name: o for o in world.obstacles}
    back, west, east = (by_name[f"trap_{index}_{part}"] for part in ("back", "arm_west", "arm_east"))
    assert isinstance(back, Box) and isinstance(west, Box) and isinstance(east, Box)
    bx0, bx1, by0, by1 = _footprint_bounds_xy(back)
    wx0, wx1, wy0, wy1 = _footprint_bounds_xy(west)
    ex0, ex1, ey0, ey1 = _footprint_bounds_xy(east)
    t_m = by1 - by0
    assert 0.2 - 1e-9 <= t_m <= 0.3 + 1e-9
    assert wx1 - wx0 == pytest.approx(t_m) and ex1 - ex0 == pytest.approx(t_m)
    assert 2.5 - 1e-9 <= bx1 - bx0 <= 4.0 + 1e-9
    # Arms flush with the back wall's ends and north face, reaching the same mouth 1.5-3 m inside the cup.
    assert (wx0, ex1) == (pytest.approx(bx0), pytest.approx(bx1))
    assert (wy1, ey1) == (pytest.approx(by1), pytest.approx(by1))
    assert wy0 == pytest.approx(ey0)
    assert 1.5 - 1e-9 <= by0 - wy0 <= 3.0 + 1e-9
    # The three boxes overlap, so there is no seam between them.
    assert footprint_gap_m(back, west) < 0.0 and footprint_gap_m(back, east) < 0.0
    assert all(b.z_range_m == pytest.approx((0.0, 6.0)) for b in (back, west, east))
    return (0.5 * (bx0 + bx1), by0, by1, wy0, 0.5 * (bx1 - bx0))


def test_trap_cups_are_closed_on_three_sides_and_open_to_minus_y() -> None:
    counts = set()
    for world in _worlds("trap"):
        assert world.interior_min_enu_m == (-4.0, -11.0, 0.0)
        assert world.interior_max_enu_m == (4.0, 11.0, 10.0)
        n_traps = len(world.obstacles) // 3
        assert len(world.obstacles) == 3 * n_traps and n_traps in (1, 2)
        counts.add(n_traps)
        for index in range(n_traps):
            axis_x, back_south_y, back_north_y, mouth_y, half_w = _trap_geometry(world, index)
            assert abs(axis_x) <= 0.5 + 1e-9
            inside = (axis_x, 0.5 * (mouth_y + back_south_y), ALTITUDE_M)
            assert world.is_free(inside, 0.5)[0]
            # Closed to the north, east and west: every way out but -y goes through a box.
            for out in (
                (axis_x, back_north_y + 1.0, ALTITUDE_M),
                (axis_x + half_w + 0.5, inside[1], ALTITUDE_M),
                (axis_x - half_w - 0.5, inside[1], ALTITUDE_M),
                (axis_x + half_w + 0.5, back_north_y + 0.5, ALTITUDE_M),
            ):
                assert not world.segment_is_free(inside, out, 0.0, step_m=0.02), (world.seed, index, out)
            # Open to -y.
            assert world.segment_is_free(inside, (axis_x, mouth_y - 1.0, ALTITUDE_M), 0.3)
        for obstacle in _prisms(world):
            assert _wall_gaps_m(world, obstacle) >= 1.2 - 1e-9
        if n_traps == 2:
            first, second = _prisms(world)[:3], _prisms(world)[3:]
            assert min(footprint_gap_m(a, b) for a in first for b in second) >= 1.2
    assert counts == {1, 2}


def test_trap_episodes_put_the_first_cup_between_spawn_and_goal() -> None:
    for world in _worlds("trap"):
        axis_x, _, back_north_y, mouth_y, half_w = _trap_geometry(world, 0)
        sx, sy, _ = world.default_spawn_enu_m
        spawns, goals = world.sample_spawn_goals(np.random.default_rng(world.seed), 30)
        again = world.sample_spawn_goals(np.random.default_rng(world.seed), 30)
        np.testing.assert_array_equal(spawns, again[0])  # a pure function of the generator
        assert np.all(np.abs(spawns[:, 0] - sx) <= 0.5) and np.all(np.abs(spawns[:, 1] - sy) <= 0.5)
        assert np.all(np.abs(goals[:, 0] - axis_x) <= 1.5)
        assert np.all((goals[:, 1] >= back_north_y + 1.0) & (goals[:, 1] <= back_north_y + 2.5))
        assert np.all(spawns[:, 1] < mouth_y) and np.all(spawns[:, 2] == ALTITUDE_M)
        for spawn, goal in zip(spawns, goals, strict=True):
            # The straight line enters the cup through its mouth and meets its back wall: |x| stays inside
            # the arms where it crosses the mouth and the back wall.
            for y in (mouth_y, back_north_y):
                x = spawn[0] + (goal[0] - spawn[0]) * (y - spawn[1]) / (goal[1] - spawn[1])
                assert abs(x - axis_x) < half_w
            assert not world.segment_is_free(spawn, goal, 0.0)


def test_trap_default_spawn_is_south_of_the_first_cup_on_its_axis() -> None:
    for world in _worlds("trap"):
        axis_x, back_south_y, _, mouth_y, _ = _trap_geometry(world, 0)
        sx, sy, sz = world.default_spawn_enu_m
        assert (sx, sz) == (pytest.approx(axis_x), ALTITUDE_M)
        assert sy < mouth_y - 1.0
        # Flying straight north from the spawn enters the cup unobstructed and ends at its back wall.
        spawn = np.array(world.default_spawn_enu_m)
        assert world.segment_is_free(spawn, (sx, 0.5 * (mouth_y + back_south_y), sz), 0.3)
        model = _compile(world)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        geom_id = np.array([-1], dtype=np.int32)
        dist = mujoco.mj_ray(model, data, spawn, np.array([0.0, 1.0, 0.0]), None, True, -1, geom_id)
        assert mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(geom_id[0])) == "trap_0_back"
        assert dist == pytest.approx(back_south_y - sy, abs=1e-6)


# ------------------------------------------------------------------------------------------ doorways


def _doorways(world: World) -> list[tuple[float, float, float]]:
    """(y, doorway centre x, doorway width) of each cross wall, south to north, from its two boxes."""
    by_name = {o.name: o for o in world.obstacles}
    doors = []
    for k in range(3):
        if f"cross_wall_{k}_west" not in by_name:
            break
        west, east = by_name[f"cross_wall_{k}_west"], by_name[f"cross_wall_{k}_east"]
        assert isinstance(west, Box) and isinstance(east, Box)
        wx0, wx1, wy0, wy1 = _footprint_bounds_xy(west)
        ex0, ex1, ey0, ey1 = _footprint_bounds_xy(east)
        assert (wy0, wy1) == (pytest.approx(ey0), pytest.approx(ey1))
        assert 0.2 - 1e-9 <= wy1 - wy0 <= 0.3 + 1e-9
        assert west.z_range_m == pytest.approx((0.0, 10.0)) and east.z_range_m == pytest.approx((0.0, 10.0))
        # Wall to wall but for the doorway; each side at least 0.5 m long.
        assert (wx0, ex1) == (pytest.approx(-4.0), pytest.approx(4.0))
        assert wx1 - wx0 >= 0.5 - 1e-9 and ex1 - ex0 >= 0.5 - 1e-9
        doors.append((0.5 * (wy0 + wy1), 0.5 * (wx1 + ex0), ex0 - wx1))
    return doors


def test_doorway_walls_leave_one_offset_doorway_each() -> None:
    room_counts = set()
    for world in _worlds("doorways"):
        assert world.interior_min_enu_m == (-4.0, -11.0, 0.0)
        assert world.interior_max_enu_m == (4.0, 11.0, 10.0)
        doors = _doorways(world)
        assert len(doors) in (1, 2)
        room_counts.add(len(doors) + 1)
        for y_m, x_m, width_m in doors:
            assert 1.2 - 1e-9 <= width_m <= 2.0 + 1e-9
            for z_m in (0.6, ALTITUDE_M, 5.0, 9.4):
                assert world.is_free((x_m, y_m, z_m), 0.5)[0]
            # A passage through the doorway, 0.5 m clear, from 1 m before the wall to 1 m past it.
            assert world.segment_is_free((x_m, y_m - 1.0, ALTITUDE_M), (x_m, y_m + 1.0, ALTITUDE_M), 0.5)
            # Just off the doorway's sides, the wall is solid.
            for dx in (-0.5 * width_m - 0.05, 0.5 * width_m + 0.05):
                assert world.signed_distance((x_m + dx, y_m, ALTITUDE_M))[0] < 0.0
        for (ya, xa, _), (yb, xb, _) in itertools.pairwise(doors):
            assert yb > ya
            assert abs(xa - xb) >= 2.0 - 1e-9
            # Straight on through one doorway meets the next wall.
            assert not world.segment_is_free((xa, ya, ALTITUDE_M), (xa, yb + 1.0, ALTITUDE_M), 0.0)
        others = [o for o in _prisms(world) if not o.name.startswith("cross_wall_")]
        walls = [o for o in _prisms(world) if o.name.startswith("cross_wall_")]
        assert len(others) <= 2 * (len(doors) + 1)
        for i, obstacle in enumerate(others):
            assert _wall_gaps_m(world, obstacle) >= 1.2 - 1e-9
            assert 4.0 <= obstacle.z_range_m[1] <= 8.0
            if isinstance(obstacle, Cylinder):
                assert 0.3 <= obstacle.radius_m <= 0.6
            else:
                assert all(0.3 <= h <= 0.6 for h in obstacle.half_size_m[:2])
            for other in (*walls, *others[i + 1 :]):
                assert footprint_gap_m(obstacle, other) >= 1.2 - 1e-9
    assert room_counts == {2, 3}
