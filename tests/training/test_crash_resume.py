"""SIGKILL at random (seeded) and chosen points of dataset generation and CVAE training, then resume.

Each run is a separate process killed with SIGKILL, as the OOM killer or a lost node would: no handler, no
``finally``. The chosen points are inside an atomic write (the temporary file written and fsynced, the rename
not yet done) and just after the rename (the shard file in place, the manifest not yet updated); a hook on
``os.fsync`` in the child kills it there. After the kills a resume must produce exactly what one uninterrupted
run produces: the same shard checksums, every planned shard once and nothing else, no temporaries; for
training the same epoch history (each epoch once) and bit-identical weights. A bit-flipped and a truncated
shard must be refused by the loader and ``--verify`` and regenerated, bit-identical, by a resume.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import torch

from training.cvae.train import LAST_CHECKPOINT, load_checkpoint
from training.dataset.store import DatasetIntegrityError, Manifest, ShardedOccupancyDataset, verify_shard

pytestmark = pytest.mark.slow

# Runs ``main`` of a module after arming an os.fsync hook that SIGKILLs this process at the Nth call (0: never).
_KILLABLE = """
import os, runpy, signal, sys
kill_at = int(sys.argv[1])
real_fsync, calls = os.fsync, [0]
def fsync(fd):
    calls[0] += 1
    if calls[0] == kill_at:
        os.kill(os.getpid(), signal.SIGKILL)
    real_fsync(fd)
os.fsync = fsync
sys.argv = [sys.argv[2]] + sys.argv[3:]
if sys.argv[0].endswith(".py"):
    runpy.run_path(sys.argv[0], run_name="__main__")
else:
    runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)
