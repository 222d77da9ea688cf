"""Reconstruction metrics: the table-3.2 columns and an object-level recall (thesis 3.6.2, 5.3.1).

Voxel metrics (eqs. 3.21-3.23): a voxel is predicted occupied when its reconstruction probability is >= the
threshold (0.5); occupied (1) is the positive class. Counts are accumulated over the whole validation set
before the ratios are taken (micro average), so small and large scenes weigh by their voxels.

Object recall (beyond the thesis, 5.3.1: voxel F1 can be high while a whole thin obstacle is lost):

1. Obstacle voxels are the occupied target voxels, restricted to *observed* voxels when the dataset provides
   an observed mask (so the unknown-as-occupied regions are not counted as obstacles); without a mask, all
   occupied voxels.
2. They are split into 26-connected components (``scipy.ndimage.label`` when scipy is installed, otherwise a
   small flood fill here); each component is one obstacle.
3. An obstacle is *near* when at least one of its voxels has its centre within ``radius_m`` (3 m = 15
   voxels of 0.2 m) of the grid centre, where the vehicle is.
4. A near obstacle is *recalled* when at least ``min_fraction`` (0.5) of its voxels that lie within the radius
   are reconstructed occupied. Only the near part is scored: it is the part that can be hit soon, and a long
   wall should not pass on the strength of its far end.

Object recall = recalled near obstacles / near obstacles, summed over the set.

The component rule's flaw: everything that touches is one component. The floor (and a wall) connects every
obstacle standing on it, so a grid whose floor is in view often holds one giant "obstacle" that passes on the
strength of the floor alone, and a lost pillar standing on it is never counted. Nor can it tell a thin
obstacle from a wall. It is kept unchanged (``object_recall``) so that its figures stay comparable with the
earlier runs that reported it.

Per-object recall (the figure to use where the dataset has object labels, ``training.dataset`` stores them for
the splits with an observed mask): the generator knows the world geometry exactly and labels every occupied
voxel whose centre lies within ``label_tolerance_m`` of a primitive (floor, wall, ceiling, obstacle) or inside
it with that primitive's id and :class:`ObstacleClass`. An *object* is one id in one grid; its scored voxels
are the target-occupied (and observed, with a mask) voxels carrying its id, and the near / recalled rule is
the one above (steps 3 and 4). :func:`object_recall_by_class_counts` counts per class (thin, medium, large,
wall, floor/ceiling; :func:`obstacle_class` holds the size rule); the overall figure ``object_recall_objects``
sums thin, medium, large and wall objects and leaves the floor and ceiling out: they are in nearly every grid,
trivially large, and would dilute the figure that is meant to catch lost obstacles.

Threshold sweep (:class:`ThresholdSweep`): voxel confusion counts at a fixed list of thresholds, accumulated
batch by batch with one pass over the probabilities, and the threshold that maximises the voxel F1.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from enum import IntEnum

import numpy as np
import numpy.typing as npt

from sim_bridge.worlds.primitives import Box, Cylinder, Floor, Primitive, Sphere

try:  # scipy is optional: the flood fill below does the same, slower
    from scipy import ndimage as _ndimage
except ImportError:  # pragma: no cover - depends on the environment
    _ndimage = None

THRESHOLD = 0.5
VOXEL_SIZE_M = 0.2
NEAR_RADIUS_M = 3.0
MIN_FRACTION = 0.5

THIN_BELOW_M = 0.3
"""Characteristic size (radius, or a box's smaller horizontal half-extent) below which an obstacle is thin."""
MEDIUM_BELOW_M = 0.75
"""Characteristic size below which a (not thin) obstacle is medium; from here on it is large."""
WALL_HALF_LENGTH_M = 1.5
"""A box whose larger horizontal half-extent reaches this (3 m long or more) is a wall."""

NO_OBJECT = 0
"""Label of a voxel that belongs to no object (object-id and object-class grids)."""


class ObstacleClass(IntEnum):
    """Object classes of the label grids (uint8 codes; 0, :data:`NO_OBJECT`, is no object)."""

    THIN = 1
    MEDIUM = 2
    LARGE = 3
    WALL = 4
    FLOOR_CEILING = 5


OBJECT_CLASSES: tuple[ObstacleClass, ...] = (
    ObstacleClass.THIN,
    ObstacleClass.MEDIUM,
    ObstacleClass.LARGE,
    ObstacleClass.WALL,
)
"""The classes of the overall per-object recall (floor and ceiling left out, see the module docstring)."""


def obstacle_class(primitive: Primitive) -> ObstacleClass:
    """The object class of a world primitive (the size rule of the per-class recall).

    Rule, on the characteristic size ``s`` = the radius of a cylinder or sphere, or the smaller horizontal
    half-extent of a box (in its own frame, so independent of its yaw; heights do not matter):

    * FLOOR_CEILING: the floor, and a box that is a horizontal slab wider than a wall is long in both
      horizontal directions (smaller horizontal half-extent >= ``WALL_HALF_LENGTH_M`` and thinner than
      that vertically): the ceiling of a closed world.
    * WALL: any other box whose larger horizontal half-extent is >= ``WALL_HALF_LENGTH_M`` (1.5 m, a 3 m
      long slab): the enclosure walls, baffles, cross walls. However thin, a wall is not a thin obstacle: it
      is seen as a plane, the hard case is a post.
    * THIN: ``s`` < ``THIN_BELOW_M`` (0.3 m): posts, poles, thin boards shorter than a wall.
    * MEDIUM: ``THIN_BELOW_M`` <= ``s`` < ``MEDIUM_BELOW_M`` (0.75 m).
    * LARGE: ``s`` >= ``MEDIUM_BELOW_M``.

    Args:
        primitive: a floor, box, cylinder or sphere of ``sim_bridge.worlds``.

    Returns:
        The class.

    Raises:
        TypeError: another kind of primitive.
    """
    if isinstance(primitive, Floor):
        return ObstacleClass.FLOOR_CEILING
    if isinstance(primitive, Box):
        hx, hy, hz = primitive.half_size_m
        small, large = min(hx, hy), max(hx, hy)
        if small >= WALL_HALF_LENGTH_M and hz < small:
            return ObstacleClass.FLOOR_CEILING
        if large >= WALL_HALF_LENGTH_M:
            return ObstacleClass.WALL
        size = small
    elif isinstance(primitive, Cylinder | Sphere):
        size = primitive.radius_m
    else:
        raise TypeError(f"no obstacle class for {type(primitive).__name__}")
    if size < THIN_BELOW_M:
        return ObstacleClass.THIN
    return ObstacleClass.MEDIUM if size < MEDIUM_BELOW_M else ObstacleClass.LARGE


_OFFSETS_26 = [
    (dz, dy, dx) for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dz, dy, dx) != (0, 0, 0)
]


