"""CVAE metrics: the obstacle class rule, per-object recall by class, old-style accumulation, the threshold sweep."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.worlds import Box, Cylinder, Floor, Sphere, make_world
from training.cvae import metrics as M
from training.cvae.metrics import ObstacleClass as C

GRID = (16, 64, 64)


def _box(grid: np.ndarray, z: slice, y: slice, x: slice, value: int = 1) -> None:
    grid[z, y, x] = value


# ----------------------------------------------------------------------------------------------------
# The class rule
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("primitive", "expected"),
    [
        (Cylinder("post", (0, 0, 1), 0.15, 1.0), C.THIN),
        (Cylinder("c", (0, 0, 1), 0.299, 1.0), C.THIN),
        (Cylinder("c", (0, 0, 1), 0.3, 1.0), C.MEDIUM),  # boundaries belong to the larger class
        (Cylinder("c", (0, 0, 1), 0.749, 3.0), C.MEDIUM),
        (Cylinder("c", (0, 0, 1), 0.75, 3.0), C.LARGE),
        (Sphere("s", (0, 0, 1), 0.25), C.THIN),
        (Sphere("s", (0, 0, 1), 0.5), C.MEDIUM),
        (Sphere("s", (0, 0, 1), 1.0), C.LARGE),
        (Box("cube", (0, 0, 0.5), (0.5, 0.5, 0.5)), C.MEDIUM),  # a 1 m cube
        (Box("cube", (0, 0, 1), (1.0, 1.0, 1.0), yaw_rad=0.7), C.LARGE),
        (Box("cube", (0, 0, 0.25), (0.25, 0.25, 0.25)), C.THIN),
        (Box("board", (0, 0, 1), (0.1, 1.2, 1.0)), C.THIN),  # thin and shorter than a wall
        (Box("board", (0, 0, 1), (1.2, 0.1, 1.0), yaw_rad=1.0), C.THIN),  # yaw does not matter
        (Box("baffle", (0, 0, 3), (0.1, 1.5, 3.0)), C.WALL),  # 0.2 m x 3 m: a wall, not a thin obstacle
        (Box("slab", (0, 0, 1), (2.0, 0.5, 1.0)), C.WALL),  # long boxes are walls whatever their width
        (Box("deck", (0, 0, 3), (2.0, 2.0, 0.1)), C.FLOOR_CEILING),  # a horizontal slab
        (Floor("floor", 0.0, (0, 0), (10, 10)), C.FLOOR_CEILING),
    ],
)
def test_obstacle_class_rule_on_hand_built_primitives(primitive: object, expected: C) -> None:
    assert M.obstacle_class(primitive) is expected  # type: ignore[arg-type]


def test_obstacle_classes_of_the_world_kinds() -> None:
    corridor = make_world("corridor", 0)
    classes = [M.obstacle_class(p) for p in corridor.obstacle_primitives()]
    assert classes[0] is C.FLOOR_CEILING  # floor
    assert classes[1:5] == [C.WALL] * 4  # enclosure walls
    assert classes[5] is C.FLOOR_CEILING  # ceiling
    assert set(classes[6:]) <= {C.THIN, C.MEDIUM, C.LARGE}  # the corridor's obstacles, all sizes
    room = make_world("room", 0)
    by_name = {p.name: M.obstacle_class(p) for p in room.obstacle_primitives()}
    assert by_name["obstacle_cyl_large"] is C.LARGE and by_name["obstacle_cyl_small"] is C.LARGE
    assert by_name["obstacle_cuboid_a"] is C.MEDIUM and by_name["obstacle_cuboid_b"] is C.MEDIUM
    baffles = make_world("baffles", 0)
    assert all(M.obstacle_class(b) is C.WALL for b in baffles.obstacles)
    assert M.obstacle_class(make_world("pillar", 0).obstacles[0]) is C.MEDIUM
    assert M.obstacle_class(make_world("wall_ahead", 0).obstacles[0]) is C.WALL
    with pytest.raises(TypeError):
        M.obstacle_class("box")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------------
# Per-object recall by class
# ----------------------------------------------------------------------------------------------------


def _scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A floor layer with a thin post and a wall standing on it, all near the centre (one component)."""
    target = np.zeros(GRID, np.uint8)
    ids = np.zeros(GRID, np.uint8)
    classes = np.zeros(GRID, np.uint8)
    for sl, oid, cls in (
        ((slice(0, 1), slice(20, 44), slice(20, 44)), 1, C.FLOOR_CEILING),  # the floor
        ((slice(1, 16), slice(30, 32), slice(30, 32)), 7, C.THIN),  # a post on it
        ((slice(1, 16), slice(40, 41), slice(22, 42)), 3, C.WALL),  # a wall on it
    ):
        _box(target, *sl)
        _box(ids, *sl, value=oid)
        _box(classes, *sl, value=int(cls))
    return target, ids, classes


