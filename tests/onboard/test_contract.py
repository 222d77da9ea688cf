"""Model contract: schema, strict parsing with exact messages, ONNX metadata, cross-model and graph checks."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from onboard import testing_models as tm
from onboard.contract import (
    CONTRACT_KEY,
    ContractError,
    LidarSpec,
    ModelContract,
    check_compatible,
    check_graph_io,
    read_contract,
    write_contract,
)


def encoder_contract(**kw: Any) -> ModelContract:
    return ModelContract(role="encoder", **kw)


def agent_contract(**kw: Any) -> ModelContract:
    return tm.go_to_goal_contract(**kw)


def agent_dict(**changes: Any) -> dict[str, Any]:
    d = agent_contract().to_dict()
    d.update(changes)
    return d


def parse(d: dict[str, Any]) -> ModelContract:
    return ModelContract.from_json(json.dumps(d))


def plain_agent_graph(
    path: Path, obs_size: int = 56, out_size: int = 3, with_contract: ModelContract | None = None
) -> Path:
    w = numpy_helper.from_array(np.zeros((obs_size, out_size), dtype=np.float32), "W")
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "W"], ["pre"]), helper.make_node("Tanh", ["pre"], ["u"])],
        "g",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, obs_size])],
        [helper.make_tensor_value_info("u", TensorProto.FLOAT, [1, out_size])],
        [w],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if with_contract is not None:
        write_contract(model, with_contract)
    onnx.save(model, str(path))
    return path


# --- schema -------------------------------------------------------------------------------------------------


def test_defaults_are_the_design_values() -> None:
    c = encoder_contract()
    assert c.contract_version == 1
    assert c.grid_shape == (16, 64, 64) and c.grid_axes == ("z", "y", "x")
    assert (c.voxel_size_m, c.truncation_m, c.occupancy_threshold_m) == (0.2, 0.8, 0.1)
    assert c.unknown_is_occupied is True
    assert c.lidar == LidarSpec("OS1-64", 64, 512, (-22.5, 22.5), 10.0)
    assert c.latent_size == 50


def test_json_round_trip() -> None:
    c = agent_contract(metrics={"success_rate": 0.74, "collisions": 12})
    back = ModelContract.from_json(c.to_json())
    assert back == c
    assert back.observation_size == 56
    assert [s.name for s in back.observation or ()] == ["latent", "goal_minus_position", "velocity"]


def test_json_is_plain_json_with_the_documented_fields() -> None:
    d = json.loads(agent_contract().to_json())
    assert d["lidar"] == {
        "name": "OS1-64",
        "rows": 64,
        "columns": 512,
        "vertical_fov_deg": [-22.5, 22.5],
        "rate_hz": 10.0,
    }
    assert d["observation"][1] == {"name": "goal_minus_position", "size": 3, "scale": 0.1, "frame": "ENU"}
    assert d["action"] == {"size": 3, "activation": "tanh", "a_max_m_s2": 3.0, "frame": "ENU"}


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("latent_size"), "contract: missing field 'latent_size'"),
        (lambda d: d.pop("contract_version"), "contract: missing field 'contract_version'"),
        (lambda d: d.update(extra=1), "contract: unknown field 'extra'"),
        (
            lambda d: d.update(contract_version=2),
            "contract_version: unsupported version 2 (this runtime reads version 1)",
        ),
        (lambda d: d.update(contract_version="1"), "contract_version: expected an integer, got '1'"),
        (lambda d: d.update(latent_size=True), "latent_size: expected an integer, got True"),
        (lambda d: d.update(latent_size=50.0), "latent_size: expected an integer, got 50.0"),
        (lambda d: d.update(voxel_size_m="0.2"), "voxel_size_m: expected a number, got '0.2'"),
        (lambda d: d.update(voxel_size_m=-0.2), "voxel_size_m: must be > 0, got -0.2"),
        (lambda d: d.update(unknown_is_occupied=1), "unknown_is_occupied: expected true or false, got 1"),
        (
            lambda d: d.update(role="planner"),
            "role: must be one of ['encoder', 'agent', 'decoder'], got 'planner'",
        ),
        (lambda d: d.update(grid_shape=[16, 64]), "grid_shape: expected 3 integers, got 2"),
        (
            lambda d: d.update(grid_axes=["z", "y", "y"]),
            "grid_axes: expected a permutation of x, y, z, got ['z', 'y', 'y']",
        ),
        (lambda d: d["lidar"].pop("rows"), "lidar: missing field 'rows'"),
        (
            lambda d: d["lidar"].update(vertical_fov_deg=[22.5, -22.5]),
            "lidar.vertical_fov_deg: expected -90 <= low < high <= 90, got [22.5, -22.5]",
        ),
        (lambda d: d["observation"][0].update(size=32), "observation[0].size: 'latent' has size 50, got 32"),
        (
            lambda d: d["observation"][2].update(name="attitude"),
            "observation[2].name: unknown observation 'attitude' "
            "(known: latent, latent_history, goal_minus_position, velocity, near_field)",
        ),
        (
            lambda d: d["observation"][2].update(name="latent", size=50, frame="-"),
            "observation[2].name: 'latent' appears twice",
        ),
        (
            lambda d: d["observation"][1].update(frame="NED"),
            "observation[1].frame: 'goal_minus_position' is in frame 'ENU', got 'NED'",
        ),
        (
            lambda d: d["observation"][1].update(scale=0),
            "observation[1].scale: must be finite and non-zero, got 0.0",
        ),
        (lambda d: d["observation"][1].pop("scale"), "observation[1]: missing field 'scale'"),
        (
            lambda d: d.update(observation=[d["observation"][1]]),
            "observation: must contain the 'latent' slice",
        ),
        (
            lambda d: d.update(observation=None),
            "observation: an agent contract must state its observation layout",
        ),
        (
            lambda d: d.update(control_rate_hz=None),
            "control_rate_hz: an agent contract must state its control rate",
        ),
        (
            lambda d: d["action"].update(activation="linear"),
            "action.activation: must be one of ['tanh'], got 'linear'",
        ),
        (lambda d: d["action"].update(a_max_m_s2=0), "action.a_max_m_s2: must be > 0, got 0.0"),
        (lambda d: d["action"].update(size=2), "action.size: must be 3 (an acceleration), got 2"),
        (lambda d: d["action"].update(frame="NED"), "action.frame: must be 'ENU', got 'NED'"),
        (lambda d: d.update(metrics={"f1": "high"}), "metrics.f1: expected a number, got 'high'"),
        (lambda d: d.update(training=[]), "training: expected a JSON object, got list"),
    ],
)
def test_from_json_refuses_with_exact_message(mutate: Any, message: str) -> None:
    d = agent_dict()
    mutate(d)
    with pytest.raises(ContractError) as err:
        parse(d)
    assert str(err.value) == message


def test_encoder_contract_must_not_state_agent_fields() -> None:
    d = encoder_contract().to_dict()
    d["control_rate_hz"] = 50.0
    with pytest.raises(ContractError) as err:
        parse(d)
    assert str(err.value) == "control_rate_hz: only an agent contract states it (role is 'encoder'); use null"


def test_bad_json_and_non_finite_numbers() -> None:
    with pytest.raises(ContractError, match=r"^contract is not valid JSON: "):
        ModelContract.from_json("{not json")
    with pytest.raises(ContractError, match=r"^contract is not valid JSON: .*NaN"):
        ModelContract.from_json(
            agent_contract().to_json().replace('"voxel_size_m": 0.2', '"voxel_size_m": NaN')
        )
    with pytest.raises(ContractError) as err:
        ModelContract.from_json("[1, 2]")
    assert str(err.value) == "contract: expected a JSON object, got list"


def test_constructor_validates_too() -> None:
    with pytest.raises(ContractError, match="latent_size: must be > 0"):
        encoder_contract(latent_size=0)


# --- ONNX metadata ------------------------------------------------------------------------------------------


def test_write_and_read_contract(tmp_path: Path) -> None:
    path = plain_agent_graph(tmp_path / "a.onnx")
    c = agent_contract(code_revision="abc123")
    write_contract(path, c)
    assert read_contract(path) == c
    # Writing again replaces the entry rather than adding a second one, and keeps other metadata.
    model = onnx.load(str(path))
    model.metadata_props.add(key="author", value="lab")
    write_contract(model, dataclasses.replace(c, code_revision="def456"))
    keys = [p.key for p in model.metadata_props]
    assert keys.count(CONTRACT_KEY) == 1 and "author" in keys
    onnx.save(model, str(path))
    assert read_contract(path).code_revision == "def456"


def test_read_contract_missing_entry(tmp_path: Path) -> None:
    path = plain_agent_graph(tmp_path / "bare.onnx")
    with pytest.raises(ContractError) as err:
        read_contract(path)
    assert (
        str(err.value)
        == f"{path}: no 'latentpilot.contract' entry in the ONNX metadata_props (not a latentpilot model?)"
    )


def _with_raw_entry(path: Path, text: str) -> Path:
    model = onnx.load(str(path))
    model.metadata_props.add(key=CONTRACT_KEY, value=text)
    onnx.save(model, str(path))
    return path


def test_read_contract_bad_json(tmp_path: Path) -> None:
    path = _with_raw_entry(plain_agent_graph(tmp_path / "a.onnx"), '{"contract_version": 1,')
    with pytest.raises(ContractError, match=rf"^{path}: contract is not valid JSON: "):
        read_contract(path)


def test_read_contract_wrong_version(tmp_path: Path) -> None:
    d = agent_dict(contract_version=7)
    path = _with_raw_entry(plain_agent_graph(tmp_path / "a.onnx"), json.dumps(d))
    with pytest.raises(ContractError) as err:
        read_contract(path)
    assert str(err.value) == f"{path}: contract_version: unsupported version 7 (this runtime reads version 1)"


def test_read_contract_missing_field(tmp_path: Path) -> None:
    d = agent_dict()
    del d["voxel_size_m"]
    path = _with_raw_entry(plain_agent_graph(tmp_path / "a.onnx"), json.dumps(d))
    with pytest.raises(ContractError) as err:
        read_contract(path)
    assert str(err.value) == f"{path}: contract: missing field 'voxel_size_m'"


def test_read_contract_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(ContractError) as err:
        read_contract(tmp_path / "nope.onnx")
    assert str(err.value) == f"{tmp_path / 'nope.onnx'}: no such file"
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(ContractError, match=r"junk.onnx: not a readable ONNX model: "):
        read_contract(junk)


# --- cross-checks -------------------------------------------------------------------------------------------


def test_compatible_set_passes() -> None:
    check_compatible(encoder_contract(), agent_contract(), ModelContract(role="decoder"))


def test_latent_size_mismatch() -> None:
    with pytest.raises(ContractError) as err:
        check_compatible(encoder_contract(latent_size=32), agent_contract())
    assert str(err.value) == (
        "incompatible models: latent_size: encoder 32, agent 50; "
        "observation 'latent' size: encoder latent_size 32, agent expects 50"
    )


def test_several_differences_are_all_listed() -> None:
    enc = encoder_contract(voxel_size_m=0.1, grid_shape=(16, 32, 32))
    dec = ModelContract(role="decoder", lidar=LidarSpec(name="OS0-32", rows=32))
    with pytest.raises(ContractError) as err:
        check_compatible(enc, agent_contract(), dec)
    assert str(err.value) == (
        "incompatible models: grid_shape: encoder [16, 32, 32], agent [16, 64, 64]; "
        "voxel_size_m: encoder 0.1, agent 0.2; "
        "grid_shape: encoder [16, 32, 32], decoder [16, 64, 64]; "
        "voxel_size_m: encoder 0.1, decoder 0.2; "
        "lidar: encoder OS1-64 64x512 fov [-22.5, 22.5] deg 10.0 Hz, "
        "decoder OS0-32 32x512 fov [-22.5, 22.5] deg 10.0 Hz"
    )


def test_other_shared_fields_are_compared() -> None:
    for change in (
        {"truncation_m": 1.0},
        {"occupancy_threshold_m": 0.05},
        {"unknown_is_occupied": False},
        {"grid_axes": ("x", "y", "z")},
    ):
        with pytest.raises(ContractError, match=f"{next(iter(change))}: encoder"):
            check_compatible(encoder_contract(**change), agent_contract())


def test_tiny_float_differences_are_tolerated() -> None:
    check_compatible(encoder_contract(voxel_size_m=0.2 * (1 + 1e-12)), agent_contract())


def test_swapped_roles_are_refused() -> None:
    with pytest.raises(ContractError) as err:
        check_compatible(agent_contract(), encoder_contract())
    assert str(err.value).startswith(
        "incompatible models: the encoder model's contract has role 'agent'; "
        "the agent model's contract has role 'encoder'"
    )


def test_provenance_may_differ() -> None:
    check_compatible(
        encoder_contract(code_revision="a", metrics={"f1": 0.9}, training={"samples": 100000}),
        agent_contract(code_revision="b", metrics={"success": 0.7}),
    )


# --- graph shapes -------------------------------------------------------------------------------------------


def _session(path: Path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def test_graph_io_matches(tmp_path: Path) -> None:
    c = tm.build_go_to_goal_agent(tmp_path / "a.onnx")
    check_graph_io(_session(tmp_path / "a.onnx"), c, "agent")  # symbolic batch accepted
    e = tm.build_test_encoder(tmp_path / "e.onnx")
    check_graph_io(_session(tmp_path / "e.onnx"), e, "encoder")


def test_graph_input_shape_mismatch(tmp_path: Path) -> None:
    path = plain_agent_graph(tmp_path / "a.onnx", obs_size=40)
    with pytest.raises(ContractError) as err:
        check_graph_io(_session(path), agent_contract(), "agent.onnx")
    assert str(err.value) == "agent.onnx: input 'obs' has shape (1, 40), the agent contract needs (1, 56)"


def test_graph_output_shape_mismatch(tmp_path: Path) -> None:
    path = plain_agent_graph(tmp_path / "a.onnx", out_size=2)
    with pytest.raises(ContractError) as err:
        check_graph_io(_session(path), agent_contract(), "agent.onnx")
    assert str(err.value) == "agent.onnx: output 'u' has shape (1, 2), the agent contract needs (1, 3)"


def test_encoder_graph_for_another_grid(tmp_path: Path) -> None:
    tm.build_test_encoder(tmp_path / "e.onnx", grid_shape=(16, 32, 32))
    with pytest.raises(ContractError) as err:
        check_graph_io(_session(tmp_path / "e.onnx"), encoder_contract(), "encoder.onnx")
    assert str(err.value) == (
        "encoder.onnx: input 'occupancy' has shape (1, 1, 16, 32, 32), "
        "the encoder contract needs (1, 1, 16, 64, 64)"
    )
