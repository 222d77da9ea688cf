"""Mission metrics of flown episodes (training/evaluation/mission_metrics.py) and the harness's mission table."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from onboard.testing_models import build_test_encoder
from sim_bridge.worlds import WALL_AHEAD_FACE_Y_M, Box, World, enclosure_walls, make_world
from training.evaluation.difficulty import DIFFICULTY_BINS, UNREACHABLE_BIN, episode_difficulty
from training.evaluation.harness import EpisodeResult, EvalConfig, episode_specs, main
from training.evaluation.mission_metrics import (
    UNKNOWN_BIN,
    episode_mission,
    goal_velocity_m_s,
    mission_markdown,
    mission_progress,
    mission_table,
    path_over_astar,
    time_to_goal_s,
    trajectory_length_m,
)

_LO, _HI = (-5.0, -5.0, 0.0), (5.0, 5.0, 3.0)
SPAWN, GOAL = np.array([-3.0, -3.0, 1.5]), np.array([-3.0, 3.0, 1.5])


def _gap_wall() -> World:
    """A wall across y = 0 from the west wall to x = 1: from SPAWN to GOAL the way is round its end."""
    wall = Box("gap_wall", (-2.0, 0.0, 1.5), (3.0, 0.1, 1.5))
    return World("hand_built", 0, _LO, _HI, enclosure_walls(_LO, _HI), (wall,), has_ceiling=True)


def _line(*points: tuple[float, float]) -> np.ndarray:
    """A trajectory through the given (x, y) points at 1.5 m, 0.1 m steps."""
    p = np.array([[x, y, 1.5] for x, y in points])
    parts = [
        a + np.linspace(0, 1, 1 + math.ceil(np.linalg.norm(b - a) / 0.1))[:, None] * (b - a)
        for a, b in itertools.pairwise(p)
    ]
    return np.vstack(parts)


def test_the_per_episode_metrics_on_hand_computed_numbers() -> None:
    assert trajectory_length_m(_line((0, 0), (3, 0), (3, 4))) == pytest.approx(7.0)
    assert trajectory_length_m(np.zeros((1, 3))) == 0.0 and trajectory_length_m(np.zeros((0, 3))) == 0.0
    assert mission_progress(10.0, 4.0, False) == pytest.approx(0.6)
    assert mission_progress(10.0, 12.0, False) == 0.0  # ended further from the goal than it started
    assert mission_progress(10.0, 9.0, True) == 1.0 and mission_progress(0.0, 0.0, False) == 1.0
    assert math.isnan(mission_progress(math.inf, 3.0, False)) and mission_progress(math.inf, 3.0, True) == 1.0
    assert goal_velocity_m_s(9.0, 4.5, True) == pytest.approx(2.0)
    assert math.isnan(goal_velocity_m_s(9.0, 4.5, False)) and math.isnan(
        goal_velocity_m_s(math.inf, 4.5, True)
    )
    assert path_over_astar(12.0, 10.0, True) == pytest.approx(1.2) and math.isnan(
        path_over_astar(12.0, 10.0, False)
    )
    assert time_to_goal_s(5.5, True) == 5.5 and math.isnan(time_to_goal_s(5.5, False))


def test_progress_is_geodesic_round_a_wall() -> None:
    world = _gap_wall()
    astar_m = episode_difficulty(world, SPAWN, GOAL).astar_length_m
    # Towards the gap at the wall's end: hardly nearer the goal in a straight line, but half the way there.
    to_gap = _line((-3, -3), (1.5, -0.6))
    m = episode_mission(world, SPAWN, GOAL, to_gap, 5.0, reached=False)
    euclidean = 1.0 - np.linalg.norm(to_gap[-1] - GOAL) / np.linalg.norm(SPAWN - GOAL)
    assert euclidean < 0.1 and 0.4 < m["mission_progress"] < 0.55
    # Straight at the goal, stopped against the wall (closer than the margin): halfway in a straight line,
    # but the way round from there is nearly as long as from the spawn.
    at_wall = _line((-3, -3), (-3, -0.25))
    m = episode_mission(world, SPAWN, GOAL, at_wall, 3.0, reached=False)
    assert 1.0 - np.linalg.norm(at_wall[-1] - GOAL) / 6.0 > 0.45 and m["mission_progress"] < 0.15
    assert m["goal_velocity_m_s"] is None  # not reached: JSON null
    assert m["astar_length_m"] == pytest.approx(astar_m) and m["difficulty_bin"] == "hard"
    # Reached, in 8 s: progress 1, and the goal velocity is the A* length over the time.
    flown = _line((-3, -3), (1.4, -0.5), (1.4, 0.5), (-3, 3))
    m = episode_mission(world, SPAWN, GOAL, flown, 8.0, reached=True)
    assert m["mission_progress"] == 1.0 and m["goal_velocity_m_s"] == pytest.approx(astar_m / 8.0)


def test_an_unreachable_goal_has_an_infinite_ratio_and_no_progress() -> None:
    world = make_world("wall_ahead", 0)  # a slab across the whole room: nothing crosses it
    spawn, goal = np.array([0.0, 0.0, 1.5]), np.array([0.0, 6.0, 1.5])
    m = episode_mission(world, spawn, goal, _line((0, 0), (0, 2)), 2.0, reached=False)
    assert math.isinf(m["astar_length_m"]) and math.isinf(m["path_ratio"])
    assert m["difficulty_bin"] == UNREACHABLE_BIN
    assert m["mission_progress"] is None and m["goal_velocity_m_s"] is None


def _record(outcome: str, bin_name: str, **fields: Any) -> dict[str, Any]:
    return {"outcome": outcome, "difficulty_bin": bin_name, **fields}


def test_the_mission_table_overall_and_per_bin() -> None:
    episodes = [
        _record("goal", "straight", astar_length_m=6.0, path_ratio=1.0, time_s=6.0, path_length_m=6.6,
                mission_progress=1.0, goal_velocity_m_s=1.0),
        _record("goal", "straight", astar_length_m=6.2, path_ratio=1.02, time_s=4.0, path_length_m=6.2,
                mission_progress=1.0, goal_velocity_m_s=1.55),
        _record("timeout", "detour", astar_length_m=8.0, path_ratio=1.3, time_s=20.0, path_length_m=5.0,
                mission_progress=0.5, goal_velocity_m_s=None),
        _record("agent_collision", "hard", astar_length_m=10.0, path_ratio=1.6, time_s=3.0, path_length_m=2.0,
                mission_progress=0.1, goal_velocity_m_s=None),
        _record("timeout", UNREACHABLE_BIN, astar_length_m=math.inf, path_ratio=math.inf, time_s=20.0,
                path_length_m=4.0, mission_progress=None, goal_velocity_m_s=None),
    ]  # fmt: skip
    table = mission_table(episodes)
    overall = table["overall"]
    assert (overall["episodes"], overall["goals"], overall["goal_rate"]) == (5, 2, pytest.approx(0.4))
    assert overall["mission_progress"] == {"n": 4, "mean": pytest.approx(0.65), "median": pytest.approx(0.75)}
    assert overall["goal_velocity_m_s"] == {
        "n": 2,
        "mean": pytest.approx(1.275),
        "median": pytest.approx(1.275),
    }
    assert overall["path_over_astar"]["mean"] == pytest.approx((1.1 + 1.0) / 2)
    assert overall["time_to_goal_s"] == {"n": 2, "mean": pytest.approx(5.0), "median": pytest.approx(5.0)}
    assert overall["path_ratio"]["n"] == 4  # the unreachable goal's inf is counted by its bin, not averaged
    bins = table["by_difficulty"]
    assert list(bins) == [*DIFFICULTY_BINS, UNREACHABLE_BIN]  # every bin, the empty ones too
    assert bins["straight"]["goals"] == 2 and bins["mild"]["episodes"] == 0
    assert math.isnan(bins["mild"]["mission_progress"]["mean"])
    assert bins["hard"]["mission_progress"]["mean"] == pytest.approx(0.1)
    assert bins[UNREACHABLE_BIN]["episodes"] == 1 and bins[UNREACHABLE_BIN]["mission_progress"]["n"] == 0
    assert json.loads(json.dumps(table)) is not None  # plain dicts of numbers
    md = "\n".join(mission_markdown(table))
    assert "| all | 5 | 2 | 1.23 (1.16) | 0.65 (0.75) | 1.27 (1.27) | 1.05 (1.05) | 5.0 (5.0) |" in md
    assert "| straight [1, 1.05) | 2 | 2 |" in md and "| hard [1.5, inf) | 1 | 0 |" in md
    assert "mild" not in md.split("|---")[-1]  # no row for an empty bin


def test_records_written_before_the_mission_metrics_still_load_and_aggregate() -> None:
    old = {
        "set": "test", "layout_seed": 1100000, "spawn_enu_m": [0.0, 0.0, 1.5], "goal_enu_m": [0.0, 6.0, 1.5],
        "outcome": "goal", "raw_outcome": "goal", "time_s": 5.0, "timeout_s": 18.0, "distance_m": 6.0,
        "final_goal_distance_m": 0.9, "similarity": None, "collision_geoms": [], "path_length_m": 6.1,
        "positions_enu_m": [], "ticks": 250, "recovery_ticks": 0,
    }  # fmt: skip
    result = EpisodeResult(**old)
    assert result.difficulty_bin == UNKNOWN_BIN and result.mission_progress is None
    table = mission_table([old])
    assert list(table["by_difficulty"])[-1] == UNKNOWN_BIN
    assert (
        table["overall"]["time_to_goal_s"]["mean"] == 5.0 and table["overall"]["mission_progress"]["n"] == 0
    )


def test_the_harness_reports_each_episodes_difficulty_and_the_mission_table(tmp_path: Path) -> None:
    build_test_encoder(tmp_path / "e.onnx")
    out = tmp_path / "eval"
    args = ["--policy", "go-to-goal", "--encoder", str(tmp_path / "e.onnx"), "--out", str(out)]
    args += ["--world", "wall_ahead", "--episodes", "2", "--layouts", "1", "--sets", "test"]
    assert main([*args, "--max-time-s", "1.0", "--no-expert-timing"]) == 0
    saved = json.loads((out / "evaluation.json").read_text())
    episodes = saved["episodes"]
    # The episodes flown are the harness's own draw (what a difficulty survey of a layout family samples).
    _, specs = episode_specs(
        EvalConfig(episodes_per_set=2, layouts_per_set=1, sets=("test",), world_kind="wall_ahead")
    )
    for e, (_, _, spec) in zip(episodes, specs, strict=True):
        np.testing.assert_allclose(e["spawn_enu_m"], spec.spawn_enu_m)
        np.testing.assert_allclose(e["goal_enu_m"], spec.goal_enu_m)
    for e in episodes:
        # A function of the geometry only: the same from the layout, spawn and goal the report names.
        world = make_world("wall_ahead", e["layout_seed"])
        d = episode_difficulty(world, e["spawn_enu_m"], e["goal_enu_m"])
        assert e["path_ratio"] == d.path_ratio and e["difficulty_bin"] == d.difficulty_bin
        across = (e["spawn_enu_m"][1] < WALL_AHEAD_FACE_Y_M) != (e["goal_enu_m"][1] < WALL_AHEAD_FACE_Y_M)
        assert (e["difficulty_bin"] == UNREACHABLE_BIN) == across
        assert e["outcome"] != "goal" and e["goal_velocity_m_s"] is None  # 1 s is not enough for 6 m
        if across:
            assert e["mission_progress"] is None and math.isinf(e["astar_length_m"])
        else:
            assert 0.0 < e["mission_progress"] < 1.0  # pulled towards the goal for 1 s on a flyable line
    # Seed 0's two test episodes: the first on the spawn's side of the slab, the second across it.
    assert [e["difficulty_bin"] == UNREACHABLE_BIN for e in episodes] == [False, True]
    table = saved["mission"]["test"]
    assert table["overall"]["episodes"] == 2 and table["by_difficulty"][UNREACHABLE_BIN]["episodes"] == 1
    assert table["overall"]["mission_progress"]["n"] == 1
    md = (out / "evaluation.md").read_text()
    assert (
        "| difficulty | episodes | goals | path ratio | progress |" in md and "| unreachable | 1 | 0 |" in md
    )
