"""On-disk layout of a generated dataset: atomic shard files, the manifest, verification and the memmap loader.

Layout of a dataset directory::

    manifest.json                 # identity (configs), plan, one record per finished shard, totals
    train/shard-00000.occ.npy     # uint8 (samples, 8192): bit-packed occupancy, one row per sample
    val/shard-00000.occ.npy
    val/shard-00000.obs.npy       # optional: bit-packed observed mask (weight > 0), same shape
    val/shard-00000.ids.npy       # optional (with the mask, format 2): object-id grids, zlib per sample
    val/shard-00000.cls.npy       # optional: object-class grids, same encoding

Object labels (format 2): per sample two uint8 (Z, Y, X) grids, the object id (0 none, else 1 + the index of
the primitive in ``World.obstacle_primitives()``) and its ``training.cvae.metrics.ObstacleClass`` code, see
``training.dataset.generate``. They are mostly zeros, so each sample's grid is zlib-compressed on its own
(:func:`pack_label_grids`): a ``.npy`` file holding one flat uint8 array, an offset table of ``samples + 1``
little-endian int64 (relative to the end of the table) followed by the streams, so the loader memory-maps it
and decompresses only the rows of a batch. Format 1 datasets (no label files) still open; their labels are
None.

Crash safety: every file is written to a temporary name in the same directory, fsynced and moved into place
with ``os.replace`` (atomic on POSIX), and the directory is fsynced, so a reader sees either the old file or
the whole new one. A shard counts as finished only once its record (with the sha256 of each file) is in the
manifest, which is itself replaced atomically after every shard. A shard file without a record (the writer
died between the two replaces), with a wrong checksum (truncated, bit rot, edited) or missing is regenerated
on resume and refused by the loader; it is never used.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from training.atomic import atomic_write_bytes
from training.dataset.packing import GRID_SHAPE_ZYX, packed_size, unpack_grids

MANIFEST = "manifest.json"
MANIFEST_FORMAT = 2
"""Format written. 2: shard records may carry object-label files (``object_ids``, ``object_classes``)."""
READABLE_MANIFEST_FORMATS = (1, 2)
"""Formats read: a format 1 manifest is a format 2 one without label files."""
LABEL_ZLIB_LEVEL = 3
"""zlib level of the label grids. Measured on corridor samples (both grids): level 1 gives 4.8 KB a sample,
3 gives 3.1 KB at the same 0.4 ms, 6 gives 1.8 KB at 1.2 ms and 9 gives 1.4 KB at 5 ms."""
_CHUNK = 1 << 20


class DatasetIntegrityError(ValueError):
    """A shard's content does not match the manifest (corrupted, truncated or replaced), or a shard is missing."""


class DatasetConfigMismatch(ValueError):
    """A directory holds a dataset generated with a different configuration than the one requested."""


# ----------------------------------------------------------------------------------------------------
# Atomic files and checksums
# ----------------------------------------------------------------------------------------------------


def write_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Writes ``data`` to ``path`` so that a crash leaves either the old file or the complete new one."""
    atomic_write_bytes(path, data)


def npy_bytes(array: npt.NDArray[Any]) -> bytes:
    """The ``.npy`` serialisation of an array (what ``np.save`` writes)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of a byte string."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def remove_stale_temporaries(root: str | os.PathLike[str]) -> list[Path]:
    """Deletes temporary files an interrupted writer left behind (``.NAME.PID.tmp``).

    Returns:
        The paths removed.
    """
    removed = []
    for p in Path(root).rglob(".*.tmp"):
        p.unlink(missing_ok=True)
        removed.append(p)
    return removed


# ----------------------------------------------------------------------------------------------------
# Object-label grids
# ----------------------------------------------------------------------------------------------------

_OFFSET_DTYPE = np.dtype("<i8")


def compress_label_grid(grid: npt.NDArray[np.uint8], level: int = LABEL_ZLIB_LEVEL) -> bytes:
    """One sample's label grid as a zlib stream (C order)."""
    return zlib.compress(np.ascontiguousarray(grid, dtype=np.uint8).tobytes(), level)


def pack_label_streams(streams: Sequence[bytes]) -> npt.NDArray[np.uint8]:
    """Joins per-sample streams of :func:`compress_label_grid` behind their offset table (module docstring).

    Returns:
        uint8 (8 * (N + 1) + total stream bytes,).
    """
    offsets = np.zeros(len(streams) + 1, dtype=_OFFSET_DTYPE)
    np.cumsum([len(b) for b in streams], out=offsets[1:])
    return np.frombuffer(offsets.tobytes() + b"".join(streams), dtype=np.uint8)


