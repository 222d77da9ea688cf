"""Evaluation over layout families: each agent with and without the safety layers beside the go-to-goal baseline.

``latentpilot-evaluate-families`` flies, for every layout family asked for, the same episodes (same layouts,
spawns, goals and simulator seeds) with every *variant*: an agent or the non-learned go-to-goal pull, each with
a choice of the onboard safety layers (the collision guard, the stuck recovery). One ``latentpilot-evaluate``
run per (family, variant) goes into ``OUT/<family>/<variant>/`` (so each one resumes where it was stopped), and
the summary ``OUT/families.md`` / ``families.json`` holds per family the outcome shares, the mission metrics
and every agent variant paired with every go-to-goal variant on goals reached (``latentpilot-compare-evals``'
exact sign test). This is the table the headline of an agent comes from: what the learned part does alone,
with the guard, and as deployed, next to what a pull to the goal does through the same layers.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal

from configflags import add_config_flags, config_from_args, flag
from onboard.policy import ModelLoadError
from sim_bridge.worlds import WORLD_KINDS
from training.agent.rollout import RolloutConfig
from training.console import line_buffered_stdout
from training.evaluation.compare import EvaluationFileError, compare_runs, load_run
from training.evaluation.difficulty import DIFFICULTY_BINS, UNREACHABLE_BIN
from training.evaluation.harness import EvalConfig, evaluate

COLLISION_OUTCOMES = ("agent_collision", "encoder_collision", "collision")
SAFETY: dict[str, tuple[bool, bool]] = {
    "alone": (False, False),
    "guard": (True, False),
    "deployed": (True, True),
}
"""Safety layers by name: (collision guard, stuck recovery). "deployed" is the onboard runtime's default."""


def _names(choices: Sequence[str]) -> Callable[[str], tuple[str, ...]]:
    def parse(text: str) -> tuple[str, ...]:
        names = tuple(n.strip() for n in text.split(",") if n.strip())
        unknown = [n for n in names if n not in choices]
        if not names or unknown or len(set(names)) != len(names):
            raise argparse.ArgumentTypeError(
                f"expected distinct names of {', '.join(choices)}, comma-separated; got {text!r}"
            )
        return names

    return parse


@dataclass(frozen=True)
class FamiliesConfig:
    """What ``latentpilot-evaluate-families`` flies besides the episodes (those are an ``EvalConfig``).

    Attributes:
        families: layout families, each flown by every variant (keys of ``sim_bridge.worlds.WORLD_KINDS``).
        agent_safety: safety layers the agents fly with (``SAFETY``: alone = the raw output, guard = through
            the collision guard, deployed = guard and stuck recovery).
        baseline_safety: safety layers the go-to-goal baseline flies with (``SAFETY``, as ``agent_safety``).
    """

    families: tuple[str, ...] = field(
        default=("room", "baffles", "poles", "hall", "trap", "doorways"),
        metadata=flag(parse=_names(sorted(WORLD_KINDS)), metavar="FAMILY,FAMILY,..."),
    )
    agent_safety: tuple[str, ...] = field(
        default=("alone", "guard", "deployed"),
        metadata=flag(parse=_names(tuple(SAFETY)), metavar="SAFETY,..."),
    )
    baseline_safety: tuple[str, ...] = field(
        default=("guard", "deployed"), metadata=flag(parse=_names(tuple(SAFETY)), metavar="SAFETY,...")
    )


FAMILIES_EPISODES = EvalConfig(
    episodes_per_set=200,
    layouts_per_set=40,
    sets=("test",),
    rollout=RolloutConfig(),
    expert_alongside=False,
    workers=1,
    max_plot_layouts=6,
)
"""The episodes every (family, variant) run flies unless flags say otherwise; world kind and safety vary."""
_EPISODE_FLAGS = ("episodes_per_set", "layouts_per_set", "layout_offset", "seed", "workers", "sets")


@dataclass(frozen=True)
class Variant:
    """One policy with one choice of safety layers.

    Attributes:
        name: ``<policy>_<safety>``, e.g. ``agent_guard`` or ``go-to-goal_deployed``.
        policy: the agent's label, or "go-to-goal".
        agent_path: the agent's ONNX file (None for the go-to-goal baseline).
        safety: a key of ``SAFETY``.
    """

    name: str
    policy: str
    agent_path: Path | None
    safety: str

    @property
    def learned(self) -> bool:
        """Whether an agent flies (rather than the go-to-goal pull)."""
        return self.agent_path is not None


