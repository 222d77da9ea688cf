"""TSDF dataset: generation, packing, atomic shards with checksums, resume, corruption, the memmap loader."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim_bridge.worlds import SEED_RANGES
from training.cvae.train import ObservedMaskDataset, OccupancyDataset
from training.dataset import runner
from training.dataset.generate import GenerationConfig, ShardGenerator
from training.dataset.packing import GRID_SHAPE_ZYX, pack_grids, packed_size, unpack_grids
from training.dataset.runner import generate_dataset
from training.dataset.store import (
    DatasetConfigMismatch,
    DatasetIntegrityError,
    Manifest,
    ShardedOccupancyDataset,
    sha256_file,
    verify_shard,
)

# Tiny: 12 samples a shard after 3 warm-up frames, short episodes so a shard spans two layouts.
TINY = GenerationConfig(samples_per_shard=12, warmup_frames=3, max_frames_per_episode=10)
SHARDS = {"train": 2, "val": 1}


def _checksums(root: Path) -> dict[str, str]:
    m = Manifest.load(root)
    return {f.path: f.sha256 for split in m.plan for r in m.records(split) for f in r.files()}


@pytest.fixture(scope="module")
def generator() -> ShardGenerator:
    return ShardGenerator()


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("tiny") / "data"
    generate_dataset(root, TINY, SHARDS, workers=1, progress=False, log=None)
    return root


@pytest.fixture
def tiny_copy(tiny_dataset: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "data"
    shutil.copytree(tiny_dataset, dst)
    return dst


# ----------------------------------------------------------------------------------------------------
# Packing
# ----------------------------------------------------------------------------------------------------


def test_packing_round_trip_is_exact_at_8_kib_per_grid() -> None:
    rng = np.random.default_rng(0)
    grids = (rng.random((5, *GRID_SHAPE_ZYX)) < 0.4).astype(np.uint8)
    grids[0] = 0
    grids[1] = 1
    packed = pack_grids(grids)
    assert packed.shape == (5, 8192) and packed.dtype == np.uint8
    assert packed_size() == 8192
    np.testing.assert_array_equal(unpack_grids(packed), grids)
    # A grid whose voxel count is not a multiple of 8 pads the last byte and still round-trips.
    odd = (rng.random((3, 3, 5, 7)) < 0.5).astype(np.uint8)
    np.testing.assert_array_equal(unpack_grids(pack_grids(odd), (3, 5, 7)), odd)


def test_packing_refuses_non_binary_and_wrong_shapes() -> None:
    with pytest.raises(ValueError, match="binary"):
        pack_grids(np.full((1, *GRID_SHAPE_ZYX), 2, dtype=np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        pack_grids(np.zeros(GRID_SHAPE_ZYX, dtype=np.uint8))
    with pytest.raises(ValueError, match="8192"):
        unpack_grids(np.zeros((1, 100), dtype=np.uint8))


# ----------------------------------------------------------------------------------------------------
# Generation
# ----------------------------------------------------------------------------------------------------


def test_generated_samples_look_like_flight_data(tiny_dataset: Path) -> None:
    val = ShardedOccupancyDataset(tiny_dataset, "val")
    grids = val[np.arange(len(val))]
    observed = val.observed_mask(np.arange(len(val)))
    assert grids.shape == (12, *GRID_SHAPE_ZYX) and set(np.unique(grids)) <= {0, 1}
    occupied = grids.mean(axis=(1, 2, 3))
    # Observed free space exists in every sample, and it is never all free or all unknown.
    assert np.all(occupied > 0.05) and np.all(occupied < 0.95), occupied
    # Free implies observed (unknown is binarised as occupied), and some observed voxels are occupied surfaces.
    assert not np.any((grids == 0) & ~observed)
    assert np.any((grids == 1) & observed)
    # The vehicle moves: consecutive samples differ.
    assert all(not np.array_equal(grids[i], grids[i + 1]) for i in range(len(grids) - 1))
    m = Manifest.load(tiny_dataset)
    for split in ("train", "val"):
        for r in m.records(split):
            assert r.samples == 12 and sum(r.episode_samples) == 12
            assert all(s in SEED_RANGES[split] for s in r.world_seeds)
            assert set(r.world_kinds) <= {"corridor", "room"}
            assert r.collisions == 0
            assert r.frames >= 12 + 3 * r.episodes  # warm-up frames are integrated but not kept
    # Shards of the same split never share a layout.
    seeds = [s for r in m.records("train") for s in r.world_seeds]
    assert len(seeds) == len(set(seeds))


def test_a_shard_is_a_deterministic_function_of_split_index_and_config(generator: ShardGenerator) -> None:
    a = generator.generate_shard("train", 5, TINY)
    b = ShardGenerator().generate_shard("train", 5, TINY)  # a fresh simulator: no hidden state carries over
    np.testing.assert_array_equal(a.occupancy, b.occupancy)
    assert a.world_seeds == b.world_seeds and a.world_kinds == b.world_kinds
    other = generator.generate_shard("train", 6, TINY)
    assert not np.array_equal(a.occupancy, other.occupancy)
    assert not set(a.world_seeds) & set(other.world_seeds)


def test_world_mix_is_honoured(generator: ShardGenerator) -> None:
    cfg = GenerationConfig(
        samples_per_shard=6,
        warmup_frames=2,
        max_frames_per_episode=5,
        world_mix=(("corridor", 0.0), ("room", 1.0)),
    )
    shard = generator.generate_shard("val", 0, cfg)
    assert set(shard.world_kinds) == {"room"}
    assert shard.observed is not None  # the val split stores observed masks by default
    assert generator.generate_shard("train", 0, cfg).observed is None


# ----------------------------------------------------------------------------------------------------
# Storage, resume and corruption
# ----------------------------------------------------------------------------------------------------


def test_manifest_records_checksums_seeds_kinds_revision_and_config(tiny_dataset: Path) -> None:
    doc = json.loads((tiny_dataset / "manifest.json").read_text())
    assert doc["complete"] is True
    assert doc["plan"] == SHARDS
    assert doc["identity"]["generation"]["samples_per_shard"] == 12
    assert doc["identity"]["packed_bytes_per_sample"] == 8192
    assert doc["summary"]["train"]["samples"] == 24 and doc["summary"]["val"]["samples"] == 12
    assert len(doc["code_revision"]) >= 7
    m = Manifest.load(tiny_dataset)
    for split in SHARDS:
        for r in m.records(split):
            assert verify_shard(tiny_dataset, r) is None
            assert r.occupancy.sha256 == sha256_file(tiny_dataset / r.occupancy.path)
            assert (r.observed is not None) == (split == "val")
            assert r.has_object_labels == (split == "val")  # labels go with the observed mask
    # Bit-packed rows: 8 KiB per sample plus the .npy header.
    occ = m.records("train")[0].occupancy
    assert occ.bytes - 12 * 8192 <= 128


def test_resume_regenerates_only_the_truncated_shard_and_clears_temporaries(tiny_copy: Path) -> None:
    before = _checksums(tiny_copy)
    m = Manifest.load(tiny_copy)
    victim = tiny_copy / m.shards["train"][1].occupancy.path
    victim.write_bytes(victim.read_bytes()[:5000])  # a shard cut short, as by a full disk
    stale = tiny_copy / "train" / ".shard-00002.occ.npy.999.tmp"
    stale.write_bytes(b"half a shard")
    with pytest.raises(DatasetIntegrityError, match="train/1"):
        ShardedOccupancyDataset(tiny_copy, "train")
    report = generate_dataset(tiny_copy, TINY, SHARDS, workers=1, progress=False, log=None)
    assert report.generated == [("train", 1)]
    assert sorted(report.kept) == [("train", 0), ("val", 0)]
    assert "truncated" in report.regenerated["train/1"]
    assert not stale.exists()
    assert _checksums(tiny_copy) == before  # deterministic: the regenerated shard is bit-identical
    assert len(ShardedOccupancyDataset(tiny_copy, "train")) == 24


def test_resume_after_an_interrupted_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, tiny_dataset: Path
) -> None:
    root = tmp_path / "data"
    real_write = runner.write_shard
    calls = {"n": 0}

    def dying_write(root_: Any, data: Any, revision: str) -> Any:
        calls["n"] += 1
        if calls["n"] == 2:
            # The process dies while writing the second shard: a partial temporary file is all it leaves.
            (Path(root_) / data.split).mkdir(parents=True, exist_ok=True)
            (Path(root_) / data.split / f".shard-{data.index:05d}.occ.npy.1.tmp").write_bytes(
                b"\x93NUMPY partial"
            )
            raise KeyboardInterrupt
        return real_write(root_, data, revision)

    monkeypatch.setattr(runner, "write_shard", dying_write)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(root, TINY, SHARDS, workers=1, progress=False, log=None)
    monkeypatch.setattr(runner, "write_shard", real_write)
    m = Manifest.load(root)
    assert not m.is_complete() and len(m.records("train")) == 1
    with pytest.raises(DatasetIntegrityError, match="1 of 2 shards"):
        ShardedOccupancyDataset(root, "train")
    report = generate_dataset(root, TINY, SHARDS, workers=1, progress=False, log=None)
    assert report.kept == [("train", 0)]
    assert sorted(report.generated) == [("train", 1), ("val", 0)]
    assert Manifest.load(root).is_complete()
    assert _checksums(root) == _checksums(tiny_dataset)
    assert not list(root.rglob("*.tmp"))


def test_a_corrupted_shard_is_refused_by_the_loader_and_regenerated(tiny_copy: Path) -> None:
    m = Manifest.load(tiny_copy)
    path = tiny_copy / m.shards["val"][0].observed.path  # type: ignore[union-attr]
    data = bytearray(path.read_bytes())
    data[-100] ^= 0x01  # one flipped bit, same size: only the checksum can tell
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetIntegrityError, match=r"val/0.*corrupted"):
        ShardedOccupancyDataset(tiny_copy, "val")
    ShardedOccupancyDataset(tiny_copy, "val", verify=False)  # opt-out exists, e.g. for a read-only inspection
    report = generate_dataset(tiny_copy, TINY, SHARDS, workers=1, progress=False, log=None)
    assert report.generated == [("val", 0)]
    assert ShardedOccupancyDataset(tiny_copy, "val") is not None


def test_a_different_configuration_is_refused(tiny_copy: Path) -> None:
    other = GenerationConfig(samples_per_shard=12, warmup_frames=4, max_frames_per_episode=10)
    with pytest.raises(DatasetConfigMismatch, match="warmup_frames 3 -> 4"):
        generate_dataset(tiny_copy, other, SHARDS, workers=1, progress=False, log=None)


# ----------------------------------------------------------------------------------------------------
# Loader
# ----------------------------------------------------------------------------------------------------


def test_memmap_loader_returns_the_right_samples(tiny_dataset: Path) -> None:
    ds = ShardedOccupancyDataset(tiny_dataset, "train")
    assert isinstance(ds, OccupancyDataset) and isinstance(ds, ObservedMaskDataset)
    assert len(ds) == 24 and ds.grid_shape == GRID_SHAPE_ZYX
    m = Manifest.load(tiny_dataset)
    expected = np.concatenate(
        [unpack_grids(np.load(tiny_dataset / r.occupancy.path)) for r in m.records("train")]
    )
    index = np.array([0, 11, 12, 23], dtype=np.intp)  # both ends of both shards
    np.testing.assert_array_equal(ds[index], expected[index])
    shuffled = np.array([23, 3, 3, 14, 0], dtype=np.intp)  # unsorted, repeated, across shards
    np.testing.assert_array_equal(ds[shuffled], expected[shuffled])
    assert ds.shard_of(14) == (m.records("train")[1], 2)
    assert ds[np.zeros(0, dtype=np.intp)].shape == (0, *GRID_SHAPE_ZYX)
    assert ds.observed_mask(index).all()  # no stored mask in train: everything counts as observed
    assert isinstance(ds._occ[0], np.memmap)
    with pytest.raises(IndexError):
        ds[np.array([24])]


def test_loader_observed_mask_matches_the_tsdf_weights(tiny_dataset: Path, generator: ShardGenerator) -> None:
    ds = ShardedOccupancyDataset(tiny_dataset, "val")
    assert ds.has_observed_mask
    shard = generator.generate_shard("val", 0, TINY)
    assert shard.observed is not None
    idx = np.arange(12)
    np.testing.assert_array_equal(ds.observed_mask(idx), unpack_grids(shard.observed).astype(bool))
    np.testing.assert_array_equal(ds[idx], unpack_grids(shard.occupancy))


def test_train_cli_trains_on_a_generated_dataset(tiny_dataset: Path, tmp_path: Path) -> None:
    from training.cvae.train import main

    out = tmp_path / "cvae"
    args = ["--dataset", str(tiny_dataset), "--epochs", "1", "--max-steps", "1", "--batch-size", "4"]
    assert main([*args, "--out", str(out), "--no-object-recall"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["data"]["train"] == {"dataset": str(tiny_dataset), "grids": 24}
    assert summary["data"]["val"]["grids"] == 12


def test_gen_dataset_flags_come_from_generation_config_with_the_old_spellings(
    capsys: pytest.CaptureFixture[str],
) -> None:
    parser = runner.build_parser()
    argv = ["--out", "d", "--preset", "collision", "--samples-per-shard", "16", "--data-seed", "5"]
    argv += ["--world-mix", "corridor=0.7,room", "--train-shards", "4", "--val-shards", "2"]
    argv += ["--cruise-speed-m-s", "0.5,1.5", "--observed-splits", "val,train"]
    preset = runner.dataset_preset_from_args(parser, parser.parse_args(argv))
    base = runner.DATASET_PRESETS["collision"].generation
    gen = preset.generation
    assert (gen.samples_per_shard, gen.seed, gen.cruise_speed_m_s) == (16, 5, (0.5, 1.5))
    assert gen.world_mix == (("corridor", 0.7), ("room", 1.0))
    assert gen.observed_splits == ("val", "train")
    # What was not given keeps the preset's value, not the dataclass's.
    assert gen.max_frames_per_episode == base.max_frames_per_episode == 60
    assert preset.shards == {"train": 4, "val": 2}
    untouched = runner.dataset_preset_from_args(parser, parser.parse_args(["--out", "d"]))
    assert untouched == runner.DATASET_PRESETS["small"]
    # A setting GenerationConfig refuses is a usage error: one line, exit status 2, no traceback.
    with pytest.raises(SystemExit) as exc:
        runner.main(["--out", "d", "--samples-per-shard", "0"])
    assert exc.value.code == 2
    assert "samples_per_shard must be >= 1" in capsys.readouterr().err
    help_text = parser.format_help()
    for spelling in ("--samples-per-shard", "--data-seed", "--world-mix", "--train-shards", "--val-shards"):
        assert spelling in help_text
    assert "(default: 64)" in help_text  # the small preset's samples per shard
