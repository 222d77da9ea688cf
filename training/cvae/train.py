"""CVAE training: data protocol, synthetic grids, the training loop with checkpoints and resume, and the CLI.

Training (table 3.1, 3.6.2): Adam, learning rate 1e-3, weighted BCE 60/40 + beta * KL (beta 1.0 by default),
validation after every epoch, early stop when the validation loss has not improved for ``patience`` epochs
(the point where training and validation loss diverge); the model returned is the best-validation one.

Validation uses the posterior mean (no sampling): the validation loss is then a deterministic function of the
weights, so early stopping does not react to sampling noise. Its KL term is the same as with sampling; its
reconstruction term is that of the mean latent, the one the vehicle uses (thesis 3.5.1 step 3).

Determinism and resume: the weights are initialised from ``torch.manual_seed(seed)``; the shuffling order
and the reparameterisation noise of epoch ``e`` come from generators seeded with ``(seed, e)``, so an epoch
does not depend on how the run got there. After each epoch ``last.pt`` is written atomically (temporary file +
``os.replace``) with the model, the Adam state, the epoch counter, the best validation loss and weights, the
early-stopping counter, the history and the global torch RNG state; resuming from it continues exactly as
the uninterrupted run (same thread count assumed: float reductions depend on it).

Speed (architecture #4, batch 64, 2 threads, Xeon with AVX-512): forward + backward is ~0.44 GFLOP per grid
(~44 TFLOP per 100 000-grid epoch), two thirds of it in the two full-resolution transposed convolutions
(16 -> 8 and 8 -> 1 channels), which oneDNN runs far below peak at such small channel counts. Measured: 11.5
ms/grid with ``channels_last`` (29 ms/grid without) on an otherwise idle machine, i.e. ~19 minutes per
100 000-grid epoch; a 3-minute epoch on 2 cores would need ~250 GFLOP/s sustained and is out of reach for
this architecture in float32. ``main`` prints the measured ms/grid and the extrapolated epoch time. The
folded family (``training/cvae/folded.py``, presets ``fold2d*``) was designed around this cost; the two are
timed side by side by ``benchmarks/bench_cvae_train.py``.

Memory: ``main`` first calls ``training.heap.retain_freed_memory``. Without it glibc hands each step's
128 MiB activation tensors back to the kernel and faults them in again the next step; on the 2-core AMD EPYC
VM (AVX2) that made a step 17.4 ms/grid instead of 12.5 (x1.39) and the validation 7.7 ms/grid instead of 4.6
(x1.69), medians of 5 alternating child processes of ``benchmarks/bench_cvae_train.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from configflags import add_config_flags, config_from_args
from training.atomic import atomic_write
from training.console import line_buffered_stdout
from training.cvae.data import (
    ArrayDataset,
    ObservedMaskDataset,
    OccupancyDataset,
    batch_tensor,
    synthetic_grids,
)
from training.cvae.losses import cvae_loss
from training.cvae.model import Cvae, CvaeConfig
from training.cvae.targets import training_targets
from training.cvae.train_config import _RESUME_FIXED, SYNTHETIC_SIZES, TRAIN_PRESETS, TrainConfig
from training.cvae.validation import choose_thresholds, evaluate
from training.heap import retain_freed_memory

CHECKPOINT_FORMAT = 1
__all__ = [
    "SYNTHETIC_SIZES",
    "TRAIN_PRESETS",
    "ArrayDataset",
    "ObservedMaskDataset",
    "OccupancyDataset",
    "TrainConfig",
    "evaluate",
    "synthetic_grids",
]
LAST_CHECKPOINT = "last.pt"


# ----------------------------------------------------------------------------------------------------
# Records
# ----------------------------------------------------------------------------------------------------


@dataclass
class EpochRecord:
    """One epoch of history.

    Attributes:
        epoch: 1-based epoch number.
        train_loss: mean training loss over the epoch's steps.
        train_reconstruction: mean training reconstruction loss.
        train_kl: mean training KL.
        val: validation metrics.
        train_seconds: wall time of the training steps.
        val_seconds: wall time of the validation.
        samples: training grids seen this epoch.
    """

    epoch: int
    train_loss: float
    train_reconstruction: float
    train_kl: float
    val: dict[str, float]
    train_seconds: float
    val_seconds: float
    samples: int


@dataclass
class TrainResult:
    """The outcome of :func:`train`.

    Attributes:
        model: the model with the best validation weights, in eval mode.
        history: all epochs, including those of earlier sessions when resumed.
        best_epoch: epoch of the best validation loss.
        best_val: its validation metrics.
        stopped_early: the patience criterion ended training.
        config: the configuration used.
    """

    model: Cvae
    history: list[EpochRecord]
    best_epoch: int
    best_val: dict[str, float]
    stopped_early: bool
    config: TrainConfig

    def seconds_per_sample(self) -> float:
        """Mean training wall time per grid over the history."""
        secs = sum(r.train_seconds for r in self.history)
        samples = sum(r.samples for r in self.history)
        return secs / samples if samples else math.nan


# ----------------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------------


def save_checkpoint(path: str | os.PathLike[str], state: dict[str, Any]) -> None:
    """Writes a checkpoint atomically: a crash mid-write leaves the previous file intact.

    Args:
        path: destination.
        state: the checkpoint dictionary.
    """
    atomic_write(path, lambda f: torch.save(state, f))


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Reads a checkpoint (tensors and plain Python containers only: ``weights_only``).

    Raises:
        ValueError: an unknown checkpoint format.
    """
    state: dict[str, Any] = torch.load(Path(path), map_location="cpu", weights_only=True)
    if state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: checkpoint format {state.get('format')!r}, expected {CHECKPOINT_FORMAT}")
    return state


