"""Generation in other processes: local workers and a local Ray instance give the inline shards; a killed run resumes."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from training.dataset.generate import GenerationConfig
from training.dataset.runner import generate_dataset
from training.dataset.store import Manifest, ShardedOccupancyDataset

TINY = GenerationConfig(samples_per_shard=8, warmup_frames=2, max_frames_per_episode=6)
SHARDS = {"train": 2, "val": 1}

pytestmark = pytest.mark.slow  # worker start-up (imports of MuJoCo, numba, Ray) dominates: ~10-20 s


def _checksums(root: Path) -> dict[str, str]:
    m = Manifest.load(root)
    return {f.path: f.sha256 for split in m.plan for r in m.records(split) for f in r.files()}


@pytest.fixture(scope="module")
def inline(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("inline") / "data"
    generate_dataset(root, TINY, SHARDS, workers=1, progress=False, log=None)
    return root


@pytest.fixture
def local_ray() -> Iterator[None]:
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield
    finally:
        ray.shutdown()


def test_local_worker_processes_produce_the_inline_shards(inline: Path, tmp_path: Path) -> None:
    report = generate_dataset(tmp_path / "data", TINY, SHARDS, workers=2, progress=False, log=None)
    assert report.backend == "processes" and report.workers == 2
    assert sorted(report.generated) == [("train", 0), ("train", 1), ("val", 0)]
    assert _checksums(tmp_path / "data") == _checksums(inline)


def test_ray_backend_on_a_local_instance_produces_the_inline_shards(
    inline: Path, tmp_path: Path, local_ray: None
) -> None:
    report = generate_dataset(tmp_path / "data", TINY, SHARDS, ray_address="auto", progress=False, log=None)
    assert report.backend == "ray"
    assert sorted(report.generated) == [("train", 0), ("train", 1), ("val", 0)]
    assert _checksums(tmp_path / "data") == _checksums(inline)
    assert len(ShardedOccupancyDataset(tmp_path / "data", "train")) == 16
    # Resuming on Ray: nothing left to do.
    again = generate_dataset(tmp_path / "data", TINY, SHARDS, ray_address="auto", progress=False, log=None)
    assert again.generated == [] and len(again.kept) == 3


def test_resume_after_the_generator_process_is_killed(tmp_path: Path) -> None:
    root = tmp_path / "data"
    cmd = [sys.executable, "-m", "training.dataset", "--out", str(root), "--samples-per-shard", "8"]
    cmd += ["--train-shards", "6", "--val-shards", "0", "--workers", "1", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                if len(Manifest.load(root).records("train")) >= 2:
                    break
            except (FileNotFoundError, ValueError):
                pass
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)  # no clean-up of any kind: as a power cut or the OOM killer would
    finally:
        proc.wait(timeout=30)
    killed_with = len(Manifest.load(root).records("train"))
    assert 2 <= killed_with < 6, "the run finished before it could be killed; make the shards bigger"
    config = GenerationConfig(samples_per_shard=8)  # the CLI's small preset with that override
    report = generate_dataset(root, config, {"train": 6, "val": 0}, workers=1, progress=False, log=None)
    assert len(report.kept) == killed_with and len(report.generated) == 6 - killed_with
    assert not list(root.rglob("*.tmp"))
    reference = tmp_path / "reference"
    generate_dataset(reference, config, {"train": 6, "val": 0}, workers=1, progress=False, log=None)
    assert _checksums(root) == _checksums(reference)
