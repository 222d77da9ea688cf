"""Evaluation of the expert and the agents (thesis 4.5.4, 4.7).

* `training.evaluation.collisions`: the XNOR neighbourhood rule telling encoder- from agent-caused collisions.
* `training.evaluation.harness`: N episodes per layout set, outcome tables in the thesis format, timings side
  by side, trajectory plots; the ``latentpilot-evaluate`` CLI (not imported here, so ``python -m`` runs it
  cleanly).
* `training.evaluation.report`: the outcome classes, one episode's result, the outcome, recovery and timing tables,
  and the Markdown report (``evaluation.md``) built from the harness's report dictionary.
* `training.evaluation.episode_log`: the run's ``episodes.jsonl``, from which an interrupted evaluation resumes.
* `training.evaluation.compare`: paired comparison of runs flown on the same episodes (``latentpilot-compare-evals``).
* `training.evaluation.difficulty`: an episode's difficulty from its geometry (the shortest collision-free path, its
  ratio to the straight line, and bins of that ratio).
* `training.evaluation.mission_metrics`: mission progress, goal velocity, path over A* and time to goal per episode,
  and their means and medians per difficulty bin (the harness's mission table).
* `training.evaluation.plots`: the trajectory plots.
"""

from training.evaluation.collisions import (
    AGENT_COLLISION,
    ENCODER_COLLISION,
    SIMILARITY_THRESHOLD,
    classify_collision,
    window_similarity,
    xnor_similarity,
)

__all__ = [
    "AGENT_COLLISION",
    "ENCODER_COLLISION",
    "SIMILARITY_THRESHOLD",
    "classify_collision",
    "window_similarity",
    "xnor_similarity",
]