def variants(
    agents: Sequence[tuple[str, Path]], agent_safety: Sequence[str], baseline_safety: Sequence[str]
) -> list[Variant]:
    """Every agent with every agent safety choice, then the go-to-goal baseline with each of its own."""
    out = [Variant(f"{label}_{s}", label, path, s) for label, path in agents for s in agent_safety]
    out += [Variant(f"go-to-goal_{s}", "go-to-goal", None, s) for s in baseline_safety]
    return out


def _rate(count: int, n: int) -> float:
    return 100.0 * count / n if n else math.nan


def _mean(values: Sequence[float]) -> float:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return sum(finite) / len(finite) if finite else math.nan


def summarise(report: dict[str, Any]) -> dict[str, Any]:
    """Outcome shares (%), mission means and goals per difficulty bin of one report (all its sets together)."""
    episodes = report["episodes"]
    n = len(episodes)
    goals = [e for e in episodes if e["outcome"] == "goal"]
    return {
        "episodes": n,
        "goal_percent": _rate(len(goals), n),
        "collision_percent": _rate(sum(e["outcome"] in COLLISION_OUTCOMES for e in episodes), n),
        "timeout_percent": _rate(sum(e["outcome"] == "timeout" for e in episodes), n),
        "mission_progress": _mean([e.get("mission_progress", math.nan) for e in episodes]),
        "goal_velocity_m_s": _mean([e.get("goal_velocity_m_s", math.nan) for e in goals]),
        "time_to_goal_s": _mean([e["time_s"] for e in goals]),
        "goals_by_difficulty": {
            b: f"{sum(e['outcome'] == 'goal' for e in group)}/{len(group)}"
            for b in (*DIFFICULTY_BINS, UNREACHABLE_BIN)
            if (group := [e for e in episodes if e.get("difficulty_bin") == b])
        },
        "recovery_tick_share": _rate(
            sum(e.get("recovery_ticks", 0) for e in episodes), sum(e.get("ticks", 0) for e in episodes)
        ),
    }


