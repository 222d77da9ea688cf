"""Dataset generation runs: presets, resume, local worker processes or a Ray cluster, progress, and the CLI.

One task = one shard (a pure function of (split, index, config), see ``training.dataset.generate``). Workers
only compute; the driver alone writes shard files and the manifest, in completion order, so the same code
serves local processes and a Ray cluster whose nodes share no filesystem with the driver (a 1 000-sample
shard is 8 MB through the object store).

Resume: at start the driver verifies every shard the manifest records (size + sha256); verified shards are
kept, everything else in the plan (never recorded, missing, truncated, corrupted) is generated again, and
stale temporary files are deleted. Because shards are deterministic, a regenerated shard is bit-identical to
the lost one (same machine architecture and library versions; MuJoCo and numba are deterministic there).

Usage::

    latentpilot-gen-dataset --out data/cvae --preset full --workers 2
    latentpilot-gen-dataset --out data/cvae --preset full --ray-address auto      # on a Ray cluster
    latentpilot-gen-dataset --out data/cvae --verify                              # check an existing one
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Generator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import closing
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from configflags import add_config_flags, config_from_args
from onboard.perception.tsdf import TsdfConfig
from sim_bridge.lidar import LidarConfig
from training.console import line_buffered_stdout
from training.dataset.generate import (
    GenerationConfig,
    ShardData,
    ShardGenerator,
    object_label_identity,
)
from training.dataset.generate import parse_world_mix as parse_world_mix  # re-exported: it lived here
from training.dataset.packing import GRID_SHAPE_ZYX, packed_size
from training.dataset.store import (
    DatasetConfigMismatch,
    FileRecord,
    Manifest,
    ShardRecord,
    label_paths,
    npy_bytes,
    remove_stale_temporaries,
    sha256_bytes,
    shard_paths,
    verify_shard,
    write_atomic,
)


@dataclass(frozen=True)
class DatasetPreset:
    """A generation configuration and how many shards each split gets.

    Attributes:
        generation: per-shard settings (samples per shard, worlds, flight).
        shards: split -> number of shards.
    """

    generation: GenerationConfig
    shards: Mapping[str, int]

    def samples(self, split: str) -> int:
        """Samples the preset plans for a split."""
        return self.generation.samples_per_shard * int(self.shards.get(split, 0))


PERCEPTION_WORLD_MIX: tuple[tuple[str, float], ...] = (
    ("corridor", 0.25),
    ("room", 0.15),
    ("hall", 0.15),
    ("poles", 0.15),
    ("trap", 0.10),
    ("baffles", 0.10),
    ("doorways", 0.10),
)
"""World kinds of the ``mix`` dataset and their weights (per episode)."""

DATASET_PRESETS: dict[str, DatasetPreset] = {
    # Seconds on 2 cores: enough to exercise every stage of the pipeline end to end.
    "small": DatasetPreset(GenerationConfig(samples_per_shard=64), {"train": 2, "val": 1}),
    # Thesis 3.6.1: 100 000 training and 20 000 validation samples.
    "full": DatasetPreset(GenerationConfig(samples_per_shard=1000), {"train": 100, "val": 20}),
    # The collision-aware CVAE's data (training.pipeline "collision"): what the vehicle will meet, not only
    # the thesis's corridor: wide halls, thin poles, concave traps, baffles and doorways beside the corridor
    # and the room (train and validation layouts only); 20 000 validation samples; 60-frame episodes for
    # more layouts per sample.
    "collision": DatasetPreset(
        GenerationConfig(samples_per_shard=1000, world_mix=PERCEPTION_WORLD_MIX, max_frames_per_episode=60),
        {"train": 40, "val": 20},
    ),
}


def dataset_identity(config: GenerationConfig) -> dict[str, Any]:
    """What must match for shards to be interchangeable: the flight settings, the sensor, the TSDF, the grid."""
    identity = {
        "grid_shape_zyx": list(GRID_SHAPE_ZYX),
        "packed_bytes_per_sample": packed_size(GRID_SHAPE_ZYX),
        "bit_order": "numpy packbits, big-endian within a byte, C order (z, y, x)",
        "generation": config.to_dict(),
        "tsdf": asdict(TsdfConfig()),
        "lidar": asdict(LidarConfig()),
        # The labelling rule: shards labelled under another rule (or none, before labels) do not mix.
        "object_labels": object_label_identity(),
    }
    # JSON round trip: tuples become lists, so a fresh identity compares equal to a loaded one.
    result: dict[str, Any] = json.loads(json.dumps(identity))
    return result


def _revision() -> str:
    # Lazy: the export module pulls in torch and onnx, which generation itself never needs.
    from training.cvae.export import code_revision

    return code_revision()


# ----------------------------------------------------------------------------------------------------
# Workers
# ----------------------------------------------------------------------------------------------------

_GENERATOR: ShardGenerator | None = None


def _generator() -> ShardGenerator:
    # One simulator per worker process, reused across its shards (MuJoCo rebuilds the model per episode).
    global _GENERATOR
    if _GENERATOR is None:
        _GENERATOR = ShardGenerator()
    return _GENERATOR


def generate_shard_task(split: str, index: int, config: dict[str, Any]) -> ShardData:
    """Worker entry point (local processes and Ray tasks): one shard, config as a plain dict."""
    return _generator().generate_shard(split, index, GenerationConfig.from_dict(config))


def _run_inline(
    tasks: Sequence[tuple[str, int]], config: GenerationConfig, progress: Callable[[int], None]
) -> Generator[ShardData, None, None]:
    gen = _generator()
    for split, index in tasks:
        yield gen.generate_shard(split, index, config, progress=progress)


def _run_processes(
    tasks: Sequence[tuple[str, int]], config: GenerationConfig, workers: int
) -> Generator[ShardData, None, None]:
    # "spawn": the driver may have torch (and its thread pools) loaded; forking that is unsafe.
    ctx = multiprocessing.get_context("spawn")
    cfg = config.to_dict()
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
    todo = list(tasks)
    running: set[Future[ShardData]] = set()
    finished = False
    try:
        while todo or running:
            # At most 2 tasks per worker in flight: an interruption loses little queued work.
            while todo and len(running) < 2 * workers:
                split, index = todo.pop(0)
                running.add(pool.submit(generate_shard_task, split, index, cfg))
            done, running = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                yield fut.result()
        finished = True
    finally:
        # On an error or Ctrl-C, do not wait for shards in progress: their results would be discarded anyway.
        pool.shutdown(wait=finished, cancel_futures=True)


def _run_ray(
    tasks: Sequence[tuple[str, int]], config: GenerationConfig, address: str, workers: int
) -> Generator[ShardData, None, None]:
    import ray

    started = False
    if not ray.is_initialized():
        if address == "local":
            ray.init(num_cpus=workers, include_dashboard=False)
        else:
            ray.init(address=address)
        started = True
    try:
        # One CPU per task: the simulator and the TSDF are single-threaded.
        remote = ray.remote(num_cpus=1, max_retries=2)(generate_shard_task)
        cfg = config.to_dict()
        pending = [remote.remote(split, index, cfg) for split, index in tasks]
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    yield ray.get(ref)
        finally:
            for ref in pending:
                ray.cancel(ref)
    finally:
        if started:
            ray.shutdown()


# ----------------------------------------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------------------------------------


@dataclass
class GenerationReport:
    """What a generation run did.

    Attributes:
        root: the dataset directory.
        manifest: the manifest after the run.
        generated: (split, index) of the shards generated by this run, in completion order.
        kept: (split, index) of verified shards reused from an earlier run.
        regenerated: "split/index" -> why a recorded shard was not reused.
        wall_seconds: driver wall time of the generation (verification excluded).
        backend: "inline", "processes" or "ray".
        workers: parallel workers (local) or requested CPUs (Ray).
    """

    root: Path
    manifest: Manifest
    generated: list[tuple[str, int]] = field(default_factory=list)
    kept: list[tuple[str, int]] = field(default_factory=list)
    regenerated: dict[str, str] = field(default_factory=dict)
    wall_seconds: float = 0.0
    backend: str = "inline"
    workers: int = 1

    @property
    def samples_generated(self) -> int:
        """Samples generated by this run."""
        return sum(self.manifest.shards[s][i].samples for s, i in self.generated)

    @property
    def samples_per_s(self) -> float:
        """Throughput of this run (all workers together)."""
        return self.samples_generated / self.wall_seconds if self.wall_seconds > 0 else float("nan")

    @property
    def samples_per_s_per_worker(self) -> float:
        """Samples per second of generation time of one worker (the shards' own wall times)."""
        secs = sum(self.manifest.shards[s][i].seconds for s, i in self.generated)
        return self.samples_generated / secs if secs > 0 else float("nan")

    @property
    def samples_per_cpu_s(self) -> float:
        """Samples per CPU second of a worker: what one free core delivers, whatever else the machine runs."""
        secs = sum(self.manifest.shards[s][i].cpu_seconds for s, i in self.generated)
        return self.samples_generated / secs if secs > 0 else float("nan")

    @property
    def bytes_per_sample(self) -> float:
        """Stored bytes per sample over the whole dataset (headers and observed masks included)."""
        summary = self.manifest.summary()
        n = sum(v["samples"] for v in summary.values())
        return sum(v["bytes"] for v in summary.values()) / n if n else float("nan")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "root": str(self.root),
            "backend": self.backend,
            "workers": self.workers,
            "generated_shards": len(self.generated),
            "kept_shards": len(self.kept),
            "regenerated": self.regenerated,
            "samples_generated": self.samples_generated,
            "wall_seconds": self.wall_seconds,
            "samples_per_s": self.samples_per_s,
            "samples_per_s_per_worker": self.samples_per_s_per_worker,
            "samples_per_cpu_s": self.samples_per_cpu_s,
            "bytes_per_sample": self.bytes_per_sample,
            "complete": self.manifest.is_complete(),
        }


