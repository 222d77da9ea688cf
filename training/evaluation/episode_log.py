"""The evaluation's record of flown episodes, one JSON line each, so that an interrupted run resumes.

``episodes.jsonl`` in the run directory: a first line with the run's identity (the policy kind, the sha256 of
each model file, the episode settings, the code revision), then one line per finished episode: its index in the run, its
:class:`~training.evaluation.harness.EpisodeResult` fields, its timing samples and, for the episodes that are
flown again over the wire, the full-rate path. Each line is flushed and synced before the next episode is
reported, so a kill loses at most the episode in flight; a torn last line (killed mid-write) is dropped.

A run resumed with another identity (other models, other settings) is refused: its episodes would be mixed
with the new ones. Only the number of worker processes may change, because it changes no episode.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

EPISODE_LOG = "episodes.jsonl"


@dataclass
class LoggedEpisode:
    """One finished episode as logged.

    Attributes:
        result: the ``EpisodeResult`` fields.
        timing: per-row timing samples in seconds (the harness's timing rows).
        positions_enu_m: the full-rate path, for the episodes flown again over the wire (else None).
    """

    result: dict[str, Any]
    timing: dict[str, list[float]]
    positions_enu_m: list[list[float]] | None


class EpisodeLog:
    """Appends finished episodes to ``episodes.jsonl`` and reads back those of an interrupted run.

    Args:
        directory: the run directory.
        identity: what makes two runs the same run (JSON-serialisable).
        resume: keep the episodes of an earlier run with this identity; False starts the file again.

    Raises:
        ValueError: the directory holds a log of a run with another identity (and ``resume`` is True).
    """

    def __init__(
        self, directory: str | os.PathLike[str], identity: dict[str, Any], resume: bool = True
    ) -> None:
        self.path = Path(directory) / EPISODE_LOG
        # Through JSON once, so that tuples and lists compare equal to what a file gives back.
        self.identity = json.loads(json.dumps(identity))
        self.done: dict[int, LoggedEpisode] = {}
        if resume and self.path.is_file():
            self._read()
        else:
            self._write_lines([{"identity": self.identity}], mode="w")

    def _read(self) -> None:
        lines = self.path.read_bytes().split(b"\n")
        try:
            head = json.loads(lines[0])["identity"]
        except (ValueError, KeyError, TypeError):
            raise ValueError(
                f"{self.path}: not an evaluation episode log (use another --out or --no-resume)"
            ) from None
        if head != self.identity:
            differ = sorted(k for k in set(head) | set(self.identity) if head.get(k) != self.identity.get(k))
            raise ValueError(
                f"{self.path}: flown with other {', '.join(differ)} than this run; use another --out, or "
                "--no-resume to start it again"
            )
        good = len(lines[0]) + 1
        for raw in lines[1:]:
            try:
                entry = json.loads(raw)
            except ValueError:
                break  # the end, or the line an interrupted write left torn: that episode is flown again
            self.done[int(entry["index"])] = LoggedEpisode(
                entry["result"], entry["timing"], entry["positions_enu_m"]
            )
            good += len(raw) + 1
        with open(self.path, "r+b") as f:  # drop the torn tail, so that appends start on a line of their own
            f.truncate(good)

    def append(self, index: int, episode: LoggedEpisode) -> None:
        """Logs a finished episode, durably, before it is counted as done."""
        self.done[index] = episode
        self._write_lines(
            [
                {
                    "index": index,
                    "result": episode.result,
                    "timing": episode.timing,
                    "positions_enu_m": episode.positions_enu_m,
                }
            ],
            mode="a",
        )

    def _write_lines(self, entries: list[dict[str, Any]], mode: str) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, mode + "b") as f:
            f.write(b"".join(json.dumps(e, allow_nan=True).encode() + b"\n" for e in entries))
            f.flush()
            os.fsync(f.fileno())
