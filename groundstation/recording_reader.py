"""Reading a flight recording (rerun ``.rrd``) back: what it holds, channel by channel, and its latents.

rerun-sdk's own reader (``rerun.recording.load_recording`` in 0.31, the ``record`` extra's pin;
``rerun.chunk.RrdReader`` in later releases). :func:`summarize` reports, per channel, the rows and the
``flight_time`` span, the ticks, scans, voxel frames and decoded latents, and the events;
``latentpilot-view --summary`` prints it, ``latentpilot-gcs-report`` quotes it, and :func:`read_contents` gives
``groundstation.viewer`` the latents and grid origins it decodes.
"""

from __future__ import annotations

import contextlib
import math
import os
import shlex
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from onboard.recording import layout as L

PROG = "latentpilot-view"
COMPANION_SUFFIX = ".decoded.rrd"
# The recording property the writer stores the grid in.
PROPERTIES_ENTITY = "__properties/latentpilot"
_RECORDING_INFO_ENTITY = "__properties"
INSTALL_HINT = "pip install 'latentpilot[record]' (rerun-sdk)"
_NS_PER_S = 1_000_000_000


class ViewerError(RuntimeError):
    """An expected failure: the CLI prints its message as one line and exits with 2."""


# ------------------------------------------------------------------------------------------ reading


@dataclass(frozen=True, slots=True)
class ChannelSummary:
    """One entity path of a recording.

    Attributes:
        entity_path: the path, as ``onboard.recording.layout`` spells it (no leading slash).
        rows: temporal rows (one per log call; a tick channel written in several column groups has one row
            per group per tick).
        times: distinct ``flight_time`` values among them.
        static_rows: rows without a time (names of series, the airframe, the world's axes).
        first_s: earliest ``flight_time``, s; nan when it has none.
        last_s: latest ``flight_time``, s; nan when it has none.
    """

    entity_path: str
    rows: int
    times: int
    static_rows: int
    first_s: float
    last_s: float


@dataclass(frozen=True, slots=True)
class RecordingSummary:
    """What a recording holds, read without a display.

    Attributes:
        path: the file.
        bytes: its size.
        application_id: rerun's application id.
        recording_id: rerun's recording id (a companion file has the flight's).
        name: the recording's name ("" if none).
        channels: entity path -> its rows and time span (recording properties left out).
        ticks: distinct values of the ``tick`` sequence (control ticks recorded).
        scans: rows of ``perception/latent`` (one per recorded scan).
        voxel_frames: rows of ``world/tsdf/occupied`` (scans whose TSDF voxels were recorded).
        decoded: rows of ``world/decoded`` in this file.
        events: (flight_time s, text) of each ``events`` row, in time order.
        properties: the "latentpilot" recording property (voxel_size_m, grid_shape_zyx, models, ...).
        companion: the summary of ``FLIGHT.decoded.rrd`` beside it, when that exists with the same recording id.
    """

    path: Path
    bytes: int
    application_id: str
    recording_id: str
    name: str
    channels: dict[str, ChannelSummary]
    ticks: int
    scans: int
    voxel_frames: int
    decoded: int
    events: tuple[tuple[float, str], ...]
    properties: dict[str, Any]
    companion: RecordingSummary | None = None

    @property
    def has_decoded(self) -> bool:
        """Decoded latents exist, in this file or its companion."""
        return self.decoded > 0 or (self.companion is not None and self.companion.decoded > 0)

    @property
    def span_s(self) -> tuple[float, float]:
        """(first, last) ``flight_time`` over all channels, s; (nan, nan) for a recording without times."""
        firsts = [c.first_s for c in self.channels.values() if math.isfinite(c.first_s)]
        lasts = [c.last_s for c in self.channels.values() if math.isfinite(c.last_s)]
        return (min(firsts), max(lasts)) if firsts else (math.nan, math.nan)


@dataclass
class RecordingContents:
    """One pass over a recording: the summary's figures, and the latents and grid origins when asked."""

    application_id: str
    recording_id: str
    rows: dict[str, int] = field(default_factory=dict)
    static_rows: dict[str, int] = field(default_factory=dict)
    times_ns: dict[str, list[npt.NDArray[np.int64]]] = field(default_factory=dict)
    ticks: list[npt.NDArray[np.int64]] = field(default_factory=list)
    events: list[tuple[int, str]] = field(default_factory=list)
    properties: dict[str, Any] = field(default_factory=dict)
    name: str = ""
    latents: list[tuple[int, npt.NDArray[np.float32]]] = field(default_factory=list)
    origins: dict[int, tuple[int, int, int]] = field(default_factory=dict)


def import_rerun() -> Any:
    try:
        import rerun
    except ImportError:
        raise ViewerError(f"rerun-sdk is not installed: {INSTALL_HINT}") from None
    return rerun


def check_file(path: Path) -> None:
    if not path.exists():
        raise ViewerError(f"{path}: no such file")
    if not path.is_file():
        raise ViewerError(f"{path}: not a file")


