"""The expert: an RRG route on the true geometry, tracked by a state-feedback acceleration law, with commitment.

Command law (what a label is). Each control tick the vehicle is located on its route (the closest point on
the remaining polyline, never behind the progress already made), a *carrot* is taken ``lookahead_m`` further
along the route, and

    v_des = min(v_max, sqrt(2 a_brake d_goal)) * unit(carrot - p)
    a     = clip_norm(k_v (v_des - v), a_max)

with ``d_goal`` the remaining route length. This is the thesis's "first path node through a PD controller"
(4.4.4) with the node replaced by a point a fixed distance ahead, so the command turns smoothly at route
corners instead of jumping when a node is passed, and with the P and D terms on the position error written as
a velocity target (speed bounded by v_max, braking to rest at the goal). The straight chord p -> carrot is
checked collision-free with the route's margin each tick; where a corner hides the carrot, the next route node
is used instead, and where neither is visible the route is invalid and the expert replans at once.

Why not Ruckig. A jerk-limited command (Ruckig from the current acceleration towards the carrot) carries the
previous command as hidden state, while the agent that imitates these labels sees only [z, goal - p, v]
(DESIGN.md): a label that depends on something the agent cannot observe is, for it, noise. The law above is a
function of (p, v, route), and the route is what commitment keeps consistent. Jerk limiting belongs after the
policy, at fly time, where `onboard.control.jerk_limiter.JerkLimiter` applies it to the agent and the expert
alike. |a| <= a_max and |v_des| <= v_max bound the command; the acceleration goes through the same
`onboard.control.accel_to_attitude` conversion as the agent's.

Replanning: every ``replan_period_s`` of the caller's clock, at once when the route becomes invalid, and on
every `Expert.label` call (offline DAgger labelling, where the thesis planned anew each step).

Commitment (the fix for thesis 4.6.1 / figure 4.10). Replanning from scratch draws a new random graph each
time; around a symmetric obstacle the shortest path of each graph passes on a random side, so consecutive
labels point left, right, left, and their mean points into the obstacle. With ``commit=True`` a replan first
re-anchors the current route at the vehicle (vehicle -> closest route point -> the rest of the route,
greedily shortcut) and keeps it while it is *valid* (every segment still free with the route's margin,
recovering from a smaller clearance at the vehicle as the planner's terminals do, and ending at the goal) and
*not much longer* than a fresh plan: ``L_route <= commit_length_factor * L_fresh + commit_length_slack_m``. The
straight-line distance to the goal is a lower bound on any fresh plan, so when the route already satisfies the
bound against it no fresh plan is needed at all (this is most replans). ``commit=False`` is the thesis's
behaviour: every replan adopts the fresh plan.

Failure: when no route exists (planning failed after its attempts and there is no valid route to fall back on)
the command brakes to a hover (``a = -k_v v``) and is flagged ``valid=False``; such labels are to be dropped
(thesis 4.6.1), and the thesis's alternative, repeating the previous command, is what it found unstable.
A failed plan is the expensive case (every attempt draws up to ``max_samples``): by default `Expert.act` tries
again at the next call, as the recorded runs did; ``no_route_retry_s > 0`` waits that long on the caller's clock
before the next try and brakes meanwhile, which bounds the planning cost where a student keeps the vehicle in
states with no route (in the ``baffles`` layouts most of a student's ticks, before the planner's later attempts
sampled the whole interior). `Expert.label` always plans.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from configflags import flag
from onboard.contract import ActionSpec
from sim_bridge.worlds import World
from training.expert.rrg import PlanResult, RRGConfig, RRGPlanner, relaxed_clearance, shortcut_path
from training.expert.rrg_kernels import route_locate, route_track

FloatArray = npt.NDArray[np.float64]

# Points closer than this are the same point (m).
_SAME_POINT_M = 1e-6


@dataclass(frozen=True)
class ExpertConfig:
    """Parameters of the expert.

    Attributes:
        v_max_m_s: Largest commanded speed.
        a_max_m_s2: Largest commanded acceleration magnitude (norm of the 3-D vector).
        velocity_gain_per_s: k_v: acceleration per m/s of velocity error.
        lookahead_m: How far ahead along the route the carrot is.
        goal_brake_accel_m_s2: Deceleration the speed profile plans for on the way into the goal.
        replan_period_s: Replanning period of `Expert.act` (0: replan on every call).
        commit: Keep the previous route while it is valid and not much longer than a fresh one.
        commit_length_factor: Largest ratio of kept route length to fresh plan length.
        commit_length_slack_m: Absolute slack added to that bound (short routes near the goal).
        no_route_retry_s: After `Expert.act` found no route, how long (caller's clock) it brakes before it
            plans again (0: at the next call).
        rrg: Planner parameters.
    """

    v_max_m_s: float = 1.5
    # The agent contract's action scale: the expert's labels are in the range the agent can command.
    a_max_m_s2: float = ActionSpec.a_max_m_s2
    velocity_gain_per_s: float = 2.0
    lookahead_m: float = 1.0
    goal_brake_accel_m_s2: float = 1.0
    replan_period_s: float = 0.5
    commit: bool = True
    commit_length_factor: float = 1.3
    commit_length_slack_m: float = 0.3
    no_route_retry_s: float = field(default=0.0, metadata=flag(aliases=("--expert-retry-s",)))
    rrg: RRGConfig = field(default_factory=RRGConfig)

    def __post_init__(self) -> None:
        """Validates the parameters so a bad configuration fails at construction."""
        positive = {
            "v_max_m_s": self.v_max_m_s,
            "a_max_m_s2": self.a_max_m_s2,
            "velocity_gain_per_s": self.velocity_gain_per_s,
            "lookahead_m": self.lookahead_m,
            "goal_brake_accel_m_s2": self.goal_brake_accel_m_s2,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"ExpertConfig: {name} must be > 0, got {value}")
        for name, value in (
            ("replan_period_s", self.replan_period_s),
            ("no_route_retry_s", self.no_route_retry_s),
        ):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"ExpertConfig: {name} must be >= 0, got {value}")
        if not self.commit_length_factor >= 1.0 or not self.commit_length_slack_m >= 0.0:
            raise ValueError("ExpertConfig: need commit_length_factor >= 1 and commit_length_slack_m >= 0")


@dataclass(frozen=True)
class ExpertCommand:
    """One expert output.

    Attributes:
        accel_enu_m_s2: (3,) commanded acceleration, ENU, gravity not included (zero hovers).
        valid: False when there is no route (the command brakes); drop such labels.
        replanned: A replan happened in this call (a fresh plan, or a decision to keep the route).
        planned: A fresh RRG plan was computed in this call.
        kept_route: The replan kept the committed route.
        route_enu_m: (K, 3) the route followed from here ((0, 3) when there is none).
        target_enu_m: (3,) the point the command steers at (the position itself when there is none).
        planning_time_s: Wall-clock time of this call's fresh plan (0 when none).
    """

    accel_enu_m_s2: FloatArray
    valid: bool
    replanned: bool
    planned: bool
    kept_route: bool
    route_enu_m: FloatArray
    target_enu_m: FloatArray
    planning_time_s: float


@dataclass
class _Route:
    points: FloatArray
    margin_m: float
    goal_clearance_m: float
    cum_m: FloatArray  # arc length at each point
    segment: int = 0  # progress: index of the segment the vehicle was last located on

    @classmethod
    def make(cls, points: FloatArray, margin_m: float, goal_clearance_m: float) -> _Route:
        points = np.ascontiguousarray(points, dtype=np.float64)
        seg_len = np.linalg.norm(np.diff(points, axis=0), axis=1)
        return cls(points, margin_m, goal_clearance_m, np.concatenate([[0.0], np.cumsum(seg_len)]))

    @property
    def length_m(self) -> float:
        return float(self.cum_m[-1])

    def locate(self, p: FloatArray) -> tuple[int, FloatArray, float]:
        """Closest point on the segments from the progress index on: (segment, point, arc length)."""
        px, py, pz = (float(c) for c in p)
        seg, x, y, z, sigma = route_locate(self.points, self.cum_m, self.segment, px, py, pz)
        return seg, np.array([x, y, z]), sigma


def _all_finite(x: FloatArray) -> bool:
    """np.all(np.isfinite(x)) for a (3,) vector, without numpy's per-call overhead (a few us a tick)."""
    x0, x1, x2 = x.tolist()
    return math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2)


