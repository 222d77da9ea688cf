"""MAVLink input generation for the parser fuzzers: structured messages with hostile field values, and frames.

Random bytes almost never get past a MAVLink frame's CRC, so most of what a fuzzer feeds the handlers is
built here: a real dialect message (any of ``common``'s, or one of the ids a target cares about) whose fields
take boundary values (NaN, +-inf, float32 extremes, integer limits, out-of-range enums, huge ids, unterminated
strings), packed with a valid CRC by pymavlink itself, then optionally damaged at the frame level (bit flips,
truncation, wrong length, incompat flags, bogus signatures) with the CRC recomputed half of the time, so the
damage reaches the decoder instead of stopping at the checksum.

Everything draws from a ``random.Random``, so the long run (``benchmarks.fuzz_parsers``) is reproducible from
its seed and the hypothesis tests (``tests/fuzz``) drive the same generator through ``st.randoms()``.
"""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Sequence
from typing import Any

from pymavlink.dialects.v20 import common as M

ALL_MSG_IDS: tuple[int, ...] = tuple(sorted(M.mavlink_map))

_F32_MAX = 3.4028234663852886e38
FLOAT_SPECIALS: tuple[float, ...] = (
    math.nan,
    math.inf,
    -math.inf,
    0.0,
    -0.0,
    1.0,
    -1.0,
    0.5,
    2.0,
    1e-45,  # the smallest float32 subnormal
    1e-38,
    1e-6,
    _F32_MAX,
    -_F32_MAX,
    1e30,
    -1e30,
    21196.0,  # PX4's force-arm magic
    6.0,
    65535.0,
    -1e-6,
)

# Integers the handlers branch on: command ids, message ids, PX4 mode words, sentinels.
INTERESTING_INTS: tuple[int, ...] = (
    0,
    1,
    2,
    3,
    4,
    6,
    7,
    8,
    12,
    16,
    20,
    21,
    22,
    30,
    31,
    32,
    33,
    84,
    85,
    127,
    128,
    129,
    148,
    176,
    191,
    242,
    245,
    255,
    256,
    264,
    400,
    410,
    511,
    512,
    520,
    528,
    0x7FFF,
    0x8000,
    0xFFFF,
    0x10000,
    6 << 16,
    (4 << 16) | (3 << 24),
    (4 << 16) | (6 << 24),
    0x7FFFFFFF,
    0x80000000,
    0xFFFFFFFF,
)

_INT_RANGES: dict[str, tuple[int, int]] = {
    "uint8_t": (0, 0xFF),
    "int8_t": (-0x80, 0x7F),
    "uint16_t": (0, 0xFFFF),
    "int16_t": (-0x8000, 0x7FFF),
    "uint32_t": (0, 0xFFFFFFFF),
    "int32_t": (-0x80000000, 0x7FFFFFFF),
    "uint64_t": (0, 0xFFFFFFFFFFFFFFFF),
    "int64_t": (-0x8000000000000000, 0x7FFFFFFFFFFFFFFF),
}


def fuzz_float(rng: random.Random) -> float:
    """A float32-representable value, biased to the ones parsers get wrong."""
    r = rng.random()
    if r < 0.45:
        return rng.choice(FLOAT_SPECIALS)
    if r < 0.7:
        return rng.uniform(-10.0, 10.0)
    if r < 0.85:
        return float(rng.randint(-300, 300))
    # Any bit pattern: NaNs with payloads, subnormals, huge exponents.
    return float(struct.unpack("<f", rng.randbytes(4))[0])


def fuzz_int(rng: random.Random, ctype: str) -> int:
    """An integer in the C type's range, biased to limits and to values the handlers branch on."""
    lo, hi = _INT_RANGES[ctype]
    r = rng.random()
    if r < 0.35:
        v = rng.choice(INTERESTING_INTS)
    elif r < 0.55:
        v = rng.choice((lo, hi, lo + 1, hi - 1, 0, -1))
    elif r < 0.8:
        v = rng.randint(0, 300)
    else:
        v = rng.randint(lo, hi)
    return min(max(v, lo), hi)


