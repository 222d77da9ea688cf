"""The memory remedy (thesis 5.3.2, 5.3.5): stacked latents in the contract, the onboard builder and the core."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from onboard.contract import ContractError, ModelContract, read_contract
from onboard.core import PilotCore
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.policy import ObservationBuilder, load_models
from onboard.testing_models import build_test_encoder
from training.agent.dagger import PRESETS, DaggerTrainer, load_shard
from training.agent.model import AgentConfig, AgentMLP, agent_contract, export_agent

LATENT = 50


@pytest.fixture(scope="module")
def memory_models(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, AgentMLP]:
    d = tmp_path_factory.mktemp("memory")
    enc = build_test_encoder(d / "encoder.onnx", latent_size=LATENT)
    torch.manual_seed(3)
    cfg = AgentConfig("small", latent_size=LATENT, latent_history=2)
    model = AgentMLP(cfg).eval()
    export_agent(model, d / "agent.onnx", agent_contract(enc, cfg, revision="test"))
    return d / "encoder.onnx", d / "agent.onnx", model


def test_the_contract_lays_out_the_history_after_the_latent(memory_models) -> None:
    _, agent, _ = memory_models
    c = read_contract(agent)
    assert [(s.name, s.size) for s in c.observation or ()] == [
        ("latent", LATENT),
        ("latent_history", 2 * LATENT),
        ("goal_minus_position", 3),
        ("velocity", 3),
    ]
    assert c.latent_history_length == 2 and c.observation_size == 3 * LATENT + 6


def test_a_history_that_is_not_whole_latents_is_refused(memory_models) -> None:
    _, agent, _ = memory_models
    data = read_contract(agent).to_dict()
    data["observation"][1]["size"] = LATENT + 7
    with pytest.raises(ContractError, match=r"latent_history.*multiple of latent_size 50"):
        ModelContract.from_json(json.dumps(data))


def test_the_builder_stacks_newest_first_and_refuses_a_bare_latent(memory_models) -> None:
    _, agent, _ = memory_models
    builder = ObservationBuilder(read_contract(agent))
    stack = np.arange(3 * LATENT, dtype=np.float32).reshape(3, LATENT)
    obs = builder.build(stack, np.array([1.0, 2.0, 3.0]), np.zeros(3), np.array([0.2, 0.0, 0.0]))
    assert np.array_equal(obs[:LATENT], stack[0])
    assert np.array_equal(obs[LATENT : 3 * LATENT], stack[1:].reshape(-1))
    assert np.allclose(obs[3 * LATENT : 3 * LATENT + 3], [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match=r"latent must have shape \(3, 50\)"):
        builder.build(stack[0], np.zeros(3), np.zeros(3), np.zeros(3))


def test_the_core_shifts_its_latent_memory_one_scan_at_a_time(memory_models, tmp_path: Path) -> None:
    sim_mod = pytest.importorskip("sim_bridge.simulator")
    from sim_bridge.estimator import EstimatorConfig
    from sim_bridge.lidar import LidarConfig

    enc, agent, model = memory_models
    policy = load_models(enc, agent)
    sim = sim_mod.Simulator(sim_mod.SimConfig(lidar=LidarConfig(), estimator=EstimatorConfig.perfect()))
    sim.reset("wall_ahead", seed=0, spawn_enu_m=(0.0, 0.0, 1.5), yaw_enu_rad=math.pi / 2, airborne=True)
    meta = tmp_path / "meta.json"
    sim.lidar.write_metadata(meta)
    core = PilotCore(policy, LidarGeometry.from_metadata_json(meta))
    # Before any scan: the all-unknown latent in every row.
    assert core.latents.shape == (3, LATENT) and np.all(core.latents == core.latent)
    seen: list[np.ndarray] = []
    # Climbing while it scans changes what each frame shows, so consecutive latents differ.
    setpoint = dataclasses.replace(sim.hover_setpoint(), thrust_norm=0.56)
    while len(seen) < 3:
        sim.step(setpoint, duration_s=0.02)
        for frame in sim.take_lidar_frames():
            s = sim.true_state
            seen.append(
                core.integrate_scan(frame.range_m_destaggered, s.position_enu_m, s.quat_enu_flu).latent
            )
            if len(seen) == 1:
                # The first scan fills the memory: no fake history of the unknown grid.
                assert all(np.array_equal(row, seen[0]) for row in core.latents)
    assert not np.allclose(seen[2], seen[1])
    assert np.array_equal(core.latents, np.stack([seen[2], seen[1], seen[0]]))
    # act() feeds that stack to the agent: the same numbers as torch on the builder's observation.
    goal, pos, vel = np.array([0.0, 2.0, 1.5]), np.array([0.0, 0.0, 1.5]), np.zeros(3)
    accel = core.act(pos, vel, 0.0, goal).accel_enu_m_s2
    obs = ObservationBuilder(read_contract(agent)).build(core.latents, goal, pos, vel).copy()
    with torch.no_grad():
        u = model(torch.from_numpy(obs[None])).numpy()[0]
    assert np.allclose(accel, policy.agent.a_max_m_s2 * u, atol=1e-5)


def test_dagger_trains_a_memory_agent_on_its_own_observation_layout(tmp_path: Path) -> None:
    encoder = tmp_path / "encoder.onnx"
    build_test_encoder(encoder)
    config = dataclasses.replace(
        PRESETS["small"], iterations=1, latent_history=2, latent_noise_std=0.5, epochs_per_iteration=20
    )
    result = DaggerTrainer(config, encoder, tmp_path / "run").run()
    (m0,) = result.history
    obs, _ = load_shard(tmp_path / "run" / "data" / "iter_000.npz")
    assert obs.shape == (m0.new_samples, 3 * LATENT + 6)
    # The history rows are earlier scans' latents: they lag the newest latent, so they differ somewhere.
    assert not np.allclose(obs[:, :LATENT], obs[:, LATENT : 2 * LATENT])
    assert m0.train_loss_after < m0.train_loss_before
    assert read_contract(result.best_agent_path).latent_history_length == 2
    load_models(encoder, result.best_agent_path)
