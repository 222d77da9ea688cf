"""The stuck recovery: refused settings, when it takes over and lets go, and closed loop with the guard."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from onboard.control.collision_guard import CollisionGuard, CollisionGuardConfig
from onboard.control.progress_recovery import ProgressRecovery, ProgressRecoveryConfig
from tests.conftest import pillar_voxel_centres

DT_S = 0.02
A_MAX = 3.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"window_s": 0.0},
        {"min_progress_m": -0.5},
        {"speed_m_s": math.nan},
        {"gain_1_s": math.inf},
        {"duration_s": -1.0},
        {"exit_progress_m": 0.0},
    ],
)
def test_bad_settings_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="progress recovery"):
        ProgressRecoveryConfig(**kwargs)


def test_a_bad_tick_period_is_refused() -> None:
    with pytest.raises(ValueError, match="control_dt_s"):
        ProgressRecovery(ProgressRecoveryConfig(), 0.0)


def test_a_vehicle_that_keeps_closing_in_is_never_taken_over() -> None:
    # 0.4 m/s towards a goal 20 m away: 0.5 m of progress every 1.25 s, inside the 2 s window.
    cfg = ProgressRecoveryConfig(window_s=2.0, min_progress_m=0.5)
    rec = ProgressRecovery(cfg, DT_S)
    goal = np.array([20.0, 0.0, 1.5])
    p, v = np.array([0.0, 0.0, 1.5]), np.array([0.4, 0.0, 0.0])
    agent = np.array([0.0, 0.3, 0.0])
    for _ in range(2000):  # 40 s, 16 m
        out, recovering = rec.step(agent, p, v, goal, A_MAX)
        assert not recovering and out is agent
        p = p + v * DT_S
    assert rec.recoveries == 0 and rec.recovery_ticks == 0


def test_a_hovering_vehicle_is_taken_over_after_the_window_and_let_go_after_the_duration() -> None:
    cfg = ProgressRecoveryConfig(window_s=3.0, duration_s=2.0)
    rec = ProgressRecovery(cfg, DT_S)
    goal = np.array([3.0, 4.0, 1.5])  # 5 m away, in the direction (0.6, 0.8, 0)
    p, v = np.array([0.0, 0.0, 1.5]), np.zeros(3)
    agent = np.array([0.1, -0.2, 0.0])  # a dithering push that moves nothing (the vehicle stays put)
    flags = []
    outs = []
    for _ in range(600):
        out, recovering = rec.step(agent, p, v, goal, A_MAX)
        flags.append(recovering)
        outs.append(out)
    first = flags.index(True)
    assert first == pytest.approx(cfg.window_s / DT_S, abs=1)
    # At rest, the command is gain * speed along the line to the goal.
    np.testing.assert_allclose(outs[first], cfg.gain_1_s * cfg.speed_m_s * np.array([0.6, 0.8, 0.0]))
    # It lasts duration_s, then the agent has the vehicle back for another full window before the next one.
    run = flags[first:].index(False)
    assert run == pytest.approx(cfg.duration_s / DT_S, abs=1)
    second = first + run + flags[first + run :].index(True)
    assert second - (first + run) == pytest.approx(cfg.window_s / DT_S, abs=1)
    assert rec.recoveries == 2
    assert rec.recovery_ticks == sum(flags)


def test_recovery_ends_early_once_the_vehicle_has_closed_in() -> None:
    cfg = ProgressRecoveryConfig(window_s=1.0, duration_s=10.0, exit_progress_m=1.0)
    rec = ProgressRecovery(cfg, DT_S)
    goal = np.array([10.0, 0.0, 1.5])
    p, v = np.array([0.0, 0.0, 1.5]), np.zeros(3)
    ticks = 0
    while not rec.step(np.zeros(3), p, v, goal, A_MAX)[1]:
        ticks += 1
        assert ticks < 100
    # Now the recovery flies: move the vehicle along the line at its commanded speed.
    moved = 0
    while True:
        v = np.array([cfg.speed_m_s, 0.0, 0.0])
        p = p + v * DT_S
        moved += 1
        if not rec.step(np.zeros(3), p, v, goal, A_MAX)[1]:
            break
        assert moved < 200
    assert moved * DT_S * cfg.speed_m_s == pytest.approx(cfg.exit_progress_m, abs=0.05)


def test_near_the_goal_the_recovery_slows_down_instead_of_flying_through_it() -> None:
    cfg = ProgressRecoveryConfig(window_s=0.5)
    rec = ProgressRecovery(cfg, DT_S)
    goal = np.array([0.0, 0.5, 1.5])  # 0.5 m away: a mission with a reach radius below that
    p, v = np.array([0.0, 0.0, 1.5]), np.zeros(3)
    for _ in range(100):
        out, recovering = rec.step(np.zeros(3), p, v, goal, A_MAX)
        if recovering:
            break
    assert recovering
    # Half the distance of the 1 m taper: half the speed.
    np.testing.assert_allclose(out, cfg.gain_1_s * 0.5 * cfg.speed_m_s * np.array([0.0, 1.0, 0.0]))
    # At the goal itself the recovery asks for nothing but to stop.
    out, recovering = rec.step(np.zeros(3), goal, np.array([0.2, 0.0, 0.0]), goal, A_MAX)
    assert recovering
    np.testing.assert_allclose(out, -cfg.gain_1_s * np.array([0.2, 0.0, 0.0]))


def test_a_new_goal_restarts_the_window() -> None:
    cfg = ProgressRecoveryConfig(window_s=1.0)
    rec = ProgressRecovery(cfg, DT_S)
    p, v = np.zeros(3), np.zeros(3)
    for tick in range(200):
        # The mission moves on to a new waypoint every 0.8 s, each one a fresh start.
        goal = np.array([5.0 + tick // 40, 0.0, 0.0])
        assert not rec.step(np.zeros(3), p, v, goal, A_MAX)[1]
    assert rec.recoveries == 0


def test_non_finite_inputs_pass_the_agent_through() -> None:
    rec = ProgressRecovery(ProgressRecoveryConfig(window_s=0.1), DT_S)
    agent = np.array([1.0, 0.0, 0.0])
    for _ in range(50):
        out, recovering = rec.step(agent, np.array([math.nan, 0.0, 0.0]), np.zeros(3), np.ones(3), A_MAX)
        assert out is agent and not recovering
    assert rec.recoveries == 0


def test_the_recovery_command_is_bounded_like_the_agent() -> None:
    rec = ProgressRecovery(ProgressRecoveryConfig(window_s=0.1, gain_1_s=10.0, speed_m_s=2.0), DT_S)
    goal = np.array([0.0, 10.0, 0.0])
    v = np.array([0.0, -3.0, 0.0])  # flying away from the goal fast
    for _ in range(10):
        out, recovering = rec.step(np.zeros(3), np.zeros(3), v, goal, A_MAX)
    assert recovering
    assert np.all(np.abs(out) <= A_MAX) and out[1] == A_MAX


# --- with the collision guard, closed loop on a point mass ------------------------------------------------

VOXEL_M = 0.1


def _stuck_agent_at_a_pillar(recovery: bool) -> tuple[bool, float]:
    """An agent stuck in front of a pillar that hides the goal: it only ever nudges sideways and back.

    Returns whether the point mass came within 1 m of the goal in 20 s, and its closest approach to the
    pillar's surface.
    """
    guard = CollisionGuard(CollisionGuardConfig(), VOXEL_M)
    rec = ProgressRecovery(ProgressRecoveryConfig(), DT_S) if recovery else None
    pillar = pillar_voxel_centres(1.2, 0.4, VOXEL_M)
    goal = np.array([0.0, 4.0, 0.0])
    p, v = np.zeros(3), np.zeros(3)
    closest = math.inf
    for tick in range(1000):
        if tick % 5 == 0:
            guard.update(pillar, p)
        # The agent's fixed point: a dither that holds the vehicle where it is.
        command = np.array([0.3 * math.sin(tick * 0.7), 0.0, 0.0]) - 2.0 * v
        if rec is not None:
            command, _ = rec.step(command, p, v, goal, A_MAX)
        a, _ = guard.filter(command, p, v, A_MAX, goal)
        v = v + a * DT_S
        p = p + v * DT_S
        closest = min(closest, math.hypot(p[0], p[1] - 1.2) - 0.4)
        if np.linalg.norm(goal - p) <= 1.0:
            return True, closest
    return False, closest


def test_the_recovery_takes_a_stuck_agent_round_the_pillar_through_the_guard() -> None:
    reached, closest = _stuck_agent_at_a_pillar(recovery=True)
    assert reached
    assert closest > CollisionGuardConfig().vehicle_radius_m  # the guard still bounded every command
    reached, _ = _stuck_agent_at_a_pillar(recovery=False)
    assert not reached


# --- in the core ----------------------------------------------------------------------------------------


def test_the_core_reports_the_ticks_the_recovery_flies(models: tuple[Path, Path], tmp_path: Path) -> None:
    from onboard.core import CoreConfig, PilotCore
    from onboard.perception.lidar_geometry import LidarGeometry
    from onboard.policy import load_models

    sim_mod = pytest.importorskip("sim_bridge.simulator")
    from sim_bridge.lidar import LidarConfig

    sim = sim_mod.Simulator(sim_mod.SimConfig(lidar=LidarConfig()))
    sim.reset("empty", seed=0, spawn_enu_m=(0.0, 0.0, 1.5), airborne=True)
    meta = tmp_path / "meta.json"
    sim.lidar.write_metadata(meta)
    geometry = LidarGeometry.from_metadata_json(meta)
    policy = load_models(*models)
    goal = np.array([0.0, 5.0, 1.5])
    p, v = np.array([0.0, 0.0, 1.5]), np.zeros(3)

    def ticks_until_recovery(cfg: CoreConfig) -> int | None:
        core = PilotCore(policy, geometry, cfg)
        for tick in range(200):  # 4 s at 50 Hz, the vehicle held in place
            action = core.act(p, v, 0.0, goal)
            if action.recovering:
                # No scan yet, so no obstacle for the guard: the command is the recovery's, towards the goal.
                assert action.accel_enu_m_s2[1] > 0 and abs(action.accel_enu_m_s2[0]) < 1e-9
                return tick
        return None

    tick = ticks_until_recovery(CoreConfig())
    assert tick is not None and tick == pytest.approx(ProgressRecoveryConfig().window_s / 0.02, abs=1)
    assert ticks_until_recovery(CoreConfig(progress_recovery=None)) is None