@dataclass(frozen=True)
class Confusion:
    """Voxel confusion counts (occupied = positive)."""

    tp: int
    fp: int
    fn: int
    tn: int


def confusion(target: npt.ArrayLike, prob: npt.ArrayLike, threshold: float = THRESHOLD) -> Confusion:
    """Counts true/false positives/negatives.

    Args:
        target: occupancy in {0, 1}, any shape.
        prob: reconstruction probabilities, same shape.
        threshold: predicted occupied when ``prob >= threshold``.

    Returns:
        The counts.
    """
    t = np.asarray(target) > 0
    p = np.asarray(prob) >= threshold
    if t.shape != p.shape:
        raise ValueError(f"target {t.shape} and prob {p.shape} differ in shape")
    tp = int(np.count_nonzero(t & p))
    fp = int(np.count_nonzero(~t & p))
    fn = int(np.count_nonzero(t & ~p))
    return Confusion(tp, fp, fn, t.size - tp - fp - fn)


def precision_recall_f1(c: Confusion) -> tuple[float, float, float]:
    """Precision, recall and F1 from counts.

    Conventions for empty denominators: precision 1.0 when nothing was predicted occupied (no false alarm
    was raised), recall 1.0 when nothing was occupied (nothing could be missed), F1 0.0 when both are 0.
    """
    precision = c.tp / (c.tp + c.fp) if c.tp + c.fp else 1.0
    recall = c.tp / (c.tp + c.fn) if c.tp + c.fn else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return precision, recall, f1


