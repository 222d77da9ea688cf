"""The folded CVAE family and the collision-relevant targets: shapes, parameter counts, the voxel
rearrangement, the inflated target against brute force, near weights, export parity, a training run."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F

from training.cvae.export import export_decoder, export_encoder
from training.cvae.folded import voxel_shuffle, voxel_unshuffle
from training.cvae.losses import cvae_loss
from training.cvae.model import Cvae, CvaeConfig, count_parameters, expected_parameter_count
from training.cvae.targets import ball_offsets, inflate, near_weights, training_targets
from training.cvae.train import ArrayDataset, TrainConfig, synthetic_grids, train


def _small(outputs: int = 2) -> CvaeConfig:
    return CvaeConfig(
        name="custom",
        conv_filters=(8, 16, 16),
        dense=(32,),
        latent_size=6,
        grid_shape=(4, 16, 16),
        kind="folded2d",
        subvoxel=2,
        outputs=outputs,
    )


def test_fold2d_parameter_count_by_hand() -> None:
    # Encoder: 16 height slices in, three stride-2 3x3 convs 64 -> 32 -> 16 -> 8 -> 4 (four stages).
    conv = lambda a, b, k: a * b * k * k + b  # noqa: E731 - a formula, named once
    dense = lambda a, b: a * b + b  # noqa: E731
    flat = 128 * 4 * 4
    encoder = conv(16, 32, 3) + conv(32, 64, 3) + conv(64, 128, 3) + conv(128, 128, 3)
    encoder += dense(flat, 256) + 2 * dense(256, 50)
    # Decoder: dense back, three 4x4 transposed convs 4 -> 8 -> 16 -> 32, a 1x1 head of 16 slices x 2 x 2.
    decoder = dense(50, 256) + dense(256, flat)
    decoder += conv(128, 128, 4) + conv(128, 64, 4) + conv(64, 32, 4) + conv(32, 16 * 4, 1)
    config = CvaeConfig.preset("fold2d")
    model = Cvae(config)
    assert count_parameters(model.encoder) == encoder
    assert count_parameters(model.decoder) == decoder
    assert expected_parameter_count(config) == encoder + decoder
    two = CvaeConfig.preset("fold2d_collision")
    assert expected_parameter_count(two) - expected_parameter_count(config) == conv(32, 16 * 4, 1)


@pytest.mark.parametrize("factors", [(1, 2, 2), (2, 1, 3), (1, 1, 1), (2, 2, 2)])
def test_voxel_shuffle_and_unshuffle_are_exact_inverses(factors: tuple[int, int, int]) -> None:
    rz, ry, rx = factors
    x = torch.randn(2, 3, 4 * rz, 6 * ry, 6 * rx)
    packed = voxel_unshuffle(x, factors)
    assert packed.shape == (2, 3 * rz * ry * rx, 4, 6, 6)
    assert torch.equal(voxel_shuffle(packed, factors), x)
    y = torch.randn(2, 3 * rz * ry * rx, 4, 6, 6)
    assert torch.equal(voxel_unshuffle(voxel_shuffle(y, factors), factors), y)


def test_voxel_shuffle_places_each_channel_on_its_sub_voxel() -> None:
    # Channel c * 8 + (i * 2 + j) * 2 + k lands on voxel (2d + i, 2h + j, 2w + k) of output channel c.
    x = torch.arange(2 * 8 * 2 * 3 * 3, dtype=torch.float32).reshape(1, 16, 2, 3, 3)
    y = voxel_shuffle(x, (2, 2, 2))
    for c, i, j, k, d, h, w in itertools.product(
        range(2), range(2), range(2), range(2), range(2), range(3), range(3)
    ):
        assert y[0, c, 2 * d + i, 2 * h + j, 2 * w + k] == x[0, c * 8 + (i * 2 + j) * 2 + k, d, h, w]


def test_voxel_shuffle_matches_pixel_shuffle_in_two_dimensions() -> None:
    x = torch.randn(2, 12, 5, 7)
    expected = F.pixel_shuffle(x, 2)  # (2, 3, 10, 14)
    got = voxel_shuffle(x.unsqueeze(2), (1, 2, 2)).squeeze(2)
    assert torch.equal(got, expected)


def test_folded_forward_shapes_and_odd_sizes_are_refused() -> None:
    model = Cvae(_small())
    out = model(torch.zeros(3, 1, 4, 16, 16, dtype=torch.uint8), sample=False)
    assert out.logits.shape == (3, 2, 4, 16, 16)
    assert out.mean.shape == (3, 6)
    with pytest.raises(ValueError, match="folded2d"):
        Cvae(
            CvaeConfig(
                name="custom",
                conv_filters=(8, 16),
                dense=(8,),
                latent_size=2,
                grid_shape=(4, 18, 16),
                kind="folded2d",
                subvoxel=2,
            )
        )


def test_config_validation_and_old_dicts_default_to_the_thesis_family() -> None:
    with pytest.raises(ValueError, match="outputs"):
        CvaeConfig(outputs=2)  # conv3d has one head
    with pytest.raises(ValueError, match="kind"):
        CvaeConfig(kind="conv1d")
    config = CvaeConfig.preset("fold2d_collision")
    assert CvaeConfig.from_dict(config.to_dict()) == config
    old = CvaeConfig().to_dict()
    for key in ("kind", "subvoxel", "outputs"):
        del old[key]
    assert CvaeConfig.from_dict(old) == CvaeConfig()


def _brute_inflate(grid: np.ndarray, radius_m: float, voxel_m: float) -> np.ndarray:
    occ = np.argwhere(grid > 0) * voxel_m
    out = np.zeros_like(grid)
    for idx in np.ndindex(grid.shape):
        if len(occ) and np.min(np.linalg.norm(occ - np.asarray(idx) * voxel_m, axis=1)) <= radius_m + 1e-9:
            out[idx] = 1
    return out


@pytest.mark.parametrize("radius_m", [0.0, 0.2, 0.3, 0.4, 0.5])
def test_inflate_matches_brute_force_distances(radius_m: float) -> None:
    rng = np.random.default_rng(3)
    grid = (rng.random((2, 5, 7, 6)) < 0.06).astype(np.uint8)
    grid[1, 0, 0, 0] = 1  # a corner voxel: the ball is clipped by the grid's edge
    got = inflate(torch.from_numpy(grid), radius_m, 0.2).numpy()
    for b in range(2):
        np.testing.assert_array_equal(got[b], _brute_inflate(grid[b], radius_m, 0.2))


def test_ball_offsets_count() -> None:
    # Lattice points within radius 2 of the origin: 33 (1 + 6 + 12 + 8 + 6).
    assert len(ball_offsets(0.4, 0.2)) == 33
    assert len(ball_offsets(0.2, 0.2)) == 7


def test_a_thin_pole_becomes_a_column_as_wide_as_the_airframe_needs() -> None:
    grid = torch.zeros(1, 1, 4, 15, 15, dtype=torch.uint8)
    grid[0, 0, :, 7, 7] = 1  # a one-voxel pole
    target = training_targets(grid, 2, inflation_m=0.4)
    assert torch.equal(target[:, :1], grid)
    row = target[0, 1, 2, 7].tolist()
    assert row == [0] * 5 + [1] * 5 + [0] * 5  # 0.4 m each side at 0.2 m voxels


def test_near_weights_peak_at_the_vehicle_and_decay() -> None:
    w = near_weights((4, 16, 16), gain=3.0, scale_m=1.0)
    assert w.shape == (4, 16, 16)
    centre = float(w[2, 8, 8])
    corner = float(w[0, 0, 0])
    d_centre = math.sqrt(3 * 0.1**2)
    assert centre == pytest.approx(1 + 3 * math.exp(-d_centre), rel=1e-5)
    assert corner < centre and corner > 1.0
    with pytest.raises(ValueError):
        near_weights((4, 16, 16), gain=-1.0)


def test_voxel_weights_scale_the_reconstruction_term() -> None:
    logits = torch.zeros(1, 1, 2, 2, 2)
    target = torch.ones(1, 1, 2, 2, 2)
    mean = torch.zeros(1, 3)
    plain = cvae_loss(logits, target, mean, mean)
    double = cvae_loss(logits, target, mean, mean, voxel_weight=torch.full((2, 2, 2), 2.0))
    assert float(double.reconstruction) == pytest.approx(2 * float(plain.reconstruction))


def test_export_parity_torch_vs_onnxruntime(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = Cvae(CvaeConfig.preset("fold2d_collision")).eval()
    export_encoder(model, tmp_path / "encoder.onnx")
    export_decoder(model, tmp_path / "decoder.onnx")
    x = (torch.rand(2, 1, 16, 64, 64) < 0.2).to(torch.float32)
    enc = ort.InferenceSession(str(tmp_path / "encoder.onnx"))
    dec = ort.InferenceSession(str(tmp_path / "decoder.onnx"))
    z = enc.run(None, {"occupancy": x.numpy()})[0]
    raw, inflated = dec.run(None, {"z": z})
    with torch.no_grad():
        mean, _ = model.encoder(x)
        prob = model.decoder(mean)
    np.testing.assert_allclose(z, mean.numpy(), atol=1e-5)
    np.testing.assert_allclose(raw, prob[:, :1].numpy(), atol=1e-5)
    np.testing.assert_allclose(inflated, prob[:, 1:].numpy(), atol=1e-5)
    assert [o.name for o in dec.get_outputs()] == ["occupancy_prob", "inflated_prob"]


def test_a_tiny_training_run_learns_both_heads(tmp_path: Path) -> None:
    grids, observed = synthetic_grids(96, grid_shape=(4, 16, 16), seed=5)
    data = ArrayDataset(grids, observed)
    val = ArrayDataset(*synthetic_grids(32, grid_shape=(4, 16, 16), seed=6))
    config = TrainConfig(
        model=_small(), epochs=12, batch_size=16, patience=20, near_gain=2.0, threads=1, learning_rate=3e-3
    )
    result = train(config, data, val, tmp_path, log=None)
    losses = [r.train_loss for r in result.history]
    assert losses[-1] < losses[0]
    # The second head learnt the inflated grid: scored against it, it beats the raw head.
    x = torch.from_numpy(val[np.arange(len(val))]).unsqueeze(1).float()
    inflated = inflate(x[:, 0], config.inflation_m).bool()
    prob = result.model.reconstruct(x)

    def bce(p: torch.Tensor) -> float:
        return float(F.binary_cross_entropy(p.clamp(1e-6, 1 - 1e-6), inflated.float()))

    assert bce(prob[:, 1]) < bce(prob[:, 0])
    # The near weights are part of the objective.
    plain = TrainConfig(model=_small(), near_gain=0.0).voxel_weight()
    assert plain is None and config.voxel_weight() is not None


def test_bad_loss_settings_are_refused_when_configured() -> None:
    for field, value in (("near_gain", -1.0), ("near_scale_m", 0.0), ("inflation_m", float("nan"))):
        with pytest.raises(ValueError, match=field):
            TrainConfig(**{field: value})


def test_a_checkpoint_from_before_the_folded_family_resumes(tmp_path: Path) -> None:
    from training.cvae.train import LAST_CHECKPOINT, load_checkpoint, save_checkpoint

    grids, observed = synthetic_grids(32, grid_shape=(4, 16, 16), seed=5)
    data = ArrayDataset(grids, observed)
    model = CvaeConfig(name="custom", conv_filters=(4, 8), dense=(8,), latent_size=3, grid_shape=(4, 16, 16))
    config = TrainConfig(model=model, epochs=1, batch_size=16, threads=1)
    train(config, data, data, tmp_path, log=None)
    state = load_checkpoint(tmp_path / LAST_CHECKPOINT)
    # What an older release wrote: no loss fields of this family, no kind/subvoxel/outputs in the model.
    for key in ("inflation_m", "near_gain", "near_scale_m"):
        del state["train_config"][key]
    for key in ("kind", "subvoxel", "outputs"):
        del state["train_config"]["model"][key]
    save_checkpoint(tmp_path / LAST_CHECKPOINT, state)
    lines: list[str] = []
    result = train(replace(config, epochs=2), data, data, tmp_path, log=lines.append)
    assert any("resumed" in line for line in lines)
    assert [r.epoch for r in result.history] == [1, 2]


def test_onnx_pair_scores_like_the_torch_model(tmp_path: Path) -> None:
    from training.cvae.onnx_eval import OnnxCvae
    from training.cvae.validation import evaluate

    torch.manual_seed(1)
    model = Cvae(CvaeConfig.preset("fold2d_collision")).eval()
    export_encoder(model, tmp_path / "encoder.onnx")
    export_decoder(model, tmp_path / "decoder.onnx")
    data = ArrayDataset(*synthetic_grids(12, seed=3))
    torch_metrics = evaluate(model, data, batch_size=4, threshold=0.5)
    onnx_metrics = evaluate(
        OnnxCvae(tmp_path / "encoder.onnx", tmp_path / "decoder.onnx"), data, batch_size=4
    )  # type: ignore[arg-type]
    for key in ("precision", "recall", "f1", "object_recall", "inflated_f1", "collision_object_recall"):
        assert onnx_metrics[key] == pytest.approx(torch_metrics[key], abs=1e-4), key
    assert "kl" not in onnx_metrics  # the exported encoder has no log-variance: NaN, left out


def test_the_inflated_threshold_honours_a_precision_floor() -> None:
    from training.cvae.validation import choose_thresholds

    torch.manual_seed(2)
    model = Cvae(_small()).eval()
    data = ArrayDataset(*synthetic_grids(16, grid_shape=(4, 16, 16), seed=4))
    f1_best = choose_thresholds(model, data)
    loose = choose_thresholds(model, data, inflated_min_precision=0.0)
    impossible = choose_thresholds(model, data, inflated_min_precision=1.01)
    # A floor every threshold meets gives the lowest threshold (the highest recall); one none meets falls
    # back to the F1-best; the raw head is untouched by it.
    assert loose["inflated_threshold"] == pytest.approx(0.05)
    assert impossible["inflated_threshold"] == f1_best["inflated_threshold"]
    assert loose["threshold"] == f1_best["threshold"]
