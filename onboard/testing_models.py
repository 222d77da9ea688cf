"""Small analytic ONNX models with valid contracts: test doubles of the learned encoder, agent and decoder.

They exercise the full deployment path (files, contracts, onnxruntime, shapes, scaling) with behaviour that a
test can compute independently:

* encoder: the mean occupancy of each 4 x 8 x 8 voxel block (256 features) times a fixed seeded matrix plus a
  fixed bias, i.e. ``z = W^T pool(occupancy) + b``;
* agent: a saturated PD go-to-goal law that ignores the latent (its weights are zero):
  ``accel = a_max * tanh((kp * (goal - position) - kd * velocity) / a_max)`` per axis, which is ``kp e - kd
  v`` for small commands and saturates smoothly at ``a_max``;
* decoder: ``sigmoid(W z)`` on the 4 x 8 x 8 block grid, each block value repeated over its voxels.

Needs the ``onnx`` package (a dev/training dependency); the flight code never imports this module.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import onnx
from onnx import TensorProto, helper, numpy_helper

from onboard.contract import (
    CONTROL_RATE_HZ,
    ActionSpec,
    ModelContract,
    NearFieldSpec,
    ObservationSlice,
    write_contract,
)

OPSET = 17
IR_VERSION = 8
# Block size of the test encoder's pooling, per grid axis (z, y, x).
POOL_BLOCK = (4, 8, 8)


def _blocks(grid_shape: tuple[int, int, int]) -> tuple[int, int, int]:
    for n, b in zip(grid_shape, POOL_BLOCK, strict=True):
        if n % b != 0:
            raise ValueError(f"grid_shape {grid_shape} must be divisible by the pooling block {POOL_BLOCK}")
    return (grid_shape[0] // POOL_BLOCK[0], grid_shape[1] // POOL_BLOCK[1], grid_shape[2] // POOL_BLOCK[2])


def encoder_test_weights(
    grid_shape: tuple[int, int, int] = (16, 64, 64), latent_size: int = 50, seed: int = 0
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Returns the test encoder's (weights (n_blocks, latent_size), bias (latent_size,)) for a seed."""
    n_features = int(np.prod(_blocks(grid_shape)))
    rng = np.random.default_rng(seed)
    weights = rng.normal(0.0, 1.0, size=(n_features, latent_size)).astype(np.float32)
    bias = rng.normal(0.0, 0.1, size=latent_size).astype(np.float32)
    return weights, bias


def _save(model: onnx.ModelProto, path: str | os.PathLike[str], contract: ModelContract) -> ModelContract:
    onnx.checker.check_model(model)
    write_contract(model, contract)
    # The folder is made as needed: the README's one-liners write into out/, which a fresh clone lacks.
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, os.fspath(path))
    return contract


def _model(graph: onnx.GraphProto, producer: str) -> onnx.ModelProto:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name=producer)
    model.ir_version = IR_VERSION
    return model


def build_test_encoder(
    path: str | os.PathLike[str],
    *,
    grid_shape: tuple[int, int, int] = (16, 64, 64),
    latent_size: int = 50,
    input_dtype: str = "uint8",
    seed: int = 0,
    contract_overrides: Mapping[str, Any] | None = None,
) -> ModelContract:
    """Writes the test encoder: (1, 1, *grid_shape) occupancy -> (1, latent_size) z.

    Args:
        path: where to write the ONNX file.
        grid_shape: (z, y, x) grid shape (each divisible by ``POOL_BLOCK``).
        latent_size: length of z.
        input_dtype: "uint8" or "float32", the graph's input element type.
        seed: seed of the fixed weights (see :func:`encoder_test_weights`).
        contract_overrides: ModelContract fields to override (to build deliberately mismatched models).

    Returns:
        The contract written into the file.
    """
    bz, by, bx = _blocks(grid_shape)
    pz, py, px = POOL_BLOCK
    weights, bias = encoder_test_weights(grid_shape, latent_size, seed)
    elem = {"uint8": TensorProto.UINT8, "float32": TensorProto.FLOAT}[input_dtype]
    nodes = [helper.make_node("Cast", ["occupancy"], ["occ_f"], to=TensorProto.FLOAT)]
    nodes += [
        # (1,1,Z,Y,X) -> (1, bz,pz, by,py, bx,px): split each axis into (block, within-block).
        helper.make_node("Reshape", ["occ_f", "split_shape"], ["split"]),
        helper.make_node("ReduceMean", ["split"], ["pooled"], axes=[2, 4, 6], keepdims=0),
        helper.make_node("Reshape", ["pooled", "flat_shape"], ["features"]),
        helper.make_node("MatMul", ["features", "W"], ["zw"]),
        helper.make_node("Add", ["zw", "b"], ["z"]),
    ]
    initializers = [
        numpy_helper.from_array(np.array([1, bz, pz, by, py, bx, px], dtype=np.int64), "split_shape"),
        numpy_helper.from_array(np.array([1, bz * by * bx], dtype=np.int64), "flat_shape"),
        numpy_helper.from_array(weights, "W"),
        numpy_helper.from_array(bias.reshape(1, latent_size), "b"),
    ]
    graph = helper.make_graph(
        nodes,
        "latentpilot_test_encoder",
        [helper.make_tensor_value_info("occupancy", elem, [1, 1, *grid_shape])],
        [helper.make_tensor_value_info("z", TensorProto.FLOAT, [1, latent_size])],
        initializers,
    )
    fields: dict[str, Any] = {
        "role": "encoder",
        "grid_shape": tuple(grid_shape),
        "latent_size": latent_size,
        "training": {"kind": "analytic test double", "model": "block-mean pooling + fixed random projection"},
        "code_revision": "onboard.testing_models",
    }
    fields.update(contract_overrides or {})
    return _save(_model(graph, "latentpilot.testing_models"), path, ModelContract(**fields))


