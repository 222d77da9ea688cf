"""Reading a contract's JSON strictly: every field typed and named in the error, unknown keys refused.

``ModelContract.from_dict`` is built of the readers here: one per spec (``lidar_from_json``,
``near_field_from_json``, ``observation_from_json``, ``action_from_json``) over typed scalar readers. Semantic
checks (ranges, cross-field rules) are ``onboard.contract_validation``'s; both raise ``ContractError``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, cast

from onboard.contract_specs import ActionSpec, ContractError, LidarSpec, NearFieldSpec, ObservationSlice

# The keys of each JSON object.
TOP_KEYS = (
    "contract_version",
    "role",
    "grid_shape",
    "grid_axes",
    "voxel_size_m",
    "truncation_m",
    "occupancy_threshold_m",
    "unknown_is_occupied",
    "lidar",
    "latent_size",
    "observation",
    "action",
    "control_rate_hz",
    "training",
    "code_revision",
    "metrics",
)
# Absent in contracts written before the near-field channel existed.
OPTIONAL_TOP_KEYS = ("near_field",)
NEAR_FIELD_KEYS = ("azimuth_sectors", "elevation_edges_deg", "range_m")
LIDAR_KEYS = ("name", "rows", "columns", "vertical_fov_deg", "rate_hz")
SLICE_KEYS = ("name", "size", "scale", "frame")
ACTION_KEYS = ("size", "activation", "a_max_m_s2", "frame")


def reject_constant(name: str) -> float:
    """``json.loads``' ``parse_constant``: NaN and Infinity are not numbers a contract may hold."""
    raise ValueError(f"non-finite number {name} is not allowed")


def check_keys(
    obj: Mapping[str, Any], expected: Sequence[str], where: str, optional: Sequence[str] = ()
) -> None:
    """Refuses an object that lacks one of ``expected`` or holds a key neither expected nor ``optional``."""
    missing = [k for k in expected if k not in obj]
    if missing:
        raise ContractError(
            f"{where}: missing field{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))}"
        )
    unknown = sorted(k for k in obj if k not in expected and k not in optional)
    if unknown:
        raise ContractError(
            f"{where}: unknown field{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}"
        )


def as_object(value: object, where: str) -> dict[str, Any]:
    """A JSON object, or a ``ContractError`` naming ``where``."""
    if not isinstance(value, dict):
        raise ContractError(f"{where}: expected a JSON object, got {type(value).__name__}")
    return value


def as_list(value: object, where: str) -> list[Any]:
    """A JSON array, or a ``ContractError`` naming ``where``."""
    if not isinstance(value, list):
        raise ContractError(f"{where}: expected a JSON array, got {type(value).__name__}")
    return value


def as_int(value: object, where: str) -> int:
    """A JSON integer (not a boolean), or a ``ContractError`` naming ``where``."""
    # bool is an int in Python; a contract saying `true` for a size is a bug, not a 1.
    if isinstance(value, bool) or not isinstance(value, int):
        raise ContractError(f"{where}: expected an integer, got {value!r}")
    return value


