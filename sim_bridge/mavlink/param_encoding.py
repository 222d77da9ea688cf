"""PX4's parameter protocol encodings: INT32 values bytewise in the float field, PARAM_VALUE, _HASH_CHECK."""

from __future__ import annotations

import struct
import zlib

from pymavlink.dialects.v20 import common as M

from sim_bridge.px4.params import SPECS, Params


def int32_to_float_bytewise(value: int) -> float:
    """PX4's PARAM_VALUE encoding of an INT32: the int's bytes memcpy'd into the float field."""
    return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])


def float_to_int32_bytewise(value: float) -> int:
    """Decodes a bytewise-encoded INT32 from a PARAM_SET float field."""
    return int(struct.unpack("<i", struct.pack("<f", value))[0])


def param_is_int(name: str) -> bool:
    spec = SPECS.get(name)
    return bool(spec is not None and spec.is_int)


def param_value_message(params: Params, name: str) -> M.MAVLink_message:
    """PARAM_VALUE of one parameter, INT32s bytewise-encoded as PX4 sends them."""
    value = params[name]
    if param_is_int(name):
        wire_value = int32_to_float_bytewise(int(value))
        wire_type = M.MAV_PARAM_TYPE_INT32
    else:
        wire_value, wire_type = float(value), M.MAV_PARAM_TYPE_REAL32
    return M.MAVLink_param_value_message(
        name.encode("ascii"), wire_value, wire_type, len(params), params.index(name)
    )


def param_hash(params: Params) -> int:
    """The _HASH_CHECK value QGroundControl caches parameters by: a CRC32 over names and values."""
    crc = 0
    for name in params:
        crc = zlib.crc32(name.encode("ascii") + struct.pack("<f", params[name]), crc)
    return int(struct.unpack("<i", struct.pack("<I", crc & 0xFFFFFFFF))[0])
