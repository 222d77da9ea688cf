"""Mission goals: parsing with clear errors, and the 1 m goal-sphere sequencing of thesis 4.5.4."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from onboard.mission import GoalSequencer, Mission, MissionError, load_mission, parse_goals


def test_parse_goals() -> None:
    goals = parse_goals(" 1,2,3 ; -4.5, 0, 1e1;")
    assert len(goals) == 2
    np.testing.assert_array_equal(goals[0], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(goals[1], [-4.5, 0.0, 10.0])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "no goals given (expected 'x,y,z;x,y,z')"),
        ("  ;", "no goals given (expected 'x,y,z;x,y,z')"),
        ("1,2", "goal 1 ('1,2'): expected 3 coordinates (x, y, z), got 2"),
        ("1,2,3;4,5,6,7", "goal 2 ('4,5,6,7'): expected 3 coordinates (x, y, z), got 4"),
        ("1,2,3;;4,5,6", "goal 2: empty (two ';' in a row?)"),
        ("1,a,3", "goal 1 ('1,a,3'): 'a' is not a number"),
        ("1,2,nan", "goal 1 ('1,2,nan'): z is not finite: nan"),
        ("inf,2,3", "goal 1 ('inf,2,3'): x is not finite: inf"),
    ],
)
def test_parse_goals_errors(text: str, message: str) -> None:
    with pytest.raises(MissionError) as err:
        parse_goals(text)
    assert str(err.value) == message


def test_load_toml_and_json(tmp_path: Path) -> None:
    toml = tmp_path / "m.toml"
    toml.write_text('goals = [[0.0, 6.0, 1.5], [2, 12, 1.5]]\nreach_radius_m = 0.5\non_complete = "land"\n')
    m = load_mission(toml)
    assert isinstance(m, Mission)
    assert len(m.goals) == 2 and m.reach_radius_m == 0.5 and m.on_complete == "land"
    np.testing.assert_array_equal(m.goals[1], [2.0, 12.0, 1.5])
    js = tmp_path / "m.json"
    js.write_text('{"goals": [[1, 2, 3]]}')
    m = load_mission(js)
    assert m.reach_radius_m == 1.0 and m.on_complete == "hover"


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("m.yaml", "goals: []", "{path}: mission files must be .json or .toml"),
        ("m.json", '{"goals": [[1, 2, 3]', "{path}: not valid JSON: "),
        ("m.toml", "goals = [[1, 2, 3]", "{path}: not valid TOML: "),
        ("m.json", "[[1, 2, 3]]", "{path}: expected an object/table with 'goals'"),
        ("m.json", '{"goal": [[1, 2, 3]]}', "{path}: unknown field(s) 'goal'"),
        ("m.json", '{"reach_radius_m": 1}', "{path}: missing field 'goals'"),
        ("m.json", '{"goals": []}', "{path}: 'goals' must be a non-empty list of [x, y, z]"),
        ("m.json", '{"goals": [[1, 2]]}', "{path}: goals[0]: expected 3 coordinates (x, y, z), got 2"),
        ("m.json", '{"goals": [[1, 2, "3"]]}', "{path}: goals[0]: z is not a number: '3'"),
        ("m.json", '{"goals": [[1, 2, NaN]]}', "{path}: goals[0]: z is not finite: nan"),
        ("m.json", '{"goals": [1, 2, 3]}', "{path}: goals[0] must be a list [x, y, z], got 1"),
        (
            "m.json",
            '{"goals": [[1, 2, 3]], "reach_radius_m": 0}',
            "{path}: reach_radius_m must be a number > 0, got 0",
        ),
        (
            "m.json",
            '{"goals": [[1, 2, 3]], "on_complete": "rtl"}',
            "{path}: on_complete must be one of ['hover', 'land'], got 'rtl'",
        ),
    ],
)
def test_load_mission_errors(tmp_path: Path, name: str, content: str, message: str) -> None:
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(MissionError) as err:
        load_mission(path)
    expected = message.format(path=path)
    if expected.endswith(": "):
        assert str(err.value).startswith(expected)
    else:
        assert str(err.value) == expected


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match="cannot read"):
        load_mission(tmp_path / "none.toml")


# --- sequencer ----------------------------------------------------------------------------------------------

GOALS = [np.array([6.0, 0.0, 1.0]), np.array([6.0, 6.0, 1.0]), np.array([0.0, 6.0, 2.0])]


def test_goal_reached_within_one_metre_then_next() -> None:
    seq = GoalSequencer(GOALS)
    u = seq.update([0.0, 0.0, 1.0])
    assert u.index == 0 and not u.done and not u.reached_now
    np.testing.assert_array_equal(u.goal_enu_m, GOALS[0])
    # 1.01 m away (along a diagonal): not yet.
    off = np.array([1.0, 1.0, 1.0]) / math.sqrt(3) * 1.01
    assert seq.update(GOALS[0] + off).index == 0
    # 0.99 m away in 3D: reached, now flying to the second goal.
    u = seq.update(GOALS[0] + off * (0.99 / 1.01))
    assert u.reached_now and u.index == 1
    np.testing.assert_array_equal(u.goal_enu_m, GOALS[1])


def test_exactly_on_the_sphere_counts() -> None:
    seq = GoalSequencer(GOALS)
    assert seq.update(GOALS[0] + np.array([0.0, 0.0, 1.0])).index == 1


def test_end_of_mission_hover_keeps_last_goal() -> None:
    seq = GoalSequencer(GOALS)
    for g in GOALS:
        u = seq.update(g)
    assert u.done and not u.land and u.index == 2
    np.testing.assert_array_equal(u.goal_enu_m, GOALS[-1])
    # Drifting away after the end does not restart anything.
    u = seq.update(GOALS[-1] + 5.0)
    assert u.done and not u.reached_now
    np.testing.assert_array_equal(u.goal_enu_m, GOALS[-1])


def test_end_of_mission_land() -> None:
    seq = GoalSequencer(GOALS[:1], on_complete="land")
    u = seq.update(GOALS[0])
    assert u.done and u.land


def test_goals_within_the_radius_of_each_other_pass_in_one_update() -> None:
    goals = [np.array([0.0, 0.0, 1.0]), np.array([0.5, 0.0, 1.0]), np.array([5.0, 0.0, 1.0])]
    u = GoalSequencer(goals).update([0.2, 0.0, 1.0])
    assert u.index == 2 and u.reached_now


def test_non_finite_position_advances_nothing() -> None:
    seq = GoalSequencer(GOALS)
    u = seq.update([math.nan, 0.0, 0.0])
    assert u.index == 0 and not u.reached_now
    np.testing.assert_array_equal(u.goal_enu_m, GOALS[0])


def test_returned_goal_is_a_copy() -> None:
    seq = GoalSequencer(GOALS)
    u = seq.update([0.0, 0.0, 0.0])
    u.goal_enu_m[:] = 99.0
    np.testing.assert_array_equal(seq.goal_enu_m, GOALS[0])


def test_from_mission_and_custom_radius() -> None:
    seq = GoalSequencer.from_mission(Mission(goals=tuple(GOALS), reach_radius_m=0.2))
    assert seq.update(GOALS[0] + 0.3).index == 0
    assert seq.update(GOALS[0] + 0.1).index == 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (([],), "GoalSequencer needs at least one goal"),
        (([[1.0, 2.0]],), "goal 1: expected 3 coordinates (x, y, z), got 2"),
        (([[1.0, 2.0, math.inf]],), "goal 1: z is not finite: inf"),
        ((GOALS, 0.0), "reach_radius_m must be > 0, got 0.0"),
        ((GOALS, 1.0, "rtl"), "on_complete must be one of ['hover', 'land'], got 'rtl'"),
    ],
)
def test_sequencer_refuses_bad_input(args: tuple[object, ...], message: str) -> None:
    with pytest.raises(MissionError) as err:
        GoalSequencer(*args)  # type: ignore[arg-type]
    assert str(err.value) == message


def test_goal_sequencer_replace_resets_progress_and_keeps_the_end_behaviour() -> None:
    seq = GoalSequencer([(1.0, 0.0, 1.5), (2.0, 0.0, 1.5)], reach_radius_m=0.5, on_complete="land")
    seq.update([1.0, 0.0, 1.5])
    seq.update([2.0, 0.0, 1.5])
    assert seq.done and seq.index == 1
    seq.replace([(5.0, 5.0, 2.0)])
    assert (seq.done, seq.index, len(seq)) == (False, 0, 1)
    np.testing.assert_allclose(seq.goal_enu_m, [5.0, 5.0, 2.0])
    up = seq.update([5.0, 5.2, 2.0])  # the radius stays 0.5 m, the end stays "land"
    assert up.done and up.land
    with pytest.raises(MissionError, match="at least one goal"):
        seq.replace([])
    with pytest.raises(MissionError, match="not finite"):
        seq.replace([(math.nan, 0.0, 1.0)])
    np.testing.assert_allclose(seq.goal_enu_m, [5.0, 5.0, 2.0])  # a refused replacement changes nothing
    np.testing.assert_allclose(seq.goals_enu_m, [[5.0, 5.0, 2.0]])
