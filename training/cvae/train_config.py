"""The CVAE's training settings (:class:`TrainConfig`), the run presets, and what a resume must keep.

The settings are declared once, here: ``latentpilot-train-cvae`` and ``latentpilot-train-pipeline`` derive
their flags from this class (``configflags``), help text from the ``Attributes:`` entries below.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from configflags import flag
from training.cvae.losses import FREE_WEIGHT, OCCUPIED_WEIGHT
from training.cvae.model import PRESETS, CvaeConfig
from training.cvae.targets import INFLATION_M, near_weights


def _architecture(name: str) -> CvaeConfig:
    """``--arch``: a key of ``training.cvae.model.PRESETS``."""
    try:
        return CvaeConfig.preset(name)
    except KeyError as exc:
        raise argparse.ArgumentTypeError(str(exc.args[0])) from None


def _threads(text: str) -> int | None:
    """``--threads``: a count; 0 leaves torch's default (as None does)."""
    n = int(text)
    return None if n == 0 else n


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters.

    Attributes:
        model: the architecture: a key of ``training.cvae.model.PRESETS`` (arch1..arch12 of table 3.2, the
            folded fold2d, fold2d_collision, fold2d_collision_z100 of ``training/cvae/folded.py``).
        epochs: maximum number of epochs.
        batch_size: grids per step.
        learning_rate: Adam learning rate (table 3.1: 1e-3).
        beta: KL weight (1.0: the plain VAE of the thesis).
        occupied_weight: BCE weight of occupied voxels (table 3.1: 60/40).
        free_weight: BCE weight of free voxels.
        patience: early stop after this many epochs without a validation-loss improvement.
        min_delta: an improvement must be larger than this.
        seed: seed of everything random.
        threads: torch intra-op threads (None or 0: leave torch's default).
        val_batch_size: grids per validation batch.
        object_recall: compute the object recall at each validation (costs ~1 ms per grid).
        max_steps_per_epoch: cap on training steps per epoch (None: full epochs); for smoke and timing runs.
        channels_last: run in torch's channels-last-3d memory layout (same maths; on CPU oneDNN is ~2x
            faster with it for this model, mostly in the full-resolution transposed convolutions).
        device: where the model trains: "cpu", "cuda" (or "cuda:N"), or "auto" (CUDA when torch sees a
            device). Not a fixed field of a resumed run: a run may start on a GPU and go on on a CPU.
        inflation_m: radius of the inflated-occupancy target of a two-output decoder
            (``training.cvae.targets``).
        near_gain: voxel weights ``1 + near_gain * exp(-d / near_scale_m)`` by distance d (m) from the
            vehicle (0: the thesis's uniform weights).
        near_scale_m: length scale of the near weights, m.
        inflated_min_precision: precision floor of the inflated head's decision threshold, chosen on
            validation after training (``training.cvae.validation.choose_thresholds``; None: its F1-best).
    """

    model: CvaeConfig = field(
        default_factory=CvaeConfig, metadata=flag(name="--arch", parse=_architecture, metavar="ARCH")
    )
    epochs: int = 200
    batch_size: int = 64
    learning_rate: float = 1e-3
    beta: float = 1.0
    occupied_weight: float = OCCUPIED_WEIGHT
    free_weight: float = FREE_WEIGHT
    patience: int = 10
    min_delta: float = 0.0
    seed: int = 0
    threads: int | None = field(default=2, metadata=flag(parse=_threads))
    val_batch_size: int = 64
    object_recall: bool = True
    max_steps_per_epoch: int | None = field(default=None, metadata=flag(aliases=("--max-steps",)))
    channels_last: bool = True
    device: str = "cpu"
    inflation_m: float = INFLATION_M
    near_gain: float = 0.0
    near_scale_m: float = 1.5
    inflated_min_precision: float | None = None

    def __post_init__(self) -> None:
        """Refuses loss settings that would only fail inside the first training step."""
        if not (math.isfinite(self.inflation_m) and self.inflation_m >= 0.0):
            raise ValueError(f"inflation_m must be finite and >= 0, got {self.inflation_m}")
        if not (math.isfinite(self.near_gain) and self.near_gain >= 0.0):
            raise ValueError(f"near_gain must be finite and >= 0, got {self.near_gain}")
        if not (math.isfinite(self.near_scale_m) and self.near_scale_m > 0.0):
            raise ValueError(f"near_scale_m must be finite and > 0, got {self.near_scale_m}")

    def voxel_weight(self) -> torch.Tensor | None:
        """The per-voxel loss factor of this configuration (None when uniform)."""
        if self.near_gain == 0.0:
            return None
        return near_weights(self.model.grid_shape, self.near_gain, self.near_scale_m)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (stored in checkpoints and the contract)."""
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d


# Fields that must match when resuming (the others, e.g. epochs or patience, may change between sessions).
_RESUME_FIXED = (
    "model",
    "batch_size",
    "learning_rate",
    "beta",
    "occupied_weight",
    "free_weight",
    "seed",
    "inflation_m",
    "near_gain",
    "near_scale_m",
)

TRAIN_PRESETS: dict[str, TrainConfig] = {
    # A minute on 2 cores: a few hundred synthetic grids, three epochs.
    "small": TrainConfig(epochs=3, batch_size=32, patience=3),
    # The thesis setting: 100 000 training / 20 000 validation grids, run until the validation loss turns.
    "full": TrainConfig(epochs=200, batch_size=64, patience=10),
    # The collision-aware CVAE (training.pipeline "collision"): the folded architecture with the inflated
    # head and near weights; the folded step is cheap enough to run until the validation loss turns.
    "collision": TrainConfig(
        model=PRESETS["fold2d_collision"], epochs=40, patience=3, near_gain=2.0, inflated_min_precision=0.9
    ),
}
# Synthetic data sizes used when no data files are given.
SYNTHETIC_SIZES: dict[str, tuple[int, int]] = {
    "small": (256, 64),
    "full": (2000, 400),
    "collision": (2000, 400),
}
