"""The `World`: an axis-aligned walled interior, its obstacles, and the queries built on their geometry.

Frame: ENU, metres, z = 0 is the floor. The flyable interior is the box between ``interior_min_enu_m`` and
``interior_max_enu_m`` (the inside faces of the walls, the floor and, where there is one, the ceiling).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from sim_bridge.worlds.primitives import Box, FloatArray, Floor, Primitive, Solid, Vec3

WALL_THICKNESS_M = 0.2
"""Thickness of walls and ceilings; they sit wholly outside the interior."""

VEHICLE_SIZE_M: Vec3 = (0.4, 0.4, 0.11)
"""Bounding box of the vehicle (x, y, z) the spawn margin is sized for."""

VEHICLE_BOUNDING_RADIUS_M = 0.5 * math.sqrt(sum(v * v for v in VEHICLE_SIZE_M))
"""Radius of the sphere around the vehicle centre that contains it, whatever its attitude (~0.29 m)."""

VEHICLE_HALF_WIDTH_M = 0.5 * VEHICLE_SIZE_M[0]
"""Half the vehicle's width: a straight flight sweeps this far either side of its line."""

DEFAULT_ALTITUDE_M = 1.5
DEFAULT_SPAWN_CLEARANCE_M = 0.5
"""Spawn clearance from every surface: the bounding radius plus ~0.2 m for hover drift after spawning."""

_WALL_RGBA = (0.7, 0.7, 0.68, 1.0)


class SpawnGoalSamplingError(RuntimeError):
    """No spawn-goal pair satisfying the constraints was found within the allowed number of tries."""


def _points(points_enu_m: npt.ArrayLike) -> FloatArray:
    pts = np.asarray(points_enu_m, dtype=np.float64)
    if pts.ndim == 1:
        pts = pts.reshape(1, 3)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    return pts


def enclosure_walls(
    interior_min_enu_m: Vec3, interior_max_enu_m: Vec3, thickness_m: float = WALL_THICKNESS_M
) -> tuple[Box, Box, Box, Box]:
    """Returns four walls whose inside faces are the interior's side faces, as tall as the interior.

    West and east walls run past the corners by one thickness so that the enclosure has no seam a ray
    could slip through.

    Args:
        interior_min_enu_m: Lower corner of the interior (z must be 0, the floor).
        interior_max_enu_m: Upper corner of the interior; its z is the wall height.
        thickness_m: Wall thickness.

    Returns:
        (wall_west, wall_east, wall_south, wall_north).
    """
    (x0, y0, z0), (x1, y1, z1) = interior_min_enu_m, interior_max_enu_m
    t = thickness_m
    cx, cy, cz = 0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.5 * (z0 + z1)
    hx, hy, hz = 0.5 * (x1 - x0), 0.5 * (y1 - y0), 0.5 * (z1 - z0)
    return (
        Box("wall_west", (x0 - 0.5 * t, cy, cz), (0.5 * t, hy + t, hz), rgba=_WALL_RGBA),
        Box("wall_east", (x1 + 0.5 * t, cy, cz), (0.5 * t, hy + t, hz), rgba=_WALL_RGBA),
        Box("wall_south", (cx, y0 - 0.5 * t, cz), (hx, 0.5 * t, hz), rgba=_WALL_RGBA),
        Box("wall_north", (cx, y1 + 0.5 * t, cz), (hx, 0.5 * t, hz), rgba=_WALL_RGBA),
    )


