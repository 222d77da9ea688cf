"""Paired comparison of evaluation runs flown on the same episodes.

Two policies flown by ``latentpilot-evaluate`` with the same world kind, sets, layouts, offset and seed fly the
same episodes (spawn, goal, simulator noise). Comparing their goal rates as two independent proportions wastes
that pairing: most episodes are easy for both, and the question is only about the episodes where they differ.
This module lines the episodes up, counts the discordant pairs (reached by one policy only) and applies the
exact two-sided sign test (McNemar's exact test) to them.

Runs that do not hold the same episodes are refused, naming the first that differs, unless ``common_only`` asks
for the episodes they share (for a run stopped part-way).

Where the runs record their mission metrics (`training.evaluation.mission_metrics`), each pair also gets the
paired mean differences of mission progress (over the episodes both record it for) and of goal velocity (over
the episodes both reached), and its goal counts per difficulty bin (`compare_missions`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from scipy.stats import binomtest

from configflags import add_config_flags, config_from_args, flag
from training.evaluation.difficulty import DIFFICULTY_BINS
from training.evaluation.mission_metrics import UNKNOWN_BIN, bin_label
from training.evaluation.report import OUTCOME_TITLES, OUTCOMES

# Spawns and goals are stored as floats from the same seeded draw; millimetres tell episodes apart without
# depending on the last bits of a JSON round trip.
_POSITION_DECIMALS = 3

EpisodeKey = tuple[str, int, tuple[float, ...], tuple[float, ...]]


class EvaluationFileError(ValueError):
    """An evaluation run that cannot be read or compared."""


@dataclass(frozen=True)
class EvaluationRun:
    """The episodes of one ``evaluation.json``, in flight order.

    Attributes:
        path: the file read.
        label: the run's label (``--label``), or the file's folder name.
        keys: (set, layout seed, spawn ENU m, goal ENU m) of each episode.
        outcomes: the outcome of each episode (one of ``harness.OUTCOMES``).
        world_kind: the layout family flown, where the file records it.
        progress: each episode's mission progress (NaN where the file has none); empty: none recorded.
        goal_velocity_m_s: each episode's goal velocity (NaN where none); empty: none recorded.
        difficulty_bins: each episode's difficulty bin (``UNKNOWN_BIN`` where none); empty: none recorded.
    """

    path: Path
    label: str
    keys: tuple[EpisodeKey, ...]
    outcomes: tuple[str, ...]
    world_kind: str | None = None
    progress: tuple[float, ...] = ()
    goal_velocity_m_s: tuple[float, ...] = ()
    difficulty_bins: tuple[str, ...] = ()

    def outcome_of(self) -> dict[EpisodeKey, str]:
        """Map each episode to its outcome."""
        return dict(zip(self.keys, self.outcomes, strict=True))

    def column_of(self, name: str) -> dict[EpisodeKey, Any]:
        """Map each episode to its value in a column ("progress", "goal_velocity_m_s" or "difficulty_bins").

        Where the file recorded none, each maps to the column's missing value (NaN, ``UNKNOWN_BIN``).
        """
        values = getattr(self, name)
        if not values:
            return dict.fromkeys(self.keys, UNKNOWN_BIN if name == "difficulty_bins" else math.nan)
        return dict(zip(self.keys, values, strict=True))


@dataclass(frozen=True)
class PairedResult:
    """Goal outcomes of two runs over the episodes both flew.

    Attributes:
        first, second: the runs' labels.
        episodes: episodes compared.
        both: reached by both.
        first_only: reached by the first only.
        second_only: reached by the second only.
        neither: reached by neither.
        p_value: exact two-sided sign test on (first_only, second_only); 1.0 where no pair is discordant.
    """

    first: str
    second: str
    episodes: int
    both: int
    first_only: int
    second_only: int
    neither: int
    p_value: float


@dataclass(frozen=True)
class PairedMission:
    """Mission metrics of two runs over the episodes both flew.

    Attributes:
        first, second: the runs' labels.
        progress_pairs: episodes for which both runs record a mission progress.
        progress_mean_difference: mean over those of first minus second (NaN without any).
        goal_velocity_pairs: episodes both runs reached the goal in.
        goal_velocity_mean_difference_m_s: mean over those of first minus second goal velocity (NaN without).
        by_difficulty: per difficulty bin (the first run's that records one), the goal counts of `PairedResult`:
            ``episodes``, ``both``, ``first_only``, ``second_only``, ``neither`` and the sign test's ``p_value``.
    """

    first: str
    second: str
    progress_pairs: int
    progress_mean_difference: float
    goal_velocity_pairs: int
    goal_velocity_mean_difference_m_s: float
    by_difficulty: dict[str, dict[str, float | int]]


def _rounded(values: Any, what: str, path: Path, index: int) -> tuple[float, ...]:
    try:
        out = tuple(round(float(v), _POSITION_DECIMALS) for v in values)
    except (TypeError, ValueError) as exc:
        raise EvaluationFileError(f"{path}: episode {index}: {what} is not a list of numbers") from exc
    if len(out) != 3 or not all(math.isfinite(v) for v in out):
        raise EvaluationFileError(f"{path}: episode {index}: {what} must be 3 finite numbers, got {values!r}")
    return out


def load_run(path: str | Path) -> EvaluationRun:
    """Read an evaluation run: its folder or its ``evaluation.json``.

    Raises:
        EvaluationFileError: the file is missing, is not JSON, or lacks the per-episode records.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "evaluation.json"
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError as exc:
        raise EvaluationFileError(f"{p}: no such file (a latentpilot-evaluate output folder?)") from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise EvaluationFileError(f"{p}: not a readable JSON file ({exc})") from exc
    episodes = data.get("episodes") if isinstance(data, dict) else None
    if not isinstance(episodes, list) or not episodes:
        raise EvaluationFileError(f"{p}: no 'episodes' list (written by an older latentpilot-evaluate?)")
    keys: list[EpisodeKey] = []
    outcomes: list[str] = []
    columns: dict[str, list[Any]] = {"progress": [], "goal_velocity_m_s": [], "difficulty_bins": []}
    for i, ep in enumerate(episodes):
        if not isinstance(ep, dict):
            raise EvaluationFileError(f"{p}: episode {i} is not an object")
        try:
            set_name, seed, outcome = str(ep["set"]), int(ep["layout_seed"]), str(ep["outcome"])
            spawn, goal = ep["spawn_enu_m"], ep["goal_enu_m"]
        except (KeyError, TypeError, ValueError) as exc:
            raise EvaluationFileError(
                f"{p}: episode {i} lacks set/layout_seed/spawn/goal/outcome ({exc})"
            ) from exc
        if outcome not in OUTCOMES:
            raise EvaluationFileError(
                f"{p}: episode {i}: unknown outcome {outcome!r} (expected one of {OUTCOMES})"
            )
        keys.append(
            (set_name, seed, _rounded(spawn, "spawn_enu_m", p, i), _rounded(goal, "goal_enu_m", p, i))
        )
        outcomes.append(outcome)
        columns["progress"].append(_number(ep.get("mission_progress"), "mission_progress", p, i))
        columns["goal_velocity_m_s"].append(_number(ep.get("goal_velocity_m_s"), "goal_velocity_m_s", p, i))
        columns["difficulty_bins"].append(str(ep.get("difficulty_bin") or UNKNOWN_BIN))
    if len(set(keys)) != len(keys):
        raise EvaluationFileError(f"{p}: the same episode (set, layout, spawn, goal) appears twice")
    label = data.get("label") or p.parent.name
    recorded = any("difficulty_bin" in ep for ep in episodes)
    config = data.get("config")
    kind = config.get("world_kind") if isinstance(config, dict) else None
    return EvaluationRun(
        path=p,
        label=str(label),
        keys=tuple(keys),
        outcomes=tuple(outcomes),
        world_kind=None if kind is None else str(kind),
        # A file written before the mission metrics records none: empty columns, not columns of NaN.
        progress=tuple(columns["progress"]) if recorded else (),
        goal_velocity_m_s=tuple(columns["goal_velocity_m_s"]) if recorded else (),
        difficulty_bins=tuple(columns["difficulty_bins"]) if recorded else (),
    )


def _number(value: Any, what: str, path: Path, index: int) -> float:
    """A per-episode metric of a file: NaN where it records none (null, or the key absent)."""
    if value is None:
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError) as exc:
        raise EvaluationFileError(f"{path}: episode {index}: {what} is not a number: {value!r}") from exc


