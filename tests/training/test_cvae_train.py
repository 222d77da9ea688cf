"""CVAE training loop, checkpoints/resume, early stopping, metrics on hand-built grids, CLI smoke run."""

from __future__ import annotations

import itertools
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from training.cvae import metrics as M
from training.cvae.model import CvaeConfig
from training.cvae.train import (
    LAST_CHECKPOINT,
    ArrayDataset,
    ObservedMaskDataset,
    OccupancyDataset,
    TrainConfig,
    evaluate,
    load_checkpoint,
    load_model,
    main,
    resolve_device,
    synthetic_grids,
    train,
)

GRID = (8, 16, 16)
TINY = CvaeConfig(name="custom", conv_filters=(4, 8), dense=(32,), latent_size=8, grid_shape=GRID)


def _tiny_config(**kw: object) -> TrainConfig:
    base = TrainConfig(model=TINY, epochs=3, batch_size=16, patience=10, seed=3, threads=1)
    return replace(base, **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def data() -> tuple[ArrayDataset, ArrayDataset]:
    train_grids, train_obs = synthetic_grids(64, seed=11, grid_shape=GRID)
    val_grids, val_obs = synthetic_grids(16, seed=12, grid_shape=GRID)
    return ArrayDataset(train_grids, train_obs), ArrayDataset(val_grids, val_obs)


# ------------------------------------------------------------------------------------------ data


def test_synthetic_grids_are_deterministic_with_unknown_as_occupied() -> None:
    a, obs_a = synthetic_grids(6, seed=5)
    b, obs_b = synthetic_grids(6, seed=5)
    c, _ = synthetic_grids(6, seed=6)
    assert a.dtype == np.uint8 and a.shape == (6, 16, 64, 64)
    assert np.array_equal(a, b) and np.array_equal(obs_a, obs_b) and not np.array_equal(a, c)
    assert np.all(a[~obs_a] == 1)  # every unknown voxel is occupied in the binarised grid
    assert 0.0 < a.mean() < 0.8
    assert a[:, 8, 32, 32].max() == 0  # the vehicle's own voxel is free


def test_numpy_arrays_and_array_dataset_satisfy_the_protocol(data: tuple[ArrayDataset, ArrayDataset]) -> None:
    assert isinstance(np.zeros((2, *GRID), dtype=np.uint8), OccupancyDataset)
    assert isinstance(data[0], OccupancyDataset) and isinstance(data[0], ObservedMaskDataset)
    assert data[0][np.array([0, 3])].shape == (2, *GRID)


# ------------------------------------------------------------------------------------------ metrics


def _box(grid: np.ndarray, z: slice, y: slice, x: slice) -> None:
    grid[z, y, x] = 1


def test_perfect_reconstruction_has_f1_one() -> None:
    target = np.zeros((16, 64, 64), np.uint8)
    _box(target, slice(0, 16), slice(10, 20), slice(40, 50))
    p, r, f1 = M.precision_recall_f1(M.confusion(target, target.astype(np.float32)))
    assert (p, r, f1) == (1.0, 1.0, 1.0)


def test_all_free_reconstruction_has_recall_zero() -> None:
    target = np.zeros((16, 64, 64), np.uint8)
    _box(target, slice(0, 16), slice(10, 20), slice(40, 50))
    c = M.confusion(target, np.zeros(target.shape, np.float32))
    assert c.tp == 0 and c.fn == target.sum() and c.fp == 0
    p, r, f1 = M.precision_recall_f1(c)
    assert r == 0.0 and f1 == 0.0 and p == 1.0  # nothing predicted occupied: no false alarm


def test_precision_recall_f1_on_counted_voxels() -> None:
    target = np.array([1, 1, 1, 1, 0, 0, 0, 0])
    prob = np.array([0.9, 0.6, 0.5, 0.1, 0.7, 0.2, 0.0, 0.4])  # 0.5 counts as occupied
    c = M.confusion(target, prob)
    assert (c.tp, c.fp, c.fn, c.tn) == (3, 1, 1, 3)
    p, r, f1 = M.precision_recall_f1(c)
    assert p == pytest.approx(0.75) and r == pytest.approx(0.75) and f1 == pytest.approx(0.75)


def test_object_recall_two_boxes_one_erased_is_half() -> None:
    target = np.zeros((16, 64, 64), np.uint8)
    _box(target, slice(4, 12), slice(24, 28), slice(24, 28))  # ~1.2 m from the centre
    _box(target, slice(4, 12), slice(36, 40), slice(36, 40))  # the other side, separated
    recon = target.astype(np.float32)
    recon[4:12, 36:40, 36:40] = 0.0  # erase the second box
    assert M.object_recall_counts(target, recon) == (1, 2)
    acc = M.MetricAccumulator((16, 64, 64))
    acc.add(target[None], recon[None], None, 0.0, 0.0, 0.0)
    result = acc.result()
    assert result.object_recall == 0.5 and result.near_objects == 2


def test_object_recall_rule_half_of_near_voxels_and_far_objects_ignored() -> None:
    target = np.zeros((16, 64, 64), np.uint8)
    _box(target, slice(0, 16), slice(30, 34), slice(20, 24))  # near obstacle: all 256 voxels within 3 m
    _box(target, slice(0, 16), slice(0, 3), slice(0, 3))  # far corner: more than 3 m away
    near = M.near_mask(target.shape)
    assert near[:, 30:34, 20:24].all() and not near[:, 0:3, 0:3].any()
    coords = np.argwhere(target[:, :, 20:24] > 0) + np.array([0, 0, 20])
    assert len(coords) == 256
    recon = np.zeros(target.shape, np.float32)
    recon[tuple(coords[:128].T)] = 1.0  # exactly half reconstructed: recalled (>= 50 %)
    assert M.object_recall_counts(target, recon) == (1, 1)
    recon[tuple(coords[127])] = 0.0  # one voxel fewer: not recalled
    assert M.object_recall_counts(target, recon) == (0, 1)


def test_object_recall_ignores_unknown_when_a_mask_is_given() -> None:
    target = np.zeros((16, 64, 64), np.uint8)
    observed = np.ones(target.shape, bool)
    _box(target, slice(0, 16), slice(40, 44), slice(30, 34))  # a real obstacle
    _box(target, slice(0, 16), slice(20, 24), slice(30, 34))  # an unknown region (occupied in the grid)
    observed[:, 20:24, 30:34] = False
    recon = np.zeros(target.shape, np.float32)
    recon[:, 40:44, 30:34] = 1.0
    assert M.object_recall_counts(target, recon) == (1, 2)
    assert M.object_recall_counts(target, recon, observed) == (1, 1)


def test_flood_fill_agrees_with_scipy_labelling() -> None:
    rng = np.random.default_rng(0)
    mask = rng.random((6, 12, 12)) < 0.2
    lab_a, n_a = M.label_components(mask, use_scipy=False)
    lab_b, n_b = M.label_components(mask, use_scipy=True)
    assert n_a == n_b > 1
    # Same partition up to label names.
    pairs = {(int(a), int(b)) for a, b in zip(lab_a[mask], lab_b[mask], strict=True)}
    assert len(pairs) == n_a
    # 26-connectivity: diagonal neighbours join.
    diag = np.zeros((3, 3, 3), bool)
    diag[0, 0, 0] = diag[1, 1, 1] = True
    assert M.label_components(diag, use_scipy=False)[1] == 1


# ------------------------------------------------------------------------------------------ training


def test_training_reduces_the_loss(data: tuple[ArrayDataset, ArrayDataset]) -> None:
    result = train(_tiny_config(epochs=8, batch_size=8), *data, log=None)  # 64 Adam steps, lr 1e-3
    losses = [r.train_loss for r in result.history]
    assert losses[-1] < 0.95 * losses[0]
    assert all(b < a for a, b in itertools.pairwise(losses))
    assert result.history[-1].val["loss"] < result.history[0].val["loss"]
    assert 0 <= result.history[-1].val["f1"] <= 1


def test_resume_reproduces_the_uninterrupted_run(
    data: tuple[ArrayDataset, ArrayDataset], tmp_path: Path
) -> None:
    full = train(_tiny_config(epochs=3), *data, tmp_path / "a", log=None)
    first = train(_tiny_config(epochs=1), *data, tmp_path / "b", log=None)
    assert len(first.history) == 1
    resumed = train(_tiny_config(epochs=3), *data, tmp_path / "b", log=None)
    assert [r.epoch for r in resumed.history] == [1, 2, 3]
    for a, b in zip(full.history, resumed.history, strict=True):
        assert a.train_loss == b.train_loss
        assert a.val == b.val
    sa, sb = full.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    state = load_checkpoint(tmp_path / "b" / LAST_CHECKPOINT)
    assert state["epoch"] == 3 and state["best_val_loss"] == min(r.val["loss"] for r in full.history)
    assert not list((tmp_path / "b").glob("*.tmp"))  # the atomic write left no temporary behind


def test_resume_refuses_a_different_configuration(
    data: tuple[ArrayDataset, ArrayDataset], tmp_path: Path
) -> None:
    train(_tiny_config(epochs=1), *data, tmp_path, log=None)
    with pytest.raises(ValueError, match="learning_rate"):
        train(_tiny_config(epochs=2, learning_rate=0.01), *data, tmp_path, log=None)


def test_devices_are_resolved_or_refused_with_the_reason() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="unknown training device"):
        resolve_device("gpu")
    with pytest.raises(ValueError, match="unsupported training device"):
        resolve_device("meta")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="sees no CUDA device"):
            resolve_device("cuda")


