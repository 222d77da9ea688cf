"""latentpilot-evaluate-families: every variant on the same episodes of each family, paired with the baseline."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from onboard.testing_models import build_go_to_goal_agent, build_test_encoder
from training.agent.rollout import RolloutConfig
from training.evaluation import harness
from training.evaluation.families import SAFETY, evaluate_families, main, variants
from training.evaluation.harness import EvalConfig

# Two short episodes per family keep a run to seconds.
BASE = EvalConfig(
    episodes_per_set=2,
    layouts_per_set=1,
    sets=("val",),
    rollout=RolloutConfig(max_time_s=2.0),
    expert_alongside=False,
    max_plot_layouts=1,
)


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("models")
    build_test_encoder(d / "encoder.onnx")
    # The harness's own go-to-goal gains: flown as an "agent", it is the baseline itself.
    build_go_to_goal_agent(
        d / "pull.onnx", kp_1_s2=harness.GO_TO_GOAL_KP_1_S2, kd_1_s=harness.GO_TO_GOAL_KD_1_S
    )
    return d / "encoder.onnx", d / "pull.onnx"


def test_variants_cross_agents_with_their_safety_choices_and_the_baseline_with_its_own() -> None:
    vs = variants([("a", Path("a.onnx")), ("b", Path("b.onnx"))], ("alone", "guard"), ("deployed",))
    assert [v.name for v in vs] == ["a_alone", "a_guard", "b_alone", "b_guard", "go-to-goal_deployed"]
    assert [v.learned for v in vs] == [True, True, True, True, False]
    assert SAFETY["deployed"] == (True, True) and SAFETY["alone"] == (False, False)


def test_every_variant_flies_the_same_episodes_and_is_paired_with_the_baseline(
    models: tuple[Path, Path], tmp_path: Path
) -> None:
    encoder, pull = models
    vs = variants([("pull", pull)], ("guard", "alone"), ("guard",))
    summary = evaluate_families(encoder, tmp_path, ("room", "poles"), vs, BASE)
    for family in ("room", "poles"):
        reports = {
            v.name: json.loads((tmp_path / family / v.name / "evaluation.json").read_text()) for v in vs
        }
        keys = {
            name: [(e["layout_seed"], tuple(e["spawn_enu_m"]), tuple(e["goal_enu_m"])) for e in r["episodes"]]
            for name, r in reports.items()
        }
        assert keys["pull_guard"] == keys["pull_alone"] == keys["go-to-goal_guard"]
        assert all(r["config"]["world_kind"] == family for r in reports.values())
        assert reports["pull_alone"]["config"]["rollout"]["collision_guard"] is False
        assert reports["pull_guard"]["config"]["rollout"]["progress_recovery"] is False
        rows = summary["families"][family]["variants"]
        assert set(rows) == {"pull_guard", "pull_alone", "go-to-goal_guard"}
        assert all(r["episodes"] == 2 for r in rows.values())
        for r in rows.values():  # every episode falls in one difficulty bin
            assert sum(int(v.split("/")[1]) for v in r["goals_by_difficulty"].values()) == 2
        paired = {(p["first"], p["second"]): p for p in summary["families"][family]["paired"]}
        assert set(paired) == {("pull_guard", "go-to-goal_guard"), ("pull_alone", "go-to-goal_guard")}
        # The same policy through the same layers flies the same episodes: no discordant pair.
        same = paired[("pull_guard", "go-to-goal_guard")]
        assert same["first_only"] == same["second_only"] == 0 and same["p_value"] == 1.0
        assert rows["pull_guard"]["goal_percent"] == rows["go-to-goal_guard"]["goal_percent"]
    text = (tmp_path / "families.md").read_text()
    assert "## room" in text and "## poles" in text and "| pull_alone vs go-to-goal_guard |" in text
    assert json.loads((tmp_path / "families.json").read_text())["config"]["families"] == ["room", "poles"]


def test_cli_refuses_unknown_families_and_reports_a_missing_agent_in_one_line(
    models: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    encoder, _ = models
    with pytest.raises(SystemExit):
        main(["--encoder", str(encoder), "--out", str(tmp_path), "--families", "room,maze"])
    assert "expected distinct names of" in capsys.readouterr().err
    argv = ["--encoder", str(encoder), "--out", str(tmp_path), "--families", "room", "--episodes", "1"]
    assert main([*argv, "--agent", f"x={tmp_path / 'missing.onnx'}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("latentpilot-evaluate-families: ") and len(err.strip().splitlines()) == 1


def test_the_cli_flags_come_from_the_configs_and_keep_their_old_spellings() -> None:
    from configflags import config_from_args
    from training.evaluation.families import FAMILIES_EPISODES, FamiliesConfig, _parser

    parser = _parser()
    head = ["--encoder", "e.onnx", "--out", "unused", "--families", "room,trap", "--baseline-safety", "guard"]
    old = [*head, "--episodes", "20", "--layouts", "5", "--sets", "val", "test", "--workers", "2"]
    new = [
        *head,
        "--episodes-per-set",
        "20",
        "--layouts-per-set",
        "5",
        "--sets",
        "val",
        "test",
        "--workers",
        "2",
    ]
    for argv in (old, new):
        args = parser.parse_args(argv)
        assert config_from_args(parser, args, base=FamiliesConfig(), namespace="families") == FamiliesConfig(
            families=("room", "trap"), baseline_safety=("guard",)
        )
        assert config_from_args(parser, args, base=FAMILIES_EPISODES) == dataclasses.replace(
            FAMILIES_EPISODES, episodes_per_set=20, layouts_per_set=5, sets=("val", "test"), workers=2
        )
