"""Domain randomisation in the rollouts: the episode's seed picks the vehicle, the nominal one is untouched,
the onboard side keeps its assumption, and DAgger randomises its training rollouts only."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from onboard.policy import Policy, load_models
from onboard.testing_models import build_go_to_goal_agent, build_test_encoder
from sim_bridge.randomization import DomainRandomization, randomized_sim_config
from sim_bridge.worlds import make_world
from training.agent import dagger
from training.agent.dagger import PRESETS, DaggerResult, DaggerTrainer
from training.agent.rollout import EpisodeSpec, RolloutConfig, RolloutEngine

# 0.6 s episodes (30 ticks) in the empty room, the go-to-goal agent flying: a few seconds for the module.
SHORT = RolloutConfig(max_time_s=0.6)
RANDOMISED = dataclasses.replace(SHORT, domain_randomization=DomainRandomization())


def _spec(sim_seed: int, nominal_vehicle: bool = False) -> EpisodeSpec:
    world = make_world("empty", 0)
    spawn, goal = np.array([0.0, 0.0, 1.5]), np.array([0.0, 5.0, 1.5])
    return EpisodeSpec(world, spawn, goal, sim_seed, 0, nominal_vehicle=nominal_vehicle)


@pytest.fixture(scope="module")
def policy(tmp_path_factory: pytest.TempPathFactory) -> Policy:
    tmp = tmp_path_factory.mktemp("models")
    build_test_encoder(tmp / "encoder.onnx")
    build_go_to_goal_agent(tmp / "agent.onnx")
    return load_models(tmp / "encoder.onnx", tmp / "agent.onnx")


def test_without_randomisation_an_episode_flies_the_engines_vehicle(policy: Policy) -> None:
    engine = RolloutEngine(SHORT)
    rec = engine.fly_student(policy, _spec(5))
    assert rec.vehicle == {} and engine.sim.config is engine.sim_config


def test_the_episodes_seed_picks_the_vehicle_and_the_onboard_side_keeps_its_hover(policy: Policy) -> None:
    engine = RolloutEngine(RANDOMISED)
    first = engine.fly_student(policy, _spec(5))
    other = engine.fly_student(policy, _spec(6))
    again = engine.fly_student(policy, _spec(5))
    # The record carries the draw of the spec's sim_seed; the same spec flies the same vehicle, bit for bit.
    _, expected = randomized_sim_config(engine.sim_config, DomainRandomization(), 5)
    assert first.vehicle == expected == again.vehicle
    np.testing.assert_array_equal(first.positions_enu_m, again.positions_enu_m)
    assert other.vehicle["mass_kg"] != first.vehicle["mass_kg"]
    nominal = RolloutEngine(SHORT).fly_student(policy, _spec(5))
    assert not np.array_equal(first.positions_enu_m, nominal.positions_enu_m)  # and it flies differently
    # The simulated vehicle changed; the core still converts accelerations with the PX4 parameter's 0.5.
    flight = engine.start(policy, _spec(5))
    assert flight.engine.sim.config.airframe.hover_thrust_norm == pytest.approx(
        first.vehicle["hover_thrust_norm"]
    )
    assert first.vehicle["hover_thrust_norm"] != pytest.approx(0.5)
    assert flight.core.config.attitude.hover_thrust_norm == 0.5


def test_a_nominal_episode_after_randomised_ones_flies_as_on_a_fresh_engine(policy: Policy) -> None:
    # One engine flies many episodes (DAgger's workers): a randomised vehicle must not leak into the next.
    engine = RolloutEngine(RANDOMISED)
    engine.fly_student(policy, _spec(5))
    nominal = engine.fly_student(policy, _spec(7, nominal_vehicle=True))
    fresh = RolloutEngine(SHORT).fly_student(policy, _spec(7))
    assert nominal.vehicle == {} and fresh.vehicle == {}
    np.testing.assert_array_equal(nominal.positions_enu_m, fresh.positions_enu_m)


def test_dagger_randomises_its_training_rollouts_only(tmp_path: Path) -> None:
    encoder = tmp_path / "encoder.onnx"
    build_test_encoder(encoder)
    off = DaggerTrainer(PRESETS["small"], encoder, tmp_path / "off")
    assert off.rollout_config.domain_randomization is None
    on = DaggerTrainer(
        dataclasses.replace(PRESETS["small"], domain_randomization=True), encoder, tmp_path / "on"
    )
    assert on.rollout_config.domain_randomization == DomainRandomization()
    assert not any(s.nominal_vehicle for s in on._train_specs(0))
    assert all(s.nominal_vehicle for s in on._val_specs())
    # Custom ranges in the rollout configuration are kept when the run turns randomisation on.
    narrow = DomainRandomization(mass_scale=(0.95, 1.05))
    custom = DaggerTrainer(
        dataclasses.replace(PRESETS["small"], domain_randomization=True),
        encoder,
        tmp_path / "custom",
        rollout=dataclasses.replace(SHORT, domain_randomization=narrow),
    )
    assert custom.rollout_config.domain_randomization == narrow
    assert on.contract().training["dagger"]["domain_randomization"] is True


def test_the_cli_flag_turns_it_on(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[dagger.DaggerConfig] = []

    class Recorder:
        def __init__(self, config: dagger.DaggerConfig, *args: object, **kwargs: object) -> None:
            seen.append(config)

        def run(self, resume: bool = True) -> DaggerResult:
            return DaggerResult(tmp_path, [], 0, tmp_path / "agent.onnx")

    monkeypatch.setattr(dagger, "DaggerTrainer", Recorder)
    encoder = tmp_path / "encoder.onnx"
    assert dagger.main(["--encoder", str(encoder), "--out", str(tmp_path / "a")]) == 0
    assert (
        dagger.main(["--encoder", str(encoder), "--out", str(tmp_path / "b"), "--domain-randomization"]) == 0
    )
    assert [c.domain_randomization for c in seen] == [False, True]
