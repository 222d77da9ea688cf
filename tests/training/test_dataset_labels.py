"""Object labels of the dataset: the labeller against brute force, alignment with the occupancy, storage."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from onboard.perception.tsdf import LocalTsdf, TsdfConfig
from sim_bridge.worlds import Sphere, World, make_world
from training.cvae.metrics import NO_OBJECT, MetricAccumulator, ObstacleClass, obstacle_class
from training.dataset.generate import (
    LABEL_TOLERANCE_M,
    GenerationConfig,
    ObjectLabeller,
    ShardData,
    ShardGenerator,
)
from training.dataset.packing import GRID_SHAPE_ZYX, unpack_grids
from training.dataset.runner import generate_dataset
from training.dataset.store import (
    DatasetIntegrityError,
    Manifest,
    ShardedOccupancyDataset,
    ShardRecord,
    label_offsets,
    pack_label_grids,
    sha256_file,
    unpack_label_rows,
    verify_shard,
)

# Short episodes in the pillar fixture: the first of the two layouts flown has the pillar in view.
PILLAR = GenerationConfig(
    samples_per_shard=8, warmup_frames=3, max_frames_per_episode=8, world_mix=(("pillar", 1.0),)
)
SHARDS = {"train": 1, "val": 1}
PILLAR_ID = 7  # floor, four walls, ceiling, then the pillar: 1 + index 6


@pytest.fixture(scope="module")
def generator() -> ShardGenerator:
    return ShardGenerator()


@pytest.fixture(scope="module")
def shard(generator: ShardGenerator) -> ShardData:
    return generator.generate_shard("val", 0, PILLAR)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("labels") / "data"
    generate_dataset(root, PILLAR, SHARDS, workers=1, progress=False, log=None)
    return root


@pytest.fixture
def dataset_copy(dataset: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "data"
    shutil.copytree(dataset, dst)
    return dst


def _labels(labeller: ObjectLabeller, occupied: np.ndarray, origin: object) -> tuple[np.ndarray, np.ndarray]:
    ids = np.empty(GRID_SHAPE_ZYX, np.uint8)
    classes = np.empty(GRID_SHAPE_ZYX, np.uint8)
    labeller.label(occupied, origin, ids, classes)
    return ids, classes


# ----------------------------------------------------------------------------------------------------
# The labeller
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["corridor", "room", "baffles"])
def test_labeller_equals_brute_force_over_every_primitive(kind: str) -> None:
    """Bounding-box culling loses nothing: the same labels as every primitive at every occupied voxel."""
    world = make_world(kind, 3)
    tsdf = TsdfConfig()
    labeller = ObjectLabeller(world, tsdf, LABEL_TOLERANCE_M)
    prims = world.obstacle_primitives()
    rng = np.random.default_rng(1)
    lo, hi = np.asarray(world.interior_min_enu_m), np.asarray(world.interior_max_enu_m)
    # Grids centred near walls, floor, ceiling and obstacles, and one hanging outside the world.
    centres = [rng.uniform(lo, hi) for _ in range(3)] + [np.array([lo[0], lo[1] + 3.0, 0.4]), hi + 2.0]
    for centre in centres:
        grid = LocalTsdf(tsdf)
        grid.recenter(centre)
        occupied = (rng.random(GRID_SHAPE_ZYX) < 0.5).astype(np.uint8)
        ids, classes = _labels(labeller, occupied, grid.origin_index)
        points = grid.voxel_centers_enu_m()[occupied > 0]
        sd = np.stack([p.signed_distance(points) for p in prims])
        want = np.where(sd.min(axis=0) <= LABEL_TOLERANCE_M, sd.argmin(axis=0) + 1, NO_OBJECT)
        np.testing.assert_array_equal(ids[occupied > 0], want)
        assert not ids[occupied == 0].any() and not classes[occupied == 0].any()  # free voxels: 0
        lut = np.array([0, *(int(obstacle_class(p)) for p in prims)])
        np.testing.assert_array_equal(classes, lut[ids])


def test_labeller_refuses_worlds_with_more_ids_than_uint8_holds() -> None:
    base = make_world("empty", 0)
    spheres = tuple(Sphere(f"s{i}", (-9.0 + 0.07 * i, 0.0, 1.0), 0.03) for i in range(250))
    crowded = World(
        "crowded", 0, base.interior_min_enu_m, base.interior_max_enu_m, base.walls, spheres, has_ceiling=True
    )
    with pytest.raises(ValueError, match="uint8"):
        ObjectLabeller(crowded, TsdfConfig(), LABEL_TOLERANCE_M)
    with pytest.raises(ValueError, match="C-contiguous"):
        ObjectLabeller(base, TsdfConfig(), LABEL_TOLERANCE_M).label(
            np.ones(GRID_SHAPE_ZYX, np.uint8), (0, 0, 0), np.empty((16, 64, 64), np.int32), np.empty(0)
        )


def test_labels_line_up_with_the_occupancy_in_the_pillar_world(shard: ShardData) -> None:
    world = make_world("pillar", 0)
    pillar = world.obstacle_primitives()[PILLAR_ID - 1]
    assert pillar.name == "pillar"
    tsdf = TsdfConfig()
    labeller = ObjectLabeller(world, tsdf, PILLAR.label_tolerance_m)
    grids = unpack_grids(shard.occupancy)
    assert shard.observed is not None and shard.object_ids is not None and shard.object_classes is not None
    observed = unpack_grids(shard.observed).astype(bool)
    n = len(grids)
    ids = unpack_label_rows(shard.object_ids, label_offsets(shard.object_ids, n), np.arange(n))
    classes = unpack_label_rows(shard.object_classes, label_offsets(shard.object_classes, n), np.arange(n))
    seen = 0
    for i in range(n):
        # The voxel centres of the sample's own grid, from the TSDF itself.
        centres = LocalTsdf(tsdf, tuple(int(v) for v in shard.origin_index[i])).voxel_centers_enu_m()
        surface = (grids[i] > 0) & observed[i]
        # Occupied observed voxels the LiDAR found on the pillar carry the pillar's id and class.
        on_pillar = surface & (pillar.signed_distance(centres.reshape(-1, 3)).reshape(GRID_SHAPE_ZYX) <= 0.1)
        assert np.all(ids[i][on_pillar] == PILLAR_ID)
        assert np.all(classes[i][on_pillar] == ObstacleClass.MEDIUM)
        seen += int(on_pillar.sum())
        # Nearly every occupied observed voxel inside the world is on some surface; one voxel off, many are not.
        inside = surface & world.in_interior(centres.reshape(-1, 3)).reshape(GRID_SHAPE_ZYX)
        if inside.sum() > 100:
            assert np.mean(ids[i][inside] == NO_OBJECT) < 0.05
            shifted, _ = _labels(labeller, grids[i], shard.origin_index[i] + np.array([1, 0, 0]))
            assert np.mean(shifted[inside] == NO_OBJECT) > 0.08
        assert not ids[i][grids[i] == 0].any()  # only occupied voxels are labelled
    assert seen > 300  # the pillar was in view


# ----------------------------------------------------------------------------------------------------
# Storage
# ----------------------------------------------------------------------------------------------------


def test_label_packing_round_trips_and_detects_damage() -> None:
    rng = np.random.default_rng(0)
    grids = (rng.random((4, *GRID_SHAPE_ZYX)) < 0.05).astype(np.uint8) * rng.integers(
        1, 255, size=(4, 1, 1, 1)
    )
    grids = grids.astype(np.uint8)
    packed = pack_label_grids(grids)
    offsets = label_offsets(packed, 4)
    np.testing.assert_array_equal(unpack_label_rows(packed, offsets, [3, 0, 0]), grids[[3, 0, 0]])
    with pytest.raises(DatasetIntegrityError, match="offset table"):
        label_offsets(packed[:-1], 4)
    with pytest.raises(DatasetIntegrityError, match="offset table"):
        label_offsets(packed, 5)
    damaged = packed.copy()
    damaged[8 * 5 + 2] ^= 0xFF  # inside the first stream, same length
    with pytest.raises(DatasetIntegrityError, match="row 0"):
        unpack_label_rows(damaged, offsets, [0])
    with pytest.raises(ValueError, match="uint8"):
        pack_label_grids(grids.astype(np.int16))


def test_labels_survive_write_and_read_back_with_checksums(
    dataset: Path, shard: ShardData, generator: ShardGenerator
) -> None:
    m = Manifest.load(dataset)
    doc = json.loads((dataset / "manifest.json").read_text())
    assert doc["format"] == 2 and doc["identity"]["object_labels"]["classes"]["THIN"] == 1
    assert doc["identity"]["generation"]["label_tolerance_m"] == LABEL_TOLERANCE_M
    val = m.records("val")[0]
    assert val.object_ids is not None and val.object_classes is not None
    assert (
        val.object_ids.path == "val/shard-00000.ids.npy"
        and val.object_classes.path == "val/shard-00000.cls.npy"
    )
    assert val.object_ids in val.files() and val.object_classes in val.files()  # verified like the rest
    assert val.object_ids.sha256 == sha256_file(dataset / val.object_ids.path)
    assert verify_shard(dataset, val) is None and val.label_cpu_seconds > 0
    assert m.records("train")[0].object_ids is None  # the train split stores no mask and no labels
    ds = ShardedOccupancyDataset(dataset, "val")
    assert ds.has_object_labels
    idx = np.array([7, 0, 3, 3])
    ids, classes = ds.object_ids(idx), ds.object_classes(idx)
    assert ids is not None and classes is not None and ids.shape == (4, *GRID_SHAPE_ZYX)
    assert shard.object_ids is not None and shard.object_classes is not None  # and deterministic:
    n = PILLAR.samples_per_shard
    np.testing.assert_array_equal(
        ids, unpack_label_rows(shard.object_ids, label_offsets(shard.object_ids, n), idx)
    )
    np.testing.assert_array_equal(
        classes, unpack_label_rows(shard.object_classes, label_offsets(shard.object_classes, n), idx)
    )
    np.testing.assert_array_equal(shard.object_ids, generator.generate_shard("val", 0, PILLAR).object_ids)
    train = ShardedOccupancyDataset(dataset, "train")
    assert not train.has_object_labels and train.object_ids([0]) is None and train.object_classes([0]) is None
    # The loader's labels feed the metrics: a perfect reconstruction recalls every labelled object; the
    # pillar stands 7.4 m away in the first layout (samples 0-4), so a radius over the whole grid takes it in.
    grids = ds[idx]
    for radius_m, medium in ((3.0, 0), (10.0, 3)):
        acc = MetricAccumulator(GRID_SHAPE_ZYX, radius_m=radius_m)
        acc.add(
            grids, grids.astype(np.float32), ds.observed_mask(idx), 0.0, 0.0, 0.0, ids=ids, classes=classes
        )
        r = acc.result()
        assert r.labelled_samples == 4 and r.near_labelled_objects > 0 and r.object_recall_objects == 1.0
        assert r.near_medium == medium


def test_a_corrupted_label_file_is_refused_and_regenerated(dataset_copy: Path) -> None:
    before = sha256_file(dataset_copy / "val/shard-00000.ids.npy")
    path = dataset_copy / "val/shard-00000.ids.npy"
    data = bytearray(path.read_bytes())
    data[-10] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetIntegrityError, match=r"val/0.*corrupted"):
        ShardedOccupancyDataset(dataset_copy, "val")
    report = generate_dataset(dataset_copy, PILLAR, SHARDS, workers=1, progress=False, log=None)
    assert report.generated == [("val", 0)] and report.kept == [("train", 0)]
    assert sha256_file(path) == before  # deterministic: bit-identical labels
    (dataset_copy / "val/shard-00000.cls.npy").unlink()
    report = generate_dataset(dataset_copy, PILLAR, SHARDS, workers=1, progress=False, log=None)
    assert "missing" in report.regenerated["val/0"]


def test_an_old_dataset_without_labels_still_opens(dataset_copy: Path) -> None:
    """A format 1 manifest (written before labels): no label fields, no label files; labels None, recalls NaN."""
    doc = json.loads((dataset_copy / "manifest.json").read_text())
    doc["format"] = 1
    for recs in doc["shards"].values():
        for rec in recs.values():
            for name in ("object_ids", "object_classes", "label_cpu_seconds"):
                rec.pop(name, None)
    del doc["identity"]["object_labels"]
    del doc["identity"]["generation"]["label_tolerance_m"]
    (dataset_copy / "manifest.json").write_text(json.dumps(doc))
    for f in dataset_copy.rglob("*.ids.npy"):
        f.unlink()
    for f in dataset_copy.rglob("*.cls.npy"):
        f.unlink()
    ds = ShardedOccupancyDataset(dataset_copy, "val")
    assert ds.has_observed_mask and not ds.has_object_labels
    assert ds.object_ids([0]) is None and ds.object_classes([0]) is None
    assert GenerationConfig.from_dict(doc["identity"]["generation"]).label_tolerance_m == LABEL_TOLERANCE_M
    acc = MetricAccumulator(GRID_SHAPE_ZYX)
    grids = ds[[0, 1]]
    acc.add(
        grids, grids.astype(np.float32), ds.observed_mask([0, 1]), 0.0, 0.0, 0.0, ids=ds.object_ids([0, 1])
    )
    r = acc.result()
    assert (
        math.isnan(r.object_recall_objects) and math.isnan(r.object_recall_thin) and r.labelled_samples == 0
    )
    assert r.object_recall == 1.0  # the component recall is unchanged
    # Resuming it with the current code is refused: its shards have no labels and would mix with new ones.
    with pytest.raises(ValueError, match="different configuration"):
        generate_dataset(dataset_copy, PILLAR, SHARDS, workers=1, progress=False, log=None)


def test_a_record_with_one_label_file_is_malformed(dataset: Path) -> None:
    doc = json.loads((dataset / "manifest.json").read_text())
    rec = doc["shards"]["val"]["0"]
    rec["object_classes"] = None
    with pytest.raises(ValueError, match="malformed"):
        ShardRecord.from_dict(rec)