def test_per_object_recall_counts_each_object_in_its_class() -> None:
    target, ids, classes = _scene()
    recon = target.astype(np.float32)
    recon[1:16, 30:32, 30:32] = 0.2  # the post is lost
    counts = M.object_recall_by_class_counts(target, recon, ids, classes)
    assert counts == {
        C.THIN: (0, 1),
        C.MEDIUM: (0, 0),
        C.LARGE: (0, 0),
        C.WALL: (1, 1),
        C.FLOOR_CEILING: (1, 1),
    }
    # The component rule sees one obstacle (floor, post and wall touch) and calls it recalled: the flaw.
    assert M.object_recall_counts(target, recon) == (1, 1)


def test_per_object_recall_uses_near_observed_voxels_and_the_fraction_rule() -> None:
    target, ids, classes = _scene()
    observed = np.ones(GRID, bool)
    recon = target.astype(np.float32)
    # The wall's voxels within 3 m: drop exactly half of them -> still recalled (>= 50 %), one more -> not.
    near = M.near_mask(GRID)
    wall = np.argwhere((ids == 3) & near)
    recon[tuple(wall[: len(wall) // 2].T)] = 0.0
    assert M.object_recall_by_class_counts(target, recon, ids, classes)[C.WALL] == (1, 1)
    recon[tuple(wall[len(wall) // 2].T)] = 0.0
    assert M.object_recall_by_class_counts(target, recon, ids, classes)[C.WALL] == (0, 1)
    # Unobserved voxels are not scored: with the post unobserved it is no longer an object of this grid.
    observed[ids == 7] = False
    assert M.object_recall_by_class_counts(target, recon, ids, classes, observed)[C.THIN] == (0, 0)
    # Labels on free target voxels are not scored either, and an object wholly beyond 3 m is not near.
    far_target, far_ids, far_classes = (np.zeros(GRID, np.uint8) for _ in range(3))
    _box(far_target, slice(0, 16), slice(0, 3), slice(0, 3))
    _box(far_ids, slice(0, 16), slice(0, 3), slice(0, 3), value=9)
    _box(far_classes, slice(0, 16), slice(0, 3), slice(0, 3), value=int(C.MEDIUM))
    _box(far_ids, slice(0, 16), slice(30, 34), slice(30, 34), value=10)  # labelled but free in the target
    _box(far_classes, slice(0, 16), slice(30, 34), slice(30, 34), value=int(C.LARGE))
    counts = M.object_recall_by_class_counts(far_target, far_target.astype(float), far_ids, far_classes)
    assert all(v == (0, 0) for v in counts.values())


def test_per_object_recall_refuses_inconsistent_labels() -> None:
    target, ids, classes = _scene()
    classes[1, 30, 30] = int(C.LARGE)  # one voxel of the post claims another class
    with pytest.raises(ValueError, match="same, valid"):
        M.object_recall_by_class_counts(target, target, ids, classes)
    _, ids, classes = _scene()
    classes[ids == 7] = 0  # an object without a class
    with pytest.raises(ValueError, match="same, valid"):
        M.object_recall_by_class_counts(target, target, ids, classes)
    with pytest.raises(ValueError, match="differ"):
        M.object_recall_by_class_counts(target, target, ids[:8], classes)


def test_accumulator_per_class_fields_and_overall_leave_the_floor_out() -> None:
    target, ids, classes = _scene()
    recon = target.astype(np.float32)
    recon[1:16, 30:32, 30:32] = 0.0  # the post is lost
    acc = M.MetricAccumulator(GRID)
    batch = np.stack([target, target])
    probs = np.stack([recon, target.astype(np.float32)])  # lost in the first grid, kept in the second
    acc.add(batch, probs, None, 1.0, 1.0, 0.0, ids=np.stack([ids, ids]), classes=np.stack([classes, classes]))
    r = acc.result()
    assert (r.near_thin, r.near_wall, r.near_floor_ceiling, r.near_medium, r.near_large) == (2, 2, 2, 0, 0)
    assert (
        r.object_recall_thin == 0.5 and r.object_recall_wall == 1.0 and r.object_recall_floor_ceiling == 1.0
    )
    assert math.isnan(r.object_recall_medium) and math.isnan(r.object_recall_large)  # no such object
    assert r.near_labelled_objects == 4 and r.object_recall_objects == 0.75  # 3 of 4, floor left out
    assert r.labelled_samples == 2 and r.object_recall == 1.0  # the component rule: both pass on the floor
    d = r.to_dict()
    assert d["object_recall_objects"] == 0.75 and "object_recall_medium" not in d  # NaN left out
    assert all(math.isfinite(v) for v in d.values())
    with pytest.raises(ValueError, match="both"):
        acc.add(batch, probs, None, 1.0, 1.0, 0.0, ids=np.stack([ids, ids]))


def test_accumulator_without_labels_keeps_the_old_fields_and_reports_nan() -> None:
    target, _, _ = _scene()
    acc = M.MetricAccumulator(GRID)
    acc.add(target[None], target[None].astype(np.float32), None, 0.5, 0.4, 0.1)  # the old call, unchanged
    r = acc.result()
    assert r.object_recall == 1.0 and r.near_objects == 1 and r.samples == 1
    per_object = [
        r.object_recall_thin,
        r.object_recall_medium,
        r.object_recall_large,
        r.object_recall_wall,
        r.object_recall_floor_ceiling,
        r.object_recall_objects,
    ]
    assert all(math.isnan(v) for v in per_object)
    assert r.near_labelled_objects == r.near_thin == r.labelled_samples == 0
    d = r.to_dict()
    assert {"loss", "reconstruction", "kl", "precision", "recall", "f1", "object_recall", "samples"} <= set(d)
    assert "object_recall_objects" not in d and d["near_thin"] == 0.0
    # Without the object recall, labels are ignored too.
    off = M.MetricAccumulator(GRID, object_recall=False)
    _, ids, classes = _scene()
    off.add(target[None], target[None], None, 0.0, 0.0, 0.0, ids=ids[None], classes=classes[None])
    assert off.result().labelled_samples == 0


# ----------------------------------------------------------------------------------------------------
# Threshold sweep
# ----------------------------------------------------------------------------------------------------


def test_threshold_sweep_matches_brute_force_confusion_at_every_threshold() -> None:
    rng = np.random.default_rng(0)
    sweep = M.ThresholdSweep()
    thresholds = list(M.SWEEP_THRESHOLDS)
    assert thresholds[0] == 0.05 and thresholds[-1] == 0.95 and len(thresholds) == 19
    batches = []
    for b in range(3):
        target = (rng.random((2, 8, 16, 16)) < 0.3).astype(np.uint8)
        prob = np.clip(0.6 * target + 0.5 * rng.random(target.shape), 0, 1).astype(np.float32)
        # Exactly on the thresholds (in float32, as a network gives them), and the extremes and a NaN.
        flat = prob.reshape(-1)
        flat[: len(thresholds)] = np.asarray(thresholds, dtype=np.float32)
        flat[len(thresholds) : len(thresholds) + 3] = [0.0, 1.0, np.nan]
        mask = rng.random(target.shape) < 0.8 if b == 2 else None
        sweep.add(target, prob, mask)
        batches.append((target, prob, mask))
    confusions = sweep.confusions()
    for t, got in zip(thresholds, confusions, strict=True):
        want = [
            M.confusion(tg if m is None else tg[m], p if m is None else p[m], float(t))
            for tg, p, m in batches
        ]
        assert got == M.Confusion(*(sum(getattr(c, f) for c in want) for f in ("tp", "fp", "fn", "tn")))
    f1 = [M.precision_recall_f1(c)[2] for c in confusions]
    best = sweep.best()
    assert best.threshold == thresholds[int(np.argmax(f1))] and best.f1 == max(f1)
    assert (best.precision, best.recall, best.f1) == M.precision_recall_f1(best.confusion)


def test_threshold_sweep_finds_the_separating_threshold_and_checks_its_thresholds() -> None:
    target = np.array([0, 0, 0, 1, 1, 1], np.uint8)
    prob = np.array([0.1, 0.2, 0.3, 0.7, 0.8, 0.9])  # float64 works too
    sweep = M.ThresholdSweep([0.25, 0.5, 0.75])
    sweep.add(target, prob)
    assert sweep.best().threshold == 0.5 and sweep.best().f1 == 1.0
    assert [c.tp for c in sweep.confusions()] == [3, 3, 2]
    assert [round(r.recall, 3) for r in sweep.table()] == [1.0, 1.0, 0.667]
    for bad in ([], [0.5, 0.5], [0.6, 0.4], [float("nan")]):
        with pytest.raises(ValueError):
            M.ThresholdSweep(bad)
    with pytest.raises(ValueError, match="shape"):
        sweep.add(target, prob[:3])