def _aligned(runs: Sequence[EvaluationRun], common_only: bool) -> list[EpisodeKey]:
    """The episodes to compare, in the first run's order."""
    first = runs[0]
    kinds = {r.world_kind for r in runs if r.world_kind is not None}
    if len(kinds) > 1:
        flown = ", ".join(f"{r.path}: {r.world_kind}" for r in runs)
        raise EvaluationFileError(f"the runs flew different layout families ({flown})")
    if common_only:
        shared = set(first.keys).intersection(*(r.keys for r in runs[1:]))
        if not shared:
            raise EvaluationFileError("the runs share no episode (different world, offset or seed?)")
        return [k for k in first.keys if k in shared]
    for run in runs[1:]:
        if run.keys == first.keys:
            continue
        if len(run.keys) != len(first.keys):
            raise EvaluationFileError(
                f"{run.path} has {len(run.keys)} episodes, {first.path} has {len(first.keys)}: not the same "
                "episodes (use --common for those they share)"
            )
        index = next(i for i, (a, b) in enumerate(zip(first.keys, run.keys, strict=True)) if a != b)
        raise EvaluationFileError(
            f"episode {index} differs: {first.keys[index]} in {first.path}, {run.keys[index]} in {run.path} "
            "(the same --world, --sets, --layouts, --episodes, --layout-offset and --seed fly the same episodes)"
        )
    return list(first.keys)


