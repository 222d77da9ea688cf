"""The one-command pipeline: generate -> train -> export, resumable, into models the onboard runtime loads."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from onboard.contract import read_contract
from onboard.policy import load_models
from onboard.testing_models import build_go_to_goal_agent
from training.dataset.generate import GenerationConfig
from training.dataset.runner import DatasetPreset
from training.pipeline import PIPELINE_PRESETS, run_pipeline

# The small preset's stages with less data and a one-step epoch, so the whole chain runs in well under a minute.
TINY = DatasetPreset(
    GenerationConfig(samples_per_shard=16, warmup_frames=3, max_frames_per_episode=12), {"train": 2, "val": 1}
)


@pytest.mark.slow
def test_pipeline_small_end_to_end_produces_models_the_onboard_loader_accepts(tmp_path: Path) -> None:
    out = tmp_path / "run"
    kwargs = dict(
        data=TINY,
        train_overrides={"epochs": 1, "batch_size": 8, "max_steps_per_epoch": 2},
        plots=2,
        workers=1,
        progress=False,
        command="latentpilot-train-pipeline --preset small --out run",
        log=None,
    )
    result = run_pipeline(out, "small", **kwargs)  # type: ignore[arg-type]
    assert result.stages_run == ["data", "train", "export"]
    for name in ("encoder.onnx", "decoder.onnx", "MODEL_CARD.md", "metrics.json", "history.png"):
        assert (out / "model" / name).is_file(), name
    assert len(list((out / "model" / "reconstructions").glob("*.png"))) == 2

    agent = tmp_path / "agent.onnx"
    build_go_to_goal_agent(agent)
    policy = load_models(result.encoder, agent, result.decoder)
    grid = np.zeros((16, 64, 64), dtype=np.uint8)
    grid[:, :, 40:] = 1
    z = policy.encoder.encode(grid)
    assert z.shape == (50,) and np.all(np.isfinite(z))

    contract = read_contract(str(result.encoder))
    assert contract.training["data"]["splits"]["train"]["samples"] == 32
    assert contract.training["data"]["splits"]["val"]["samples"] == 16
    assert set(result.metrics) >= {"precision", "recall", "f1", "kl", "reconstruction", "object_recall"}
    assert contract.metrics["f1"] == pytest.approx(result.metrics["f1"])
    card = result.model_card.read_text()
    for needle in (
        "latentpilot-train-pipeline --preset small",
        "code revision",
        "| train | 32 |",
        "| val | 16 |",
        "precision",
        "object recall",
        "bytes per sample",
        "reconstructions/sample_000.png",
    ):
        assert needle in card, needle

    # Rerunning skips every finished stage and leaves the models untouched.
    mtime = result.encoder.stat().st_mtime_ns
    again = run_pipeline(out, "small", **kwargs)  # type: ignore[arg-type]
    assert again.stages_run == []
    assert result.encoder.stat().st_mtime_ns == mtime
    assert again.metrics == result.metrics


def test_pipeline_presets_match_the_thesis_scale() -> None:
    full = PIPELINE_PRESETS["full"].data
    assert full.samples("train") == 100_000 and full.samples("val") == 20_000
    small = PIPELINE_PRESETS["small"].data
    assert small.shards["train"] == 2 and small.generation.samples_per_shard == 64


def test_an_unusable_training_device_is_refused_before_the_data_stage(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="training device"):
        run_pipeline(tmp_path / "run", "small", train_overrides={"device": "cuda:99"}, log=None)
    assert not (tmp_path / "run" / "data").exists()


@pytest.mark.slow
def test_pipeline_collision_preset_trains_the_folded_two_head_model(tmp_path: Path) -> None:
    import onnxruntime as ort

    tiny_mix = DatasetPreset(
        GenerationConfig(
            samples_per_shard=16,
            warmup_frames=3,
            max_frames_per_episode=12,
            world_mix=(("poles", 1.0), ("hall", 1.0), ("trap", 1.0)),
        ),
        {"train": 2, "val": 1},
    )
    result = run_pipeline(
        tmp_path / "run",
        "collision",
        data=tiny_mix,
        train_overrides={"epochs": 1, "batch_size": 8, "max_steps_per_epoch": 2},
        plots=1,
        workers=1,
        progress=False,
        log=None,
    )
    decoder = ort.InferenceSession(str(result.decoder))
    assert [o.name for o in decoder.get_outputs()] == ["occupancy_prob", "inflated_prob"]
    contract = read_contract(str(result.encoder))
    assert contract.training["architecture"]["kind"] == "folded2d"
    assert contract.training["cvae"]["near_gain"] > 0
    # Thresholds were chosen on the validation split and the per-class figures reached the card.
    assert 0.0 < result.metrics["threshold"] < 1.0
    assert "inflated_f1" in result.metrics and "collision_object_recall" in result.metrics
    card = result.model_card.read_text()
    assert "thresholds chosen on validation" in card and "inflated head" in card
    agent = tmp_path / "agent.onnx"
    build_go_to_goal_agent(agent)
    load_models(result.encoder, agent, result.decoder)  # the onboard loader accepts the pair


def test_pipeline_cli_hands_each_stage_its_config_with_the_old_spellings(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from types import SimpleNamespace
    from typing import Any

    from training import pipeline

    seen: dict[str, Any] = {}

    def fake_run(out_dir: str, preset: object, **kwargs: Any) -> SimpleNamespace:
        seen.update(kwargs, out_dir=out_dir, preset=preset)
        return SimpleNamespace(encoder="e", decoder="d", model_card="c", stages_run=[], metrics={})

    monkeypatch.setattr(pipeline, "run_pipeline", fake_run)
    argv = ["--out", str(tmp_path), "--preset", "full", "--samples-per-shard", "1000", "--train-shards", "16"]
    argv += ["--val-shards", "3", "--workers", "2", "--epochs", "8", "--patience", "3", "--no-progress"]
    argv += ["--data-seed", "5", "--seed", "7", "--max-steps", "2", "--threads", "1", "--arch", "arch2"]
    argv += ["--plots", "3", "--batch-size", "16", "--device", "cpu"]
    assert pipeline.main(argv) == 0
    preset = seen["preset"]
    assert (preset.arch, preset.plots, preset.train_preset) == ("arch2", 3, "full")
    data = seen["data"]
    assert (data.generation.samples_per_shard, data.generation.seed) == (1000, 5)
    assert data.shards == {"train": 16, "val": 3}
    assert seen["train_overrides"] == {
        "epochs": 8,
        "patience": 3,
        "seed": 7,
        "max_steps_per_epoch": 2,
        "threads": 1,
        "batch_size": 16,
        "device": "cpu",
    }
    assert (seen["workers"], seen["progress"]) == (2, False)
    assert seen["command"].startswith("latentpilot-train-pipeline --out ")
    # Refused before any stage: a setting TrainConfig rejects (usage error) and an unknown architecture.
    with pytest.raises(SystemExit) as exc:
        pipeline.main(["--out", str(tmp_path), "--near-gain", "-1"])
    assert exc.value.code == 2 and "near_gain" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="unknown --arch 'arch99'"):
        pipeline.main(["--out", str(tmp_path), "--arch", "arch99"])
