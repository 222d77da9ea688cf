"""The agent networks of thesis 4.5.1, their model contract, and the ONNX export.

Architectures (thesis figures 4.6 and 4.7): fully connected, ReLU hidden layers, a 3-unit tanh output.

* ``large``: 128 - 256 - 128 ("agent 1");
* ``small``: 256 - 128 ("agent 2").

The network outputs the *normalised* acceleration ``u`` in [-1, 1]; the onboard ``AgentSession`` multiplies by
the contract's ``a_max_m_s2`` (DESIGN.md "Models"). Keeping a_max out of the graph lets DAgger train on labels
divided by a_max and lets the runtime check the range of what it receives.

The observation is the one the contract lays out (``[latent, goal - position, velocity]``, each slice times its
scale; with memory, ``latent_history`` follows the latent: thesis 5.3.2/5.3.5, stacked latents; with the near
field, ``near_field`` comes last: ``onboard.perception.near_field``). Training never builds observations
itself: the rollouts read them from
``onboard.policy.ObservationBuilder`` of the very contract exported here, so train-time and fly-time inputs
cannot drift.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import onnx
import torch
from torch import nn

from onboard.contract import ActionSpec, ModelContract, NearFieldSpec, ObservationSlice, write_contract
from training.rates import CONTROL_RATE_HZ

OPSET = 17
AGENT_INPUT = "observation"
AGENT_OUTPUT = "action"

ARCHITECTURES: dict[str, tuple[int, ...]] = {"large": (128, 256, 128), "small": (256, 128)}
"""Thesis 4.5.1 hidden-layer widths by name."""


@dataclass(frozen=True)
class ObservationScales:
    """Scales of the contract's observation slices (``network_input = raw * scale``).

    The defaults bring the inputs of a room episode to order one: goal offsets up to ~7 m -> 0.7, speeds up to
    ~1.5 m/s -> 0.75; the CVAE latent is already unit-scale (its prior is N(0, I)).

    Attributes:
        latent: multiplier of z.
        goal_minus_position_1_m: multiplier of goal - position (ENU, m).
        velocity_s_m: multiplier of the velocity (ENU, m/s).
        near_field: multiplier of the near-field proximities (already in [0, 1]).
    """

    latent: float = 1.0
    goal_minus_position_1_m: float = 0.1
    velocity_s_m: float = 0.5
    near_field: float = 1.0


@dataclass(frozen=True)
class AgentConfig:
    """Architecture and action scaling of an agent.

    Attributes:
        architecture: "large" or "small" (thesis 4.5.1), or "custom" with ``hidden`` given.
        hidden: hidden widths; derived from ``architecture`` unless it is "custom".
        latent_size: length of z (from the encoder's contract).
        latent_history: memory (thesis 5.3.2, 5.3.5): how many previous scans' latents the observation stacks
            after the newest (0: the plain agent of 4.5.1).
        a_max_m_s2: the action scale written into the contract.
        scales: observation scaling written into the contract.
        near_field: the near-field cells the observation ends with (None: no near field).
    """

    architecture: str = "large"
    hidden: tuple[int, ...] = ()
    latent_size: int = 50
    latent_history: int = 0
    a_max_m_s2: float = ActionSpec.a_max_m_s2
    scales: ObservationScales = field(default_factory=ObservationScales)
    near_field: NearFieldSpec | None = None

    def __post_init__(self) -> None:
        """Resolves ``hidden`` from the architecture name and validates."""
        if self.architecture != "custom":
            if self.architecture not in ARCHITECTURES:
                raise ValueError(
                    f"unknown architecture {self.architecture!r}; known: {sorted(ARCHITECTURES)} or 'custom'"
                )
            object.__setattr__(self, "hidden", ARCHITECTURES[self.architecture])
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden widths must be positive, got {self.hidden}")
        if self.latent_size < 1 or not self.a_max_m_s2 > 0.0:
            raise ValueError("latent_size must be >= 1 and a_max_m_s2 > 0")
        if self.latent_history < 0:
            raise ValueError(f"latent_history must be >= 0, got {self.latent_history}")

    @property
    def observation_size(self) -> int:
        """[latent, latent history (k latents), goal - position (3), velocity (3), near field]."""
        near = 0 if self.near_field is None else self.near_field.size
        return self.latent_size * (1 + self.latent_history) + 6 + near

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (for checkpoints and the contract's training record)."""
        return {
            "architecture": self.architecture,
            "hidden": list(self.hidden),
            "latent_size": self.latent_size,
            "latent_history": self.latent_history,
            "a_max_m_s2": self.a_max_m_s2,
            "scales": {
                "latent": self.scales.latent,
                "goal_minus_position_1_m": self.scales.goal_minus_position_1_m,
                "velocity_s_m": self.scales.velocity_s_m,
                "near_field": self.scales.near_field,
            },
            "near_field": None
            if self.near_field is None
            else {
                "azimuth_sectors": self.near_field.azimuth_sectors,
                "elevation_edges_deg": list(self.near_field.elevation_edges_deg),
                "range_m": self.near_field.range_m,
            },
        }

    @staticmethod
    def from_dict(data: Mapping[str, Any]) -> AgentConfig:
        """Inverse of :meth:`to_dict`."""
        return AgentConfig(
            architecture=str(data["architecture"]),
            hidden=tuple(int(h) for h in data["hidden"]),
            latent_size=int(data["latent_size"]),
            # Checkpoints written before the memory option had none.
            latent_history=int(data.get("latent_history", 0)),
            a_max_m_s2=float(data["a_max_m_s2"]),
            scales=ObservationScales(**{k: float(v) for k, v in data["scales"].items()}),
            # Checkpoints written before the near field had none.
            near_field=None
            if data.get("near_field") is None
            else NearFieldSpec(
                azimuth_sectors=int(data["near_field"]["azimuth_sectors"]),
                elevation_edges_deg=tuple(float(e) for e in data["near_field"]["elevation_edges_deg"]),
                range_m=float(data["near_field"]["range_m"]),
            ),
        )


class AgentMLP(nn.Module):
    """observation (N, obs_size) -> normalised acceleration u (N, 3), u = tanh(...) in [-1, 1].

    Args:
        config: architecture.
    """

    def __init__(self, config: AgentConfig) -> None:
        super().__init__()
        self.config = config
        layers: list[nn.Module] = []
        width = config.observation_size
        for h in config.hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers += [nn.Linear(width, 3), nn.Tanh()]
        self.net = nn.Sequential(*layers)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        """Returns u in [-1, 1]; the runtime scales it by a_max."""
        out: torch.Tensor = self.net(observation)
        return out


def agent_contract(
    encoder_contract: ModelContract,
    config: AgentConfig,
    *,
    control_rate_hz: float = CONTROL_RATE_HZ,
    training: Mapping[str, Any] | None = None,
    metrics: Mapping[str, float] | None = None,
    revision: str = "unknown",
) -> ModelContract:
    """The agent's contract, sharing the perception fields of the encoder it was trained with.

    Args:
        encoder_contract: the encoder's contract (grid, voxel, truncation, threshold, LiDAR, latent size).
        config: the agent (observation scales, a_max).
        control_rate_hz: the rate the agent acts at (DESIGN.md: 50 Hz).
        training: description of the training data and recipe.
        metrics: headline metrics (validation loss, success rate...).
        revision: code revision.

    Returns:
        A validated agent contract that ``onboard.contract.check_compatible`` accepts with that encoder.

    Raises:
        ValueError: the agent's latent size differs from the encoder's.
    """
    if config.latent_size != encoder_contract.latent_size:
        raise ValueError(
            f"agent latent_size {config.latent_size} != encoder latent_size {encoder_contract.latent_size}"
        )
    s = config.scales
    return ModelContract(
        role="agent",
        grid_shape=encoder_contract.grid_shape,
        grid_axes=encoder_contract.grid_axes,
        voxel_size_m=encoder_contract.voxel_size_m,
        truncation_m=encoder_contract.truncation_m,
        occupancy_threshold_m=encoder_contract.occupancy_threshold_m,
        unknown_is_occupied=encoder_contract.unknown_is_occupied,
        lidar=encoder_contract.lidar,
        latent_size=encoder_contract.latent_size,
        observation=(
            ObservationSlice("latent", config.latent_size, s.latent, "-"),
            *(
                (
                    ObservationSlice(
                        "latent_history", config.latent_size * config.latent_history, s.latent, "-"
                    ),
                )
                if config.latent_history
                else ()
            ),
            ObservationSlice("goal_minus_position", 3, s.goal_minus_position_1_m, "ENU"),
            ObservationSlice("velocity", 3, s.velocity_s_m, "ENU"),
            *(
                (ObservationSlice("near_field", config.near_field.size, s.near_field, "ENU"),)
                if config.near_field is not None
                else ()
            ),
        ),
        action=ActionSpec(size=3, activation="tanh", a_max_m_s2=config.a_max_m_s2, frame="ENU"),
        control_rate_hz=control_rate_hz,
        near_field=config.near_field,
        training={"architecture": config.to_dict(), **dict(training or {})},
        code_revision=revision,
        metrics=dict(metrics or {}),
    )


def export_agent(model: AgentMLP, path: str | os.PathLike[str], contract: ModelContract) -> ModelContract:
    """Writes ``agent.onnx`` (observation (N, obs) float32 -> action (N, 3) float32) with its contract.

    The file is written to a temporary name and renamed, so a reader (a rollout worker, the vehicle) never
    sees a half-written model.

    Args:
        model: the agent (left in whatever mode it was; a CPU copy in eval mode is exported).
        path: destination.
        contract: the contract to embed (role "agent"; its observation size must match the model).

    Returns:
        The contract written.

    Raises:
        ValueError: the contract is not an agent contract of this model's observation size and a_max.
    """
    cfg = model.config
    if contract.role != "agent" or contract.action is None:
        raise ValueError("export_agent needs an agent contract")
    if contract.observation_size != cfg.observation_size:
        raise ValueError(
            f"contract observation size {contract.observation_size} != model {cfg.observation_size}"
        )
    copy = AgentMLP(cfg)
    copy.load_state_dict({k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()})
    copy.eval()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    example = torch.zeros(1, cfg.observation_size)
    with torch.no_grad(), warnings.catch_warnings():
        # The TorchScript exporter, as for the CVAE (training/cvae/export.py): a plain Gemm/Relu/Tanh graph
        # with no onnxscript dependency; its deprecation notice is known.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            copy,
            (example,),
            str(tmp),
            input_names=[AGENT_INPUT],
            output_names=[AGENT_OUTPUT],
            dynamic_axes={AGENT_INPUT: {0: "batch"}, AGENT_OUTPUT: {0: "batch"}},
            opset_version=OPSET,
            do_constant_folding=True,
            dynamo=False,
        )
    proto = onnx.load(str(tmp))
    proto.producer_name = "latentpilot.training.agent"
    write_contract(proto, contract)
    onnx.checker.check_model(proto, full_check=True)
    onnx.save(proto, str(tmp))
    os.replace(tmp, p)
    return contract


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