def test_training_on_an_unusable_device_is_refused_before_any_step(
    data: tuple[ArrayDataset, ArrayDataset], tmp_path: Path
) -> None:
    with pytest.raises(ValueError, match="training device"):
        train(_tiny_config(device="cuda:99"), *data, tmp_path, log=None)
    assert not (tmp_path / LAST_CHECKPOINT).exists()
    with pytest.raises(SystemExit, match="training device"):
        main(
            [
                "--preset",
                "small",
                "--synthetic-train",
                "8",
                "--synthetic-val",
                "4",
                "--device",
                "cuda:99",
                "--out",
                str(tmp_path / "cli"),
            ]
        )


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_training_matches_cpu_training_and_resumes_on_the_cpu(
    data: tuple[ArrayDataset, ArrayDataset], tmp_path: Path
) -> None:
    # Same seed, same data order; the noise streams differ by device, so compare loosely.
    cpu = train(_tiny_config(epochs=2), *data, log=None)
    gpu = train(_tiny_config(epochs=1, device="cuda"), *data, tmp_path, log=None)
    assert next(gpu.model.parameters()).device.type == "cpu"  # handed back on the CPU, ready to export
    resumed = train(_tiny_config(epochs=2, device="cpu"), *data, tmp_path, log=None)
    assert [r.epoch for r in resumed.history] == [1, 2]
    assert resumed.history[-1].val["loss"] == pytest.approx(cpu.history[-1].val["loss"], rel=0.05)


