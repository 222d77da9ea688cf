"""Regression tests of the parser bugs the fuzzers found (each input is the minimal form of a finding).

Before the fixes every one of these escaped as an undocumented exception (OverflowError, RecursionError,
UnicodeDecodeError, a bare ValueError, KeyError, TypeError, AttributeError, OSError) or, for the dataset
manifest, was accepted and broke later users of the manifest.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from benchmarks.fuzz_targets import _contract_seeds, _manifest_seed
from onboard.contract import CONTRACT_KEY, ContractError, contract_from_metadata
from onboard.mission import MissionError, load_mission, mission_from_dict
from training.dataset.store import (
    DatasetIntegrityError,
    Manifest,
    ShardedOccupancyDataset,
    ShardRecord,
)

pytestmark = pytest.mark.fuzz

_HUGE_INT = 10**400  # valid JSON; float() of it overflows
_DEEP = 100_000  # nesting past the interpreter's recursion limit


# ------------------------------------------------------------------------------------------------ mission


def _write(tmp_path: Path, name: str, content: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(content)
    return path


@pytest.mark.parametrize(
    "doc",
    [
        {"goals": [[_HUGE_INT, 0, 1]]},
        {"goals": [[0, 0, 1]], "reach_radius_m": _HUGE_INT},
        {"goals": [[0, 0, 1]], "map": {"bounds_enu_m": [[-_HUGE_INT, 0, 0], [1, 1, 1]]}},
    ],
)
def test_mission_integer_too_large_for_a_float_is_a_mission_error(doc: dict[str, Any]) -> None:
    with pytest.raises(MissionError, match=r"finite|reach_radius_m"):
        mission_from_dict(doc)


def test_mission_huge_integer_in_a_json_file(tmp_path: Path) -> None:
    path = _write(tmp_path, "m.json", b'{"goals": [[' + b"1" * 400 + b", 0, 1]]}")
    with pytest.raises(MissionError):
        load_mission(path)


def test_mission_file_that_is_not_utf8(tmp_path: Path) -> None:
    path = _write(tmp_path, "m.toml", b"goals = [[0, 0, 1]]\n# \xff\xfe\n")
    with pytest.raises(MissionError, match="cannot read"):
        load_mission(path)


def test_mission_integer_past_the_int_string_digit_limit(tmp_path: Path) -> None:
    # json.loads raises a plain ValueError (not JSONDecodeError) for integers past 4300 digits.
    path = _write(tmp_path, "m.json", b'{"goals": [[' + b"9" * 5000 + b", 0, 1]]}")
    with pytest.raises(MissionError, match="not valid JSON"):
        load_mission(path)


@pytest.mark.parametrize(
    ("name", "content"), [("m.json", b"[" * _DEEP), ("m.toml", b"goals = " + b"[" * _DEEP)]
)
def test_mission_nested_too_deep(tmp_path: Path, name: str, content: bytes) -> None:
    with pytest.raises(MissionError, match="not valid"):
        load_mission(_write(tmp_path, name, content))


def test_valid_mission_still_loads(tmp_path: Path) -> None:
    path = _write(tmp_path, "m.json", json.dumps({"goals": [[1, 2, 3]], "reach_radius_m": 2}).encode())
    mission = load_mission(path)
    assert mission.goals[0].tolist() == [1.0, 2.0, 3.0]
    assert mission.reach_radius_m == 2.0


# ----------------------------------------------------------------------------------------------- contract


def _contract_text(**changes: Any) -> str:
    doc = _contract_seeds()[0]
    doc.update(changes)
    return json.dumps(doc)


@pytest.mark.parametrize(
    "text",
    [
        "[" * _DEEP,
        _contract_text(voxel_size_m=_HUGE_INT),
        _contract_text(metrics={"success_rate": -_HUGE_INT}),
        _contract_text(control_rate_hz=_HUGE_INT),
    ],
    ids=["nested", "voxel_size", "metric", "control_rate"],
)
def test_contract_reader_raises_only_contract_errors(text: str) -> None:
    with pytest.raises(ContractError):
        contract_from_metadata({CONTRACT_KEY: text}, "model.onnx")


def test_contract_training_nested_too_deep_to_serialise() -> None:
    # json.loads nests a little deeper than json.dumps can serialise again; the validator must refuse it.
    depth = 1
    while True:
        nested: Any = 0
        for _ in range(depth):
            nested = [nested]
        try:
            json.dumps(nested)
        except RecursionError:
            break
        depth *= 2
    text = _contract_text(training={"x": "@"}).replace('"@"', "[" * depth + "0" + "]" * depth)
    with pytest.raises(ContractError):
        contract_from_metadata({CONTRACT_KEY: text}, "model.onnx")


def test_valid_contract_still_reads() -> None:
    contract = contract_from_metadata({CONTRACT_KEY: _contract_text()}, "model.onnx")
    assert contract.role == "agent"
    assert contract.voxel_size_m == 0.2


# ----------------------------------------------------------------------------------------------- manifest


@pytest.fixture
def dataset(tmp_path: Path) -> tuple[Path, dict[str, Any]]:
    return tmp_path, _manifest_seed(tmp_path)


def _save(root: Path, doc: Any) -> None:
    (root / "manifest.json").write_text(json.dumps(doc))


def _train_record(doc: dict[str, Any]) -> dict[str, Any]:
    record: dict[str, Any] = doc["shards"]["train"]["0"]
    return record


@pytest.mark.parametrize(
    "mutate",
    [
        lambda d: d.pop("identity"),  # KeyError
        lambda d: d.update(plan=[1, 2]),  # AttributeError/TypeError
        lambda d: d.update(shards={"train": 5}),  # AttributeError
        lambda d: _train_record(d).update(collisions_=1),  # unknown field: TypeError
        lambda d: _train_record(d).pop("occupancy"),  # KeyError
        lambda d: _train_record(d).update(occupancy=[1]),  # TypeError
        lambda d: _train_record(d).update(samples="2"),  # summary()/loader arithmetic on a str
        lambda d: _train_record(d).update(world_kinds=5),  # summary() iterates it
        lambda d: _train_record(d).update(episode_samples=[1]),  # zip(strict=True) in summary()
        lambda d: _train_record(d)["occupancy"].update(path="../../etc/passwd"),  # leaves the dataset
        lambda d: _train_record(d)["occupancy"].update(path="/etc/passwd"),
        lambda d: _train_record(d)["occupancy"].update(path="train/" + "9" * 300),  # OSError: name too long
        lambda d: _train_record(d)["occupancy"].update(bytes="12608"),
        lambda d: d["plan"].update(val=float("inf")),  # int(inf): OverflowError
    ],
)
def test_malformed_manifest_is_a_value_error(dataset: tuple[Path, dict[str, Any]], mutate: Any) -> None:
    root, doc = dataset
    mutate(doc)
    _save(root, doc)
    with pytest.raises(ValueError):
        Manifest.load(root)


def test_manifest_nested_too_deep(tmp_path: Path) -> None:
    (tmp_path / "manifest.json").write_text("[" * _DEEP)
    with pytest.raises(ValueError):
        Manifest.load(tmp_path)


@pytest.mark.parametrize(
    "shape", [None, [16, 64], ["a", 1, 2], [-16, -64, 64], [16, float("-inf"), 64], [1e308, 64, 64]]
)
def test_bad_grid_shape_is_an_integrity_error(dataset: tuple[Path, dict[str, Any]], shape: Any) -> None:
    root, doc = dataset
    doc["identity"]["grid_shape_zyx"] = shape
    _save(root, doc)
    with pytest.raises(DatasetIntegrityError, match="grid_shape_zyx"):
        ShardedOccupancyDataset(root, "train")


def test_observed_mask_of_another_shape_is_an_integrity_error(dataset: tuple[Path, dict[str, Any]]) -> None:
    root, doc = dataset
    val = doc["shards"]["val"]["0"]
    # A genuine file (its checksum verifies) with one row fewer than the occupancy it claims to mask.
    obs_path = root / val["observed"]["path"]
    np.save(obs_path, np.zeros((1, 8192), dtype=np.uint8), allow_pickle=False)
    blob = obs_path.read_bytes()
    import hashlib

    val["observed"].update(sha256=hashlib.sha256(blob).hexdigest(), bytes=len(blob))
    _save(root, doc)
    with pytest.raises(DatasetIntegrityError, match="expected uint8"):
        ShardedOccupancyDataset(root, "val")


def test_valid_manifest_still_opens(dataset: tuple[Path, dict[str, Any]]) -> None:
    root, doc = dataset
    _save(root, doc)
    ds = ShardedOccupancyDataset(root, "val")
    assert len(ds) == 2
    assert ds.has_observed_mask
    assert ds[[0, 1]].shape == (2, 16, 64, 64)
    assert ShardRecord.from_dict(_train_record(doc)).samples == 2


# ------------------------------------------------------------------------------------------- sim_bridge


def test_get_message_interval_after_a_huge_interval_is_answered() -> None:
    """SET_MESSAGE_INTERVAL with 3.4e38 us, then GET: the int32 reply used to make pymavlink's pack raise."""
    from pymavlink.dialects.v20 import common as M

    from benchmarks.fuzz_mavlink import pack
    from benchmarks.fuzz_targets import SimBridgeHarness, _parse_frames

    h = SimBridgeHarness()
    try:
        set_cmd = M.MAVLink_command_long_message(
            1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 30.0, 3.4e38, 0, 0, 0, 0, 0
        )
        get_cmd = M.MAVLink_command_long_message(
            1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 30.0, 0, 0, 0, 0, 0, 0
        )
        link = h.ap.onboard  # stream rates are per link: both commands on the same one
        h.ap._handle_datagram(link, pack(set_cmd, 255, 190), ("127.0.0.1", 47000))
        h.ap._handle_datagram(link, pack(get_cmd, 255, 190), ("127.0.0.1", 47000))
        replies = _parse_frames(h.sent[link.name])
        assert not h.handler_errors, h.handler_errors
        intervals = [m for m in replies if m.get_type() == "MESSAGE_INTERVAL"]
        assert h.ap.counters["handler_error"] == 0
        assert intervals and intervals[-1].message_id == 30
        assert intervals[-1].interval_us == 0x7FFFFFFF
        h.check()  # and the link still answers
    finally:
        h.close()
