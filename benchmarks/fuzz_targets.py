"""Fuzz harnesses of every parser that faces the outside, shared by ``tests/fuzz`` and ``benchmarks.fuzz_parsers``.

Each harness drives one parser through the entry point its network or file data really takes, in process and
without sockets (the socket read is replaced by a queue, the send by a capture), and checks one property:

    for any input the parser accepts it or rejects it cleanly (a documented exception, or the input is
    dropped and a counter goes up); it never raises anything else, never hangs, and never leaves corrupted
    state behind: what it accepted is sane (finite, in range), and a valid input fed afterwards is still
    processed correctly.

``Harness.feed(data)`` raises :class:`FuzzFailure` when the property is broken (and lets any unexpected
exception escape, which is the same verdict); ``Harness.check()`` feeds a valid probe and checks the result.
A :class:`Target` bundles a harness factory with the input generator and the valid seeds the long run
mutates.

Parsers: the MAVLink handlers of ``sim_bridge.mavlink`` (both links, unsigned and signed), of
``onboard.io.autopilot_link`` (unsigned and signed) and of the ground station (``groundstation.monitor`` +
``groundstation.state``), the Ouster packet intake (``onboard.io.lidar_receiver``), the goal/mission file
(``onboard.mission``), the model contract reader (``onboard.contract``) and the dataset manifest
(``training.dataset.store``).

Where they live (this module gathers them and re-exports the names the tests use):

* ``benchmarks.fuzz_common``: the exceptions, :func:`time_limit`, the :class:`Harness` protocol, :class:`Target`;
* ``benchmarks.fuzz_mavlink_harnesses``: the three MAVLink parsers (frames built by ``benchmarks.fuzz_mavlink``);
* ``benchmarks.fuzz_lidar_harness``: the Ouster packet intake;
* ``benchmarks.fuzz_file_harnesses``: the mission file, the model contract and the dataset manifest.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from benchmarks.fuzz_common import (
    FuzzFailure,
    FuzzHang,
    Harness,
    Target,
    _byte_mutate,
    _finite,
    _parse_frames,
    _require,
    time_limit,
)
from benchmarks.fuzz_file_harnesses import (
    ContractHarness,
    ManifestHarness,
    MissionHarness,
    _contract_generate,
    _contract_seeds,
    _manifest_generate,
    _manifest_seed,
    _mission_generate,
)
from benchmarks.fuzz_lidar_harness import LidarHarness, _lidar_generate, lidar_kit
from benchmarks.fuzz_mavlink_harnesses import (
    GroundStationHarness,
    OnboardHarness,
    SimBridgeHarness,
    _gcs_generate,
    _onboard_generate,
    _sim_bridge_generate,
)

__all__ = [
    "ContractHarness",
    "FuzzFailure",
    "FuzzHang",
    "GroundStationHarness",
    "Harness",
    "LidarHarness",
    "ManifestHarness",
    "MissionHarness",
    "OnboardHarness",
    "SimBridgeHarness",
    "Target",
    "_byte_mutate",
    "_contract_seeds",
    "_finite",
    "_manifest_seed",
    "_parse_frames",
    "_require",
    "all_targets",
    "lidar_kit",
    "time_limit",
]


@dataclass
class _Registry:
    targets: dict[str, Target] = field(default_factory=dict)

    def add(self, target: Target) -> None:
        self.targets[target.name] = target


def all_targets() -> dict[str, Target]:
    """Every fuzz target by name, in report order."""
    reg = _Registry()
    reg.add(
        Target(
            "sim_bridge_mavlink",
            "sim_bridge.mavlink MavlinkAutopilot._handle_datagram",
            SimBridgeHarness,
            _sim_bridge_generate,
        )
    )
    reg.add(
        Target(
            "sim_bridge_mavlink_signed",
            "sim_bridge.mavlink, both links with a signing key",
            lambda: SimBridgeHarness(signing=True),
            _sim_bridge_generate,
        )
    )
    reg.add(
        Target(
            "onboard_mavlink",
            "onboard.io.autopilot_link AutopilotLink.poll",
            OnboardHarness,
            _onboard_generate,
        )
    )
    reg.add(
        Target(
            "onboard_mavlink_signed",
            "onboard.io.autopilot_link with a signing key",
            lambda: OnboardHarness(signing=True),
            _onboard_generate,
        )
    )
    reg.add(
        Target(
            "groundstation_mavlink",
            "groundstation Monitor._drain + GcsState.update",
            GroundStationHarness,
            _gcs_generate,
        )
    )
    reg.add(
        Target(
            "lidar_packets",
            "onboard.io.lidar_receiver LidarFrameAssembler.add_packet",
            LidarHarness,
            _lidar_generate,
            200,
        )
    )
    reg.add(
        Target(
            "mission_file",
            "onboard.mission load_mission (.json/.toml), parse_goals",
            MissionHarness,
            _mission_generate,
            100,
        )
    )
    reg.add(
        Target(
            "model_contract",
            "onboard.contract contract_from_metadata",
            ContractHarness,
            _contract_generate,
            100,
        )
    )
    reg.add(
        Target(
            "dataset_manifest",
            "training.dataset.store Manifest.load + ShardedOccupancyDataset",
            ManifestHarness,
            _manifest_generate,
            100,
        )
    )
    return reg.targets