def as_float(value: object, where: str) -> float:
    """A finite JSON number (not a boolean), or a ``ContractError`` naming ``where``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ContractError(f"{where}: expected a number, got {value!r}")
    try:
        number = float(value)
    except OverflowError:  # a JSON integer too large for a float
        number = math.inf
    if not math.isfinite(number):
        raise ContractError(f"{where}: expected a finite number, got {value!r}")
    return number


def as_str(value: object, where: str) -> str:
    """A JSON string, or a ``ContractError`` naming ``where``."""
    if not isinstance(value, str):
        raise ContractError(f"{where}: expected a string, got {value!r}")
    return value


def as_bool(value: object, where: str) -> bool:
    """A JSON boolean, or a ``ContractError`` naming ``where``."""
    if not isinstance(value, bool):
        raise ContractError(f"{where}: expected true or false, got {value!r}")
    return value


def int_tuple(value: object, where: str, n: int) -> tuple[int, ...]:
    """An array of exactly ``n`` integers."""
    items = as_list(value, where)
    if len(items) != n:
        raise ContractError(f"{where}: expected {n} integers, got {len(items)}")
    return tuple(as_int(v, f"{where}[{i}]") for i, v in enumerate(items))


def float_tuple(value: object, where: str, n: int) -> tuple[float, ...]:
    """An array of exactly ``n`` finite numbers."""
    items = as_list(value, where)
    if len(items) != n:
        raise ContractError(f"{where}: expected {n} numbers, got {len(items)}")
    return tuple(as_float(v, f"{where}[{i}]") for i, v in enumerate(items))


def str_tuple(value: object, where: str, n: int) -> tuple[str, ...]:
    """An array of exactly ``n`` strings."""
    items = as_list(value, where)
    if len(items) != n:
        raise ContractError(f"{where}: expected {n} strings, got {len(items)}")
    return tuple(as_str(v, f"{where}[{i}]") for i, v in enumerate(items))


def lidar_from_json(value: object) -> LidarSpec:
    """Reads the ``lidar`` object."""
    lidar = as_object(value, "lidar")
    check_keys(lidar, LIDAR_KEYS, "lidar")
    return LidarSpec(
        name=as_str(lidar["name"], "lidar.name"),
        rows=as_int(lidar["rows"], "lidar.rows"),
        columns=as_int(lidar["columns"], "lidar.columns"),
        vertical_fov_deg=cast(
            tuple[float, float], float_tuple(lidar["vertical_fov_deg"], "lidar.vertical_fov_deg", 2)
        ),
        rate_hz=as_float(lidar["rate_hz"], "lidar.rate_hz"),
    )


def observation_from_json(value: object) -> tuple[ObservationSlice, ...] | None:
    """Reads the ``observation`` array (null for non-agent contracts)."""
    if value is None:
        return None
    items = as_list(value, "observation")
    slices = []
    for i, item in enumerate(items):
        where = f"observation[{i}]"
        s = as_object(item, where)
        check_keys(s, SLICE_KEYS, where)
        slices.append(
            ObservationSlice(
                name=as_str(s["name"], f"{where}.name"),
                size=as_int(s["size"], f"{where}.size"),
                scale=as_float(s["scale"], f"{where}.scale"),
                frame=as_str(s["frame"], f"{where}.frame"),
            )
        )
    return tuple(slices)


def action_from_json(value: object) -> ActionSpec | None:
    """Reads the ``action`` object (null for non-agent contracts)."""
    if value is None:
        return None
    a = as_object(value, "action")
    check_keys(a, ACTION_KEYS, "action")
    return ActionSpec(
        size=as_int(a["size"], "action.size"),
        activation=as_str(a["activation"], "action.activation"),
        a_max_m_s2=as_float(a["a_max_m_s2"], "action.a_max_m_s2"),
        frame=as_str(a["frame"], "action.frame"),
    )


def near_field_from_json(value: object) -> NearFieldSpec | None:
    """Reads the optional ``near_field`` object (absent or null: no near field)."""
    if value is None:
        return None
    nf = as_object(value, "near_field")
    check_keys(nf, NEAR_FIELD_KEYS, "near_field")
    edges = as_list(nf["elevation_edges_deg"], "near_field.elevation_edges_deg")
    return NearFieldSpec(
        azimuth_sectors=as_int(nf["azimuth_sectors"], "near_field.azimuth_sectors"),
        elevation_edges_deg=tuple(
            as_float(v, f"near_field.elevation_edges_deg[{i}]") for i, v in enumerate(edges)
        ),
        range_m=as_float(nf["range_m"], "near_field.range_m"),
    )


def metrics_from_json(value: object) -> dict[str, float]:
    """Reads the ``metrics`` object (name -> finite number)."""
    metrics_obj = as_object(value, "metrics")
    return {str(k): as_float(v, f"metrics.{k}") for k, v in metrics_obj.items()}
