"""The parts of a model contract: its constants, its error type and the specs it is built of (LiDAR, near
field, observation slices, action). ``onboard.contract`` re-exports every name; the semantics are in its
docstring.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = [
    "ACTION_ACTIVATIONS",
    "CONTRACT_KEY",
    "CONTRACT_VERSION",
    "CONTROL_RATE_HZ",
    "OBSERVATION_FRAMES",
    "ROLES",
    "ActionSpec",
    "ContractError",
    "LidarSpec",
    "NearFieldSpec",
    "ObservationSlice",
    "Role",
]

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

CONTROL_RATE_HZ: float = 50.0
"""The control tick rate (docs/DESIGN.md, "Fixed rates and budgets"): agents are trained, validated and
evaluated at it and state it in their contract (``control_rate_hz``); the onboard runtime flies at the
contract's rate, and at this one when a contract states none. Declared here once; everything else refers to it.
"""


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
