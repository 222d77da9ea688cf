"""The Rapidly-exploring Random Graph (thesis algorithm 4, Karaman & Frazzoli) on a World's true geometry.

The expert is privileged (thesis 4.4.4): it plans on the exact signed distance of the world's primitives, not
on what the LiDAR saw.

Clearance model (thesis 4.6.1, figure 4.9). The thesis's ``size`` [0.4, 0.4, 0.2] m is the distance a graph
node (the vehicle's centre) must keep from every surface, per axis, and ``size_extension`` [0.3, 0.3, 0.0] m is
added on the first try: 0.4 m from the centre leaves 0.2 m beside a 0.4 m-wide vehicle, as the thesis says.
The world offers an exact *Euclidean* signed distance, so the per-axis box is replaced by the conservative
sphere around it: the required clearance is the largest component, 0.7 m on the first try and 0.4 m on the
retries. Horizontally (where every room and corridor obstacle is met) this is exactly the thesis's margin;
vertically it is stricter (0.7 / 0.4 m from floor and ceiling instead of 0.2 m), which costs nothing at the
1.5 m flight altitude of the evaluation rooms, and only forbids squeezing over low corridor obstacles.

Retries (thesis 4.6.1). Attempt 1 uses ``size + size_extension``; attempts 2 .. ``max_attempts`` (7) use
``size`` alone, each with fresh samples from the same generator. The first ``padded_attempts`` (2) sample a box
around start and goal (below); the later ones sample the whole interior, where a detour may lead that the box
does not hold. After the last attempt the result says so (``success`` False and a ``reason``); it never raises
for an unreachable goal.

Terminals. A vehicle that has drifted closer to something than the margin is not stuck: edges out of the
start may begin at its current clearance (less 1 cm) as long as the required clearance grows back to the
margin at half a metre per metre travelled (``terminal_recovery_rate``), i.e. the edge must lead away from
the surface. The goal gets the same allowance, so a goal 0.5 m from an obstacle (allowed by thesis 4.5.2) is
reachable at the 0.7 m margin's first try.

Graph growth. Each iteration draws a free sample (``goal_bias`` of the time the goal itself, until it is in
the graph), steers from the nearest vertex at most ``steer_m`` (eta), and, if that edge is free, adds the new
vertex with edges to every vertex within ``r = min(gamma (log n / n)^(1/3), eta)`` whose edge is free
(eq. 4.24, with gamma a factor above gamma* of eq. 4.25, the free volume estimated from the sample acceptance
rate). The goal joins the graph when a new vertex can see it within eta. Growth stops once the goal is in the
graph and at least ``min_samples`` samples were drawn (the extra samples buy path quality: RRG's asymptotic
optimality), or after ``max_samples``. Every vertex is connected to the start by construction, so the goal
being in the graph means a path exists; Dijkstra (scipy csgraph) returns the shortest, and an optional greedy
shortcut (each node jumps to the farthest later node it sees, checked with the same margins) removes the
random graph's zig-zags without changing which side of an obstacle the path passes.

Speed. A straight start-goal line is checked first (the thesis's planner did the same and returned the
destination). Points along an edge are checked no more than ``collision_step_m`` apart; nearest/near queries
are a linear scan over all vertices (the graphs hold a few hundred vertices, below where a KD-tree pays for
itself). Signed distance is 1-Lipschitz, so a free edge keeps at least ``margin - collision_step_m / 2``
everywhere, and exactly ``margin`` at the points `World.segment_is_free` checks with the same step.

Kernels. The planner and the expert's tracker (`training.expert.expert`, every 50 Hz control tick of a DAgger
rollout) spend their time in small queries, a few segments of a few dozen points, where numpy's per-call
overhead is most of the cost. The signed distance, the segment checks, the growth of the graph from a batch of
samples, and the tracker's route queries are therefore numba kernels (`numba.njit`, cached on disk), one loop
per point that stops at a segment's first blocked point. Plans and labels must not depend on how they are
computed (the labels are what DAgger learns), so the kernels evaluate the arithmetic of the vectorised numpy
formulation (kept in the tests as the reference) operation by operation and in numpy's order: a row norm is
``sqrt((x*x + y*y) + z*z)`` (numpy's ``add.reduce``; numpy's ``dot`` of a single vector sums in that order too
with the OpenBLAS of numpy's x86-64 wheels), ``einsum("ij,ij->i")`` is ``(x0*y0 + x2*y2) + x1*y1`` (numpy's
two-lane sum-of-products loop on x86-64), ``np.minimum``/``np.maximum`` let NaN through, Python's
``min``/``max`` return their first argument on ties and NaN, and ``hypot``, ``log`` and ``pow`` are the C
library's, as in numpy and Python. The tests compare the kernels with the numpy formulation bit for bit. All
kernels live in this file because numba's on-disk cache of a kernel goes stale when a kernel it calls in
*another* file changes.

Determinism: the result is a pure function of (world, start, goal, config, generator state).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from sim_bridge.worlds import Box, Cylinder, Floor, Primitive, Sphere, World

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
Vec3 = tuple[float, float, float]
Geometry = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]
"""`ClearanceChecker.geometry`: interior min and max, floor height (0 or 1 values), boxes, cylinders, spheres."""

_UNIT_BALL_VOLUME_3D = 4.0 / 3.0 * math.pi
_DIM = 3
# A terminal's relaxed clearance sits this far below its measured clearance, so the terminal itself passes.
_TERMINAL_EPS_M = 0.01
# "No allowance" for the segment kernels (an allowance array holds 0, 1 or one value per segment).
_NO_ALLOWANCE = np.zeros(0)


class PlanningError(RuntimeError):
    """Raised by `PlanResult.raise_for_failure` when no path was found."""


@dataclass(frozen=True)
class RRGConfig:
    """Parameters of the RRG planner.

    Attributes:
        size_m: Clearance each graph node keeps from every surface, per axis (thesis ``size``).
        size_extension_m: Extra clearance of the first attempt (thesis ``size_extension``).
        max_attempts: Attempts before giving up (thesis: 7); attempt 1 uses size + extension, the rest size.
        steer_m: Steering distance eta: the longest edge, and the cap on the connection radius.
        gamma_factor: gamma_RRG as a multiple of gamma*_RRG (eq. 4.25 asks for > 1).
        min_samples: Samples drawn before stopping, even once the goal is connected (path quality).
        max_samples: Samples per attempt before the attempt fails.
        goal_bias: Probability that a sample is the goal itself, while the goal is not in the graph.
        sampling_padding_m: Horizontal padding of the sampling box around start and goal (the box is then
            clipped to the interior; the evaluation room is covered whole, as in the thesis).
        padded_attempts: Attempts that sample the padded box; the later ones sample the whole interior
            horizontally (the z band stays), for detours that leave the box: a wall whose only gap is at the
            far side of the room from both start and goal (the ``baffles`` layouts).
        sampling_z_band_m: Vertical padding of the sampling box around start and goal altitudes; it keeps
            samples where the vehicle flies (and where its 3.2 m-tall TSDF sees) instead of over 6 m pillars.
        collision_step_m: Largest spacing of the points checked along an edge.
        terminal_recovery_rate: How fast (m of clearance per m of edge) the required clearance grows back to
            the margin on an edge leaving a terminal that is closer than the margin to a surface.
        shortcut: Greedily shortcut the shortest graph path.
        sample_batch: Candidate samples drawn per generator call (vectorised rejection of occupied ones).
    """

    size_m: Vec3 = (0.4, 0.4, 0.2)
    size_extension_m: Vec3 = (0.3, 0.3, 0.0)
    max_attempts: int = 7
    steer_m: float = 1.5
    gamma_factor: float = 1.1
    min_samples: int = 120
    max_samples: int = 600
    goal_bias: float = 0.1
    sampling_padding_m: float = 4.0
    padded_attempts: int = 2
    sampling_z_band_m: float = 0.5
    collision_step_m: float = 0.1
    terminal_recovery_rate: float = 0.5
    shortcut: bool = True
    sample_batch: int = 256

    def __post_init__(self) -> None:
        """Validates the parameters so a bad configuration fails at construction."""
        checks: list[tuple[bool, str]] = [
            (len(self.size_m) == 3 and min(self.size_m) >= 0.0, "size_m must be 3 non-negative numbers"),
            (
                len(self.size_extension_m) == 3 and min(self.size_extension_m) >= 0.0,
                "size_extension_m must be 3 non-negative numbers",
            ),
            (self.max_attempts >= 1, "max_attempts must be >= 1"),
            (self.steer_m > 0.0, "steer_m must be > 0"),
            (self.gamma_factor > 1.0, "gamma_factor must be > 1 (eq. 4.25)"),
            (1 <= self.min_samples <= self.max_samples, "need 1 <= min_samples <= max_samples"),
            (0.0 <= self.goal_bias < 1.0, "goal_bias must be in [0, 1)"),
            (self.sampling_padding_m >= 0.0 and self.sampling_z_band_m >= 0.0, "paddings must be >= 0"),
            (self.padded_attempts >= 0, "padded_attempts must be >= 0"),
            (self.collision_step_m > 0.0, "collision_step_m must be > 0"),
            (self.terminal_recovery_rate > 0.0, "terminal_recovery_rate must be > 0"),
            (self.sample_batch >= 1, "sample_batch must be >= 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"RRGConfig: {message} (got {self})")

    @property
    def extended_margin_m(self) -> float:
        """Clearance of the first attempt: the sphere around the box size + size_extension."""
        return max(s + e for s, e in zip(self.size_m, self.size_extension_m, strict=True))

    @property
    def base_margin_m(self) -> float:
        """Clearance of the retries: the sphere around the box size."""
        return max(self.size_m)

    def margin_for_attempt(self, attempt: int) -> float:
        """Returns the clearance used by attempt number ``attempt`` (1-based)."""
        return self.extended_margin_m if attempt == 1 else self.base_margin_m


@dataclass(frozen=True)
class RRGGraph:
    """The graph of the attempt that produced a plan (for inspection and tests).

    Attributes:
        vertices_enu_m: (N, 3) vertices; index 0 is the start.
        edges: (E, 2) vertex index pairs (each undirected edge once).
        goal_index: Index of the goal vertex, or -1 when the goal never joined the graph.
        margin_m: Clearance of the attempt (edges at a terminal may start lower, see the module docstring).
        start_clearance_m: Relaxed clearance at the start (== margin_m when the start was free).
        goal_clearance_m: Relaxed clearance at the goal (== margin_m when the goal was free).
    """

    vertices_enu_m: FloatArray
    edges: IntArray
    goal_index: int
    margin_m: float
    start_clearance_m: float
    goal_clearance_m: float


@dataclass(frozen=True)
class PlanResult:
    """Outcome of one planning call.

    Attributes:
        success: Whether a path was found.
        path_enu_m: (K, 3) waypoints from start to goal (K >= 2), or (0, 3) on failure.
        length_m: Path length (inf on failure).
        margin_m: Clearance the path was planned with (NaN on failure).
        attempts: Attempts used (1 .. max_attempts).
        samples: Samples drawn over all attempts.
        planning_time_s: Wall-clock time of the call.
        straight: The start-goal line itself was free (no graph was built).
        reason: Why planning failed ("" on success).
        graph: The successful (or last) attempt's graph; None for a straight plan or a terminal failure.
        raw_path_enu_m: The shortest graph path before shortcutting ((0, 3) when there is none).
    """

    success: bool
    path_enu_m: FloatArray
    length_m: float
    margin_m: float
    attempts: int
    samples: int
    planning_time_s: float
    straight: bool = False
    reason: str = ""
    graph: RRGGraph | None = None
    raw_path_enu_m: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))

    def raise_for_failure(self) -> None:
        """Raises PlanningError with the reason when the plan failed."""
        if not self.success:
            raise PlanningError(self.reason)


def path_length_m(path_enu_m: npt.ArrayLike) -> float:
    """Returns the length of a polyline (0 for fewer than two points)."""
    pts = np.asarray(path_enu_m, dtype=np.float64)
    if len(pts) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


class ClearanceChecker:
    """Point and segment clearance queries on a World's true geometry (numba kernels).

    Same semantics as `World.is_free` (inside the interior box shrunk by the margin, and at least the margin
    from every surface) but with a margin per point, so that edges with different terminal allowances are
    checked in one call.

    Args:
        world: The world.
        step_m: Largest spacing of the points checked along a segment.
        recovery_rate: See `RRGConfig.terminal_recovery_rate`.
    """

    def __init__(self, world: World, step_m: float, recovery_rate: float) -> None:
        self.world = world
        self.step_m = float(step_m)
        self.recovery_rate = float(recovery_rate)
        self._lo = np.asarray(world.interior_min_enu_m, dtype=np.float64)
        self._hi = np.asarray(world.interior_max_enu_m, dtype=np.float64)
        self._sdf = GroupedSignedDistance(world.obstacle_primitives())
        self.geometry: Geometry = (self._lo, self._hi, *self._sdf.arrays)
        """What the kernels take: interior min and max corners, then `GroupedSignedDistance.arrays`."""

    def clearance_m(self, points_enu_m: FloatArray) -> FloatArray:
        """Returns the clearance of each point: its signed distance, capped by the interior box faces."""
        pts = np.ascontiguousarray(points_enu_m, dtype=np.float64).reshape(-1, 3)
        return _clearance_kernel(pts, *self.geometry)

    def clearance_at_m(self, point_enu_m: FloatArray) -> float:
        """Returns the clearance of one (3,) point (`clearance_m` without the arrays)."""
        x, y, z = np.asarray(point_enu_m, dtype=np.float64).reshape(3).tolist()
        return float(_clearance_point(x, y, z, *self.geometry))

    def points_free(self, points_enu_m: FloatArray, margin_m: float | FloatArray) -> BoolArray:
        """Returns whether each point keeps its margin (scalar or one per point)."""
        return self.clearance_m(points_enu_m) >= margin_m

    def segments_free(
        self,
        a_enu_m: FloatArray,
        b_enu_m: FloatArray,
        margin_m: float,
        a_clearance_m: float | FloatArray | None = None,
        b_clearance_m: float | FloatArray | None = None,
    ) -> BoolArray:
        """Returns whether each segment a[i] -> b[i] keeps the margin.

        A segment of length L is checked at ``max(2, ceil(L / step_m) + 1)`` evenly spaced points, ends
        included, and stops at its first point closer than required.

        Args:
            a_enu_m: (M, 3) or (3,) segment starts (a single start is broadcast).
            b_enu_m: (M, 3) segment ends.
            margin_m: Clearance required away from the terminals.
            a_clearance_m: Relaxed clearance at each start (None: no allowance). The requirement at a point q
                is ``min(margin, a_clearance + rate * |q - a|)``.
            b_clearance_m: The same allowance at each end.

        Returns:
            (M,) booleans.
        """
        b = np.ascontiguousarray(b_enu_m, dtype=np.float64).reshape(-1, 3)
        a = np.ascontiguousarray(a_enu_m, dtype=np.float64).reshape(-1, 3)
        m = len(b)
        if m and len(a) not in (1, m):
            raise ValueError(f"segments_free: {len(a)} starts for {m} ends")
        return _segments_free_kernel(
            a,
            b,
            float(margin_m),
            _allowance(a_clearance_m, m),
            _allowance(b_clearance_m, m),
            self.step_m,
            self.recovery_rate,
            *self.geometry,
        )


def _allowance(clearance_m: float | FloatArray | None, m: int) -> FloatArray:
    """A terminal allowance as the kernels take it: empty (none), one value for all, or one per segment."""
    if clearance_m is None:
        return _NO_ALLOWANCE
    arr = np.ascontiguousarray(clearance_m, dtype=np.float64).reshape(-1)
    if len(arr) not in (1, m):
        raise ValueError(f"segments_free: {len(arr)} terminal clearances for {m} segments")
    return arr


class GroupedSignedDistance:
    """The world's exact signed distance, evaluated by one kernel over every primitive of every type.

    `World.signed_distance` loops over primitives in numpy, and at the few points an edge or a tracking check
    holds, per-call overhead dominates. This packs the boxes, cylinders, spheres and floors into arrays once
    and evaluates them point by point (the box in its yaw frame component by component, the cylinder with
    ``hypot``; module docstring, "Kernels"); the tests check the result against `sim_bridge.worlds.primitives`
    to 1e-12 and against the vectorised numpy formulas bit for bit, on random points.

    Args:
        primitives: The world's `obstacle_primitives()`.

    Raises:
        TypeError: For a primitive type the kernels do not know.
    """

    def __init__(self, primitives: tuple[Primitive, ...]) -> None:
        unknown = [p for p in primitives if not isinstance(p, Box | Cylinder | Sphere | Floor)]
        if unknown:
            raise TypeError(f"GroupedSignedDistance: no kernel for {[type(p).__name__ for p in unknown]}")
        boxes = [p for p in primitives if isinstance(p, Box)]
        cyls = [p for p in primitives if isinstance(p, Cylinder)]
        spheres = [p for p in primitives if isinstance(p, Sphere)]
        floors = [p for p in primitives if isinstance(p, Floor)]
        box_c = np.array([b.center_enu_m for b in boxes], dtype=np.float64).reshape(-1, 3)
        box_h = np.array([b.half_size_m for b in boxes], dtype=np.float64).reshape(-1, 3)
        box_cos = np.cos(np.array([b.yaw_rad for b in boxes], dtype=np.float64))
        box_sin = np.sin(np.array([b.yaw_rad for b in boxes], dtype=np.float64))
        # (K, 8): centre, half size, cos and sin of the yaw.
        self.boxes = np.ascontiguousarray(np.column_stack([box_c, box_h, box_cos, box_sin]).reshape(-1, 8))
        # (K, 5): centre, radius, half height.
        self.cylinders = np.ascontiguousarray(
            np.array(
                [(*c.center_enu_m, c.radius_m, c.half_height_m) for c in cyls], dtype=np.float64
            ).reshape(-1, 5)
        )
        # (K, 4): centre, radius.
        self.spheres = np.ascontiguousarray(
            np.array([(*c.center_enu_m, c.radius_m) for c in spheres], dtype=np.float64).reshape(-1, 4)
        )
        # The highest floor (the only one that matters), or none: 0 or 1 values.
        self.floor_z = np.array([max(f.height_m for f in floors)] if floors else [], dtype=np.float64)

    @property
    def arrays(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """What the kernels take: floor height (0 or 1 values), boxes, cylinders, spheres."""
        return self.floor_z, self.boxes, self.cylinders, self.spheres

    def __call__(self, pts: FloatArray) -> FloatArray:
        """Returns the signed distance (m) of each of the (N, 3) points to the nearest primitive."""
        return _signed_distance_kernel(
            np.ascontiguousarray(pts, dtype=np.float64).reshape(-1, 3), *self.arrays
        )


def relaxed_clearance(clearance_m: float, margin_m: float) -> float:
    """Returns the clearance a terminal's edges may start at: the margin, or a little below its own."""
    return min(margin_m, clearance_m - _TERMINAL_EPS_M)


