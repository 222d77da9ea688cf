"""The model contract: what every ONNX file states about how it was trained and how it must be fed.

Each of ``encoder.onnx``, ``agent.onnx`` and ``decoder.onnx`` carries one ``metadata_props`` entry, key
``latentpilot.contract``, whose value is the JSON of a :class:`ModelContract` (DESIGN.md "Models"). The
onboard runtime derives its perception configuration from the contract and refuses models whose contract is
missing, malformed or inconsistent with the other models. One source of truth; no silent mismatch.

Contract version 1:

* Shared by all roles (and compared across the three files): grid shape and axis order, voxel size, TSDF
  truncation, occupancy threshold, unknown-as-occupied, LiDAR model, latent size.
* Agent only (``None`` for the encoder and decoder, which do not own them): the observation layout, the action
  layout, the control rate.
* Provenance, free to differ between files: training data description, code revision, headline metrics.

Observation: the agent's input vector is the concatenation, in the listed order, of named slices, each
multiplied by its ``scale`` before the network (``network_input = raw * scale``). Known names and sizes:
``latent`` (``latent_size``, frame "-"), ``goal_minus_position`` (3, ENU, metres), ``velocity`` (3, ENU, m/s),
the optional memory ``latent_history`` (``k * latent_size``, frame "-"): the latents of the k scans before
the newest, newest first (thesis 5.3.2 and 5.3.5, stacked latents), and the optional ``near_field``
(``NearFieldSpec.size``, frame ENU): the proximity of the nearest observed obstacle in each direction sector
around the vehicle, which the contract's ``near_field`` spec defines (``onboard.perception.near_field``).

Action: the agent graph outputs the *normalized* action ``u`` in [-1, 1] (a tanh); the runtime applies
``accel_enu_m_s2 = a_max_m_s2 * u``. The scaling lives in the contract and in the runtime, not in the graph,
so that training works in the normalized space (PPO action space [-1, 1], DAgger labels divided by a_max) and
the runtime can check the range of what it receives.

Reading the contract needs only onnxruntime (the vehicle has no ``onnx`` package); writing it needs ``onnx``.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, cast

if TYPE_CHECKING:
    import onnxruntime

CONTRACT_KEY = "latentpilot.contract"
CONTRACT_VERSION = 1

Role = Literal["encoder", "agent", "decoder"]
ROLES: tuple[str, ...] = ("encoder", "agent", "decoder")

# Observation slice names the runtime knows how to build, with their frame. Sizes: the latent's comes from the
# contract; the others are 3-vectors.
OBSERVATION_FRAMES: dict[str, str] = {
    "latent": "-",
    "latent_history": "-",
    "goal_minus_position": "ENU",
    "velocity": "ENU",
    "near_field": "ENU",
}
ACTION_ACTIVATIONS: tuple[str, ...] = ("tanh",)

# Float fields compare with this relative tolerance across files (JSON round trips are exact; this only
# forgives a value written as 0.2 in one exporter and 0.2000000001 in another).
_REL_TOL = 1e-9


class ContractError(ValueError):
    """A model contract is missing, malformed, unsupported, or inconsistent with another model's."""


@dataclass(frozen=True)
class LidarSpec:
    """The LiDAR a model was trained with.

    Attributes:
        name: model name, e.g. "OS1-64".
        rows: beams (vertical resolution).
        columns: columns per frame (horizontal resolution).
        vertical_fov_deg: (lowest, highest) beam elevation in degrees.
        rate_hz: frame rate.
    """

    name: str = "OS1-64"
    rows: int = 64
    columns: int = 512
    vertical_fov_deg: tuple[float, float] = (-22.5, 22.5)
    rate_hz: float = 10.0