def write_shard(root: str | os.PathLike[str], data: ShardData, revision: str) -> ShardRecord:
    """Writes a shard's files atomically and returns its record (the caller adds it to the manifest)."""
    occ_path, obs_path = shard_paths(data.split, data.index)
    ids_path, cls_path = label_paths(data.split, data.index)
    files: dict[str, FileRecord | None] = {}
    for name, rel, array in (
        ("occupancy", occ_path, data.occupancy),
        ("observed", obs_path, data.observed),
        ("object_ids", ids_path, data.object_ids),
        ("object_classes", cls_path, data.object_classes),
    ):
        if array is None:
            files[name] = None
            continue
        blob = npy_bytes(array)
        write_atomic(Path(root) / rel, blob)
        files[name] = FileRecord(rel, sha256_bytes(blob), len(blob))
    occupancy = files["occupancy"]
    assert occupancy is not None
    return ShardRecord(
        split=data.split,
        index=data.index,
        samples=int(data.occupancy.shape[0]),
        occupancy=occupancy,
        observed=files["observed"],
        object_ids=files["object_ids"],
        object_classes=files["object_classes"],
        world_seeds=[int(s) for s in data.world_seeds],
        world_kinds=list(data.world_kinds),
        episode_samples=[int(n) for n in data.episode_samples],
        episodes=data.episodes,
        collisions=data.collisions,
        frames=data.frames,
        seconds=data.seconds,
        cpu_seconds=data.cpu_seconds,
        label_cpu_seconds=data.label_cpu_seconds,
        code_revision=revision,
    )