class Expert:
    """Privileged expert for one world and one goal: plans with the RRG, commits, commands accelerations.

    Args:
        world: The world (true geometry).
        goal_enu_m: (3,) goal.
        config: Expert parameters.
        rng: Random source of the planner; the expert is deterministic given it and its inputs.
    """

    def __init__(
        self,
        world: World,
        goal_enu_m: npt.ArrayLike,
        config: ExpertConfig | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.world = world
        self.config = config or ExpertConfig()
        self.planner = RRGPlanner(world, self.config.rrg)
        self.checker = self.planner.checker
        self.rng = rng if rng is not None else np.random.default_rng(0)
        cfg = self.config
        # What the tracking kernel (`training.expert.rrg_kernels.route_track`) takes of the command law.
        self._track_params = np.array(
            [
                cfg.lookahead_m,
                cfg.v_max_m_s,
                cfg.goal_brake_accel_m_s2,
                cfg.velocity_gain_per_s,
                cfg.a_max_m_s2,
                _SAME_POINT_M,
            ]
        )
        self.planning_times_s: list[float] = []
        self.plans: list[PlanResult] = []
        self.reset(goal_enu_m)

    # ------------------------------------------------------------------------------------------ public

    def reset(self, goal_enu_m: npt.ArrayLike) -> None:
        """Starts a new episode towards goal_enu_m: forgets the route (planning statistics are kept)."""
        goal = np.asarray(goal_enu_m, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(goal)):
            raise ValueError(f"goal must be finite, got {goal}")
        self.goal_enu_m = goal
        self._goal_clearance_m = self.checker.clearance_at_m(goal)
        self._route: _Route | None = None
        self._last_replan_s = -math.inf
        self._retry_at_s = -math.inf

    @property
    def route_enu_m(self) -> FloatArray:
        """The current route ((0, 3) when there is none)."""
        return np.zeros((0, 3)) if self._route is None else self._route.points.copy()

    def act(
        self, position_enu_m: npt.ArrayLike, velocity_enu_m_s: npt.ArrayLike, time_s: float
    ) -> ExpertCommand:
        """Returns the command for a control tick, replanning on schedule or when the route is invalid.

        Args:
            position_enu_m: (3,) true position.
            velocity_enu_m_s: (3,) true velocity.
            time_s: The caller's clock (sim time), for the replanning schedule.

        Returns:
            The command.
        """
        if self._route is None and time_s < self._retry_at_s:
            p = np.asarray(position_enu_m, dtype=np.float64).reshape(3)
            v = np.nan_to_num(np.asarray(velocity_enu_m_s, dtype=np.float64).reshape(3))
            return self._brake(p, v, replanned=False, planned=False, planning_time_s=0.0)
        due = time_s - self._last_replan_s >= self.config.replan_period_s
        cmd = self._step(position_enu_m, velocity_enu_m_s, time_s, force_replan=due)
        if cmd.replanned and self._route is None:
            self._retry_at_s = time_s + self.config.no_route_retry_s
        return cmd

    def label(self, position_enu_m: npt.ArrayLike, velocity_enu_m_s: npt.ArrayLike) -> ExpertCommand:
        """Labels a state, replanning now (offline DAgger labelling of consecutive states of an episode)."""
        return self._step(position_enu_m, velocity_enu_m_s, self._last_replan_s, force_replan=True)

    # ----------------------------------------------------------------------------------------- helpers

    def _step(
        self, position: npt.ArrayLike, velocity: npt.ArrayLike, time_s: float, force_replan: bool
    ) -> ExpertCommand:
        # Contiguous copies where needed: the kernels are compiled for contiguous arrays.
        p = np.ascontiguousarray(position, dtype=np.float64).reshape(3)
        v = np.ascontiguousarray(velocity, dtype=np.float64).reshape(3)
        if not (_all_finite(p) and _all_finite(v)):
            return self._brake(p, np.nan_to_num(v), replanned=False, planned=False, planning_time_s=0.0)
        replanned = planned = kept = False
        planning_time_s = 0.0
        if force_replan or self._route is None:
            planned, kept, planning_time_s = self._replan(p)
            replanned = True
            self._last_replan_s = time_s
        cmd = self._track(p, v) if self._route is not None else None
        if cmd is None and not replanned:
            # The route went invalid between replans (the vehicle drifted behind a corner): replan now.
            planned, kept, planning_time_s = self._replan(p)
            replanned = True
            self._last_replan_s = time_s
            cmd = self._track(p, v) if self._route is not None else None
        if cmd is None:
            self._route = None
            return self._brake(p, v, replanned, planned, planning_time_s)
        accel, target = cmd
        assert self._route is not None
        return ExpertCommand(
            accel, True, replanned, planned, kept, self._route.points.copy(), target, planning_time_s
        )

    def _brake(
        self, p: FloatArray, v: FloatArray, replanned: bool, planned: bool, planning_time_s: float
    ) -> ExpertCommand:
        accel = self._clip(-self.config.velocity_gain_per_s * v)
        return ExpertCommand(
            accel, False, replanned, planned, False, np.zeros((0, 3)), p.copy(), planning_time_s
        )

    def _clip(self, accel: FloatArray) -> FloatArray:
        norm = float(np.linalg.norm(accel))
        a_max = self.config.a_max_m_s2
        return accel * (a_max / norm) if norm > a_max else accel

    def _plan(self, p: FloatArray) -> PlanResult:
        result = self.planner.plan(p, self.goal_enu_m, self.rng)
        self.planning_times_s.append(result.planning_time_s)
        self.plans.append(result)
        return result

    def _replan(self, p: FloatArray) -> tuple[bool, bool, float]:
        """Replans at p; returns (planned a fresh path, kept the committed route, planning time)."""
        cfg = self.config
        anchored = self._anchored(p) if self._route is not None else None
        fresh: PlanResult | None = None
        keep = False
        if cfg.commit and anchored is not None:
            lower_bound_m = float(np.linalg.norm(self.goal_enu_m - p))
            bound = cfg.commit_length_factor * lower_bound_m + cfg.commit_length_slack_m
            if anchored.length_m <= bound:
                keep = True
            else:
                fresh = self._plan(p)
                keep = not fresh.success or (
                    anchored.length_m <= cfg.commit_length_factor * fresh.length_m + cfg.commit_length_slack_m
                )
        else:
            fresh = self._plan(p)
            # Without commitment a failed plan still falls back on a valid previous route (the thesis
            # repeated the previous command instead).
            keep = not fresh.success and anchored is not None
        if keep:
            self._route = anchored
        elif fresh is not None and fresh.success:
            margin = fresh.margin_m
            self._route = _Route.make(
                fresh.path_enu_m, margin, relaxed_clearance(self._goal_clearance_m, margin)
            )
        else:
            self._route = None
        planning_time_s = fresh.planning_time_s if fresh is not None else 0.0
        return fresh is not None, keep, planning_time_s

    def _anchored(self, p: FloatArray) -> _Route | None:
        """The current route re-anchored at p and shortcut, or None when it is no longer valid."""
        route = self._route
        assert route is not None
        seg, q, _ = route.locate(p)
        chain = [p]
        if np.linalg.norm(q - p) > _SAME_POINT_M:
            chain.append(q)
        rest = route.points[seg + 1 :]
        if np.linalg.norm(rest[0] - chain[-1]) <= _SAME_POINT_M:
            rest = rest[1:]
        pts = np.vstack([np.asarray(chain), rest]) if len(rest) else np.asarray(chain)
        if len(pts) < 2:
            pts = np.vstack([p, self.goal_enu_m])
        margin = route.margin_m
        start_cl = relaxed_clearance(self.checker.clearance_at_m(p), margin)
        if start_cl <= 0.0:
            return None
        n_seg = len(pts) - 1
        a_cl = np.full(n_seg, margin)
        a_cl[0] = start_cl
        b_cl = np.full(n_seg, margin)
        b_cl[-1] = route.goal_clearance_m
        if not bool(np.all(self.checker.segments_free(pts[:-1], pts[1:], margin, a_cl, b_cl))):
            return None
        pts = shortcut_path(self.checker, pts, margin, start_cl, route.goal_clearance_m)
        return _Route.make(pts, margin, route.goal_clearance_m)

    def _track(self, p: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray] | None:
        """The command law of the module docstring; None when no route point ahead is visible from p.

        Located on the route, p becomes the route's progress; the clearance at p less a centimetre (or the
        route's margin) is the allowance of the chords p -> carrot and p -> next node, as at a planner's
        terminal. The law runs in one kernel (`training.expert.rrg_kernels.route_track`).
        """
        route = self._route
        assert route is not None
        seg, ok, accel, target = route_track(
            route.points,
            route.cum_m,
            route.segment,
            p,
            v,
            route.margin_m,
            route.goal_clearance_m,
            self._track_params,
            self.checker.step_m,
            self.checker.recovery_rate,
            *self.checker.geometry,
        )
        route.segment = seg
        return (accel, target) if ok else None