"""


def _start(module: str, args: list[str], kill_at_fsync: int = 0) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", _KILLABLE, str(kill_at_fsync), module, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONHASHSEED": "0", "PYTHONUNBUFFERED": "1"},
    )


def _run(module: str, args: list[str], kill_at_fsync: int = 0, timeout_s: float = 240) -> tuple[int, str]:
    proc = _start(module, args, kill_at_fsync)
    out, _ = proc.communicate(timeout=timeout_s)
    return proc.returncode, out


def _kill_after(
    proc: subprocess.Popen[str], started: str, delay_s: float, timeout_s: float = 120
) -> tuple[bool, str]:
    """Waits for a line containing ``started`` (the work has begun), then ``delay_s``, then SIGKILL.

    Returns:
        Whether the kill came before the child finished, and its output.
    """
    assert proc.stdout is not None
    seen = []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        line = proc.stdout.readline()
        seen.append(line)
        if not line or started in line:
            break
    if started not in seen[-1]:  # it finished (nothing left to do) before the work began
        out, _ = proc.communicate(timeout=timeout_s)
        return False, "".join(seen) + out
    deadline = time.monotonic() + delay_s
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.01)
    killed = proc.poll() is None
    if killed:
        proc.send_signal(signal.SIGKILL)
    out, _ = proc.communicate(timeout=timeout_s)
    return killed, "".join(seen) + out


# ----------------------------------------------------------------------------------------------------
# Dataset generation
# ----------------------------------------------------------------------------------------------------

_GEN_ARGS = [
    "--preset",
    "small",
    "--samples-per-shard",
    "6",
    "--train-shards",
    "3",
    "--val-shards",
    "1",
    "--workers",
    "1",
    "--no-progress",
]


def _checksums(root: Path) -> dict[str, str]:
    m = Manifest.load(root)
    return {f.path: f.sha256 for split in m.plan for r in m.records(split) for f in r.files()}


def _files_on_disk(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and p.name != "manifest.json"}


def _assert_manifest_never_points_at_a_bad_file(root: Path) -> None:
    """After any kill: every recorded shard verifies (a record is written only after its complete file)."""
    if not (root / "manifest.json").exists():
        return
    m = Manifest.load(root)
    for split in m.plan:
        for rec in m.records(split):
            assert verify_shard(root, rec) is None, (split, rec.index)


def _timed_generation(out_dir: Path) -> tuple[int, str, float]:
    """Runs a whole generation; returns (exit code, output, seconds from 'generating' to the exit)."""
    proc = _start("training.dataset", ["--out", str(out_dir), *_GEN_ARGS])
    assert proc.stdout is not None
    seen = []
    t0 = time.monotonic()
    for line in proc.stdout:
        seen.append(line)
        if "generating" in line:
            t0 = time.monotonic()
            break
    out, _ = proc.communicate(timeout=240)
    return proc.returncode, "".join(seen) + out, time.monotonic() - t0


def test_dataset_generation_survives_sigkill_and_repairs_corrupted_shards(tmp_path: Path) -> None:
    ref, crash, fresh = tmp_path / "ref", tmp_path / "crash", tmp_path / "fresh"
    code, out, generation_s = _timed_generation(ref)
    assert code == 0, out[-3000:]
    reference = _checksums(ref)
    assert len(reference) == 7  # 3 train shards, 1 val shard with its observed mask and object labels (2)

    # fsync order: manifest (file, dir) at start, then per shard: shard file, its directory, manifest file,
    # its directory. First run, call 7: shard train/1 is in its temporary, not renamed. Second run (train/0
    # kept; train/1 again is calls 3-6), call 8: shard train/2 renamed into place, the manifest not yet told.
    code, out = _run("training.dataset", ["--out", str(crash), *_GEN_ARGS], kill_at_fsync=7)
    assert code == -signal.SIGKILL, out[-3000:]
    _assert_manifest_never_points_at_a_bad_file(crash)
    assert [r.index for r in Manifest.load(crash).records("train")] == [0]
    assert list(crash.rglob(".*.tmp")), "the kill inside the write should have left a temporary behind"
    code, out = _run("training.dataset", ["--out", str(crash), *_GEN_ARGS], kill_at_fsync=8)
    assert code == -signal.SIGKILL, out[-3000:]
    _assert_manifest_never_points_at_a_bad_file(crash)
    assert not list(crash.rglob(".*.tmp"))  # the resume removed the stale temporary first
    assert sorted(r.index for r in Manifest.load(crash).records("train")) == [0, 1]
    assert (crash / "train" / "shard-00002.occ.npy").exists()  # a file without a record: not a shard yet

    code, out = _run("training.dataset", ["--out", str(crash), *_GEN_ARGS])
    assert code == 0, out[-3000:]
    assert _checksums(crash) == reference

    # Kills at seeded random times, on a generation from nothing: each run is killed a random fraction of
    # the way through the time a whole generation takes on this machine (measured above), so the kills land
    # mid-work however fast or loaded the machine is.
    rng = random.Random(20240611)
    kills = 0
    for _ in range(2):
        proc = _start("training.dataset", ["--out", str(fresh), *_GEN_ARGS])
        killed, out = _kill_after(proc, "generating", rng.uniform(0.1, 0.8) * generation_s)
        kills += killed
        _assert_manifest_never_points_at_a_bad_file(fresh)
    assert kills >= 1, "no random kill landed while shards were being generated"
    code, out = _run("training.dataset", ["--out", str(fresh), *_GEN_ARGS])
    assert code == 0, out[-3000:]
    assert _checksums(fresh) == reference and _files_on_disk(fresh) == set(reference)
    assert _files_on_disk(crash) == set(reference)  # each planned shard once, no orphan, no temporary
    m = Manifest.load(crash)
    assert m.is_complete() and m.samples("train") == 18 and m.samples("val") == 6
    code, out = _run("training.dataset", ["--out", str(crash), "--verify"])
    assert code == 0, out

    # Corruption: one flipped bit (same size, only the checksum tells) and a truncated file.
    flipped = crash / m.shards["train"][0].occupancy.path
    data = bytearray(flipped.read_bytes())
    data[len(data) // 2] ^= 0x10
    flipped.write_bytes(bytes(data))
    truncated = crash / m.shards["val"][0].occupancy.path
    truncated.write_bytes(truncated.read_bytes()[:1000])
    with pytest.raises(DatasetIntegrityError, match="train/0"):
        ShardedOccupancyDataset(crash, "train")
    with pytest.raises(DatasetIntegrityError, match="val/0"):
        ShardedOccupancyDataset(crash, "val")
    code, out = _run("training.dataset", ["--out", str(crash), "--verify"])
    bad = json.loads(out[out.index("{") :])["bad_shards"]
    assert code == 1 and sorted(bad) == ["train/0", "val/0"], out
    assert "corrupted" in bad["train/0"] and "truncated" in bad["val/0"]
    code, out = _run("training.dataset", ["--out", str(crash), *_GEN_ARGS])
    assert code == 0, out[-3000:]
    report = json.loads(out[out.rindex("\n{") :])
    assert report["generated_shards"] == 2 and sorted(report["regenerated"]) == ["train/0", "val/0"]
    assert _checksums(crash) == reference and _files_on_disk(crash) == set(reference)
    assert len(ShardedOccupancyDataset(crash, "train")) == 18


# ----------------------------------------------------------------------------------------------------
# CVAE training
# ----------------------------------------------------------------------------------------------------

EPOCHS = 6

_TRAIN_SCRIPT = f"""
import json, sys
import torch
from training.cvae.model import CvaeConfig
from training.cvae.train import ArrayDataset, TrainConfig, synthetic_grids, train

