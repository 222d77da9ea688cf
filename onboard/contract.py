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

This module is the contract's one import path; the parts, one job each, are ``contract_specs`` (constants,
``ContractError``, the LiDAR / near-field / observation / action specs), ``contract_model`` (``ModelContract``
and its JSON form), ``contract_json`` (the strict JSON readers), ``contract_validation`` (the semantic rules),
``contract_onnx`` (reading and writing the ONNX metadata) and ``contract_checks`` (models against each other
and against their graphs).
"""

from __future__ import annotations

from onboard.contract_checks import SHARED_FIELDS, Dim, check_compatible, check_graph_io, expected_io_shapes
from onboard.contract_model import ModelContract
from onboard.contract_onnx import contract_from_metadata, read_contract, write_contract
from onboard.contract_specs import (
    ACTION_ACTIVATIONS,
    CONTRACT_KEY,
    CONTRACT_VERSION,
    CONTROL_RATE_HZ,
    OBSERVATION_FRAMES,
    ROLES,
    ActionSpec,
    ContractError,
    LidarSpec,
    NearFieldSpec,
    ObservationSlice,
    Role,
)

__all__ = [
    "ACTION_ACTIVATIONS",
    "CONTRACT_KEY",
    "CONTRACT_VERSION",
    "CONTROL_RATE_HZ",
    "OBSERVATION_FRAMES",
    "ROLES",
    "SHARED_FIELDS",
    "ActionSpec",
    "ContractError",
    "Dim",
    "LidarSpec",
    "ModelContract",
    "NearFieldSpec",
    "ObservationSlice",
    "Role",
    "check_compatible",
    "check_graph_io",
    "contract_from_metadata",
    "expected_io_shapes",
    "read_contract",
    "write_contract",
]