def go_to_goal_contract(
    *,
    a_max_m_s2: float = ActionSpec.a_max_m_s2,
    goal_scale: float = 0.1,
    velocity_scale: float = 0.5,
    latent_size: int = 50,
    control_rate_hz: float = CONTROL_RATE_HZ,
    **overrides: Any,
) -> ModelContract:
    """Returns the contract of the go-to-goal agent (observation [latent, goal - position, velocity]).

    Args:
        a_max_m_s2: action scale.
        goal_scale: multiplier of goal - position (1/m) before the network.
        velocity_scale: multiplier of velocity (s/m) before the network.
        latent_size: length of the latent slice.
        control_rate_hz: the rate stated in the contract.
        **overrides: other ModelContract fields.
    """
    fields: dict[str, Any] = {
        "role": "agent",
        "latent_size": latent_size,
        "observation": (
            ObservationSlice("latent", latent_size, 1.0, "-"),
            ObservationSlice("goal_minus_position", 3, goal_scale, "ENU"),
            ObservationSlice("velocity", 3, velocity_scale, "ENU"),
        ),
        "action": ActionSpec(size=3, activation="tanh", a_max_m_s2=a_max_m_s2, frame="ENU"),
        "control_rate_hz": control_rate_hz,
        "training": {"kind": "analytic test double", "model": "saturated PD go-to-goal, latent ignored"},
        "code_revision": "onboard.testing_models",
    }
    fields.update(overrides)
    return ModelContract(**fields)


def build_go_to_goal_agent(
    path: str | os.PathLike[str],
    *,
    a_max_m_s2: float = ActionSpec.a_max_m_s2,
    kp_1_s2: float = 1.0,
    kd_1_s: float = 2.0,
    goal_scale: float = 0.1,
    velocity_scale: float = 0.5,
    latent_size: int = 50,
    control_rate_hz: float = CONTROL_RATE_HZ,
    latent_history: int = 0,
    near_field: NearFieldSpec | None = None,
    near_field_gain_m_s2: float = 0.0,
    contract_overrides: Mapping[str, Any] | None = None,
) -> ModelContract:
    """Writes the go-to-goal agent: observation (N, obs_size) -> normalized action (N, 3).

    The graph is ``tanh(obs @ W)`` with W zero on the latent, ``kp / (a_max * goal_scale)`` on the diagonal
    of the goal slice and ``-kd / (a_max * velocity_scale)`` on the velocity slice, so that with the
    contract's input scaling and the runtime's a_max scaling the commanded acceleration is
    ``a_max * tanh((kp * (goal - position) - kd * velocity) / a_max)``.

    Args:
        path: where to write the ONNX file.
        a_max_m_s2: acceleration limit (contract action scale).
        kp_1_s2: position gain.
        kd_1_s: velocity gain (2 * sqrt(kp) is critically damped for the unsaturated double integrator).
        goal_scale: contract scale of goal - position.
        velocity_scale: contract scale of velocity.
        latent_size: length of the (ignored) latent slice.
        control_rate_hz: contract control rate.
        latent_history: previous latents the observation stacks after the newest (ignored, like it).
        near_field: the observation ends with these near-field cells.
        near_field_gain_m_s2: each cell's proximity adds this to the pre-tanh east command (0: the cells are
            read, then ignored), so that a test can see them reach the network.
        contract_overrides: ModelContract fields to override.

    Returns:
        The contract written into the file.
    """
    overrides = dict(contract_overrides or {})
    if near_field is not None or latent_history:
        latent, goal, velocity = (
            go_to_goal_contract(
                latent_size=latent_size, goal_scale=goal_scale, velocity_scale=velocity_scale
            ).observation
            or ()
        )
        history = (ObservationSlice("latent_history", latent_size * latent_history, 1.0, "-"),)
        near = () if near_field is None else (ObservationSlice("near_field", near_field.size, 1.0, "ENU"),)
        overrides.setdefault("observation", (latent, *history[: bool(latent_history)], goal, velocity, *near))
        overrides.setdefault("near_field", near_field)
    contract = go_to_goal_contract(
        a_max_m_s2=a_max_m_s2,
        goal_scale=goal_scale,
        velocity_scale=velocity_scale,
        latent_size=latent_size,
        control_rate_hz=control_rate_hz,
        **overrides,
    )
    obs_size = contract.observation_size
    weights = np.zeros((obs_size, 3), dtype=np.float32)
    goal_at = latent_size * (1 + latent_history)
    for i in range(3):
        weights[goal_at + i, i] = kp_1_s2 / (a_max_m_s2 * goal_scale)
        weights[goal_at + 3 + i, i] = -kd_1_s / (a_max_m_s2 * velocity_scale)
    weights[goal_at + 6 :, 0] = near_field_gain_m_s2 / a_max_m_s2
    graph = helper.make_graph(
        [
            helper.make_node("MatMul", ["observation", "W"], ["pre"]),
            helper.make_node("Tanh", ["pre"], ["action"]),
        ],
        "latentpilot_go_to_goal_agent",
        [helper.make_tensor_value_info("observation", TensorProto.FLOAT, ["N", obs_size])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["N", 3])],
        [numpy_helper.from_array(weights, "W")],
    )
    return _save(_model(graph, "latentpilot.testing_models"), path, contract)