def pack_label_grids(grids: npt.NDArray[np.uint8], level: int = LABEL_ZLIB_LEVEL) -> npt.NDArray[np.uint8]:
    """Compresses label grids sample by sample into one flat array (the layout in the module docstring).

    Args:
        grids: uint8 (N, Z, Y, X).
        level: zlib compression level.

    Returns:
        uint8 (8 * (N + 1) + total stream bytes,): the offset table, then the N zlib streams.

    Raises:
        ValueError: wrong dtype or rank.
    """
    if grids.dtype != np.uint8 or grids.ndim != 4:
        raise ValueError(f"label grids must be uint8 (N, Z, Y, X), got {grids.dtype} {grids.shape}")
    return pack_label_streams([compress_label_grid(g, level) for g in grids])


def label_offsets(packed: npt.NDArray[np.uint8], samples: int) -> npt.NDArray[np.int64]:
    """Checks and returns the offset table of :func:`pack_label_grids` output holding ``samples`` grids.

    Returns:
        int64 (samples + 1,): stream ``i`` is ``packed[8 * (samples + 1) + offsets[i] : ... + offsets[i + 1]]``.

    Raises:
        DatasetIntegrityError: not a 1-D uint8 array with a consistent table for that many samples.
    """
    head = 8 * (samples + 1)
    if packed.dtype != np.uint8 or packed.ndim != 1 or samples < 0 or packed.size < head:
        raise DatasetIntegrityError(
            f"label array must be flat uint8 with a {head}-byte offset table, got {packed.dtype} {packed.shape}"
        )
    offsets = np.frombuffer(np.asarray(packed[:head]).tobytes(), dtype=_OFFSET_DTYPE).astype(np.int64)
    if offsets[0] != 0 or np.any(np.diff(offsets) < 0) or offsets[-1] != packed.size - head:
        raise DatasetIntegrityError("label array offset table is inconsistent with its length")
    return offsets


def unpack_label_rows(
    packed: npt.NDArray[np.uint8],
    offsets: npt.NDArray[np.int64],
    rows: npt.ArrayLike,
    grid_shape: tuple[int, int, int] = GRID_SHAPE_ZYX,
    out: npt.NDArray[np.uint8] | None = None,
) -> npt.NDArray[np.uint8]:
    """Decompresses some rows of :func:`pack_label_grids` output.

    Args:
        packed: the flat array (a memory map works: only the rows' bytes are read).
        offsets: its :func:`label_offsets`.
        rows: sample indices.
        grid_shape: (Z, Y, X).
        out: optional uint8 (len(rows), Z, Y, X) destination.

    Returns:
        uint8 (len(rows), Z, Y, X).

    Raises:
        DatasetIntegrityError: a stream does not decompress to one grid.
    """
    r = np.asarray(rows, dtype=np.intp).reshape(-1)
    if out is None:
        out = np.empty((r.size, *grid_shape), dtype=np.uint8)
    size = math.prod(grid_shape)
    head = 8 * len(offsets)
    for n, row in enumerate(r):
        start, stop = head + int(offsets[row]), head + int(offsets[row + 1])
        try:
            raw = zlib.decompress(np.asarray(packed[start:stop]).tobytes())
        except zlib.error as e:
            raise DatasetIntegrityError(f"label row {int(row)} does not decompress: {e}") from e
        if len(raw) != size:
            raise DatasetIntegrityError(f"label row {int(row)} holds {len(raw)} voxels, expected {size}")
        out[n] = np.frombuffer(raw, dtype=np.uint8).reshape(grid_shape)
    return out


# ----------------------------------------------------------------------------------------------------
# Manifest
# ----------------------------------------------------------------------------------------------------


@dataclass
class FileRecord:
    """One file of a shard: path relative to the dataset root, checksum and size."""

    path: str
    sha256: str
    bytes: int


