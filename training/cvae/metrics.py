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
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

try:  # scipy is optional: the flood fill below does the same, slower
    from scipy import ndimage as _ndimage
except ImportError:  # pragma: no cover - depends on the environment
    _ndimage = None

THRESHOLD = 0.5
VOXEL_SIZE_M = 0.2
NEAR_RADIUS_M = 3.0
MIN_FRACTION = 0.5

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


@dataclass(frozen=True)
class CvaeMetrics:
    """Validation metrics (per-sample losses are batch means over the set).

    Attributes:
        loss: reconstruction + beta * KL.
        reconstruction: weighted BCE per sample.
        kl: KL divergence per sample.
        precision: voxel precision at the threshold.
        recall: voxel recall.
        f1: voxel F1.
        object_recall: recalled near obstacles / near obstacles (1.0 when there were none).
        near_objects: number of near obstacles scored.
        samples: number of grids evaluated.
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

    def to_dict(self) -> dict[str, float]:
        """Returns the metrics as a name -> number mapping (for the contract and logs)."""
        return {k: float(v) for k, v in asdict(self).items()}


class MetricAccumulator:
    """Accumulates metrics over batches.

    Args:
        grid_shape: (Z, Y, X).
        threshold: occupancy threshold of the reconstruction.
        object_recall: compute the object recall (labelling costs a few ms per grid).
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
    ) -> None:
        """Adds one batch.

        Args:
            target: (B, Z, Y, X) occupancy.
            prob: (B, Z, Y, X) reconstruction probabilities.
            observed: (B, Z, Y, X) observed mask or None.
            loss: the batch-mean total loss.
            reconstruction: the batch-mean reconstruction loss.
            kl: the batch-mean KL.
        """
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
                r, n = object_recall_counts(
                    target[i],
                    prob[i],
                    None if observed is None else observed[i],
                    threshold=self.threshold,
                    min_fraction=self.min_fraction,
                    near=self._near,
                )
                self._recalled += r
                self._objects += n

    def result(self) -> CvaeMetrics:
        """The metrics so far."""
        precision, recall, f1 = precision_recall_f1(Confusion(self._tp, self._fp, self._fn, self._tn))
        n = max(self._n, 1)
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
        )
