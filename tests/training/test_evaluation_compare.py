"""Paired comparison of evaluation runs (training/evaluation/compare.py)."""

from __future__ import annotations

import json
import math
from math import comb
from pathlib import Path
from typing import Any

import pytest

from onboard.testing_models import build_go_to_goal_agent, build_test_encoder
from training.evaluation.compare import (
    EvaluationFileError,
    _only_set,
    compare_missions,
    compare_runs,
    load_run,
    main,
    sign_test_p,
)
from training.evaluation.harness import main as evaluate_main


def _episode(i: int, outcome: str, set_name: str = "test") -> dict[str, Any]:
    return {
        "set": set_name,
        "layout_seed": 1100000 + i // 2,
        "spawn_enu_m": [0.1 * i, -2.0, 1.5],
        "goal_enu_m": [0.1 * i, 6.0 + 1e-5 * i, 1.5],
        "outcome": outcome,
    }


def _write(path: Path, outcomes: list[str], label: str, **extra: Any) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    episodes = [_episode(i, o) for i, o in enumerate(outcomes)]
    (path / "evaluation.json").write_text(json.dumps({"label": label, "episodes": episodes, **extra}))
    return path


def test_a_harness_run_compared_with_itself_has_no_discordant_episode(tmp_path: Path) -> None:
    build_test_encoder(tmp_path / "e.onnx")
    build_go_to_goal_agent(tmp_path / "a.onnx")
    out = tmp_path / "eval"
    args = ["--policy", "agent", "--encoder", str(tmp_path / "e.onnx"), "--agent", str(tmp_path / "a.onnx")]
    args += ["--out", str(out), "--episodes", "2", "--layouts", "1", "--sets", "test", "--max-time-s", "1.0"]
    assert evaluate_main([*args, "--no-expert-timing"]) == 0
    run = load_run(out)
    saved = json.loads((out / "evaluation.json").read_text())
    assert [k[1] for k in run.keys] == [e["layout_seed"] for e in saved["episodes"]]
    assert len(set(run.keys)) == 2  # two spawns/goals on one layout are told apart
    keys, (pair,) = compare_runs([run, load_run(out / "evaluation.json")])
    assert len(keys) == 2 and pair.first_only == pair.second_only == 0 and pair.p_value == 1.0
    assert pair.both + pair.neither == 2


def test_discordant_pairs_and_the_exact_sign_test(tmp_path: Path) -> None:
    # 12 episodes: both reach 2, only A reaches 9, only B reaches 1, neither 0.
    a = ["goal"] * 2 + ["goal"] * 9 + ["timeout"]
    b = ["goal"] * 2 + ["agent_collision"] * 9 + ["goal"]
    run_a, run_b = load_run(_write(tmp_path / "a", a, "A")), load_run(_write(tmp_path / "b", b, "B"))
    _, (pair,) = compare_runs([run_a, run_b])
    assert (pair.both, pair.first_only, pair.second_only, pair.neither) == (2, 9, 1, 0)
    # Two-sided: P(X <= 1) + P(X >= 9) for X ~ Binomial(10, 1/2).
    assert pair.p_value == pytest.approx(2 * (comb(10, 0) + comb(10, 1)) / 2**10)
    assert sign_test_p(0, 0) == 1.0 and sign_test_p(3, 3) == pytest.approx(1.0)
    assert sign_test_p(5, 0) == pytest.approx(2 / 32)


def test_the_cli_prints_both_tables_and_writes_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = _write(tmp_path / "a", ["goal", "goal", "timeout", "encoder_collision"], "agent")
    b = _write(tmp_path / "b", ["goal", "timeout", "timeout", "goal"], "baseline")
    c = _write(tmp_path / "c", ["timeout"] * 4, "brake")
    assert main([str(a), str(b), str(c), "--json", str(tmp_path / "cmp.json")]) == 0
    text = capsys.readouterr().out
    assert "| agent | 2 (50.0 %) |" in text and "| brake | 0 (0.0 %) |" in text
    assert "| agent | baseline | 1 | 1 | 1 | 1 |" in text
    saved = json.loads((tmp_path / "cmp.json").read_text())
    assert saved["episodes"] == 4 and len(saved["pairs"]) == 3  # every pair of three runs
    assert saved["runs"][str(a / "evaluation.json")]["outcomes"]["encoder_collision"] == 1


