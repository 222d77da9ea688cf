"""The models the product ships: they load through the onboard gate and their model card describes them."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from onboard.contract import read_contract
from onboard.policy import load_models
from onboard.testing_models import build_go_to_goal_agent

MODELS = Path(__file__).resolve().parents[2] / "onboard" / "models"
CARD = MODELS / "MODEL_CARD.md"
SHIPPED = [p for p in (MODELS / "encoder.onnx", MODELS / "decoder.onnx") if p.exists()]

pytestmark = pytest.mark.skipif(not SHIPPED, reason="no shipped models")


def test_shipped_encoder_and_decoder_pass_the_start_up_gate(tmp_path: Path) -> None:
    build_go_to_goal_agent(tmp_path / "agent.onnx")
    agent = MODELS / "agent.onnx" if (MODELS / "agent.onnx").exists() else tmp_path / "agent.onnx"
    policy = load_models(MODELS / "encoder.onnx", agent, MODELS / "decoder.onnx")
    c = policy.encoder_contract
    assert c.grid_shape == (16, 64, 64) and tuple(c.grid_axes) == ("z", "y", "x")
    assert c.latent_size == 50 and c.voxel_size_m == pytest.approx(0.2)
    assert (c.lidar.rows, c.lidar.columns) == (64, 512)
    # An all-unknown grid (nothing observed yet) and an all-free one must encode to different latents.
    z_unknown = policy.encoder.encode(np.ones(c.grid_shape, dtype=np.uint8))
    z_free = policy.encoder.encode(np.zeros(c.grid_shape, dtype=np.uint8))
    assert np.all(np.isfinite(z_unknown)) and np.linalg.norm(z_unknown - z_free) > 1e-3


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_model_card_lists_the_shipped_files_and_their_metrics(path: Path) -> None:
    card = CARD.read_text()
    assert hashlib.sha256(path.read_bytes()).hexdigest() in card, f"{path.name} changed but the card did not"
    metrics = read_contract(path).metrics
    assert f"{metrics['f1']:.4f}" in card and f"{metrics['precision']:.4f}" in card


AGENT = MODELS / "agent.onnx"


@pytest.mark.skipif(not AGENT.exists(), reason="no shipped agent")
def test_shipped_agent_passes_the_gate_with_the_shipped_encoder_and_its_card_describes_it() -> None:
    policy = load_models(MODELS / "encoder.onnx", AGENT, MODELS / "decoder.onnx")
    c = policy.agent_contract
    assert c.control_rate_hz == 50.0 and c.action is not None and c.action.activation == "tanh"
    # Trained on the shipped encoder: the agent records which encoder revision produced its latents.
    assert c.training["encoder_revision"] == policy.encoder_contract.code_revision
    card = CARD.read_text()
    assert hashlib.sha256(AGENT.read_bytes()).hexdigest() in card, "agent.onnx changed but the card did not"
    # The card states the validation figures the agent was chosen by (never test figures).
    assert f"{c.metrics['val_goal_rate']:.3f}" in card and f"{c.metrics['val_bc_loss']:.4f}" in card
    # Hovering in observed free space with a goal 5 m away on each side: a finite command within a_max whose
    # horizontal part has a positive component towards the goal.
    stack = np.repeat(
        policy.encoder.encode(np.zeros(c.grid_shape, np.uint8))[None], 1 + c.latent_history_length, 0
    )
    here = np.array([0.0, 0.0, 1.5])
    # Observed free space all round: no obstacle in any near-field cell, where the agent reads them.
    near = None if c.near_field is None else np.zeros(c.near_field.size, np.float32)
    for direction in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]):
        d = np.array(direction)
        accel = policy.act(stack, here + 5.0 * d, here, np.zeros(3), near)
        assert np.all(np.isfinite(accel)) and float(np.max(np.abs(accel))) <= c.action.a_max_m_s2 + 1e-9
        assert float(accel[:2] @ d[:2]) > 0.5, (direction, accel)
