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
destination). All edges of one new vertex are checked in a single vectorised signed-distance call, points no
more than ``collision_step_m`` apart; nearest/near queries are a vectorised distance to all vertices (the
graphs hold a few hundred vertices, below where a KD-tree pays for itself). Signed distance is 1-Lipschitz, so
a free edge keeps at least ``margin - collision_step_m / 2`` everywhere, and exactly ``margin`` at the points
`World.segment_is_free` checks with the same step.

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

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
Vec3 = tuple[float, float, float]

_UNIT_BALL_VOLUME_3D = 4.0 / 3.0 * math.pi
_DIM = 3
# A terminal's relaxed clearance sits this far below its measured clearance, so the terminal itself passes.
_TERMINAL_EPS_M = 0.01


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
    """Vectorised point and segment clearance queries on a World's true geometry.

    Same semantics as `World.is_free` (inside the interior box shrunk by the margin, and at least the margin
    from every surface) but with a margin per point, so that many edges with different terminal allowances
    are checked in one signed-distance call.

    Args:
        world: The world.
        step_m: Largest spacing of the points checked along a segment.
        recovery_rate: See `RRGConfig.terminal_recovery_rate`.
    """

    def __init__(self, world: World, step_m: float, recovery_rate: float) -> None:
        self.world = world
        self.step_m = step_m
        self.recovery_rate = recovery_rate
        self._lo = np.asarray(world.interior_min_enu_m, dtype=np.float64)
        self._hi = np.asarray(world.interior_max_enu_m, dtype=np.float64)
        self._sdf = GroupedSignedDistance(world.obstacle_primitives())

    def clearance_m(self, points_enu_m: FloatArray) -> FloatArray:
        """Returns the clearance of each point: its signed distance, capped by the interior box faces."""
        pts = np.asarray(points_enu_m, dtype=np.float64).reshape(-1, 3)
        box = np.minimum((pts - self._lo).min(axis=1), (self._hi - pts).min(axis=1))
        return np.minimum(self._sdf(pts), box)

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
        """Returns whether each segment a[i] -> b[i] keeps the margin, in one vectorised call.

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
        b = np.asarray(b_enu_m, dtype=np.float64).reshape(-1, 3)
        a = np.broadcast_to(np.asarray(a_enu_m, dtype=np.float64).reshape(-1, 3), b.shape)
        m = len(b)
        if m == 0:
            return np.zeros(0, dtype=bool)
        lengths = np.linalg.norm(b - a, axis=1)
        counts = np.maximum(2, np.ceil(lengths / self.step_m).astype(np.int64) + 1)
        seg = np.repeat(np.arange(m), counts)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        t = (np.arange(len(seg)) - starts[seg]) / (counts[seg] - 1)
        pts = a[seg] + t[:, None] * (b - a)[seg]
        need = np.full(len(seg), float(margin_m))
        if a_clearance_m is not None:
            a_cl = np.broadcast_to(np.asarray(a_clearance_m, dtype=np.float64), (m,))
            need = np.minimum(need, a_cl[seg] + self.recovery_rate * t * lengths[seg])
        if b_clearance_m is not None:
            b_cl = np.broadcast_to(np.asarray(b_clearance_m, dtype=np.float64), (m,))
            need = np.minimum(need, b_cl[seg] + self.recovery_rate * (1.0 - t) * lengths[seg])
        ok = self.points_free(pts, need)
        return np.logical_and.reduceat(ok, starts)


class GroupedSignedDistance:
    """The world's exact signed distance, evaluated one primitive *type* at a time.

    `World.signed_distance` loops over primitives, and at the few hundred points an RRG edge batch holds,
    per-primitive numpy overhead dominates. This evaluates all boxes, all cylinders and all spheres each as
    one broadcast (points x primitives), with the very formulas of `sim_bridge.worlds.primitives` (the tests
    check the two agree to 1e-12 on random points). Unknown primitive types fall back to their own method.

    Args:
        primitives: The world's `obstacle_primitives()`.
    """

    def __init__(self, primitives: tuple[Primitive, ...]) -> None:
        boxes = [p for p in primitives if isinstance(p, Box)]
        cyls = [p for p in primitives if isinstance(p, Cylinder)]
        spheres = [p for p in primitives if isinstance(p, Sphere)]
        floors = [p for p in primitives if isinstance(p, Floor)]
        self._others = [p for p in primitives if not isinstance(p, Box | Cylinder | Sphere | Floor)]
        self._box_c = np.array([b.center_enu_m for b in boxes]).reshape(-1, 3)
        self._box_h = np.array([b.half_size_m for b in boxes]).reshape(-1, 3)
        self._box_cos = np.cos([b.yaw_rad for b in boxes])
        self._box_sin = np.sin([b.yaw_rad for b in boxes])
        self._cyl_c = np.array([c.center_enu_m for c in cyls]).reshape(-1, 3)
        self._cyl_r = np.array([c.radius_m for c in cyls])
        self._cyl_h = np.array([c.half_height_m for c in cyls])
        self._sph_c = np.array([s.center_enu_m for s in spheres]).reshape(-1, 3)
        self._sph_r = np.array([s.radius_m for s in spheres])
        self._floor_z = np.array([f.height_m for f in floors])

    def __call__(self, pts: FloatArray) -> FloatArray:
        """Returns the signed distance (m) of each of the (N, 3) points to the nearest primitive."""
        out = np.full(len(pts), np.inf)
        if len(self._floor_z):
            out = np.minimum(out, pts[:, 2] - self._floor_z.max())
        if len(self._box_c):
            # Component by component on (N, boxes) arrays: fewer temporaries than a stacked (N, boxes, 3).
            dx = pts[:, 0:1] - self._box_c[:, 0]
            dy = pts[:, 1:2] - self._box_c[:, 1]
            c, s = self._box_cos, self._box_sin
            qx = np.abs(c * dx + s * dy) - self._box_h[:, 0]
            qy = np.abs(c * dy - s * dx) - self._box_h[:, 1]
            qz = np.abs(pts[:, 2:3] - self._box_c[:, 2]) - self._box_h[:, 2]
            inside = np.minimum(np.maximum(np.maximum(qx, qy), qz), 0.0)
            np.maximum(qx, 0.0, out=qx)
            np.maximum(qy, 0.0, out=qy)
            np.maximum(qz, 0.0, out=qz)
            sd = np.sqrt(qx * qx + qy * qy + qz * qz) + inside
            out = np.minimum(out, sd.min(axis=1))
        if len(self._cyl_c):
            d_rad = np.hypot(pts[:, 0:1] - self._cyl_c[:, 0], pts[:, 1:2] - self._cyl_c[:, 1]) - self._cyl_r
            d_ax = np.abs(pts[:, 2:3] - self._cyl_c[:, 2]) - self._cyl_h
            sd = np.hypot(np.maximum(d_rad, 0.0), np.maximum(d_ax, 0.0)) + np.minimum(
                np.maximum(d_rad, d_ax), 0.0
            )
            out = np.minimum(out, sd.min(axis=1))
        if len(self._sph_c):
            sd = np.linalg.norm(pts[:, None, :] - self._sph_c[None], axis=-1) - self._sph_r[None]
            out = np.minimum(out, sd.min(axis=1))
        for prim in self._others:
            out = np.minimum(out, prim.signed_distance(pts))
        return out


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
        start = np.asarray(start_enu_m, dtype=np.float64).reshape(3)
        goal = np.asarray(goal_enu_m, dtype=np.float64).reshape(3)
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
        edges: list[tuple[int, int]] = []
        goal_index = -1
        drawn = 0
        free_fraction = -1.0
        pool = np.zeros((0, 3))
        pool_bias = np.zeros(0, dtype=bool)
        gamma = 0.0
        while drawn < cfg.max_samples:
            if goal_index >= 0 and drawn >= cfg.min_samples:
                break
            if len(pool) == 0:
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
                # Every candidate counts as a draw (occupied ones are SampleFree's rejections); bias replaces
                # a candidate by the goal whether or not the candidate was free.
                keep = free | bias
                drawn += cfg.sample_batch - int(keep.sum())
                pool, pool_bias = cand[keep], bias[keep]
                if len(pool) == 0:
                    continue
            x_rand, is_bias = pool[0], bool(pool_bias[0])
            pool, pool_bias = pool[1:], pool_bias[1:]
            drawn += 1
            if is_bias:
                if goal_index >= 0:
                    continue
                x_rand = goal
            d_rand = np.linalg.norm(verts[:n] - x_rand, axis=1)
            i_nearest = int(np.argmin(d_rand))
            dist = float(d_rand[i_nearest])
            if dist < 1e-9:
                continue
            reaches_goal = is_bias and dist <= cfg.steer_m
            if reaches_goal:
                x_new = goal
            else:
                x_new = verts[i_nearest] + (min(cfg.steer_m, dist) / dist) * (x_rand - verts[i_nearest])
            d_new = np.linalg.norm(verts[:n] - x_new, axis=1)
            radius = cfg.steer_m if n < 2 else min(gamma * (math.log(n) / n) ** (1.0 / _DIM), cfg.steer_m)
            near = np.flatnonzero(d_new <= radius)
            near = near[near != i_nearest]
            cand_idx = np.concatenate([[i_nearest], near]).astype(np.int64)
            # The goal joins the graph as soon as a new vertex sees it within eta.
            try_goal = (
                goal_index < 0 and not reaches_goal and float(np.linalg.norm(goal - x_new)) <= cfg.steer_m
            )
            ends = verts[cand_idx]
            ends_cl = allowance[cand_idx]
            if try_goal:
                ends = np.vstack([ends, goal])
                ends_cl = np.append(ends_cl, goal_cl)
            new_cl = goal_cl if reaches_goal else np.nan
            # NaN allowance means "no allowance": substitute the margin, which makes min() a no-op.
            ok = checker.segments_free(
                np.broadcast_to(x_new, ends.shape),
                ends,
                margin,
                np.where(np.isnan(new_cl), margin, new_cl),
                np.where(np.isnan(ends_cl), margin, ends_cl),
            )
            if not ok[0]:
                continue
            j = n
            verts[j] = x_new
            allowance[j] = new_cl
            n += 1
            if reaches_goal:
                goal_index = j
            for k, ok_k in zip(cand_idx, ok[: len(cand_idx)], strict=True):
                if ok_k:
                    edges.append((int(k), j))
            if try_goal and ok[-1]:
                verts[n] = goal
                allowance[n] = goal_cl
                goal_index = n
                edges.append((j, n))
                n += 1
        edge_arr = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        graph = RRGGraph(verts[:n].copy(), edge_arr, goal_index, margin, start_cl, goal_cl)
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
