"""The semantic rules a model contract obeys: ranges, the fields each role states, the observation layout.

``ModelContract.__post_init__`` runs ``validate``, so a contract object that exists is a valid one; the JSON
reader (``onboard.contract_json``) only checks types and goes through the constructor.
"""

from __future__ import annotations

import itertools
import json
import math
from typing import TYPE_CHECKING

from onboard.contract_specs import (
    ACTION_ACTIVATIONS,
    CONTRACT_VERSION,
    OBSERVATION_FRAMES,
    ROLES,
    ActionSpec,
    ContractError,
    NearFieldSpec,
    ObservationSlice,
)

if TYPE_CHECKING:
    from onboard.contract_model import ModelContract

__all__ = ["validate", "validate_near_field"]


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ContractError(message)


def _positive(value: float, where: str) -> None:
    _require(math.isfinite(value) and value > 0, f"{where}: must be > 0, got {value!r}")


def validate(c: ModelContract) -> None:
    """Semantic checks, shared by the constructor and the JSON reader (which goes through the constructor).

    Raises:
        ContractError: naming the first offending field.
    """
    _validate_perception(c)
    _validate_role_fields(c)
    if c.near_field is not None:
        validate_near_field(c.near_field)
    if c.observation is not None:
        _validate_observation(c, c.observation)
    if c.action is not None:
        _validate_action(c.action)
    if c.control_rate_hz is not None:
        _positive(c.control_rate_hz, "control_rate_hz")
    _validate_provenance(c)


def _validate_perception(c: ModelContract) -> None:
    """The fields every role shares: grid, TSDF, LiDAR, latent."""
    _require(c.contract_version == CONTRACT_VERSION, f"contract_version: must be {CONTRACT_VERSION}")
    _require(c.role in ROLES, f"role: must be one of {list(ROLES)}, got {c.role!r}")
    _require(
        len(c.grid_shape) == 3
        and all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in c.grid_shape),
        f"grid_shape: expected 3 positive integers, got {list(c.grid_shape)}",
    )
    _require(
        sorted(c.grid_axes) == ["x", "y", "z"],
        f"grid_axes: expected a permutation of x, y, z, got {list(c.grid_axes)}",
    )
    _positive(c.voxel_size_m, "voxel_size_m")
    _positive(c.truncation_m, "truncation_m")
    _require(
        math.isfinite(c.occupancy_threshold_m) and 0.0 <= c.occupancy_threshold_m <= c.truncation_m,
        f"occupancy_threshold_m: must be in [0, truncation_m={c.truncation_m}], "
        f"got {c.occupancy_threshold_m!r}",
    )
    _require(isinstance(c.unknown_is_occupied, bool), "unknown_is_occupied: expected true or false")
    _require(bool(c.lidar.name), "lidar.name: must not be empty")
    _require(c.lidar.rows > 0, f"lidar.rows: must be > 0, got {c.lidar.rows!r}")
    _require(c.lidar.columns > 0, f"lidar.columns: must be > 0, got {c.lidar.columns!r}")
    lo, hi = c.lidar.vertical_fov_deg
    _require(
        -90.0 <= lo < hi <= 90.0,
        f"lidar.vertical_fov_deg: expected -90 <= low < high <= 90, got [{lo}, {hi}]",
    )
    _positive(c.lidar.rate_hz, "lidar.rate_hz")
    _require(c.latent_size > 0, f"latent_size: must be > 0, got {c.latent_size!r}")


def _validate_role_fields(c: ModelContract) -> None:
    """An agent states its observation, action and rate; the encoder and decoder state none of them."""
    if c.role == "agent":
        _require(
            c.observation is not None, "observation: an agent contract must state its observation layout"
        )
        _require(c.action is not None, "action: an agent contract must state its action layout")
        _require(
            c.control_rate_hz is not None, "control_rate_hz: an agent contract must state its control rate"
        )
    else:
        for name, value in (
            ("observation", c.observation),
            ("action", c.action),
            ("control_rate_hz", c.control_rate_hz),
            ("near_field", c.near_field),
        ):
            _require(
                value is None, f"{name}: only an agent contract states it (role is {c.role!r}); use null"
            )