def sign_test_p(first_only: int, second_only: int) -> float:
    """Exact two-sided sign test of the discordant pairs (1.0 where there are none)."""
    n = first_only + second_only
    if n == 0:
        return 1.0
    return float(binomtest(first_only, n, 0.5, alternative="two-sided").pvalue)


def compare_runs(
    runs: Sequence[EvaluationRun], common_only: bool = False
) -> tuple[list[EpisodeKey], list[PairedResult]]:
    """Line up the runs' episodes and compare every pair of runs on goals reached.

    Returns:
        The episodes compared, and one result per pair (first, second) in the order the runs were given.

    Raises:
        EvaluationFileError: fewer than two runs, or runs that do not hold the same episodes.
    """
    if len(runs) < 2:
        raise EvaluationFileError("give at least two evaluation runs to compare")
    keys = _aligned(runs, common_only)
    by_key = [r.outcome_of() for r in runs]
    reached = [[outcomes[k] == "goal" for k in keys] for outcomes in by_key]
    results: list[PairedResult] = []
    for i in range(len(runs)):
        for j in range(i + 1, len(runs)):
            pairs = Counter(zip(reached[i], reached[j], strict=True))
            a, b = pairs[(True, False)], pairs[(False, True)]
            results.append(
                PairedResult(
                    first=runs[i].label,
                    second=runs[j].label,
                    episodes=len(keys),
                    both=pairs[(True, True)],
                    first_only=a,
                    second_only=b,
                    neither=pairs[(False, False)],
                    p_value=sign_test_p(a, b),
                )
            )
    return keys, results


def outcome_counts(run: EvaluationRun, keys: Sequence[EpisodeKey]) -> dict[str, int]:
    """Episodes of each outcome among ``keys``."""
    by_key = run.outcome_of()
    counts = Counter(by_key[k] for k in keys)
    return {o: counts[o] for o in OUTCOMES}


