"""The harness's wire mode: an in-process episode flown again with the SITL server and the onboard runtime as
separate processes (loopback, free ports), and the side-by-side comparison of the two.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from hil.launch import sim_summary_or_none
from onboard.testing_models import build_go_to_goal_agent, build_test_encoder
from sim_bridge.server import build_arg_parser
from sim_bridge.server_config import parse_args as sim_parse_args
from sim_bridge.summary import SimCollision, SimSummary, write_sim_summary
from tests.conftest import free_udp_ports
from training.agent.rollout import RolloutConfig
from training.evaluation.harness import EvalConfig, evaluate
from training.evaluation.wire import (
    WireConfig,
    WireEpisode,
    compare,
    hausdorff_m,
    max_time_aligned_distance_m,
    path_length_m,
    sitl_collisions,
    sitl_stats,
)


def _wire_episode(times_s: np.ndarray, positions: np.ndarray, outcome: str = "goal") -> WireEpisode:
    return WireEpisode(
        outcome=outcome,
        reason="",
        time_s=float(times_s[-1]),
        timeout_s=20.0,
        distance_m=6.0,
        final_goal_distance_m=0.9,
        collision_geoms=[],
        takeoff_s=5.0,
        mission_start_offset_m=0.0,
        times_s=times_s,
        positions_enu_m=positions,
        wall_s=1.0,
    )


def test_path_figures_on_known_paths() -> None:
    t = np.linspace(0.0, 3.0, 151)
    straight = np.stack([2.0 * t, np.zeros_like(t), np.full_like(t, 1.5)], axis=1)  # 6 m along x at 2 m/s
    assert path_length_m(straight) == pytest.approx(6.0)
    assert path_length_m(straight[:1]) == 0.0
    # The same line 0.3 m to the side: 0.3 m apart everywhere, in shape and at equal time.
    side = straight + np.array([0.0, 0.3, 0.0])
    assert hausdorff_m(straight, side) == pytest.approx(0.3)
    assert max_time_aligned_distance_m(t, straight, t, side) == pytest.approx(0.3)
    # The same line flown half as fast: the same shape (Hausdorff ~0), but 3 m behind at t = 3 s.
    slow = np.stack([1.0 * t, np.zeros_like(t), np.full_like(t, 1.5)], axis=1)
    assert hausdorff_m(straight[:76], slow) < 0.05
    assert max_time_aligned_distance_m(t, straight, t, slow) == pytest.approx(3.0)
    # A detour of 1 m in the middle of the path is what the Hausdorff distance sees.
    detour = side.copy()
    detour[75, 1] = 1.0
    assert hausdorff_m(straight, detour) == pytest.approx(1.0)
    assert math.isnan(hausdorff_m(straight, np.zeros((0, 3))))


def test_comparison_collapses_attributed_collisions_and_fills_every_field() -> None:
    t = np.linspace(0.0, 2.0, 101)
    path = np.stack([t, t, np.full_like(t, 1.5)], axis=1)
    wire = _wire_episode(t, path + 0.1, outcome="collision")
    c = compare("encoder_collision", 2.0, path, 50.0, wire)
    assert c.same_outcome and c.wire_time_to_goal_s is None and c.in_process_time_to_goal_s is None
    assert c.max_path_distance_m == pytest.approx(math.sqrt(3) * 0.1, abs=0.02)
    assert c.start_offset_m == pytest.approx(math.sqrt(3) * 0.1)
    assert c.in_process_path_length_m == pytest.approx(2.0 * math.sqrt(2))
    c = compare("goal", 2.0, path, 50.0, _wire_episode(t, path, outcome="timeout"))
    assert not c.same_outcome and c.in_process_time_to_goal_s == 2.0 and c.wire_time_to_goal_s is None


def test_sitl_summary_gives_pacing_and_collisions_in_time_order(tmp_path: Path) -> None:
    # As latentpilot-sim --summary-json writes it at shutdown (collisions in the order the simulator saw them).
    summary = SimSummary(
        sim_time_s=30.8,
        wall_s=30.8,
        real_time_factor=1.0,
        max_lag_s=1.166,
        lidar_packets=9815,
        collision_count=2,
        collisions=(
            SimCollision(
                t_s=15.38, geom="obstacle_cuboid_b", pos_enu_m=(0.0658, -5.1428, 1.702), speed_m_s=0.4
            ),
            SimCollision(t_s=15.12, geom="wall_south", pos_enu_m=(0.0041, -5.2141, 1.7392), speed_m_s=0.92),
        ),
    )
    write_sim_summary(tmp_path / "sitl_summary.json", summary)
    read = sim_summary_or_none(tmp_path / "sitl_summary.json")
    stats = sitl_stats(read)
    assert stats["realtime_factor"] == 1.0 and stats["max_lag_s"] == 1.166 and stats["collisions"] == 2
    assert stats["sim_s"] == 30.8 and stats["lidar_packets"] == 9815
    assert sitl_collisions(read) == [(15.12, "wall_south"), (15.38, "obstacle_cuboid_b")]
    # No summary (the SITL did not shut down cleanly): no figures, no collisions, not an error.
    missing = sim_summary_or_none(tmp_path / "none.json")
    assert missing is None and sitl_stats(missing) == {} and sitl_collisions(missing) == []


def test_sim_server_takes_a_spawn_and_a_heading() -> None:
    run, _ = sim_parse_args(["--spawn=-1.5,2.25", "--yaw-deg", "90"])
    assert run.spawn_xy_m == (-1.5, 2.25) and run.yaw_deg == 90.0
    assert sim_parse_args([])[0].spawn_xy_m is None
    with pytest.raises(SystemExit):
        build_arg_parser().parse_args(["--spawn", "1,2,3"])


def test_wire_mode_needs_the_agent(tmp_path: Path) -> None:
    build_test_encoder(tmp_path / "e.onnx")
    with pytest.raises(ValueError, match="agent"):
        evaluate("expert", tmp_path / "e.onnx", tmp_path / "eval", config=EvalConfig(wire_episodes=1))


@pytest.mark.slow
@pytest.mark.network
def test_an_episode_in_the_empty_room_goes_to_the_goal_in_process_and_over_the_wire(tmp_path: Path) -> None:
    t0 = time.monotonic()
    build_test_encoder(tmp_path / "e.onnx")
    build_go_to_goal_agent(tmp_path / "a.onnx", a_max_m_s2=3.0)
    ports = free_udp_ports(5)
    config = EvalConfig(
        episodes_per_set=1,
        layouts_per_set=1,
        sets=("test",),
        world_kind="empty",
        rollout=RolloutConfig(),
        wire_episodes=1,
        # Bounded: a stack that cannot reach Offboard in 40 s fails the test instead of hanging it.
        wire=WireConfig(ports=(ports[0], ports[1], ports[2], ports[3], ports[4]), startup_timeout_s=40.0),
    )
    out = tmp_path / "eval"
    report = evaluate("agent", tmp_path / "e.onnx", out, agent_path=tmp_path / "a.onnx", config=config)
    wall_s = time.monotonic() - t0

    saved = json.loads((out / "evaluation.json").read_text())
    assert saved["wire"]["episodes_per_set"] == 1 and len(saved["wire"]["episodes"]) == 1
    row = saved["wire"]["episodes"][0]
    wire, c = row["wire"], row["comparison"]
    assert saved["episodes"][0]["outcome"] == "goal", saved["episodes"][0]
    sitl = wire["sitl"]
    if wire["outcome"] == "wire_error" and (sitl["realtime_factor"] < 0.9 or sitl["max_lag_s"] > 1.0):
        # The onboard runtime needs a real-time autopilot (its state and LiDAR go stale otherwise, and it
        # brakes, holds, lands): on a machine too loaded to give the SITL real time there is nothing to compare.
        pytest.skip(f"this machine could not keep the SITL in real time: {wire['reason']}")
    assert wire["outcome"] == "goal", (
        wire["reason"],
        Path(wire["log_dir"], "onboard.log").read_text()[-3000:],
    )
    assert c["same_outcome"] and saved["wire"]["same_outcome"] == 1
    # Same spawn: the takeoff ends above it (the SITL booted at the spawn, climbed to its altitude).
    assert wire["mission_start_offset_m"] < 0.3 and c["start_offset_m"] < 0.3
    distance = row["wire"]["distance_m"]
    assert 6.0 <= distance <= 7.0
    for length in (c["in_process_path_length_m"], c["wire_path_length_m"]):
        # A straight flight to within 1 m of the goal.
        assert distance - 1.0 - 0.1 < length < distance + 0.5
    for t in (c["in_process_time_to_goal_s"], c["wire_time_to_goal_s"]):
        assert t is not None and 1.0 < t < wire["timeout_s"]
    # The analytic agent flies the same straight line both ways: the paths agree to a few decimetres.
    assert 0.0 <= c["max_path_distance_m"] < 0.5
    assert math.isfinite(c["max_time_aligned_distance_m"]) and c["max_time_aligned_distance_m"] < 1.0
    assert abs(c["in_process_time_s"] - c["wire_time_s"]) < 1.5
    # The onboard runtime's own account: mission completed, ticked at 50 Hz, scans integrated.
    onboard = wire["onboard"]
    assert onboard["reason"] == "mission complete, holding" and onboard["goals_reached"] == 1
    assert onboard["ticks"] > 100 and onboard["scans_integrated"] > 20
    assert onboard["timings_ms"]["tick"]["n"] == onboard["ticks"] and onboard["timings_ms"]["tick"]["p99"] > 0
    assert wire["sitl"]["collisions"] == 0 and wire["sitl"]["realtime_factor"] > 0.5
    # The SITL's figures come from its summary file, not its log.
    assert sim_summary_or_none(Path(wire["log_dir"]) / "sitl_summary.json") is not None
    # A run is flagged degraded exactly when the SITL lagged or the runtime braked on stale inputs.
    lagged = wire["sitl"]["max_lag_s"] > 0.3 or wire["sitl"]["realtime_factor"] < 0.95
    assert bool(wire["degraded"]) == (lagged or bool(onboard["fault_events"])), wire["degraded"]
    # Both processes were stopped and reaped (an exit code exists only for a process that has ended).
    assert set(wire["exit_codes"]) == {"sitl", "onboard"}
    assert all(isinstance(code, int) for code in wire["exit_codes"].values())
    # The wire path is in the JSON (10 Hz) with its times.
    assert len(wire["positions_enu_m"]) == len(wire["times_s"]) > 10
    md = (out / "evaluation.md").read_text()
    assert "## In process vs over the wire" in md and "wire_paths.png" in md
    assert f"| test | {row['layout_seed']} | goal | goal | yes |" in md
    assert (out / "wire_paths.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert report["wire"]["episodes"][0]["comparison"] == c
    assert wall_s < 90.0, f"the wire episode took {wall_s:.0f} s"