def generate_dataset(
    root: str | os.PathLike[str],
    config: GenerationConfig,
    shards: Mapping[str, int],
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = print,
) -> GenerationReport:
    """Generates (or finishes, or repairs) a dataset in ``root``.

    Args:
        root: dataset directory (created if needed).
        config: generation settings; must match the identity of an existing manifest.
        shards: split -> number of shards.
        workers: local worker processes (None: all cores; 1: in this process). With ``ray_address``, the CPUs
            of a locally started instance.
        ray_address: run the shards as Ray tasks: "auto" (the cluster this machine belongs to), "HOST:PORT",
            "ray://HOST:PORT", or "local" (start a local instance). If Ray is already initialised in this
            process, that instance is used whatever the address.
        progress: show a progress bar (tqdm, on stderr).
        log: one-line messages (None: silent).

    Returns:
        The report (the manifest is in ``root/manifest.json``).

    Raises:
        DatasetConfigMismatch: ``root`` holds a dataset with a different identity.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    say = log or (lambda _msg: None)
    identity = dataset_identity(config)
    revision = _revision()
    manifest = _open_manifest(root, identity)
    for stale in remove_stale_temporaries(root):
        say(f"removed stale temporary {stale}")
    manifest.plan = {str(k): int(v) for k, v in shards.items()}
    manifest.code_revision = revision
    report = GenerationReport(root, manifest)
    tasks = _plan_tasks(root, manifest, report, say)
    manifest.save(root)
    n_workers = workers if workers is not None else os.cpu_count() or 1
    n_workers = max(1, min(n_workers, len(tasks))) if ray_address is None else max(1, n_workers)
    report.workers = n_workers
    total = sum(config.samples_per_shard for _ in tasks)
    if not tasks:
        say(f"{root}: all {len(report.kept)} shards present and verified")
        return report
    say(
        f"{root}: generating {len(tasks)} shards ({total} samples), keeping {len(report.kept)}; "
        + (f"Ray at {ray_address}" if ray_address is not None else f"{n_workers} local worker(s)")
    )
    _run_tasks(root, tasks, config, report, revision, ray_address, n_workers, progress)
    say(
        f"generated {report.samples_generated} samples in {report.wall_seconds:.1f} s: "
        f"{report.samples_per_s:.1f} samples/s ({report.samples_per_s_per_worker:.1f} per worker, "
        f"{report.samples_per_cpu_s:.1f} per CPU second; {report.backend}, {n_workers} worker(s)); "
        f"{report.bytes_per_sample:.0f} bytes/sample stored"
    )
    return report


def _open_manifest(root: Path, identity: dict[str, Any]) -> Manifest:
    """The manifest in ``root`` (a new, empty one when there is none).

    Raises:
        DatasetConfigMismatch: the manifest's identity differs from ``identity`` (the message lists how).
    """
    try:
        manifest = Manifest.load(root)
    except FileNotFoundError:
        manifest = Manifest(identity=identity, plan={})
    if manifest.identity != identity:
        diff = sorted(
            k for k in set(identity) | set(manifest.identity) if identity.get(k) != manifest.identity.get(k)
        )
        detail = ""
        if "generation" in diff:
            old, new = manifest.identity.get("generation", {}), identity["generation"]
            detail = ": " + ", ".join(
                f"{k} {old.get(k)!r} -> {new.get(k)!r}"
                for k in sorted(set(old) | set(new))
                if old.get(k) != new.get(k)
            )
        raise DatasetConfigMismatch(
            f"{root} holds a dataset generated with a different configuration ({', '.join(diff)}{detail}); "
            "use another directory or delete this one"
        )
    return manifest


def _plan_tasks(
    root: Path, manifest: Manifest, report: GenerationReport, say: Callable[[str], None]
) -> list[tuple[str, int]]:
    """The (split, index) shards of the plan still to generate; verified ones are kept in ``report``.

    A recorded shard that fails verification is dropped from the manifest until it is generated again.
    """
    tasks: list[tuple[str, int]] = []
    for split, n in manifest.plan.items():
        recs = manifest.shards.setdefault(split, {})
        for index in range(n):
            rec = recs.get(index)
            problem = "not generated yet" if rec is None else verify_shard(root, rec)
            if problem is None:
                report.kept.append((split, index))
                continue
            if rec is not None:
                report.regenerated[f"{split}/{index}"] = problem
                say(f"shard {split}/{index}: {problem}; regenerating")
                del recs[index]  # until regenerated, the shard does not exist
            tasks.append((split, index))
    return tasks


def _run_tasks(
    root: Path,
    tasks: list[tuple[str, int]],
    config: GenerationConfig,
    report: GenerationReport,
    revision: str,
    ray_address: str | None,
    n_workers: int,
    progress: bool,
) -> None:
    """Generates ``tasks`` on the chosen backend, writing each shard and the manifest as it completes."""
    from tqdm import tqdm

    manifest = report.manifest
    total = sum(config.samples_per_shard for _ in tasks)
    bar = tqdm(
        total=total, unit="sample", desc="generating", disable=not progress, smoothing=0.1, dynamic_ncols=True
    )
    t0 = time.perf_counter()
    results: Generator[ShardData, None, None]
    per_shard_progress = ray_address is None and n_workers == 1
    if ray_address is not None:
        report.backend = "ray"
        results = _run_ray(tasks, config, ray_address, n_workers)
    elif n_workers == 1:
        report.backend = "inline"
        results = _run_inline(tasks, config, bar.update)
    else:
        report.backend = "processes"
        results = _run_processes(tasks, config, n_workers)
    # closing(): an error while writing stops the workers now, not when the generator is collected.
    with closing(results), bar:
        for data in results:
            rec = write_shard(root, data, revision)
            manifest.shards[data.split][data.index] = rec
            report.generated.append((data.split, data.index))
            report.wall_seconds = time.perf_counter() - t0
            manifest.extra["last_run"] = {k: v for k, v in report.to_dict().items() if k != "root"}
            manifest.save(root)  # after the shard's files: a record always points at complete files
            if not per_shard_progress:
                bar.update(rec.samples)
            bar.set_postfix(
                shards=f"{len(report.generated)}/{len(tasks)}",
                collisions=sum(manifest.shards[s][i].collisions for s, i in report.generated),
            )
    report.wall_seconds = time.perf_counter() - t0
    manifest.extra["last_run"] = {k: v for k, v in report.to_dict().items() if k != "root"}
    manifest.save(root)


def add_generation_arguments(p: argparse.ArgumentParser) -> None:
    """The generation options (shared with ``latentpilot-train-pipeline``).

    The per-shard settings' flags come from :class:`GenerationConfig` (``configflags``, namespace ``data``);
    a flag given replaces the preset's value. Read them back with :func:`dataset_preset_from_args`.
    """
    p.add_argument(
        "--preset",
        choices=sorted(DATASET_PRESETS),
        default="small",
        help="preset: small (seconds to minutes), full (thesis scale: 100 000 + 20 000 samples), collision "
        "(the mixed worlds of the collision-aware CVAE) (default: small)",
    )
    add_config_flags(p, GenerationConfig, defaults=DATASET_PRESETS["small"].generation, namespace="data")
    p.add_argument(
        "--train-shards", type=int, help="shards of the training split (default: the preset's; small 2)"
    )
    p.add_argument(
        "--val-shards", type=int, help="shards of the validation split (default: the preset's; small 1)"
    )
    p.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    p.add_argument(
        "--ray-address",
        help="run on Ray: auto | HOST:PORT | ray://HOST:PORT | local (default: local processes)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def dataset_preset_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> DatasetPreset:
    """The ``--preset`` with the generation flags of :func:`add_generation_arguments` applied.

    An invalid combination (``GenerationConfig`` refuses it) is a usage error: one line, exit status 2.
    """
    base = DATASET_PRESETS[args.preset]
    generation = config_from_args(parser, args, base=base.generation, namespace="data")
    shards = dict(base.shards)
    if args.train_shards is not None:
        shards["train"] = args.train_shards
    if args.val_shards is not None:
        shards["val"] = args.val_shards
    return DatasetPreset(generation, shards)


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface of ``latentpilot-gen-dataset``."""
    p = argparse.ArgumentParser(
        prog="latentpilot-gen-dataset",
        description="Generate the CVAE's binarised TSDF dataset by flying the simulator (thesis 3.6.1); "
        "resumable. Settings not given keep the --preset's values (the defaults shown are the small preset's).",
    )
    p.add_argument("--out", required=True, help="dataset directory")
    add_generation_arguments(p)
    p.add_argument(
        "--verify", action="store_true", help="only verify an existing dataset and print its summary"
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``latentpilot-gen-dataset``."""
    line_buffered_stdout()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.verify:
        manifest = Manifest.load(args.out)
        bad = {
            f"{r.split}/{r.index}": problem
            for split in manifest.plan
            for r in manifest.records(split)
            if (problem := verify_shard(args.out, r)) is not None
        }
        print(
            json.dumps(
                {"complete": manifest.is_complete(), "bad_shards": bad, "summary": manifest.summary()},
                indent=1,
            )
        )
        return 0 if not bad and manifest.is_complete() else 1
    preset = dataset_preset_from_args(parser, args)
    try:
        report = generate_dataset(
            args.out,
            preset.generation,
            preset.shards,
            workers=args.workers,
            ray_address=args.ray_address,
            progress=not args.no_progress,
        )
    except DatasetConfigMismatch as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(report.to_dict(), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