def _mean_difference(a: Sequence[float], b: Sequence[float]) -> tuple[int, float]:
    """(pairs with both finite, mean of a - b over them; NaN without any)."""
    d = [x - y for x, y in zip(a, b, strict=True) if math.isfinite(x) and math.isfinite(y)]
    return len(d), (sum(d) / len(d) if d else math.nan)


def compare_missions(runs: Sequence[EvaluationRun], keys: Sequence[EpisodeKey]) -> list[PairedMission]:
    """Every pair of runs (in `compare_runs`'s order) on mission progress, goal velocity and goals per bin.

    Args:
        runs: the runs.
        keys: the episodes to compare (`compare_runs`'s).
    """
    bins_of = [r.column_of("difficulty_bins") for r in runs]
    # The difficulty depends on the geometry only: the first run that records an episode's bin names it.
    bins = [next((b[k] for b in bins_of if b[k] != UNKNOWN_BIN), UNKNOWN_BIN) for k in keys]
    progress = [[column[k] for k in keys] for column in (r.column_of("progress") for r in runs)]
    velocity = [[column[k] for k in keys] for column in (r.column_of("goal_velocity_m_s") for r in runs)]
    reached = [[outcomes[k] == "goal" for k in keys] for outcomes in (r.outcome_of() for r in runs)]
    order = [*DIFFICULTY_BINS, *sorted(set(bins) - set(DIFFICULTY_BINS))]
    out: list[PairedMission] = []
    for i in range(len(runs)):
        for j in range(i + 1, len(runs)):
            by_difficulty: dict[str, dict[str, float | int]] = {}
            for name in order:
                pairs = Counter((reached[i][n], reached[j][n]) for n, b in enumerate(bins) if b == name)
                a, b = pairs[(True, False)], pairs[(False, True)]
                by_difficulty[name] = {
                    "episodes": sum(pairs.values()),
                    "both": pairs[(True, True)],
                    "first_only": a,
                    "second_only": b,
                    "neither": pairs[(False, False)],
                    "p_value": sign_test_p(a, b),
                }
            n_progress, d_progress = _mean_difference(progress[i], progress[j])
            n_velocity, d_velocity = _mean_difference(velocity[i], velocity[j])
            out.append(
                PairedMission(
                    first=runs[i].label,
                    second=runs[j].label,
                    progress_pairs=n_progress,
                    progress_mean_difference=d_progress,
                    goal_velocity_pairs=n_velocity,
                    goal_velocity_mean_difference_m_s=d_velocity,
                    by_difficulty=by_difficulty,
                )
            )
    return out


def _signed(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:+.3f}"


