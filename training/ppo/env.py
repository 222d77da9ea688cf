"""A gymnasium environment around the in-process simulator and the onboard core: one step = one control tick.

Nothing of the flying code is forked (DESIGN.md, dependency rules). An episode is a
:class:`training.agent.rollout.Flight` of the rollout engine, the same object DAgger and the evaluation harness
fly: the reset at a spawn drawn by the thesis 4.5.2 rules on a train-split layout, every LiDAR frame through
``onboard.core.PilotCore.integrate_scan`` (onboard TSDF, binarisation, encoder), the observation from the core's
``ObservationBuilder`` (the agent contract's layout), and the ends: collision, goal radius 1 m, 3 s per metre of
spawn-goal distance (thesis 4.5.4). The action is the normalised acceleration ``u`` in [-1, 1]^3 that the agent's
tanh outputs; it is scaled by the contract's ``a_max_m_s2`` and converted to the attitude setpoint by the
core's ``accel_to_attitude`` parameters, exactly as ``PilotCore.act`` does with the agent's output.

Reward (thesis 4.5.5, eq. 4.28-4.33), per control tick::

    r = r_goal + r_collision + x^T Q x + u^T R u + alpha * delta_obstacle

* ``r_goal`` = +100 on the tick the vehicle enters the goal sphere (eq. 4.28), ``r_collision`` = -100 on a
  collision (eq. 4.29): the thesis values.
* ``x = [position - goal, velocity]`` (ENU, m and m/s, true state), ``Q`` diagonal and <= 0 (eq. 4.30).
* ``u`` the normalised action (the agent's output, in [-1, 1]), ``R`` diagonal and <= 0 (eq. 4.31).
* ``delta_obstacle`` (eq. 4.32): the thesis searches a neighbourhood of 1 m in the x-y plane and 0.6 m in z
  around the MAV for occupied voxels and calls delta "the distance to the closest object" with alpha < 0; a
  negative weight on a distance would reward hugging obstacles, so delta is read here as the *closeness*
  ``reach_xy_m - d`` of the nearest observed occupied voxel of the vehicle's own TSDF inside that box (0 when
  there is none). Unknown voxels do not count (they are occupied only for the encoder, thesis 3.5.1).

The thesis does not publish Q, R and alpha. The dense weights here are per *second* of flight (each tick adds
``weight * dt``), so they do not change meaning with the control rate; see :class:`RewardConfig` for the
values and the reasoning behind their sizes. Timeouts are truncations (time is not observed), collisions and
goals terminations.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from onboard.core import PilotCore
from onboard.policy import InferenceError, Policy, load_models
from sim_bridge.worlds import make_world, seeds_for
from training.agent.rollout import EpisodeSpec, Flight, RolloutConfig, RolloutEngine, sample_episode

FloatArray = npt.NDArray[np.float64]
ObsArray = npt.NDArray[np.float32]

REWARD_TERMS: tuple[str, ...] = ("goal", "collision", "state", "input", "obstacle")
"""Names of the eq. 4.33 terms reported in ``info["reward_terms"]``."""


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the thesis reward (eq. 4.28-4.33).

    Sizes (thesis values are given only for the two sparse terms): at 6.5 m from the goal the state term costs
    ~2 per second, so hovering until the 3 s/m timeout totals about -40 and a typical 8 s flight to the goal
    about -7; a collision (-100) therefore always scores below a timeout, and a goal (+100) far above both.
    Moving towards the goal at 1 m/s from 4 m gains ~0.4 per second over standing still (the dense "progress"
    signal of the quadratic state penalty). The velocity and input penalties are an order smaller (the thesis
    raised them "to ensure a more stable flight"); the obstacle term costs 1 per second spent 0.5 m from a
    surface.

    Attributes:
        goal: r_goal on entering the goal sphere (eq. 4.28).
        collision: r_collision on a collision (eq. 4.29).
        q_position_per_s: diagonal of Q for ``position - goal`` (x, y, z), per m^2 per second, <= 0.
        q_velocity_per_s: diagonal of Q for the velocity (x, y, z), per (m/s)^2 per second, <= 0.
        r_input_per_s: diagonal of R for the normalised action u (x, y, z), per second, <= 0.
        alpha_per_s: alpha of eq. 4.32, per metre of closeness per second, <= 0.
        reach_xy_m: half-size of the obstacle search box in x and y (thesis: 1 m); also the distance at
            which the closeness is 0.
        reach_z_m: half-size of the box in z (thesis: 0.6 m).
    """

    goal: float = 100.0
    collision: float = -100.0
    q_position_per_s: tuple[float, float, float] = (-0.05, -0.05, -0.05)
    q_velocity_per_s: tuple[float, float, float] = (-0.05, -0.05, -0.05)
    r_input_per_s: tuple[float, float, float] = (-0.05, -0.05, -0.05)
    alpha_per_s: float = -2.0
    reach_xy_m: float = 1.0
    reach_z_m: float = 0.6

    def __post_init__(self) -> None:
        """Validates the signs the thesis requires (eq. 4.30-4.32: penalties only)."""
        dense = (*self.q_position_per_s, *self.q_velocity_per_s, *self.r_input_per_s, self.alpha_per_s)
        if len(self.q_position_per_s) != 3 or len(self.q_velocity_per_s) != 3 or len(self.r_input_per_s) != 3:
            raise ValueError("Q and R diagonals have three entries per block")
        if any(not math.isfinite(w) or w > 0.0 for w in dense):
            raise ValueError("Q, R and alpha must be finite and <= 0 (thesis eq. 4.30-4.32)")
        if not self.reach_xy_m > 0.0 or not self.reach_z_m > 0.0:
            raise ValueError("reach_xy_m and reach_z_m must be positive")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (for the history and the exported contract)."""
        return {
            "goal": self.goal,
            "collision": self.collision,
            "q_position_per_s": list(self.q_position_per_s),
            "q_velocity_per_s": list(self.q_velocity_per_s),
            "r_input_per_s": list(self.r_input_per_s),
            "alpha_per_s": self.alpha_per_s,
            "reach_xy_m": self.reach_xy_m,
            "reach_z_m": self.reach_z_m,
        }


def thesis_reward(
    weights: RewardConfig,
    *,
    reached_goal: bool,
    collided: bool,
    position_minus_goal_enu_m: npt.ArrayLike,
    velocity_enu_m_s: npt.ArrayLike,
    action_u: npt.ArrayLike,
    obstacle_closeness_m: float,
    dt_s: float,
) -> tuple[float, dict[str, float]]:
    """Eq. 4.33 for one tick: ``r_goal + r_collision + x^T Q x + u^T R u + alpha delta``.

    Args:
        weights: the weights.
        reached_goal: the vehicle entered the goal sphere on this tick.
        collided: the vehicle collided on this tick.
        position_minus_goal_enu_m: (3,) epsilon of eq. 4.30 (mav - goal).
        velocity_enu_m_s: (3,) velocity.
        action_u: (3,) normalised action in [-1, 1].
        obstacle_closeness_m: delta of eq. 4.32 (see the module docstring), >= 0.
        dt_s: the tick's duration (the dense weights are per second).

    Returns:
        The total and each term by name (``REWARD_TERMS``).
    """
    eps = np.asarray(position_minus_goal_enu_m, dtype=np.float64).reshape(3)
    vel = np.asarray(velocity_enu_m_s, dtype=np.float64).reshape(3)
    u = np.asarray(action_u, dtype=np.float64).reshape(3)
    q_position, q_velocity = np.asarray(weights.q_position_per_s), np.asarray(weights.q_velocity_per_s)
    state_per_s = float(eps @ (q_position * eps) + vel @ (q_velocity * vel))
    terms = {
        "goal": weights.goal if reached_goal else 0.0,
        "collision": weights.collision if collided else 0.0,
        "state": dt_s * state_per_s,
        "input": dt_s * float(u @ (np.asarray(weights.r_input_per_s) * u)),
        "obstacle": dt_s * weights.alpha_per_s * max(0.0, float(obstacle_closeness_m)),
    }
    return float(sum(terms.values())), terms


def nearest_occupied_m(
    distances_m: npt.NDArray[np.floating],
    weights: npt.NDArray[np.floating],
    origin_enu_m: npt.ArrayLike,
    voxel_size_m: float,
    occupancy_threshold_m: float,
    position_enu_m: npt.ArrayLike,
    reach_xy_m: float,
    reach_z_m: float,
) -> float:
    """Distance (m) from a point to the nearest observed occupied voxel centre inside a box around it.

    Occupied means observed (weight > 0) with a truncated distance below the occupancy threshold, the
    binarisation rule of the encoder's input (thesis 3.5.1) without its unknown-as-occupied part.

    Args:
        distances_m: (z, y, x) TSDF distances.
        weights: (z, y, x) TSDF weights (0 = never observed).
        origin_enu_m: ENU position of the grid's outer corner.
        voxel_size_m: voxel edge.
        occupancy_threshold_m: distances below this are occupied.
        position_enu_m: (3,) the point (the vehicle).
        reach_xy_m: half-size of the box in x and y.
        reach_z_m: half-size of the box in z.

    Returns:
        The distance, or +inf when no occupied voxel lies in the box.
    """
    p = np.asarray(position_enu_m, dtype=np.float64).reshape(3)
    o = np.asarray(origin_enu_m, dtype=np.float64).reshape(3)
    reach = np.array([reach_xy_m, reach_xy_m, reach_z_m])
    lo = np.floor((p - reach - o) / voxel_size_m).astype(int)
    hi = np.floor((p + reach - o) / voxel_size_m).astype(int) + 1
    shape_xyz = distances_m.shape[::-1]
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, shape_xyz)
    if np.any(lo >= hi):
        return math.inf
    window = (slice(lo[2], hi[2]), slice(lo[1], hi[1]), slice(lo[0], hi[0]))
    occupied = (np.asarray(weights)[window] > 0.0) & (np.asarray(distances_m)[window] < occupancy_threshold_m)
    if not occupied.any():
        return math.inf
    k, j, i = np.nonzero(occupied)
    centres = o + (np.stack([i + lo[0], j + lo[1], k + lo[2]], axis=1) + 0.5) * voxel_size_m
    offsets = centres - p
    inside = np.all(np.abs(offsets) <= reach, axis=1)
    if not inside.any():
        return math.inf
    return float(np.min(np.linalg.norm(offsets[inside], axis=1)))


def obstacle_closeness_m(core: PilotCore, position_enu_m: npt.ArrayLike, weights: RewardConfig) -> float:
    """Delta of eq. 4.32 from the core's own TSDF: ``reach_xy_m - d`` of the nearest occupied voxel, >= 0."""
    tsdf = core.tsdf
    d = nearest_occupied_m(
        tsdf.distances_m(),
        tsdf.weights(),
        tsdf.origin_enu_m,
        tsdf.config.voxel_size_m,
        tsdf.config.occupancy_threshold_m,
        position_enu_m,
        weights.reach_xy_m,
        weights.reach_z_m,
    )
    return max(0.0, weights.reach_xy_m - d) if math.isfinite(d) else 0.0


