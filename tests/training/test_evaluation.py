"""The evaluation harness: the thesis 4.5.4 collision rule, outcome tables, timing, plots."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from onboard.policy import load_models
from onboard.testing_models import build_go_to_goal_agent, build_test_decoder, build_test_encoder
from sim_bridge.worlds import make_world, seeds_for
from training.agent.rollout import EpisodeSpec, RolloutConfig, RolloutEngine, ScanWindow, cut_window
from training.evaluation import harness
from training.evaluation.collisions import (
    AGENT_COLLISION,
    ENCODER_COLLISION,
    classify_collision,
    window_similarity,
    xnor_similarity,
)
from training.evaluation.harness import EvalConfig, evaluate, main


def _obstacle_window() -> np.ndarray:
    """A (3, 10, 10) neighbourhood: free, with a 3 x 4 obstacle in front of the vehicle."""
    w = np.zeros((3, 10, 10), np.uint8)
    w[:, 7:10, 3:7] = 1
    return w


def test_identical_input_and_decoded_neighbourhoods_are_agent_caused() -> None:
    windows = [_obstacle_window() for _ in range(5)]
    sim = xnor_similarity(windows, [w.astype(np.float32) for w in windows])
    assert sim == 1.0
    assert classify_collision(sim) == AGENT_COLLISION


def test_decoded_neighbourhood_missing_the_obstacle_is_encoder_caused() -> None:
    inputs = [_obstacle_window() for _ in range(5)]
    # The decoder reconstructs free space where the obstacle is (probabilities, not binary).
    decoded = [np.full((3, 10, 10), 0.1, np.float32) for _ in range(5)]
    sim = xnor_similarity(inputs, decoded)
    # 36 of 300 voxels per step are the obstacle: 88 % agreement -> agent; a bigger miss is needed.
    assert sim == pytest.approx(1 - 36 / 300)
    assert classify_collision(sim) == AGENT_COLLISION
    big = [np.zeros((3, 10, 10), np.uint8) for _ in range(5)]
    for w in big:
        w[:, 5:10, :] = 1  # a wall filling half the neighbourhood
    sim = xnor_similarity(big, decoded)
    assert sim == pytest.approx(0.5)
    assert classify_collision(sim) == ENCODER_COLLISION
    # The threshold is the thesis's 85 %: just above is agent-caused, just below encoder-caused.
    assert classify_collision(0.851) == AGENT_COLLISION and classify_collision(0.849) == ENCODER_COLLISION


def test_similarity_is_the_mean_over_all_steps_and_nan_without_steps() -> None:
    good = _obstacle_window()
    bad = 1 - good
    assert xnor_similarity([good, good, good, good, bad], [good] * 5) == pytest.approx(0.8)
    assert np.isnan(xnor_similarity([], []))
    assert classify_collision(float("nan")) == ENCODER_COLLISION
    with pytest.raises(ValueError):
        xnor_similarity([good], [good, good])


def test_cut_window_pads_outside_the_grid_as_occupied() -> None:
    grid = np.zeros((16, 64, 64), np.uint8)
    assert cut_window(grid, (6, 27, 27)).sum() == 0
    corner = cut_window(grid, (-1, -5, -5))  # hangs over three faces of the grid
    assert corner.shape == (3, 10, 10)
    assert corner[0].all() and corner[:, :5].all() and corner[:, :, :5].all()
    assert corner[1:, 5:, 5:].sum() == 0


def test_window_similarity_decodes_each_latent_and_cuts_the_same_voxels(tmp_path: Path) -> None:
    build_test_encoder(tmp_path / "e.onnx")
    build_go_to_goal_agent(tmp_path / "a.onnx")
    build_test_decoder(tmp_path / "d.onnx")
    policy = load_models(tmp_path / "e.onnx", tmp_path / "a.onnx", tmp_path / "d.onnx")
    assert policy.decoder is not None
    z = np.random.default_rng(0).normal(size=50).astype(np.float32)
    decoded = policy.decoder.decode(z)
    corner = (6, 27, 27)
    exact = (cut_window(decoded, corner) >= 0.5).astype(np.uint8)
    window = ScanWindow(exact, z, corner)
    assert window_similarity([window] * 5, policy.decoder) == 1.0
    flipped = ScanWindow(1 - exact, z, corner)
    assert window_similarity([flipped], policy.decoder) == 0.0


def test_a_collision_in_flight_is_classified(tmp_path: Path) -> None:
    # The go-to-goal agent ignores its latent and flies straight into the pillar (y = 3.5 m from the spawn).
    build_test_encoder(tmp_path / "e.onnx")
    build_go_to_goal_agent(tmp_path / "a.onnx", kp_1_s2=2.0, kd_1_s=1.0)
    build_test_decoder(tmp_path / "d.onnx")
    policy = load_models(tmp_path / "e.onnx", tmp_path / "a.onnx", tmp_path / "d.onnx")
    assert policy.decoder is not None
    engine = RolloutEngine(RolloutConfig(max_time_s=6.0))
    spec = EpisodeSpec(make_world("pillar", 0), np.array([0.0, 0.0, 1.5]), np.array([0.0, 7.0, 1.5]), 3, 4)
    rec = engine.fly(policy, spec, beta=0.0)
    assert rec.outcome == "collision" and "pillar" in rec.collision_geoms
    assert len(rec.windows) == 5
    # At impact the pillar fills the front of the input neighbourhood (observed, not merely unknown).
    assert all(w.occupancy.shape == (3, 10, 10) for w in rec.windows)
    assert rec.windows[-1].occupancy[:, 7:, :].mean() > 0.3
    sim = window_similarity(rec.windows, policy.decoder)
    assert 0.0 <= sim <= 1.0
    assert classify_collision(sim) in (AGENT_COLLISION, ENCODER_COLLISION)


def test_harness_on_two_expert_episodes_writes_json_markdown_and_plots(tmp_path: Path) -> None:
    build_test_encoder(tmp_path / "e.onnx")
    build_test_decoder(tmp_path / "d.onnx")
    config = EvalConfig(episodes_per_set=2, layouts_per_set=2, rollout=RolloutConfig(max_time_s=2.5))
    out = tmp_path / "eval"
    report = evaluate("expert", tmp_path / "e.onnx", out, decoder_path=tmp_path / "d.onnx", config=config)
    saved = json.loads((out / "evaluation.json").read_text())
    assert saved["outcomes"] == report["outcomes"]
    assert set(saved["outcomes"]) == {"train", "test"}
    for table in saved["outcomes"].values():
        assert table["episodes"] == 2
        assert sum(table["counts"].values()) == 2
        assert sum(table["percent"].values()) == pytest.approx(100.0)
        assert set(table["counts"]) == {"goal", "agent_collision", "encoder_collision", "timeout"}
    # Train and test layouts come from disjoint seed ranges.
    assert not set(saved["layout_seeds"]["train"]) & set(saved["layout_seeds"]["test"])
    assert len(saved["episodes"]) == 4
    # The four timing rows were all measured in this run.
    for key in ("tsdf", "encoder", "agent", "expert_planning", "expert_tick"):
        assert saved["timing"][key]["n"] > 0 and saved["timing"][key]["mean_ms"] > 0.0
    md = (out / "evaluation.md").read_text()
    assert "| Reached Goals | Agent-Caused Collisions | Encoder-Caused Collisions | Timeouts |" in md
    assert "## Train layouts" in md and "## Test layouts" in md and "TSDF creation" in md
    for s in ("train", "test"):
        png = out / f"trajectories_{s}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"trajectories_{s}.png" in md


def test_episodes_flown_by_worker_processes_are_those_flown_in_one(tmp_path: Path) -> None:
    build_test_encoder(tmp_path / "e.onnx")
    build_test_decoder(tmp_path / "d.onnx")
    runs = {}
    for workers in (1, 2):
        config = EvalConfig(
            episodes_per_set=3, layouts_per_set=2, sets=("test",), rollout=RolloutConfig(max_time_s=2.0),
            workers=workers,
        )  # fmt: skip
        # The expert: its placeholder agent lives in a temporary directory that the workers must open too.
        runs[workers] = evaluate(
            "expert",
            tmp_path / "e.onnx",
            tmp_path / f"w{workers}",
            decoder_path=tmp_path / "d.onnx",
            config=config,
        )
    serial, parallel = runs[1], runs[2]
    assert parallel["config"]["workers"] == 2
    # Each episode is a pure function of its seeds: the same paths, in the same order, whoever flew them.
    assert [e["layout_seed"] for e in parallel["episodes"]] == [e["layout_seed"] for e in serial["episodes"]]
    for a, b in zip(serial["episodes"], parallel["episodes"], strict=True):
        assert a["outcome"] == b["outcome"] and a["ticks"] == b["ticks"]
        np.testing.assert_allclose(a["positions_enu_m"], b["positions_enu_m"], atol=1e-6)
    assert parallel["outcomes"] == serial["outcomes"]
    assert parallel["timing"]["tsdf"]["n"] == serial["timing"]["tsdf"]["n"] > 0
    assert "processes at once" in (tmp_path / "w2" / "evaluation.md").read_text()
    assert "processes at once" not in (tmp_path / "w1" / "evaluation.md").read_text()


def test_an_interrupted_evaluation_resumes_where_it_stopped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    build_test_encoder(tmp_path / "e.onnx")
    build_go_to_goal_agent(tmp_path / "a.onnx")
    config = EvalConfig(
        episodes_per_set=3, layouts_per_set=2, sets=("test",), rollout=RolloutConfig(max_time_s=2.0),
        expert_alongside=False,
    )  # fmt: skip
    models = (tmp_path / "e.onnx", tmp_path / "run")
    whole = evaluate(
        "agent", tmp_path / "e.onnx", tmp_path / "whole", agent_path=tmp_path / "a.onnx", config=config
    )

    def stop_after_two(line: str) -> None:
        if line.startswith("test 2/3"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        evaluate("agent", *models, agent_path=tmp_path / "a.onnx", config=config, log=stop_after_two)
    log_file = tmp_path / "run" / "episodes.jsonl"
    assert len(log_file.read_text().splitlines()) == 1 + 2  # the identity and the two finished episodes
    with log_file.open("a") as f:
        f.write('{"index": 2, "res')  # a write the kill tore: dropped, the episode flown again
    lines: list[str] = []
    resumed = evaluate("agent", *models, agent_path=tmp_path / "a.onnx", config=config, log=lines.append)
    assert lines[0].startswith("resuming: 2 of 3 episodes") and len(lines) == 2  # only the third flew
    assert resumed["resumed_episodes"] == 2 and whole["resumed_episodes"] == 0
    assert resumed["episodes"] == whole["episodes"] and resumed["outcomes"] == whole["outcomes"]
    assert resumed["timing"]["tsdf"]["n"] == whole["timing"]["tsdf"]["n"]
    assert len(log_file.read_text().splitlines()) == 1 + 3

    # Other settings in the same directory would mix two runs: refused, unless asked to start again.
    other = replace(config, seed=1)
    with pytest.raises(ValueError, match="config"):
        evaluate("agent", *models, agent_path=tmp_path / "a.onnx", config=other)
    again = evaluate("agent", *models, agent_path=tmp_path / "a.onnx", config=other, resume=False)
    assert again["resumed_episodes"] == 0 and again["config"]["seed"] == 1
    # So would other code: after a commit the same models may fly differently.
    monkeypatch.setattr(harness, "_code_revision", lambda: "another-commit")
    with pytest.raises(ValueError, match="code_revision"):
        evaluate("agent", *models, agent_path=tmp_path / "a.onnx", config=other)


def test_cli_evaluates_an_agent_without_a_decoder(tmp_path: Path) -> None:
    build_test_encoder(tmp_path / "e.onnx")
    build_go_to_goal_agent(tmp_path / "a.onnx")
    out = tmp_path / "eval"
    args = ["--policy", "agent", "--encoder", str(tmp_path / "e.onnx"), "--agent", str(tmp_path / "a.onnx")]
    args += ["--out", str(out), "--episodes", "1", "--layouts", "1", "--sets", "test", "--max-time-s", "1.0"]
    assert main([*args, "--layout-offset", "7"]) == 0
    saved = json.loads((out / "evaluation.json").read_text())
    # --layout-offset moves the layouts along the split's range: the 8th test layout, not the first.
    assert saved["layout_seeds"]["test"] == list(seeds_for("test", 1, offset=7))
    assert saved["layout_seeds"]["test"] != list(seeds_for("test", 1))
    assert saved["episodes"][0]["layout_seed"] == saved["layout_seeds"]["test"][0]
    assert saved["collisions_classified"] is False
    assert set(saved["outcomes"]["test"]["counts"]) == {"goal", "collision", "timeout"}
    assert "not classified" in (out / "evaluation.md").read_text()


def test_the_report_counts_what_the_stuck_recovery_flew(tmp_path: Path) -> None:
    # An agent that only ever brakes (no pull to the goal): stuck wherever it spawns.
    build_test_encoder(tmp_path / "e.onnx")
    build_go_to_goal_agent(tmp_path / "a.onnx", kp_1_s2=0.0, kd_1_s=2.0)
    args = ["--policy", "agent", "--encoder", str(tmp_path / "e.onnx"), "--agent", str(tmp_path / "a.onnx")]
    args += ["--episodes", "1", "--layouts", "1", "--sets", "test", "--max-time-s", "5.0"]
    reports = {}
    for name, extra in (("on", []), ("off", ["--no-progress-recovery"])):
        assert main([*args, "--out", str(tmp_path / name), *extra]) == 0
        reports[name] = json.loads((tmp_path / name / "evaluation.json").read_text())
    on, off = reports["on"], reports["off"]
    assert on["config"]["rollout"]["progress_recovery"] is True
    assert off["config"]["rollout"]["progress_recovery"] is False
    episode = on["episodes"][0]
    # The recovery took over after its 3 s window, and flew until the episode ended (goal, collision or cap).
    assert 0 < episode["recovery_ticks"] < episode["ticks"]
    table = on["recovery"]["test"]
    assert table["recovery_ticks"] == episode["recovery_ticks"] and table["episodes_with_recovery"] == 1
    assert table["tick_share"] == pytest.approx(episode["recovery_ticks"] / episode["ticks"])
    assert "stuck recovery, not the agent, flew" in (tmp_path / "on" / "evaluation.md").read_text()
    assert off["episodes"][0]["recovery_ticks"] == 0 and off["episodes"][0]["outcome"] == "timeout"
    assert off["recovery"]["test"]["episodes_with_recovery"] == 0
    assert "no stuck recovery" in (tmp_path / "off" / "evaluation.md").read_text()


def test_the_go_to_goal_baseline_flies_like_an_agent_without_a_trained_model(tmp_path: Path) -> None:
    build_test_encoder(tmp_path / "e.onnx")
    out = tmp_path / "gtg"
    args = ["--policy", "go-to-goal", "--encoder", str(tmp_path / "e.onnx"), "--out", str(out)]
    args += [
        "--episodes",
        "1",
        "--layouts",
        "1",
        "--sets",
        "test",
        "--max-time-s",
        "4.0",
        "--no-expert-timing",
    ]
    assert main(args) == 0
    saved = json.loads((out / "evaluation.json").read_text())
    assert saved["policy_kind"] == "go-to-goal" and saved["label"] == "go-to-goal"
    # No expert beside it: its timing rows are empty, the onboard ones are not.
    assert saved["config"]["expert_alongside"] is False
    assert saved["timing"]["expert_tick"]["n"] == 0 and saved["timing"]["agent"]["n"] > 0
    assert saved["models"]["agent"] == str(out / "go_to_goal_agent.onnx")
    load_models(
        tmp_path / "e.onnx", out / "go_to_goal_agent.onnx"
    )  # a valid agent with the encoder's contract
    episode = saved["episodes"][0]
    # Blind to the obstacles, pulled to the goal: in 4 s it closes most of the 6-7 m (or reaches the goal).
    assert episode["outcome"] == "goal" or episode["final_goal_distance_m"] < episode["distance_m"] - 2.0
    assert "non-learned go-to-goal baseline" in (out / "evaluation.md").read_text()
    with pytest.raises(SystemExit):
        main(["--policy", "expert", "--out", str(tmp_path / "x"), "--wire", "1"])
    with pytest.raises(SystemExit):  # a trained agent next to the baseline is a mistake, not ignored
        main([*args[:4], "--agent", str(out / "go_to_goal_agent.onnx"), *args[4:]])


def test_the_cli_flags_come_from_the_config_and_keep_their_old_spellings() -> None:
    from configflags import config_from_args

    parser = harness._parser()
    head = ["--policy", "agent", "--agent", "a.onnx", "--out", "unused"]
    old = [*head, "--episodes", "5", "--layouts", "3", "--world", "poles", "--max-time-s", "4", "--wire", "2"]
    old += ["--no-collision-guard", "--no-progress-recovery", "--no-expert-timing", "--wire-nice", "-5"]
    old += ["--sets", "val", "test", "--record-episodes", "failures:3", "test:17"]
    new = [*head, "--episodes-per-set", "5", "--layouts-per-set", "3", "--world-kind", "poles"]
    new += ["--rollout-max-time-s", "4", "--wire-episodes", "2", "--no-rollout-collision-guard"]
    new += ["--no-rollout-progress-recovery", "--no-expert-alongside", "--wire-nice", "-5"]
    new += ["--sets", "val", "test", "--record-episodes", "failures:3", "test:17"]
    expected = EvalConfig(
        episodes_per_set=5,
        layouts_per_set=3,
        world_kind="poles",
        rollout=RolloutConfig(max_time_s=4.0, collision_guard=False, progress_recovery=False),
        wire_episodes=2,
        wire=dataclasses.replace(EvalConfig().wire, nice=-5),
        expert_alongside=False,
        sets=("val", "test"),
        record_episodes=("failures:3", "test:17"),
    )
    for argv in (old, new):
        assert config_from_args(parser, parser.parse_args(argv), base=EvalConfig()) == expected
    # With no flag the run is EvalConfig's defaults (400 episodes per set: declared once, there).
    assert config_from_args(parser, parser.parse_args(head), base=EvalConfig()) == EvalConfig()
    for action in parser._actions:
        if action.option_strings and action.dest not in ("help", "policy", "agent", "out", "no_resume"):
            assert action.help and "default" in action.help, action.option_strings