def test_early_stopping_returns_the_best_epoch(
    data: tuple[ArrayDataset, ArrayDataset], tmp_path: Path
) -> None:
    # min_delta so large that no epoch after the first counts as an improvement.
    result = train(_tiny_config(epochs=10, patience=2, min_delta=1e12), *data, tmp_path, log=None)
    assert result.stopped_early and len(result.history) == 3 and result.best_epoch == 1
    again = evaluate(result.model, data[1])
    assert again["loss"] == pytest.approx(result.history[0].val["loss"], rel=1e-5)
    reloaded = load_model(tmp_path / LAST_CHECKPOINT)
    assert evaluate(reloaded, data[1])["loss"] == pytest.approx(again["loss"], rel=1e-6)


def test_cli_small_run_writes_checkpoint_summary_plots_and_models(tmp_path: Path) -> None:
    out = tmp_path / "run"
    argv = ["--preset", "small", "--synthetic-train", "8", "--synthetic-val", "4", "--epochs", "1"]
    argv += ["--batch-size", "4", "--threads", "1", "--out", str(out), "--plots", "1", "--export"]
    assert main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["arch"] == "arch4" and summary["extrapolated_seconds_per_100k_epoch"] > 0
    for name in (
        LAST_CHECKPOINT,
        "encoder.onnx",
        "decoder.onnx",
        "history.png",
        "reconstructions/sample_000.png",
    ):
        assert (out / name).is_file(), name
    assert (out / "history.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_train_cli_flags_come_from_train_config_with_the_old_spellings() -> None:
    from configflags import config_from_args
    from training.cvae.train import TRAIN_PRESETS, build_parser

    parser = build_parser()
    argv = ["--preset", "collision", "--arch", "fold2d", "--max-steps", "3", "--threads", "0"]
    argv += ["--no-object-recall", "--near-scale-m", "2.5", "--seed", "4"]
    config = config_from_args(parser, parser.parse_args(argv), base=TRAIN_PRESETS["collision"])
    assert config.model == CvaeConfig.preset("fold2d")
    assert (config.max_steps_per_epoch, config.threads, config.object_recall) == (3, None, False)
    assert (config.near_scale_m, config.seed) == (2.5, 4)
    # The preset's values hold where no flag was given.
    assert config.near_gain == TRAIN_PRESETS["collision"].near_gain == 2.0
    assert config.epochs == 40
    plain = config_from_args(parser, parser.parse_args([]), base=TRAIN_PRESETS["small"])
    assert plain == TRAIN_PRESETS["small"]
    assert "--max-steps-per-epoch MAX_STEPS_PER_EPOCH, --max-steps" in parser.format_help()
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(["--arch", "arch99"])
    assert exc.value.code == 2


def test_onnx_eval_flags_come_from_its_config_with_the_old_spellings() -> None:
    from configflags import config_from_args
    from training.cvae.onnx_eval import OnnxEvalConfig, build_parser

    parser = build_parser()
    required = ["--encoder", "e.onnx", "--decoder", "d.onnx", "--dataset", "data"]
    args = parser.parse_args([*required, "--latency", "2000", "--split", "test", "--threshold", "0.55"])
    config = config_from_args(parser, args, base=OnnxEvalConfig())
    assert config == OnnxEvalConfig(split="test", threshold=0.55, latency_grids=2000)
    assert config_from_args(parser, parser.parse_args(required), base=OnnxEvalConfig()) == OnnxEvalConfig()