class RRGPlanner:
    """Plans collision-free paths with the RRG on a world's true geometry.

    Args:
        world: The world (static for the planner's lifetime).
        config: Planner parameters.
    """

    def __init__(self, world: World, config: RRGConfig | None = None) -> None:
        self.world = world
        self.config = config or RRGConfig()
        self.checker = ClearanceChecker(
            world, self.config.collision_step_m, self.config.terminal_recovery_rate
        )

    # ------------------------------------------------------------------------------------------ public

    def plan(
        self, start_enu_m: npt.ArrayLike, goal_enu_m: npt.ArrayLike, rng: np.random.Generator
    ) -> PlanResult:
        """Plans a path from start to goal with up to ``max_attempts`` attempts (thesis 4.6.1).

        Args:
            start_enu_m: (3,) start (the vehicle's position).
            goal_enu_m: (3,) goal.
            rng: Random source; the result is a pure function of its state (and the arguments).

        Returns:
            The plan; ``success`` False with a ``reason`` when no attempt found a path.
        """
        t0 = time.perf_counter()
        cfg = self.config
        start = np.ascontiguousarray(start_enu_m, dtype=np.float64).reshape(3)
        goal = np.ascontiguousarray(goal_enu_m, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(start)) and np.all(np.isfinite(goal))):
            return self._failure(t0, 0, 0, f"non-finite start {start} or goal {goal}")
        start_cl, goal_cl = (float(c) for c in self.checker.clearance_m(np.stack([start, goal])))
        if start_cl <= _TERMINAL_EPS_M:
            return self._failure(t0, 0, 0, f"start {start} is in collision (clearance {start_cl:.3f} m)")
        if goal_cl <= _TERMINAL_EPS_M:
            return self._failure(t0, 0, 0, f"goal {goal} is in collision (clearance {goal_cl:.3f} m)")

        samples = 0
        graph: RRGGraph | None = None
        for attempt in range(1, cfg.max_attempts + 1):
            margin = cfg.margin_for_attempt(attempt)
            s_cl = relaxed_clearance(start_cl, margin)
            g_cl = relaxed_clearance(goal_cl, margin)
            # The straight line costs one check, and it is the optimum when free; later attempts have a
            # smaller margin, so it is worth one check each time the margin changes.
            if attempt <= 2 and self.checker.segments_free(start, goal[None], margin, s_cl, g_cl)[0]:
                path = np.stack([start, goal])
                return PlanResult(
                    True,
                    path,
                    path_length_m(path),
                    margin,
                    attempt,
                    samples,
                    time.perf_counter() - t0,
                    straight=True,
                    raw_path_enu_m=path,
                )
            whole = attempt > cfg.padded_attempts
            graph, drawn = self._grow(start, goal, margin, s_cl, g_cl, rng, whole)
            samples += drawn
            if graph.goal_index >= 0:
                raw = self._shortest_path(graph)
                path = self._shortcut(raw, margin, s_cl, g_cl) if cfg.shortcut else raw
                return PlanResult(
                    True,
                    path,
                    path_length_m(path),
                    margin,
                    attempt,
                    samples,
                    time.perf_counter() - t0,
                    graph=graph,
                    raw_path_enu_m=raw,
                )
        return self._failure(
            t0,
            cfg.max_attempts,
            samples,
            f"no path from {np.round(start, 3).tolist()} to {np.round(goal, 3).tolist()} in world "
            f"{self.world.kind!r} (seed {self.world.seed}) after {cfg.max_attempts} attempts "
            f"({samples} samples; clearance {cfg.extended_margin_m} m, then {cfg.base_margin_m} m)",
            graph,
        )

    # ----------------------------------------------------------------------------------------- helpers

    def _failure(
        self, t0: float, attempts: int, samples: int, reason: str, graph: RRGGraph | None = None
    ) -> PlanResult:
        return PlanResult(
            False,
            np.zeros((0, 3)),
            math.inf,
            math.nan,
            attempts,
            samples,
            time.perf_counter() - t0,
            reason=reason,
            graph=graph,
        )

    def _sampling_box(
        self, start: FloatArray, goal: FloatArray, margin: float, whole: bool = False
    ) -> tuple[FloatArray, FloatArray]:
        cfg = self.config
        horizontal = math.inf if whole else cfg.sampling_padding_m
        pad = np.array([horizontal, horizontal, cfg.sampling_z_band_m])
        lo = np.minimum(start, goal) - pad
        hi = np.maximum(start, goal) + pad
        lo = np.maximum(lo, np.asarray(self.world.interior_min_enu_m) + margin)
        hi = np.minimum(hi, np.asarray(self.world.interior_max_enu_m) - margin)
        # A terminal nearer a face than the margin could leave the box empty on that axis; keep it valid.
        return np.minimum(lo, hi), np.maximum(lo, hi)

    def _grow(
        self,
        start: FloatArray,
        goal: FloatArray,
        margin: float,
        start_cl: float,
        goal_cl: float,
        rng: np.random.Generator,
        whole: bool = False,
    ) -> tuple[RRGGraph, int]:
        """One attempt of algorithm 4 (``whole``: over the whole interior); returns the graph and the samples drawn."""
        cfg = self.config
        checker = self.checker
        lo, hi = self._sampling_box(start, goal, margin, whole)
        volume = float(np.prod(np.maximum(hi - lo, 1e-9)))
        cap = cfg.max_samples + 1
        verts = np.empty((cap + 1, 3))
        verts[0] = start
        n = 1
        # Per-vertex terminal allowance (NaN: none); used when an edge touches the start or the goal.
        allowance = np.full(cap + 1, np.nan)
        allowance[0] = start_cl
        edges = np.empty((max(64, 8 * cap), 2), dtype=np.int64)
        n_edges = 0
        goal_index = -1
        drawn = 0
        free_fraction = -1.0
        gamma = 0.0
        while drawn < cfg.max_samples:
            if goal_index >= 0 and drawn >= cfg.min_samples:
                break
            cand = rng.uniform(lo, hi, size=(cfg.sample_batch, 3))
            bias = rng.random(cfg.sample_batch) < cfg.goal_bias
            free = checker.points_free(cand, margin)
            if free_fraction < 0.0:
                # mu(X_free) of eq. 4.25, estimated from the first batch's acceptance rate.
                free_fraction = max(float(free.mean()), 1.0 / cfg.sample_batch)
                mu_free = volume * free_fraction
                gamma_star = (
                    2.0
                    * (1.0 + 1.0 / _DIM) ** (1.0 / _DIM)
                    * (mu_free / _UNIT_BALL_VOLUME_3D) ** (1.0 / _DIM)
                )
                gamma = cfg.gamma_factor * gamma_star
            # Every candidate counts as a draw (occupied ones are SampleFree's rejections); bias replaces a
            # candidate by the goal whether or not the candidate was free.
            keep = free | bias
            drawn += cfg.sample_batch - int(keep.sum())
            pool = np.ascontiguousarray(cand[keep])
            if len(pool) == 0:
                continue
            # The kernel takes the pool's samples in order until it is used up or growth stops: the first one
            # right after its batch, each later one only while this loop's two conditions still hold.
            n, n_edges, goal_index, drawn, edges = _grow_kernel(
                pool,
                bias[keep],
                goal,
                verts,
                allowance,
                n,
                edges,
                n_edges,
                goal_index,
                drawn,
                margin,
                goal_cl,
                gamma,
                cfg.steer_m,
                cfg.min_samples,
                cfg.max_samples,
                checker.step_m,
                checker.recovery_rate,
                *checker.geometry,
            )
        graph = RRGGraph(verts[:n].copy(), edges[:n_edges].copy(), goal_index, margin, start_cl, goal_cl)
        return graph, drawn

    @staticmethod
    def _shortest_path(graph: RRGGraph) -> FloatArray:
        """Dijkstra from the start (vertex 0) to the goal vertex; returns the waypoints."""
        v, e = graph.vertices_enu_m, graph.edges
        w = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
        # csgraph drops explicit zeros; a zero-length edge cannot occur (duplicate vertices are skipped).
        mat = csr_matrix((w, (e[:, 0], e[:, 1])), shape=(len(v), len(v)))
        _, pred = dijkstra(mat, directed=False, indices=0, return_predecessors=True)
        order = [graph.goal_index]
        while order[-1] != 0:
            order.append(int(pred[order[-1]]))
        return v[np.asarray(order[::-1])]

    def _shortcut(self, path: FloatArray, margin: float, start_cl: float, goal_cl: float) -> FloatArray:
        """Greedy shortcut: from each kept node, jump to the farthest later node with a free segment."""
        return shortcut_path(self.checker, path, margin, start_cl, goal_cl)


