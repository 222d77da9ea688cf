"""ONNX export of the CVAE: checker, torch/onnxruntime parity, contract round trip, onboard loader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from onboard.contract import CONTRACT_KEY, read_contract
from onboard.policy import ModelLoadError, load_models
from onboard.testing_models import build_go_to_goal_agent
from training.cvae.export import (
    DECODER_INPUT,
    DECODER_OUTPUT,
    ENCODER_INPUT,
    ENCODER_OUTPUT,
    export_decoder,
    export_encoder,
    make_contract,
)
from training.cvae.model import Cvae, CvaeConfig


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Cvae, Path, Path]:
    torch.manual_seed(0)
    model = Cvae(CvaeConfig.preset("arch4")).eval()
    out = tmp_path_factory.mktemp("onnx")
    contract = make_contract(
        "encoder",
        model.config,
        training={"data": "synthetic test grids", "samples": 0},
        metrics={"f1": 0.5, "object_recall": 0.25},
        revision="test-revision",
    )
    export_encoder(model, out / "encoder.onnx", contract)
    export_decoder(model, out / "decoder.onnx", contract)  # role is switched to "decoder"
    return model, out / "encoder.onnx", out / "decoder.onnx"


def _grids(n: int, seed: int) -> np.ndarray:
    return (np.random.default_rng(seed).random((n, 1, 16, 64, 64)) < 0.3).astype(np.float32)


def test_models_pass_the_onnx_checker_and_carry_one_contract(exported: tuple[Cvae, Path, Path]) -> None:
    _, enc, dec = exported
    for path in (enc, dec):
        proto = onnx.load(str(path))
        onnx.checker.check_model(proto, full_check=True)
        assert [p.key for p in proto.metadata_props].count(CONTRACT_KEY) == 1
    enc_graph = onnx.load(str(enc)).graph
    assert [o.name for o in enc_graph.output] == [ENCODER_OUTPUT]  # the mean only, no log-variance
    assert not any(n.op_type.startswith("Random") for n in enc_graph.node)  # no sampling in the graph


def test_encoder_parity_with_torch(exported: tuple[Cvae, Path, Path]) -> None:
    model, enc, _ = exported
    session = ort.InferenceSession(str(enc), providers=["CPUExecutionProvider"])
    assert session.get_inputs()[0].type == "tensor(float)"
    x = _grids(3, 1)  # a batch of 3: the batch axis is symbolic
    (z_ort,) = session.run([ENCODER_OUTPUT], {ENCODER_INPUT: x})
    with torch.no_grad():
        z_torch = model.encoder(torch.from_numpy(x))[0].numpy()
    assert z_ort.shape == (3, 50)
    assert np.max(np.abs(z_ort - z_torch)) < 1e-4


def test_decoder_parity_with_torch(exported: tuple[Cvae, Path, Path]) -> None:
    model, _, dec = exported
    session = ort.InferenceSession(str(dec), providers=["CPUExecutionProvider"])
    z = np.random.default_rng(2).normal(size=(2, 50)).astype(np.float32)
    (p_ort,) = session.run([DECODER_OUTPUT], {DECODER_INPUT: z})
    with torch.no_grad():
        p_torch = model.decoder(torch.from_numpy(z)).numpy()
    assert p_ort.shape == (2, 1, 16, 64, 64)
    assert np.max(np.abs(p_ort - p_torch)) < 1e-4
    assert p_ort.min() >= 0.0 and p_ort.max() <= 1.0


def test_contract_round_trips(exported: tuple[Cvae, Path, Path]) -> None:
    _, enc, dec = exported
    c_enc, c_dec = read_contract(enc), read_contract(dec)
    assert c_enc.role == "encoder" and c_dec.role == "decoder"
    for c in (c_enc, c_dec):
        assert c.grid_shape == (16, 64, 64) and c.grid_axes == ("z", "y", "x")
        assert (c.voxel_size_m, c.truncation_m, c.occupancy_threshold_m) == (0.2, 0.8, 0.1)
        assert c.unknown_is_occupied and c.lidar.name == "OS1-64" and c.latent_size == 50
        assert c.code_revision == "test-revision"
        assert c.metrics == {"f1": 0.5, "object_recall": 0.25}
        assert c.training["data"] == "synthetic test grids"
        assert c.training["architecture"]["conv_filters"] == [8, 16, 32, 64]
    expected = make_contract(
        "encoder",
        CvaeConfig(),
        training={"data": "synthetic test grids", "samples": 0},
        metrics={"f1": 0.5, "object_recall": 0.25},
        revision="test-revision",
    )
    assert c_enc.to_dict() == expected.to_dict()


def test_onboard_loader_accepts_the_models_and_matches_torch(
    exported: tuple[Cvae, Path, Path], tmp_path: Path
) -> None:
    model, enc, dec = exported
    agent = tmp_path / "agent.onnx"
    build_go_to_goal_agent(agent)
    policy = load_models(enc, agent, dec, threads=1)
    assert policy.encoder.input_dtype == np.float32
    grid = _grids(1, 3)[0, 0].astype(np.uint8)  # what the onboard binarisation produces
    z = policy.encoder.encode(grid)
    with torch.no_grad():
        z_torch = model.encoder(torch.from_numpy(grid[None, None]))[0][0].numpy()
        p_torch = model.decoder(torch.from_numpy(z_torch[None]))[0, 0].numpy()
    assert np.max(np.abs(z - z_torch)) < 1e-4
    assert policy.decoder is not None
    assert np.max(np.abs(policy.decoder.decode(z) - p_torch)) < 1e-4


def test_onboard_loader_refuses_a_decoder_as_encoder(
    exported: tuple[Cvae, Path, Path], tmp_path: Path
) -> None:
    _, _, dec = exported
    agent = tmp_path / "agent.onnx"
    build_go_to_goal_agent(agent)
    with pytest.raises(ModelLoadError, match="role"):
        load_models(dec, agent)


def test_export_rejects_a_contract_for_another_model(tmp_path: Path) -> None:
    model = Cvae(CvaeConfig.preset("arch6"))  # latent 100
    with pytest.raises(ValueError, match="latent_size"):
        export_encoder(model, tmp_path / "e.onnx", make_contract("encoder", CvaeConfig(), revision="x"))
    assert not (tmp_path / "e.onnx").exists()