out = sys.argv[1]
grid = (8, 16, 16)
model = CvaeConfig(name="custom", conv_filters=(4, 8), dense=(32,), latent_size=8, grid_shape=grid)
config = TrainConfig(model=model, epochs={EPOCHS}, batch_size=8, patience=100, seed=3, threads=1)
tr = ArrayDataset(*synthetic_grids(96, seed=11, grid_shape=grid))
va = ArrayDataset(*synthetic_grids(16, seed=12, grid_shape=grid))
result = train(config, tr, va, out, log=lambda m: print(m, flush=True))
torch.save(result.model.state_dict(), out + "/final_model.pt")
with open(out + "/final_history.json", "w") as f:
    json.dump([r.__dict__ for r in result.history], f)
"""


def _epochs_in_checkpoint(out: Path) -> list[int]:
    if not (out / LAST_CHECKPOINT).exists():
        return []
    return [int(r["epoch"]) for r in load_checkpoint(out / LAST_CHECKPOINT)["history"]]


def _deterministic(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in ("train_seconds", "val_seconds")}


def test_cvae_training_survives_sigkill_during_epochs_and_checkpoint_writes(tmp_path: Path) -> None:
    script = tmp_path / "train_tiny.py"
    script.write_text(_TRAIN_SCRIPT)
    ref, crash = tmp_path / "ref", tmp_path / "crash"
    ref.mkdir()
    crash.mkdir()
    code, out = _run(str(script), [str(ref)])
    assert code == 0, out[-3000:]

    # One fsync per checkpoint file, one for its directory. Call 3: epoch 2's checkpoint is complete in its
    # temporary file but not renamed: last.pt must still be epoch 1's, and the temporary must go away.
    code, out = _run(str(script), [str(crash)], kill_at_fsync=3)
    assert code == -signal.SIGKILL, out[-3000:]
    assert _epochs_in_checkpoint(crash) == [1]
    assert list(crash.glob(".last.pt.*.tmp"))
    # Resumed after epoch 1; call 2 is the directory fsync after epoch 2's rename: epoch 2 is kept.
    code, out = _run(str(script), [str(crash)], kill_at_fsync=2)
    assert code == -signal.SIGKILL, out[-3000:]
    assert "removed the temporary" in out and not list(crash.glob(".last.pt.*.tmp"))
    assert _epochs_in_checkpoint(crash) == [1, 2]

    rng = random.Random(7)
    for _ in range(2):
        before = _epochs_in_checkpoint(crash)
        _, out = _kill_after(_start(str(script), [str(crash)]), "resumed from", rng.uniform(0.0, 0.8))
        after = _epochs_in_checkpoint(crash)
        # Never lost (the checkpoint only moves forward), never duplicated (1..n, each once).
        assert after == list(range(1, len(after) + 1)) and len(after) >= len(before)
    code, out = _run(str(script), [str(crash)])
    assert code == 0, out[-3000:]

    ref_hist = json.loads((ref / "final_history.json").read_text())
    got_hist = json.loads((crash / "final_history.json").read_text())
    assert [r["epoch"] for r in got_hist] == list(range(1, EPOCHS + 1))
    assert [_deterministic(r) for r in got_hist] == [_deterministic(r) for r in ref_hist]
    assert _epochs_in_checkpoint(crash) == list(range(1, EPOCHS + 1))
    a = torch.load(ref / "final_model.pt", weights_only=True)
    b = torch.load(crash / "final_model.pt", weights_only=True)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    sa = load_checkpoint(ref / LAST_CHECKPOINT)["model"]
    sb = load_checkpoint(crash / LAST_CHECKPOINT)["model"]
    assert all(torch.equal(sa[k], sb[k]) for k in sa)  # the last epoch's weights too, not only the best
    assert not list(crash.glob("*.tmp")) and not list(crash.glob(".*.tmp"))