@dataclass
class ShardRecord:
    """Provenance of a finished shard.

    Attributes:
        split: "train", "val" or "test".
        index: shard index.
        samples: rows in the shard.
        occupancy: the packed-occupancy file.
        observed: the packed observed-mask file, if stored.
        object_ids: the object-id grids (:func:`pack_label_grids`), if stored (format 2, observed splits).
        object_classes: the object-class grids, stored together with ``object_ids``.
        world_seeds: layout seed of each contributing episode.
        world_kinds: the world kind of each.
        episode_samples: samples each contributed.
        episodes: episodes flown.
        collisions: episodes ended by a collision.
        frames: LiDAR frames integrated.
        seconds: generation wall time.
        cpu_seconds: generation CPU time (of the worker process).
        label_cpu_seconds: the part of it spent computing and compressing object labels.
        code_revision: revision of the code that generated it.
    """

    split: str
    index: int
    samples: int
    occupancy: FileRecord
    observed: FileRecord | None
    object_ids: FileRecord | None = None
    object_classes: FileRecord | None = None
    world_seeds: list[int] = field(default_factory=list)
    world_kinds: list[str] = field(default_factory=list)
    episode_samples: list[int] = field(default_factory=list)
    episodes: int = 0
    collisions: int = 0
    frames: int = 0
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    label_cpu_seconds: float = 0.0
    code_revision: str = "unknown"

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> ShardRecord:
        """Inverse of ``dataclasses.asdict``.

        Raises:
            ValueError: a field is missing, unknown or of the wrong type, or a file path leaves the dataset.
        """
        try:
            data = dict(d)
            data["occupancy"] = _file_record(data["occupancy"])
            for name in ("observed", "object_ids", "object_classes"):
                data[name] = None if data.get(name) is None else _file_record(data[name])
            record = ShardRecord(**data)
        except (KeyError, TypeError) as e:
            raise ValueError(f"malformed shard record: {e!r}") from e
        # A record read back must be usable as written: summary() and the loader do arithmetic on it.
        ints = (record.index, record.samples, record.episodes, record.collisions, record.frames)
        if not (
            isinstance(record.split, str)
            and all(_is_int(v) for v in ints)
            and all(_is_number(v) for v in (record.seconds, record.cpu_seconds, record.label_cpu_seconds))
            and isinstance(record.code_revision, str)
            and isinstance(record.world_seeds, list)
            and all(_is_int(v) for v in record.world_seeds)
            and isinstance(record.world_kinds, list)
            and all(isinstance(v, str) for v in record.world_kinds)
            and isinstance(record.episode_samples, list)
            and all(_is_int(v) for v in record.episode_samples)
            and len(record.world_kinds) == len(record.episode_samples)
            and (record.object_ids is None) == (record.object_classes is None)
        ):
            raise ValueError(f"malformed shard record {record.split!r}/{record.index!r}: wrong field types")
        return record

    def files(self) -> list[FileRecord]:
        """The shard's files."""
        optional = (self.observed, self.object_ids, self.object_classes)
        return [self.occupancy, *(f for f in optional if f is not None)]

    @property
    def has_object_labels(self) -> bool:
        """Whether the shard stores object-id and object-class grids."""
        return self.object_ids is not None and self.object_classes is not None


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _file_record(d: Mapping[str, Any]) -> FileRecord:
    """A FileRecord from the manifest, whose path must stay inside the dataset directory."""
    f = FileRecord(**d)
    if not (isinstance(f.path, str) and isinstance(f.sha256, str) and _is_int(f.bytes)):
        raise ValueError(f"malformed file record {d!r}")
    parts = Path(f.path).parts
    if not parts or Path(f.path).is_absolute() or ".." in parts or len(f.path) > 255:
        raise ValueError(f"shard file path {f.path[:80]!r} is not a relative path inside the dataset")
    return f


def shard_paths(split: str, index: int) -> tuple[str, str]:
    """Relative paths of a shard's occupancy and observed-mask files."""
    return f"{split}/shard-{index:05d}.occ.npy", f"{split}/shard-{index:05d}.obs.npy"


def label_paths(split: str, index: int) -> tuple[str, str]:
    """Relative paths of a shard's object-id and object-class files."""
    return f"{split}/shard-{index:05d}.ids.npy", f"{split}/shard-{index:05d}.cls.npy"