def mission_markdown(missions: Sequence[PairedMission]) -> str:
    """The paired mission differences and the per-bin goal counts, as Markdown."""
    lines = [
        "",
        "Mission metrics, paired: mean differences first minus second, progress over the episodes both record "
        "it for, goal velocity over those both reached; then the goals per difficulty bin (path ratio).",
        "",
        "| first | second | progress pairs | mean progress difference | goal velocity pairs | mean goal velocity "
        "difference [m/s] |",
        "|---|---|---|---|---|---|",
    ]
    for m in missions:
        lines.append(
            f"| {m.first} | {m.second} | {m.progress_pairs} | {_signed(m.progress_mean_difference)} | "
            f"{m.goal_velocity_pairs} | {_signed(m.goal_velocity_mean_difference_m_s)} |"
        )
    lines += [
        "",
        "| first | second | difficulty | episodes | both reached | first only | second only | neither | sign test p |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m in missions:
        for name, c in m.by_difficulty.items():
            if c["episodes"]:
                lines.append(
                    f"| {m.first} | {m.second} | {bin_label(name)} | {c['episodes']} | {c['both']} | "
                    f"{c['first_only']} | {c['second_only']} | {c['neither']} | {c['p_value']:.3g} |"
                )
    return "\n".join(lines) + "\n"


def markdown(
    runs: Sequence[EvaluationRun], keys: Sequence[EpisodeKey], results: Sequence[PairedResult]
) -> str:
    """The per-run outcome table and the paired table, as Markdown."""
    n = len(keys)
    shown = [o for o in OUTCOMES if any(outcome_counts(r, keys)[o] for r in runs)]
    lines = [f"{n} episodes, flown by every run", ""]
    lines.append("| run | " + " | ".join(OUTCOME_TITLES[o] for o in shown) + " |")
    lines.append("|---" * (len(shown) + 1) + "|")
    for run in runs:
        counts = outcome_counts(run, keys)
        cells = [f"{counts[o]} ({100.0 * counts[o] / n:.1f} %)" for o in shown]
        lines.append(f"| {run.label} | " + " | ".join(cells) + " |")
    lines += ["", "| first | second | both reached | first only | second only | neither | sign test p |"]
    lines.append("|---|---|---|---|---|---|---|")
    for r in results:
        lines.append(
            f"| {r.first} | {r.second} | {r.both} | {r.first_only} | {r.second_only} | {r.neither} | {r.p_value:.3g} |"
        )
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class CompareOptions:
    """What ``latentpilot-compare-evals`` compares (its runs are the positional arguments).

    Attributes:
        set_name: compare only this layout set (train, val or test; none: every set the runs flew).
        common: compare the episodes all runs share (a stopped run), instead of refusing runs whose episodes
            differ.
    """

    set_name: str | None = field(default=None, metadata=flag(name="--set", metavar="SET"))
    common: bool = False


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="latentpilot-compare-evals",
        description="Compare latentpilot-evaluate runs flown on the same episodes: outcomes per run, and per pair "
        "of runs the episodes reached by one only, with the exact sign test on them; where the runs record them, "
        "the paired mission-metric differences and the goals per difficulty bin.",
    )
    parser.add_argument("runs", nargs="+", help="evaluation output folders or their evaluation.json")
    add_config_flags(parser, CompareOptions)
    parser.add_argument("--json", type=Path, help="also write the comparison here (default: none)")
    args = parser.parse_args(argv)
    options = config_from_args(parser, args, base=CompareOptions())
    try:
        runs = [load_run(p) for p in args.runs]
        if options.set_name is not None:
            runs = [_only_set(r, options.set_name) for r in runs]
        keys, results = compare_runs(runs, common_only=options.common)
    except EvaluationFileError as exc:
        print(f"latentpilot-compare-evals: {exc}", file=sys.stderr)
        return 2
    missions = compare_missions(runs, keys)
    sys.stdout.write(markdown(runs, keys, results))
    if any(r.difficulty_bins for r in runs):  # files written before the mission metrics print as they did
        sys.stdout.write(mission_markdown(missions))
    if args.json is not None:
        payload = {
            "episodes": len(keys),
            "runs": {str(r.path): {"label": r.label, "outcomes": outcome_counts(r, keys)} for r in runs},
            "pairs": [vars(r) for r in results],
            "mission_pairs": [asdict(m) for m in missions],
        }
        args.json.write_text(json.dumps(payload, indent=1))
    return 0


def _only_set(run: EvaluationRun, set_name: str) -> EvaluationRun:
    keep = [i for i, k in enumerate(run.keys) if k[0] == set_name]
    if not keep:
        sets = sorted({k[0] for k in run.keys})
        raise EvaluationFileError(f"{run.path}: no episode of set {set_name!r} (it has {sets})")

    def kept(column: tuple[Any, ...]) -> tuple[Any, ...]:
        return tuple(column[i] for i in keep) if column else ()

    return EvaluationRun(
        path=run.path,
        label=run.label,
        keys=kept(run.keys),
        outcomes=kept(run.outcomes),
        world_kind=run.world_kind,
        progress=kept(run.progress),
        goal_velocity_m_s=kept(run.goal_velocity_m_s),
        difficulty_bins=kept(run.difficulty_bins),
    )


if __name__ == "__main__":
    raise SystemExit(main())