@dataclass(frozen=True)
class NearFieldSpec:
    """The near-field observation: how close the nearest observed obstacle is in each direction sector.

    Directions are from the vehicle, in world-aligned ENU axes (like every other observation slice): azimuth
    sector ``k`` of ``azimuth_sectors`` is centred on ``k * 360 / azimuth_sectors`` degrees counter-clockwise
    from east; elevation bands are the intervals between consecutive ``elevation_edges_deg``. Each cell holds
    ``1 - r / range_m`` for the nearest observed, occupied voxel centre at distance ``r <= range_m`` in it, and
    0 where there is none. The vector is band-major: band 0's sectors first. A minimum over a cell cannot lose
    an obstacle however thin it is, which is why this channel exists beside the latent.

    Attributes:
        azimuth_sectors: sectors around the vertical axis.
        elevation_edges_deg: increasing band edges, from -90 to 90 degrees.
        range_m: cells see obstacles up to this distance.
    """

    azimuth_sectors: int = 16
    elevation_edges_deg: tuple[float, ...] = (-90.0, -20.0, 20.0, 90.0)
    range_m: float = 3.0

    @property
    def bands(self) -> int:
        """Number of elevation bands."""
        return len(self.elevation_edges_deg) - 1

    @property
    def size(self) -> int:
        """Length of the near-field vector."""
        return self.azimuth_sectors * self.bands


@dataclass(frozen=True)
class ObservationSlice:
    """One named slice of the agent's observation vector.

    Attributes:
        name: one of ``OBSERVATION_FRAMES``.
        size: number of elements.
        scale: multiplier applied to the raw value before the network.
        frame: "ENU" for vectors, "-" for the latent.
    """

    name: str
    size: int
    scale: float
    frame: str


@dataclass(frozen=True)
class ActionSpec:
    """The agent's action.

    Attributes:
        size: 3 (acceleration).
        activation: "tanh": the graph outputs u in [-1, 1].
        a_max_m_s2: the runtime commands ``a_max_m_s2 * u``.
        frame: "ENU" (the navigation frame: world-aligned axes, thesis 4.5.1).
    """

    size: int = 3
    activation: str = "tanh"
    a_max_m_s2: float = 3.0
    frame: str = "ENU"


