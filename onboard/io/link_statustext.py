"""MAVLink 2 STATUSTEXT chunking: long texts split into 50-character chunks going out, reassembled coming in.

A text of 50 characters or more goes out as chunks sharing a non-zero ``id``, numbered by ``chunk_seq``; every
chunk but the last fills all 50 characters (a text that ends on a chunk boundary gets an empty last chunk).
Coming in, a text is complete at its short chunk, or when its chunks stop arriving for 2 s; what a peer
streaming full-length chunks can make us hold is bounded.
"""

from __future__ import annotations

from typing import Any, Final

from onboard.messages import StatusText

__all__ = ["STATUSTEXT_LEN", "StatusTextAssembler", "split_statustext"]

STATUSTEXT_LEN: Final = 50
_STATUSTEXT_CHUNK_TIMEOUT_S: Final = 2.0
# chunk_seq is a uint8, so no genuine text has more chunks; and a few texts in flight at once is plenty. Both
# bound what a peer streaming full-length chunks can make us hold.
_STATUSTEXT_MAX_CHUNKS: Final = 256
_STATUSTEXT_MAX_OPEN: Final = 16


def split_statustext(data: bytes) -> list[bytes]:
    """Splits an encoded text of at least 50 bytes into the chunks one STATUSTEXT ``id`` carries (at most 256)."""
    chunks = [data[i : i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
    if len(chunks[-1]) == STATUSTEXT_LEN:
        chunks.append(b"")  # a full last chunk would not say it is the last
    return chunks[:_STATUSTEXT_MAX_CHUNKS]


class StatusTextAssembler:
    """Reassembles chunked STATUSTEXTs from one sender.

    Attributes:
        chunks: Texts in progress: chunk id -> (severity, parts so far, local time of the first chunk).
    """

    def __init__(self) -> None:
        self.chunks: dict[int, tuple[int, list[str], float]] = {}

    def add(self, msg: Any, now: float, out: list[StatusText]) -> None:
        """Takes one STATUSTEXT message; appends to ``out`` every text it completes (or pushes out)."""
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
        text = text.split("\x00", 1)[0]
        chunk_id = int(getattr(msg, "id", 0))
        if chunk_id == 0:
            out.append(StatusText(int(msg.severity), text, now))
            return
        if chunk_id not in self.chunks and len(self.chunks) >= _STATUSTEXT_MAX_OPEN:
            oldest = next(iter(self.chunks))
            severity, parts, _ = self.chunks.pop(oldest)
            out.append(StatusText(severity, "".join(parts), now))
        # The start time stays that of the first chunk, so a never-ending text still expires.
        severity, parts, started = self.chunks.get(chunk_id, (int(msg.severity), [], now))
        parts.append(text)
        # MAVLink 2 chunking: every chunk but the last fills all 50 characters.
        if len(text) < STATUSTEXT_LEN or len(parts) >= _STATUSTEXT_MAX_CHUNKS:
            self.chunks.pop(chunk_id, None)
            out.append(StatusText(severity, "".join(parts), now))
        else:
            self.chunks[chunk_id] = (severity, parts, started)

    def expire(self, now: float, out: list[StatusText]) -> None:
        """Appends to ``out``, as they stand, the texts whose first chunk is more than 2 s old."""
        for chunk_id, (severity, parts, t) in list(self.chunks.items()):
            if now - t > _STATUSTEXT_CHUNK_TIMEOUT_S:
                del self.chunks[chunk_id]
                out.append(StatusText(severity, "".join(parts), now))
