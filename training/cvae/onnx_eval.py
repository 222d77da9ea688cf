"""Validation metrics of an exported encoder/decoder pair: the same figures as training's, from the ONNX files.

Any shipped or candidate pair is measured on any dataset with exactly the code that scores a training run
(``training.cvae.validation``): this is how the thesis-#4 row of a comparison is measured on a new validation
set without its checkpoint. The encoder's graph outputs only the posterior mean, so the KL and the losses are
not available (left out); every voxel and object figure is. Decision thresholds are chosen on the dataset's
validation split (also when the test split is reported), unless given.

Usage::

    python -m training.cvae.onnx_eval --encoder onboard/models/encoder.onnx --decoder onboard/models/decoder.onnx \
        --dataset DIR [--split val] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import onnxruntime as ort
import torch
from torch import nn

from configflags import add_config_flags, config_from_args, flag
from onboard.contract import read_contract
from training.cvae.model import CvaeConfig, CvaeOutput
from training.cvae.targets import INFLATION_M
from training.cvae.validation import choose_thresholds, evaluate


class OnnxCvae(nn.Module):
    """An exported pair behind the :class:`training.cvae.model.Cvae` interface that validation uses.

    Args:
        encoder: encoder.onnx.
        decoder: decoder.onnx.
        threads: onnxruntime intra-op threads.
    """

    def __init__(self, encoder: str | Path, decoder: str | Path, threads: int = 2) -> None:
        super().__init__()
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        self._enc = ort.InferenceSession(str(encoder), options)
        self._dec = ort.InferenceSession(str(decoder), options)
        training = read_contract(str(encoder)).training
        self.config = CvaeConfig.from_dict(training["architecture"])
        # The inflated head is scored against the target it was trained on.
        self.inflation_m = float(training.get("cvae", {}).get("inflation_m", INFLATION_M))

    def forward(self, x: torch.Tensor, sample: bool = False) -> CvaeOutput:
        """Posterior mean and decoder probabilities as logits; log-variance NaN (not exported)."""
        del sample  # the exported encoder has only the mean
        feed = {self._enc.get_inputs()[0].name: x.to(torch.float32).contiguous().numpy()}
        mean = self._enc.run(None, feed)[0]
        outs = self._dec.run(None, {self._dec.get_inputs()[0].name: mean})
        prob = np.clip(np.concatenate(outs[: self.config.outputs], axis=1).astype(np.float64), 1e-9, 1 - 1e-9)
        logits = torch.from_numpy(np.log(prob) - np.log1p(-prob)).to(torch.float32)
        z = torch.from_numpy(mean)
        return CvaeOutput(logits, z, torch.full_like(z, math.nan), z)


@dataclass(frozen=True)
class OnnxEvalConfig:
    """How an exported pair is scored.

    Attributes:
        split: the dataset split reported (thresholds are chosen on val whatever it is).
        threshold: the raw head's decision threshold, probability (None: chosen on the validation split).
        inflated_threshold: the inflated head's decision threshold, probability (None: chosen on the
            validation split).
        inflated_min_precision: choose the inflated head's threshold as the lowest whose precision reaches
            this (None: its F1-best).
        threads: onnxruntime and torch intra-op threads.
        latency_grids: also time the encoder on this many validation grids, batch 1, one onnxruntime thread,
            as onboard (0: no timing).
    """

    split: Literal["train", "val", "test"] = "val"
    threshold: float | None = None
    inflated_threshold: float | None = None
    inflated_min_precision: float | None = None
    threads: int = 2
    latency_grids: int = field(default=0, metadata=flag(aliases=("--latency",)))


def build_parser() -> argparse.ArgumentParser:
    """The command line (the scoring settings' flags come from :class:`OnnxEvalConfig`)."""
    p = argparse.ArgumentParser(
        prog="python -m training.cvae.onnx_eval", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--encoder", required=True, help="encoder.onnx")
    p.add_argument("--decoder", required=True, help="decoder.onnx")
    p.add_argument("--dataset", required=True, help="a generated dataset directory (latentpilot-gen-dataset)")
    add_config_flags(p, OnnxEvalConfig)
    p.add_argument("--json", help="write the metrics here (default: stdout only)")
    return p


def encoder_latency_ms(encoder: str | Path, grids: np.ndarray, warmup: int = 20) -> dict[str, float]:
    """Encoder wall time per grid, batch 1, one onnxruntime thread: p50, p99 and max over ``grids``.

    The onboard runtime's ``EncoderSession`` is used, so the figure includes its uint8 -> float32 input copy.
    """
    import time

    from onboard.policy import load_encoder

    session = load_encoder(encoder, threads=1)
    for grid in grids[:warmup]:
        session.encode(grid)
    times = []
    for grid in grids:
        t0 = time.perf_counter()
        session.encode(grid)
        times.append(time.perf_counter() - t0)
    ms = 1e3 * np.asarray(times)
    return {
        "encoder_ms_p50": float(np.percentile(ms, 50)),
        "encoder_ms_p99": float(np.percentile(ms, 99)),
        "encoder_ms_max": float(ms.max()),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    from training.dataset.store import ShardedOccupancyDataset

    parser = build_parser()
    args = parser.parse_args(argv)
    config = config_from_args(parser, args, base=OnnxEvalConfig())
    torch.set_num_threads(config.threads)
    try:
        model = OnnxCvae(args.encoder, args.decoder, config.threads)
        data = ShardedOccupancyDataset(args.dataset, config.split)
    except (OSError, ValueError, KeyError) as exc:
        raise SystemExit(f"onnx_eval: {exc}") from exc
    # Thresholds are chosen on the validation split, never on the split being reported (the test set).
    need_choice = config.threshold is None or (
        model.config.outputs == 2 and config.inflated_threshold is None
    )
    chosen: dict[str, float] = {}
    if need_choice:
        choice_data = data if config.split == "val" else ShardedOccupancyDataset(args.dataset, "val")
        chosen = choose_thresholds(
            model,  # type: ignore[arg-type]
            choice_data,
            inflation_m=model.inflation_m,
            inflated_min_precision=config.inflated_min_precision,
        )
    threshold = config.threshold if config.threshold is not None else chosen["threshold"]
    inflated = (
        config.inflated_threshold
        if config.inflated_threshold is not None
        else chosen.get("inflated_threshold", 0.5)
    )
    metrics = evaluate(
        model,  # type: ignore[arg-type]
        data,
        threshold=threshold,
        inflated_threshold=inflated,
        inflation_m=model.inflation_m,
    )
    # Without the encoder's log-variance and the training weights, no loss figure is comparable with training's.
    for key in ("loss", "reconstruction", "kl"):
        metrics.pop(key, None)
    metrics.update({f"chosen_{k}": v for k, v in chosen.items()})
    if config.latency_grids > 0:
        index = np.linspace(0, len(data) - 1, min(config.latency_grids, len(data))).astype(np.intp)
        metrics.update(encoder_latency_ms(args.encoder, data[np.unique(index)]))
    text = json.dumps(metrics, indent=1, sort_keys=True)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
