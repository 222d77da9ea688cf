"""Fuzz harnesses of the file readers: the goal/mission file (``onboard.mission``), the model contract
(``onboard.contract``) and the dataset manifest (``training.dataset.store``), with JSON/TOML mutators.
"""

from __future__ import annotations

import json
import math
import random
import tempfile
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.fuzz_common import _byte_mutate, _require


def _random_json(rng: random.Random, depth: int = 0) -> Any:
    """A random JSON value, biased to the numbers and types validators trip over."""
    r = rng.random()
    if depth > 3 or r < 0.5:
        return rng.choice(
            (
                0,
                1,
                -1,
                True,
                False,
                None,
                "",
                "x",
                "hover",
                "land",
                "agent",
                "ENU",
                "latent",
                0.2,
                1e308,
                -1e308,
                5e-324,
                2**63,
                10**40,
                -(10**40),
                rng.uniform(-100, 100),
                rng.randint(-(2**70), 2**70),
            )
        )
    if r < 0.75:
        return [_random_json(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    return {
        rng.choice(("a", "goals", "size", "name", "", "0")): _random_json(rng, depth + 1) for _ in range(3)
    }


def _json_tree_mutate(rng: random.Random, doc: Any) -> Any:
    """Structure-aware mutation: replace, delete or add one node somewhere in a JSON document."""
    if isinstance(doc, dict) and doc and rng.random() < 0.8:
        key = rng.choice(list(doc))
        op = rng.random()
        if op < 0.15:
            del doc[key]
        elif op < 0.25:
            doc[rng.choice(("extra", key + "_", ""))] = _random_json(rng)
        elif op < 0.6:
            doc[key] = _random_json(rng)
        else:
            doc[key] = _json_tree_mutate(rng, doc[key])
        return doc
    if isinstance(doc, list) and doc and rng.random() < 0.8:
        i = rng.randrange(len(doc))
        op = rng.random()
        if op < 0.15:
            del doc[i]
        elif op < 0.25:
            doc.insert(i, _random_json(rng))
        elif op < 0.6:
            doc[i] = _random_json(rng)
        else:
            doc[i] = _json_tree_mutate(rng, doc[i])
        return doc
    return _random_json(rng)


# Text tokens that break naive readers: huge integers (float conversion overflows), non-finite literals,
# deep nesting (recursion), numbers past the int-string limit, invalid UTF-8.
_HOSTILE_SNIPPETS: tuple[bytes, ...] = (
    b"1" * 400,
    b"-" + b"9" * 330,
    b"1e999",
    b"-1e999",
    b"NaN",
    b"Infinity",
    b"-Infinity",
    b"nan",
    b"inf",
    b"9" * 5000,
    b"[" * 100_000,
    b'{"a":' * 50_000,
    b"\xff\xfe\xc3\x28",
    b'"\\ud800"',
    b"\x00",
    b"0x10",
    b"1_000",
    b"2024-01-01T00:00:00Z",
)


def _text_mutate(rng: random.Random, seed: bytes) -> bytes:
    """Replaces a number or a slice of a text document with a hostile snippet, or mutates its bytes."""
    if rng.random() < 0.5:
        return _byte_mutate(rng, seed)
    snippet = rng.choice(_HOSTILE_SNIPPETS)
    digits = [i for i, c in enumerate(seed) if 48 <= c <= 57]
    if digits and rng.random() < 0.7:
        i = rng.choice(digits)
        j = i
        while j < len(seed) and (48 <= seed[j] <= 57 or seed[j] in b".eE-+"):
            j += 1
        return seed[:i] + snippet + seed[j:]
    i = rng.randrange(len(seed) + 1)
    return seed[:i] + snippet + seed[i + rng.randint(0, 8) :]


def _json_generate(rng: random.Random, seeds: Sequence[Any]) -> bytes:
    r = rng.random()
    seed = json.loads(json.dumps(rng.choice(seeds)))
    if r < 0.1:
        return rng.randbytes(rng.randint(0, 200))
    if r < 0.55:
        for _ in range(rng.randint(1, 3)):
            seed = _json_tree_mutate(rng, seed)
        return json.dumps(seed).encode()
    return _text_mutate(rng, json.dumps(seed).encode())


# ----------------------------------------------------------------------------------------------- mission

_MISSION_SEEDS: tuple[Any, ...] = (
    {"goals": [[0.0, 6.0, 1.5], [2.0, 12.0, 1.5]], "reach_radius_m": 1.0, "on_complete": "hover"},
    {"goals": [[1, 2, 3]], "on_complete": "land"},
    {"goals": [[0.0, 0.0, 1.0]]},
    {
        "goals": [[0.0, 6.0, 1.5]],
        "map": {
            "bounds_enu_m": [[-9.5, -9.5, 0.5], [9.5, 9.5, 5.5]],
            "keep_out": [{"name": "pillar", "min_enu_m": [-0.9, 3.1, 0.0], "max_enu_m": [0.9, 4.9, 6.0]}],
        },
    },
)
_TOML_SEEDS: tuple[bytes, ...] = (
    b'goals = [[0.0, 6.0, 1.5], [2.0, 12.0, 1.5]]\nreach_radius_m = 1.0\non_complete = "hover"\n',
    b'goals = [[1, 2, 3]]\non_complete = "land"\n',
    b"goals = [\n  [0.0, 0.0, 1.0],\n]\n",
    b"goals = [[0.0, 6.0, 1.5]]\n[map]\nbounds_enu_m = [[-9.5, -9.5, 0.5], [9.5, 9.5, 5.5]]\n"
    b'keep_out = [{name = "pillar", min_enu_m = [-0.9, 3.1, 0.0], max_enu_m = [0.9, 4.9, 6.0]}]\n',
)


class MissionHarness:
    """``load_mission`` on a .json or a .toml file, and ``parse_goals`` (the ``--goals`` string).

    The first input byte picks the reader (``"{"``/others: JSON file, ``"#"``/``"g"``: TOML file, ``";"``: the
    goal string), the rest is the file content.
    """

    def __init__(self) -> None:
        self._tmp = tempfile.TemporaryDirectory(prefix="fuzz_mission_")
        self._dir = Path(self._tmp.name)
        self.outcomes: Counter[str] = Counter()

    def feed(self, data: bytes) -> None:
        """Parses one mission; accepted missions must make a working sequencer."""
        from onboard.mission import GoalSequencer, Mission, MissionError, load_mission, parse_goals

        kind = data[:1]
        mission: Mission | None = None
        goals = None
        try:
            if kind == b";":
                goals = parse_goals(data[1:].decode("utf-8", "replace"))
            else:
                path = self._dir / ("m.toml" if kind in (b"#", b"g") else "m.json")
                path.write_bytes(data if kind != b"#" else data[1:])
                mission = load_mission(path)
        except MissionError:
            self.outcomes["rejected"] += 1
            return
        self.outcomes["accepted"] += 1
        if goals is not None:
            _require(
                len(goals) > 0 and all(g.shape == (3,) and bool(np.all(np.isfinite(g))) for g in goals),
                "goals",
            )
            GoalSequencer(goals).update(np.zeros(3))
            return
        assert mission is not None
        _require(
            all(g.shape == (3,) and bool(np.all(np.isfinite(g))) for g in mission.goals), "mission goals"
        )
        _require(math.isfinite(mission.reach_radius_m) and mission.reach_radius_m > 0, "reach radius")
        _require(mission.on_complete in ("hover", "land"), f"on_complete {mission.on_complete!r}")
        seq = GoalSequencer.from_mission(mission)
        seq.update(mission.goals[0])

    def check(self) -> None:
        """A valid file still loads to the expected mission."""
        from onboard.mission import load_mission

        path = self._dir / "probe.toml"
        path.write_bytes(_TOML_SEEDS[0])
        m = load_mission(path)
        _require(len(m.goals) == 2 and m.goals[1].tolist() == [2.0, 12.0, 1.5], f"probe mission {m}")

    def close(self) -> None:
        """Removes the temporary folder."""
        self._tmp.cleanup()


def _mission_generate(rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.15:
        return b"#" + _text_mutate(rng, rng.choice(_TOML_SEEDS))
    if r < 0.25:
        text = ";".join(
            ",".join(str(_random_json(rng, 4)) for _ in range(rng.choice((2, 3, 3, 4)))) for _ in range(2)
        )
        return b";" + _text_mutate(rng, text.encode()) if rng.random() < 0.5 else b";" + text.encode()
    return _json_generate(rng, _MISSION_SEEDS)


# ---------------------------------------------------------------------------------------------- contract


def _contract_seeds() -> list[Any]:
    from onboard.contract import ActionSpec, ModelContract, ObservationSlice

    agent = ModelContract(
        role="agent",
        observation=(
            ObservationSlice("latent", 50, 1.0, "-"),
            ObservationSlice("goal_minus_position", 3, 0.1, "ENU"),
            ObservationSlice("velocity", 3, 0.5, "ENU"),
        ),
        action=ActionSpec(),
        control_rate_hz=10.0,
        training={"worlds": ["room"], "samples": 1000},
        metrics={"success_rate": 0.9},
    )
    return [agent.to_dict(), ModelContract(role="encoder").to_dict(), ModelContract(role="decoder").to_dict()]


class ContractHarness:
    """``contract_from_metadata``: the JSON of the ``latentpilot.contract`` entry of an ONNX file."""

    def __init__(self) -> None:
        self.outcomes: Counter[str] = Counter()

    def feed(self, data: bytes) -> None:
        """Reads one contract; an accepted one must survive its own JSON round trip."""
        from onboard.contract import CONTRACT_KEY, ContractError, ModelContract, contract_from_metadata

        # onnxruntime hands metadata values over as str (protobuf strings are UTF-8).
        text = data.decode("utf-8", "replace")
        try:
            contract = contract_from_metadata({CONTRACT_KEY: text}, "fuzz.onnx")
        except ContractError:
            self.outcomes["rejected"] += 1
            return
        self.outcomes["accepted"] += 1
        again = ModelContract.from_json(contract.to_json())
        _require(again == contract, "contract does not survive its JSON round trip")

    def check(self) -> None:
        """A valid agent contract still reads."""
        from onboard.contract import CONTRACT_KEY, contract_from_metadata

        c = contract_from_metadata({CONTRACT_KEY: json.dumps(_contract_seeds()[0])}, "probe.onnx")
        _require(c.role == "agent" and c.observation_size == 56, f"probe contract {c}")

    def close(self) -> None:
        """Nothing to release."""


_CONTRACT_SEEDS: list[Any] | None = None


def _contract_generate(rng: random.Random) -> bytes:
    global _CONTRACT_SEEDS
    if _CONTRACT_SEEDS is None:
        _CONTRACT_SEEDS = _contract_seeds()
    return _json_generate(rng, _CONTRACT_SEEDS)


# ---------------------------------------------------------------------------------------------- manifest


def _manifest_seed(root: Path) -> dict[str, Any]:
    """Writes a tiny valid dataset (one train and one val shard) under ``root``; returns its manifest dict."""
    from training.dataset.packing import GRID_SHAPE_ZYX, packed_size
    from training.dataset.store import FileRecord, Manifest, ShardRecord, npy_bytes, sha256_bytes, shard_paths

    shards: dict[str, dict[int, ShardRecord]] = {}
    rng = np.random.default_rng(0)
    for split in ("train", "val"):
        occ_path, obs_path = shard_paths(split, 0)
        (root / split).mkdir(exist_ok=True)
        occ = npy_bytes(rng.integers(0, 256, size=(2, packed_size(GRID_SHAPE_ZYX)), dtype=np.uint8))
        (root / occ_path).write_bytes(occ)
        observed = None
        if split == "val":
            obs = npy_bytes(np.full((2, packed_size(GRID_SHAPE_ZYX)), 255, dtype=np.uint8))
            (root / obs_path).write_bytes(obs)
            observed = FileRecord(obs_path, sha256_bytes(obs), len(obs))
        shards[split] = {
            0: ShardRecord(
                split,
                0,
                2,
                FileRecord(occ_path, sha256_bytes(occ), len(occ)),
                observed,
                world_seeds=[1, 2],
                world_kinds=["room", "cave"],
                episode_samples=[1, 1],
                episodes=2,
            )
        }
    manifest = Manifest(
        identity={"grid_shape_zyx": list(GRID_SHAPE_ZYX)}, plan={"train": 1, "val": 1}, shards=shards
    )
    return manifest.to_dict()


class ManifestHarness:
    """``Manifest.load`` and ``ShardedOccupancyDataset`` on a ``manifest.json`` next to two real shards."""

    def __init__(self) -> None:
        self._tmp = tempfile.TemporaryDirectory(prefix="fuzz_manifest_")
        self.root = Path(self._tmp.name)
        self.seed = _manifest_seed(self.root)
        self.outcomes: Counter[str] = Counter()

    def feed(self, data: bytes) -> None:
        """Loads one manifest; an accepted one must be usable (summary, save, open its splits)."""
        from training.dataset.store import Manifest, ShardedOccupancyDataset

        (self.root / "manifest.json").write_bytes(data)
        try:
            manifest = Manifest.load(self.root)
        except ValueError:  # documented: "not a manifest of this format" (DatasetIntegrityError is one too)
            self.outcomes["rejected"] += 1
            return
        self.outcomes["accepted"] += 1
        json.dumps(manifest.to_dict())
        manifest.summary()
        for split in manifest.plan:
            try:
                ds = ShardedOccupancyDataset(self.root, split, verify=True, allow_incomplete=True)
            except ValueError:  # DatasetIntegrityError: a shard missing, truncated or with another checksum
                self.outcomes["split_refused"] += 1
                continue
            self.outcomes["split_opened"] += 1
            if len(ds) > 0:
                grids = ds[[0, len(ds) - 1]]
                _require(grids.shape == (2, *ds.grid_shape), f"grids {grids.shape}")
                ds.observed_mask([0])

    def check(self) -> None:
        """The valid manifest still opens both splits."""
        from training.dataset.store import ShardedOccupancyDataset

        (self.root / "manifest.json").write_text(json.dumps(self.seed))
        _require(len(ShardedOccupancyDataset(self.root, "train")) == 2, "probe dataset")
        _require(ShardedOccupancyDataset(self.root, "val").has_observed_mask, "probe observed mask")

    def close(self) -> None:
        """Removes the dataset."""
        self._tmp.cleanup()


_MANIFEST_SEEDS: list[Any] | None = None


def _manifest_generate(rng: random.Random) -> bytes:
    global _MANIFEST_SEEDS
    if _MANIFEST_SEEDS is None:
        with tempfile.TemporaryDirectory() as tmp:
            _MANIFEST_SEEDS = [_manifest_seed(Path(tmp))]
    return _json_generate(rng, _MANIFEST_SEEDS)
