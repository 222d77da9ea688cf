"""ONNX export of the CVAE encoder (mean only) and decoder, each carrying the model contract.

* ``encoder.onnx``: input ``occupancy`` float32 (N, 1, 16, 64, 64), values 0/1 -> output ``z`` float32
  (N, 50), the posterior *mean* (no sampling, no log-variance output: the vehicle uses the mean, thesis
  3.5.1 step 3). The input is float32 rather than uint8 so the graph is exactly the trained network; the
  onboard ``EncoderSession`` reads the graph's input type and casts the uint8 occupancy grid into its float32
  input buffer.
* ``decoder.onnx``: input ``z`` float32 (N, 50) -> output ``occupancy_prob`` float32 (N, 1, 16, 64, 64),
  sigmoid probabilities of the raw occupancy. A two-output model (``CvaeConfig.outputs == 2``) has a second
  output ``inflated_prob`` of the same shape, the inflated occupancy (``training.cvae.targets``); it comes
  second because the onboard loader uses a graph's first output, so every consumer of the raw
  reconstruction (the ground station's decoded view, the recorder) works with either.

The batch dimension is symbolic (the contract allows it; the onboard runtime binds batch 1, offline evaluation
may run larger batches). The contract is written with ``onboard.contract.write_contract`` (the single
contract implementation) and checked against the graph by the onboard loader in the tests.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import onnx
import torch
from torch import nn

from onboard.contract import LidarSpec, ModelContract, write_contract
from training.cvae.model import Cvae, CvaeConfig

OPSET = 17
ENCODER_INPUT = "occupancy"
ENCODER_OUTPUT = "z"
DECODER_INPUT = "z"
DECODER_OUTPUT = "occupancy_prob"
DECODER_INFLATED_OUTPUT = "inflated_prob"


class _EncoderMean(nn.Module):
    """The encoder graph as deployed: occupancy -> mean of z."""

    def __init__(self, model: Cvae) -> None:
        super().__init__()
        self.encoder = model.encoder

    def forward(self, occupancy: torch.Tensor) -> torch.Tensor:
        mean, _ = self.encoder(occupancy)
        return mean


class _DecoderHeads(nn.Module):
    """A two-output decoder as deployed: z -> (raw occupancy probabilities, inflated ones)."""

    def __init__(self, model: Cvae) -> None:
        super().__init__()
        self.decoder = model.decoder

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        prob = self.decoder(z)
        return prob[:, :1], prob[:, 1:]


def code_revision(repo: str | os.PathLike[str] | None = None) -> str:
    """``git rev-parse HEAD`` of the repository (with "-dirty" if it has uncommitted changes), or "unknown".

    Args:
        repo: a directory inside the repository (default: this file's).
    """
    where = Path(repo) if repo is not None else Path(__file__).resolve().parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=where,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{head}-dirty" if status else head or "unknown"


def make_contract(
    role: Literal["encoder", "decoder"],
    config: CvaeConfig,
    *,
    training: Mapping[str, Any] | None = None,
    metrics: Mapping[str, float] | None = None,
    voxel_size_m: float = 0.2,
    truncation_m: float = 0.8,
    occupancy_threshold_m: float = 0.1,
    unknown_is_occupied: bool = True,
    lidar: LidarSpec | None = None,
    revision: str | None = None,
) -> ModelContract:
    """The contract of an exported CVAE half (thesis 3.5.1 perception settings by default).

    Args:
        role: "encoder" or "decoder".
        config: the architecture (gives grid shape and latent size).
        training: description of the training data and run.
        metrics: headline validation metrics.
        voxel_size_m: voxel edge.
        truncation_m: TSDF truncation.
        occupancy_threshold_m: binarisation threshold.
        unknown_is_occupied: unknown voxels binarised as occupied.
        lidar: the LiDAR of the training data (default OS1-64).
        revision: code revision (default: :func:`code_revision`).

    Returns:
        The validated contract.
    """
    return ModelContract(
        role=role,
        grid_shape=config.grid_shape,
        grid_axes=("z", "y", "x"),
        voxel_size_m=voxel_size_m,
        truncation_m=truncation_m,
        occupancy_threshold_m=occupancy_threshold_m,
        unknown_is_occupied=unknown_is_occupied,
        lidar=lidar or LidarSpec(),
        latent_size=config.latent_size,
        training={"architecture": config.to_dict(), **dict(training or {})},
        code_revision=revision if revision is not None else code_revision(),
        metrics=dict(metrics or {}),
    )


def _check_contract(model: Cvae, contract: ModelContract, role: str) -> ModelContract:
    if contract.role != role:
        contract = dataclasses.replace(contract, role=role)  # type: ignore[arg-type]
    if tuple(contract.grid_shape) != tuple(model.config.grid_shape):
        raise ValueError(f"contract grid_shape {contract.grid_shape} != model {model.config.grid_shape}")
    if contract.latent_size != model.config.latent_size:
        raise ValueError(f"contract latent_size {contract.latent_size} != model {model.config.latent_size}")
    return contract


def _export(
    module: nn.Module,
    example: torch.Tensor,
    path: str | os.PathLike[str],
    input_name: str,
    output_names: list[str],
    contract: ModelContract,
) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    module.eval()
    with torch.no_grad(), warnings.catch_warnings():
        # The TorchScript exporter, on purpose: it needs no onnxscript and gives a plain Conv/Gemm graph for
        # this model; its deprecation notice is known and would only clutter training logs.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            module,
            (example,),
            str(tmp),
            input_names=[input_name],
            output_names=output_names,
            dynamic_axes={input_name: {0: "batch"}, **{name: {0: "batch"} for name in output_names}},
            opset_version=OPSET,
            do_constant_folding=True,
            dynamo=False,
        )
    proto = onnx.load(str(tmp))
    proto.producer_name = "latentpilot.training.cvae"
    write_contract(proto, contract)
    onnx.checker.check_model(proto, full_check=True)
    onnx.save(proto, str(tmp))
    os.replace(tmp, p)  # a reader never sees a half-written model


def _cpu_copy(model: Cvae) -> Cvae:
    # Export from a contiguous-layout CPU copy in eval mode; the caller's model is left untouched.
    copy = Cvae(model.config)
    copy.load_state_dict({k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()})
    return copy.eval()


def export_encoder(
    model: Cvae, path: str | os.PathLike[str], contract: ModelContract | None = None
) -> ModelContract:
    """Writes ``encoder.onnx``: occupancy (N, 1, Z, Y, X) float32 -> z mean (N, latent).

    Args:
        model: the trained CVAE.
        path: destination file (written atomically).
        contract: the contract to embed (its role is set to "encoder"); default :func:`make_contract`.

    Returns:
        The contract written.

    Raises:
        ValueError: the contract's grid shape or latent size disagrees with the model.
    """
    contract = _check_contract(model, contract or make_contract("encoder", model.config), "encoder")
    example = torch.zeros(1, 1, *model.config.grid_shape)
    _export(_EncoderMean(_cpu_copy(model)), example, path, ENCODER_INPUT, [ENCODER_OUTPUT], contract)
    return contract


def export_decoder(
    model: Cvae, path: str | os.PathLike[str], contract: ModelContract | None = None
) -> ModelContract:
    """Writes ``decoder.onnx``: z (N, latent) float32 -> occupancy probabilities (N, 1, Z, Y, X).

    A two-output model also gets the ``inflated_prob`` output (see the module docstring).

    Args:
        model: the trained CVAE.
        path: destination file (written atomically).
        contract: the contract to embed (its role is set to "decoder"); default :func:`make_contract`.

    Returns:
        The contract written.

    Raises:
        ValueError: the contract's grid shape or latent size disagrees with the model.
    """
    contract = _check_contract(model, contract or make_contract("decoder", model.config), "decoder")
    example = torch.zeros(1, model.config.latent_size)
    copy = _cpu_copy(model)
    if model.config.outputs == 2:
        heads: nn.Module = _DecoderHeads(copy)
        names = [DECODER_OUTPUT, DECODER_INFLATED_OUTPUT]
    else:
        heads, names = copy.decoder, [DECODER_OUTPUT]
    _export(heads, example, path, DECODER_INPUT, names, contract)
    return contract
