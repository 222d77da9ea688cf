"""The simulator's run summary file: round trip and refusal of what it cannot read."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sim_bridge.summary import (
    ModeChange,
    SimCollision,
    SimSummary,
    SimSummaryError,
    read_sim_summary,
    write_sim_summary,
)


def _summary() -> SimSummary:
    return SimSummary(
        sim_time_s=12.5,
        wall_s=13.0,
        real_time_factor=12.5 / 13.0,
        max_lag_s=0.004,
        lidar_packets=3200,
        collision_count=1,
        collisions=(SimCollision(t_s=7.25, geom="wall_3", pos_enu_m=(1.0, -2.0, 1.5), speed_m_s=0.8),),
        modes=(ModeChange(t_s=0.0, mode="HOLD"), ModeChange(t_s=4.0, mode="OFFBOARD")),
        counters={"rx": 100, "malformed": 2},
    )


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "deep" / "sim_summary.json"
    write_sim_summary(path, _summary())
    assert read_sim_summary(path) == _summary()
    assert json.loads(path.read_text())["collisions"][0]["geom"] == "wall_3"
    assert [p.name for p in path.parent.iterdir()] == ["sim_summary.json"]


def test_count_must_match_the_list() -> None:
    with pytest.raises(ValueError, match="collision_count 2"):
        SimSummary(
            sim_time_s=1.0,
            wall_s=1.0,
            real_time_factor=1.0,
            max_lag_s=0.0,
            lidar_packets=0,
            collision_count=2,
        )


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(SimSummaryError, match="no simulator summary"):
        read_sim_summary(tmp_path / "absent.json")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{not json", "not JSON"),
        ("[]", "JSON object"),
        ('{"schema": 99}', "schema 99"),
        ('{"schema": 1, "sim_time_s": 1.0}', "malformed"),
    ],
)
def test_bad_files_are_refused(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "s.json"
    path.write_text(text)
    with pytest.raises(SimSummaryError, match=message):
        read_sim_summary(path)
