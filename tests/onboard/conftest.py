"""Fixtures shared by the onboard tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from onboard.testing_models import build_go_to_goal_agent, build_test_encoder


@pytest.fixture(scope="session")
def models(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(encoder.onnx, agent.onnx): the fixed-weight test encoder and the analytic go-to-goal agent (3 m/s^2)."""
    d = tmp_path_factory.mktemp("models")
    build_test_encoder(d / "encoder.onnx")
    build_go_to_goal_agent(d / "agent.onnx", a_max_m_s2=3.0)
    return d / "encoder.onnx", d / "agent.onnx"
