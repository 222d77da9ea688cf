"""The agent of thesis 4.5.1 and its imitation learning (DAgger, thesis 4.4.5 and algorithm 5).

* `training.agent.model`: the large (128-256-128) and small (256-128) tanh MLPs, their contract, ONNX export.
* `training.agent.rollout`: closed-loop episodes flown by the onboard core in the in-process simulator.
* `training.agent.rollout_pool`: the same episodes flown by several worker processes (``--workers``).
* `training.agent.bc`: the aggregated dataset D, its shards, the BC loss and the minibatch fit DAgger uses.
* `training.agent.dagger`: the DAgger run (aggregation, decaying beta, validation, checkpoints, resume) and
  the ``latentpilot-train-dagger`` CLI (not imported here, so that ``python -m`` runs it cleanly).
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["ARCHITECTURES", "AgentConfig", "AgentMLP", "ObservationScales", "agent_contract", "export_agent"]


def __getattr__(name: str) -> Any:
    # The model names load torch and onnx (seconds): imported on first use, so that the rollout workers, which
    # fly ONNX models and never touch torch, start without them.
    if name in __all__:
        return getattr(importlib.import_module("training.agent.model"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