@dataclass
class Manifest:
    """The dataset's single record of identity, plan and finished shards.

    Attributes:
        identity: what makes two datasets interchangeable: the generation, TSDF and LiDAR configurations and
            the grid layout. Resuming with a different identity is refused.
        plan: shards per split requested by the last generation run.
        shards: finished shards, keyed by split then index.
        code_revision: revision of the code of the last generation run.
        extra: free-form run information (timings, backend).
    """

    identity: dict[str, Any]
    plan: dict[str, int]
    shards: dict[str, dict[int, ShardRecord]] = field(default_factory=dict)
    code_revision: str = "unknown"
    extra: dict[str, Any] = field(default_factory=dict)

    def records(self, split: str) -> list[ShardRecord]:
        """Finished shards of a split within the plan, by index."""
        have = self.shards.get(split, {})
        return [have[i] for i in sorted(have) if i < self.plan.get(split, 0)]

    def is_complete(self, split: str | None = None) -> bool:
        """Whether every planned shard (of one split, or all) has a record."""
        splits = [split] if split is not None else list(self.plan)
        return all(len(self.records(s)) == self.plan.get(s, 0) for s in splits)

    def samples(self, split: str) -> int:
        """Samples in the finished planned shards of a split."""
        return sum(r.samples for r in self.records(split))

    def summary(self) -> dict[str, Any]:
        """Per-split counts, world kinds and seeds (for logs and the model card)."""
        out: dict[str, Any] = {}
        for split in self.plan:
            recs = self.records(split)
            kinds: dict[str, int] = {}
            seeds: list[int] = []
            for r in recs:
                for k, n in zip(r.world_kinds, r.episode_samples, strict=True):
                    kinds[k] = kinds.get(k, 0) + n
                seeds.extend(r.world_seeds)
            out[split] = {
                "shards": len(recs),
                "planned_shards": self.plan[split],
                "samples": sum(r.samples for r in recs),
                "samples_by_world_kind": kinds,
                "layouts": len(seeds),
                "world_seed_min": min(seeds) if seeds else None,
                "world_seed_max": max(seeds) if seeds else None,
                "episodes": sum(r.episodes for r in recs),
                "collisions": sum(r.collisions for r in recs),
                "frames": sum(r.frames for r in recs),
                "generation_seconds": sum(r.seconds for r in recs),
                "generation_cpu_seconds": sum(r.cpu_seconds for r in recs),
                "label_cpu_seconds": sum(r.label_cpu_seconds for r in recs),
                "labelled_shards": sum(r.has_object_labels for r in recs),
                "bytes": sum(f.bytes for r in recs for f in r.files()),
            }
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "format": MANIFEST_FORMAT,
            "identity": self.identity,
            "plan": self.plan,
            "complete": self.is_complete(),
            "code_revision": self.code_revision,
            "summary": self.summary(),
            "extra": self.extra,
            "shards": {
                split: {str(i): asdict(r) for i, r in sorted(recs.items())}
                for split, recs in self.shards.items()
            },
        }

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Manifest:
        """Inverse of :meth:`to_dict`."""
        fmt = d.get("format")
        if isinstance(fmt, bool) or fmt not in READABLE_MANIFEST_FORMATS:
            raise ValueError(f"manifest format {fmt!r}, expected one of {READABLE_MANIFEST_FORMATS}")
        shards = {
            split: {int(i): ShardRecord.from_dict(r) for i, r in recs.items()}
            for split, recs in dict(d.get("shards", {})).items()
        }
        return Manifest(
            identity=dict(d["identity"]),
            plan={k: int(v) for k, v in dict(d["plan"]).items()},
            shards=shards,
            code_revision=str(d.get("code_revision", "unknown")),
            extra=dict(d.get("extra", {})),
        )

    def save(self, root: str | os.PathLike[str]) -> None:
        """Writes ``root/manifest.json`` atomically."""
        write_atomic(Path(root) / MANIFEST, (json.dumps(self.to_dict(), indent=1) + "\n").encode())

    @staticmethod
    def load(root: str | os.PathLike[str]) -> Manifest:
        """Reads ``root/manifest.json``.

        Raises:
            FileNotFoundError: there is none.
            ValueError: it is not a manifest of this format.
        """
        path = Path(root) / MANIFEST
        try:
            return Manifest.from_dict(json.loads(path.read_text()))
        except (KeyError, TypeError, AttributeError, OverflowError, RecursionError) as e:
            # A hand-edited or corrupted manifest: refused as "not a manifest", like a wrong format.
            raise ValueError(f"{path}: malformed manifest: {e!r}") from e


def verify_shard(root: str | os.PathLike[str], record: ShardRecord) -> str | None:
    """Checks a shard's files against its record.

    Returns:
        None when every file exists with the recorded size and checksum, else why not.
    """
    for f in record.files():
        p = Path(root) / f.path
        if not p.is_file():
            return f"{f.path} is missing"
        size = p.stat().st_size
        if size != f.bytes:
            return f"{f.path} has {size} bytes, the manifest records {f.bytes} (truncated or replaced)"
        digest = sha256_file(p)
        if digest != f.sha256:
            return (
                f"{f.path} has sha256 {digest[:16]}..., the manifest records {f.sha256[:16]}... (corrupted)"
            )
    return None