def build_test_decoder(
    path: str | os.PathLike[str],
    *,
    grid_shape: tuple[int, int, int] = (16, 64, 64),
    latent_size: int = 50,
    seed: int = 1,
    contract_overrides: Mapping[str, Any] | None = None,
) -> ModelContract:
    """Writes the test decoder: (1, latent_size) z -> (1, 1, *grid_shape) occupancy probability.

    Args:
        path: where to write the ONNX file.
        grid_shape: (z, y, x) grid shape (each divisible by ``POOL_BLOCK``).
        latent_size: length of z.
        seed: seed of the fixed weights.
        contract_overrides: ModelContract fields to override.

    Returns:
        The contract written into the file.
    """
    bz, by, bx = _blocks(grid_shape)
    pz, py, px = POOL_BLOCK
    rng = np.random.default_rng(seed)
    weights = rng.normal(0.0, 0.3, size=(latent_size, bz * by * bx)).astype(np.float32)
    nodes = [
        helper.make_node("MatMul", ["z", "W"], ["logits"]),
        helper.make_node("Sigmoid", ["logits"], ["p"]),
        # Repeat each block value over its voxels: (1,1,bz,1,by,1,bx,1) -> expand -> (1,1,Z,Y,X).
        helper.make_node("Reshape", ["p", "block_shape"], ["p_blocks"]),
        helper.make_node("Expand", ["p_blocks", "expand_shape"], ["p_expanded"]),
        helper.make_node("Reshape", ["p_expanded", "out_shape"], ["reconstruction"]),
    ]
    initializers = [
        numpy_helper.from_array(weights, "W"),
        numpy_helper.from_array(np.array([1, 1, bz, 1, by, 1, bx, 1], dtype=np.int64), "block_shape"),
        numpy_helper.from_array(np.array([1, 1, bz, pz, by, py, bx, px], dtype=np.int64), "expand_shape"),
        numpy_helper.from_array(np.array([1, 1, *grid_shape], dtype=np.int64), "out_shape"),
    ]
    graph = helper.make_graph(
        nodes,
        "latentpilot_test_decoder",
        [helper.make_tensor_value_info("z", TensorProto.FLOAT, [1, latent_size])],
        [helper.make_tensor_value_info("reconstruction", TensorProto.FLOAT, [1, 1, *grid_shape])],
        initializers,
    )
    fields: dict[str, Any] = {
        "role": "decoder",
        "grid_shape": tuple(grid_shape),
        "latent_size": latent_size,
        "training": {
            "kind": "analytic test double",
            "model": "fixed random projection + sigmoid, block upsampling",
        },
        "code_revision": "onboard.testing_models",
    }
    fields.update(contract_overrides or {})
    return _save(_model(graph, "latentpilot.testing_models"), path, ModelContract(**fields))
