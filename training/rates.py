"""The control rate training shares with the vehicle, declared once for every training module.

``CONTROL_RATE_HZ``: the onboard control tick rate agents are trained, validated and evaluated at
(docs/DESIGN.md, "Fixed rates": default 50 Hz). An agent's contract states the rate it was trained at
(``control_rate_hz``) and the onboard runtime flies at the contract's rate unless told otherwise. Stdlib only, so
that the expert, the rollout engine and the agent model import it without pulling in each other.
"""

from __future__ import annotations

CONTROL_RATE_HZ: float = 50.0
"""Control ticks per second of the rollouts, the expert's flights and an exported agent's contract."""
