"""Tests for sim_bridge.worlds: geometry, MJCF, determinism, seeds, spawn-goal sampling and layouts.

Expected values come from hand geometry (distances worked out on paper) or from MuJoCo's own ray caster,
never from the code under test.
"""

from __future__ import annotations

import math
from collections import deque

import mujoco
import numpy as np
import pytest

from sim_bridge.worlds import (
    SEED_RANGES,
    WORLD_KINDS,
    Box,
    Cylinder,
    Floor,
    SpawnGoalSamplingError,
    Sphere,
    World,
    enclosure_walls,
    footprint_gap_m,
    make_world,
    seeds_for,
    split_of,
)

# ----------------------------------------------------------------------------------------------- helpers


def _compile(world: World) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{world.mjcf_worldbody()}</worldbody></mujoco>")


def _ray(
    model: mujoco.MjModel, data: mujoco.MjData, origin: tuple[float, ...], direction: tuple[float, ...]
) -> tuple[float, str]:
    geom_id = np.array([-1], dtype=np.int32)
    dist = mujoco.mj_ray(
        model, data, np.asarray(origin, float), np.asarray(direction, float), None, True, -1, geom_id
    )
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(geom_id[0])) if geom_id[0] >= 0 else ""
    return dist, name or ""


def _footprint_boundary_xy(obstacle: Box | Cylinder, spacing_m: float = 0.02) -> np.ndarray:
    """Dense points on a footprint's outline, built here from the primitive's parameters."""
    cx, cy, _ = obstacle.center_enu_m
    if isinstance(obstacle, Cylinder):
        n = math.ceil(2 * math.pi * obstacle.radius_m / spacing_m)
        t = np.linspace(0, 2 * math.pi, n, endpoint=False)
        return np.column_stack([cx + obstacle.radius_m * np.cos(t), cy + obstacle.radius_m * np.sin(t)])
    hx, hy, _ = obstacle.half_size_m
    corners = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    pts = []
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        n = math.ceil(np.linalg.norm(b - a) / spacing_m)
        pts.append(a + np.linspace(0, 1, n, endpoint=False)[:, None] * (b - a))
    local = np.concatenate(pts)
    c, s = math.cos(obstacle.yaw_rad), math.sin(obstacle.yaw_rad)
    return np.column_stack([cx + c * local[:, 0] - s * local[:, 1], cy + s * local[:, 0] + c * local[:, 1]])