def label_components(mask: npt.ArrayLike, use_scipy: bool = True) -> tuple[npt.NDArray[np.int32], int]:
    """Labels 26-connected components of a 3-D boolean mask.

    Args:
        mask: (Z, Y, X) boolean.
        use_scipy: use scipy.ndimage.label when available (False forces the flood fill, for tests).

    Returns:
        (labels, count): labels 1..count on the mask, 0 elsewhere.
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 3:
        raise ValueError(f"mask must be 3-D, got shape {m.shape}")
    if use_scipy and _ndimage is not None:
        labels, n = _ndimage.label(m, structure=np.ones((3, 3, 3), dtype=bool))
        return labels.astype(np.int32, copy=False), int(n)
    return _flood_fill_labels(m)


def _flood_fill_labels(m: npt.NDArray[np.bool_]) -> tuple[npt.NDArray[np.int32], int]:
    labels = np.zeros(m.shape, dtype=np.int32)
    nz, ny, nx = m.shape
    n = 0
    for seed in zip(*np.nonzero(m), strict=True):
        if labels[seed]:
            continue
        n += 1
        labels[seed] = n
        queue = deque([seed])
        while queue:
            z, y, x = queue.popleft()
            for dz, dy, dx in _OFFSETS_26:
                a, b, c = z + dz, y + dy, x + dx
                if 0 <= a < nz and 0 <= b < ny and 0 <= c < nx and m[a, b, c] and not labels[a, b, c]:
                    labels[a, b, c] = n
                    queue.append((a, b, c))
    return labels, n


def near_mask(
    grid_shape: tuple[int, int, int], radius_m: float = NEAR_RADIUS_M, voxel_size_m: float = VOXEL_SIZE_M
) -> npt.NDArray[np.bool_]:
    """Voxels whose centre lies within ``radius_m`` of the grid centre (the vehicle), (Z, Y, X)."""
    axes = [(np.arange(n) + 0.5 - n / 2.0) * voxel_size_m for n in grid_shape]
    dz, dy, dx = np.meshgrid(*axes, indexing="ij")
    return np.asarray(dz**2 + dy**2 + dx**2 <= radius_m**2)


def object_recall_counts(
    target: npt.ArrayLike,
    prob: npt.ArrayLike,
    observed: npt.ArrayLike | None = None,
    *,
    threshold: float = THRESHOLD,
    radius_m: float = NEAR_RADIUS_M,
    voxel_size_m: float = VOXEL_SIZE_M,
    min_fraction: float = MIN_FRACTION,
    near: npt.NDArray[np.bool_] | None = None,
) -> tuple[int, int]:
    """Object recall of one grid, as counts (see the module docstring for the rule).

    Args:
        target: (Z, Y, X) occupancy in {0, 1}.
        prob: (Z, Y, X) reconstruction probabilities.
        observed: optional (Z, Y, X) boolean, True where the voxel was observed (not unknown).
        threshold: reconstruction occupied when ``prob >= threshold``.
        radius_m: "near the vehicle" radius around the grid centre.
        voxel_size_m: voxel edge.
        min_fraction: fraction of an obstacle's near voxels that must be reconstructed occupied.
        near: precomputed :func:`near_mask` (saves work over a data set).

    Returns:
        (recalled near obstacles, near obstacles).
    """
    t = np.asarray(target) > 0
    p = np.asarray(prob) >= threshold
    if observed is not None:
        t &= np.asarray(observed, dtype=bool)
    if near is None:
        near = near_mask(t.shape, radius_m, voxel_size_m)
    labels, n = label_components(t)
    if n == 0:
        return 0, 0
    near_labels = labels[near]
    near_count = np.bincount(near_labels, minlength=n + 1)[1:]
    hit_count = np.bincount(near_labels, weights=p[near], minlength=n + 1)[1:]
    is_near = near_count > 0
    recalled = is_near & (hit_count >= min_fraction * near_count)
    return int(np.count_nonzero(recalled)), int(np.count_nonzero(is_near))


def object_recall_by_class_counts(
    target: npt.ArrayLike,
    prob: npt.ArrayLike,
    ids: npt.ArrayLike,
    classes: npt.ArrayLike,
    observed: npt.ArrayLike | None = None,
    *,
    threshold: float = THRESHOLD,
    radius_m: float = NEAR_RADIUS_M,
    voxel_size_m: float = VOXEL_SIZE_M,
    min_fraction: float = MIN_FRACTION,
    near: npt.NDArray[np.bool_] | None = None,
) -> dict[ObstacleClass, tuple[int, int]]:
    """Per-object recall of one grid by class, as counts (see the module docstring for the rule).

    An object is an id of ``ids``; its scored voxels are the target-occupied voxels carrying that id (and
    observed, when ``observed`` is given). It is near when one of them lies within ``radius_m`` of the grid
    centre, and recalled when at least ``min_fraction`` of its near scored voxels are predicted occupied.
    FLOOR_CEILING is counted like the others, but it is not one of :data:`OBJECT_CLASSES`, the classes of the
    overall figure: the floor is in nearly every grid and trivially large.

    Args:
        target: (Z, Y, X) occupancy in {0, 1}.
        prob: (Z, Y, X) reconstruction probabilities.
        ids: (Z, Y, X) object ids (0: no object), e.g. ``ShardedOccupancyDataset.object_ids``.
        classes: (Z, Y, X) :class:`ObstacleClass` codes of those objects (0 where ``ids`` is 0).
        observed: optional (Z, Y, X) boolean, True where the voxel was observed (not unknown).
        threshold: reconstruction occupied when ``prob >= threshold``.
        radius_m: "near the vehicle" radius around the grid centre.
        voxel_size_m: voxel edge.
        min_fraction: fraction of an object's near scored voxels that must be reconstructed occupied.
        near: precomputed :func:`near_mask` (saves work over a data set).

    Returns:
        Every class -> (recalled near objects, near objects).

    Raises:
        ValueError: the shapes differ, or an object's voxels carry no class or more than one.
    """
    t = np.asarray(target) > 0
    id_grid = np.asarray(ids)
    class_grid = np.asarray(classes)
    p = np.asarray(prob)
    if not t.shape == p.shape == id_grid.shape == class_grid.shape:
        raise ValueError(
            f"target {t.shape}, prob {p.shape}, ids {id_grid.shape} and classes {class_grid.shape} differ"
        )
    if observed is not None:
        t &= np.asarray(observed, dtype=bool)
    if near is None:
        near = near_mask(t.shape, radius_m, voxel_size_m)
    # Only near scored voxels decide anything: an object without one is not near, so select those first.
    sel = t & near & (id_grid != NO_OBJECT)
    obj = id_grid[sel].astype(np.intp)
    obj_class = class_grid[sel].astype(np.intp)
    counts = {c: (0, 0) for c in ObstacleClass}
    if obj.size == 0:
        return counts
    if obj.min() < 0:
        raise ValueError("object ids must be non-negative")
    m = int(obj.max()) + 1
    near_count = np.bincount(obj, minlength=m)
    hit_count = np.bincount(obj, weights=p[sel] >= threshold, minlength=m)
    class_of = np.zeros(m, dtype=np.intp)
    class_of[obj] = obj_class
    if np.any(class_of[obj] != obj_class) or not np.isin(obj_class, [int(c) for c in ObstacleClass]).all():
        raise ValueError("every voxel of an object must carry the same, valid ObstacleClass code")
    is_near = near_count > 0
    recalled = is_near & (hit_count >= min_fraction * near_count)
    for c in ObstacleClass:
        of_class = class_of == int(c)
        counts[c] = (int(np.count_nonzero(recalled & of_class)), int(np.count_nonzero(is_near & of_class)))
    return counts


@dataclass(frozen=True)
class CvaeMetrics:
    """Validation metrics (per-sample losses are batch means over the set).

    The per-object fields need object labels (:meth:`MetricAccumulator.add` with ``ids`` and ``classes``);
    without them the recalls are NaN and the counts 0. A class without a near object has a NaN recall too
    (undefined, where ``object_recall`` says 1.0). :meth:`to_dict` leaves NaN entries out.

    Attributes:
        loss: reconstruction + beta * KL.
        reconstruction: weighted BCE per sample.
        kl: KL divergence per sample.
        precision: voxel precision at the threshold.
        recall: voxel recall.
        f1: voxel F1.
        object_recall: component-based recall, recalled near obstacles / near obstacles (1.0 when there were
            none); kept for comparability with earlier figures, see the module docstring for its flaw.
        near_objects: number of near obstacles (components) scored.
        samples: number of grids evaluated.
        object_recall_thin: per-object recall of thin objects (radius or half-width < 0.3 m).
        object_recall_medium: of medium objects.
        object_recall_large: of large objects.
        object_recall_wall: of walls.
        object_recall_floor_ceiling: of the floor and ceiling (not part of ``object_recall_objects``).
        object_recall_objects: overall per-object recall over thin, medium, large and wall objects.
        near_thin: near thin objects scored (one per object per grid).
        near_medium: near medium objects.
        near_large: near large objects.
        near_wall: near walls.
        near_floor_ceiling: near floor and ceiling objects.
        near_labelled_objects: near thin, medium, large and wall objects (the overall figure's denominator).
        labelled_samples: grids evaluated with object labels.
    """

    loss: float
    reconstruction: float
    kl: float
    precision: float
    recall: float
    f1: float
    object_recall: float
    near_objects: int
    samples: int
    object_recall_thin: float = math.nan
    object_recall_medium: float = math.nan
    object_recall_large: float = math.nan
    object_recall_wall: float = math.nan
    object_recall_floor_ceiling: float = math.nan
    object_recall_objects: float = math.nan
    near_thin: int = 0
    near_medium: int = 0
    near_large: int = 0
    near_wall: int = 0
    near_floor_ceiling: int = 0
    near_labelled_objects: int = 0
    labelled_samples: int = 0

    def to_dict(self) -> dict[str, float]:
        """Returns the metrics as a name -> number mapping (for the contract and logs).

        NaN entries (per-object recalls without labels or without near objects) are left out: the model
        contract accepts finite numbers only, and JSON has no NaN.
        """
        return {k: float(v) for k, v in asdict(self).items() if not math.isnan(float(v))}


class MetricAccumulator:
    """Accumulates metrics over batches.

    Args:
        grid_shape: (Z, Y, X).
        threshold: occupancy threshold of the reconstruction.
        object_recall: compute the object recalls (the component labelling costs a few ms per grid; the
            per-object recall, where labels are given, far less).
        radius_m: near radius of the object recall.
        voxel_size_m: voxel edge.
        min_fraction: object recall rule, see the module docstring.
    """

    def __init__(
        self,
        grid_shape: tuple[int, int, int],
        threshold: float = THRESHOLD,
        object_recall: bool = True,
        radius_m: float = NEAR_RADIUS_M,
        voxel_size_m: float = VOXEL_SIZE_M,
        min_fraction: float = MIN_FRACTION,
    ) -> None:
        self.threshold = threshold
        self.object_recall = object_recall
        self.min_fraction = min_fraction
        self._near = near_mask(grid_shape, radius_m, voxel_size_m)
        self._tp = self._fp = self._fn = self._tn = 0
        self._recalled = self._objects = 0
        self._by_class: dict[ObstacleClass, list[int]] = {c: [0, 0] for c in ObstacleClass}
        self._labelled = 0
        self._loss_sum = self._recon_sum = self._kl_sum = 0.0
        self._n = 0

    def add(
        self,
        target: npt.NDArray[np.generic],
        prob: npt.NDArray[np.generic],
        observed: npt.NDArray[np.generic] | None,
        loss: float,
        reconstruction: float,
        kl: float,
        *,
        ids: npt.NDArray[np.generic] | None = None,
        classes: npt.NDArray[np.generic] | None = None,
    ) -> None:
        """Adds one batch.

        Args:
            target: (B, Z, Y, X) occupancy.
            prob: (B, Z, Y, X) reconstruction probabilities.
            observed: (B, Z, Y, X) observed mask or None.
            loss: the batch-mean total loss.
            reconstruction: the batch-mean reconstruction loss.
            kl: the batch-mean KL.
            ids: (B, Z, Y, X) object ids (``ShardedOccupancyDataset.object_ids``), or None: no per-object
                recall for this batch.
            classes: (B, Z, Y, X) object classes, given together with ``ids``.

        Raises:
            ValueError: only one of ``ids`` and ``classes`` is given.
        """
        if (ids is None) != (classes is None):
            raise ValueError("give both ids and classes, or neither")
        b = target.shape[0]
        c = confusion(target, prob, self.threshold)
        self._tp += c.tp
        self._fp += c.fp
        self._fn += c.fn
        self._tn += c.tn
        self._loss_sum += loss * b
        self._recon_sum += reconstruction * b
        self._kl_sum += kl * b
        self._n += b
        if self.object_recall:
            for i in range(b):
                mask = None if observed is None else observed[i]
                r, n = object_recall_counts(
                    target[i],
                    prob[i],
                    mask,
                    threshold=self.threshold,
                    min_fraction=self.min_fraction,
                    near=self._near,
                )
                self._recalled += r
                self._objects += n
                if ids is not None and classes is not None:
                    counts = object_recall_by_class_counts(
                        target[i],
                        prob[i],
                        ids[i],
                        classes[i],
                        mask,
                        threshold=self.threshold,
                        min_fraction=self.min_fraction,
                        near=self._near,
                    )
                    for cls, (rc, nc) in counts.items():
                        self._by_class[cls][0] += rc
                        self._by_class[cls][1] += nc
                    self._labelled += 1

    def result(self) -> CvaeMetrics:
        """The metrics so far."""
        precision, recall, f1 = precision_recall_f1(Confusion(self._tp, self._fp, self._fn, self._tn))
        n = max(self._n, 1)

        def ratio(classes: Sequence[ObstacleClass]) -> float:
            k = sum(self._by_class[c][1] for c in classes)
            return sum(self._by_class[c][0] for c in classes) / k if k else math.nan

        near = {c: self._by_class[c][1] for c in ObstacleClass}
        return CvaeMetrics(
            loss=self._loss_sum / n,
            reconstruction=self._recon_sum / n,
            kl=self._kl_sum / n,
            precision=precision,
            recall=recall,
            f1=f1,
            object_recall=self._recalled / self._objects if self._objects else 1.0,
            near_objects=self._objects,
            samples=self._n,
            object_recall_thin=ratio([ObstacleClass.THIN]),
            object_recall_medium=ratio([ObstacleClass.MEDIUM]),
            object_recall_large=ratio([ObstacleClass.LARGE]),
            object_recall_wall=ratio([ObstacleClass.WALL]),
            object_recall_floor_ceiling=ratio([ObstacleClass.FLOOR_CEILING]),
            object_recall_objects=ratio(OBJECT_CLASSES),
            near_thin=near[ObstacleClass.THIN],
            near_medium=near[ObstacleClass.MEDIUM],
            near_large=near[ObstacleClass.LARGE],
            near_wall=near[ObstacleClass.WALL],
            near_floor_ceiling=near[ObstacleClass.FLOOR_CEILING],
            near_labelled_objects=sum(near[c] for c in OBJECT_CLASSES),
            labelled_samples=self._labelled,
        )


# ----------------------------------------------------------------------------------------------------
# Threshold sweep
# ----------------------------------------------------------------------------------------------------

SWEEP_THRESHOLDS: tuple[float, ...] = tuple(round(0.05 * k, 2) for k in range(1, 20))
"""Default thresholds of :class:`ThresholdSweep`: 0.05, 0.10, ..., 0.95."""


@dataclass(frozen=True)
class ThresholdChoice:
    """The voxel metrics at one threshold of a sweep.

    Attributes:
        threshold: predicted occupied when ``prob >= threshold``.
        precision: voxel precision there.
        recall: voxel recall.
        f1: voxel F1.
        confusion: the counts.
    """

    threshold: float
    precision: float
    recall: float
    f1: float
    confusion: Confusion


class ThresholdSweep:
    """Voxel confusion counts at a fixed list of thresholds, accumulated batch by batch.

    One pass per batch whatever the number of thresholds: each probability is binned between the sorted
    thresholds (``np.searchsorted``) and the bins of occupied and free target voxels are counted; a voxel
    whose probability reaches threshold j is predicted occupied at thresholds 0..j, so the true positives
    at threshold j are the occupied voxels in bins above j (a suffix sum). The comparison is made in the
    probabilities' floating dtype, as ``confusion(target, prob, float(threshold))`` does under NumPy's
    promotion rules, and a NaN probability is never occupied, as there; the counts equal ``confusion`` at
    every threshold exactly.

    Args:
        thresholds: strictly increasing, finite thresholds (default :data:`SWEEP_THRESHOLDS`).

    Raises:
        ValueError: empty, unsorted, repeated or non-finite thresholds.
    """

    def __init__(self, thresholds: Sequence[float] = SWEEP_THRESHOLDS) -> None:
        t = np.asarray(thresholds, dtype=np.float64)
        if t.ndim != 1 or t.size == 0 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ValueError(f"thresholds must be a non-empty, strictly increasing list, got {thresholds!r}")
        self.thresholds = t
        # Bin b holds the voxels predicted occupied at exactly thresholds 0..b-1 (b = 0: at none).
        self._pos = np.zeros(t.size + 1, dtype=np.int64)
        self._neg = np.zeros(t.size + 1, dtype=np.int64)

    def add(self, target: npt.ArrayLike, prob: npt.ArrayLike, mask: npt.ArrayLike | None = None) -> None:
        """Adds a batch.

        Args:
            target: occupancy in {0, 1}, any shape.
            prob: reconstruction probabilities, same shape.
            mask: optional boolean of the same shape: count only these voxels.

        Raises:
            ValueError: the shapes differ.
        """
        t = np.asarray(target) > 0
        p = np.asarray(prob)
        if t.shape != p.shape or (mask is not None and np.shape(mask) != t.shape):
            raise ValueError(f"target {t.shape}, prob {p.shape} and mask differ in shape")
        if mask is not None:
            m = np.asarray(mask, dtype=bool)
            t, p = t[m], p[m]
        t, p = t.reshape(-1), p.reshape(-1)
        thresholds = self.thresholds.astype(p.dtype) if p.dtype.kind == "f" else self.thresholds
        bins = np.searchsorted(thresholds, p, side="right")
        if p.dtype.kind == "f":
            bins[np.isnan(p)] = 0  # searchsorted sorts NaN last (occupied everywhere); ">=" says never
        k = self.thresholds.size + 1
        self._pos += np.bincount(bins[t], minlength=k)
        self._neg += np.bincount(bins[~t], minlength=k)

    def confusions(self) -> list[Confusion]:
        """The confusion counts at each threshold, in order."""
        tp = np.cumsum(self._pos[::-1])[::-1][1:]  # occupied voxels in bins above j
        fp = np.cumsum(self._neg[::-1])[::-1][1:]
        positives, negatives = int(self._pos.sum()), int(self._neg.sum())
        return [
            Confusion(int(a), int(b), positives - int(a), negatives - int(b))
            for a, b in zip(tp, fp, strict=True)
        ]

    def table(self) -> list[ThresholdChoice]:
        """Precision, recall and F1 at each threshold (conventions of :func:`precision_recall_f1`)."""
        out = []
        for threshold, c in zip(self.thresholds, self.confusions(), strict=True):
            precision, recall, f1 = precision_recall_f1(c)
            out.append(ThresholdChoice(float(threshold), precision, recall, f1, c))
        return out

    def best(self) -> ThresholdChoice:
        """The threshold with the highest voxel F1 (the lowest such threshold on a tie)."""
        rows = self.table()
        return rows[int(np.argmax([r.f1 for r in rows]))]