def _unwrap(value: Any) -> Any:
    """A property as the writer gave it: AnyValues store every value as a list, a number as a list of one."""
    single_number = isinstance(value, list) and len(value) == 1 and isinstance(value[0], int | float)
    return value[0] if single_number else value


def _first(cell: Any) -> Any:
    """The single component instance of one row (None for an empty row)."""
    return cell[0] if isinstance(cell, list) and cell else None


def open_chunks(path: Path) -> tuple[str, str, Iterable[Any]]:
    """(application id, recording id, chunks) of the file's first recording, read by rerun-sdk's own reader.

    rerun-sdk 0.31 (the ``record`` extra's pin) reads a file with ``rerun.recording.load_archive`` (the whole
    file, into memory); later releases with ``rerun.chunk.RrdReader`` (chunk by chunk). Both give chunks with
    ``entity_path``, ``num_rows``, ``is_static`` and ``to_record_batch()``.
    """
    import_rerun()
    check_file(path)
    try:
        with warnings.catch_warnings():
            # A file without a footer (a live stream saved by rerun --save) is read by a whole-file scan:
            # rerun warns, but reads it.
            warnings.simplefilter("ignore")
            try:
                from rerun.chunk import RrdReader
            except ImportError:
                from rerun.recording import load_archive

                recordings = load_archive(path).all_recordings()
                if not recordings:
                    raise ViewerError(f"{path}: no rerun recording in it") from None
                first = recordings[0]
                return str(first.application_id()), str(first.recording_id()), first.chunks()
            reader = RrdReader(path)
            entries = reader.recordings()
            if not entries:
                raise ViewerError(f"{path}: no rerun recording in it")
            entry = entries[0]
            return str(entry.application_id), str(entry.recording_id), reader.stream(store=entry)
    except ViewerError:
        raise
    except (RuntimeError, ValueError, OSError) as exc:
        raise ViewerError(f"{path}: not a readable rerun recording ({exc})") from None


def read_contents(path: Path, *, with_latents: bool) -> RecordingContents:
    """Reads every chunk of the file's first recording once (no viewer, no display)."""
    import pyarrow as pa

    application_id, recording_id, chunks = open_chunks(path)
    out = RecordingContents(application_id=application_id, recording_id=recording_id)
    try:
        for chunk in chunks:
            _take(out, chunk, with_latents, pa)
    except (RuntimeError, ValueError, OSError) as exc:
        raise ViewerError(f"{path}: reading stopped part-way ({exc})") from None
    return out


def _take(out: RecordingContents, chunk: Any, with_latents: bool, pa: Any) -> None:
    entity = str(chunk.entity_path).lstrip("/")
    batch = chunk.to_record_batch()
    names = set(batch.schema.names)
    if entity == PROPERTIES_ENTITY:
        for name in names - {"rerun.controls.RowId"}:
            out.properties[name] = _unwrap(_first(batch.column(name).to_pylist()))
        return
    if entity == _RECORDING_INFO_ENTITY:
        if "RecordingInfo:name" in names:
            out.name = str(_first(_first(batch.column("RecordingInfo:name").to_pylist())) or "")
        return
    n = int(chunk.num_rows)
    if chunk.is_static:
        out.static_rows[entity] = out.static_rows.get(entity, 0) + n
        return
    out.rows[entity] = out.rows.get(entity, 0) + n
    if L.TIMELINE not in names:
        return
    # Durations as int64 nanoseconds: pyarrow's timedelta conversion would round them to microseconds.
    t_ns = np.asarray(
        batch.column(L.TIMELINE).cast(pa.int64()).to_numpy(zero_copy_only=False), dtype=np.int64
    )
    out.times_ns.setdefault(entity, []).append(t_ns)
    if L.TICK_SEQUENCE in names:
        out.ticks.append(np.asarray(batch.column(L.TICK_SEQUENCE).to_numpy(zero_copy_only=False), np.int64))
    if entity == L.EVENTS and "TextLog:text" in names:
        for t, cell in zip(t_ns, batch.column("TextLog:text").to_pylist(), strict=True):
            out.events.append((int(t), str(_first(cell) or "")))
    if with_latents:
        _take_latents(out, entity, batch, names, t_ns)


def _take_latents(out: RecordingContents, entity: str, batch: Any, names: set[str], t_ns: Any) -> None:
    """The latent vectors and grid origins of one timed chunk (what decoding needs)."""
    if entity == L.LATENT and "BarChart:values" in names:
        for t, cell in zip(t_ns, batch.column("BarChart:values").to_pylist(), strict=True):
            tensor = _first(cell)
            if tensor is not None:
                out.latents.append((int(t), np.asarray(tensor["buffer"], dtype=np.float32)))
    elif entity == L.GRID_ORIGIN and "origin_index_xyz" in names:
        for t, cell in zip(t_ns, batch.column("origin_index_xyz").to_pylist(), strict=True):
            if cell is not None and len(cell) == 3:
                out.origins[int(t)] = (int(cell[0]), int(cell[1]), int(cell[2]))


