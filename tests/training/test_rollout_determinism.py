"""An in-process episode is a pure function of its spec with the analytic LiDAR caster too."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from onboard.policy import load_models
from sim_bridge.worlds import make_world, seeds_for
from training.agent.rollout import RolloutConfig, RolloutEngine, sample_episode

_MODELS = Path(__file__).resolve().parents[2] / "onboard" / "models"


@pytest.mark.slow
def test_an_episode_flies_the_same_twice_and_with_either_caster() -> None:
    policy = load_models(_MODELS / "encoder.onnx", _MODELS / "agent.onnx")
    spec = sample_episode(make_world("room", seeds_for("val", 1)[0]), np.random.default_rng(4))
    base = RolloutEngine(RolloutConfig(max_time_s=1.5))
    runs = {}
    for caster in ("analytic", "mujoco"):
        engine = RolloutEngine(base.config, sim_config=replace(base.sim_config, lidar_caster=caster))
        assert engine.sim.config.lidar_caster == caster
        runs[caster] = [engine.fly(policy, spec, 0.5) for _ in range(2)]
    first, second = runs["analytic"]
    # Bit for bit: the same seeds, the same flight (one engine reused, as DAgger's workers reuse theirs).
    assert first.outcome == second.outcome
    assert first.ticks == second.ticks == 75
    np.testing.assert_array_equal(first.positions_enu_m, second.positions_enu_m)
    np.testing.assert_array_equal(first.observations, second.observations)
    np.testing.assert_array_equal(first.labels_accel_enu_m_s2, second.labels_accel_enu_m_s2)
    # The reference caster's hits agree to rounding, so the range images (mm) and the flights do too.
    reference = runs["mujoco"][0]
    assert reference.outcome == first.outcome
    np.testing.assert_allclose(reference.positions_enu_m, first.positions_enu_m, atol=1e-6)
