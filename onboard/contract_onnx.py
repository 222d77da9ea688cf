"""The contract in an ONNX file: stored in ``metadata_props`` under ``CONTRACT_KEY`` (writing needs ``onnx``,
reading only onnxruntime, which is all the vehicle has).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from onboard.contract_model import ModelContract
from onboard.contract_specs import CONTRACT_KEY, ContractError

__all__ = ["contract_from_metadata", "read_contract", "write_contract"]


def write_contract(onnx_path_or_model: str | os.PathLike[str] | Any, contract: ModelContract) -> Any:
    """Stores a contract in an ONNX model's ``metadata_props`` (replacing an existing entry).

    Needs the ``onnx`` package (training workstation, not the vehicle).

    Args:
        onnx_path_or_model: a path to an ONNX file (rewritten in place) or an ``onnx.ModelProto`` (modified
            in place).
        contract: the contract to store.

    Returns:
        The modified ``onnx.ModelProto``.
    """
    import onnx

    text = contract.to_json()
    is_path = isinstance(onnx_path_or_model, str | os.PathLike)
    model: Any = onnx.load(os.fspath(onnx_path_or_model)) if is_path else onnx_path_or_model
    kept = [p for p in model.metadata_props if p.key != CONTRACT_KEY]
    del model.metadata_props[:]
    for p in kept:
        model.metadata_props.add(key=p.key, value=p.value)
    model.metadata_props.add(key=CONTRACT_KEY, value=text)
    if is_path:
        onnx.save(model, os.fspath(onnx_path_or_model))
    return model


def contract_from_metadata(metadata: Mapping[str, str], source: str) -> ModelContract:
    """Parses the contract out of a model's custom metadata map.

    Args:
        metadata: key -> value (e.g. onnxruntime's ``get_modelmeta().custom_metadata_map``).
        source: what to call the model in error messages (usually its path).

    Returns:
        The contract.

    Raises:
        ContractError: missing entry or invalid contract, the message prefixed with ``source``.
    """
    if CONTRACT_KEY not in metadata:
        raise ContractError(
            f"{source}: no '{CONTRACT_KEY}' entry in the ONNX metadata_props (not a latentpilot model?)"
        )
    try:
        return ModelContract.from_json(metadata[CONTRACT_KEY])
    except ContractError as e:
        raise ContractError(f"{source}: {e}") from e


def read_contract(onnx_path: str | os.PathLike[str]) -> ModelContract:
    """Reads and validates the contract of an ONNX file (with onnxruntime only).

    Args:
        onnx_path: the ONNX file.

    Returns:
        The contract.

    Raises:
        ContractError: unreadable file, missing entry, bad JSON, wrong version, missing or invalid fields.
    """
    import onnxruntime as ort

    path = Path(onnx_path)
    if not path.is_file():
        raise ContractError(f"{path}: no such file")
    try:
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises several unrelated types for unreadable files
        raise ContractError(f"{path}: not a readable ONNX model: {e}") from e
    return contract_from_metadata(session.get_modelmeta().custom_metadata_map, str(path))
