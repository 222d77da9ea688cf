"""Checks of a model set against its contracts: the three files agree with each other (``check_compatible``)
and each graph's inputs and outputs have the shapes and types its contract implies (``check_graph_io``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

from onboard.contract_model import ModelContract
from onboard.contract_specs import ContractError, LidarSpec

if TYPE_CHECKING:
    import onnxruntime

__all__ = ["SHARED_FIELDS", "Dim", "check_compatible", "check_graph_io", "expected_io_shapes"]

# Float fields compare with this relative tolerance across files (JSON round trips are exact; this only
# forgives a value written as 0.2 in one exporter and 0.2000000001 in another).
_REL_TOL = 1e-9

# Fields every file of one model set must agree on (all describe the perception pipeline or the latent).
SHARED_FIELDS: tuple[str, ...] = (
    "contract_version",
    "grid_shape",
    "grid_axes",
    "voxel_size_m",
    "truncation_m",
    "occupancy_threshold_m",
    "unknown_is_occupied",
    "lidar",
    "latent_size",
)


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=_REL_TOL, abs_tol=0.0)
    if isinstance(a, LidarSpec) and isinstance(b, LidarSpec):
        return all(_same(x, y) for x, y in zip(_lidar_items(a), _lidar_items(b), strict=True))
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _lidar_items(spec: LidarSpec) -> tuple[object, ...]:
    return (spec.name, spec.rows, spec.columns, spec.vertical_fov_deg, spec.rate_hz)


def _show(value: object) -> str:
    if isinstance(value, LidarSpec):
        return (
            f"{value.name} {value.rows}x{value.columns} fov [{value.vertical_fov_deg[0]}, "
            f"{value.vertical_fov_deg[1]}] deg {value.rate_hz} Hz"
        )
    if isinstance(value, tuple):
        return str(list(value))
    return repr(value)


def check_compatible(
    encoder_contract: ModelContract,
    agent_contract: ModelContract,
    decoder_contract: ModelContract | None = None,
) -> None:
    """Refuses a set of models that were not trained to work together.

    Args:
        encoder_contract: the encoder's contract.
        agent_contract: the agent's contract.
        decoder_contract: the decoder's contract, if a decoder is used.

    Raises:
        ContractError: listing every role mismatch and every shared field that differs, with both values.
    """
    problems: list[str] = []
    named = [("encoder", encoder_contract), ("agent", agent_contract)]
    if decoder_contract is not None:
        named.append(("decoder", decoder_contract))
    for expected_role, c in named:
        if c.role != expected_role:
            problems.append(f"the {expected_role} model's contract has role {c.role!r}")
    for other_name, other in named[1:]:
        for name in SHARED_FIELDS:
            a, b = getattr(encoder_contract, name), getattr(other, name)
            if not _same(a, b):
                problems.append(f"{name}: encoder {_show(a)}, {other_name} {_show(b)}")
    if agent_contract.observation is not None:
        latent_slices = [s for s in agent_contract.observation if s.name == "latent"]
        if latent_slices and latent_slices[0].size != encoder_contract.latent_size:
            problems.append(
                f"observation 'latent' size: encoder latent_size {encoder_contract.latent_size}, "
                f"agent expects {latent_slices[0].size}"
            )
    if problems:
        raise ContractError("incompatible models: " + "; ".join(problems))


# ----------------------------------------------------------------------------------------------------
# Graph shapes
# ----------------------------------------------------------------------------------------------------

Dim = int | str | None


def _shape_matches(actual: Sequence[Dim], expected: Sequence[int]) -> bool:
    """Batch (first) dimension may be symbolic or 1; all others must be fixed and equal."""
    if len(actual) != len(expected):
        return False
    first, *rest = actual
    if not (first == 1 or not isinstance(first, int)):
        return False
    return all(isinstance(a, int) and a == e for a, e in zip(rest, expected[1:], strict=True))


def _fmt_shape(shape: Sequence[Dim]) -> str:
    return "(" + ", ".join("?" if d is None else str(d) for d in shape) + ")"


def expected_io_shapes(contract: ModelContract) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Returns (input shape, first output shape) a graph with this contract must have (batch dimension 1).

    Encoder: (1, 1, *grid_shape) -> (1, latent_size). Agent: (1, observation_size) -> (1, 3). Decoder:
    (1, latent_size) -> (1, 1, *grid_shape).
    """
    grid = (1, 1, *contract.grid_shape)
    if contract.role == "encoder":
        return grid, (1, contract.latent_size)
    if contract.role == "agent":
        assert contract.action is not None  # guaranteed by validation
        return (1, contract.observation_size), (1, contract.action.size)
    return (1, contract.latent_size), grid


_ENCODER_INPUT_TYPES = ("tensor(uint8)", "tensor(float)")


def check_graph_io(session: onnxruntime.InferenceSession, contract: ModelContract, source: str) -> None:
    """Checks that an ONNX graph's input/output shapes and types agree with its contract.

    The graph must have exactly one input. The first output is the one used (an encoder may also output, e.g.,
    the log-variance; only the mean, its first output, is used). Element types: encoder input uint8 or float,
    everything else float.

    Args:
        session: an onnxruntime session of the graph.
        contract: its contract.
        source: what to call the model in error messages.

    Raises:
        ContractError: naming the tensor, its shape and the expected one.
    """
    inputs = session.get_inputs()
    outputs = session.get_outputs()
    want_in, want_out = expected_io_shapes(contract)
    if len(inputs) != 1:
        raise ContractError(
            f"{source}: a {contract.role} graph must have exactly 1 input, it has {len(inputs)}"
        )
    if not outputs:
        raise ContractError(f"{source}: the graph has no outputs")
    tin, tout = inputs[0], outputs[0]
    if not _shape_matches(tin.shape, want_in):
        raise ContractError(
            f"{source}: input {tin.name!r} has shape {_fmt_shape(tin.shape)}, "
            f"the {contract.role} contract needs {_fmt_shape(want_in)}"
        )
    if not _shape_matches(tout.shape, want_out):
        raise ContractError(
            f"{source}: output {tout.name!r} has shape {_fmt_shape(tout.shape)}, "
            f"the {contract.role} contract needs {_fmt_shape(want_out)}"
        )
    allowed_in = _ENCODER_INPUT_TYPES if contract.role == "encoder" else ("tensor(float)",)
    if tin.type not in allowed_in:
        raise ContractError(
            f"{source}: input {tin.name!r} has type {tin.type}, expected one of {list(allowed_in)}"
        )
    if tout.type != "tensor(float)":
        raise ContractError(f"{source}: output {tout.name!r} has type {tout.type}, expected tensor(float)")
