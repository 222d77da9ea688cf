"""The in-process episode and its wire twin side by side: path figures, the comparison and its report section.

``hil.wire`` flies the wire episode and re-exports these; training's harness (``training.evaluation.wire``)
uses them through it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from hil.wire import WireEpisode


@dataclass
class PathComparison:
    """The in-process episode and its wire twin, side by side.

    Attributes:
        in_process_outcome: the harness's outcome (collisions attributed when a decoder was given).
        wire_outcome: the wire outcome.
        same_outcome: equal after collapsing the attributed collision classes into "collision".
        in_process_path_length_m: path length in process (true positions).
        wire_path_length_m: path length over the wire (estimated positions).
        in_process_time_s: episode time in process.
        wire_time_s: episode time over the wire (from the mission start).
        in_process_time_to_goal_s: the time when it ended at the goal, else None.
        wire_time_to_goal_s: the same over the wire.
        max_path_distance_m: symmetric Hausdorff distance between the two paths: the farthest any point of
            one path is from the other path (shape, regardless of timing).
        max_time_aligned_distance_m: largest distance between the two positions at equal episode time, over
            the time both flew.
        final_position_distance_m: distance between the two end points.
        start_offset_m: distance between the two start points (the wire starts where the takeoff ended).
    """

    in_process_outcome: str
    wire_outcome: str
    same_outcome: bool
    in_process_path_length_m: float
    wire_path_length_m: float
    in_process_time_s: float
    wire_time_s: float
    in_process_time_to_goal_s: float | None
    wire_time_to_goal_s: float | None
    max_path_distance_m: float
    max_time_aligned_distance_m: float
    final_position_distance_m: float
    start_offset_m: float


# ----------------------------------------------------------------------------------------- path figures


def path_length_m(positions_enu_m: npt.ArrayLike) -> float:
    """Sum of the segment lengths of a (T, 3) path (0 for fewer than two points)."""
    p = np.asarray(positions_enu_m, dtype=np.float64).reshape(-1, 3)
    if len(p) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def hausdorff_m(a_enu_m: npt.ArrayLike, b_enu_m: npt.ArrayLike) -> float:
    """Symmetric discrete Hausdorff distance between two (T, 3) paths (NaN when one is empty).

    At 50 Hz and a few m/s the samples are centimetres apart, so the discrete distance is within a few cm
    of the continuous one.
    """
    a = np.asarray(a_enu_m, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b_enu_m, dtype=np.float64).reshape(-1, 3)
    if len(a) == 0 or len(b) == 0:
        return math.nan
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


def max_time_aligned_distance_m(
    a_times_s: npt.ArrayLike, a_enu_m: npt.ArrayLike, b_times_s: npt.ArrayLike, b_enu_m: npt.ArrayLike
) -> float:
    """Largest distance between path a at its sample times and path b interpolated there, where both flew."""
    ta = np.asarray(a_times_s, dtype=np.float64).reshape(-1)
    tb = np.asarray(b_times_s, dtype=np.float64).reshape(-1)
    a = np.asarray(a_enu_m, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b_enu_m, dtype=np.float64).reshape(-1, 3)
    if len(ta) == 0 or len(tb) == 0:
        return math.nan
    keep = (ta >= tb[0]) & (ta <= tb[-1])
    if not keep.any():
        return math.nan
    b_at = np.stack([np.interp(ta[keep], tb, b[:, k]) for k in range(3)], axis=1)
    return float(np.linalg.norm(a[keep] - b_at, axis=1).max())


def _collapse(outcome: str) -> str:
    return "collision" if outcome.endswith("collision") else outcome


def compare(
    in_process_outcome: str,
    in_process_time_s: float,
    in_process_positions_enu_m: npt.ArrayLike,
    control_rate_hz: float,
    wire: WireEpisode,
) -> PathComparison:
    """Compares an in-process episode (positions at every control tick) with its wire twin."""
    p_in = np.asarray(in_process_positions_enu_m, dtype=np.float64).reshape(-1, 3)
    t_in = np.arange(len(p_in)) / control_rate_hz
    p_w = wire.positions_enu_m.reshape(-1, 3)
    both = len(p_in) > 0 and len(p_w) > 0
    return PathComparison(
        in_process_outcome=in_process_outcome,
        wire_outcome=wire.outcome,
        same_outcome=_collapse(in_process_outcome) == _collapse(wire.outcome),
        in_process_path_length_m=path_length_m(p_in),
        # No wire path (the mission never started) is not a path of length 0.
        wire_path_length_m=wire.path_length_m if len(p_w) else math.nan,
        in_process_time_s=float(in_process_time_s),
        wire_time_s=wire.time_s,
        in_process_time_to_goal_s=float(in_process_time_s) if in_process_outcome == "goal" else None,
        wire_time_to_goal_s=wire.time_s if wire.outcome == "goal" else None,
        max_path_distance_m=hausdorff_m(p_in, p_w),
        max_time_aligned_distance_m=max_time_aligned_distance_m(t_in, p_in, wire.times_s, p_w),
        final_position_distance_m=float(np.linalg.norm(p_in[-1] - p_w[-1])) if both else math.nan,
        start_offset_m=float(np.linalg.norm(p_in[0] - p_w[0])) if both else math.nan,
    )


# ------------------------------------------------------------------------------------------- report


def wire_markdown(rows: Sequence[dict[str, Any]], png: str | None) -> list[str]:
    """The Markdown section of the side-by-side comparison (``rows``: the report's wire episodes)."""

    def num(v: Any, fmt: str = ".2f") -> str:
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)

    lines = [
        "## In process vs over the wire",
        "",
        "The first episodes of each layout set flown again with `latentpilot-sim` and `latentpilot-onboard` as "
        "separate processes on loopback (MAVLink, Ouster LiDAR packets, PX4 Takeoff then Offboard), from the "
        "same layout, spawn and goal. Wire times count from the mission start (Offboard accepted, sim time); "
        "the wire path is the autopilot's estimate on the GCS link, the in-process path the true position. "
        "Wire collisions are unattributed: the encoder-vs-agent rule needs the occupancy neighbourhood, "
        "which stays inside the onboard process. Max distance: the symmetric Hausdorff distance between the "
        "two paths (and at equal time). A wire run is *degraded* when the SITL fell behind real time or the "
        "onboard runtime braked on stale inputs: it then tells about the machine, not about the policy.",
        "",
        "| set | layout | in process | wire | same | path in/wire [m] | time in/wire [s] | max dist [m] "
        "| max dist at equal t [m] | takeoff [s] | tick p99 [ms] | missed deadlines | SITL RTF / max lag [s] "
        "| wire run | wall [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        c, w = r["comparison"], r["wire"]
        tick = w.get("onboard", {}).get("timings_ms", {}).get("tick", {})
        lines.append(
            f"| {r['set']} | {r['layout_seed']} | {c['in_process_outcome']} | {w['outcome']} "
            f"| {'yes' if c['same_outcome'] else 'no'} "
            f"| {num(c['in_process_path_length_m'])} / {num(c['wire_path_length_m'])} "
            f"| {num(c['in_process_time_s'], '.1f')} / {num(c['wire_time_s'], '.1f')} "
            f"| {num(c['max_path_distance_m'])} | {num(c['max_time_aligned_distance_m'])} "
            f"| {num(w['takeoff_s'], '.1f')} | {num(tick.get('p99'))} "
            f"| {w.get('onboard', {}).get('deadline_misses', '-')} "
            f"| {num(w.get('sitl', {}).get('realtime_factor'))} / {num(w.get('sitl', {}).get('max_lag_s'))} "
            f"| {'degraded' if w.get('degraded') else 'clean'} | {num(w['wall_s'], '.0f')} |"
        )
    reasons = [
        f"- {r['set']} {r['layout_seed']}: {r['wire']['reason']}"
        + (f" (degraded: {r['wire']['degraded']})" if r["wire"].get("degraded") else "")
        + (f"; {r['wire']['attempts']} attempts" if r["wire"].get("attempts", 1) > 1 else "")
        for r in rows
    ]
    lines += ["", "Wire outcomes:", "", *reasons, ""]
    if png:
        lines += [f"![in process vs wire]({png})", ""]
    return lines