def fuzz_chars(rng: random.Random, length: int, words: Sequence[str] = ()) -> bytes:
    """A char[length] value: a known word, random bytes (NUL, high bytes, no terminator) or a full field."""
    r = rng.random()
    if words and r < 0.4:
        raw = rng.choice(words).encode("ascii", "replace")
    elif r < 0.6:
        raw = bytes(rng.choice((0x41, 0x7E, 0x00, 0xFF, 0xC3)) for _ in range(length))
    else:
        raw = rng.randbytes(rng.randint(0, length))
    return raw[:length]


def build_message(
    rng: random.Random,
    msg_id: int,
    words: Sequence[str] = (),
    overrides: dict[str, Any] | None = None,
) -> M.MAVLink_message:
    """Builds a message of ``msg_id`` with every field fuzzed (``overrides`` pins some, e.g. target ids)."""
    cls = M.mavlink_map[msg_id]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    values: list[Any] = []
    for name, ctype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        if overrides and name in overrides:
            values.append(overrides[name])
            continue
        n = lengths.get(name, 0)
        if ctype == "char":
            values.append(fuzz_chars(rng, max(n, 1), words))
        elif ctype in ("float", "double"):
            values.append([fuzz_float(rng) for _ in range(n)] if n else fuzz_float(rng))
        else:
            values.append([fuzz_int(rng, ctype) for _ in range(n)] if n else fuzz_int(rng, ctype))
    return cls(*values)


def pack(
    msg: M.MAVLink_message,
    src_system: int,
    src_component: int,
    seq: int = 0,
    signing_key: bytes | None = None,
    link_id: int = 0,
    timestamp: int = 0,
) -> bytes:
    """Packs a message as MAVLink 2 with a valid CRC (and a signature when ``signing_key`` is given)."""
    mav = M.MAVLink(None, srcSystem=src_system & 0xFF, srcComponent=src_component & 0xFF)
    mav.seq = seq & 0xFF
    if signing_key is not None:
        mav.signing.secret_key = signing_key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id & 0xFF
        mav.signing.timestamp = timestamp
    return bytes(msg.pack(mav))


def fix_crc(frame: bytearray) -> bytearray:
    """Recomputes a MAVLink 2 frame's CRC in place (after its header or payload was changed)."""
    if len(frame) < 12 or frame[0] != M.PROTOCOL_MARKER_V2:
        return frame
    end = M.HEADER_LEN_V2 + frame[1]
    if len(frame) < end + 2:
        return frame
    cls = M.mavlink_map.get(frame[7] | (frame[8] << 8) | (frame[9] << 16))
    if cls is None:
        return frame
    crc = M.x25crc(frame[1:end])
    crc.accumulate(bytearray([cls.crc_extra]))
    frame[end : end + 2] = struct.pack("<H", crc.crc)
    return frame


def mutate_frame(rng: random.Random, frame: bytes) -> bytes:
    """Damages one packed frame: bit flips, length lies, truncation, flags, trailer; CRC fixed half the time."""
    buf = bytearray(frame)
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(8)
        if op == 0 and buf:  # flip a bit anywhere
            i = rng.randrange(len(buf))
            buf[i] ^= 1 << rng.randrange(8)
        elif op == 1 and len(buf) > M.HEADER_LEN_V2:  # overwrite a payload byte
            i = rng.randrange(M.HEADER_LEN_V2, len(buf))
            buf[i] = rng.choice((0x00, 0xFF, 0x7F, 0x80, rng.randrange(256)))
        elif op == 2 and len(buf) > 2:  # claim another payload length
            buf[1] = rng.choice((0, 1, 255, max(buf[1] - 1, 0), min(buf[1] + 1, 255), rng.randrange(256)))
        elif op == 3 and len(buf) > 2:  # incompat flags: signed without a trailer, unknown bits
            buf[2] = rng.choice((0x01, 0x02, 0x80, 0xFF, buf[2] ^ 0x01))
        elif op == 4:  # truncate (a partial frame at the end of a datagram)
            del buf[rng.randrange(len(buf) + 1) :]
        elif op == 5 and len(buf) > 9:  # another message id: the payload is decoded as a different message
            new_id = rng.choice(ALL_MSG_IDS)
            buf[7:10] = bytes((new_id & 0xFF, (new_id >> 8) & 0xFF, new_id >> 16))
        elif op == 6 and len(buf) > 2:  # a signature trailer with a random or extreme timestamp
            buf[2] |= 0x01
            buf += bytes([rng.randrange(256)]) + _timestamp_bytes(rng) + rng.randbytes(6)
        else:  # junk around the frame
            buf = (
                bytearray(rng.randbytes(rng.randint(0, 4)))
                + buf
                + bytearray(rng.randbytes(rng.randint(0, 4)))
            )
    if rng.random() < 0.5:
        fix_crc(buf)
    return bytes(buf)