def shortcut_path(
    checker: ClearanceChecker, path: FloatArray, margin: float, start_cl: float, goal_cl: float
) -> FloatArray:
    """Greedily shortcuts a free polyline, keeping each segment free with the same margins.

    From the current node every later node is checked in one vectorised call and the farthest visible one is
    kept. Consecutive nodes are assumed visible (the input is free), so this always terminates. A chord that
    passes an obstacle on the other side would have to cross it, so the shortcut keeps the path's sides.

    Args:
        checker: Clearance queries.
        path: (K, 3) free polyline.
        margin: Clearance away from the terminals.
        start_cl: Relaxed clearance at path[0].
        goal_cl: Relaxed clearance at path[-1].

    Returns:
        (K', 3) polyline with the same ends, K' <= K.
    """
    k = len(path)
    if k <= 2:
        return path
    kept = [0]
    i = 0
    while i < k - 1:
        later = np.arange(i + 1, k)
        a_cl = start_cl if i == 0 else margin
        b_cl = np.where(later == k - 1, goal_cl, margin)
        ok = checker.segments_free(path[i], path[later], margin, a_cl, b_cl)
        visible = later[ok]
        i = int(visible.max()) if len(visible) else i + 1
        kept.append(i)
    return path[np.asarray(kept)]


# ------------------------------------------------------------------------------------------ kernels
#
# Scalar loops over points; each line is the numpy formula it replaced, in numpy's order of operations (module
# docstring, "Kernels"). error_model="numpy": a division by zero gives inf/NaN, as in numpy, instead of a check
# per division (every divisor here is bounded away from zero).


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nmin(a: float, b: float) -> float:
    """np.minimum of two floats: NaN if either is NaN."""
    return a if a < b or a != a else b


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nmax(a: float, b: float) -> float:
    """np.maximum of two floats: NaN if either is NaN."""
    return a if a > b or a != a else b


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _norm3(x: float, y: float, z: float) -> float:
    """np.linalg.norm of a 3-vector (a row of an (N, 3) array, or a single vector)."""
    return math.sqrt((x * x + y * y) + z * z)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _signed_distance_point(
    x: float,
    y: float,
    z: float,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> float:
    """Signed distance of one point to the nearest primitive (`GroupedSignedDistance`)."""
    out = math.inf
    if len(floor_z):
        out = _nmin(out, z - floor_z[0])
    for k in range(boxes.shape[0]):
        dx = x - boxes[k, 0]
        dy = y - boxes[k, 1]
        c = boxes[k, 6]
        s = boxes[k, 7]
        qx = abs(c * dx + s * dy) - boxes[k, 3]
        qy = abs(c * dy - s * dx) - boxes[k, 4]
        qz = abs(z - boxes[k, 2]) - boxes[k, 5]
        inside = _nmin(_nmax(_nmax(qx, qy), qz), 0.0)
        qx = _nmax(qx, 0.0)
        qy = _nmax(qy, 0.0)
        qz = _nmax(qz, 0.0)
        out = _nmin(out, math.sqrt(qx * qx + qy * qy + qz * qz) + inside)
    for k in range(cyls.shape[0]):
        d_rad = math.hypot(x - cyls[k, 0], y - cyls[k, 1]) - cyls[k, 3]
        d_ax = abs(z - cyls[k, 2]) - cyls[k, 4]
        sd = math.hypot(_nmax(d_rad, 0.0), _nmax(d_ax, 0.0)) + _nmin(_nmax(d_rad, d_ax), 0.0)
        out = _nmin(out, sd)
    for k in range(spheres.shape[0]):
        out = _nmin(out, _norm3(x - spheres[k, 0], y - spheres[k, 1], z - spheres[k, 2]) - spheres[k, 3])
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _clearance_point(
    x: float,
    y: float,
    z: float,
    lo: FloatArray,
    hi: FloatArray,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> float:
    """`ClearanceChecker.clearance_m` of one point: the signed distance capped by the interior box faces."""
    to_lo = _nmin(_nmin(x - lo[0], y - lo[1]), z - lo[2])
    to_hi = _nmin(_nmin(hi[0] - x, hi[1] - y), hi[2] - z)
    return _nmin(_signed_distance_point(x, y, z, floor_z, boxes, cyls, spheres), _nmin(to_lo, to_hi))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _signed_distance_kernel(
    pts: FloatArray, floor_z: FloatArray, boxes: FloatArray, cyls: FloatArray, spheres: FloatArray
) -> FloatArray:
    """`GroupedSignedDistance.__call__`."""
    out = np.empty(pts.shape[0])
    for i in range(pts.shape[0]):
        out[i] = _signed_distance_point(pts[i, 0], pts[i, 1], pts[i, 2], floor_z, boxes, cyls, spheres)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _clearance_kernel(
    pts: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> FloatArray:
    """`ClearanceChecker.clearance_m`."""
    out = np.empty(pts.shape[0])
    for i in range(pts.shape[0]):
        out[i] = _clearance_point(pts[i, 0], pts[i, 1], pts[i, 2], lo, hi, floor_z, boxes, cyls, spheres)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _segment_free(
    ax: float,
    ay: float,
    az: float,
    bx: float,
    by: float,
    bz: float,
    margin: float,
    use_a: bool,
    a_cl: float,
    use_b: bool,
    b_cl: float,
    step: float,
    rate: float,
    lo: FloatArray,
    hi: FloatArray,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> bool:
    """One segment of `ClearanceChecker.segments_free`: every sample point keeps its required clearance."""
    dx = bx - ax
    dy = by - ay
    dz = bz - az
    length = _norm3(dx, dy, dz)
    count = max(2, math.ceil(length / step) + 1)
    for j in range(count):
        t = j / (count - 1)
        need = margin
        if use_a:
            need = _nmin(need, a_cl + rate * t * length)
        if use_b:
            need = _nmin(need, b_cl + rate * (1.0 - t) * length)
        cl = _clearance_point(ax + t * dx, ay + t * dy, az + t * dz, lo, hi, floor_z, boxes, cyls, spheres)
        if not cl >= need:
            return False
    return True


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _segments_free_kernel(
    a: FloatArray,
    b: FloatArray,
    margin: float,
    a_cl: FloatArray,
    b_cl: FloatArray,
    step: float,
    rate: float,
    lo: FloatArray,
    hi: FloatArray,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> BoolArray:
    """`ClearanceChecker.segments_free` (a: 1 or M rows; allowances: 0, 1 or M values)."""
    m = b.shape[0]
    out = np.empty(m, dtype=np.bool_)
    for i in range(m):
        ia = i if a.shape[0] > 1 else 0
        la = a_cl[i if len(a_cl) > 1 else 0] if len(a_cl) else 0.0
        lb = b_cl[i if len(b_cl) > 1 else 0] if len(b_cl) else 0.0
        out[i] = _segment_free(
            a[ia, 0],
            a[ia, 1],
            a[ia, 2],
            b[i, 0],
            b[i, 1],
            b[i, 2],
            margin,
            len(a_cl) > 0,
            la,
            len(b_cl) > 0,
            lb,
            step,
            rate,
            lo,
            hi,
            floor_z,
            boxes,
            cyls,
            spheres,
        )
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _connection_radius(gamma: float, n: int, steer: float) -> float:
    """r = min(gamma (log n / n)^(1/3), eta) of eq. 4.24 (eta alone below two vertices); libm's log and pow."""
    return steer if n < 2 else min(gamma * (math.log(n) / n) ** (1.0 / _DIM), steer)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _grow_kernel(
    pool: FloatArray,
    pool_bias: BoolArray,
    goal: FloatArray,
    verts: FloatArray,
    allowance: FloatArray,
    n: int,
    edges: IntArray,
    n_edges: int,
    goal_index: int,
    drawn: int,
    margin: float,
    goal_cl: float,
    gamma: float,
    steer: float,
    min_samples: int,
    max_samples: int,
    step: float,
    rate: float,
    lo: FloatArray,
    hi: FloatArray,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> tuple[int, int, int, int, IntArray]:
    """The sample loop of `RRGPlanner._grow` over one batch's pool; returns (n, n_edges, goal_index, drawn,
    edges), edges reallocated when it filled up."""
    near = np.empty(verts.shape[0], dtype=np.int64)
    ok = np.empty(verts.shape[0] + 1, dtype=np.bool_)
    for k in range(pool.shape[0]):
        if k > 0 and (drawn >= max_samples or (goal_index >= 0 and drawn >= min_samples)):
            break
        drawn += 1
        is_bias = pool_bias[k]
        if is_bias:
            if goal_index >= 0:
                continue
            rx, ry, rz = goal[0], goal[1], goal[2]
        else:
            rx, ry, rz = pool[k, 0], pool[k, 1], pool[k, 2]
        # Nearest vertex: np.argmin over the row norms (the first of equal ones).
        i_nearest = 0
        dist = math.inf
        for i in range(n):
            d = _norm3(verts[i, 0] - rx, verts[i, 1] - ry, verts[i, 2] - rz)
            if i == 0 or d < dist:
                i_nearest, dist = i, d
        if dist < 1e-9:
            continue
        reaches_goal = is_bias and dist <= steer
        if reaches_goal:
            nx, ny, nz = goal[0], goal[1], goal[2]
        else:
            f = min(steer, dist) / dist
            vx, vy, vz = verts[i_nearest, 0], verts[i_nearest, 1], verts[i_nearest, 2]
            nx, ny, nz = vx + f * (rx - vx), vy + f * (ry - vy), vz + f * (rz - vz)
        radius = _connection_radius(gamma, n, steer)
        n_near = 0
        for i in range(n):
            if i != i_nearest and _norm3(verts[i, 0] - nx, verts[i, 1] - ny, verts[i, 2] - nz) <= radius:
                near[n_near] = i
                n_near += 1
        # The goal joins the graph as soon as a new vertex sees it within eta.
        try_goal = (
            goal_index < 0 and not reaches_goal and _norm3(goal[0] - nx, goal[1] - ny, goal[2] - nz) <= steer
        )
        # NaN allowance means "no allowance": the margin, which makes min() a no-op.
        new_cl = goal_cl if reaches_goal else margin
        for c in range(n_near + 1):
            i = i_nearest if c == 0 else near[c - 1]
            end_cl = allowance[i]
            if end_cl != end_cl:
                end_cl = margin
            ok[c] = _segment_free(
                nx,
                ny,
                nz,
                verts[i, 0],
                verts[i, 1],
                verts[i, 2],
                margin,
                True,
                new_cl,
                True,
                end_cl,
                step,
                rate,
                lo,
                hi,
                floor_z,
                boxes,
                cyls,
                spheres,
            )
            if c == 0 and not ok[0]:
                break
        if not ok[0]:
            continue
        goal_ok = try_goal and _segment_free(
            nx,
            ny,
            nz,
            goal[0],
            goal[1],
            goal[2],
            margin,
            True,
            new_cl,
            True,
            goal_cl,
            step,
            rate,
            lo,
            hi,
            floor_z,
            boxes,
            cyls,
            spheres,
        )
        if n + (2 if goal_ok else 1) > verts.shape[0]:
            raise RuntimeError("RRG vertex buffer full")
        if n_edges + n_near + 2 > edges.shape[0]:
            grown = np.empty((2 * edges.shape[0] + n_near + 2, 2), dtype=np.int64)
            grown[:n_edges] = edges[:n_edges]
            edges = grown
        j = n
        verts[j, 0], verts[j, 1], verts[j, 2] = nx, ny, nz
        allowance[j] = goal_cl if reaches_goal else math.nan
        n += 1
        if reaches_goal:
            goal_index = j
        for c in range(n_near + 1):
            if ok[c]:
                edges[n_edges, 0] = i_nearest if c == 0 else near[c - 1]
                edges[n_edges, 1] = j
                n_edges += 1
        if goal_ok:
            verts[n, 0], verts[n, 1], verts[n, 2] = goal[0], goal[1], goal[2]
            allowance[n] = goal_cl
            goal_index = n
            edges[n_edges, 0] = j
            edges[n_edges, 1] = n
            n_edges += 1
            n += 1
    return n, n_edges, goal_index, drawn, edges


# ------------------------------------------------------------------- route kernels (training.expert.expert)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def route_locate(
    points: FloatArray, cum_m: FloatArray, segment: int, px: float, py: float, pz: float
) -> tuple[int, float, float, float, float]:
    """Closest point on a route's segments from ``segment`` on: (segment, x, y, z, arc length).

    The kernel of `training.expert.expert` ``_Route.locate``: each segment's parameter is the clipped
    projection ``dot(p - a, ab) / max(dot(ab, ab), 1e-12)`` (numpy's einsum order), the first segment of the
    least distance wins (np.argmin).
    """
    best_i = -1
    best_d = math.inf
    best_t = 0.0
    best_denom = 1.0
    bx = by = bz = 0.0
    for s in range(segment, points.shape[0] - 1):
        ax, ay, az = points[s, 0], points[s, 1], points[s, 2]
        abx, aby, abz = points[s + 1, 0] - ax, points[s + 1, 1] - ay, points[s + 1, 2] - az
        denom = _nmax((abx * abx + abz * abz) + aby * aby, 1e-12)
        pax, pay, paz = px - ax, py - ay, pz - az
        t = _nmin(_nmax(((pax * abx + paz * abz) + pay * aby) / denom, 0.0), 1.0)
        qx, qy, qz = ax + t * abx, ay + t * aby, az + t * abz
        d = _norm3(qx - px, qy - py, qz - pz)
        if best_i < 0 or d < best_d or (d != d and best_d == best_d):
            best_i, best_d, best_t, best_denom = s, d, t, denom
            bx, by, bz = qx, qy, qz
    sigma = cum_m[best_i] + best_t * math.sqrt(best_denom)
    return best_i, bx, by, bz, sigma


@numba.njit(cache=True, nogil=True, error_model="numpy")
def route_point_at(points: FloatArray, cum_m: FloatArray, sigma: float) -> tuple[float, float, float, int]:
    """Point at arc length sigma (clamped to the ends) and the segment it lies on: (x, y, z, segment).

    The tracker's carrot: the segment is np.searchsorted(cum, sigma, "right") - 1, clipped to the route.
    """
    length = cum_m[cum_m.shape[0] - 1]
    sigma = min(max(sigma, 0.0), length)
    after = 0  # searchsorted, side="right": how many arc lengths are <= sigma (they are non-decreasing)
    while after < cum_m.shape[0] and cum_m[after] <= sigma:
        after += 1
    seg = min(max(after - 1, 0), points.shape[0] - 2)
    seg_len = cum_m[seg + 1] - cum_m[seg]
    t = 0.0 if seg_len <= 0.0 else (sigma - cum_m[seg]) / seg_len
    x = points[seg, 0] + t * (points[seg + 1, 0] - points[seg, 0])
    y = points[seg, 1] + t * (points[seg + 1, 1] - points[seg, 1])
    z = points[seg, 2] + t * (points[seg + 1, 2] - points[seg, 2])
    return x, y, z, seg


@numba.njit(cache=True, nogil=True, error_model="numpy")
def route_track(
    points: FloatArray,
    cum_m: FloatArray,
    segment: int,
    p: FloatArray,
    v: FloatArray,
    margin: float,
    goal_cl: float,
    params: FloatArray,
    step: float,
    rate: float,
    lo: FloatArray,
    hi: FloatArray,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> tuple[int, bool, FloatArray, FloatArray]:
    """The expert's command law on a route (``Expert._track``): (segment, valid, accel, target).

    Args:
        points: (K, 3) route.
        cum_m: (K,) arc length at each point.
        segment: Progress index (the vehicle is located on the segments from it on).
        p: (3,) position.
        v: (3,) velocity.
        margin: The route's margin.
        goal_cl: The route's relaxed clearance at its end.
        params: lookahead (m), v_max (m/s), goal braking deceleration (m/s^2), k_v (1/s), a_max (m/s^2),
            same-point distance (m).
        step: Segment check spacing.
        rate: Terminal recovery rate.
        lo: Interior min (geometry, see `ClearanceChecker.geometry`).
        hi: Interior max.
        floor_z: Floor height (0 or 1 values).
        boxes: Packed boxes.
        cyls: Packed cylinders.
        spheres: Packed spheres.

    Returns:
        The segment the vehicle is located on (the new progress, also when invalid), whether a route point
        ahead is visible, and the acceleration and target (zeros when invalid).
    """
    lookahead, v_max, brake = params[0], params[1], params[2]
    k_v, a_max, same = params[3], params[4], params[5]
    accel = np.zeros(3)
    target = np.zeros(3)
    px, py, pz = p[0], p[1], p[2]
    seg, qx, qy, qz, sigma = route_locate(points, cum_m, segment, px, py, pz)
    length = cum_m[cum_m.shape[0] - 1]
    remaining = length - sigma + _norm3(qx - px, qy - py, qz - pz)
    # relaxed_clearance (Python's min: the margin unless the clearance less epsilon is smaller).
    start_cl = min(
        margin, _clearance_point(px, py, pz, lo, hi, floor_z, boxes, cyls, spheres) - _TERMINAL_EPS_M
    )
    if start_cl <= 0.0:
        return seg, False, accel, target
    cx, cy, cz, carrot_seg = route_point_at(points, cum_m, sigma + lookahead)
    # Candidates: the carrot, then the next route node when a corner lies between.
    n_cand = 1 if carrot_seg == seg else 2
    last = points.shape[0] - 1
    found = False
    for c in range(n_cand):
        if c == 0:
            ex, ey, ez = cx, cy, cz
        else:
            ex, ey, ez = points[seg + 1, 0], points[seg + 1, 1], points[seg + 1, 2]
        at_goal = _norm3(ex - points[last, 0], ey - points[last, 1], ez - points[last, 2]) <= same
        if _segment_free(
            px,
            py,
            pz,
            ex,
            ey,
            ez,
            margin,
            True,
            start_cl,
            True,
            goal_cl if at_goal else margin,
            step,
            rate,
            lo,
            hi,
            floor_z,
            boxes,
            cyls,
            spheres,
        ):
            target[0], target[1], target[2] = ex, ey, ez
            found = True
            break
    if not found:
        return seg, False, accel, target
    ox, oy, oz = target[0] - px, target[1] - py, target[2] - pz
    dist = _norm3(ox, oy, oz)
    speed = min(v_max, math.sqrt(2.0 * brake * max(remaining, 0.0)))
    if dist < same:
        dvx, dvy, dvz = 0.0, 0.0, 0.0
    else:
        dvx, dvy, dvz = speed * ox / dist, speed * oy / dist, speed * oz / dist
    ax, ay, az = k_v * (dvx - v[0]), k_v * (dvy - v[1]), k_v * (dvz - v[2])
    norm = _norm3(ax, ay, az)
    if norm > a_max:
        f = a_max / norm
        ax, ay, az = ax * f, ay * f, az * f
    accel[0], accel[1], accel[2] = ax, ay, az
    return seg, True, accel, target
