"""The agent MLPs of thesis 4.5.1: shapes, the tanh bound, the contract, ONNX export, parity, onboard loader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from onboard.contract import check_compatible, read_contract
from onboard.policy import ObservationBuilder, load_models
from onboard.testing_models import build_test_encoder
from training.agent.model import (
    AGENT_INPUT,
    AgentConfig,
    AgentMLP,
    ObservationScales,
    agent_contract,
    export_agent,
)


def _linear_widths(model: AgentMLP) -> list[tuple[int, int]]:
    return [(m.in_features, m.out_features) for m in model.net if isinstance(m, torch.nn.Linear)]


def test_thesis_architectures_have_the_4_5_1_layer_widths() -> None:
    large = AgentMLP(AgentConfig("large", latent_size=50))
    small = AgentMLP(AgentConfig("small", latent_size=50))
    assert _linear_widths(large) == [(56, 128), (128, 256), (256, 128), (128, 3)]
    assert _linear_widths(small) == [(56, 256), (256, 128), (128, 3)]
    assert isinstance(large.net[-1], torch.nn.Tanh) and isinstance(small.net[-1], torch.nn.Tanh)
    assert sum(isinstance(m, torch.nn.ReLU) for m in large.net) == 3


def test_output_is_bounded_by_tanh_even_for_huge_inputs() -> None:
    torch.manual_seed(0)
    model = AgentMLP(AgentConfig("large", latent_size=8))
    x = 1e4 * torch.randn(256, 14)
    with torch.no_grad():
        u = model(x)
    assert u.shape == (256, 3)
    assert float(u.abs().max()) <= 1.0
    # Large inputs saturate: the bound is reached, which a missing tanh would have exceeded.
    assert float(u.abs().max()) > 0.99


def test_unknown_architecture_and_latent_mismatch_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown architecture"):
        AgentConfig("huge")
    enc = build_test_encoder(tmp_path / "enc.onnx", latent_size=50)
    with pytest.raises(ValueError, match="latent_size"):
        agent_contract(enc, AgentConfig(latent_size=32))


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[AgentMLP, Path, Path]:
    d = tmp_path_factory.mktemp("agent")
    enc_contract = build_test_encoder(d / "encoder.onnx")
    torch.manual_seed(1)
    cfg = AgentConfig(
        "large", latent_size=enc_contract.latent_size, a_max_m_s2=2.5, scales=ObservationScales()
    )
    model = AgentMLP(cfg).eval()
    contract = agent_contract(
        enc_contract, cfg, training={"data": "none (test)"}, metrics={"val_bc_loss": 0.5}, revision="test-rev"
    )
    export_agent(model, d / "agent.onnx", contract)
    return model, d / "encoder.onnx", d / "agent.onnx"


def test_export_writes_the_agent_contract(exported: tuple[AgentMLP, Path, Path]) -> None:
    _, enc, agent = exported
    c = read_contract(agent)
    assert c.role == "agent"
    assert [s.name for s in c.observation or ()] == ["latent", "goal_minus_position", "velocity"]
    assert c.observation_size == 56
    assert c.action is not None and c.action.a_max_m_s2 == 2.5 and c.action.activation == "tanh"
    assert c.control_rate_hz == 50.0
    assert c.training["architecture"]["hidden"] == [128, 256, 128]
    assert c.metrics == {"val_bc_loss": 0.5} and c.code_revision == "test-rev"
    check_compatible(read_contract(enc), c)  # raises on any shared-field mismatch


def test_onnx_matches_torch(exported: tuple[AgentMLP, Path, Path]) -> None:
    model, _, agent = exported
    session = ort.InferenceSession(str(agent), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).normal(0.0, 2.0, size=(64, 56)).astype(np.float32)
    (onnx_out,) = session.run(None, {AGENT_INPUT: x})
    with torch.no_grad():
        torch_out = model(torch.from_numpy(x)).numpy()
    assert np.max(np.abs(onnx_out - torch_out)) < 1e-5


def test_onboard_loader_accepts_it_and_scales_by_a_max(exported: tuple[AgentMLP, Path, Path]) -> None:
    model, enc, agent = exported
    policy = load_models(enc, agent)
    rng = np.random.default_rng(2)
    z = rng.normal(size=50).astype(np.float32)
    goal, pos, vel = np.array([3.0, -2.0, 1.5]), np.array([0.5, 0.5, 1.5]), np.array([0.3, -0.2, 0.0])
    accel = policy.act(z, goal, pos, vel)
    # The same observation through the onboard builder of the exported contract, then torch, then a_max.
    obs = ObservationBuilder(read_contract(agent)).build(z, goal, pos, vel).copy()
    assert np.allclose(obs[50:53], 0.1 * (goal - pos)) and np.allclose(obs[53:], 0.5 * vel)
    with torch.no_grad():
        u = model(torch.from_numpy(obs[None])).numpy()[0]
    assert np.allclose(accel, 2.5 * u, atol=1e-5)