@dataclass(frozen=True)
class EnvConfig:
    """Which episodes the environment draws, their rules, and the reward.

    Attributes:
        world_kind: layout family ("room": thesis 4.5.2).
        split: seed split of the layouts ("train" for training; never "test").
        layouts: size of the pool of consecutive layout seeds episodes are drawn from (a new layout nearly
            every episode, thesis 5.3.6).
        layout_offset: offset of the pool's first seed in the split's range.
        rollout: episode rules (control rate, goal radius, 3 s/m timeout, cap, which state the agent sees).
        reward: the thesis reward weights.
    """

    world_kind: str = "room"
    split: str = "train"
    layouts: int = 10_000
    layout_offset: int = 0
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        """Validates."""
        if self.layouts < 1:
            raise ValueError(f"layouts must be >= 1, got {self.layouts}")
        seeds_for(self.split, self.layouts, self.layout_offset)  # raises on an unknown split or a bad range


class LatentPilotEnv(gym.Env[ObsArray, npt.NDArray[np.float32]]):
    """One onboard control tick per step: observation of the agent contract in, normalised acceleration out.

    Args:
        encoder_path: encoder.onnx (perception; the latent in the observation).
        agent_path: an agent.onnx whose contract lays out the observation and gives a_max (its network is not
            used to act; the action comes from ``step``).
        config: episodes, rules and reward.
        specs: fixed episodes to cycle through instead of sampled ones (tests, hand-built situations).
        threads: onnxruntime intra-op threads per session.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's class attribute)

    def __init__(
        self,
        encoder_path: str | os.PathLike[str],
        agent_path: str | os.PathLike[str],
        config: EnvConfig | None = None,
        specs: Sequence[EpisodeSpec] | None = None,
        threads: int = 1,
    ) -> None:
        super().__init__()
        self.config = config or EnvConfig()
        self.policy: Policy = load_models(Path(encoder_path), Path(agent_path), threads=threads)
        self.engine = RolloutEngine(self.config.rollout)
        self.a_max_m_s2 = float(self.policy.agent.a_max_m_s2)
        size = self.policy.observation.size
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self._specs = list(specs) if specs is not None else None
        self._spec_index = 0
        self._layout_seeds = seeds_for(self.config.split, self.config.layouts, self.config.layout_offset)
        self.flight: Flight | None = None
        self._obs: ObsArray = np.zeros(size, dtype=np.float32)
        self._brake_next = False
        self._return = 0.0
        self._terms_sum: dict[str, float] = {}

    # ------------------------------------------------------------------------------------------ episodes

    def _next_spec(self) -> EpisodeSpec:
        if self._specs is not None:
            spec = self._specs[self._spec_index % len(self._specs)]
            self._spec_index += 1
            return spec
        seed = self._layout_seeds[int(self.np_random.integers(len(self._layout_seeds)))]
        return sample_episode(make_world(self.config.world_kind, seed), self.np_random)

    def _observe(self) -> ObsArray:
        assert self.flight is not None
        try:
            self._obs = self.flight.observation()
            self._brake_next = False
        except InferenceError:
            # As in flight: an untrusted observation is never acted on; the next tick brakes and the agent is
            # shown the last good observation.
            self._brake_next = True
        return self._obs.copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsArray, dict[str, Any]]:
        """Starts an episode: a new spec (sampled on the train split, or the next fixed one), the first tick.

        Args:
            seed: reseeds the episode sampler (gymnasium convention).
            options: ``{"spec": EpisodeSpec}`` flies that episode instead.
        """
        super().reset(seed=seed)
        spec = options["spec"] if options and "spec" in options else self._next_spec()
        self.flight = self.engine.start(self.policy, spec)
        if self.flight.begin_tick() is not None:
            raise ValueError("the episode ended at its spawn (spawn inside the goal sphere or colliding)")
        self._brake_next = False
        self._return = 0.0
        self._terms_sum = dict.fromkeys(REWARD_TERMS, 0.0)
        obs = self._observe()
        return obs, {"layout_seed": spec.world.seed, "distance_m": self.flight.distance_m}

    def step(self, action: npt.ArrayLike) -> tuple[ObsArray, float, bool, bool, dict[str, Any]]:
        """Applies one setpoint for one control period and returns the next tick's observation and reward.

        Args:
            action: (3,) normalised acceleration; clipped to [-1, 1] as the agent's tanh bounds it.

        Returns:
            observation, reward (eq. 4.33), terminated (goal or collision), truncated (timeout), info with the
            ``reward_terms`` of the tick, ``outcome`` (None while flying) and, at the end, the episode's
            ``episode_terms`` and ``is_success``.
        """
        flight = self.flight
        if flight is None:
            raise RuntimeError("step() before reset() or after the episode ended")
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(3), -1.0, 1.0)
        braked = self._brake_next
        if braked:
            flight.apply(flight.brake())
        else:
            flight.apply(flight.command(u * self.a_max_m_s2))
        outcome = flight.begin_tick()
        truth = flight.truth
        weights = self.config.reward
        reward, terms = thesis_reward(
            weights,
            reached_goal=outcome == "goal",
            collided=outcome == "collision",
            position_minus_goal_enu_m=truth.position_enu_m - flight.goal_enu_m,
            velocity_enu_m_s=truth.velocity_enu_m_s,
            action_u=np.zeros(3) if braked else u,
            obstacle_closeness_m=obstacle_closeness_m(flight.core, truth.position_enu_m, weights),
            dt_s=flight.dt_s,
        )
        self._return += reward
        for k, v in terms.items():
            self._terms_sum[k] += v
        obs = self._observe()
        info: dict[str, Any] = {"reward_terms": terms, "outcome": outcome, "braked": braked}
        if outcome is not None:
            info["is_success"] = outcome == "goal"
            info["episode_terms"] = dict(self._terms_sum)
            info["episode_return"] = self._return
            info["episode_time_s"] = flight.elapsed_s
            self.flight = None
        return obs, reward, outcome in ("goal", "collision"), outcome == "timeout", info