def _timestamp_bytes(rng: random.Random) -> bytes:
    ts = rng.choice((0, 1, (1 << 48) - 1, rng.randrange(1 << 48), rng.randrange(1 << 40)))
    return ts.to_bytes(6, "little")


def fuzz_datagram(
    rng: random.Random,
    msg_ids: Sequence[int],
    sources: Sequence[tuple[int, int]],
    words: Sequence[str] = (),
    overrides_for: dict[int, dict[str, Any]] | None = None,
    signing_keys: Sequence[bytes] = (),
    signed_sources: Sequence[tuple[int, int, int]] = (),
) -> bytes:
    """One UDP payload for a MAVLink parser: 1-4 pieces of structured messages, damaged frames and junk.

    Args:
        rng: the random source.
        msg_ids: the message ids the target handles (drawn most of the time; any dialect id otherwise).
        sources: (system, component) pairs the target listens to (drawn most of the time).
        words: strings worth putting into char[] fields (parameter names, health names...).
        overrides_for: per message id, fields pinned to a value drawn from a list (e.g. target ids).
        signing_keys: keys to sign with besides random ones (a wrong key, or none, is the usual case).
        signed_sources: (link id, system, component) streams worth forging signatures on.

    Returns:
        The datagram.
    """
    pieces: list[bytes] = []
    for _ in range(rng.choice((1, 1, 1, 2, 3, 4))):
        r = rng.random()
        if r < 0.08:
            pieces.append(rng.randbytes(rng.randint(0, 300)))
            continue
        msg_id = rng.choice(msg_ids) if msg_ids and rng.random() < 0.8 else rng.choice(ALL_MSG_IDS)
        pinned: dict[str, Any] = {}
        for field, choices in (overrides_for or {}).get(msg_id, {}).items():
            if rng.random() < 0.8:
                pinned[field] = rng.choice(choices)
        try:
            msg = build_message(rng, msg_id, words, pinned)
        except (TypeError, ValueError, struct.error):
            # A dialect message whose constructor refuses a drawn value; draw junk instead.
            pieces.append(rng.randbytes(rng.randint(0, 64)))
            continue
        if sources and rng.random() < 0.85:
            sysid, compid = rng.choice(sources)
        else:
            sysid, compid = rng.randrange(256), rng.randrange(256)
        key: bytes | None = None
        link_id = 0
        timestamp = 0
        if rng.random() < 0.15:
            key = rng.choice(signing_keys) if signing_keys and rng.random() < 0.2 else rng.randbytes(32)
            if signed_sources and rng.random() < 0.7:
                link_id, sysid, compid = rng.choice(signed_sources)
            else:
                link_id = rng.randrange(256)
            timestamp = int.from_bytes(_timestamp_bytes(rng), "little")
        try:
            frame = pack(msg, sysid, compid, rng.randrange(256), key, link_id, timestamp)
        except (struct.error, OverflowError, TypeError, ValueError):
            pieces.append(rng.randbytes(rng.randint(0, 64)))
            continue
        if rng.random() < 0.35:
            frame = mutate_frame(rng, frame)
        pieces.append(frame)
    return b"".join(pieces)
