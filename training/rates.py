"""The control rate training shares with the vehicle: ``onboard.contract.CONTROL_RATE_HZ``, re-exported.

Declared once in onboard (the agent's contract states the rate it was trained at; the runtime flies at it). The
expert, the rollout engine and the agent model import it from here, a module that pulls in nothing else.
"""

from __future__ import annotations

from onboard.contract_specs import CONTROL_RATE_HZ

__all__ = ["CONTROL_RATE_HZ"]
