"""Flight recordings of chosen evaluation episodes: the same episode flown again, recorded, opened by rerun."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import pytest

from onboard.recording import layout as L
from onboard.testing_models import build_test_encoder
from training.evaluation.harness import EvalConfig, main
from training.evaluation.recordings import RecordingSelectionError, choose, parse_selectors

pytest.importorskip("rerun")


def test_selectors_are_parsed_and_bad_ones_refused_with_the_form() -> None:
    assert parse_selectors(["failures:3", "all:1", "test:17"]) == [("failures", 3), ("all", 1), ("test", 17)]
    for bad in ("fail:3", "test:", "test:-1", "holdout:2", "failures"):
        with pytest.raises(RecordingSelectionError, match="failures:N, all:N or SET:INDEX"):
            parse_selectors([bad])
    with pytest.raises(RecordingSelectionError):
        EvalConfig(record_episodes=("nope",))


def test_choose_picks_failures_per_set_in_order_without_repeats() -> None:
    outcomes = ["goal", "timeout", "goal", "collision", "agent_collision", "goal"]  # two sets of three
    results = [SimpleNamespace(outcome=o) for o in outcomes]
    sets = ("train", "test")
    assert choose([("failures", 1)], results, sets, 3) == [1, 3]
    assert choose([("failures", 5)], results, sets, 3) == [1, 3, 4]
    assert choose([("all", 1), ("test", 0)], results, sets, 3) == [0, 3]
    assert choose([("test", 2), ("train", 9)], results, sets, 3) == [5]  # index 9 is past the set's end


def test_an_evaluation_records_the_chosen_episode_and_reports_how_to_open_it(tmp_path: Path) -> None:
    from rerun.recording import load_recording

    build_test_encoder(tmp_path / "e.onnx")
    out = tmp_path / "gtg"
    args = ["--policy", "go-to-goal", "--encoder", str(tmp_path / "e.onnx"), "--out", str(out)]
    args += ["--episodes", "1", "--layouts", "1", "--sets", "test", "--max-time-s", "3.0"]
    args += ["--no-expert-timing", "--record-episodes", "all:1"]
    assert main(args) == 0
    saved = json.loads((out / "evaluation.json").read_text())
    (rec,) = saved["recordings"]
    episode = saved["episodes"][0]
    # The same episode, flown again: the same outcome.
    assert rec["set"] == "test" and rec["index"] == 0
    assert rec["reflown_outcome"] == rec["outcome"] == episode["raw_outcome"]
    path = Path(rec["path"])
    assert path == out / "recordings" / f"test_000_{episode['outcome']}.rrd"
    assert path.stat().st_size == rec["bytes"] > 0
    assert f"latentpilot-view {path}" in (out / "evaluation.md").read_text()
    rows: Counter[str] = Counter()
    for chunk in load_recording(path).chunks():
        if not chunk.is_static:
            rows[chunk.entity_path.lstrip("/")] += chunk.num_rows
    # One row per tick the episode flew, one per scan it integrated.
    assert rows[L.PLOT_SPEED] == episode["ticks"] > 0
    assert rows[L.LIDAR_POINTS] == rows[L.LATENT] == rows[L.TSDF_OCCUPIED] > 0
    assert rows[L.EVENTS] == 2  # the goal, the outcome
    with pytest.raises(SystemExit):
        main(["--policy", "go-to-goal", "--out", str(tmp_path / "x"), "--record-episodes", "bad"])
