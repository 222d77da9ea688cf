"""The episode profile benchmark on a short episode: every stage is timed, and the casters agree."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.bench_episode_profile import STAGES, main, profile_episodes, room_episodes
from training.agent.rollout import RolloutConfig

_MODELS = Path(__file__).resolve().parents[2] / "onboard" / "models"


@pytest.mark.slow
def test_the_profile_times_every_stage_of_a_short_episode_with_either_caster() -> None:
    specs = room_episodes(1)
    rollout = RolloutConfig(max_time_s=1.0)
    runs = {
        caster: profile_episodes(
            specs, _MODELS / "encoder.onnx", _MODELS / "agent.onnx", caster, "dagger", rollout
        )
        for caster in ("mujoco", "analytic")
    }
    for caster, run in runs.items():
        assert set(run.seconds) == set(STAGES)
        # One second of flight at 50 Hz, 10 scans: every stage did work, the expert included (dagger mode).
        assert run.ticks == 50, caster
        assert run.sim_s == pytest.approx(1.0, abs=0.03)
        for stage in STAGES:
            if stage != "rest":
                assert run.seconds[stage] > 0.0, (caster, stage)
        assert sum(v for k, v in run.seconds.items() if k != "rest") < run.wall_s
    assert runs["mujoco"].outcomes == runs["analytic"].outcomes


@pytest.mark.slow
def test_the_profile_command_prints_each_stage(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--episodes", "1", "--max-time-s", "0.6", "--cpu", "-1"]) == 0
    out = capsys.readouterr().out
    for stage in STAGES:
        assert stage in out
    assert "same outcomes with every caster: True" in out
