"""One command from nothing to deployable perception models: generate -> train the CVAE -> export + model card.

Stages, each resumable (rerunning the same command skips what is finished and continues what is not):

1. ``data``: ``training.dataset.generate_dataset`` into ``OUT/data`` (verified shards are kept, missing or
   corrupted ones regenerated).
2. ``train``: ``training.cvae.train.train`` on the memory-mapped shards, checkpoints in ``OUT/cvae`` (an
   interrupted run continues from ``last.pt``; a finished one returns at once).
3. ``export``: ``encoder.onnx`` and ``decoder.onnx`` with the model contract (``training.cvae.export``),
   reconstruction PNGs of validation samples, the loss history plot, ``metrics.json`` and ``MODEL_CARD.md`` in
   ``OUT/model``. Skipped when its outputs exist and were made from the current checkpoint.

``OUT/pipeline_state.json`` records each finished stage with its wall time (the card reports the time of the
run that did the work, not of the rerun that skipped it).

Usage::

    latentpilot-train-pipeline --preset small --out runs/pipeline-small          # minutes on 2 cores
    latentpilot-train-pipeline --preset full --out runs/pipeline-full             # the shipped model
    latentpilot-train-pipeline --preset full --out runs/full --ray-address auto   # data generation on Ray
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import shlex
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from configflags import add_config_flags, config_from_args, config_overrides, flag
from training.console import line_buffered_stdout
from training.dataset.runner import (
    DATASET_PRESETS,
    DatasetPreset,
    GenerationReport,
    add_generation_arguments,
    dataset_preset_from_args,
    generate_dataset,
)
from training.dataset.store import Manifest, ShardedOccupancyDataset, sha256_file, write_atomic
from training.heap import retain_freed_memory

if TYPE_CHECKING:
    from training.cvae.train import TrainConfig, TrainResult

STATE_FILE = "pipeline_state.json"


@dataclass(frozen=True)
class PipelinePreset:
    """Data, training and reporting sizes of one pipeline run.

    Attributes:
        data: dataset preset.
        train_preset: key of ``training.cvae.train.TRAIN_PRESETS``.
        plots: validation samples drawn as reconstruction PNGs.
        arch: the architecture, a key of ``training.cvae.model.PRESETS``: arch1..arch12 (table 3.2), fold2d,
            fold2d_collision, fold2d_collision_z100 (the collision preset's is fold2d_collision).
    """

    data: DatasetPreset = field(metadata=flag(skip=True))
    train_preset: str = field(metadata=flag(skip=True))
    plots: int
    arch: str = "arch4"


PIPELINE_PRESETS: dict[str, PipelinePreset] = {
    "small": PipelinePreset(DATASET_PRESETS["small"], "small", plots=4),
    "full": PipelinePreset(DATASET_PRESETS["full"], "full", plots=8),
    # The collision-aware CVAE: the folded architecture with the inflated head on the mixed worlds.
    "collision": PipelinePreset(DATASET_PRESETS["collision"], "collision", plots=8, arch="fold2d_collision"),
}


@dataclass
class PipelineResult:
    """Where everything went and what was reached.

    Attributes:
        out_dir: the run directory.
        encoder: encoder.onnx.
        decoder: decoder.onnx.
        model_card: MODEL_CARD.md.
        metrics: validation metrics of the exported model (best epoch).
        stages_run: stages that did work in this invocation (the others were skipped as finished).
        plots: PNGs written.
    """

    out_dir: Path
    encoder: Path
    decoder: Path
    model_card: Path
    metrics: dict[str, float]
    stages_run: list[str] = field(default_factory=list)
    plots: list[Path] = field(default_factory=list)


def _load_state(out: Path) -> dict[str, Any]:
    try:
        state: dict[str, Any] = json.loads((out / STATE_FILE).read_text())
        return state
    except FileNotFoundError:
        return {"stages": {}}


def _save_state(out: Path, state: dict[str, Any]) -> None:
    write_atomic(out / STATE_FILE, (json.dumps(state, indent=1) + "\n").encode())


def run_pipeline(
    out_dir: str | os.PathLike[str],
    preset: str | PipelinePreset = "small",
    *,
    data: DatasetPreset | None = None,
    train_overrides: Mapping[str, Any] | None = None,
    arch: str | None = None,
    plots: int | None = None,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: bool = True,
    command: str | None = None,
    log: Callable[[str], None] | None = print,
) -> PipelineResult:
    """Runs (or resumes) generate -> train -> export.

    Args:
        out_dir: run directory (created).
        preset: a key of :data:`PIPELINE_PRESETS` or a preset.
        data: dataset preset overriding the pipeline preset's.
        train_overrides: ``TrainConfig`` fields to override (e.g. ``{"epochs": 1}``).
        arch: architecture (``training.cvae.model.PRESETS``; None: the preset's).
        plots: reconstruction PNGs (None: the preset's).
        workers: generation workers (None: all cores).
        ray_address: generate on Ray (see ``generate_dataset``).
        progress: progress bars.
        command: the command line recorded in the model card (default: ``sys.argv``).
        log: one-line messages (None: silent).

    Returns:
        The exported files and metrics.
    """
    from training.cvae.model import CvaeConfig
    from training.cvae.train import LAST_CHECKPOINT, TRAIN_PRESETS, resolve_device

    p = PIPELINE_PRESETS[preset] if isinstance(preset, str) else preset
    # Refused before the data stage, which takes minutes to hours: not after it.
    resolve_device(dict(train_overrides or {}).get("device", TRAIN_PRESETS[p.train_preset].device))
    model_config = CvaeConfig.preset(arch or p.arch)  # KeyError naming the known ones
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data_dir, cvae_dir, model_dir = out / "data", out / "cvae", out / "model"
    state = _load_state(out)
    stages: dict[str, Any] = state.setdefault("stages", {})
    state["command"] = command if command is not None else shlex.join(sys.argv)
    stages_run: list[str] = []

    if _data_stage(data_dir, data or p.data, stages, workers, ray_address, progress, log):
        stages_run.append("data")
    _save_state(out, state)
    manifest = Manifest.load(data_dir)
    train_data = ShardedOccupancyDataset(data_dir, "train")
    val_data = ShardedOccupancyDataset(data_dir, "val")

    config = replace(TRAIN_PRESETS[p.train_preset], model=model_config, **dict(train_overrides or {}))
    result, trained = _train_stage(config, train_data, val_data, cvae_dir, stages, log)
    if trained:
        stages_run.append("train")
    _save_state(out, state)

    exported = _Export(result, val_data, manifest, data_dir, model_dir, p.plots if plots is None else plots)
    metrics, plot_paths, did_export = _export_stage(exported, state, cvae_dir / LAST_CHECKPOINT, log)
    if did_export:
        stages_run.append("export")
    _save_state(out, state)
    return PipelineResult(
        out, exported.encoder, exported.decoder, exported.card, metrics, stages_run, plot_paths
    )


def _data_stage(
    data_dir: Path,
    data_preset: DatasetPreset,
    stages: dict[str, Any],
    workers: int | None,
    ray_address: str | None,
    progress: bool,
    log: Callable[[str], None] | None,
) -> bool:
    """Stage 1: generates (or completes) the dataset; records it in ``stages``; returns whether it did work."""
    t0 = time.perf_counter()
    report: GenerationReport = generate_dataset(
        data_dir,
        data_preset.generation,
        data_preset.shards,
        workers=workers,
        ray_address=ray_address,
        progress=progress,
        log=log,
    )
    if report.generated or "data" not in stages:
        stages["data"] = {
            "seconds": time.perf_counter() - t0,
            "generation": {k: v for k, v in report.to_dict().items() if k != "root"},
        }
        return True
    return False


def _train_stage(
    config: TrainConfig,
    train_data: ShardedOccupancyDataset,
    val_data: ShardedOccupancyDataset,
    cvae_dir: Path,
    stages: dict[str, Any],
    log: Callable[[str], None] | None,
) -> tuple[TrainResult, bool]:
    """Stage 2: trains (or resumes, or returns the finished run); records it; returns it and whether it ran.

    The recorded time adds this session's to the earlier sessions' of the same run, so that the card
    reports the time the training took, not the time of the session that finished it.
    """
    from training.cvae.train import train

    t1 = time.perf_counter()
    epochs_before = len(stages.get("train", {}).get("history_epochs", [])) if "train" in stages else 0
    result = train(config, train_data, val_data, cvae_dir, resume=True, log=log)
    if len(result.history) != epochs_before or "train" not in stages:
        prior = stages.get("train", {}).get("seconds", 0.0) if epochs_before else 0.0
        stages["train"] = {
            "seconds": prior + time.perf_counter() - t1,
            "history_epochs": [r.epoch for r in result.history],
            "config": config.to_dict(),
        }
        return result, True
    return result, False


@dataclass
class _Export:
    """What the export stage reads, and where it writes.

    Attributes:
        result: the trained CVAE.
        val_data: the validation split (final metrics and the reconstruction plots).
        manifest: the dataset's manifest (recorded in the contract and the card).
        data_dir: the dataset directory.
        model_dir: where the models, plots, metrics and card go.
        n_plots: reconstruction PNGs to draw.
    """

    result: TrainResult
    val_data: ShardedOccupancyDataset
    manifest: Manifest
    data_dir: Path
    model_dir: Path
    n_plots: int

    @property
    def encoder(self) -> Path:
        """encoder.onnx."""
        return self.model_dir / "encoder.onnx"

    @property
    def decoder(self) -> Path:
        """decoder.onnx."""
        return self.model_dir / "decoder.onnx"

    @property
    def card(self) -> Path:
        """MODEL_CARD.md."""
        return self.model_dir / "MODEL_CARD.md"


def _export_stage(
    ex: _Export, state: dict[str, Any], checkpoint: Path, log: Callable[[str], None] | None
) -> tuple[dict[str, float], list[Path], bool]:
    """Stage 3: the ONNX models, plots, metrics and card, unless they were made from ``checkpoint`` as it is.

    Returns:
        The exported model's validation metrics, the plots, and whether the stage did work.
    """
    from training.cvae.export import code_revision, export_decoder, export_encoder, make_contract
    from training.cvae.model import count_parameters
    from training.cvae.train import final_validation

    ckpt_sha = sha256_file(checkpoint)
    say = log or (lambda _msg: None)
    stages: dict[str, Any] = state["stages"]
    result = ex.result
    done = stages.get("export", {})
    if done.get("checkpoint_sha256") == ckpt_sha and all(
        f.is_file() for f in (ex.encoder, ex.decoder, ex.card)
    ):
        say(f"export: {ex.model_dir} is up to date with {checkpoint}; skipped")
        return dict(done.get("metrics", result.best_val)), [Path(s) for s in done.get("plots", [])], False
    t2 = time.perf_counter()
    config = result.config
    # The headline figures at the decision thresholds chosen on the validation set.
    metrics = {k: float(v) for k, v in final_validation(result, ex.val_data).items()}
    revision = code_revision()
    training_info = {
        "cvae": config.to_dict(),
        "data": _data_info(ex.manifest, ex.data_dir),
        "best_epoch": result.best_epoch,
    }
    headline = {k: v for k, v in metrics.items() if k != "samples"}
    contract = make_contract(
        "encoder", config.model, training=training_info, metrics=headline, revision=revision
    )
    export_encoder(result.model, ex.encoder, contract)
    export_decoder(result.model, ex.decoder, replace(contract, role="decoder"))
    plot_paths = _plots(result, ex.val_data, ex.n_plots, ex.model_dir)
    stages["export"] = {
        "seconds": time.perf_counter() - t2,
        "checkpoint_sha256": ckpt_sha,
        "plots": [str(x) for x in plot_paths],
        "metrics": metrics,
    }
    metrics_doc = {
        "validation": metrics,
        "best_epoch": result.best_epoch,
        "epochs": len(result.history),
        "stopped_early": result.stopped_early,
        "train_seconds_per_grid": result.seconds_per_sample(),
        "parameters": count_parameters(result.model),
    }
    write_atomic(ex.model_dir / "metrics.json", (json.dumps(metrics_doc, indent=1) + "\n").encode())
    card_text = _model_card(
        state=state,
        manifest=ex.manifest,
        config=config,
        result_info=metrics_doc,
        revision=revision,
        files={p_.name: sha256_file(p_) for p_ in (ex.encoder, ex.decoder)},
        plots=[x.relative_to(ex.model_dir) for x in plot_paths],
    )
    write_atomic(ex.card, card_text.encode())
    say(f"exported {ex.encoder}, {ex.decoder} and {ex.card}")
    return metrics, plot_paths, True


def _plots(
    result: TrainResult, val_data: ShardedOccupancyDataset, n_plots: int, model_dir: Path
) -> list[Path]:
    """Reconstruction PNGs of ``n_plots`` validation samples and the loss history plot."""
    import torch

    from training.cvae.plots import plot_history, plot_reconstructions

    # Evenly spaced validation samples: different layouts, not one episode's consecutive frames.
    k = min(n_plots, len(val_data))
    index = np.unique(np.linspace(0, len(val_data) - 1, k).astype(np.intp)) if k else np.zeros(0, np.intp)
    plot_paths = []
    if len(index):
        grids = val_data[index]
        with torch.no_grad():
            recon = result.model.reconstruct(
                torch.from_numpy(np.ascontiguousarray(grids)).unsqueeze(1).float()
            )
        plot_paths = plot_reconstructions(grids, recon[:, 0].numpy(), model_dir / "reconstructions")
    plot_paths.append(plot_history(result.history, model_dir / "history.png"))
    return plot_paths


def _data_info(manifest: Manifest, data_dir: Path) -> dict[str, Any]:
    """What the contract and the card record of the training data."""
    summary = manifest.summary()
    return {
        "kind": "simulated binarised TSDF grids (training.dataset)",
        "manifest_sha256": sha256_file(data_dir / "manifest.json"),
        "code_revision": manifest.code_revision,
        "splits": {
            s: {
                k: summary[s][k]
                for k in (
                    "samples",
                    "layouts",
                    "world_seed_min",
                    "world_seed_max",
                    "samples_by_world_kind",
                )
            }
            for s in summary
        },
        "generation": manifest.identity["generation"],
    }


def _fmt(v: float, digits: int = 4) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _model_card(
    *,
    state: Mapping[str, Any],
    manifest: Manifest,
    config: Any,
    result_info: Mapping[str, Any],
    revision: str,
    files: Mapping[str, str],
    plots: Sequence[Path],
) -> str:
    stages = state["stages"]
    m = result_info["validation"]
    summary = manifest.summary()
    gen = stages.get("data", {}).get("generation", {})
    total_s = sum(float(s.get("seconds", 0.0)) for s in stages.values())
    lines = [
        "# latentpilot occupancy CVAE: model card",
        "",
        f"Generated {dt.datetime.now(dt.UTC).strftime('%Y-%m-%d %H:%M UTC')} by `training.pipeline`.",
        "",
        "## Reproduce",
        "",
        f"    {state.get('command', '')}",
        "",
        f"- code revision: `{revision}` (dataset generated at `{manifest.code_revision}`)",
        "- time taken: "
        + ", ".join(f"{name} {float(s.get('seconds', 0.0)):.1f} s" for name, s in stages.items())
        + f"; total {total_s:.1f} s",
        "",
        "## Data (thesis 3.6.1)",
        "",
        "Binarised 64 x 64 x 16 TSDF grids (0.2 m voxels, unknown = occupied) from privileged collision-free "
        "flights through randomised worlds, integrated with the onboard TSDF; layouts from disjoint seed ranges.",
        "",
        "| split | samples | shards | layouts | world seeds | samples by world | collisions (episodes dropped) |",
        "|---|---|---|---|---|---|---|",
    ]
    for split, s in summary.items():
        kinds = ", ".join(f"{k} {n}" for k, n in sorted(s["samples_by_world_kind"].items()))
        lines.append(
            f"| {split} | {s['samples']} | {s['shards']} | {s['layouts']} | {s['world_seed_min']}..{s['world_seed_max']} "
            f"| {kinds} | {s['collisions']} |"
        )
    n_samples = sum(s["samples"] for s in summary.values())
    n_bytes = sum(s["bytes"] for s in summary.values())
    lines += [
        "",
        f"- stored: {n_bytes / 1e6:.1f} MB, {n_bytes / max(n_samples, 1):.0f} bytes per sample (bit-packed "
        "occupancy, 8 KiB, plus the observed mask in the validation split)",
        f"- generation speed (last run that generated): {_fmt(gen.get('samples_per_s', float('nan')), 1)} samples/s "
        f"with {gen.get('workers', '?')} worker(s) ({gen.get('backend', '')}), "
        f"{_fmt(gen.get('samples_per_s_per_worker', float('nan')), 1)} samples/s per worker "
        f"({_fmt(gen.get('samples_per_cpu_s', float('nan')), 1)} per CPU second)",
        f"- generation settings: `{json.dumps(manifest.identity['generation'])}`",
        "",
        "## Model (thesis 3.5, table 3.2)",
        "",
        f"- architecture {config.model.name}: `{json.dumps(config.model.to_dict())}`",
        f"- parameters: {result_info['parameters']}",
        f"- training: `{json.dumps({k: v for k, v in config.to_dict().items() if k != 'model'})}`",
        f"- epochs run: {result_info['epochs']}, best epoch {result_info['best_epoch']}, "
        f"stopped early: {result_info['stopped_early']}, "
        f"{1e3 * float(result_info['train_seconds_per_grid']):.1f} ms per training grid",
        "",
        "## Validation metrics (best epoch, posterior mean, thresholds chosen on validation)",
        "",
        *_metrics_table(m),
        "",
        "Thesis model #4 for reference: precision 0.9512, recall 0.9647, F1 0.9579.",
        "",
        "## Files",
        "",
    ]
    lines += [f"- `{name}` sha256 `{digest}`" for name, digest in files.items()]
    lines += [f"- ![{p_.stem}]({p_.as_posix()})" for p_ in plots]
    return "\n".join(lines) + "\n"


def _metrics_table(m: Mapping[str, float]) -> list[str]:
    """The card's metrics: the thesis columns, object recall by class, and the inflated head if any."""
    nan = math.nan
    lines = [
        f"Raw head at threshold {_fmt(m.get('threshold', 0.5), 2)} against the raw binarised grid (the thesis's "
        "metric); object recall = near obstacles (within 3 m) of which at least half the near voxels are "
        "reconstructed (training/cvae/metrics.py).",
        "",
        "| precision | recall | F1 | KL | reconstruction loss | total loss | samples |",
        "|---|---|---|---|---|---|---|",
        f"| {_fmt(m.get('precision', nan))} | {_fmt(m.get('recall', nan))} | {_fmt(m.get('f1', nan))} "
        f"| {_fmt(m.get('kl', nan), 3)} | {_fmt(m.get('reconstruction', nan), 3)} | {_fmt(m.get('loss', nan), 3)} "
        f"| {int(m.get('samples', 0))} |",
        "",
        "| object recall | components (old rule) | all objects | thin | medium | large | walls |",
        "|---|---|---|---|---|---|---|",
    ]
    for prefix, label in (("", "raw head"), ("collision_", "inflated head (covers the raw obstacle)")):
        if f"{prefix}object_recall" not in m and f"{prefix}object_recall_objects" not in m:
            continue
        cells = [_fmt(m.get(f"{prefix}object_recall", nan), 3)]
        for cls, count in (
            ("objects", "near_labelled_objects"),
            ("thin", "near_thin"),
            ("medium", "near_medium"),
            ("large", "near_large"),
            ("wall", "near_wall"),
        ):
            cells.append(f"{_fmt(m.get(f'{prefix}object_recall_{cls}', nan), 3)} ({int(m.get(count, 0))})")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    if "inflated_f1" in m:
        lines += [
            "",
            f"Inflated head at threshold {_fmt(m.get('inflated_threshold', 0.5), 2)} against the inflated grid: "
            f"precision {_fmt(m['inflated_precision'])}, recall {_fmt(m['inflated_recall'])}, "
            f"F1 {_fmt(m['inflated_f1'])}.",
        ]
    return lines


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface of ``latentpilot-train-pipeline``.

    The flags are those of the configs the stages take (``configflags``): the generation settings
    (:class:`training.dataset.generate.GenerationConfig`, namespace ``data``, shared with
    ``latentpilot-gen-dataset``), the training settings (:class:`training.cvae.train_config.TrainConfig`,
    namespace ``train``, as ``latentpilot-train-cvae``'s) and the pipeline's own (:class:`PipelinePreset`).
    """
    from training.cvae.train_config import TRAIN_PRESETS, TrainConfig

    p = argparse.ArgumentParser(
        prog="latentpilot-train-pipeline",
        description="Generate the dataset, train the CVAE and export encoder/decoder ONNX with a model card; "
        "rerun to resume. Settings not given keep the --preset's values (the defaults shown are the small "
        "preset's).",
    )
    p.add_argument("--out", required=True, help="run directory")
    add_generation_arguments(p)
    add_config_flags(p, PipelinePreset, defaults=PIPELINE_PRESETS["small"], namespace="pipeline")
    add_config_flags(p, TrainConfig, defaults=TRAIN_PRESETS["small"], exclude=("model",), namespace="train")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``latentpilot-train-pipeline``."""
    line_buffered_stdout()
    retain_freed_memory()  # for the training stage: see training.heap
    parser = build_parser()
    args = parser.parse_args(argv)
    preset = config_from_args(parser, args, base=PIPELINE_PRESETS[args.preset], namespace="pipeline")
    from training.cvae.model import PRESETS

    if preset.arch not in PRESETS:
        raise SystemExit(
            f"latentpilot-train-pipeline: unknown --arch {preset.arch!r}; known: {', '.join(PRESETS)}"
        )
    data = dataset_preset_from_args(parser, args)
    from training.cvae.train import TRAIN_PRESETS, resolve_device

    # Refused now, not after the data stage (minutes to hours): settings TrainConfig rejects, an unusable device.
    config_from_args(parser, args, base=TRAIN_PRESETS[preset.train_preset], namespace="train")
    overrides = config_overrides(args, namespace="train")
    if "device" in overrides:
        try:
            resolve_device(overrides["device"])
        except ValueError as exc:
            raise SystemExit(f"latentpilot-train-pipeline: {exc}") from exc
    argv_list = list(sys.argv[1:] if argv is None else argv)
    try:
        result = run_pipeline(
            args.out,
            preset,
            data=data,
            train_overrides=overrides,
            workers=args.workers,
            ray_address=args.ray_address,
            progress=not args.no_progress,
            command=shlex.join(["latentpilot-train-pipeline", *argv_list]),
        )
    except ValueError as exc:  # DatasetConfigMismatch, a checkpoint of another configuration, bad settings
        raise SystemExit(f"latentpilot-train-pipeline: {exc}") from exc
    print(
        json.dumps(
            {
                "encoder": str(result.encoder),
                "decoder": str(result.decoder),
                "model_card": str(result.model_card),
                "stages_run": result.stages_run,
                "metrics": result.metrics,
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
