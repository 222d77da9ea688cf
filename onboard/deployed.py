"""What the vehicle flies with unless told otherwise: the deployed system's safety layers, declared once.

The learned agent's command passes the stuck recovery and then the collision guard (docs/DESIGN.md, "Safety
behaviour"). Both are on in the deployed system. ``CoreConfig``'s defaults, the onboard command line's switches,
the training rollouts', and the harnesses' launches and wire evaluation all take their default from here, so
that "as deployed" means one thing. Stdlib only: launch specs import it without loading the flight code.
"""

from __future__ import annotations

COLLISION_GUARD: bool = True
"""The collision guard (``onboard.control.collision_guard``) is on."""

PROGRESS_RECOVERY: bool = True
"""The stuck recovery (``onboard.control.progress_recovery``) is on."""
