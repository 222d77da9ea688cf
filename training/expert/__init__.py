"""The privileged expert (thesis 4.4.4, 4.6.1): an RRG planner on the true geometry and a committed tracker.

* `training.expert.rrg`: `RRGPlanner` (thesis algorithm 4 with the 4.6.1 margins and retries).
* `training.expert.expert`: `Expert`, the route -> acceleration command law, with commitment to its route.
* `training.expert.flight`: closed-loop flights in the in-process simulator and the label-consistency
  measures; ``python -m training.expert.flight`` prints the report (not imported here, so that ``-m``
  runs it cleanly).
"""

from training.expert.expert import Expert, ExpertCommand, ExpertConfig
from training.expert.rrg import PlanningError, PlanResult, RRGConfig, RRGGraph, RRGPlanner

__all__ = [
    "Expert",
    "ExpertCommand",
    "ExpertConfig",
    "PlanResult",
    "PlanningError",
    "RRGConfig",
    "RRGGraph",
    "RRGPlanner",
]
