"""Validation of a CVAE: the thesis's voxel metrics, object recall by obstacle class, the inflated head, and the
choice of decision thresholds on the validation set.

Every figure uses z = the posterior mean (the latent the vehicle uses, thesis 3.5.1 step 3).

* The thesis metrics (precision, recall, F1 of table 3.2) and the object recalls compare the **raw** head with
  the raw binarised grid, so a model trained on another target is still measured on the thesis's terms.
* A two-output model also reports its **inflated** head against the inflated grid (``inflated_precision``,
  ``inflated_recall``, ``inflated_f1``), and ``collision_object_recall*``: the object recall of the raw
  obstacles by the inflated head, i.e. whether the region the vehicle must not enter still covers the
  obstacle (the collision-relevant question: a pole reconstructed as a fat column is kept; a pole missing from
  both heads is lost).
* :func:`choose_thresholds` sweeps each head's decision threshold on the validation set
  (``training.cvae.metrics.ThresholdSweep``). The raw head takes the threshold of best F1, the thesis's figure.
  The inflated head answers a collision question, so given a precision floor it takes the lowest threshold
  (the highest recall) whose voxel precision still reaches the floor, and the F1-best one when none does.
  :func:`evaluate` then reports at those thresholds.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from training.cvae.data import ObservedMaskDataset, OccupancyDataset, batch_tensor
from training.cvae.losses import FREE_WEIGHT, OCCUPIED_WEIGHT, cvae_loss
from training.cvae.metrics import THRESHOLD, MetricAccumulator, ThresholdSweep
from training.cvae.model import Cvae
from training.cvae.targets import INFLATION_M, inflate


def _labels(data: OccupancyDataset, index: np.ndarray) -> tuple[Any, Any]:
    if getattr(data, "has_object_labels", False):
        return data.object_ids(index), data.object_classes(index)  # type: ignore[attr-defined]
    return None, None


@torch.no_grad()
def evaluate(
    model: Cvae,
    data: OccupancyDataset,
    *,
    batch_size: int = 64,
    beta: float = 1.0,
    occupied_weight: float = OCCUPIED_WEIGHT,
    free_weight: float = FREE_WEIGHT,
    object_recall: bool = True,
    threshold: float = THRESHOLD,
    inflated_threshold: float = THRESHOLD,
    inflation_m: float = INFLATION_M,
    voxel_weight: torch.Tensor | None = None,
    channels_last: bool = False,
    device: torch.device | None = None,
) -> dict[str, float]:
    """Validation metrics of a model on a dataset (see the module docstring).

    Args:
        model: the CVAE.
        data: the grids; with an observed mask (:class:`ObservedMaskDataset`) the object recalls ignore
            unknown voxels; with object labels (``has_object_labels``, ``object_ids``, ``object_classes`` as
            ``training.dataset.store.ShardedOccupancyDataset`` offers) they are split by class.
        batch_size: grids per batch.
        beta: KL weight in the reported total loss.
        occupied_weight: BCE weight of occupied voxels.
        free_weight: BCE weight of free voxels.
        object_recall: compute the object recalls (labelling costs a few ms per grid).
        threshold: decision threshold of the raw head.
        inflated_threshold: decision threshold of the inflated head.
        inflation_m: inflation radius of the inflated target.
        voxel_weight: per-voxel loss factor of the training loss, so that the validation loss is the
            training objective.
        channels_last: feed channels-last-3d batches (speed only).
        device: where the model is (None: the CPU).

    Returns:
        ``training.cvae.metrics.CvaeMetrics.to_dict()`` of the raw head (``loss`` is the full objective),
        plus the ``inflated_*`` and ``collision_object_recall*`` figures of a two-output model.
    """
    was_training = model.training
    model.eval()
    shape = model.config.grid_shape
    two_heads = model.config.outputs == 2
    raw = MetricAccumulator(shape, threshold=threshold, object_recall=object_recall)
    inflated = MetricAccumulator(shape, threshold=inflated_threshold, object_recall=False)
    cover = MetricAccumulator(shape, threshold=inflated_threshold, object_recall=object_recall)
    has_mask = isinstance(data, ObservedMaskDataset)
    n = len(data)
    for start in range(0, n, batch_size):
        index = np.arange(start, min(start + batch_size, n), dtype=np.intp)
        x = batch_tensor(data, index, channels_last, device)
        out = model(x, sample=False)
        target = x
        if two_heads:
            target = torch.cat([x, inflate(x[:, 0], inflation_m).unsqueeze(1).to(x)], dim=1)
        loss = cvae_loss(
            out.logits, target, out.mean, out.log_var, beta, occupied_weight, free_weight, voxel_weight
        )
        prob = torch.sigmoid(out.logits).cpu().numpy()
        target_np = target.contiguous().cpu().numpy()
        observed = data.observed_mask(index) if has_mask else None  # type: ignore[attr-defined]
        ids, classes = _labels(data, index)
        terms = (float(loss.total), float(loss.reconstruction), float(loss.kl))
        raw.add(target_np[:, 0], prob[:, 0], observed, *terms, ids=ids, classes=classes)
        if two_heads:
            inflated.add(target_np[:, 1], prob[:, 1], None, *terms)
            cover.add(target_np[:, 0], prob[:, 1], observed, *terms, ids=ids, classes=classes)
    model.train(was_training)
    metrics = raw.result().to_dict()
    metrics["threshold"] = threshold
    if two_heads:
        inf = inflated.result()
        metrics.update(
            inflated_precision=inf.precision,
            inflated_recall=inf.recall,
            inflated_f1=inf.f1,
            inflated_threshold=inflated_threshold,
        )
        for key, value in cover.result().to_dict().items():
            if key.startswith("object_recall"):
                metrics["collision_" + key] = value
    return metrics


@torch.no_grad()
def choose_thresholds(
    model: Cvae,
    data: OccupancyDataset,
    *,
    batch_size: int = 64,
    inflation_m: float = INFLATION_M,
    inflated_min_precision: float | None = None,
    channels_last: bool = False,
    device: torch.device | None = None,
) -> dict[str, float]:
    """The decision threshold of each head on ``data`` (a validation set, never the test set).

    Args:
        model: the CVAE.
        data: the validation grids.
        batch_size: grids per batch.
        inflation_m: inflation radius of the inflated target.
        inflated_min_precision: the inflated head's precision floor (None: its F1-best threshold).
        channels_last: feed channels-last-3d batches (speed only).
        device: where the model is (None: the CPU).

    Returns:
        ``{"threshold": ..., "f1_at_threshold": ...}`` for the raw head, plus ``inflated_threshold`` and
        ``inflated_f1_at_threshold`` for a two-output model.
    """
    was_training = model.training
    model.eval()
    sweeps = [ThresholdSweep() for _ in range(model.config.outputs)]
    n = len(data)
    for start in range(0, n, batch_size):
        index = np.arange(start, min(start + batch_size, n), dtype=np.intp)
        x = batch_tensor(data, index, channels_last, device)
        prob = torch.sigmoid(model(x, sample=False).logits).cpu().numpy()
        sweeps[0].add(x[:, 0].cpu().numpy(), prob[:, 0])
        if len(sweeps) == 2:
            sweeps[1].add(inflate(x[:, 0], inflation_m).cpu().numpy(), prob[:, 1])
    model.train(was_training)
    best = sweeps[0].best()
    out = {"threshold": best.threshold, "f1_at_threshold": best.f1}
    if len(sweeps) == 2:
        best_inf = sweeps[1].best()
        if inflated_min_precision is not None:
            floor_ok = [c for c in sweeps[1].table() if c.precision >= inflated_min_precision]
            if floor_ok:
                best_inf = min(floor_ok, key=lambda c: c.threshold)
        out.update(inflated_threshold=best_inf.threshold, inflated_f1_at_threshold=best_inf.f1)
    return out
