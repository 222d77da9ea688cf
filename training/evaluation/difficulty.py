"""How hard an episode is, from its geometry alone: the shortest collision-free path and what it costs.

An evaluated episode is a layout (`sim_bridge.worlds.World`), a spawn and a goal. Its difficulty here is the
*path ratio* (AvoidBench, FlightBench): the length of the shortest path from the spawn to the goal that keeps
the airframe's bounding radius (`VEHICLE_BOUNDING_RADIUS_M`, ~0.29 m) clear of every surface, over the
straight-line distance. 1.0 means the straight line is flyable; larger means the way round is longer.

The path is searched on a horizontal occupancy slice at the episode's altitude (the mean of the spawn's and
the goal's z; every sampled episode flies level), 0.1 m cells over the interior by default, each cell free
when `World.is_free` says its centre is (one vectorised call for the whole slice). The search is Dijkstra from
the goal (scipy's csgraph) on a 16-connected grid (the 8 neighbours and the 8 knight moves, none cutting a
blocked cell's corner), which gives every cell's distance to the goal in one go, so that the geodesic distance
from where an episode *ended* (`training.evaluation.mission_metrics`) costs no second search. The grid path is
then made any-angle: pulled taut (greedy furthest-visible string pulling, line of sight checked on the slice),
then replaced by the shortest path of a visibility graph over its vertices and the blocked cells' convex
corners near it, where a taut path bends. A flyable straight line so measures its true length, and a detour the
length of its corners, not of the grid's staircase (a wall's end: within 0.04 m of the exact 10.64 m in the
tests). The benchmarks' name "A* length" is kept: A* on this grid finds the grid path Dijkstra does; Dijkstra
from the goal serves every start with one search.

Accuracy: the slice's cells are free by their centres and segments are checked at sample points, so a path may
pass up to about half a cell diagonal (~0.07 m) nearer a surface than the margin; lengths are those of the
slice, within about a cell of the continuous answer. The detour is the shortest around the obstacles the grid
path went round: where two ways round differ by less than the grid's anisotropy (<= 2.7 %), the longer may be
taken.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.ndimage import distance_transform_edt
from scipy.sparse import csr_array
from scipy.sparse.csgraph import dijkstra

from sim_bridge.worlds import VEHICLE_BOUNDING_RADIUS_M, World

FloatArray = npt.NDArray[np.float64]

DIFFICULTY_BIN_EDGES: tuple[float, ...] = (1.0, 1.05, 1.2, 1.5)
"""Lower edges of the difficulty bins on the path ratio; each bin runs to the next edge, the last to infinity.

* ``straight`` [1.0, 1.05): the straight line is flyable or nearly so (a brush past one obstacle).
* ``mild`` [1.05, 1.2): a small detour, one obstacle side-stepped.
* ``detour`` [1.2, 1.5): the way round is clearly longer; flying at the goal does not get there.
* ``hard`` [1.5, inf): the path turns away from the goal (a baffle's far gap, a trap's mouth behind).

