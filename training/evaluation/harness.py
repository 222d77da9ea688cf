"""The evaluation harness (thesis 4.5.4, 4.7): outcomes per layout set, timings side by side, plots.

For a policy (the privileged expert, or an ``agent.onnx`` with its ``encoder.onnx``), the harness flies N
episodes on each layout set (``train`` and ``test`` layouts, disjoint seed ranges; ``val`` on request) with
the in-process rollout engine, which runs the onboard core (TSDF, encoder, agent, accel -> attitude) exactly as
it flies. Each episode ends as

* ``goal``: within 1 m of the goal (thesis 4.5.4);
* ``timeout``: 3 s per metre of spawn-goal distance elapsed (or the ``max_time_s`` cap);
* ``agent_collision`` / ``encoder_collision``: a collision, classified with the thesis rule
  (`training.evaluation.collisions`: XNOR similarity of the 10 x 10 x 3 neighbourhood over the last 5 scans,
  85 % threshold) when a ``decoder.onnx`` is given; ``collision`` (unclassified) without one.

When the expert flies there is no latent in its loop; a decoder still measures how well the encoder *would*
have represented its collisions, and the report says so.

Timing (thesis tables 4.2 and 4.3), measured in the same run on the same machine: the TSDF update and the
encoder per scan, the agent per tick (observation + ONNX + accel -> attitude), and the expert, which runs
alongside every episode (it labels and, for the expert policy, flies): fresh RRG plans, and its per-tick cost
(tracking plus planning when due). With the expert policy and no agent given, the agent row times an untrained
large MLP (architecture cost only).

Outputs in ``out_dir``: ``evaluation.json``, ``evaluation.md`` (tables in the format of thesis tables
4.4-4.11, a mission table by difficulty per set (`training.evaluation.mission_metrics`), the timing table) and
``trajectories_<set>.png`` (top view of each layout with its obstacles, paths coloured by outcome).

With ``wire_episodes = N`` (CLI ``--wire N``, agent policies only) the first N episodes of each layout set
are flown again over the full SITL wire path (`training.evaluation.wire`: ``latentpilot-sim`` and
``latentpilot-onboard`` as separate processes, same layout, spawn and goal), and the report gains a side by
side comparison (outcomes, path lengths, times, the distance between the two paths, the onboard tick
statistics) and ``wire_paths.png`` (both paths over each layout); process logs go to ``out_dir/wire/``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from configflags import add_config_flags, config_from_args, flag
from onboard.contract import read_contract
from onboard.policy import Policy, load_models
from sim_bridge.worlds import World, make_world, seeds_for
from training.agent.rollout import EpisodeRecord, EpisodeSpec, RolloutConfig, sample_episode
from training.agent.rollout_pool import ModelFiles, RolloutPool
from training.console import line_buffered_stdout, positive_int
from training.dataset.store import sha256_file
from training.evaluation.collisions import SIMILARITY_THRESHOLD, classify_collision, window_similarity
from training.evaluation.episode_log import EpisodeLog, LoggedEpisode
from training.evaluation.mission_metrics import (
    episode_mission,
    mission_table,
    trajectory_length_m,
)
from training.evaluation.plots import draw_world as _draw_world  # noqa: F401 (wire.py draws with it from here)
from training.evaluation.plots import plot_trajectories
from training.evaluation.recordings import (
    RecordedEpisode,
    RecordingSelectionError,
    choose,
    parse_selectors,
    record_episode,
)
from training.evaluation.report import (  # noqa: F401 (re-exported: first defined here)
    GO_TO_GOAL_KD_1_S,
    GO_TO_GOAL_KP_1_S2,
    OUTCOME_COLOURS,
    OUTCOME_TITLES,
    OUTCOMES,
    EpisodeResult,
    markdown_report,
    outcome_table,
    recovery_table,
    timing_stats,
)
from training.evaluation.wire import WireConfig, compare, fly_wire_episode, plot_wire_comparison

SPLIT_INDEX = {"train": 0, "val": 1, "test": 2}
_ROLLOUT_FLAGS = ("max_time_s", "collision_guard", "progress_recovery")
"""The episode rules an evaluation sets from the command line (the others keep ``RolloutConfig``'s)."""


def _episode_selector(text: str) -> str:
    """A ``--record-episodes`` value, checked as a recordings selector."""
    try:
        parse_selectors([text])
    except RecordingSelectionError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


@dataclass(frozen=True)
class EvalConfig:
    """An evaluation run.

    Attributes:
        episodes_per_set: N, episodes on each layout set (thesis: 400).
        layouts_per_set: distinct layouts per set (episodes cycle over them).
        sets: layout sets, by seed split ("train", "val", "test").
        world_kind: layout family.
        layout_offset: offset of the first layout seed in each split's range.
        seed: seeds spawns, goals and the simulator (a pure function of it).
        rollout: episode rules (rate, goal radius, timeout, optional cap).
        similarity_threshold: thesis 4.5.4 threshold (85 %).
        max_plot_layouts: layouts drawn per set (one panel each).
        wire_episodes: the first this many episodes of each set are also flown over the SITL wire path.
        wire: limits and ports of the wire episodes (goal radius, timeout rule and rate follow ``rollout``).
        expert_alongside: an agent's episodes also run the privileged expert beside it, to time its planning
            in the same run (thesis table 4.3); False skips it (no expert timing rows) and so the planning
            time, where the timing table is not needed.
        workers: processes that fly the in-process episodes side by side. Each episode is a pure function of
            its seeds and runs on one thread, so the outcomes are those of one process; the timing rows are
            then measured with the cores shared, and the report says so.
        ray_address: fly the in-process episodes on ``workers`` Ray actors instead of local processes (the same
            outcomes): "auto", "HOST:PORT", "ray://HOST:PORT" or "local" (``training.agent.rollout_pool``).
            The timing rows are then measured wherever the actors ran, and the report says so.
        record_episodes: episodes to record, as ``training.evaluation.recordings`` selectors ("failures:3",
            "all:2", "test:17"): after the evaluation they are flown again with the onboard flight recorder on,
            into ``recordings/*.rrd`` (open with ``latentpilot-view``); agent and go-to-goal runs only.
    """

    episodes_per_set: int = field(default=400, metadata=flag(aliases=("--episodes",)))
    layouts_per_set: int = field(default=20, metadata=flag(aliases=("--layouts",)))
    sets: tuple[str, ...] = field(
        default=("train", "test"), metadata=flag(nargs="+", choices=sorted(SPLIT_INDEX), metavar="SET")
    )
    world_kind: str = field(default="room", metadata=flag(aliases=("--world",)))
    layout_offset: int = 0
    seed: int = 0
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    similarity_threshold: float = SIMILARITY_THRESHOLD
    max_plot_layouts: int = 12
    wire_episodes: int = field(default=0, metadata=flag(aliases=("--wire",), metavar="N"))
    wire: WireConfig = field(default_factory=WireConfig)
    expert_alongside: bool = field(default=True, metadata=flag(aliases=("--expert-timing",)))
    workers: int = field(default=1, metadata=flag(parse=positive_int))
    ray_address: str | None = None
    record_episodes: tuple[str, ...] = field(
        default=(), metadata=flag(nargs="+", parse=_episode_selector, metavar="SEL")
    )

    def __post_init__(self) -> None:
        """Validates."""
        parse_selectors(self.record_episodes)
        if self.episodes_per_set < 1 or self.layouts_per_set < 1:
            raise ValueError("episodes_per_set and layouts_per_set must be >= 1")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.wire_episodes < 0:
            raise ValueError(f"wire_episodes must be >= 0, got {self.wire_episodes}")
        unknown = [s for s in self.sets if s not in SPLIT_INDEX]
        if unknown or len(set(self.sets)) != len(self.sets):
            raise ValueError(f"sets must be distinct names of {sorted(SPLIT_INDEX)}, got {self.sets}")


def _placeholder_agent(encoder_path: Path, directory: Path) -> Path:
    # The expert needs no agent, but the core is built around one and the timing table has an agent row:
    # an untrained large MLP with the encoder's contract times the architecture.
    from training.agent.model import AgentConfig, AgentMLP, agent_contract, export_agent

    contract = read_contract(encoder_path)
    cfg = AgentConfig(latent_size=contract.latent_size)
    path = directory / "untrained_agent.onnx"
    export_agent(
        AgentMLP(cfg),
        path,
        agent_contract(contract, cfg, training={"kind": "untrained, timing placeholder for the expert run"}),
    )
    return path


def _classify(
    record: EpisodeRecord, policy: Policy, threshold: float, size_xyz: tuple[int, int, int]
) -> tuple[str, float | None]:
    if record.outcome != "collision":
        return record.outcome, None
    if policy.decoder is None:
        return "collision", None
    similarity = window_similarity(record.windows, policy.decoder, size_xyz)
    return classify_collision(similarity, threshold), similarity


POLICY_KINDS: tuple[str, ...] = ("expert", "agent", "go-to-goal")


_TIMING_ROWS: tuple[str, ...] = ("tsdf", "encoder", "agent", "planning", "expert_tick")


def _episode_result(
    record: EpisodeRecord, spec: EpisodeSpec, split: str, policy: Policy, cfg: EvalConfig
) -> tuple[EpisodeResult, dict[str, list[float]]]:
    """Classifies a flown episode: (its result, its timing samples)."""
    outcome, similarity = _classify(record, policy, cfg.similarity_threshold, cfg.rollout.neighbourhood_xyz)
    timings = {
        "tsdf": record.tsdf_s,
        "encoder": record.encode_s,
        "agent": record.agent_s,
        "planning": record.planning_s,
        "expert_tick": record.expert_tick_s,
    }
    pos = record.positions_enu_m
    result = EpisodeResult(
        set=split,
        layout_seed=spec.world.seed,
        spawn_enu_m=[float(v) for v in spec.spawn_enu_m],
        goal_enu_m=[float(v) for v in spec.goal_enu_m],
        outcome=outcome,
        raw_outcome=record.outcome,
        time_s=record.time_s,
        timeout_s=record.timeout_s,
        distance_m=record.distance_m,
        final_goal_distance_m=record.final_goal_distance_m,
        similarity=similarity,
        collision_geoms=record.collision_geoms,
        path_length_m=trajectory_length_m(pos),
        # Every 5th tick (10 Hz) is plenty for a plot and keeps the JSON small.
        positions_enu_m=[[round(float(c), 3) for c in p] for p in pos[::5]],
        ticks=record.ticks,
        recovery_ticks=record.recovery_ticks,
        # Here, in the parent, once per episode: it depends on the geometry and the end point only.
        **episode_mission(
            spec.world, spec.spawn_enu_m, spec.goal_enu_m, pos, record.time_s, outcome == "goal"
        ),
    )
    return result, timings


def _code_revision() -> str:
    # Imported here: the export module pulls in torch, which an evaluation does not otherwise need.
    from training.cvae.export import code_revision

    return code_revision()


def _config_dict(cfg: EvalConfig) -> dict[str, Any]:
    """The run's settings as the report states them."""
    return {
        "episodes_per_set": cfg.episodes_per_set,
        "layouts_per_set": cfg.layouts_per_set,
        "sets": list(cfg.sets),
        "world_kind": cfg.world_kind,
        "layout_offset": cfg.layout_offset,
        "seed": cfg.seed,
        "similarity_threshold": cfg.similarity_threshold,
        "expert_alongside": cfg.expert_alongside,
        "workers": cfg.workers,
        "backend": "ray" if cfg.ray_address is not None else "processes" if cfg.workers > 1 else "inline",
        "ray_address": cfg.ray_address,
        "rollout": {k: v for k, v in asdict(cfg.rollout).items() if k != "expert"},
    }


def episode_specs(
    cfg: EvalConfig,
) -> tuple[dict[tuple[str, int], World], list[tuple[str, int, EpisodeSpec]]]:
    """The run's layouts by (set, seed), and its episodes as (set, index in the set, spec) in flight order."""
    worlds: dict[tuple[str, int], World] = {}
    episodes: list[tuple[str, int, EpisodeSpec]] = []
    for split in cfg.sets:
        layout_seeds = list(seeds_for(split, cfg.layouts_per_set, offset=cfg.layout_offset))
        for e in range(cfg.episodes_per_set):
            seed = layout_seeds[e % len(layout_seeds)]
            world = worlds.get((split, seed)) or make_world(cfg.world_kind, seed)
            worlds[(split, seed)] = world
            episodes.append(
                (split, e, sample_episode(world, np.random.default_rng([cfg.seed, SPLIT_INDEX[split], e])))
            )
    return worlds, episodes


def _check_request(policy_kind: str, agent_path: object, cfg: EvalConfig) -> None:
    """Refuses a policy and settings that do not go together (before anything flies)."""
    if policy_kind not in POLICY_KINDS:
        raise ValueError(f"policy_kind must be one of {', '.join(POLICY_KINDS)}, got {policy_kind!r}")
    if policy_kind == "agent" and agent_path is None:
        raise ValueError("an agent evaluation needs agent_path")
    if cfg.record_episodes and policy_kind == "expert":
        raise ValueError("recorded episodes fly the onboard core: they need the agent or go-to-goal policy")
    if cfg.wire_episodes and policy_kind == "expert":
        # The expert is privileged (it plans on the true geometry): there is no process to fly it over the wire.
        raise ValueError("wire episodes fly the onboard runtime: they need the agent policy")


def _fly_in_process(
    policy_kind: str,
    encoder: Path,
    agent_path: str | os.PathLike[str] | None,
    decoder_path: str | os.PathLike[str] | None,
    cfg: EvalConfig,
    rollout: RolloutConfig,
    beta: float,
    episodes: Sequence[tuple[str, int, EpisodeSpec]],
    out: Path,
    say: Any,
    resume: bool,
) -> tuple[Policy, Path, EpisodeLog, int]:
    """Flies the episodes the run's log does not hold yet; returns (policy, agent file, log, episodes resumed)."""
    # The placeholder agent of an expert run lives in the temporary directory: worker processes open it too.
    with tempfile.TemporaryDirectory() as tmp:
        agent = Path(agent_path) if agent_path is not None else _placeholder_agent(encoder, Path(tmp))
        policy = load_models(encoder, agent, decoder_path)
        identity = {
            "policy_kind": policy_kind,
            "models": {
                "encoder": sha256_file(encoder),
                # An expert run's agent is an untrained placeholder, new each run; it flies nothing.
                "agent": None if agent_path is None else sha256_file(agent),
                "decoder": None if decoder_path is None else sha256_file(decoder_path),
            },
            "config": {
                **_config_dict(cfg),
                "rollout": asdict(rollout),
                # Who flies an episode does not change it: a run resumes on another backend.
                "workers": None,
                "backend": None,
                "ray_address": None,
            },
            # The onboard core flies the episodes: after a commit the same models may fly differently.
            "code_revision": _code_revision(),
        }
        episode_log = EpisodeLog(out, identity, resume=resume)
        resumed = len(episode_log.done)
        if resumed:
            say(f"resuming: {resumed} of {len(episodes)} episodes already flown ({episode_log.path})")
        todo = [k for k in range(len(episodes)) if k not in episode_log.done]
        with RolloutPool(rollout, cfg.workers, cfg.ray_address) as pool:
            models = ModelFiles.of(encoder, agent, decoder_path)
            flown = pool.fly_each(models, [episodes[k][2] for k in todo], beta, cfg.expert_alongside)
            for k, record in zip(todo, flown, strict=True):
                split, e, spec = episodes[k]
                result, samples = _episode_result(record, spec, split, policy, cfg)
                wire_path = record.positions_enu_m.tolist() if e < cfg.wire_episodes else None
                episode_log.append(k, LoggedEpisode(asdict(result), samples, wire_path))
                say(f"{split} {e + 1}/{cfg.episodes_per_set}: layout {result.layout_seed} -> {result.outcome} "
                    f"in {result.time_s:.1f} s")  # fmt: skip
    return policy, agent, episode_log, resumed


def _gathered(
    episodes: Sequence[tuple[str, int, EpisodeSpec]], episode_log: EpisodeLog, cfg: EvalConfig
) -> tuple[list[EpisodeResult], dict[str, list[float]], list[tuple[EpisodeResult, np.ndarray]]]:
    """The logged episodes in flight order: (results, timing samples by row, the wire episodes' twins)."""
    results: list[EpisodeResult] = []
    timings: dict[str, list[float]] = {row: [] for row in _TIMING_ROWS}
    # (result, full-rate in-process positions) of the episodes to fly again over the wire.
    wire_twins: list[tuple[EpisodeResult, np.ndarray]] = []
    for k, (_, e, _) in enumerate(episodes):
        logged = episode_log.done[k]
        results.append(EpisodeResult(**logged.result))
        for row in _TIMING_ROWS:
            timings[row] += logged.timing[row]
        if e < cfg.wire_episodes and logged.positions_enu_m is not None:
            wire_twins.append((results[-1], np.asarray(logged.positions_enu_m, dtype=np.float64)))
    return results, timings, wire_twins


def _add_plots_and_recordings(
    report: dict[str, Any],
    cfg: EvalConfig,
    rollout: RolloutConfig,
    worlds: dict[tuple[str, int], World],
    encoder: Path,
    agent: Path,
    decoder_path: str | os.PathLike[str] | None,
    results: Sequence[EpisodeResult],
    episodes: Sequence[tuple[str, int, EpisodeSpec]],
    wire_rows: list[dict[str, Any]],
    wire_wall_s: float,
    out: Path,
    say: Any,
) -> None:
    """Draws the trajectory (and wire) plots and flies the recordings; adds what it wrote to ``report``."""
    plots = {}
    for s in cfg.sets:
        path = out / f"trajectories_{s}.png"
        plot_trajectories(
            [r for r in results if r.set == s], worlds, s, path, cfg.max_plot_layouts, title=report["label"]
        )
        plots[s] = path.name
    report["plots"] = plots
    if wire_rows:
        png = out / "wire_paths.png"
        plot_wire_comparison(wire_rows, worlds, png, title=report["label"])
        report["wire"] = {
            "episodes_per_set": cfg.wire_episodes,
            "config": asdict(cfg.wire),
            "same_outcome": sum(r["comparison"]["same_outcome"] for r in wire_rows),
            "degraded": sum(bool(r["wire"]["degraded"]) for r in wire_rows),
            "episodes": wire_rows,
            "plot": png.name,
            "wall_s": wire_wall_s,
        }
    if cfg.record_episodes:
        report["recordings"] = _record_chosen(
            cfg, rollout, encoder, Path(agent), decoder_path, results, episodes, out, say
        )


def evaluate(
    policy_kind: Literal["expert", "agent", "go-to-goal"],
    encoder_path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    agent_path: str | os.PathLike[str] | None = None,
    decoder_path: str | os.PathLike[str] | None = None,
    config: EvalConfig | None = None,
    label: str | None = None,
    log: Any = None,
    resume: bool = True,
) -> dict[str, Any]:
    """Flies the episodes, classifies them, and writes the JSON, the Markdown report and the plots.

    Args:
        policy_kind: "expert" (the privileged planner flies), "agent" (the agent flies alone) or
            "go-to-goal" (the non-learned baseline, a PD controller on the goal that ignores the latent, flies
            like an agent: through the guard and the recovery where they are on).
        encoder_path: encoder.onnx (the TSDF and encoder run in every episode).
        out_dir: output directory.
        agent_path: agent.onnx (required for "agent").
        decoder_path: decoder.onnx, for the collision classification.
        config: the run.
        label: name of the policy in the report.
        log: optional callable taking one progress line.
        resume: keep the episodes an interrupted run with the same models and settings logged in
            ``out_dir/episodes.jsonl`` (``training.evaluation.episode_log``) and fly only the rest; False
            flies them all again.

    Returns:
        The report (what ``evaluation.json`` holds).

    Raises:
        ValueError: an agent evaluation without an agent, or ``out_dir`` holds the episodes of a run with
            other models or settings (and ``resume`` is True).
    """
    cfg = config or EvalConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = log or (lambda msg: None)
    _check_request(policy_kind, agent_path, cfg)
    encoder = Path(encoder_path)
    t_start = time.perf_counter()
    if policy_kind == "go-to-goal":
        from onboard.testing_models import build_go_to_goal_agent

        # Kept in the run directory: the wire episodes hand the file to the onboard runtime.
        agent_path = out / "go_to_goal_agent.onnx"
        build_go_to_goal_agent(
            agent_path,
            kp_1_s2=GO_TO_GOAL_KP_1_S2,
            kd_1_s=GO_TO_GOAL_KD_1_S,
            latent_size=read_contract(encoder).latent_size,
            control_rate_hz=cfg.rollout.control_rate_hz,
        )
    beta = 1.0 if policy_kind == "expert" else 0.0
    # The expert's episodes run the student beside it unexecuted: a recovery there would count ticks it never flew.
    rollout = replace(cfg.rollout, progress_recovery=False) if beta == 1.0 else cfg.rollout
    worlds, episodes = episode_specs(cfg)
    policy, agent, episode_log, resumed = _fly_in_process(
        policy_kind, encoder, agent_path, decoder_path, cfg, rollout, beta, episodes, out, say, resume
    )
    results, timings, wire_twins = _gathered(episodes, episode_log, cfg)
    classified = policy.decoder is not None
    wall_s = time.perf_counter() - t_start
    # After every in-process episode, so that the wire processes never share the CPU with the timing rows.
    wire_rows = _fly_wire_twins(wire_twins, cfg, encoder, Path(agent), decoder_path, out, say)
    wire_wall_s = time.perf_counter() - t_start - wall_s
    agent_contract = policy.agent_contract
    report: dict[str, Any] = {
        "label": label
        or (policy_kind if agent_path is None or policy_kind == "go-to-goal" else Path(agent).name),
        "policy_kind": policy_kind,
        "models": {
            "encoder": str(encoder),
            "encoder_revision": policy.encoder_contract.code_revision,
            "agent": None if agent_path is None else str(agent_path),
            "agent_revision": agent_contract.code_revision if agent_path is not None else None,
            "agent_metrics": dict(agent_contract.metrics) if agent_path is not None else {},
            "decoder": None if decoder_path is None else str(decoder_path),
        },
        "collisions_classified": classified,
        "config": _config_dict(cfg),
        "resumed_episodes": resumed,
        "layout_seeds": {
            s: list(seeds_for(s, cfg.layouts_per_set, offset=cfg.layout_offset)) for s in cfg.sets
        },
        "outcomes": {s: outcome_table([r for r in results if r.set == s], classified) for s in cfg.sets},
        "recovery": {s: recovery_table([r for r in results if r.set == s]) for s in cfg.sets},
        "mission": {s: mission_table([asdict(r) for r in results if r.set == s]) for s in cfg.sets},
        "timing": {
            "tsdf": timing_stats(timings["tsdf"]),
            "encoder": timing_stats(timings["encoder"]),
            "agent": timing_stats(timings["agent"]),
            "expert_planning": timing_stats(timings["planning"]),
            "expert_tick": timing_stats(timings["expert_tick"]),
        },
        "wall_s": wall_s,
        "episodes": [asdict(r) for r in results],
    }
    _add_plots_and_recordings(
        report,
        cfg,
        rollout,
        worlds,
        encoder,
        Path(agent),
        decoder_path,
        results,
        episodes,
        wire_rows,
        wire_wall_s,
        out,
        say,
    )
    (out / "evaluation.json").write_text(json.dumps(report, indent=1, allow_nan=True) + "\n")
    (out / "evaluation.md").write_text(markdown_report(report))
    return report


def _record_chosen(
    cfg: EvalConfig,
    rollout: RolloutConfig,
    encoder: Path,
    agent: Path,
    decoder_path: str | os.PathLike[str] | None,
    results: Sequence[EpisodeResult],
    episodes: Sequence[tuple[str, int, EpisodeSpec]],
    out: Path,
    say: Any,
) -> list[dict[str, Any]]:
    """Flies the chosen episodes again with the flight recorder on; returns what the report lists."""
    chosen = choose(parse_selectors(cfg.record_episodes), results, cfg.sets, cfg.episodes_per_set)
    policy = load_models(encoder, agent, decoder_path)
    rows = []
    for k in chosen:
        split, e, spec = episodes[k]
        result = results[k]
        name = f"{split}_{e:03d}_{result.outcome}"
        path = out / "recordings" / f"{name}.rrd"
        reflown, size = record_episode(
            rollout, policy, spec, path, f"{split} {e} (layout {result.layout_seed})"
        )
        row = asdict(RecordedEpisode(split, e, str(path), result.raw_outcome, reflown, size))
        rows.append(row)
        say(f"recorded {split} {e}: {reflown} (evaluated: {result.raw_outcome}) -> {path}")
    return rows


def _fly_wire_twins(
    twins: Sequence[tuple[EpisodeResult, np.ndarray]],
    cfg: EvalConfig,
    encoder: Path,
    agent: Path,
    decoder: str | os.PathLike[str] | None,
    out: Path,
    say: Any,
) -> list[dict[str, Any]]:
    """Flies each episode again over the wire and compares; returns the report's rows."""
    r = cfg.rollout
    # The wire episode is judged by the same rules and flown at the same rate as the in-process one.
    wire_cfg = replace(
        cfg.wire,
        goal_radius_m=r.goal_radius_m,
        timeout_s_per_m=r.timeout_s_per_m,
        max_time_s=r.max_time_s,
        control_rate_hz=r.control_rate_hz,
        collision_guard=r.collision_guard,
        progress_recovery=r.progress_recovery,
    )
    rows = []
    counters: dict[str, int] = {}
    for res, positions in twins:
        e = counters[res.set] = counters.get(res.set, -1) + 1
        wire = fly_wire_episode(
            cfg.world_kind,
            res.layout_seed,
            res.spawn_enu_m,
            res.goal_enu_m,
            encoder,
            agent,
            out / "wire" / f"{res.set}_{e:03d}",
            wire_cfg,
            decoder_path=decoder,
            log=say,
        )
        cmp = compare(res.outcome, res.time_s, positions, r.control_rate_hz, wire)
        rows.append(
            {
                "set": res.set,
                "episode": e,
                "layout_seed": res.layout_seed,
                "spawn_enu_m": res.spawn_enu_m,
                "goal_enu_m": res.goal_enu_m,
                "positions_enu_m": res.positions_enu_m,
                "wire": wire.as_dict(),
                "comparison": asdict(cmp),
            }
        )
        say(
            f"{res.set} {e + 1}: in process {res.outcome} / wire {wire.outcome}; "
            f"paths {cmp.max_path_distance_m:.2f} m apart at most"
        )
    return rows


# ------------------------------------------------------------------------------------------------ CLI


EVALUATE_FLAGS_EXCLUDED: tuple[str, ...] = (
    "similarity_threshold",
    "max_plot_layouts",
    *(f"rollout.{f.name}" for f in fields(RolloutConfig) if f.name not in _ROLLOUT_FLAGS),
    *(f"wire.{f.name}" for f in fields(WireConfig) if f.name != "nice"),
)
"""The settings ``latentpilot-evaluate`` has no flag for (the episode rules and wire limits it keeps fixed)."""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="latentpilot-evaluate", description="Evaluate a policy on train and test layouts (thesis 4.5.4)"
    )
    parser.add_argument(
        "--policy",
        choices=POLICY_KINDS,
        required=True,
        help="expert (privileged), agent (--agent), or go-to-goal (the non-learned baseline, flown like an agent)",
    )
    parser.add_argument("--encoder", type=Path, help="encoder.onnx (default: the analytic test encoder)")
    parser.add_argument("--agent", type=Path, help="agent.onnx with its contract (--policy agent)")
    parser.add_argument("--decoder", type=Path, help="decoder.onnx: classifies collisions (default: none)")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--label", help="name of the policy in the report (default: the agent's file name)")
    parser.add_argument(
        "--no-resume",
        action="store_true",
        help="fly every episode again, even those an interrupted run into --out logged (episodes.jsonl)",
    )
    add_config_flags(parser, EvalConfig, exclude=EVALUATE_FLAGS_EXCLUDED)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``latentpilot-evaluate --policy agent --encoder E --agent A [--decoder D] --out DIR``."""
    line_buffered_stdout()
    parser = _parser()
    args = parser.parse_args(argv)
    config = config_from_args(parser, args, base=EvalConfig())
    if config.wire_episodes and args.policy == "expert":
        parser.error("--wire flies the onboard runtime: it needs --policy agent or go-to-goal")
    if args.policy == "go-to-goal" and args.agent is not None:
        parser.error("--policy go-to-goal builds its own controller: drop --agent (or use --policy agent)")
    encoder = args.encoder
    if encoder is None:
        from onboard.testing_models import build_test_encoder

        args.out.mkdir(parents=True, exist_ok=True)
        encoder = args.out / "test_encoder.onnx"
        build_test_encoder(encoder)
    report = evaluate(
        args.policy,
        encoder,
        args.out,
        agent_path=args.agent,
        decoder_path=args.decoder,
        config=config,
        label=args.label,
        log=lambda m: print(m, file=sys.stderr, flush=True),
        resume=not args.no_resume,
    )
    json.dump(
        {s: t for s, t in report["outcomes"].items()}
        | {"timing": report["timing"]}
        | ({"wire": [r["comparison"] for r in report["wire"]["episodes"]]} if "wire" in report else {}),
        sys.stdout,
        indent=2,
    )
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