def companion_path(path: str | os.PathLike[str]) -> Path:
    """Where the decoded latents of ``FLIGHT.rrd`` go: ``FLIGHT.decoded.rrd`` beside it."""
    p = Path(path)
    stem = p.name[: -len(".rrd")] if p.name.endswith(".rrd") else p.name
    return p.with_name(stem + COMPANION_SUFFIX)


def _summary_of(path: Path, c: RecordingContents, companion: RecordingSummary | None) -> RecordingSummary:
    channels: dict[str, ChannelSummary] = {}
    for entity in sorted(set(c.rows) | set(c.static_rows)):
        parts = c.times_ns.get(entity, [])
        t = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        channels[entity] = ChannelSummary(
            entity_path=entity,
            rows=c.rows.get(entity, 0),
            times=int(np.unique(t).size),
            static_rows=c.static_rows.get(entity, 0),
            first_s=float(t.min()) / _NS_PER_S if t.size else math.nan,
            last_s=float(t.max()) / _NS_PER_S if t.size else math.nan,
        )
    ticks = int(np.unique(np.concatenate(c.ticks)).size) if c.ticks else 0
    return RecordingSummary(
        path=path,
        bytes=path.stat().st_size,
        application_id=c.application_id,
        recording_id=c.recording_id,
        name=c.name,
        channels=channels,
        ticks=ticks,
        scans=c.rows.get(L.LATENT, 0),
        voxel_frames=c.rows.get(L.TSDF_OCCUPIED, 0),
        decoded=c.rows.get(L.DECODED, 0),
        events=tuple((t / _NS_PER_S, text) for t, text in sorted(c.events)),
        properties=dict(c.properties),
        companion=companion,
    )


def summarize(path: str | os.PathLike[str], with_companion: bool = True) -> RecordingSummary:
    """Reads a recording and reports what it holds (no viewer, no display).

    Args:
        path: the ``.rrd`` file.
        with_companion: also summarise ``FLIGHT.decoded.rrd`` beside it, when it has the same recording id.

    Returns:
        The summary.

    Raises:
        ViewerError: the file is missing or not a rerun recording, or rerun-sdk is not installed.
    """
    p = Path(path)
    contents = read_contents(p, with_latents=False)
    companion = None
    cp = companion_path(p)
    if with_companion and not p.name.endswith(COMPANION_SUFFIX) and cp.is_file():
        # An unreadable companion is left out: it is rewritten when the flight is opened.
        with contextlib.suppress(ViewerError):
            other = summarize(cp, with_companion=False)
            if other.recording_id == contents.recording_id:
                companion = other
    return _summary_of(p, contents, companion)


def _fmt_s(v: float) -> str:
    return f"{v:9.3f}" if math.isfinite(v) else "        -"


def format_summary(s: RecordingSummary) -> str:
    """The summary as text, as ``--summary`` prints it."""
    first, last = s.span_s
    lines = [
        f"recording {s.path} ({s.bytes / 1e3:.1f} kB)",
        f"  application {s.application_id!r}, recording id {s.recording_id}"
        + (f", name {s.name!r}" if s.name else ""),
        (
            f"  flight_time {first:.3f} .. {last:.3f} s ({last - first:.3f} s)"
            if math.isfinite(first)
            else "  flight_time: no timed data"
        ),
        f"  ticks {s.ticks}, scans {s.scans}, voxel frames {s.voxel_frames}, decoded latents {s.decoded}"
        + (
            f" (+ {s.companion.decoded} in {s.companion.path.name})"
            if s.companion is not None and s.companion.decoded
            else ""
        ),
    ]
    if "grid_shape_zyx" in s.properties or "voxel_size_m" in s.properties:
        lines.append(
            f"  grid (z, y, x) {s.properties.get('grid_shape_zyx', '?')} of "
            f"{s.properties.get('voxel_size_m', '?')} m voxels"
        )
    if s.properties.get("models"):
        lines.append(f"  models {s.properties['models']}")
    if not s.has_decoded and s.scans:
        lines.append(f"  no decoded latents yet: {PROG} {shlex.quote(str(s.path))} decodes them")
    width = max([len("channel"), *(len(k) for k in s.channels)])
    lines += [
        "",
        f"  {'channel':<{width}}  {'rows':>7} {'times':>7} {'static':>6} {'first s':>9} {'last s':>9}",
    ]
    for c in s.channels.values():
        lines.append(
            f"  {c.entity_path:<{width}}  {c.rows:7d} {c.times:7d} {c.static_rows:6d} "
            f"{_fmt_s(c.first_s)} {_fmt_s(c.last_s)}"
        )
    lines += ["", f"  events ({len(s.events)})"]
    lines += [f"  {t:9.3f} s  {text}" for t, text in s.events]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ decoding
