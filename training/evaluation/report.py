"""What an evaluation reports: the outcome classes, one episode's result, the tables, and the Markdown report.

`training.evaluation.harness` flies the episodes and assembles the report dictionary (what ``evaluation.json``
holds); this module holds the pieces of it that do not fly anything: the outcome classes and their titles, the
per-episode record the JSON keeps, the outcome, recovery and timing tables, and ``markdown_report`` (the
format of thesis tables 4.4-4.11 and 4.2/4.3). Everything here is re-exported by the harness, where it was
first defined.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from training.evaluation.mission_metrics import UNKNOWN_BIN, mission_markdown
from training.evaluation.recordings import recordings_markdown
from training.evaluation.wire import wire_markdown

OUTCOMES: tuple[str, ...] = ("goal", "agent_collision", "encoder_collision", "timeout", "collision")
"""Outcome classes; "collision" (unclassified) appears only when no decoder was given."""
OUTCOME_TITLES: dict[str, str] = {
    "goal": "Reached Goals",
    "agent_collision": "Agent-Caused Collisions",
    "encoder_collision": "Encoder-Caused Collisions",
    "timeout": "Timeouts",
    "collision": "Collisions (unclassified)",
}
OUTCOME_COLOURS: dict[str, str] = {
    "goal": "tab:green",
    "agent_collision": "tab:red",
    "encoder_collision": "tab:purple",
    "timeout": "tab:orange",
    "collision": "tab:red",
}


# The non-learned baseline (``--policy go-to-goal``): a = a_max tanh((kp (goal - p) - kd v) / a_max), blind to
# the latent. Through the guard and the recovery it measures what the safety layers do without the agent.
GO_TO_GOAL_KP_1_S2 = 1.0
GO_TO_GOAL_KD_1_S = 2.0


@dataclass
class EpisodeResult:
    """One evaluated episode (what the JSON keeps).

    From ``astar_length_m`` on: its difficulty and mission metrics (`mission_metrics.episode_mission`; None
    where one does not apply); the defaults stand for a record written before them.
    """

    set: str
    layout_seed: int
    spawn_enu_m: list[float]
    goal_enu_m: list[float]
    outcome: str
    raw_outcome: str
    time_s: float
    timeout_s: float
    distance_m: float
    final_goal_distance_m: float
    similarity: float | None
    collision_geoms: list[str]
    path_length_m: float
    positions_enu_m: list[list[float]]
    ticks: int = 0
    recovery_ticks: int = 0
    astar_length_m: float | None = None
    path_ratio: float | None = None
    difficulty_bin: str = UNKNOWN_BIN
    line_blocked_fraction: float | None = None
    mission_progress: float | None = None
    goal_velocity_m_s: float | None = None


def recovery_table(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """How much the stuck recovery flew: its share of the ticks, and the episodes it took over in."""
    ticks = sum(r.ticks for r in results)
    recovery_ticks = sum(r.recovery_ticks for r in results)
    used = [r for r in results if r.recovery_ticks > 0]
    return {
        "ticks": ticks,
        "recovery_ticks": recovery_ticks,
        "tick_share": recovery_ticks / ticks if ticks else math.nan,
        "episodes_with_recovery": len(used),
        "goals_with_recovery": sum(r.outcome == "goal" for r in used),
    }


def timing_stats(times_s: Sequence[float]) -> dict[str, float]:
    """mean, std, p99 and max in milliseconds, and the count."""
    if not times_s:
        return {"n": 0, "mean_ms": math.nan, "std_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    t = 1e3 * np.asarray(times_s, dtype=np.float64)
    return {
        "n": int(t.size),
        "mean_ms": float(t.mean()),
        "std_ms": float(t.std()),
        "p99_ms": float(np.percentile(t, 99)),
        "max_ms": float(t.max()),
    }


def outcome_table(results: Sequence[EpisodeResult], classified: bool) -> dict[str, Any]:
    """Counts and percentages per outcome (percentages sum to 100)."""
    names = [o for o in OUTCOMES if o != "collision"] if classified else ["goal", "collision", "timeout"]
    counts = {o: sum(r.outcome == o for r in results) for o in names}
    n = len(results)
    return {
        "episodes": n,
        "counts": counts,
        "percent": {o: 100.0 * c / n if n else math.nan for o, c in counts.items()},
    }


def _pct(v: float) -> str:
    return "-" if math.isnan(v) else f"{round(v):d} %"


def _ms(v: float) -> str:
    return "-" if math.isnan(v) else f"{v:.2f}"


def _flier(report: dict[str, Any]) -> str:
    """Who flew, through which safety layers (the report's first sentence)."""
    cfg = report["config"]
    if report["policy_kind"] == "expert":
        flier = "the privileged expert (RRG, committed)"
    elif report["policy_kind"] == "go-to-goal":
        flier = (
            f"the non-learned go-to-goal baseline (a = a_max tanh((kp (goal - p) - kd v) / a_max), kp "
            f"{GO_TO_GOAL_KP_1_S2:g}, kd {GO_TO_GOAL_KD_1_S:g}, blind to the latent)"
            + (" through the onboard collision guard" if cfg["rollout"].get("collision_guard", False) else "")
        )
    elif cfg["rollout"].get("collision_guard", False):
        flier = "the agent through the onboard collision guard (onboard/control/collision_guard.py)"
    else:
        flier = "the agent alone (no collision guard)"
    if report["policy_kind"] != "expert" and cfg["rollout"].get("progress_recovery", False):
        flier += (
            ", with the stuck recovery (onboard/control/progress_recovery.py) flying towards the goal where "
            "the agent stops making progress"
        )
    elif report["policy_kind"] != "expert":
        flier += ", no stuck recovery"
    return flier


def _intro_lines(report: dict[str, Any]) -> list[str]:
    """The title, the settings, the models and the collision rule."""
    lines = [f"# Evaluation: {report['label']}", ""]
    cfg = report["config"]
    models = report["models"]
    lines += [
        f"Flown by {_flier(report)}; {cfg['episodes_per_set']} episodes per layout set over {cfg['layouts_per_set']} "
        f"`{cfg['world_kind']}` layouts each, seed {cfg['seed']}. Goal radius {cfg['rollout']['goal_radius_m']} m, "
        f"timeout {cfg['rollout']['timeout_s_per_m']} s per metre"
        + (f" (capped at {cfg['rollout']['max_time_s']} s)" if cfg["rollout"]["max_time_s"] else "")
        + f", control at {cfg['rollout']['control_rate_hz']:g} Hz.",
        "",
        f"Models: encoder `{models['encoder']}` (revision {models['encoder_revision']})"
        + (f", agent `{models['agent']}` (revision {models['agent_revision']})" if models["agent"] else "")
        + (f", decoder `{models['decoder']}`" if models["decoder"] else "")
        + ".",
        "",
    ]
    if report["collisions_classified"]:
        lines += [
            "Collisions are classified with the thesis 4.5.4 rule: XNOR similarity of the 10 x 10 x 3 voxel "
            "neighbourhood of the encoder's input and of the decoded latent over the last 5 scans; below "
            f"{100 * cfg['similarity_threshold']:.0f} % the collision is encoder-caused."
            + (
                " The expert flies on the true geometry, so for it the split only says how well the encoder "
                "would have represented the obstacle it hit."
                if report["policy_kind"] == "expert"
                else ""
            ),
            "",
        ]
    else:
        lines += ["No decoder was given: collisions are not classified.", ""]
    return lines


def _set_lines(report: dict[str, Any]) -> list[str]:
    """One section per layout set: outcome table, mission table, what the stuck recovery flew."""
    lines: list[str] = []
    for s, table in report["outcomes"].items():
        seeds = report["layout_seeds"][s]
        lines += [
            f"## {s.capitalize()} layouts",
            "",
            f"{table['episodes']} episodes, layout seeds {seeds[0]}..{seeds[-1]} ({s} split).",
            "",
        ]
        names = list(table["counts"])
        lines.append("| " + " | ".join(OUTCOME_TITLES[o] for o in names) + " |")
        lines.append("|" + "---|" * len(names))
        lines.append("| " + " | ".join(str(table["counts"][o]) for o in names) + " |")
        lines.append("| " + " | ".join(_pct(table["percent"][o]) for o in names) + " |")
        lines.append("")
        lines += mission_markdown(report["mission"][s]) if "mission" in report else []
        rec = report.get("recovery", {}).get(s)
        if rec and rec["ticks"] and report["policy_kind"] != "expert":
            lines += [
                f"The stuck recovery, not the agent, flew {rec['recovery_ticks']} of {rec['ticks']} control "
                f"ticks ({100 * rec['tick_share']:.1f} %); it took over in {rec['episodes_with_recovery']} "
                f"episodes, {rec['goals_with_recovery']} of which reached the goal.",
                "",
            ]
    return lines


def _timing_lines(report: dict[str, Any]) -> list[str]:
    """The timing table (thesis tables 4.2 and 4.3) and how it was measured."""
    t = report["timing"]
    lines = [
        "## Timing",
        "",
        "Measured side by side in this run, on this machine (wall clock per call).",
        "",
    ]
    workers = report["config"].get("workers", 1)
    if report["config"].get("backend") == "ray":
        lines += [
            f"The episodes flew on {workers} Ray actor(s) (Ray at `{report['config']['ray_address']}`): these "
            "times were taken wherever the actors ran, not necessarily on this machine, with the cores there "
            "shared with the other actors and tasks; time with one local worker for the tables 4.2 and 4.3.",
            "",
        ]
    elif workers > 1:
        lines += [
            f"The episodes flew in {workers} processes at once: these times were taken with the cores shared "
            "between them, not as the vehicle runs; time with one worker for the tables 4.2 and 4.3.",
            "",
        ]
    lines += [
        "| Process | mean [ms] | std [ms] | p99 [ms] | calls |",
        "|---|---|---|---|---|",
    ]
    rows = [
        ("TSDF creation (per scan)", "tsdf"),
        ("Encoder (per scan)", "encoder"),
        ("Agent (per tick, incl. accel -> attitude)", "agent"),
        ("Expert path planning (fresh RRG plans)", "expert_planning"),
        ("Expert planning and control (per tick)", "expert_tick"),
    ]
    for title, key in rows:
        s = t[key]
        lines.append(
            f"| {title} | {_ms(s['mean_ms'])} | {_ms(s['std_ms'])} | {_ms(s['p99_ms'])} | {s['n']} |"
        )
    if report["policy_kind"] == "expert" and report["models"]["agent"] is None:
        lines += ["", "The agent row times an untrained large (128-256-128) MLP: the architecture's cost."]
    return lines


def markdown_report(report: dict[str, Any]) -> str:
    """The report in the format of thesis tables 4.4-4.11 (one per layout set) and 4.2/4.3 (timing)."""
    lines = _intro_lines(report) + _set_lines(report) + _timing_lines(report)
    lines += ["", "## Trajectories", ""]
    for s, png in report.get("plots", {}).items():
        lines += [f"![{s} layouts]({png})", ""]
    if report.get("wire"):
        lines += wire_markdown(report["wire"]["episodes"], report["wire"]["plot"])
    if report.get("recordings"):
        lines += recordings_markdown(report["recordings"])
    wall = f"Wall time of the evaluation: {report['wall_s']:.1f} s"
    if report.get("wire"):
        wall += f" in process, {report['wire']['wall_s']:.1f} s over the wire"
    lines += [wall + ".", ""]
    return "\n".join(lines)