def _validate_observation(c: ModelContract, observation: tuple[ObservationSlice, ...]) -> None:
    """Known slice names, each once, with the size and frame its name implies; ``latent`` among them."""
    _require(len(observation) > 0, "observation: must list at least one slice")
    seen: set[str] = set()
    for i, s in enumerate(observation):
        where = f"observation[{i}]"
        _require(
            s.name in OBSERVATION_FRAMES,
            f"{where}.name: unknown observation {s.name!r} (known: {', '.join(OBSERVATION_FRAMES)})",
        )
        _require(s.name not in seen, f"{where}.name: {s.name!r} appears twice")
        seen.add(s.name)
        _validate_slice_size(c, s, where)
        _require(
            math.isfinite(s.scale) and s.scale != 0.0,
            f"{where}.scale: must be finite and non-zero, got {s.scale!r}",
        )
        expected_frame = OBSERVATION_FRAMES[s.name]
        _require(
            s.frame == expected_frame,
            f"{where}.frame: {s.name!r} is in frame {expected_frame!r}, got {s.frame!r}",
        )
    _require("latent" in seen, "observation: must contain the 'latent' slice")
    _require(
        c.near_field is None or "near_field" in seen,
        "near_field: the spec is set but the observation has no 'near_field' slice",
    )


def _validate_slice_size(c: ModelContract, s: ObservationSlice, where: str) -> None:
    if s.name == "latent_history":
        _require(
            isinstance(s.size, int) and s.size > 0 and s.size % c.latent_size == 0,
            f"{where}.size: 'latent_history' holds whole latents (a positive multiple of "
            f"latent_size {c.latent_size}), got {s.size!r}",
        )
    elif s.name == "near_field":
        _require(
            c.near_field is not None,
            f"{where}: a 'near_field' slice needs the contract's 'near_field' spec",
        )
        expected = c.near_field.size if c.near_field is not None else -1
        _require(
            s.size == expected,
            f"{where}.size: 'near_field' has size {expected} (sectors x bands), got {s.size!r}",
        )
    else:
        expected_size = c.latent_size if s.name == "latent" else 3
        _require(
            s.size == expected_size,
            f"{where}.size: {s.name!r} has size {expected_size}, got {s.size!r}",
        )


def _validate_action(action: ActionSpec) -> None:
    _require(action.size == 3, f"action.size: must be 3 (an acceleration), got {action.size!r}")
    _require(
        action.activation in ACTION_ACTIVATIONS,
        f"action.activation: must be one of {list(ACTION_ACTIVATIONS)}, got {action.activation!r}",
    )
    _positive(action.a_max_m_s2, "action.a_max_m_s2")
    _require(action.frame == "ENU", f"action.frame: must be 'ENU', got {action.frame!r}")


def _validate_provenance(c: ModelContract) -> None:
    _require(isinstance(c.code_revision, str), "code_revision: expected a string")
    for k, v in c.metrics.items():
        _require(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v),
            f"metrics.{k}: expected a finite number, got {v!r}",
        )
    try:
        json.dumps(dict(c.training), allow_nan=False)
    except (TypeError, ValueError, RecursionError) as e:
        raise ContractError(f"training: must be JSON-serialisable without NaN/inf: {e}") from e


def validate_near_field(nf: NearFieldSpec) -> None:
    """Positive sector count, band edges increasing from -90 to 90 degrees, positive range."""
    _require(
        isinstance(nf.azimuth_sectors, int)
        and not isinstance(nf.azimuth_sectors, bool)
        and nf.azimuth_sectors > 0,
        f"near_field.azimuth_sectors: must be a positive integer, got {nf.azimuth_sectors!r}",
    )
    edges = nf.elevation_edges_deg
    _require(
        len(edges) >= 2
        and all(math.isfinite(e) for e in edges)
        and edges[0] == -90.0
        and edges[-1] == 90.0
        and all(a < b for a, b in itertools.pairwise(edges)),
        f"near_field.elevation_edges_deg: must increase from -90 to 90, got {list(edges)}",
    )
    _positive(nf.range_m, "near_field.range_m")


# ----------------------------------------------------------------------------------------------------
# ONNX metadata
# ----------------------------------------------------------------------------------------------------