# ----------------------------------------------------------------------------------------------------
# Loader
# ----------------------------------------------------------------------------------------------------


class ShardedOccupancyDataset:
    """A split of a generated dataset, memory-mapped shard by shard and unpacked per batch.

    Implements the CVAE trainer's ``OccupancyDataset`` protocol (``__len__``, ``__getitem__(indices)``) and
    ``ObservedMaskDataset`` (``observed_mask``; all True when the split stores no mask, as the trainer's
    ``ArrayDataset`` does). Only the rows of a batch are read from disk: a 100 000-sample split costs a few
    file handles of memory, not 0.8 GB. Where every shard of the split stores object labels
    (``has_object_labels``), :meth:`object_ids` and :meth:`object_classes` return them; otherwise (format 1
    datasets, splits without an observed mask) they return None.

    Args:
        root: the dataset directory.
        split: "train", "val" or "test".
        verify: check every shard's sha256 against the manifest at open (about 1 s per GB).
        allow_incomplete: open a split whose generation has not finished (only its finished shards).

    Raises:
        FileNotFoundError: no manifest.
        DatasetIntegrityError: a shard fails verification, or the split is incomplete and
            ``allow_incomplete`` is False.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str,
        *,
        verify: bool = True,
        allow_incomplete: bool = False,
    ) -> None:
        self.root = Path(root)
        self.split = split
        self.manifest = Manifest.load(self.root)
        if split not in self.manifest.plan:
            raise ValueError(f"{self.root}: no split {split!r}; it has {sorted(self.manifest.plan)}")
        self.records = self.manifest.records(split)
        if not allow_incomplete and not self.manifest.is_complete(split):
            raise DatasetIntegrityError(
                f"{self.root}: split {split!r} has {len(self.records)} of {self.manifest.plan[split]} shards; "
                "rerun the generation to finish it (it resumes)"
            )
        if not self.records:
            raise DatasetIntegrityError(f"{self.root}: split {split!r} has no finished shard")
        try:
            nz, ny, nx = (int(v) for v in self.manifest.identity.get("grid_shape_zyx", GRID_SHAPE_ZYX))
        except (TypeError, ValueError, OverflowError) as e:  # OverflowError: int(inf)
            raise DatasetIntegrityError(f"{self.root}: manifest grid_shape_zyx is not 3 integers: {e}") from e
        # The upper bound keeps packed_size's float division finite (no real grid comes near it).
        if min(nz, ny, nx) <= 0 or nz * ny * nx > 1 << 40:
            raise DatasetIntegrityError(
                f"{self.root}: manifest grid_shape_zyx {[nz, ny, nx]} is not positive"
            )
        self.grid_shape: tuple[int, int, int] = (nz, ny, nx)
        row = packed_size(self.grid_shape)
        if verify:
            for r in self.records:
                problem = verify_shard(self.root, r)
                if problem is not None:
                    raise DatasetIntegrityError(
                        f"{self.root}: shard {split}/{r.index} failed verification: {problem}; rerun the generation "
                        "on this directory to regenerate it"
                    )
        self._occ: list[npt.NDArray[np.uint8]] = []
        self._obs: list[npt.NDArray[np.uint8]] | None = (
            [] if all(r.observed is not None for r in self.records) else None
        )
        for r in self.records:
            occ = np.load(self.root / r.occupancy.path, mmap_mode="r", allow_pickle=False)
            if occ.dtype != np.uint8 or occ.shape != (r.samples, row):
                raise DatasetIntegrityError(
                    f"{r.occupancy.path}: expected uint8 ({r.samples}, {row}), got {occ.dtype} {occ.shape}"
                )
            self._occ.append(occ)
            if self._obs is not None:
                assert r.observed is not None
                obs = np.load(self.root / r.observed.path, mmap_mode="r", allow_pickle=False)
                if obs.dtype != np.uint8 or obs.shape != occ.shape:
                    raise DatasetIntegrityError(
                        f"{r.observed.path}: expected uint8 {occ.shape}, got {obs.dtype} {obs.shape}"
                    )
                self._obs.append(obs)
        # Labels only where every shard has them: a batch must not be labelled in one shard and not the next.
        self._ids: list[tuple[npt.NDArray[np.uint8], npt.NDArray[np.int64]]] | None = None
        self._cls: list[tuple[npt.NDArray[np.uint8], npt.NDArray[np.int64]]] | None = None
        if all(r.has_object_labels for r in self.records):
            self._ids, self._cls = [], []
            for r in self.records:
                assert r.object_ids is not None and r.object_classes is not None
                self._ids.append(self._open_labels(r.object_ids, r.samples))
                self._cls.append(self._open_labels(r.object_classes, r.samples))
        self._offsets = np.cumsum([0] + [r.samples for r in self.records], dtype=np.int64)

    def _open_labels(
        self, f: FileRecord, samples: int
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.int64]]:
        packed = np.load(self.root / f.path, mmap_mode="r", allow_pickle=False)
        try:
            return packed, label_offsets(packed, samples)
        except DatasetIntegrityError as e:
            raise DatasetIntegrityError(f"{f.path}: {e}") from e

    def __len__(self) -> int:
        """Number of samples."""
        return int(self._offsets[-1])

    @property
    def has_observed_mask(self) -> bool:
        """Whether the split stores observed masks."""
        return self._obs is not None

    def _check_index(self, index: npt.ArrayLike) -> npt.NDArray[np.intp]:
        idx = np.asarray(index, dtype=np.intp).reshape(-1)
        n = len(self)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"indices must be in [0, {n}), got [{idx.min()}, {idx.max()}]")
        return idx

    def _gather(self, arrays: list[npt.NDArray[np.uint8]], index: npt.ArrayLike) -> npt.NDArray[np.uint8]:
        idx = self._check_index(index)
        out = np.empty((idx.size, *self.grid_shape), dtype=np.uint8)
        shard = np.searchsorted(self._offsets, idx, side="right") - 1
        for s in np.unique(shard):
            sel = np.flatnonzero(shard == s)
            rows = idx[sel] - self._offsets[s]
            # Fancy indexing a memmap reads just those rows; sorted rows read the file front to back.
            out[sel] = unpack_grids(np.asarray(arrays[s][rows]), self.grid_shape)
        return out

    def __getitem__(self, index: npt.ArrayLike) -> npt.NDArray[np.uint8]:
        """Grids at ``index`` (any order, repeats allowed), uint8 (len(index), Z, Y, X) of 0/1."""
        return self._gather(self._occ, index)

    def observed_mask(self, index: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """True where the voxel had been observed (all True when the split stores no mask)."""
        if self._obs is None:
            return np.ones((np.asarray(index).size, *self.grid_shape), dtype=bool)
        return self._gather(self._obs, index).astype(bool)

    @property
    def has_object_labels(self) -> bool:
        """Whether every shard of the split stores object-id and object-class grids."""
        return self._ids is not None

    def _gather_labels(
        self, labels: list[tuple[npt.NDArray[np.uint8], npt.NDArray[np.int64]]], index: npt.ArrayLike
    ) -> npt.NDArray[np.uint8]:
        idx = self._check_index(index)
        out = np.empty((idx.size, *self.grid_shape), dtype=np.uint8)
        shard = np.searchsorted(self._offsets, idx, side="right") - 1
        for s in np.unique(shard):
            sel = np.flatnonzero(shard == s)
            packed, offsets = labels[s]
            out[sel] = unpack_label_rows(packed, offsets, idx[sel] - self._offsets[s], self.grid_shape)
        return out

    def object_ids(self, index: npt.ArrayLike) -> npt.NDArray[np.uint8] | None:
        """Object ids at ``index``, uint8 (len(index), Z, Y, X), or None without labels.

        0 is no object, else 1 + the index of the primitive in that sample's ``World.obstacle_primitives()``
        (only occupied voxels are labelled; see ``training.dataset.generate``).
        """
        return None if self._ids is None else self._gather_labels(self._ids, index)

    def object_classes(self, index: npt.ArrayLike) -> npt.NDArray[np.uint8] | None:
        """Object classes (``ObstacleClass`` codes, 0 none) at ``index``, like :meth:`object_ids`."""
        return None if self._cls is None else self._gather_labels(self._cls, index)

    def shard_of(self, index: int) -> tuple[ShardRecord, int]:
        """The shard record and row of sample ``index``."""
        s = int(np.searchsorted(self._offsets, index, side="right") - 1)
        return self.records[s], int(index - self._offsets[s])


def open_dataset(
    root: str | os.PathLike[str], splits: Iterable[str] = ("train", "val"), verify: bool = True
) -> dict[str, ShardedOccupancyDataset]:
    """Opens several splits of a dataset (see :class:`ShardedOccupancyDataset`)."""
    return {s: ShardedOccupancyDataset(root, s, verify=verify) for s in splits}