def _brute_gap_m(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between two point sets (outline samples), by brute force."""
    return float(np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)))


def _free_cells_connected(world: World, altitude_m: float, margin_m: float, cell_m: float = 0.1) -> bool:
    """Flood-fills the free cells of a horizontal slice and reports whether they form one region."""
    (x0, y0, _), (x1, y1, _) = world.interior_min_enu_m, world.interior_max_enu_m
    xs = np.arange(x0 + cell_m / 2, x1, cell_m)
    ys = np.arange(y0 + cell_m / 2, y1, cell_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, altitude_m)])
    free = world.is_free(pts, margin_m).reshape(gx.shape)
    start = tuple(int(v) for v in np.argwhere(free)[0])
    seen = np.zeros_like(free)
    seen[start] = True
    queue = deque([start])
    while queue:
        i, j = queue.popleft()
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            ni, nj = i + di, j + dj
            if 0 <= ni < free.shape[0] and 0 <= nj < free.shape[1] and free[ni, nj] and not seen[ni, nj]:
                seen[ni, nj] = True
                queue.append((ni, nj))
    return bool(np.array_equal(seen, free))


# ------------------------------------------------------------------------------------ signed distance


def test_box_signed_distance_hand_values() -> None:
    box = Box("b", (1.0, 2.0, 3.0), (1.0, 2.0, 0.5))  # spans x [0, 2], y [0, 4], z [2.5, 3.5]
    pts = [
        (3.0, 2.0, 3.0),  # 1 m east of the x = 2 face
        (1.0, 2.0, 3.0),  # centre: nearest faces are z +- 0.5
        (5.0, 8.0, 3.0),  # off the (2, 4) vertical edge by (3, 4)
        (1.0, 2.0, 5.5),  # 2 m above the top face
        (1.8, 2.0, 3.0),  # inside, 0.2 m from the x = 2 face
    ]
    np.testing.assert_allclose(box.signed_distance(pts), [1.0, -0.5, 5.0, 2.0, -0.2], atol=1e-12)


def test_yawed_box_signed_distance_hand_values() -> None:
    # Yaw 90 deg: the 2 m-long local x axis points along world y.
    box = Box("b", (0.0, 0.0, 0.0), (2.0, 0.5, 1.0), yaw_rad=math.pi / 2)
    # World y = 3 is local x = 3: 1 m past the end face; world x = 3 is 2.5 m past a side face.
    np.testing.assert_allclose(
        box.signed_distance([(0.0, 3.0, 0.0), (3.0, 0.0, 0.0)]), [1.0, 2.5], atol=1e-12
    )
    # Yaw 45 deg, unit square footprint: its corner lies sqrt(0.5) m along world x.
    square = Box("s", (0.0, 0.0, 0.0), (0.5, 0.5, 1.0), yaw_rad=math.pi / 4)
    np.testing.assert_allclose(square.signed_distance([(2.0, 0.0, 0.0)]), [2.0 - math.sqrt(0.5)], atol=1e-12)


def test_cylinder_signed_distance_hand_values() -> None:
    cyl = Cylinder("c", (0.0, 0.0, 4.0), radius_m=1.5, half_height_m=4.0)  # z in [0, 8]
    pts = [
        (2.0, 0.0, 1.0),  # 2 m from the axis, r 1.5
        (0.0, 0.0, 9.0),  # 1 m above the top cap
        (0.0, 0.0, 4.0),  # on the axis, mid-height: 1.5 m to the side
        (2.5, 0.0, 10.0),  # past the rim by (1, 2)
        (0.0, -1.2, 7.9),  # inside, 0.1 m under the top cap
    ]
    np.testing.assert_allclose(cyl.signed_distance(pts), [0.5, 1.0, -1.5, math.sqrt(5.0), -0.1], atol=1e-12)


def test_sphere_and_floor_signed_distance_hand_values() -> None:
    sphere = Sphere("s", (1.0, 1.0, 1.0), 0.5)
    np.testing.assert_allclose(
        sphere.signed_distance([(1.0, 1.0, 3.0), (1.0, 1.0, 1.0), (4.0, 5.0, 1.0)]), [1.5, -0.5, 4.5]
    )
    floor = Floor("floor", 0.0, (0.0, 0.0), (5.0, 5.0))
    np.testing.assert_allclose(floor.signed_distance([(3.0, -2.0, 1.25), (0.0, 0.0, -0.5)]), [1.25, -0.5])


@pytest.mark.parametrize(
    "prim",
    [
        Box("b", (1.0, -2.0, 0.7), (0.6, 0.3, 0.7), yaw_rad=0.4),
        Cylinder("c", (0.5, 0.5, 2.0), 0.8, 2.0),
        Sphere("s", (-1.0, 2.0, 1.5), 0.9),
    ],
)
def test_surface_points_lie_on_the_surface(prim: Box | Cylinder | Sphere) -> None:
    pts = prim.surface_points(0.1)
    assert len(pts) > 50
    np.testing.assert_allclose(prim.signed_distance(pts), 0.0, atol=1e-9)


def test_footprint_gap_hand_values() -> None:
    a = Box("a", (0.0, 0.0, 3.0), (0.5, 0.5, 3.0))
    b = Box("b", (3.0, 0.0, 3.0), (0.5, 0.5, 3.0))
    diamond = Box("d", (3.0, 0.0, 3.0), (0.5, 0.5, 3.0), yaw_rad=math.pi / 4)
    # A plus sign: two long bars crossing; no corner of either lies inside the other.
    bar_x = Box("bx", (0.0, 0.0, 3.0), (2.0, 0.2, 3.0))
    bar_y = Box("by", (0.0, 0.0, 3.0), (2.0, 0.2, 3.0), yaw_rad=math.pi / 2)
    cyl = Cylinder("c", (0.0, 4.0, 4.0), 1.5, 4.0)
    cyl2 = Cylinder("c2", (4.0, 4.0, 3.5), 1.0, 3.5)
    assert footprint_gap_m(a, b) == pytest.approx(2.0)
    assert footprint_gap_m(a, diamond) == pytest.approx(3.0 - math.sqrt(0.5) - 0.5)
    assert footprint_gap_m(bar_x, bar_y) < 0.0
    assert footprint_gap_m(a, cyl) == pytest.approx(4.0 - 0.5 - 1.5)
    assert footprint_gap_m(cyl, cyl2) == pytest.approx(4.0 - 2.5)


# -------------------------------------------------------------------------------------------- MJCF


@pytest.mark.parametrize("kind", sorted(WORLD_KINDS))
def test_every_kind_compiles_with_visible_colliding_uniquely_named_geoms(kind: str) -> None:
    world = make_world(kind, 7)
    model = _compile(world)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(model.ngeom)]
    assert len(set(names)) == len(names) == len(world.obstacle_primitives())
    assert {"floor", "wall_north", "wall_south", "wall_east", "wall_west"} <= set(names)
    assert ("ceiling" in names) == world.has_ceiling
    assert np.all(model.geom_rgba[:, 3] == 1.0)
    # A free body with MuJoCo's defaults (contype = conaffinity = 1) must collide with every geom.
    assert np.all((model.geom_contype & 1) | (model.geom_conaffinity & 1))
    assert model.nlight >= 1
    assert world.default_spawn_enu_m is not None
    assert world.is_free(world.default_spawn_enu_m, 0.3)[0]


@pytest.mark.parametrize("kind", ["room", "corridor"])
def test_mujoco_ray_hits_agree_with_signed_distance(kind: str) -> None:
    """The MJCF and the signed distance describe the same solids: every ray hit lies on a zero of it."""
    world = make_world(kind, 11)
    model = _compile(world)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    rng = np.random.default_rng(0)
    spawns, _ = world.sample_spawn_goals(rng, 40)
    hits = 0
    for origin in spawns:
        for heading in rng.uniform(0, 2 * math.pi, 4):
            pitch = rng.uniform(-0.4, 0.4)
            direction = (
                math.cos(pitch) * math.cos(heading),
                math.cos(pitch) * math.sin(heading),
                math.sin(pitch),
            )
            dist, _ = _ray(model, data, tuple(origin), direction)
            assert dist > 0.0
            hit = origin + dist * np.asarray(direction)
            assert world.signed_distance(hit)[0] == pytest.approx(0.0, abs=1e-6)
            before = origin + np.linspace(0.0, dist - 0.01, 50)[:, None] * np.asarray(direction)
            assert np.all(world.signed_distance(before) > 0.0)
            hits += 1
    assert hits == 160


# ------------------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("kind", sorted(WORLD_KINDS))
def test_same_kind_and_seed_give_identical_worlds(kind: str) -> None:
    a, b = make_world(kind, 1_100_003), make_world(kind, 1_100_003)
    assert a == b
    assert a.mjcf_worldbody() == b.mjcf_worldbody()
    assert a.default_spawn_enu_m == b.default_spawn_enu_m


@pytest.mark.parametrize("kind", ["room", "corridor", "baffles"])
def test_different_seeds_give_different_layouts(kind: str) -> None:
    layouts = {make_world(kind, s).obstacles for s in range(6)}
    assert len(layouts) == 6
    mjcfs = {make_world(kind, s).mjcf_worldbody() for s in range(6)}
    assert len(mjcfs) == 6


@pytest.mark.parametrize("kind", ["empty", "wall_ahead", "pillar"])
def test_fixtures_ignore_the_seed_for_geometry(kind: str) -> None:
    a, b = make_world(kind, 0), make_world(kind, 123_456)
    assert a.mjcf_worldbody() == b.mjcf_worldbody()
    assert a.default_spawn_enu_m == b.default_spawn_enu_m == (0.0, 0.0, 1.5)
    assert (a.seed, b.seed) == (0, 123_456)


def test_unknown_kind_and_bad_seed_are_rejected_clearly() -> None:
    with pytest.raises(ValueError, match="unknown world kind 'cave'") as excinfo:
        make_world("cave", 0)
    for kind in WORLD_KINDS:
        assert kind in str(excinfo.value)
    with pytest.raises(ValueError, match="non-negative"):
        make_world("room", -1)


def test_duplicate_geom_names_are_rejected() -> None:
    lo, hi = (-5.0, -5.0, 0.0), (5.0, 5.0, 4.0)
    twins = (Sphere("twin", (0.0, 0.0, 1.0), 0.5), Sphere("twin", (2.0, 0.0, 1.0), 0.5))
    with pytest.raises(ValueError, match="twin"):
        World("x", 0, lo, hi, enclosure_walls(lo, hi), twins, has_ceiling=False)


# ------------------------------------------------------------------------------------------- seeds


def test_seed_ranges_are_disjoint_and_split_of_inverts_them() -> None:
    names = list(SEED_RANGES)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            ra, rb = SEED_RANGES[a], SEED_RANGES[b]
            assert ra.stop <= rb.start or rb.stop <= ra.start
    assert split_of(0) == "train"
    assert split_of(999_999) == "train"
    assert split_of(1_000_000) == "val"
    assert split_of(1_099_999) == "val"
    assert split_of(1_100_000) == "test"
    with pytest.raises(ValueError):
        split_of(1_200_000)
    with pytest.raises(ValueError):
        split_of(-1)


def test_seeds_for_stays_inside_its_split() -> None:
    assert list(seeds_for("val", 3)) == [1_000_000, 1_000_001, 1_000_002]
    assert list(seeds_for("test", 2, offset=5)) == [1_100_005, 1_100_006]
    assert {split_of(s) for s in seeds_for("train", 10, offset=999_990)} == {"train"}
    with pytest.raises(ValueError):
        seeds_for("train", 11, offset=999_990)
    with pytest.raises(ValueError):
        seeds_for("holdout", 1)


# ----------------------------------------------------------------------------------------- sampler


def _check_pairs(world: World, spawns: np.ndarray, goals: np.ndarray) -> None:
    (x0, y0, _), (x1, y1, _) = world.interior_min_enu_m, world.interior_max_enu_m
    dist = np.linalg.norm(goals - spawns, axis=1)
    assert np.all((dist >= 6.0) & (dist <= 7.0))
    assert np.all(spawns[:, 2] == 1.5)
    assert np.all(goals[:, 2] == 1.5)
    for pts in (spawns, goals):
        # Clearance to the walls' inside faces, from the interior bounds directly.
        to_wall = np.min(np.column_stack([pts[:, 0] - x0, x1 - pts[:, 0], pts[:, 1] - y0, y1 - pts[:, 1]]), 1)
        assert np.all(to_wall >= 1.0 - 1e-9)
        for obstacle in world.obstacles:
            assert np.all(obstacle.signed_distance(pts) >= 0.5 - 1e-9)
    # The 0.4 x 0.4 x 0.11 m vehicle, in any yaw, fits inside its bounding sphere; probe its box corners
    # at several yaws too.
    for yaw in (0.0, math.pi / 8, math.pi / 4):
        c, s = math.cos(yaw), math.sin(yaw)
        for dx, dy, dz in np.array(np.meshgrid([-0.2, 0.2], [-0.2, 0.2], [-0.055, 0.055])).reshape(3, -1).T:
            corners = spawns + np.array([c * dx - s * dy, s * dx + c * dy, dz])
            assert np.all(world.signed_distance(corners) > 0.2)


@pytest.mark.parametrize("kind", ["room", "corridor", "baffles", "pillar", "wall_ahead"])
def test_sampled_spawn_goal_pairs_meet_the_thesis_constraints(kind: str) -> None:
    for seed in range(8):
        world = make_world(kind, seed)
        spawns, goals = world.sample_spawn_goals(np.random.default_rng(seed), 60)
        _check_pairs(world, spawns, goals)
        spawn, goal = world.sample_spawn_goal(np.random.default_rng(seed + 100))
        _check_pairs(world, spawn[None], goal[None])


def test_mission_goals_from_the_previous_goal_meet_the_thesis_constraints() -> None:
    # Thesis 4.5.2: a run starts where the previous goal was; each leg obeys the spawn-goal rules.
    for seed in range(6):
        world = make_world("room", seed)
        _, goal = world.sample_spawn_goal(np.random.default_rng(seed))
        legs = [goal]
        for leg in range(5):
            legs.append(world.sample_next_goal(np.random.default_rng([seed, leg]), legs[-1]))
        starts, ends = np.array(legs[:-1]), np.array(legs[1:])
        _check_pairs(world, starts, ends)
        again = world.sample_next_goal(np.random.default_rng([seed, 0]), legs[0])
        assert np.array_equal(again, legs[1])
    with pytest.raises(SpawnGoalSamplingError):
        make_world("room", 0).sample_next_goal(np.random.default_rng(0), (0.0, 0.0, 1.5), 30.0, 31.0)


def test_sampler_honours_non_default_clearances() -> None:
    world = make_world("room", 3)
    spawns, goals = world.sample_spawn_goals(
        np.random.default_rng(3), 50, goal_obstacle_clearance_m=1.5, goal_wall_clearance_m=2.0
    )
    assert np.all(np.abs(goals[:, 0]) <= 4.0 - 2.0 + 1e-9)
    assert np.all(np.abs(goals[:, 1]) <= 11.0 - 2.0 + 1e-9)
    for obstacle in world.obstacles:
        assert np.all(obstacle.signed_distance(goals) >= 1.5 - 1e-9)
    # Dropping the spawn's wall rule lets spawns come within 1 m of a wall (but never within 0.5 m).
    spawns, _ = world.sample_spawn_goals(np.random.default_rng(4), 400, spawn_wall_clearance_m=0.0)
    to_wall = np.minimum(4.0 - np.abs(spawns[:, 0]), 11.0 - np.abs(spawns[:, 1]))
    assert to_wall.min() >= 0.5 - 1e-9
    assert to_wall.min() < 1.0


def test_sampler_is_a_pure_function_of_the_generator_state() -> None:
    world = make_world("room", 5)
    a = world.sample_spawn_goals(np.random.default_rng(42), 10)
    b = world.sample_spawn_goals(np.random.default_rng(42), 10)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_sampler_fails_clearly_when_impossible() -> None:
    world = make_world("empty", 0)
    # The 20 m room has an 18 m-wide goal area: a 30 m spawn-goal distance cannot fit.
    with pytest.raises(SpawnGoalSamplingError, match="30"):
        world.sample_spawn_goal(
            np.random.default_rng(0), min_distance_m=30.0, max_distance_m=31.0, max_tries=200
        )
    with pytest.raises(ValueError, match="altitude"):
        world.sample_spawn_goal(np.random.default_rng(0), altitude_m=5.8)  # 0.2 m under the 6 m ceiling


# ---------------------------------------------------------------------------------------- layouts


def test_room_geometry_and_passages() -> None:
    for seed in seeds_for("train", 20):
        world = make_world("room", seed)
        assert world.interior_min_enu_m == (-4.0, -11.0, 0.0)
        assert world.interior_max_enu_m == (4.0, 11.0, 10.0)
        assert not world.has_ceiling
        by_name = {o.name: o for o in world.obstacles}
        large, small = by_name["obstacle_cyl_large"], by_name["obstacle_cyl_small"]
        assert isinstance(large, Cylinder) and isinstance(small, Cylinder)
        assert (large.radius_m, large.z_range_m) == (1.5, (0.0, 8.0))
        assert (small.radius_m, small.z_range_m) == (1.0, (0.0, 7.0))
        for name in ("obstacle_cuboid_a", "obstacle_cuboid_b"):
            cuboid = by_name[name]
            assert isinstance(cuboid, Box)
            assert cuboid.half_size_m == (0.5, 0.5, 3.0)
            assert cuboid.z_range_m == (0.0, 6.0)
        prisms = [o for o in world.obstacles if isinstance(o, Box | Cylinder)]
        assert len(prisms) == 4
        outlines = [_footprint_boundary_xy(o) for o in prisms]
        for i in range(4):
            x, y = outlines[i][:, 0], outlines[i][:, 1]
            assert min(x.min() + 4.0, 4.0 - x.max(), y.min() + 11.0, 11.0 - y.max()) >= 1.2
            for j in range(i + 1, 4):
                # Outline samples can only overestimate the true gap, so no tolerance is needed.
                assert _brute_gap_m(outlines[i], outlines[j]) >= 1.2 - 1e-9


def test_room_walls_enclose_the_interior() -> None:
    world = make_world("room", 0)
    by_name = {w.name: w for w in world.walls}
    # 10 m high walls, inside faces exactly on the interior's faces.
    np.testing.assert_allclose(by_name["wall_east"].signed_distance([(4.0, 0.0, 5.0)]), [0.0], atol=1e-12)
    np.testing.assert_allclose(by_name["wall_north"].signed_distance([(0.0, 11.0, 9.99)]), [0.0], atol=1e-12)
    assert all(w.z_range_m == (0.0, 10.0) for w in world.walls)
    # The corners are closed: a point just outside each corner, diagonally, is inside a wall.
    corners = [(sx * 4.05, sy * 11.05, 1.0) for sx in (-1, 1) for sy in (-1, 1)]
    assert np.all(world.signed_distance(corners) < 0.0)


def test_room_most_spawn_goal_lines_are_blocked() -> None:
    fractions = [
        make_world("room", seed).fraction_blocked(np.random.default_rng(seed), 300)
        for seed in seeds_for("test", 8)
    ]
    # Over 150 train seeds the blocked share averages ~0.59 with a minimum of 0.50.
    assert np.mean(fractions) >= 0.55, fractions
    assert min(fractions) >= 0.5, fractions
    # The measure itself: with no obstacles no line is blocked.
    assert make_world("empty", 0).fraction_blocked(np.random.default_rng(0), 100) == 0.0


@pytest.mark.parametrize("kind", ["room", "corridor", "baffles"])
def test_free_space_is_one_connected_region(kind: str) -> None:
    """Passages are wide enough that a vehicle (0.3 m margin) can reach all free space at 1.5 m."""
    for seed in range(2):
        assert _free_cells_connected(make_world(kind, seed), 1.5, 0.3)


def test_baffles_run_from_one_wall_to_a_gap_at_the_other_alternating_sides() -> None:
    for seed in seeds_for("val", 10):
        world = make_world("baffles", seed)
        assert world.interior_min_enu_m == (-4.0, -11.0, 0.0) and not world.has_ceiling
        assert [o.name for o in world.obstacles] == ["baffle_0", "baffle_1", "baffle_2"]
        gap_sides = []
        for baffle, centre_y_m in zip(world.obstacles, (-5.5, 0.0, 5.5), strict=True):
            assert isinstance(baffle, Box) and baffle.yaw_rad == 0.0
            x, y, _ = baffle.center_enu_m
            hx, hy, hz = baffle.half_size_m
            assert abs(y - centre_y_m) <= 0.75 and hy == pytest.approx(0.15) and 2 * hz == pytest.approx(6.0)
            west_gap, east_gap = (x - hx) + 4.0, 4.0 - (x + hx)
            # Flush with one side wall, a passage of 1.8-2.6 m at the other.
            assert min(west_gap, east_gap) == pytest.approx(0.0, abs=1e-9)
            assert 1.8 <= max(west_gap, east_gap) <= 2.6
            gap_sides.append(1 if east_gap > west_gap else -1)
        assert gap_sides[0] == -gap_sides[1] == gap_sides[2]
        # Most spawn-goal lines meet a baffle: more than in the room, whose obstacles are round or small.
        assert world.fraction_blocked(np.random.default_rng(seed), 200) >= 0.7


def test_corridor_geometry_and_gaps() -> None:
    for seed in range(3):
        world = make_world("corridor", seed)
        assert world.interior_min_enu_m == (-4.0, 0.0, 0.0)
        assert world.interior_max_enu_m == (4.0, 100.0, 6.0)
        assert world.has_ceiling
        assert 30 <= len(world.obstacles) <= 40
        kinds = {type(o) for o in world.obstacles}
        assert kinds == {Box, Cylinder, Sphere}
        surfaces = [o.surface_points(0.05) for o in world.obstacles]
        for i, a in enumerate(world.obstacles):
            # Inside the corridor and at least 1.2 m from the side and end walls.
            pts = surfaces[i]
            assert pts[:, 2].min() >= -1e-9 and pts[:, 2].max() <= 6.0 + 1e-9
            assert pts[:, 0].min() >= -4.0 + 1.2 - 1e-9 and pts[:, 0].max() <= 4.0 - 1.2 + 1e-9
            assert pts[:, 1].min() >= 1.2 - 1e-9 and pts[:, 1].max() <= 100.0 - 1.2 + 1e-9
            if isinstance(a, Box):
                assert a.half_size_m[0] == a.half_size_m[1] == a.half_size_m[2]  # a cube
                assert a.z_range_m[0] == pytest.approx(0.0)  # resting on the floor
            for j in range(i + 1, len(world.obstacles)):
                b = world.obstacles[j]
                if (
                    math.dist(a.center_enu_m, b.center_enu_m)
                    > a.bounding_radius_m + b.bounding_radius_m + 1.3
                ):
                    continue
                gap_m = min(b.signed_distance(surfaces[i]).min(), a.signed_distance(surfaces[j]).min())
                assert gap_m >= 1.2 - 0.05, (a.name, b.name, gap_m)


# ---------------------------------------------------------------------------------------- fixtures


def test_fixture_rays_from_the_spawn_hit_at_the_documented_distances() -> None:
    expected = {"empty": ("wall_north", 10.0), "wall_ahead": ("wall_ahead", 3.0), "pillar": ("pillar", 3.5)}
    for kind, (geom, distance_m) in expected.items():
        world = make_world(kind, 0)
        model = _compile(world)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        dist, name = _ray(model, data, world.default_spawn_enu_m, (0.0, 1.0, 0.0))
        assert name == geom
        assert dist == pytest.approx(distance_m, abs=1e-9)
        # Straight down meets the floor 1.5 m below, straight up the 6 m ceiling 4.5 m above.
        assert _ray(model, data, world.default_spawn_enu_m, (0.0, 0.0, -1.0)) == pytest.approx((1.5, "floor"))
        assert _ray(model, data, world.default_spawn_enu_m, (0.0, 0.0, 1.0)) == pytest.approx(
            (4.5, "ceiling")
        )
        assert world.obstacle_distance_m(world.default_spawn_enu_m)[0] == pytest.approx(
            math.inf if kind == "empty" else distance_m
        )


def test_free_space_queries_in_wall_ahead() -> None:
    world = make_world("wall_ahead", 0)
    spawn = np.array(world.default_spawn_enu_m)
    # 1.5 m above the floor, 3 m short of the wall: the floor is nearest.
    assert world.signed_distance(spawn)[0] == pytest.approx(1.5)
    assert world.signed_distance([(0.0, 2.5, 3.0)])[0] == pytest.approx(0.5)
    assert world.signed_distance([(0.0, 3.1, 3.0)])[0] == pytest.approx(-0.1)  # inside the 0.2 m slab
    assert world.segment_is_free(spawn, (0.0, 2.0, 1.5), margin_m=0.5)
    assert not world.segment_is_free(spawn, (0.0, 2.0, 1.5), margin_m=1.1)  # ends 1.0 m from the wall
    assert not world.segment_is_free(spawn, (0.0, 5.0, 1.5), margin_m=0.1)  # through the wall
    assert not world.segment_is_free(spawn, (0.0, -2.0, 0.2), margin_m=0.3)  # dips to 0.2 m above the floor
    assert world.is_free([(0.0, 0.0, 1.5), (0.0, 0.0, 5.9), (12.0, 0.0, 1.5)], 0.3).tolist() == [
        True,
        False,
        False,
    ]
    blocked = world.fraction_blocked(np.random.default_rng(1), 200)
    # Spawn and goal on opposite sides of y = 3 are blocked; the share must lie strictly between 0 and 1.
    assert 0.0 < blocked < 1.0