A goal that no path reaches (ratio ``inf``) goes to `UNREACHABLE_BIN`.
"""
DIFFICULTY_BINS: tuple[str, ...] = ("straight", "mild", "detour", "hard")
"""Bin names, one per edge of `DIFFICULTY_BIN_EDGES`."""
UNREACHABLE_BIN = "unreachable"
"""The bin of an episode whose goal no collision-free path reaches (or lies in an obstacle)."""

# 16-connectivity: (step, the cells the step's segment crosses besides its ends). A diagonal must not slip
# between two blocked cells that touch at a corner; a knight move crosses the two cells beside its middle.
_STEPS: tuple[tuple[tuple[int, int], tuple[tuple[int, int], ...]], ...] = (
    ((1, 0), ()),
    ((0, 1), ()),
    ((1, 1), ((1, 0), (0, 1))),
    ((1, -1), ((1, 0), (0, -1))),
    ((2, 1), ((1, 0), (1, 1))),
    ((1, 2), ((0, 1), (1, 1))),
    ((2, -1), ((1, 0), (1, -1))),
    ((1, -2), ((0, -1), (1, -1))),
)
_PAD = 2  # the longest step's reach, so that shifted views of the padded mask stay in bounds
_CORNER_REACH_M = 1.5
"""Blocked corners this close to the pulled path are candidate bends of the shortest path."""


@dataclass(frozen=True)
class DifficultySettings:
    """How the occupancy slice is built and searched.

    Attributes:
        resolution_m: cell size of the slice.
        margin_m: clearance a cell centre needs to be free: the airframe's bounding radius by default.
        sample_step_m: spacing of the points checked along a segment (line of sight, the straight line's
            blocked fraction, the path's clearance).
    """

    resolution_m: float = 0.1
    margin_m: float = VEHICLE_BOUNDING_RADIUS_M
    sample_step_m: float = 0.05

    def __post_init__(self) -> None:
        """Validates."""
        if not (self.resolution_m > 0.0 and self.sample_step_m > 0.0 and self.margin_m >= 0.0):
            raise ValueError(
                f"need resolution_m > 0, sample_step_m > 0 and margin_m >= 0, got {self.resolution_m}, "
                f"{self.sample_step_m}, {self.margin_m}"
            )


@dataclass(frozen=True)
class EpisodeDifficulty:
    """An episode's difficulty (a pure function of the world, spawn, goal and settings).

    Attributes:
        straight_line_m: spawn-goal distance (horizontal: both are flown at the slice's altitude).
        astar_length_m: shortest collision-free path length; ``inf`` when no path reaches the goal.
        path_ratio: ``astar_length_m / straight_line_m`` (1.0 for a spawn on the goal); ``inf`` unreachable.
        difficulty_bin: `difficulty_bin` of the ratio.
        line_blocked_fraction: fraction of the straight segment's sample points that are not free (closer
            than the margin to a surface): 0 for a flyable line.
        path_mean_clearance_m: mean distance from the shortest path's sample points to the nearest wall or
            obstacle (floor and ceiling left out: the path is level); NaN when unreachable.
        path_min_clearance_m: the smallest such distance; NaN when unreachable.
    """

    straight_line_m: float
    astar_length_m: float
    path_ratio: float
    difficulty_bin: str
    line_blocked_fraction: float
    path_mean_clearance_m: float
    path_min_clearance_m: float


def difficulty_bin(path_ratio: float) -> str:
    """The bin of a path ratio (`DIFFICULTY_BIN_EDGES`); `UNREACHABLE_BIN` for ``inf``.

    Raises:
        ValueError: a NaN ratio, or one below 1 by more than rounding (no path is shorter than the line).
    """
    if math.isinf(path_ratio):
        return UNREACHABLE_BIN
    if math.isnan(path_ratio) or path_ratio < DIFFICULTY_BIN_EDGES[0] - 1e-9:
        raise ValueError(f"a path ratio is >= 1 or inf, got {path_ratio}")
    index = int(np.searchsorted(DIFFICULTY_BIN_EDGES, path_ratio, side="right")) - 1
    return DIFFICULTY_BINS[max(index, 0)]


@dataclass(frozen=True, eq=False)
class GoalField:
    """Shortest-path distances to one goal from every cell of a world's occupancy slice.

    Built by `goal_field`. Cell (i, j) is centred at ``origin_xy_m + (i + 0.5, j + 0.5) * resolution_m``.

    Attributes:
        goal_enu_m: the goal (3,).
        altitude_m: the slice's height.
        origin_xy_m: lower x, y corner of the slice (the interior's).
        resolution_m: cell size.
        sample_step_m: spacing of line-of-sight samples.
        free: (nx, ny) cells whose centre keeps the margin clear.
        distance_m: (nx, ny) grid path length from each cell to the goal's cell; ``inf`` unreachable (every
            cell when the goal is not free).
        goal_cell: flat index of the goal's cell, or -1 when the goal is not free.
        predecessors: next cell towards the goal of each cell on its shortest grid path (flat indices).
    """

    goal_enu_m: FloatArray
    altitude_m: float
    origin_xy_m: FloatArray
    resolution_m: float
    sample_step_m: float
    free: npt.NDArray[np.bool_]
    distance_m: FloatArray
    goal_cell: int
    predecessors: npt.NDArray[np.int32]
    # Built on first need (`_snapped_cell`, `corners_xy_m`); lists, so that the frozen field can hold them.
    _nearest_free: list[npt.NDArray[np.intp]] = field(default_factory=list, init=False, repr=False)
    _corners: list[FloatArray] = field(default_factory=list, init=False, repr=False)

    @property
    def goal_reachable(self) -> bool:
        """Whether the goal is free (some start can reach it)."""
        return self.goal_cell >= 0

    def _cell_of(self, xy: FloatArray) -> tuple[int, int]:
        ij = np.floor((np.asarray(xy, dtype=np.float64) - self.origin_xy_m) / self.resolution_m).astype(int)
        nx, ny = self.free.shape
        return int(np.clip(ij[0], 0, nx - 1)), int(np.clip(ij[1], 0, ny - 1))

    def _snapped_cell(self, xy: FloatArray) -> tuple[int, int] | None:
        """The cell a start at xy searches from; None when it does not reach the goal.

        Its own cell if free, else the nearest free one (a start closer than the margin to a surface steps out
        of it first). None for a cell in another free region than the goal's, or a goal that is not free.
        """
        i, j = self._cell_of(xy)
        if not self.free[i, j]:
            if not self._nearest_free:
                # Built on first need only: most starts (spawns, ends of flights) lie in a free cell.
                _, indices = distance_transform_edt(~self.free, return_indices=True)
                self._nearest_free.extend(indices)
            ni, nj = self._nearest_free
            i, j = int(ni[i, j]), int(nj[i, j])
        return (i, j) if math.isfinite(self.distance_m[i, j]) else None

    def visible(self, a_xy: FloatArray, b_xy: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Whether each straight segment a -> b[k] crosses only free cells (sampled every sample_step_m).

        Args:
            a_xy: (2,) start.
            b_xy: (K, 2) ends.

        Returns:
            (K,) booleans.
        """
        b = np.asarray(b_xy, dtype=np.float64).reshape(-1, 2)
        a = np.asarray(a_xy, dtype=np.float64).reshape(1, 2)
        longest_m = float(np.max(np.linalg.norm(b - a, axis=1), initial=0.0))
        n = max(2, math.ceil(longest_m / self.sample_step_m) + 1)
        t = np.linspace(0.0, 1.0, n)[None, :, None]
        pts = a[:, None, :] + t * (b - a)[:, None, :]  # (K, n, 2)
        ij = np.floor((pts - self.origin_xy_m) / self.resolution_m).astype(np.intp)
        nx, ny = self.free.shape
        inside = (ij[..., 0] >= 0) & (ij[..., 0] < nx) & (ij[..., 1] >= 0) & (ij[..., 1] < ny)
        ok = np.zeros(inside.shape, dtype=bool)
        ok[inside] = self.free[ij[..., 0][inside], ij[..., 1][inside]]
        return np.all(ok, axis=1)

    def path_xy_m(self, start_enu_m: npt.ArrayLike) -> FloatArray | None:
        """The shortest path from a start to the goal, as (K, 2) vertices; None when unreachable.

        A start off the free cells (the vehicle closer than the margin to a surface, say after a collision)
        first steps straight to the nearest free cell; the path begins at the start.

        Args:
            start_enu_m: (3,) or (2,) start; its z is ignored (the slice is level).
        """
        start = np.asarray(start_enu_m, dtype=np.float64).reshape(-1)[:2]
        cell = self._snapped_cell(start)
        if cell is None:
            return None
        ny = self.free.shape[1]
        node = cell[0] * ny + cell[1]
        nodes = [node]
        while node != self.goal_cell:
            node = int(self.predecessors[node])
            nodes.append(node)
        flat = np.asarray(nodes)
        centres = self.origin_xy_m + (np.column_stack([flat // ny, flat % ny]) + 0.5) * self.resolution_m
        goal = self.goal_enu_m[:2]
        # The exact ends where they lie in their path's end cells; a start or goal off them keeps a straight
        # step to its cell's centre, outside the search.
        start_in = self._cell_of(start) == cell
        goal_in = self._cell_of(goal) == (self.goal_cell // ny, self.goal_cell % ny)
        core = np.vstack([start if start_in else centres[0], centres[1:-1], goal if goal_in else centres[-1]])
        path = self._through_corners(self._pulled(core))
        return np.vstack([*([] if start_in else [start]), path, *([] if goal_in else [goal])])

    def _pulled(self, pts: FloatArray) -> FloatArray:
        """Greedy string pulling: from each kept vertex, on to the furthest later one in sight."""
        kept = [0]
        i = 0
        last = len(pts) - 1
        while i < last:
            seen = np.flatnonzero(self.visible(pts[i], pts[i + 1 :]))
            # The next vertex is a step of the grid path, in sight of this one but for sampling.
            i = i + 1 + int(seen[-1]) if seen.size else i + 1
            kept.append(i)
        return pts[kept]

    def corners_xy_m(self) -> FloatArray:
        """(M, 2) convex corners of the blocked cells (grid vertices with one blocked cell of four).

        Each is nudged a hundredth of a cell into the free diagonal cell, so that a segment ending there is
        sampled in free cells.
        """
        if not self._corners:
            padded = np.pad(self.free, 1)  # outside the slice is blocked
            quadrants = {  # the cells around each grid vertex, and the nudge away from each
                (-1, -1): padded[:-1, :-1],
                (1, -1): padded[1:, :-1],
                (-1, 1): padded[:-1, 1:],
                (1, 1): padded[1:, 1:],
            }
            blocked_count = sum((~q).astype(np.int8) for q in quadrants.values())
            found = []
            for (si, sj), cells in quadrants.items():
                i, j = np.nonzero((blocked_count == 1) & ~cells)
                nudge = -0.01 * np.array([si, sj], dtype=np.float64)
                found.append(self.origin_xy_m + (np.column_stack([i, j]) + nudge) * self.resolution_m)
            self._corners.append(np.vstack(found))
        return self._corners[0]

    def _through_corners(self, pulled: FloatArray) -> FloatArray:
        """The shortest path through the pulled path's vertices and the blocked corners near it.

        The greedy pulled path is in sight of its obstacles but cuts their corners at the wrong places; the
        taut path bends only at convex corners of the blocked cells, so a visibility graph over the corners
        within `_CORNER_REACH_M` of the pulled path (and its vertices, so it is never longer) finds it.
        """
        if len(pulled) <= 2:
            return pulled
        corners = self.corners_xy_m()
        a, b = pulled[:-1], pulled[1:]
        ab = b - a
        rel = corners[:, None, :] - a[None, :, :]
        t = np.clip(np.sum(rel * ab, axis=2) / np.maximum(np.sum(ab * ab, axis=1), 1e-12), 0.0, 1.0)
        gap_m = np.linalg.norm(rel - t[..., None] * ab[None, :, :], axis=2).min(axis=1)
        nodes = np.vstack([pulled[:-1], corners[gap_m <= _CORNER_REACH_M], pulled[-1:]])
        n = len(nodes)
        src, dst = [], []
        for i in range(n - 1):
            seen = np.flatnonzero(self.visible(nodes[i], nodes[i + 1 :])) + i + 1
            src.append(np.full(seen.size, i))
            dst.append(seen)
        s, d = np.concatenate(src), np.concatenate(dst)
        weights = np.full((n, n), np.inf)  # dense: a few hundred nodes at most; inf is no edge
        weights[s, d] = weights[d, s] = np.linalg.norm(nodes[d] - nodes[s], axis=1)
        # The pulled path's own segments are edges whatever the sampling says: the graph always holds it.
        own = np.append(np.arange(len(pulled) - 2), len(pulled) - 2)
        own_to = np.append(np.arange(1, len(pulled) - 1), n - 1)
        weights[own, own_to] = np.minimum(weights[own, own_to], np.linalg.norm(ab, axis=1))
        _, pred = dijkstra(weights, directed=False, indices=0, return_predecessors=True)
        order = [n - 1]
        while order[-1] != 0:
            order.append(int(pred[order[-1]]))
        return nodes[order[::-1]]

    def geodesic_m(self, start_enu_m: npt.ArrayLike) -> float:
        """Length of `path_xy_m` from a start; ``inf`` when the goal is unreachable."""
        path = self.path_xy_m(start_enu_m)
        return math.inf if path is None else polyline_length_m(path)


def polyline_length_m(points: npt.ArrayLike) -> float:
    """Summed length of a polyline's segments (0 for fewer than two points)."""
    p = np.asarray(points, dtype=np.float64)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0


def free_slice(world: World, altitude_m: float, settings: DifficultySettings) -> npt.NDArray[np.bool_]:
    """(nx, ny) cells of the interior at altitude_m whose centre `World.is_free` at the margin."""
    lo = np.asarray(world.interior_min_enu_m[:2])
    hi = np.asarray(world.interior_max_enu_m[:2])
    nx, ny = (int(v) for v in np.ceil((hi - lo) / settings.resolution_m - 1e-9))
    xs = lo[0] + (np.arange(nx) + 0.5) * settings.resolution_m
    ys = lo[1] + (np.arange(ny) + 0.5) * settings.resolution_m
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, altitude_m)])
    return world.is_free(pts, settings.margin_m).reshape(nx, ny)


def _grid_graph(free: npt.NDArray[np.bool_], resolution_m: float) -> csr_array:
    """The 16-connected graph of the free cells (flat indices, edge weights in metres)."""
    nx, ny = free.shape
    padded = np.pad(free, _PAD)

    def shifted(di: int, dj: int) -> npt.NDArray[np.bool_]:
        return padded[_PAD + di : _PAD + di + nx, _PAD + dj : _PAD + dj + ny]

    sources, targets, weights = [], [], []
    for (di, dj), crossed in _STEPS:
        ok = free & shifted(di, dj)
        for ci, cj in crossed:
            ok &= shifted(ci, cj)
        src = np.flatnonzero(ok)
        sources.append(src)
        targets.append(src + di * ny + dj)
        weights.append(np.full(src.size, resolution_m * math.hypot(di, dj)))
    n = nx * ny
    return csr_array(
        (np.concatenate(weights), (np.concatenate(sources), np.concatenate(targets))), shape=(n, n)
    )


def goal_field(
    world: World, goal_enu_m: npt.ArrayLike, altitude_m: float, settings: DifficultySettings
) -> GoalField:
    """Searches a world's occupancy slice at altitude_m from the goal: every cell's distance to it.

    The goal is unreachable (every distance ``inf``) when `World.is_free` says it is not free at the margin.

    Args:
        world: the layout.
        goal_enu_m: (3,) goal.
        altitude_m: height of the slice.
        settings: resolution, margin and sampling.

    Returns:
        The field.
    """
    goal = np.asarray(goal_enu_m, dtype=np.float64).reshape(3)
    free = free_slice(world, altitude_m, settings)
    origin = np.asarray(world.interior_min_enu_m[:2], dtype=np.float64)
    nx, ny = free.shape
    distance = np.full(nx * ny, np.inf)
    predecessors = np.full(nx * ny, -9999, dtype=np.int32)
    goal_cell = -1
    goal_on_slice = np.array([goal[0], goal[1], altitude_m])
    if bool(world.is_free(goal_on_slice, settings.margin_m)[0]) and free.any():
        gi, gj = np.clip(
            np.floor((goal[:2] - origin) / settings.resolution_m).astype(int), 0, [nx - 1, ny - 1]
        )
        if not free[gi, gj]:
            # A free goal whose cell centre is not (it lies within a cell of the margin): the nearest free cell.
            _, (ii, jj) = distance_transform_edt(~free, return_indices=True)
            gi, gj = ii[gi, gj], jj[gi, gj]
        goal_cell = int(gi) * ny + int(gj)
        graph = _grid_graph(free, settings.resolution_m)
        distance, predecessors = dijkstra(graph, directed=False, indices=goal_cell, return_predecessors=True)
    return GoalField(
        goal_enu_m=goal,
        altitude_m=float(altitude_m),
        origin_xy_m=origin,
        resolution_m=settings.resolution_m,
        sample_step_m=settings.sample_step_m,
        free=free,
        distance_m=np.asarray(distance, dtype=np.float64).reshape(nx, ny),
        goal_cell=goal_cell,
        predecessors=np.asarray(predecessors, dtype=np.int32),
    )


def episode_altitude_m(spawn_enu_m: npt.ArrayLike, goal_enu_m: npt.ArrayLike) -> float:
    """The slice's altitude for an episode: the mean of the spawn's and the goal's z."""
    return 0.5 * (float(np.asarray(spawn_enu_m).reshape(3)[2]) + float(np.asarray(goal_enu_m).reshape(3)[2]))


def difficulty_from_field(
    field: GoalField, world: World, spawn_enu_m: npt.ArrayLike, settings: DifficultySettings
) -> EpisodeDifficulty:
    """An episode's difficulty from its goal's field (`goal_field` at `episode_altitude_m`).

    Args:
        field: the goal's field.
        world: the layout the field was built on.
        spawn_enu_m: (3,) spawn.
        settings: the settings the field was built with.
    """
    spawn = np.asarray(spawn_enu_m, dtype=np.float64).reshape(3)
    a = np.array([spawn[0], spawn[1], field.altitude_m])
    b = np.array([field.goal_enu_m[0], field.goal_enu_m[1], field.altitude_m])
    straight_m = float(np.linalg.norm(b - a))
    n = max(2, math.ceil(straight_m / settings.sample_step_m) + 1)
    line = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    blocked = float(np.mean(~world.is_free(line, settings.margin_m)))
    path = field.path_xy_m(spawn)
    if path is None:
        return EpisodeDifficulty(straight_m, math.inf, math.inf, UNREACHABLE_BIN, blocked, math.nan, math.nan)
    length_m = polyline_length_m(path)
    # The pulled path runs from the spawn to the goal, so it is never shorter than the line (up to rounding).
    ratio = max(1.0, length_m / straight_m) if straight_m > 0.0 else 1.0
    clearance = _clearance_along_m(world, path, field.altitude_m, settings.sample_step_m)
    return EpisodeDifficulty(
        straight_line_m=straight_m,
        astar_length_m=length_m,
        path_ratio=ratio,
        difficulty_bin=difficulty_bin(ratio),
        line_blocked_fraction=blocked,
        path_mean_clearance_m=float(clearance.mean()),
        path_min_clearance_m=float(clearance.min()),
    )


def _clearance_along_m(world: World, path_xy: FloatArray, altitude_m: float, step_m: float) -> FloatArray:
    """Distance to the nearest wall or obstacle at points along a level path, no more than step_m apart."""
    segments = []
    for p, q in itertools.pairwise(path_xy):
        k = max(2, math.ceil(float(np.linalg.norm(q - p)) / step_m) + 1)
        segments.append(p + np.linspace(0.0, 1.0, k)[:, None] * (q - p))
    xy = np.vstack(segments) if segments else path_xy
    pts = np.column_stack([xy, np.full(len(xy), altitude_m)])
    return np.minimum(world.wall_distance_m(pts), world.obstacle_distance_m(pts))


def episode_difficulty(
    world: World,
    spawn_enu_m: npt.ArrayLike,
    goal_enu_m: npt.ArrayLike,
    settings: DifficultySettings | None = None,
) -> EpisodeDifficulty:
    """An episode's difficulty: the shortest collision-free path and its ratio to the straight line.

    Args:
        world: the layout.
        spawn_enu_m: (3,) spawn.
        goal_enu_m: (3,) goal.
        settings: slice and search settings (defaults: 0.1 m cells, the airframe's bounding radius).

    Returns:
        The difficulty; ``inf`` length and ratio when no path reaches the goal.
    """
    s = settings or DifficultySettings()
    field = goal_field(world, goal_enu_m, episode_altitude_m(spawn_enu_m, goal_enu_m), s)
    return difficulty_from_field(field, world, spawn_enu_m, s)