def test_runs_of_different_episodes_are_refused_unless_asked_for_the_shared_ones(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    full = load_run(_write(tmp_path / "full", ["goal"] * 6, "full"))
    stopped = load_run(_write(tmp_path / "stopped", ["timeout"] * 4, "stopped"))
    with pytest.raises(EvaluationFileError, match=r"has 4 episodes.*has 6"):
        compare_runs([full, stopped])
    keys, (pair,) = compare_runs([full, stopped], common_only=True)
    assert len(keys) == 4 and pair.first_only == 4
    moved = tmp_path / "moved"
    _write(moved, ["goal"] * 6, "moved")
    data = json.loads((moved / "evaluation.json").read_text())
    data["episodes"][3]["goal_enu_m"][0] += 0.5  # another goal: another episode
    (moved / "evaluation.json").write_text(json.dumps(data))
    with pytest.raises(EvaluationFileError, match="episode 3 differs"):
        compare_runs([full, load_run(moved)])
    assert main([str(tmp_path / "full"), str(moved)]) == 2
    assert "episode 3 differs" in capsys.readouterr().err
    # The same seeds and positions on another layout family are other episodes.
    room = load_run(_write(tmp_path / "room", ["goal"] * 6, "room", config={"world_kind": "room"}))
    baffles = load_run(
        _write(tmp_path / "baffles", ["goal"] * 6, "baffles", config={"world_kind": "baffles"})
    )
    with pytest.raises(EvaluationFileError, match="different layout families"):
        compare_runs([room, baffles], common_only=True)
    assert compare_runs([room, full])[0]  # a file that does not record its kind is not refused for it


def test_bad_files_are_refused_with_what_is_wrong(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(EvaluationFileError, match="no such file"):
        load_run(tmp_path / "nothing")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(EvaluationFileError, match="not a readable JSON"):
        load_run(tmp_path / "junk.json")
    _write(tmp_path / "odd", ["goal", "crashed"], "odd")
    with pytest.raises(EvaluationFileError, match="episode 1: unknown outcome 'crashed'"):
        load_run(tmp_path / "odd")
    (tmp_path / "old.json").write_text(json.dumps({"outcomes": {}}))
    with pytest.raises(EvaluationFileError, match="no 'episodes' list"):
        load_run(tmp_path / "old.json")
    bad = _write(tmp_path / "nan", ["goal"], "nan")
    data = json.loads((bad / "evaluation.json").read_text())
    data["episodes"][0]["spawn_enu_m"] = [0.0, "x", 1.5]
    (bad / "evaluation.json").write_text(json.dumps(data))
    with pytest.raises(EvaluationFileError, match="spawn_enu_m is not a list of numbers"):
        load_run(bad)
    with pytest.raises(EvaluationFileError, match="at least two"):
        compare_runs([load_run(_write(tmp_path / "one", ["goal"], "one"))])
    assert main([str(tmp_path / "one"), str(tmp_path / "odd")]) == 2
    assert "unknown outcome" in capsys.readouterr().err


def test_one_set_of_a_run_with_several(tmp_path: Path) -> None:
    episodes = [_episode(0, "goal", "train"), _episode(1, "timeout", "test"), _episode(2, "goal", "test")]
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "evaluation.json").write_text(json.dumps({"label": name, "episodes": episodes}))
    assert (
        main([str(tmp_path / "a"), str(tmp_path / "b"), "--set", "test", "--json", str(tmp_path / "t.json")])
        == 0
    )
    assert json.loads((tmp_path / "t.json").read_text())["episodes"] == 2
    assert main([str(tmp_path / "a"), str(tmp_path / "b"), "--set", "val"]) == 2


def _write_with_mission(
    path: Path, rows: list[tuple[str, str, float | None, float | None]], label: str
) -> Path:
    """A run whose episodes record (outcome, difficulty bin, mission progress, goal velocity)."""
    path.mkdir(parents=True, exist_ok=True)
    episodes = [
        _episode(i, o) | {"difficulty_bin": b, "mission_progress": p, "goal_velocity_m_s": v}
        for i, (o, b, p, v) in enumerate(rows)
    ]
    (path / "evaluation.json").write_text(json.dumps({"label": label, "episodes": episodes}))
    return path


def test_paired_mission_differences_and_goals_per_difficulty_bin(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = _write_with_mission(
        tmp_path / "a",
        [
            ("goal", "straight", 1.0, 1.5),
            ("goal", "straight", 1.0, 1.2),
            ("goal", "hard", 1.0, 0.8),
            ("timeout", "hard", 0.4, None),
            ("timeout", "unreachable", None, None),
        ],
        "planner",
    )
    b = _write_with_mission(
        tmp_path / "b",
        [
            ("goal", "straight", 1.0, 1.0),
            ("agent_collision", "straight", 0.5, None),
            ("timeout", "hard", 0.2, None),
            ("goal", "hard", 1.0, 0.5),
            ("timeout", "unreachable", None, None),
        ],
        "avoider",
    )
    runs = [load_run(a), load_run(b)]
    keys, _ = compare_runs(runs)
    (m,) = compare_missions(runs, keys)
    # Progress over the 4 episodes both record it for: (0 + 0.5 + 0.8 - 0.6) / 4.
    assert m.progress_pairs == 4 and m.progress_mean_difference == pytest.approx(0.175)
    # Goal velocity over the one episode both reached.
    assert m.goal_velocity_pairs == 1 and m.goal_velocity_mean_difference_m_s == pytest.approx(0.5)
    assert m.by_difficulty["straight"] == {
        "episodes": 2, "both": 1, "first_only": 1, "second_only": 0, "neither": 0, "p_value": 1.0
    }  # fmt: skip
    assert (m.by_difficulty["hard"]["first_only"], m.by_difficulty["hard"]["second_only"]) == (1, 1)
    assert m.by_difficulty["unreachable"]["neither"] == 1 and m.by_difficulty["mild"]["episodes"] == 0
    assert main([str(a), str(b), "--json", str(tmp_path / "cmp.json")]) == 0
    text = capsys.readouterr().out
    assert "| planner | avoider | 1 | 2 | 1 | 1 | 1 |" in text  # the goal table, as before
    assert "| planner | avoider | 4 | +0.175 | 1 | +0.500 |" in text
    assert "| planner | avoider | straight [1, 1.05) | 2 | 1 | 1 | 0 | 0 | 1 |" in text
    assert "mild" not in text  # no row for a bin without episodes
    saved = json.loads((tmp_path / "cmp.json").read_text())
    assert saved["mission_pairs"][0]["by_difficulty"]["hard"]["episodes"] == 2
    # One set of a run keeps its mission columns.
    only = _only_set(runs[0], "test")
    assert only.progress == runs[0].progress and only.difficulty_bins == runs[0].difficulty_bins


def test_runs_without_mission_metrics_print_as_before(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = _write(tmp_path / "a", ["goal", "timeout"], "A")
    b = _write(tmp_path / "b", ["timeout", "timeout"], "B")
    assert main([str(a), str(b)]) == 0
    text = capsys.readouterr().out
    assert "progress" not in text and "difficulty" not in text
    runs = [load_run(a), load_run(b)]
    (m,) = compare_missions(runs, compare_runs(runs)[0])
    assert m.progress_pairs == 0 and math.isnan(m.progress_mean_difference)
    assert m.by_difficulty["unknown"]["first_only"] == 1