@dataclass(frozen=True)
class World:
    """A flyable world; a pure function of (kind, seed) when built by `make_world`.

    Attributes:
        kind: Registry name of the layout ("room", "corridor", ...).
        seed: Seed it was built from (fixtures keep it but ignore it for geometry).
        interior_min_enu_m: Lower corner of the flyable box (z = 0, the floor).
        interior_max_enu_m: Upper corner of the flyable box (z = wall height, or the ceiling's underside).
        walls: Side walls, outside the interior.
        obstacles: Obstacles inside the interior.
        has_ceiling: Whether a ceiling closes the top at ``interior_max_enu_m[2]``.
        default_spawn_enu_m: Where a vehicle starts when nothing else is asked for.
        spawn_goal_regions_xy_m: layouts that pose one task (a trap between spawn and goal) draw episodes
            from two rectangles, ((x_lo, y_lo, x_hi, y_hi) of the spawns, the same of the goals), instead of
            the thesis's distance-and-heading rule; None: that rule.
    """

    kind: str
    seed: int
    interior_min_enu_m: Vec3
    interior_max_enu_m: Vec3
    walls: tuple[Box, ...]
    obstacles: tuple[Solid, ...]
    has_ceiling: bool
    default_spawn_enu_m: Vec3 = (0.0, 0.0, DEFAULT_ALTITUDE_M)
    spawn_goal_regions_xy_m: (
        tuple[tuple[float, float, float, float], tuple[float, float, float, float]] | None
    ) = None

    def __post_init__(self) -> None:
        lo = tuple(float(v) for v in self.interior_min_enu_m)
        hi = tuple(float(v) for v in self.interior_max_enu_m)
        object.__setattr__(self, "interior_min_enu_m", lo)
        object.__setattr__(self, "interior_max_enu_m", hi)
        object.__setattr__(self, "default_spawn_enu_m", tuple(float(v) for v in self.default_spawn_enu_m))
        if lo[2] != 0.0:
            raise ValueError(f"the floor is at z = 0; interior_min_enu_m z is {lo[2]}")
        if not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise ValueError(f"interior_min_enu_m {lo} must be below interior_max_enu_m {hi} on every axis")
        names = self.geom_names()
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"geom names must be unique, duplicated: {duplicates}")

    # ----------------------------------------------------------------------------------------- geometry

    @property
    def floor(self) -> Floor:
        """The floor plane (z = 0), drawn large enough to cover the walls."""
        (x0, y0, _), (x1, y1, _) = self.interior_min_enu_m, self.interior_max_enu_m
        margin_m = 2.0 * WALL_THICKNESS_M
        return Floor(
            "floor",
            0.0,
            (0.5 * (x0 + x1), 0.5 * (y0 + y1)),
            (0.5 * (x1 - x0) + margin_m, 0.5 * (y1 - y0) + margin_m),
        )

    @property
    def ceiling(self) -> Box | None:
        """The ceiling slab (covering the walls' tops too), or None for an open-topped world."""
        if not self.has_ceiling:
            return None
        (x0, y0, _), (x1, y1, z1) = self.interior_min_enu_m, self.interior_max_enu_m
        t = WALL_THICKNESS_M
        return Box(
            "ceiling",
            (0.5 * (x0 + x1), 0.5 * (y0 + y1), z1 + 0.5 * t),
            (0.5 * (x1 - x0) + t, 0.5 * (y1 - y0) + t, 0.5 * t),
            rgba=_WALL_RGBA,
        )

    def obstacle_primitives(self) -> tuple[Primitive, ...]:
        """Returns every surface a vehicle can hit: floor, walls, ceiling (if any) and obstacles."""
        ceiling = self.ceiling
        enclosure: tuple[Primitive, ...] = (self.floor, *self.walls)
        if ceiling is not None:
            enclosure = (*enclosure, ceiling)
        return (*enclosure, *self.obstacles)

    def geom_names(self) -> list[str]:
        """Returns the MuJoCo geom names in MJCF order."""
        return [p.name for p in self.obstacle_primitives()]

    def mjcf_worldbody(self) -> str:
        """Returns the contents of a ``<worldbody>``: a light, the floor, walls, ceiling and obstacles."""
        (x0, y0, _), (x1, y1, z1) = self.interior_min_enu_m, self.interior_max_enu_m
        light = (
            f'<light name="world_light" pos="{0.5 * (x0 + x1):.6g} {0.5 * (y0 + y1):.6g} {z1 + 5.0:.6g}" '
            'dir="0 0 -1" directional="true"/>'
        )
        return "\n".join([light, *(p.mjcf() for p in self.obstacle_primitives())])

    # ------------------------------------------------------------------------------------------ queries

    def signed_distance(self, points_enu_m: npt.ArrayLike) -> FloatArray:
        """Returns the distance (m) from each point to the nearest surface, negative inside any solid.

        Args:
            points_enu_m: (N, 3) or (3,) points, world frame.

        Returns:
            (N,) distances: the minimum over floor, walls, ceiling and obstacles.
        """
        pts = _points(points_enu_m)
        return np.min(np.stack([p.signed_distance(pts) for p in self.obstacle_primitives()]), axis=0)

    def wall_distance_m(self, points_enu_m: npt.ArrayLike) -> FloatArray:
        """Returns the signed distance (m) to the side walls only."""
        pts = _points(points_enu_m)
        return np.min(np.stack([w.signed_distance(pts) for w in self.walls]), axis=0)

    def obstacle_distance_m(self, points_enu_m: npt.ArrayLike) -> FloatArray:
        """Returns the signed distance (m) to the obstacles only (+inf everywhere when there are none)."""
        pts = _points(points_enu_m)
        if not self.obstacles:
            return np.full(len(pts), np.inf)
        return np.min(np.stack([o.signed_distance(pts) for o in self.obstacles]), axis=0)

    def in_interior(self, points_enu_m: npt.ArrayLike, margin_m: float = 0.0) -> npt.NDArray[np.bool_]:
        """Returns whether each point lies in the interior box shrunk by margin_m on every face."""
        pts = _points(points_enu_m)
        lo = np.asarray(self.interior_min_enu_m) + margin_m
        hi = np.asarray(self.interior_max_enu_m) - margin_m
        return np.all((pts >= lo) & (pts <= hi), axis=1)

    def is_free(self, points_enu_m: npt.ArrayLike, margin_m: float) -> npt.NDArray[np.bool_]:
        """Returns whether each point is flyable with margin_m of clearance.

        A point is free when it is inside the interior box (shrunk by margin_m, which also bounds an
        open-topped world at its wall height) and at least margin_m from every surface.

        Args:
            points_enu_m: (N, 3) or (3,) points, world frame.
            margin_m: Required clearance.

        Returns:
            (N,) booleans.
        """
        pts = _points(points_enu_m)
        return self.in_interior(pts, margin_m) & (self.signed_distance(pts) >= margin_m)

    @staticmethod
    def _segment_points(a_enu_m: npt.ArrayLike, b_enu_m: npt.ArrayLike, step_m: float) -> FloatArray:
        if step_m <= 0.0:
            raise ValueError(f"step_m must be positive, got {step_m}")
        a = np.asarray(a_enu_m, dtype=np.float64).reshape(3)
        b = np.asarray(b_enu_m, dtype=np.float64).reshape(3)
        n = max(2, math.ceil(float(np.linalg.norm(b - a)) / step_m) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        return a + t * (b - a)

    def segment_is_free(
        self, a_enu_m: npt.ArrayLike, b_enu_m: npt.ArrayLike, margin_m: float, step_m: float = 0.05
    ) -> bool:
        """Returns whether the straight segment a -> b keeps margin_m clear of everything.

        Checks points no more than step_m apart. Signed distance is 1-Lipschitz, so a True answer
        guarantees at least ``margin_m - step_m / 2`` of clearance everywhere on the segment.

        Args:
            a_enu_m: Segment start, world frame.
            b_enu_m: Segment end, world frame.
            margin_m: Required clearance.
            step_m: Largest spacing between checked points.

        Returns:
            True when every checked point is free.
        """
        return bool(np.all(self.is_free(self._segment_points(a_enu_m, b_enu_m, step_m), margin_m)))

    def segment_blocked_by_obstacle(
        self,
        a_enu_m: npt.ArrayLike,
        b_enu_m: npt.ArrayLike,
        margin_m: float = VEHICLE_HALF_WIDTH_M,
        step_m: float = 0.05,
    ) -> bool:
        """Returns whether an obstacle (walls excluded) comes within margin_m of the segment a -> b."""
        pts = self._segment_points(a_enu_m, b_enu_m, step_m)
        return bool(np.any(self.obstacle_distance_m(pts) < margin_m))

    # ------------------------------------------------------------------------------- spawn and goal

    def sample_spawn_goal(
        self,
        rng: np.random.Generator,
        altitude_m: float = DEFAULT_ALTITUDE_M,
        min_distance_m: float = 6.0,
        max_distance_m: float = 7.0,
        goal_wall_clearance_m: float = 1.0,
        goal_obstacle_clearance_m: float = 0.5,
        spawn_clearance_m: float = DEFAULT_SPAWN_CLEARANCE_M,
        spawn_wall_clearance_m: float = 1.0,
        max_tries: int = 5000,
    ) -> tuple[FloatArray, FloatArray]:
        """Samples one spawn and goal the way thesis 4.5.2 describes, by rejection.

        Where the layout has ``spawn_goal_regions_xy_m``, the spawn and the goal are instead uniform over
        their rectangles (the distance rule does not apply; every clearance rule does). Otherwise the spawn is
        uniform over the interior at ``altitude_m``, ``spawn_clearance_m`` from every surface
        (the vehicle, 0.4 x 0.4 x 0.11 m, fits with room to drift) and ``spawn_wall_clearance_m`` from the
        side walls: in the thesis's evaluation a run starts where the previous goal was, so spawns obey
        the goal's wall rule by default (pass ``spawn_wall_clearance_m=0`` to drop it). The goal lies at a
        uniform heading and a uniform distance in [min_distance_m, max_distance_m] from the spawn, at the
        same altitude, ``goal_wall_clearance_m`` from the side walls, ``goal_obstacle_clearance_m`` from the
        obstacles and ``spawn_clearance_m`` from floor and ceiling. The altitude is not checked against
        obstacle tops: the default 1.5 m is below every room obstacle's top (6-8 m), while a corridor may
        have low obstacles a vehicle flies over.

        Args:
            rng: Random source; the result is a pure function of its state.
            altitude_m: Flying altitude of both points (m above the floor).
            min_distance_m: Smallest spawn-goal distance.
            max_distance_m: Largest spawn-goal distance.
            goal_wall_clearance_m: Goal clearance from the side walls.
            goal_obstacle_clearance_m: Goal clearance from the obstacles.
            spawn_clearance_m: Spawn clearance from every surface; goal clearance from floor/ceiling.
            spawn_wall_clearance_m: Spawn clearance from the side walls.
            max_tries: Spawn-goal candidates to try before giving up.

        Returns:
            (spawn_enu_m, goal_enu_m), each of shape (3,).

        Raises:
            ValueError: If the arguments are inconsistent (altitude outside the interior, bad distances).
            SpawnGoalSamplingError: If no valid pair was found within max_tries.
        """
        spawns, goals = self.sample_spawn_goals(
            rng,
            1,
            altitude_m=altitude_m,
            min_distance_m=min_distance_m,
            max_distance_m=max_distance_m,
            goal_wall_clearance_m=goal_wall_clearance_m,
            goal_obstacle_clearance_m=goal_obstacle_clearance_m,
            spawn_clearance_m=spawn_clearance_m,
            spawn_wall_clearance_m=spawn_wall_clearance_m,
            max_tries=max_tries,
        )
        return spawns[0], goals[0]

    def sample_spawn_goals(
        self,
        rng: np.random.Generator,
        n: int,
        altitude_m: float = DEFAULT_ALTITUDE_M,
        min_distance_m: float = 6.0,
        max_distance_m: float = 7.0,
        goal_wall_clearance_m: float = 1.0,
        goal_obstacle_clearance_m: float = 0.5,
        spawn_clearance_m: float = DEFAULT_SPAWN_CLEARANCE_M,
        spawn_wall_clearance_m: float = 1.0,
        max_tries: int = 5000,
    ) -> tuple[FloatArray, FloatArray]:
        """Samples n independent spawn-goal pairs under the constraints of `sample_spawn_goal`.

        Candidates are drawn and checked in vectorised batches; accepted pairs keep their draw order, so
        the result is a pure function of the generator's state.

        Args:
            rng: Random source.
            n: Number of pairs.
            altitude_m: See `sample_spawn_goal`.
            min_distance_m: See `sample_spawn_goal`.
            max_distance_m: See `sample_spawn_goal`.
            goal_wall_clearance_m: See `sample_spawn_goal`.
            goal_obstacle_clearance_m: See `sample_spawn_goal`.
            spawn_clearance_m: See `sample_spawn_goal`.
            spawn_wall_clearance_m: See `sample_spawn_goal`.
            max_tries: Candidates allowed per requested pair.

        Returns:
            (spawns_enu_m, goals_enu_m), each of shape (n, 3).

        Raises:
            ValueError: If the arguments are inconsistent.
            SpawnGoalSamplingError: If fewer than n pairs were found within n * max_tries candidates.
        """
        if n <= 0:
            raise ValueError(f"n must be positive, got {n}")
        if not 0.0 < min_distance_m <= max_distance_m:
            raise ValueError(
                f"need 0 < min_distance_m <= max_distance_m, got {min_distance_m}, {max_distance_m}"
            )
        z_lo = self.interior_min_enu_m[2] + spawn_clearance_m
        z_hi = self.interior_max_enu_m[2] - spawn_clearance_m
        if not z_lo <= altitude_m <= z_hi:
            raise ValueError(
                f"altitude_m {altitude_m} is outside [{z_lo}, {z_hi}], the interior of {self.kind!r} "
                f"shrunk by spawn_clearance_m {spawn_clearance_m}"
            )
        # The walls' inside faces are the interior's side faces, so drawing spawns from the interior shrunk
        # by the wall clearance enforces it exactly.
        xy_margin_m = max(spawn_clearance_m, spawn_wall_clearance_m)
        lo = np.asarray(self.interior_min_enu_m[:2]) + xy_margin_m
        hi = np.asarray(self.interior_max_enu_m[:2]) - xy_margin_m
        if np.any(lo > hi):
            raise ValueError(
                f"spawn clearance {xy_margin_m} m from the walls leaves no room in {self.kind!r}"
            )
        goal_box: tuple[FloatArray, FloatArray] | None = None
        if self.spawn_goal_regions_xy_m is not None:
            (sx0, sy0, sx1, sy1), (gx0, gy0, gx1, gy1) = self.spawn_goal_regions_xy_m
            lo, hi = np.maximum(lo, (sx0, sy0)), np.minimum(hi, (sx1, sy1))
            goal_box = (np.array([gx0, gy0]), np.array([gx1, gy1]))
            if np.any(lo > hi) or np.any(goal_box[0] > goal_box[1]):
                raise ValueError(f"the spawn or goal region of {self.kind!r} (seed {self.seed}) is empty")
        budget = n * max_tries
        batch = min(budget, max(64, 4 * n))
        spawns: list[FloatArray] = []
        goals: list[FloatArray] = []
        accepted = 0
        while budget > 0 and accepted < n:
            k = min(batch, budget)
            budget -= k
            spawn = np.column_stack([rng.uniform(lo, hi, size=(k, 2)), np.full(k, altitude_m)])
            if goal_box is None:
                distance_m = rng.uniform(min_distance_m, max_distance_m, size=k)
                heading_rad = rng.uniform(0.0, 2.0 * math.pi, size=k)
                goal = spawn + distance_m[:, None] * np.column_stack(
                    [np.cos(heading_rad), np.sin(heading_rad), np.zeros(k)]
                )
            else:
                goal = np.column_stack([rng.uniform(*goal_box, size=(k, 2)), np.full(k, altitude_m)])
            ok = self.is_free(spawn, spawn_clearance_m) & self._goal_ok(
                goal, spawn_clearance_m, goal_wall_clearance_m, goal_obstacle_clearance_m
            )
            take = np.flatnonzero(ok)[: n - accepted]
            spawns.append(spawn[take])
            goals.append(goal[take])
            accepted += len(take)
        if accepted < n:
            raise SpawnGoalSamplingError(
                f"only {accepted} of {n} spawn-goal pairs found in world {self.kind!r} (seed {self.seed}) "
                f"after {n * max_tries} candidates: distance {min_distance_m}-{max_distance_m} m at "
                f"altitude {altitude_m} m, goal >= {goal_wall_clearance_m} m from walls and >= "
                f"{goal_obstacle_clearance_m} m from obstacles, spawn >= {spawn_clearance_m} m from "
                f"everything; interior {self.interior_min_enu_m} .. {self.interior_max_enu_m}"
            )
        return np.concatenate(spawns), np.concatenate(goals)

    def _goal_ok(
        self, goal: FloatArray, clearance_m: float, wall_clearance_m: float, obstacle_clearance_m: float
    ) -> npt.NDArray[np.bool_]:
        return (
            self.is_free(goal, clearance_m)
            & (self.wall_distance_m(goal) >= wall_clearance_m)
            & (self.obstacle_distance_m(goal) >= obstacle_clearance_m)
        )

    def sample_next_goal(
        self,
        rng: np.random.Generator,
        start_enu_m: npt.ArrayLike,
        min_distance_m: float = 6.0,
        max_distance_m: float = 7.0,
        goal_wall_clearance_m: float = 1.0,
        goal_obstacle_clearance_m: float = 0.5,
        spawn_clearance_m: float = DEFAULT_SPAWN_CLEARANCE_M,
        max_tries: int = 5000,
    ) -> FloatArray:
        """Samples the next goal of a mission from where the last one was, by the rules of `sample_spawn_goal`.

        Thesis 4.5.2: a run starts where the previous goal was; the goal lies at a uniform heading and
        distance from it, at its altitude, with the same wall and obstacle clearances.

        Raises:
            SpawnGoalSamplingError: If no valid goal was found within max_tries.
        """
        start = np.asarray(start_enu_m, dtype=np.float64).reshape(3)
        distance_m = rng.uniform(min_distance_m, max_distance_m, size=max_tries)
        heading_rad = rng.uniform(0.0, 2.0 * math.pi, size=max_tries)
        goal = start + distance_m[:, None] * np.column_stack(
            [np.cos(heading_rad), np.sin(heading_rad), np.zeros(max_tries)]
        )
        ok = np.flatnonzero(
            self._goal_ok(goal, spawn_clearance_m, goal_wall_clearance_m, goal_obstacle_clearance_m)
        )
        if ok.size == 0:
            raise SpawnGoalSamplingError(
                f"no goal {min_distance_m}-{max_distance_m} m from {start.tolist()} in world {self.kind!r} "
                f"(seed {self.seed}) after {max_tries} candidates"
            )
        return np.asarray(goal[ok[0]])

    def fraction_blocked(
        self,
        rng: np.random.Generator,
        n: int,
        margin_m: float = VEHICLE_HALF_WIDTH_M,
        altitude_m: float = DEFAULT_ALTITUDE_M,
        step_m: float = 0.05,
    ) -> float:
        """Returns the fraction of n sampled spawn-goal lines that an obstacle blocks.

        A line is blocked when an obstacle (walls excluded) comes within margin_m of it; by default the
        vehicle's half width, so a straight flight would clip it. Thesis 4.5.2 asks that most such lines
        be blocked.

        Args:
            rng: Random source for `sample_spawn_goals` (default constraints).
            n: Number of spawn-goal pairs.
            margin_m: Clearance below which a line counts as blocked.
            altitude_m: Altitude of the sampled pairs.
            step_m: Largest spacing of the points checked along each line.

        Returns:
            Blocked fraction in [0, 1].
        """
        spawns, goals = self.sample_spawn_goals(rng, n, altitude_m=altitude_m)
        lengths_m = np.linalg.norm(goals - spawns, axis=1)
        k = max(2, math.ceil(float(lengths_m.max()) / step_m) + 1)
        t = np.linspace(0.0, 1.0, k)[None, :, None]
        pts = spawns[:, None, :] + t * (goals - spawns)[:, None, :]
        clearance_m = self.obstacle_distance_m(pts.reshape(-1, 3)).reshape(n, k).min(axis=1)
        return float(np.mean(clearance_m < margin_m))