def load_model(path: str | os.PathLike[str], best: bool = True) -> Cvae:
    """Builds a model from a checkpoint's config and weights.

    Args:
        path: a checkpoint written by :func:`train`.
        best: load the best-validation weights (else the latest).

    Returns:
        The model, in eval mode.
    """
    state = load_checkpoint(path)
    model = Cvae(CvaeConfig.from_dict(state["train_config"]["model"]))
    model.load_state_dict(state["best_model"] if best else state["model"])
    return model.eval()


# ----------------------------------------------------------------------------------------------------
# Loop
# ----------------------------------------------------------------------------------------------------


def resolve_device(name: str) -> torch.device:
    """The torch device a ``TrainConfig.device`` names.

    Raises:
        ValueError: an unknown name, or CUDA asked for where torch sees no CUDA device.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise ValueError(f"unknown training device {name!r} (cpu, cuda, cuda:N or auto)") from exc
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"unsupported training device {name!r} (cpu, cuda, cuda:N or auto)")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
            raise ValueError(
                f"training device {name!r}: torch {torch.__version__} ({build}) sees no CUDA device"
            )
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"training device {name!r}: only {torch.cuda.device_count()} CUDA device(s)")
    return device


def _epoch_generators(
    seed: int, epoch: int, device: torch.device | None = None
) -> tuple[np.random.Generator, torch.Generator]:
    # (seed, epoch) -> independent streams: an epoch's randomness does not depend on the path to it.
    ss = np.random.SeedSequence([seed, epoch])
    shuffle_ss, noise_ss = ss.spawn(2)
    # The reparameterisation noise is drawn where the model runs (a CUDA generator for a CUDA model).
    noise = torch.Generator(device=device or "cpu").manual_seed(
        int(noise_ss.generate_state(1, dtype=np.uint64)[0] >> 1)
    )
    return np.random.default_rng(shuffle_ss), noise


def train_step(
    model: Cvae,
    optimizer: torch.optim.Optimizer,
    x: torch.Tensor,
    noise: torch.Generator,
    config: TrainConfig,
) -> npt.NDArray[np.float64]:
    """One optimizer step on a batch.

    Args:
        model: the CVAE, in training mode.
        optimizer: its optimizer.
        x: (N, 1, Z, Y, X) the batch, where the model is.
        noise: generator of the reparameterisation noise.
        config: the loss weights.

    Returns:
        The batch's per-grid (total, reconstruction, KL) loss.
    """
    out = model(x, sample=True, generator=noise)
    target = training_targets(x, model.config.outputs, config.inflation_m)
    loss = cvae_loss(
        out.logits,
        target,
        out.mean,
        out.log_var,
        config.beta,
        config.occupied_weight,
        config.free_weight,
        config.voxel_weight(),
    )
    optimizer.zero_grad(set_to_none=True)
    loss.total.backward()
    optimizer.step()
    return np.array([loss.total.item(), loss.reconstruction.item(), loss.kl.item()])


@dataclass
class _Progress:
    """Where a run stands after an epoch: what ``last.pt`` stores besides the model and optimizer states.

    Attributes:
        best_state: the best-validation weights (the initial ones before the first epoch).
        epoch: the last finished epoch (0: none).
        best_val: the best validation loss so far.
        best_epoch: its epoch.
        best_metrics: its validation metrics.
        bad_epochs: epochs since the last improvement (the early-stopping counter).
        history: every epoch so far, earlier sessions included.
    """

    best_state: dict[str, torch.Tensor]
    epoch: int = 0
    best_val: float = math.inf
    best_epoch: int = 0
    best_metrics: dict[str, float] = field(default_factory=dict)
    bad_epochs: int = 0
    history: list[EpochRecord] = field(default_factory=list)

    def record(self, record: EpochRecord, model: Cvae, min_delta: float) -> None:
        """Adds a finished epoch: keeps its weights when its validation loss beats the best by ``min_delta``."""
        self.epoch = record.epoch
        self.history.append(record)
        val = record.val
        if val["loss"] < self.best_val - min_delta:
            self.best_val, self.best_epoch, self.bad_epochs = val["loss"], record.epoch, 0
            self.best_metrics = dict(val)
            self.best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            self.bad_epochs += 1

    def checkpoint(
        self, config: TrainConfig, model: Cvae, optimizer: torch.optim.Optimizer
    ) -> dict[str, Any]:
        """The ``last.pt`` dictionary (format :data:`CHECKPOINT_FORMAT`)."""
        return {
            "format": CHECKPOINT_FORMAT,
            "epoch": self.epoch,
            "train_config": config.to_dict(),
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "best_val_loss": self.best_val,
            "best_epoch": self.best_epoch,
            "best_metrics": self.best_metrics,
            "best_model": self.best_state,
            "bad_epochs": self.bad_epochs,
            "history": [asdict(r) for r in self.history],
        }


def _resume(
    ckpt_path: Path,
    config: TrainConfig,
    model: Cvae,
    optimizer: torch.optim.Optimizer,
    log: Callable[[str], None] | None,
) -> _Progress:
    """Loads ``last.pt`` into the model, the optimizer and the global torch RNG; returns its progress.

    Raises:
        ValueError: the checkpoint's configuration differs in a field of ``_RESUME_FIXED``, or an unknown
            checkpoint format.
    """
    state = load_checkpoint(ckpt_path)
    # A checkpoint written before a field existed has that field's default (what it trained with).
    saved = {**TrainConfig().to_dict(), **state["train_config"]}
    saved["model"] = CvaeConfig.from_dict(saved["model"]).to_dict()
    now = config.to_dict()
    diffs = [k for k in _RESUME_FIXED if saved[k] != now[k]]
    if diffs:
        raise ValueError(
            f"{ckpt_path}: cannot resume, configuration differs in "
            + ", ".join(f"{k} (checkpoint {saved[k]!r}, now {now[k]!r})" for k in diffs)
        )
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    torch.set_rng_state(state["torch_rng"])
    progress = _Progress(
        best_state=state["best_model"],
        epoch=int(state["epoch"]),
        best_val=float(state["best_val_loss"]),
        best_epoch=int(state["best_epoch"]),
        best_metrics=dict(state["best_metrics"]),
        bad_epochs=int(state["bad_epochs"]),
        history=[EpochRecord(**r) for r in state["history"]],
    )
    if log:
        log(
            f"resumed from {ckpt_path} after epoch {progress.epoch} "
            f"(best {progress.best_val:.3f} @ {progress.best_epoch})"
        )
    return progress


def _new_model(config: TrainConfig, device: torch.device) -> tuple[Cvae, bool]:
    """The seeded initial model on ``device``, and whether it runs channels-last."""
    torch.manual_seed(config.seed)
    # Initialised on the CPU (the same weights for a seed on any device), then moved.
    model = Cvae(config.model).to(device)
    channels_last = config.channels_last and config.model.kind == "conv3d"
    if channels_last:
        # Module.to accepts memory_format at runtime; torch's type stubs do not list it.
        model = model.to(memory_format=torch.channels_last_3d)  # type: ignore[call-overload]
    return model, channels_last


def _run_epoch(
    epoch: int,
    model: Cvae,
    optimizer: torch.optim.Optimizer,
    train_data: OccupancyDataset,
    val_data: OccupancyDataset,
    config: TrainConfig,
    channels_last: bool,
    device: torch.device,
) -> EpochRecord:
    """Trains one epoch (its shuffle and noise seeded by ``(seed, epoch)``), then validates."""
    shuffle, noise = _epoch_generators(config.seed, epoch, device)
    order = shuffle.permutation(len(train_data))
    steps = math.ceil(len(train_data) / config.batch_size)
    if config.max_steps_per_epoch is not None:
        steps = min(steps, config.max_steps_per_epoch)
    model.train()
    sums = np.zeros(3)
    seen = 0
    t0 = time.perf_counter()
    for step in range(steps):
        index = order[step * config.batch_size : (step + 1) * config.batch_size]
        x = batch_tensor(train_data, index, channels_last, device)
        sums += len(index) * train_step(model, optimizer, x, noise, config)
        seen += len(index)
    train_seconds = time.perf_counter() - t0
    t1 = time.perf_counter()
    val = evaluate(
        model,
        val_data,
        batch_size=config.val_batch_size,
        beta=config.beta,
        occupied_weight=config.occupied_weight,
        free_weight=config.free_weight,
        object_recall=config.object_recall,
        inflation_m=config.inflation_m,
        voxel_weight=config.voxel_weight(),
        channels_last=channels_last,
        device=device,
    )
    return EpochRecord(
        epoch=epoch,
        train_loss=float(sums[0] / seen),
        train_reconstruction=float(sums[1] / seen),
        train_kl=float(sums[2] / seen),
        val=val,
        train_seconds=train_seconds,
        val_seconds=time.perf_counter() - t1,
        samples=seen,
    )


def train(
    config: TrainConfig,
    train_data: OccupancyDataset,
    val_data: OccupancyDataset,
    out_dir: str | os.PathLike[str] | None = None,
    *,
    resume: bool = True,
    log: Callable[[str], None] | None = print,
) -> TrainResult:
    """Trains a CVAE, validating and checkpointing after every epoch.

    Args:
        config: hyper-parameters.
        train_data: training grids.
        val_data: validation grids.
        out_dir: where ``last.pt`` goes (None: no checkpoints, no resume).
        resume: continue from ``out_dir/last.pt`` if it exists.
        log: called with one line per epoch (None: silent).

    Returns:
        The best model (on the CPU, whatever it trained on) and the history.

    Raises:
        ValueError: empty data, an unusable device, or a checkpoint whose configuration differs in a fixed
            field.
    """
    if len(train_data) == 0 or len(val_data) == 0:
        raise ValueError("training and validation data must not be empty")
    device = resolve_device(config.device)
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    model, channels_last = _new_model(config, device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    progress = _Progress(best_state={k: v.clone() for k, v in model.state_dict().items()})
    ckpt_path = None if out_dir is None else Path(out_dir) / LAST_CHECKPOINT

    if ckpt_path is not None:
        _remove_stale_temporaries(ckpt_path, log)
    if resume and ckpt_path is not None and ckpt_path.is_file():
        progress = _resume(ckpt_path, config, model, optimizer, log)

    stopped_early = progress.bad_epochs >= config.patience
    for epoch in range(progress.epoch + 1, config.epochs + 1):
        if stopped_early:
            break
        record = _run_epoch(epoch, model, optimizer, train_data, val_data, config, channels_last, device)
        progress.record(record, model, config.min_delta)
        stopped_early = progress.bad_epochs >= config.patience
        if ckpt_path is not None:
            save_checkpoint(ckpt_path, progress.checkpoint(config, model, optimizer))
        if log:
            log(_epoch_line(record, stopped_early))

    model.load_state_dict(progress.best_state)
    model = model.to("cpu").eval()
    return TrainResult(
        model, progress.history, progress.best_epoch, progress.best_metrics, stopped_early, config
    )


def _remove_stale_temporaries(ckpt_path: Path, log: Callable[[str], None] | None) -> None:
    """Removes the temporaries of interrupted checkpoint writes beside ``ckpt_path``.

    A process killed inside :func:`save_checkpoint` leaves its temporary next to last.pt (the rename never
    happened, so last.pt is still the previous epoch's, complete); nothing ever reads it.
    """
    if not ckpt_path.parent.is_dir():
        return
    for stale in ckpt_path.parent.glob(f".{LAST_CHECKPOINT}.*.tmp"):
        stale.unlink(missing_ok=True)
        if log:
            log(f"removed the temporary {stale.name} of an interrupted checkpoint write")


def _epoch_line(record: EpochRecord, stopped_early: bool) -> str:
    """The one log line of an epoch."""
    val = record.val
    return (
        f"epoch {record.epoch:3d}  train {record.train_loss:9.3f} (rec {record.train_reconstruction:9.3f} "
        f"kl {record.train_kl:7.3f})  val {val['loss']:9.3f} (rec {val['reconstruction']:9.3f} "
        f"kl {val['kl']:7.3f})  P {val['precision']:.4f} R {val['recall']:.4f} F1 {val['f1']:.4f} "
        f"objR {val['object_recall']:.3f} {_class_recalls(val)} {record.train_seconds:6.1f} s train "
        f"({1e3 * record.train_seconds / record.samples:.1f} ms/grid) {record.val_seconds:5.1f} s val"
        + ("  [early stop]" if stopped_early else "")
    )


def final_validation(result: TrainResult, val_data: OccupancyDataset) -> dict[str, float]:
    """The best model's validation metrics at the decision thresholds chosen on the same validation set.

    The thresholds are those of :func:`training.cvae.validation.choose_thresholds` (the raw head's F1-best;
    the inflated head's under ``config.inflated_min_precision``); the test set is never used to choose
    anything.
    """
    config = result.config
    thresholds = choose_thresholds(
        result.model,
        val_data,
        inflation_m=config.inflation_m,
        inflated_min_precision=config.inflated_min_precision,
    )
    return evaluate(
        result.model,
        val_data,
        batch_size=config.val_batch_size,
        beta=config.beta,
        occupied_weight=config.occupied_weight,
        free_weight=config.free_weight,
        object_recall=config.object_recall,
        threshold=thresholds["threshold"],
        inflated_threshold=thresholds.get("inflated_threshold", 0.5),
        inflation_m=config.inflation_m,
        voxel_weight=config.voxel_weight(),
    )


def _class_recalls(val: dict[str, float]) -> str:
    """The per-class object recalls of a validation, for the epoch's log line (empty without labels)."""
    parts = []
    for prefix, label in (("", "raw"), ("collision_", "inflated")):
        key = f"{prefix}object_recall_objects"
        if key in val and not math.isnan(val[key]):
            parts.append(
                f"{label} obj {val[key]:.3f} (thin {val.get(prefix + 'object_recall_thin', math.nan):.3f})"
            )
    if "inflated_f1" in val:
        parts.append(f"inflated F1 {val['inflated_f1']:.4f}")
    return " ".join(parts)


# ----------------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------------


def _load_array(path: str) -> OccupancyDataset:
    # Memory-mapped: a 100 000-grid set is 6.5 GB as uint8 and need not fit in memory.
    arr = np.load(path, mmap_mode="r")
    if arr.dtype != np.uint8 or arr.ndim != 4:
        raise SystemExit(f"{path}: expected a uint8 (N, Z, Y, X) array, got {arr.dtype} {arr.shape}")
    return ArrayDataset(arr)


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface of ``latentpilot-train-cvae``.

    The training settings' flags come from :class:`TrainConfig` (``configflags``); a flag given replaces the
    preset's value, the others keep it.
    """
    p = argparse.ArgumentParser(
        prog="latentpilot-train-cvae",
        description="Train the occupancy CVAE (thesis 3.5), then optionally export encoder/decoder ONNX. "
        "Training settings not given keep the --preset's values (the defaults shown are the small preset's).",
    )
    p.add_argument(
        "--preset",
        choices=sorted(TRAIN_PRESETS),
        default="small",
        help="run preset: small (a minute on 2 cores), full (the thesis setting), collision (the folded "
        "two-head CVAE) (default: small)",
    )
    p.add_argument("--train", help="training grids, .npy uint8 (N, 16, 64, 64) (memory-mapped)")
    p.add_argument("--val", help="validation grids, .npy uint8 (N, 16, 64, 64)")
    p.add_argument(
        "--dataset",
        help="a generated dataset directory (latentpilot-gen-dataset): its train and val splits, memory-mapped "
        "(instead of --train/--val)",
    )
    p.add_argument(
        "--synthetic-train",
        type=int,
        help="synthetic training grids when --train is not given (default: the preset's; small 256, full and "
        "collision 2000)",
    )
    p.add_argument(
        "--synthetic-val",
        type=int,
        help="synthetic validation grids when --val is not given (default: the preset's; small 64, full and "
        "collision 400)",
    )
    p.add_argument(
        "--out", default="runs/cvae", help="output directory (checkpoints, ONNX, plots) (default: runs/cvae)"
    )
    add_config_flags(p, TrainConfig, defaults=TRAIN_PRESETS["small"])
    p.add_argument("--no-resume", action="store_true", help="ignore an existing last.pt")
    p.add_argument("--export", action="store_true", help="write encoder.onnx and decoder.onnx")
    p.add_argument(
        "--plots", type=int, default=0, help="reconstruction PNGs of this many validation grids (default: 0)"
    )
    return p


def _datasets(
    args: argparse.Namespace, synthetic_sizes: tuple[int, int], seed: int
) -> tuple[OccupancyDataset, OccupancyDataset, dict[str, Any]]:
    """The training and validation grids the command line names, and their description for summary.json."""
    n_train, n_val = synthetic_sizes
    description: dict[str, Any] = {}
    train_data: OccupancyDataset
    val_data: OccupancyDataset
    if args.dataset:
        # Shards written by training.dataset (latentpilot-gen-dataset), checksums verified at open.
        from training.dataset.store import ShardedOccupancyDataset

        train_data = ShardedOccupancyDataset(args.dataset, "train")
        description["train"] = {"dataset": args.dataset, "grids": len(train_data)}
    elif args.train:
        train_data = _load_array(args.train)
        description["train"] = {"path": args.train, "grids": len(train_data)}
    else:
        n = args.synthetic_train or n_train
        train_data = ArrayDataset(*synthetic_grids(n, seed=1_000_000 + seed))
        description["train"] = {"synthetic": n, "seed": 1_000_000 + seed}
    if args.dataset:
        val_data = ShardedOccupancyDataset(args.dataset, "val")
        description["val"] = {"dataset": args.dataset, "grids": len(val_data)}
    elif args.val:
        val_data = _load_array(args.val)
        description["val"] = {"path": args.val, "grids": len(val_data)}
    else:
        n = args.synthetic_val or n_val
        # Disjoint seed range from the training grids (DESIGN.md: seeds split train/validation/test).
        val_data = ArrayDataset(*synthetic_grids(n, seed=2_000_000 + seed))
        description["val"] = {"synthetic": n, "seed": 2_000_000 + seed}
    return train_data, val_data, description


def _write_plots(result: TrainResult, val_data: OccupancyDataset, count: int, out: Path) -> None:
    """Reconstruction PNGs of the first ``count`` validation grids and the loss history plot."""
    from training.cvae.plots import plot_history, plot_reconstructions

    k = min(count, len(val_data))
    grids = val_data[np.arange(k, dtype=np.intp)]
    recon = result.model.reconstruct(torch.from_numpy(np.ascontiguousarray(grids)).unsqueeze(1))
    paths = plot_reconstructions(grids, recon[:, 0].numpy(), out / "reconstructions")
    paths.append(plot_history(result.history, out / "history.png"))
    print("plots: " + ", ".join(str(p) for p in paths))


def _export(result: TrainResult, final: dict[str, float], description: dict[str, Any], out: Path) -> None:
    """encoder.onnx and decoder.onnx with their contract (the final validation metrics, the data)."""
    from training.cvae.export import export_decoder, export_encoder, make_contract

    config = result.config
    training_info = {"cvae": config.to_dict(), "data": description, "best_epoch": result.best_epoch}
    metrics = {k: v for k, v in final.items() if k != "samples"}
    enc = make_contract("encoder", config.model, training=training_info, metrics=metrics)
    export_encoder(result.model, out / "encoder.onnx", enc)
    export_decoder(result.model, out / "decoder.onnx", replace(enc, role="decoder"))
    print(f"exported {out / 'encoder.onnx'} and {out / 'decoder.onnx'}")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``latentpilot-train-cvae``.

    Args:
        argv: arguments (None: ``sys.argv[1:]``).

    Returns:
        The exit status.
    """
    line_buffered_stdout()
    retain_freed_memory()
    parser = build_parser()
    args = parser.parse_args(argv)
    config = config_from_args(parser, args, base=TRAIN_PRESETS[args.preset])
    train_data, val_data, description = _datasets(args, SYNTHETIC_SIZES[args.preset], config.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        device = resolve_device(config.device)
    except ValueError as exc:
        raise SystemExit(f"latentpilot-train-cvae: {exc}") from exc
    print(
        f"training {config.model.name} on {len(train_data)} grids, validating on {len(val_data)}, "
        f"on {device}, threads {torch.get_num_threads() if config.threads is None else config.threads}",
        flush=True,
    )
    try:
        result = train(config, train_data, val_data, out, resume=not args.no_resume)
    except ValueError as exc:  # a checkpoint of another configuration, empty data
        raise SystemExit(f"latentpilot-train-cvae: {exc}") from exc
    final = final_validation(result, val_data)
    per_grid = result.seconds_per_sample()
    summary = {
        "arch": config.model.name,
        "best_epoch": result.best_epoch,
        "best_val": result.best_val,
        "final_val": final,
        "stopped_early": result.stopped_early,
        "train_seconds_per_grid": per_grid,
        "extrapolated_seconds_per_100k_epoch": per_grid * 100_000,
        "data": description,
    }
    # Atomic like the checkpoint: a kill here must not leave a torn summary next to a finished run.
    atomic_write(out / "summary.json", lambda f: f.write(json.dumps(summary, indent=2).encode()))
    print(
        f"best epoch {result.best_epoch}: val loss {result.best_val.get('loss', math.nan):.3f}, "
        f"F1 {result.best_val.get('f1', math.nan):.4f}; {1e3 * per_grid:.2f} ms/grid training -> "
        f"{per_grid * 100_000:.0f} s per 100 000-grid epoch (extrapolated)",
        flush=True,
    )
    if args.plots > 0:
        _write_plots(result, val_data, args.plots, out)
    if args.export:
        _export(result, final, description, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