@dataclass(frozen=True)
class ModelContract:
    """The contract one ONNX file carries. See the module docstring for the semantics.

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
        _validate(self)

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
            data = json.loads(text, parse_constant=_reject_constant)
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
        obj = _as_object(data, "contract")
        # The version decides the schema, so it is checked before anything else.
        if "contract_version" not in obj:
            raise ContractError("contract: missing field 'contract_version'")
        version = _as_int(obj["contract_version"], "contract_version")
        if version != CONTRACT_VERSION:
            raise ContractError(
                f"contract_version: unsupported version {version} "
                f"(this runtime reads version {CONTRACT_VERSION})"
            )
        _check_keys(obj, _TOP_KEYS, "contract", optional=_OPTIONAL_TOP_KEYS)
        role = _as_str(obj["role"], "role")
        if role not in ROLES:
            raise ContractError(f"role: must be one of {list(ROLES)}, got {role!r}")
        lidar = _as_object(obj["lidar"], "lidar")
        _check_keys(lidar, _LIDAR_KEYS, "lidar")
        observation: tuple[ObservationSlice, ...] | None = None
        if obj["observation"] is not None:
            items = _as_list(obj["observation"], "observation")
            slices = []
            for i, item in enumerate(items):
                where = f"observation[{i}]"
                s = _as_object(item, where)
                _check_keys(s, _SLICE_KEYS, where)
                slices.append(
                    ObservationSlice(
                        name=_as_str(s["name"], f"{where}.name"),
                        size=_as_int(s["size"], f"{where}.size"),
                        scale=_as_float(s["scale"], f"{where}.scale"),
                        frame=_as_str(s["frame"], f"{where}.frame"),
                    )
                )
            observation = tuple(slices)
        action: ActionSpec | None = None
        if obj["action"] is not None:
            a = _as_object(obj["action"], "action")
            _check_keys(a, _ACTION_KEYS, "action")
            action = ActionSpec(
                size=_as_int(a["size"], "action.size"),
                activation=_as_str(a["activation"], "action.activation"),
                a_max_m_s2=_as_float(a["a_max_m_s2"], "action.a_max_m_s2"),
                frame=_as_str(a["frame"], "action.frame"),
            )
        near_field: NearFieldSpec | None = None
        if obj.get("near_field") is not None:
            nf = _as_object(obj["near_field"], "near_field")
            _check_keys(nf, _NEAR_FIELD_KEYS, "near_field")
            edges = _as_list(nf["elevation_edges_deg"], "near_field.elevation_edges_deg")
            near_field = NearFieldSpec(
                azimuth_sectors=_as_int(nf["azimuth_sectors"], "near_field.azimuth_sectors"),
                elevation_edges_deg=tuple(
                    _as_float(v, f"near_field.elevation_edges_deg[{i}]") for i, v in enumerate(edges)
                ),
                range_m=_as_float(nf["range_m"], "near_field.range_m"),
            )
        metrics_obj = _as_object(obj["metrics"], "metrics")
        metrics = {str(k): _as_float(v, f"metrics.{k}") for k, v in metrics_obj.items()}
        return ModelContract(
            role=cast(Role, role),
            contract_version=version,
            grid_shape=cast(tuple[int, int, int], _int_tuple(obj["grid_shape"], "grid_shape", 3)),
            grid_axes=cast(tuple[str, str, str], _str_tuple(obj["grid_axes"], "grid_axes", 3)),
            voxel_size_m=_as_float(obj["voxel_size_m"], "voxel_size_m"),
            truncation_m=_as_float(obj["truncation_m"], "truncation_m"),
            occupancy_threshold_m=_as_float(obj["occupancy_threshold_m"], "occupancy_threshold_m"),
            unknown_is_occupied=_as_bool(obj["unknown_is_occupied"], "unknown_is_occupied"),
            lidar=LidarSpec(
                name=_as_str(lidar["name"], "lidar.name"),
                rows=_as_int(lidar["rows"], "lidar.rows"),
                columns=_as_int(lidar["columns"], "lidar.columns"),
                vertical_fov_deg=cast(
                    tuple[float, float], _float_tuple(lidar["vertical_fov_deg"], "lidar.vertical_fov_deg", 2)
                ),
                rate_hz=_as_float(lidar["rate_hz"], "lidar.rate_hz"),
            ),
            latent_size=_as_int(obj["latent_size"], "latent_size"),
            observation=observation,
            action=action,
            control_rate_hz=None
            if obj["control_rate_hz"] is None
            else _as_float(obj["control_rate_hz"], "control_rate_hz"),
            near_field=near_field,
            training=_as_object(obj["training"], "training"),
            code_revision=_as_str(obj["code_revision"], "code_revision"),
            metrics=metrics,
        )


_TOP_KEYS = (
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
_OPTIONAL_TOP_KEYS = ("near_field",)
_NEAR_FIELD_KEYS = ("azimuth_sectors", "elevation_edges_deg", "range_m")
_LIDAR_KEYS = ("name", "rows", "columns", "vertical_fov_deg", "rate_hz")
_SLICE_KEYS = ("name", "size", "scale", "frame")
_ACTION_KEYS = ("size", "activation", "a_max_m_s2", "frame")


# ----------------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------------


def _reject_constant(name: str) -> float:
    raise ValueError(f"non-finite number {name} is not allowed")


def _check_keys(
    obj: Mapping[str, Any], expected: Sequence[str], where: str, optional: Sequence[str] = ()
) -> None:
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


def _as_object(value: object, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ContractError(f"{where}: expected a JSON object, got {type(value).__name__}")
    return value


def _as_list(value: object, where: str) -> list[Any]:
    if not isinstance(value, list):
        raise ContractError(f"{where}: expected a JSON array, got {type(value).__name__}")
    return value


def _as_int(value: object, where: str) -> int:
    # bool is an int in Python; a contract saying `true` for a size is a bug, not a 1.
    if isinstance(value, bool) or not isinstance(value, int):
        raise ContractError(f"{where}: expected an integer, got {value!r}")
    return value


def _as_float(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ContractError(f"{where}: expected a number, got {value!r}")
    try:
        number = float(value)
    except OverflowError:  # a JSON integer too large for a float
        number = math.inf
    if not math.isfinite(number):
        raise ContractError(f"{where}: expected a finite number, got {value!r}")
    return number


def _as_str(value: object, where: str) -> str:
    if not isinstance(value, str):
        raise ContractError(f"{where}: expected a string, got {value!r}")
    return value


def _as_bool(value: object, where: str) -> bool:
    if not isinstance(value, bool):
        raise ContractError(f"{where}: expected true or false, got {value!r}")
    return value


def _int_tuple(value: object, where: str, n: int) -> tuple[int, ...]:
    items = _as_list(value, where)
    if len(items) != n:
        raise ContractError(f"{where}: expected {n} integers, got {len(items)}")
    return tuple(_as_int(v, f"{where}[{i}]") for i, v in enumerate(items))


def _float_tuple(value: object, where: str, n: int) -> tuple[float, ...]:
    items = _as_list(value, where)
    if len(items) != n:
        raise ContractError(f"{where}: expected {n} numbers, got {len(items)}")
    return tuple(_as_float(v, f"{where}[{i}]") for i, v in enumerate(items))


def _str_tuple(value: object, where: str, n: int) -> tuple[str, ...]:
    items = _as_list(value, where)
    if len(items) != n:
        raise ContractError(f"{where}: expected {n} strings, got {len(items)}")
    return tuple(_as_str(v, f"{where}[{i}]") for i, v in enumerate(items))


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ContractError(message)


def _positive(value: float, where: str) -> None:
    _require(math.isfinite(value) and value > 0, f"{where}: must be > 0, got {value!r}")


def _validate(c: ModelContract) -> None:
    """Semantic checks, shared by the constructor and the JSON reader (which goes through the constructor)."""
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

    if c.near_field is not None:
        _validate_near_field(c.near_field)
    if c.observation is not None:
        _require(len(c.observation) > 0, "observation: must list at least one slice")
        seen: set[str] = set()
        for i, s in enumerate(c.observation):
            where = f"observation[{i}]"
            _require(
                s.name in OBSERVATION_FRAMES,
                f"{where}.name: unknown observation {s.name!r} (known: {', '.join(OBSERVATION_FRAMES)})",
            )
            _require(s.name not in seen, f"{where}.name: {s.name!r} appears twice")
            seen.add(s.name)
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
    if c.action is not None:
        _require(c.action.size == 3, f"action.size: must be 3 (an acceleration), got {c.action.size!r}")
        _require(
            c.action.activation in ACTION_ACTIVATIONS,
            f"action.activation: must be one of {list(ACTION_ACTIVATIONS)}, got {c.action.activation!r}",
        )
        _positive(c.action.a_max_m_s2, "action.a_max_m_s2")
        _require(c.action.frame == "ENU", f"action.frame: must be 'ENU', got {c.action.frame!r}")
    if c.control_rate_hz is not None:
        _positive(c.control_rate_hz, "control_rate_hz")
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


def _validate_near_field(nf: NearFieldSpec) -> None:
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


def write_contract(onnx_path_or_model: str | os.PathLike[str] | Any, contract: ModelContract) -> Any:
    """Stores a contract in an ONNX model's ``metadata_props`` (replacing an existing entry).

    Needs the ``onnx`` package (training workstation, not the vehicle).

    Args:
        onnx_path_or_model: a path to an ONNX file (rewritten in place) or an ``onnx.ModelProto`` (modified
            in place).
        contract: the contract to store.

    Returns:
        The modified ``onnx.ModelProto``.
    """
    import onnx

    text = contract.to_json()
    is_path = isinstance(onnx_path_or_model, str | os.PathLike)
    model: Any = onnx.load(os.fspath(onnx_path_or_model)) if is_path else onnx_path_or_model
    kept = [p for p in model.metadata_props if p.key != CONTRACT_KEY]
    del model.metadata_props[:]
    for p in kept:
        model.metadata_props.add(key=p.key, value=p.value)
    model.metadata_props.add(key=CONTRACT_KEY, value=text)
    if is_path:
        onnx.save(model, os.fspath(onnx_path_or_model))
    return model


def contract_from_metadata(metadata: Mapping[str, str], source: str) -> ModelContract:
    """Parses the contract out of a model's custom metadata map.

    Args:
        metadata: key -> value (e.g. onnxruntime's ``get_modelmeta().custom_metadata_map``).
        source: what to call the model in error messages (usually its path).

    Returns:
        The contract.

    Raises:
        ContractError: missing entry or invalid contract, the message prefixed with ``source``.
    """
    if CONTRACT_KEY not in metadata:
        raise ContractError(
            f"{source}: no '{CONTRACT_KEY}' entry in the ONNX metadata_props (not a latentpilot model?)"
        )
    try:
        return ModelContract.from_json(metadata[CONTRACT_KEY])
    except ContractError as e:
        raise ContractError(f"{source}: {e}") from e


def read_contract(onnx_path: str | os.PathLike[str]) -> ModelContract:
    """Reads and validates the contract of an ONNX file (with onnxruntime only).

    Args:
        onnx_path: the ONNX file.

    Returns:
        The contract.

    Raises:
        ContractError: unreadable file, missing entry, bad JSON, wrong version, missing or invalid fields.
    """
    import onnxruntime as ort

    path = Path(onnx_path)
    if not path.is_file():
        raise ContractError(f"{path}: no such file")
    try:
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises several unrelated types for unreadable files
        raise ContractError(f"{path}: not a readable ONNX model: {e}") from e
    return contract_from_metadata(session.get_modelmeta().custom_metadata_map, str(path))


# ----------------------------------------------------------------------------------------------------
# Cross-checks
# ----------------------------------------------------------------------------------------------------

# Fields every file of one model set must agree on (all describe the perception pipeline or the latent).
SHARED_FIELDS: tuple[str, ...] = (
    "contract_version",
    "grid_shape",
    "grid_axes",
    "voxel_size_m",
    "truncation_m",
    "occupancy_threshold_m",
    "unknown_is_occupied",
    "lidar",
    "latent_size",
)


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=_REL_TOL, abs_tol=0.0)
    if isinstance(a, LidarSpec) and isinstance(b, LidarSpec):
        return all(_same(x, y) for x, y in zip(_lidar_items(a), _lidar_items(b), strict=True))
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _lidar_items(spec: LidarSpec) -> tuple[object, ...]:
    return (spec.name, spec.rows, spec.columns, spec.vertical_fov_deg, spec.rate_hz)


def _show(value: object) -> str:
    if isinstance(value, LidarSpec):
        return (
            f"{value.name} {value.rows}x{value.columns} fov [{value.vertical_fov_deg[0]}, "
            f"{value.vertical_fov_deg[1]}] deg {value.rate_hz} Hz"
        )
    if isinstance(value, tuple):
        return str(list(value))
    return repr(value)


def check_compatible(
    encoder_contract: ModelContract,
    agent_contract: ModelContract,
    decoder_contract: ModelContract | None = None,
) -> None:
    """Refuses a set of models that were not trained to work together.

    Args:
        encoder_contract: the encoder's contract.
        agent_contract: the agent's contract.
        decoder_contract: the decoder's contract, if a decoder is used.

    Raises:
        ContractError: listing every role mismatch and every shared field that differs, with both values.
    """
    problems: list[str] = []
    named = [("encoder", encoder_contract), ("agent", agent_contract)]
    if decoder_contract is not None:
        named.append(("decoder", decoder_contract))
    for expected_role, c in named:
        if c.role != expected_role:
            problems.append(f"the {expected_role} model's contract has role {c.role!r}")
    for other_name, other in named[1:]:
        for name in SHARED_FIELDS:
            a, b = getattr(encoder_contract, name), getattr(other, name)
            if not _same(a, b):
                problems.append(f"{name}: encoder {_show(a)}, {other_name} {_show(b)}")
    if agent_contract.observation is not None:
        latent_slices = [s for s in agent_contract.observation if s.name == "latent"]
        if latent_slices and latent_slices[0].size != encoder_contract.latent_size:
            problems.append(
                f"observation 'latent' size: encoder latent_size {encoder_contract.latent_size}, "
                f"agent expects {latent_slices[0].size}"
            )
    if problems:
        raise ContractError("incompatible models: " + "; ".join(problems))


# ----------------------------------------------------------------------------------------------------
# Graph shapes
# ----------------------------------------------------------------------------------------------------

Dim = int | str | None


def _shape_matches(actual: Sequence[Dim], expected: Sequence[int]) -> bool:
    """Batch (first) dimension may be symbolic or 1; all others must be fixed and equal."""
    if len(actual) != len(expected):
        return False
    first, *rest = actual
    if not (first == 1 or not isinstance(first, int)):
        return False
    return all(isinstance(a, int) and a == e for a, e in zip(rest, expected[1:], strict=True))


def _fmt_shape(shape: Sequence[Dim]) -> str:
    return "(" + ", ".join("?" if d is None else str(d) for d in shape) + ")"


def expected_io_shapes(contract: ModelContract) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Returns (input shape, first output shape) a graph with this contract must have (batch dimension 1).

    Encoder: (1, 1, *grid_shape) -> (1, latent_size). Agent: (1, observation_size) -> (1, 3). Decoder:
    (1, latent_size) -> (1, 1, *grid_shape).
    """
    grid = (1, 1, *contract.grid_shape)
    if contract.role == "encoder":
        return grid, (1, contract.latent_size)
    if contract.role == "agent":
        assert contract.action is not None  # guaranteed by validation
        return (1, contract.observation_size), (1, contract.action.size)
    return (1, contract.latent_size), grid


_ENCODER_INPUT_TYPES = ("tensor(uint8)", "tensor(float)")


def check_graph_io(session: onnxruntime.InferenceSession, contract: ModelContract, source: str) -> None:
    """Checks that an ONNX graph's input/output shapes and types agree with its contract.

    The graph must have exactly one input. The first output is the one used (an encoder may also output, e.g.,
    the log-variance; only the mean, its first output, is used). Element types: encoder input uint8 or float,
    everything else float.

    Args:
        session: an onnxruntime session of the graph.
        contract: its contract.
        source: what to call the model in error messages.

    Raises:
        ContractError: naming the tensor, its shape and the expected one.
    """
    inputs = session.get_inputs()
    outputs = session.get_outputs()
    want_in, want_out = expected_io_shapes(contract)
    if len(inputs) != 1:
        raise ContractError(
            f"{source}: a {contract.role} graph must have exactly 1 input, it has {len(inputs)}"
        )
    if not outputs:
        raise ContractError(f"{source}: the graph has no outputs")
    tin, tout = inputs[0], outputs[0]
    if not _shape_matches(tin.shape, want_in):
        raise ContractError(
            f"{source}: input {tin.name!r} has shape {_fmt_shape(tin.shape)}, "
            f"the {contract.role} contract needs {_fmt_shape(want_in)}"
        )
    if not _shape_matches(tout.shape, want_out):
        raise ContractError(
            f"{source}: output {tout.name!r} has shape {_fmt_shape(tout.shape)}, "
            f"the {contract.role} contract needs {_fmt_shape(want_out)}"
        )
    allowed_in = _ENCODER_INPUT_TYPES if contract.role == "encoder" else ("tensor(float)",)
    if tin.type not in allowed_in:
        raise ContractError(
            f"{source}: input {tin.name!r} has type {tin.type}, expected one of {list(allowed_in)}"
        )
    if tout.type != "tensor(float)":
        raise ContractError(f"{source}: output {tout.name!r} has type {tout.type}, expected tensor(float)")
