"""``ModelContract``: the contract one ONNX file carries, its JSON form and back (``onboard.contract`` re-exports
it; the semantics are in that module's docstring).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, cast

from onboard.contract_json import (
    OPTIONAL_TOP_KEYS,
    TOP_KEYS,
    action_from_json,
    as_bool,
    as_float,
    as_int,
    as_object,
    as_str,
    check_keys,
    int_tuple,
    lidar_from_json,
    metrics_from_json,
    near_field_from_json,
    observation_from_json,
    reject_constant,
    str_tuple,
)
from onboard.contract_specs import (
    CONTRACT_VERSION,
    ROLES,
    ActionSpec,
    ContractError,
    LidarSpec,
    NearFieldSpec,
    ObservationSlice,
    Role,
)
from onboard.contract_validation import validate

__all__ = ["ModelContract"]


@dataclass(frozen=True)
class ModelContract:
    """The contract one ONNX file carries. See ``onboard.contract``'s docstring for the semantics.

    Attributes:
        role: "encoder", "agent" or "decoder".
        contract_version: the schema version (``CONTRACT_VERSION``).
        grid_shape: occupancy grid shape, in ``grid_axes`` order.
        grid_axes: axis order of the grid, ("z", "y", "x").
        voxel_size_m: edge of one voxel.
        truncation_m: TSDF truncation distance.
        occupancy_threshold_m: distances below this are occupied.
        unknown_is_occupied: unobserved voxels are occupied in the binarised grid.
        lidar: the LiDAR the training data came from.
        latent_size: length of the latent vector z.
        observation: agent only: the observation layout, in order.
        action: agent only: the action layout.
        control_rate_hz: agent only: the rate the agent was trained to act at.
        near_field: agent only, required exactly when the observation has a ``near_field`` slice: its cells.
        training: free-form description of the training data (worlds, seeds, sample counts, ...).
        code_revision: the code revision that produced the model.
        metrics: headline metrics (name -> value).
    """

    role: Role
    contract_version: int = CONTRACT_VERSION
    grid_shape: tuple[int, int, int] = (16, 64, 64)
    grid_axes: tuple[str, str, str] = ("z", "y", "x")
    voxel_size_m: float = 0.2
    truncation_m: float = 0.8
    occupancy_threshold_m: float = 0.1
    unknown_is_occupied: bool = True
    lidar: LidarSpec = field(default_factory=LidarSpec)
    latent_size: int = 50
    observation: tuple[ObservationSlice, ...] | None = None
    action: ActionSpec | None = None
    control_rate_hz: float | None = None
    near_field: NearFieldSpec | None = None
    training: Mapping[str, Any] = field(default_factory=dict)
    code_revision: str = "unknown"
    metrics: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Validates the contract; a contract object that exists is a valid one."""
        validate(self)

    @property
    def observation_size(self) -> int:
        """Total length of the agent's observation vector (0 for non-agent contracts)."""
        return sum(s.size for s in self.observation or ())

    @property
    def latent_history_length(self) -> int:
        """How many previous latents the observation stacks (0: no memory, or not an agent contract)."""
        for s in self.observation or ():
            if s.name == "latent_history":
                return s.size // self.latent_size
        return 0

    def to_dict(self) -> dict[str, Any]:
        """Returns the JSON-ready dictionary form (``near_field`` only when set, so older readers still parse
        contracts without one)."""
        data: dict[str, Any] = {
            "contract_version": self.contract_version,
            "role": self.role,
            "grid_shape": list(self.grid_shape),
            "grid_axes": list(self.grid_axes),
            "voxel_size_m": self.voxel_size_m,
            "truncation_m": self.truncation_m,
            "occupancy_threshold_m": self.occupancy_threshold_m,
            "unknown_is_occupied": self.unknown_is_occupied,
            "lidar": {
                "name": self.lidar.name,
                "rows": self.lidar.rows,
                "columns": self.lidar.columns,
                "vertical_fov_deg": list(self.lidar.vertical_fov_deg),
                "rate_hz": self.lidar.rate_hz,
            },
            "latent_size": self.latent_size,
            "observation": None
            if self.observation is None
            else [
                {"name": s.name, "size": s.size, "scale": s.scale, "frame": s.frame} for s in self.observation
            ],
            "action": None
            if self.action is None
            else {
                "size": self.action.size,
                "activation": self.action.activation,
                "a_max_m_s2": self.action.a_max_m_s2,
                "frame": self.action.frame,
            },
            "control_rate_hz": self.control_rate_hz,
            "training": dict(self.training),
            "code_revision": self.code_revision,
            "metrics": dict(self.metrics),
        }
        if self.near_field is not None:
            data["near_field"] = {
                "azimuth_sectors": self.near_field.azimuth_sectors,
                "elevation_edges_deg": list(self.near_field.elevation_edges_deg),
                "range_m": self.near_field.range_m,
            }
        return data

    def to_json(self) -> str:
        """Returns the contract as a JSON string (what goes into the ONNX metadata)."""
        return json.dumps(self.to_dict(), allow_nan=False, sort_keys=False)

    @staticmethod
    def from_json(text: str) -> ModelContract:
        """Parses and validates a contract.

        Args:
            text: the JSON string.

        Returns:
            The contract.

        Raises:
            ContractError: with a message naming the offending field.
        """
        try:
            data = json.loads(text, parse_constant=reject_constant)
        except (ValueError, RecursionError) as e:  # RecursionError: arrays/objects nested too deep
            raise ContractError(f"contract is not valid JSON: {e}") from e
        return ModelContract.from_dict(data)

    @staticmethod
    def from_dict(data: object) -> ModelContract:
        """Builds and validates a contract from its dictionary form (strict: unknown keys are errors).

        Args:
            data: the decoded JSON.

        Returns:
            The contract.

        Raises:
            ContractError: with a message naming the offending field.
        """
        obj = as_object(data, "contract")
        # The version decides the schema, so it is checked before anything else.
        if "contract_version" not in obj:
            raise ContractError("contract: missing field 'contract_version'")
        version = as_int(obj["contract_version"], "contract_version")
        if version != CONTRACT_VERSION:
            raise ContractError(
                f"contract_version: unsupported version {version} "
                f"(this runtime reads version {CONTRACT_VERSION})"
            )
        check_keys(obj, TOP_KEYS, "contract", optional=OPTIONAL_TOP_KEYS)
        role = as_str(obj["role"], "role")
        if role not in ROLES:
            raise ContractError(f"role: must be one of {list(ROLES)}, got {role!r}")
        lidar = lidar_from_json(obj["lidar"])
        observation = observation_from_json(obj["observation"])
        action = action_from_json(obj["action"])
        near_field = near_field_from_json(obj.get("near_field"))
        metrics = metrics_from_json(obj["metrics"])
        return ModelContract(
            role=cast(Role, role),
            contract_version=version,
            grid_shape=cast(tuple[int, int, int], int_tuple(obj["grid_shape"], "grid_shape", 3)),
            grid_axes=cast(tuple[str, str, str], str_tuple(obj["grid_axes"], "grid_axes", 3)),
            voxel_size_m=as_float(obj["voxel_size_m"], "voxel_size_m"),
            truncation_m=as_float(obj["truncation_m"], "truncation_m"),
            occupancy_threshold_m=as_float(obj["occupancy_threshold_m"], "occupancy_threshold_m"),
            unknown_is_occupied=as_bool(obj["unknown_is_occupied"], "unknown_is_occupied"),
            lidar=lidar,
            latent_size=as_int(obj["latent_size"], "latent_size"),
            observation=observation,
            action=action,
            control_rate_hz=None
            if obj["control_rate_hz"] is None
            else as_float(obj["control_rate_hz"], "control_rate_hz"),
            near_field=near_field,
            training=as_object(obj["training"], "training"),
            code_revision=as_str(obj["code_revision"], "code_revision"),
            metrics=metrics,
        )
