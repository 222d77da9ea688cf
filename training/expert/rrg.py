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

import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from sim_bridge.worlds import Box, Cylinder, Floor, Primitive, Sphere, World

# A terminal's relaxed clearance sits this far below its measured clearance, so the terminal itself passes.
from training.expert.rrg_kernels import TERMINAL_EPS_M as _TERMINAL_EPS_M
from training.expert.rrg_kernels import (
    _clearance_kernel,
    _clearance_point,
    _grow_kernel,
    _segments_free_kernel,
    _signed_distance_kernel,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
Vec3 = tuple[float, float, float]
Geometry = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]
"""`ClearanceChecker.geometry`: interior min and max, floor height (0 or 1 values), boxes, cylinders, spheres."""

_UNIT_BALL_VOLUME_3D = 4.0 / 3.0 * math.pi
_DIM = 3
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