def evaluate_families(
    encoder: Path,
    out: Path,
    families: Sequence[str],
    variant_list: Sequence[Variant],
    base: EvalConfig,
    decoder: Path | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Flies every (family, variant) run and returns the summary (also written to ``out``).

    Args:
        encoder: encoder.onnx.
        out: output directory.
        families: layout families (keys of ``WORLD_KINDS``).
        variant_list: what flies each family's episodes.
        base: the episodes and rules (sets, counts, seed, rollout); its world kind and safety layers are
            replaced per run.
        decoder: decoder.onnx, for the thesis's collision classification.
        log: optional callable taking one progress line.

    Returns:
        ``{"config": ..., "families": {family: {"variants": {name: summary}, "paired": [...]}}}``.
    """
    say = log or (lambda msg: None)
    summary: dict[str, Any] = {"config": _config(base, families, variant_list), "families": {}}
    for family in families:
        runs = {}
        rows = {}
        for v in variant_list:
            guard, recovery = SAFETY[v.safety]
            cfg = replace(
                base,
                world_kind=family,
                rollout=replace(base.rollout, collision_guard=guard, progress_recovery=recovery),
            )
            t0 = time.perf_counter()
            kind: Literal["agent", "go-to-goal"] = "agent" if v.learned else "go-to-goal"
            report = evaluate(kind, encoder, out / family / v.name, v.agent_path, decoder, cfg, label=v.name)
            rows[v.name] = summarise(report)
            runs[v.name] = load_run(out / family / v.name / "evaluation.json")
            say(
                f"{family} {v.name}: {rows[v.name]['goal_percent']:.0f} % goals, "
                f"{rows[v.name]['collision_percent']:.0f} % collisions ({time.perf_counter() - t0:.0f} s)"
            )
        paired = []
        for a in (v for v in variant_list if v.learned):
            for b in (v for v in variant_list if not v.learned):
                _, (result,) = compare_runs([runs[a.name], runs[b.name]])
                paired.append(
                    {
                        "first": a.name,
                        "second": b.name,
                        "episodes": result.episodes,
                        "first_only": result.first_only,
                        "second_only": result.second_only,
                        "goal_points": rows[a.name]["goal_percent"] - rows[b.name]["goal_percent"],
                        "p_value": result.p_value,
                    }
                )
        summary["families"][family] = {"variants": rows, "paired": paired}
    out.mkdir(parents=True, exist_ok=True)
    (out / "families.json").write_text(json.dumps(summary, indent=1, allow_nan=True) + "\n")
    (out / "families.md").write_text(markdown(summary))
    return summary


def _config(base: EvalConfig, families: Sequence[str], variant_list: Sequence[Variant]) -> dict[str, Any]:
    return {
        "families": list(families),
        "variants": {
            v.name: {"agent": None if v.agent_path is None else str(v.agent_path), "safety": v.safety}
            for v in variant_list
        },
        "sets": list(base.sets),
        "episodes_per_set": base.episodes_per_set,
        "layouts_per_set": base.layouts_per_set,
        "layout_offset": base.layout_offset,
        "seed": base.seed,
    }


def _cell(value: float, fmt: str) -> str:
    return "-" if not math.isfinite(value) else format(value, fmt)


def markdown(summary: dict[str, Any]) -> str:
    """The summary as Markdown: per family, one row per variant, then the paired comparisons."""
    cfg = summary["config"]
    lines = [
        "# Evaluation by layout family",
        "",
        f"{cfg['episodes_per_set']} episodes per set on {cfg['layouts_per_set']} layouts of the "
        f"{', '.join(cfg['sets'])} split(s) (layout offset {cfg['layout_offset']}, seed {cfg['seed']}), the same "
        "episodes for every variant of a family. Safety: alone = the policy's raw output; guard = through the "
        "collision guard; deployed = guard and stuck recovery (the onboard default). Goal velocity: A* length "
        "over time, goals only (FlightBench). Goals by difficulty: goals/episodes per path-ratio bin "
        "(training/evaluation/difficulty.py).",
    ]
    for family, block in summary["families"].items():
        lines += [
            "",
            f"## {family}",
            "",
            "| variant | episodes | goals % | collisions % | timeouts % | progress | goal velocity m/s | "
            "time to goal s | recovery ticks % | goals by difficulty |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, r in block["variants"].items():
            lines.append(
                f"| {name} | {r['episodes']} | {_cell(r['goal_percent'], '.1f')} | "
                f"{_cell(r['collision_percent'], '.1f')} | {_cell(r['timeout_percent'], '.1f')} | "
                f"{_cell(r['mission_progress'], '.2f')} | {_cell(r['goal_velocity_m_s'], '.2f')} | "
                f"{_cell(r['time_to_goal_s'], '.1f')} | {_cell(r['recovery_tick_share'], '.1f')} | "
                + (", ".join(f"{b} {v}" for b, v in r["goals_by_difficulty"].items()) or "-")
                + " |"
            )
        if block["paired"]:
            lines += [
                "",
                "| paired on goals | first only | second only | points | sign test p |",
                "|---|---|---|---|---|",
            ]
            for p in block["paired"]:
                lines.append(
                    f"| {p['first']} vs {p['second']} | {p['first_only']} | {p['second_only']} | "
                    f"{p['goal_points']:+.1f} | {p['p_value']:.2g} |"
                )
    return "\n".join(lines) + "\n"


def _agent_arg(text: str) -> tuple[str, Path]:
    label, sep, path = text.partition("=")
    if not sep:
        label, path = Path(text).stem, text
    if not label or "_" in label or not path:
        raise argparse.ArgumentTypeError(f"expected LABEL=PATH (a label without '_'), got {text!r}")
    return label, Path(path)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="latentpilot-evaluate-families",
        description="Fly agents and the go-to-goal baseline on the same episodes of several layout families, "
        "with and without the safety layers, and pair every agent with the baseline.",
    )
    parser.add_argument("--encoder", type=Path, required=True, help="encoder.onnx")
    parser.add_argument(
        "--agent",
        type=_agent_arg,
        action="append",
        default=[],
        metavar="LABEL=PATH",
        help="an agent to fly (repeatable); LABEL names its rows",
    )
    parser.add_argument("--decoder", type=Path, help="decoder.onnx (the thesis's collision classes)")
    parser.add_argument("--out", type=Path, required=True, help="output directory (runs resume there)")
    add_config_flags(parser, FamiliesConfig, namespace="families")
    add_config_flags(
        parser,
        EvalConfig,
        defaults=FAMILIES_EPISODES,
        exclude=tuple(f.name for f in fields(EvalConfig) if f.name not in _EPISODE_FLAGS),
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``latentpilot-evaluate-families``: see the module docstring."""
    line_buffered_stdout()
    parser = _parser()
    args = parser.parse_args(argv)
    chosen = config_from_args(parser, args, base=FamiliesConfig(), namespace="families")
    base = config_from_args(parser, args, base=FAMILIES_EPISODES)
    variant_list = variants(args.agent, chosen.agent_safety if args.agent else (), chosen.baseline_safety)
    if len({v.name for v in variant_list}) != len(variant_list):
        parser.error("two agents share a label")
    try:
        evaluate_families(
            args.encoder,
            args.out,
            chosen.families,
            variant_list,
            base,
            args.decoder,
            log=lambda m: print(m, flush=True),
        )
    except (ValueError, EvaluationFileError, ModelLoadError) as exc:
        print(f"latentpilot-evaluate-families: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out / 'families.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
