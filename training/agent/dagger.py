"""DAgger (thesis algorithm 5, 4.4.5) for the agent of 4.5.1, with the 5.3.4 validation and 5.3.6 layouts.

Each iteration i:

1. the current student pi_i (the trained weights, exported to ``agent.onnx`` with its contract) flies
   ``episodes_per_iteration`` episodes mixed with the expert: per control tick the executed action is the
   expert's with probability ``beta_i = beta0 * beta_decay**i`` (thesis eq. 4.27; beta0 = 1 makes the first
   iteration pure expert, as algorithm 5 starts), else the student's; one choice holds for ``mix_hold_s``
   (0.5 s) so that the student's own drift is visited and labelled. Every episode is a *new* room layout
   (train-split seeds, one per episode: thesis 5.3.6) with a spawn and goal drawn by the 4.5.2 rules;
2. every visited state is labelled with the expert's command (invalid labels dropped) and the episode's
   samples are aggregated into D (one shard file per iteration, so D is never rewritten);
3. the student is trained on D: MSE between its tanh output and the normalised label
   ``clip(a_expert / a_max, -1, 1)`` (warm-started from the previous weights);
4. validation (thesis 5.3.4): the new student flies alone (beta = 0) on a fixed set of held-out validation
   layouts (val-split seeds); the validation loss is the same BC loss on the states *it* visits, labelled by
   the expert, and its closed-loop outcomes are recorded. The best iteration is chosen on validation only
   (goal rate, then validation loss), never on test layouts;
5. a checkpoint (weights, optimiser, history) is written atomically; ``resume`` continues after the latest.

Rollouts run the onboard perception and policy code in-process (`training.agent.rollout`). Randomness is a
pure function of (seed, iteration), so a resumed run draws what an uninterrupted one would have.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
import time
import typing
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from configflags import add_config_flags, config_from_args, flag
from onboard.contract import ActionSpec, ModelContract, NearFieldSpec, read_contract
from onboard.policy import Policy, load_models
from sim_bridge.randomization import DomainRandomization
from sim_bridge.worlds import WORLD_KINDS, make_world, seeds_for
from training.agent.bc import (
    Dataset,
    bc_loss,
    load_shard,
    normalise_labels,
    save_shard,
    train_epochs,
)
from training.agent.model import AgentConfig, AgentMLP, ObservationScales, agent_contract, export_agent
from training.agent.rollout import EpisodeRecord, RolloutConfig, sample_episode
from training.agent.rollout_pool import ModelFiles, RolloutPool
from training.atomic import atomic_write, atomic_write_bytes
from training.console import line_buffered_stdout, positive_int
from training.expert import ExpertConfig
from training.rates import CONTROL_RATE_HZ

FloatArray = npt.NDArray[np.float64]
_Config = typing.TypeVar("_Config")

CHECKPOINT_DIR = "checkpoints"
DATA_DIR = "data"
AGENT_DIR = "agents"
LATEST = "latest.json"
BEST_AGENT = "agent.onnx"


def _world_list(text: str) -> tuple[str, ...]:
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    unknown = [k for k in kinds if k not in WORLD_KINDS]
    if not kinds or unknown:
        raise argparse.ArgumentTypeError(
            f"expected layout families of {', '.join(sorted(WORLD_KINDS))}, comma-separated; got {text!r}"
        )
    return kinds


def _from_dict(cls: type[_Config], data: dict[str, Any], what: str) -> _Config:
    """``cls`` from its ``asdict`` form (JSON lists back to tuples, nested configs from their dicts)."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"a {what} with settings this version does not know: {', '.join(unknown)}")
    values: dict[str, Any] = {}
    for key, value in data.items():
        nested = hints[key]
        if isinstance(value, dict) and dataclasses.is_dataclass(nested) and isinstance(nested, type):
            values[key] = _from_dict(nested, value, f"{what}'s {key}")
        else:
            values[key] = tuple(value) if isinstance(value, list) else value
    return cls(**values)


@dataclass(frozen=True)
class DaggerConfig:
    """A DAgger run.

    Attributes:
        iterations: DAgger iterations N.
        episodes_per_iteration: rollouts per iteration (each on a new train layout).
        val_layouts: held-out validation layouts (val-split seeds; fixed for the run).
        val_episodes_per_layout: validation episodes per layout.
        world_kind: layout family of the training and validation layouts (a key of
            ``sim_bridge.worlds.WORLD_KINDS``; "room": thesis 4.5.2), unless ``world_mix`` is given.
        world_mix: layout families flown in turn (training episode n of the run on family
            ``world_mix[n % len]``; ``val_layouts`` validation layouts of each family); empty: ``world_kind``.
        beta0: beta of the first iteration (1: pure expert).
        beta_decay: beta_i = beta0 * beta_decay**i.
        architecture: "large" (128-256-128) or "small" (256-128).
        latent_history: the memory remedy (thesis 5.3.2, 5.3.5): previous scans' latents stacked into the
            observation (0: the plain agent).
        near_field: the observation ends with the near-field cells (``onboard.perception.near_field``, the
            contract's default ``NearFieldSpec``).
        latent_noise_std: standard deviation of Gaussian noise added to the latent slices of each training
            minibatch (units of z; 0 disables). A regulariser: with ~100 layouts the MLP otherwise memorises
            the latents of the layouts it has seen.
        a_max_m_s2: the action scale (the expert's acceleration bound).
        epochs_per_iteration: passes over D after each aggregation.
        batch_size: minibatch size.
        learning_rate: Adam step size.
        weight_decay: Adam weight decay.
        max_episode_s: cap on each rollout (None: the 3 s/m timeout alone).
        mix_hold_s: how long one expert-or-student choice holds in a rollout (see ``RolloutConfig``).
        control_rate_hz: control rate of the rollouts and of the contract.
        seed: the run's seed.
        train_layout_offset: first train-split seed offset used for layouts.
        collision_guard: the student flies through the core's collision guard (as on the vehicle), in the
            training rollouts and the validation episodes; the expert's labels are the same either way.
        progress_recovery: the core's stuck recovery flies where the student stops making progress, in the
            rollouts and the validation episodes. Off by default: DAgger is there to label the states the
            student gets itself into, and validation should score the student, not the fallback.
        continue_from: earlier DAgger run directories (same encoder, same observation layout) this run
            continues: all their data shards join D before iteration 0, and the student starts from the
            weights of the *first* one's best iteration (by its own validation). Pair it with a
            ``train_layout_offset`` past their layouts and a ``beta0`` below 1: the student is no longer
            untrained, so pure-expert iterations would only relabel states the earlier runs visited.
        expert: the expert that labels every visited state (and flies with probability beta): the committed
            expert of ``RolloutConfig``. On the command line only its ``no_route_retry_s``
            (``--expert-no-route-retry-s``, the wait after a failed plan before it plans again; 0: at the next
            tick, as the recorded runs did): where a student holds the vehicle in states with no route every
            failed tick costs a full planning budget (about 1.7 s on the 2-core VM).
        domain_randomization: the training rollouts fly a vehicle drawn per episode (mass, hover thrust,
            estimator latency, LiDAR noise: ``sim_bridge.randomization``, the rollout configuration's ranges
            or the defaults); the validation episodes fly the nominal vehicle, so that validation scores stay
            comparable across runs.
    """

    iterations: int = 30
    episodes_per_iteration: int = field(default=20, metadata=flag(aliases=("--episodes",)))
    val_layouts: int = 10
    val_episodes_per_layout: int = field(default=2, metadata=flag(aliases=("--val-episodes",)))
    world_kind: str = field(
        default="room", metadata=flag(aliases=("--world",), choices=sorted(WORLD_KINDS), metavar="KIND")
    )
    world_mix: tuple[str, ...] = field(
        default=(), metadata=flag(aliases=("--worlds",), parse=_world_list, metavar="KIND,KIND,...")
    )
    beta0: float = 1.0
    beta_decay: float = 0.7
    architecture: str = field(
        default="large", metadata=flag(choices=("large", "small"), metavar="{large,small}")
    )
    latent_history: int = 0
    near_field: bool = False
    latent_noise_std: float = field(default=0.0, metadata=flag(aliases=("--latent-noise",)))
    # The contract's action scale: the expert's bound, the labels' normalisation and the runtime's a_max at once.
    a_max_m_s2: float = ActionSpec.a_max_m_s2
    epochs_per_iteration: int = field(default=8, metadata=flag(aliases=("--epochs",)))
    batch_size: int = 256
    learning_rate: float = 1e-3
    weight_decay: float = 0.0
    max_episode_s: float | None = None
    mix_hold_s: float = 0.5
    control_rate_hz: float = CONTROL_RATE_HZ
    seed: int = 0
    train_layout_offset: int = 0
    collision_guard: bool = RolloutConfig.collision_guard
    progress_recovery: bool = False
    continue_from: tuple[str, ...] = field(
        default=(), metadata=flag(nargs="append", parse=lambda text: str(Path(text)), metavar="RUN_DIR")
    )
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    domain_randomization: bool = False

    def __post_init__(self) -> None:
        """Validates."""
        if self.world_kind not in WORLD_KINDS:
            raise ValueError(f"world_kind {self.world_kind!r} unknown; known: {', '.join(WORLD_KINDS)}")
        unknown = [k for k in self.world_mix if k not in WORLD_KINDS]
        if unknown or len(set(self.world_mix)) != len(self.world_mix):
            raise ValueError(
                f"world_mix must list distinct layout families of {', '.join(WORLD_KINDS)}, got {self.world_mix}"
            )
        if self.iterations < 1 or self.episodes_per_iteration < 1:
            raise ValueError("iterations and episodes_per_iteration must be >= 1")
        if self.val_layouts < 0 or self.val_episodes_per_layout < 0:
            raise ValueError("val_layouts and val_episodes_per_layout must be >= 0")
        if not (0.0 <= self.beta0 <= 1.0 and 0.0 <= self.beta_decay <= 1.0):
            raise ValueError("beta0 and beta_decay must be in [0, 1]")
        if self.epochs_per_iteration < 1 or self.batch_size < 1 or not self.learning_rate > 0.0:
            raise ValueError("epochs_per_iteration, batch_size and learning_rate must be positive")
        if self.latent_history < 0 or not self.latent_noise_std >= 0.0:
            raise ValueError("latent_history and latent_noise_std must be >= 0")
        if self.train_layout_offset < 0:
            raise ValueError("train_layout_offset must be >= 0")

    @staticmethod
    def from_dict(data: dict[str, Any]) -> DaggerConfig:
        """The config a run directory stored (``asdict``: a checkpoint's ``dagger_config``, a contract's
        ``training["dagger"]``); a key it lacks (a run older than the setting) takes the default.

        Runs written before the expert's settings were nested store the one they had flat, as
        ``expert_no_route_retry_s``; it is read into ``expert.no_route_retry_s``.

        Raises:
            ValueError: a key that is no setting of this version, or a value the config refuses.
        """
        data = dict(data)
        if "expert_no_route_retry_s" in data:
            if "expert" in data:
                raise ValueError("a DAgger config with both expert_no_route_retry_s and expert")
            data["expert"] = {"no_route_retry_s": data.pop("expert_no_route_retry_s")}
        return _from_dict(DaggerConfig, data, "DAgger config")

    def beta(self, iteration: int) -> float:
        """beta_i of iteration i (0-based)."""
        return self.beta0 * self.beta_decay**iteration

    @property
    def kinds(self) -> tuple[str, ...]:
        """The layout families this run flies, in turn."""
        return self.world_mix or (self.world_kind,)


PRESETS: dict[str, DaggerConfig] = {
    # Tests and smoke runs: seconds on 2 cores.
    "small": DaggerConfig(
        iterations=2,
        episodes_per_iteration=2,
        val_layouts=1,
        val_episodes_per_layout=1,
        epochs_per_iteration=40,
        batch_size=64,
        max_episode_s=4.0,
    ),
    # The full recipe: 30 iterations x 20 room episodes (600 train layouts; ~260 labelled 50 Hz samples per
    # episode measured, so ~0.15 M samples in D), 20 validation episodes per iteration on 10 held-out layouts.
    # Measured rollout rate on the 2-core workstation: 150-220 samples/s (3-4x real time), so roughly 40 min
    # for the whole recipe. ``latentpilot-train-dagger --encoder encoder.onnx --out runs/dagger --preset full``.
    "full": DaggerConfig(),
}


@dataclass
class IterationMetrics:
    """What one iteration did (one row of the run's history)."""

    iteration: int
    beta: float
    episodes: int
    new_samples: int
    dataset_samples: int
    invalid_labels: int
    expert_fraction: float
    rollout_outcomes: dict[str, int]
    rollout_wall_s: float
    rollout_samples_per_s: float
    train_loss_before: float
    train_loss_after: float
    train_wall_s: float
    val_loss: float
    val_episodes: int
    val_outcomes: dict[str, int]
    val_goal_rate: float
    val_wall_s: float
    agent_path: str


@dataclass
class DaggerResult:
    """A finished (or resumed and finished) run."""

    out_dir: Path
    history: list[IterationMetrics]
    best_iteration: int
    best_agent_path: Path
    resumed_from: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def _atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


# -------------------------------------------------------------------------------------------- the run


def _outcomes(records: Sequence[EpisodeRecord]) -> dict[str, int]:
    out = {"goal": 0, "collision": 0, "timeout": 0}
    for r in records:
        out[r.outcome] = out.get(r.outcome, 0) + 1
    return out


class DaggerTrainer:
    """Runs (or resumes) a DAgger run into an output directory.

    Layout of ``out_dir``: ``checkpoints/iter_NNN.pt`` (one per iteration), ``data/iter_NNN.npz`` (D_i),
    ``agents/iter_NNN.onnx`` (the student after iteration NNN, with its contract), ``latest.json``,
    ``history.json`` and ``agent.onnx`` (the best iteration by validation).

    Args:
        config: the run.
        encoder_path: the encoder.onnx the agent is trained with (its contract fixes the perception and the
            latent size; it is recorded in the agent's contract).
        out_dir: output directory.
        rollout: episode rules (the cap ``config.max_episode_s`` and the rate are applied on top).
        log: progress sink (one line per event).
        workers: processes flying each iteration's rollouts and validation episodes side by side
            (``training.agent.rollout_pool``: the same records as one process, so the same run).
        ray_address: fly them on ``workers`` Ray actors instead (the same records): "auto", "HOST:PORT",
            "ray://HOST:PORT" or "local" (see ``RolloutPool``).
    """

    def __init__(
        self,
        config: DaggerConfig,
        encoder_path: str | os.PathLike[str],
        out_dir: str | os.PathLike[str],
        rollout: RolloutConfig | None = None,
        log: Callable[[str], None] | None = None,
        workers: int = 1,
        ray_address: str | None = None,
    ) -> None:
        self.config = config
        self.encoder_path = Path(encoder_path)
        self.out_dir = Path(out_dir)
        self.log = log or (lambda msg: None)
        base = rollout or RolloutConfig()
        self.rollout_config = dataclasses.replace(
            base,
            max_time_s=config.max_episode_s,
            control_rate_hz=config.control_rate_hz,
            mix_hold_s=config.mix_hold_s,
            collision_guard=config.collision_guard,
            progress_recovery=config.progress_recovery,
            expert=config.expert,
            domain_randomization=(base.domain_randomization or DomainRandomization())
            if config.domain_randomization
            else None,
        )
        self.encoder_contract: ModelContract = read_contract(self.encoder_path)
        self.agent_config = AgentConfig(
            architecture=config.architecture,
            latent_size=self.encoder_contract.latent_size,
            latent_history=config.latent_history,
            a_max_m_s2=config.a_max_m_s2,
            scales=ObservationScales(),
            near_field=NearFieldSpec() if config.near_field else None,
        )
        torch.manual_seed(config.seed)
        self.model = AgentMLP(self.agent_config)
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
        )
        self.pool = RolloutPool(self.rollout_config, workers, ray_address)
        # The code that runs this process's iterations, read once: a run outlives commits made meanwhile.
        self.revision = _revision()
        self.history: list[IterationMetrics] = []
        self.dataset = Dataset.empty(self.agent_config.observation_size)
        self.best: tuple[float, float, int] | None = None  # (goal rate, -val loss, iteration)

    # --------------------------------------------------------------------------------------- helpers

    def contract(self, metrics: dict[str, float] | None = None) -> ModelContract:
        """The contract exported with every student (one observation layout for training and flight)."""
        cfg = self.config
        return agent_contract(
            self.encoder_contract,
            self.agent_config,
            control_rate_hz=cfg.control_rate_hz,
            training={
                "method": "DAgger (thesis algorithm 5), BC loss MSE on a / a_max",
                "world_kind": ",".join(cfg.kinds),
                "train_layouts": f"train split, offsets {cfg.train_layout_offset}.."
                f"{cfg.train_layout_offset + cfg.iterations * cfg.episodes_per_iteration - 1}",
                "val_layouts": f"val split, first {cfg.val_layouts}",
                "encoder": self.encoder_path.name,
                "encoder_revision": self.encoder_contract.code_revision,
                "dagger": {k: v for k, v in asdict(cfg).items()},
                "dataset_samples": len(self.dataset),
            },
            metrics=metrics,
            revision=self.revision,
        )

    def _export(self, path: Path, metrics: dict[str, float] | None = None) -> Policy:
        # A contract holds finite numbers only; a metric with no data (no validation layouts) is left out.
        finite = {k: v for k, v in (metrics or {}).items() if math.isfinite(v)}
        export_agent(self.model, path, self.contract(finite))
        return load_models(self.encoder_path, path)

    def _train_specs(self, iteration: int) -> list[Any]:
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, iteration, 0])
        first = cfg.train_layout_offset + iteration * cfg.episodes_per_iteration
        kinds = cfg.kinds
        specs = []
        for n, seed in enumerate(seeds_for("train", cfg.episodes_per_iteration, offset=first), start=first):
            specs.append(sample_episode(make_world(kinds[n % len(kinds)], seed), rng))
        return specs

    def _val_specs(self) -> list[Any]:
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, 1_000_003])
        specs = []
        for kind in cfg.kinds:
            for seed in seeds_for("val", cfg.val_layouts):
                world = make_world(kind, seed)
                # The nominal vehicle (the one pool's rollout configuration may randomise the training ones).
                specs += [
                    dataclasses.replace(sample_episode(world, rng), nominal_vehicle=True)
                    for _ in range(cfg.val_episodes_per_layout)
                ]
        return specs

    def _checkpoint(self, iteration: int) -> Path:
        path = self.out_dir / CHECKPOINT_DIR / f"iter_{iteration:03d}.pt"
        state = {
            "iteration": iteration,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "agent_config": self.agent_config.to_dict(),
            "dagger_config": asdict(self.config),
            "history": [asdict(h) for h in self.history],
            "best": self.best,
            "encoder": str(self.encoder_path),
        }
        atomic_write(path, lambda h: torch.save(state, h))
        _atomic_write_text(
            self.out_dir / LATEST, json.dumps({"iteration": iteration, "checkpoint": str(path.name)}) + "\n"
        )
        _atomic_write_text(
            self.out_dir / "history.json", json.dumps([asdict(h) for h in self.history], indent=2) + "\n"
        )
        return path

    def _resume(self) -> int | None:
        latest = self.out_dir / LATEST
        if not latest.is_file():
            return None
        info = json.loads(latest.read_text())
        path = self.out_dir / CHECKPOINT_DIR / info["checkpoint"]
        state = torch.load(path, map_location="cpu", weights_only=False)
        saved = AgentConfig.from_dict(state["agent_config"])
        if saved != self.agent_config:
            raise ValueError(f"{path}: checkpoint agent {saved} differs from this run's {self.agent_config}")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.history = [IterationMetrics(**h) for h in state["history"]]
        best = state["best"]
        self.best = None if best is None else (float(best[0]), float(best[1]), int(best[2]))
        done = int(state["iteration"])
        self._load_prior_runs(load_weights=False)
        for i in range(done + 1):
            obs, labels = load_shard(self.out_dir / DATA_DIR / f"iter_{i:03d}.npz")
            self.dataset.extend(obs, labels)
        self.log(f"resumed after iteration {done}: {len(self.dataset)} samples in D")
        return done

    def _load_prior_runs(self, load_weights: bool) -> None:
        """Aggregates the ``continue_from`` runs' shards into D; optionally loads the first one's best weights.

        Raises:
            ValueError: a run that is not a DAgger run directory, or whose observation layout or encoder
                differs from this run's (its latents would mean something else). A checkpoint records its
                encoder by path, so the encoder is compared only where that file still exists.
        """
        for k, prior in enumerate(Path(p) for p in self.config.continue_from):
            latest = prior / LATEST
            if not latest.is_file():
                raise ValueError(f"continue_from {prior}: no {LATEST}, not a DAgger run directory")
            info = json.loads(latest.read_text())
            state = torch.load(
                prior / CHECKPOINT_DIR / info["checkpoint"], map_location="cpu", weights_only=False
            )
            saved = AgentConfig.from_dict(state["agent_config"])
            if saved != self.agent_config:
                raise ValueError(
                    f"continue_from {prior}: its agent {saved} differs from this run's {self.agent_config}"
                )
            their_encoder = Path(state["encoder"])
            if their_encoder.is_file() and their_encoder.read_bytes() != self.encoder_path.read_bytes():
                raise ValueError(
                    f"continue_from {prior}: trained with encoder {their_encoder}, which differs from "
                    f"{self.encoder_path}: its observations' latents would not match this run's"
                )
            shards = [prior / DATA_DIR / f"iter_{i:03d}.npz" for i in range(int(state["iteration"]) + 1)]
            for shard in shards:
                self.dataset.extend(*load_shard(shard))
            if load_weights and k == 0:
                if state["best"] is None:
                    raise ValueError(f"continue_from {prior}: the run has no best iteration to start from")
                best = int(state["best"][2])
                best_state = torch.load(
                    prior / CHECKPOINT_DIR / f"iter_{best:03d}.pt", map_location="cpu", weights_only=False
                )
                self.model.load_state_dict(best_state["model"])
                self.log(f"continuing from {prior}: student = its best iteration {best}")
            self.log(f"continuing from {prior}: {len(shards)} shards, D {len(self.dataset)} samples")

    # ------------------------------------------------------------------------------------------ run

    def run(self, resume: bool = True) -> DaggerResult:
        """Runs the remaining iterations; returns the history and the best agent.

        Args:
            resume: continue after the latest checkpoint in ``out_dir`` if there is one.
        """
        try:
            return self._run(resume)
        finally:
            self.pool.close()

    def _run(self, resume: bool) -> DaggerResult:
        cfg = self.config
        self.out_dir.mkdir(parents=True, exist_ok=True)
        done = self._resume() if resume else None
        if done is None:
            self._load_prior_runs(load_weights=True)
        start = 0 if done is None else done + 1
        val_specs = self._val_specs()
        a_max = cfg.a_max_m_s2
        obs_size = self.agent_config.observation_size
        for i in range(start, cfg.iterations):
            beta = cfg.beta(i)
            # pi_i: the current weights, flown through the exported ONNX by the onboard core.
            rollout_path = self.out_dir / AGENT_DIR / f"rollout_{i:03d}.onnx"
            self._export(rollout_path)
            t0 = time.perf_counter()
            records = self.pool.fly(
                ModelFiles.of(self.encoder_path, rollout_path), self._train_specs(i), beta
            )
            rollout_s = time.perf_counter() - t0
            new = save_shard(self.out_dir / DATA_DIR / f"iter_{i:03d}.npz", records, a_max, obs_size)
            obs, labels = load_shard(self.out_dir / DATA_DIR / f"iter_{i:03d}.npz")
            self.dataset.extend(obs, labels)
            executed = np.concatenate([r.expert_executed for r in records])
            t1 = time.perf_counter()
            before = bc_loss(self.model, self.dataset.observations, self.dataset.labels)
            gen = torch.Generator().manual_seed(cfg.seed * 100_003 + i)
            train_epochs(
                self.model,
                self.optimizer,
                self.dataset,
                cfg.epochs_per_iteration,
                cfg.batch_size,
                gen,
                latent_columns=self.agent_config.latent_size * (1 + self.agent_config.latent_history),
                latent_noise_std=cfg.latent_noise_std,
            )
            after = bc_loss(self.model, self.dataset.observations, self.dataset.labels)
            train_s = time.perf_counter() - t1
            # pi_{i+1} on held-out layouts, alone (beta = 0): the validation loss of thesis 5.3.4.
            agent_path = self.out_dir / AGENT_DIR / f"iter_{i:03d}.onnx"
            self._export(agent_path, {"train_bc_loss": after})
            t2 = time.perf_counter()
            val_records = self.pool.fly(ModelFiles.of(self.encoder_path, agent_path), val_specs, 0.0)
            val_s = time.perf_counter() - t2
            val_obs = [r.observations for r in val_records]
            val_loss = (
                bc_loss(
                    self.model,
                    np.concatenate(val_obs),
                    np.concatenate([normalise_labels(r.labels_accel_enu_m_s2, a_max) for r in val_records]),
                )
                if val_records
                else math.nan
            )
            val_outcomes = _outcomes(val_records)
            goal_rate = val_outcomes["goal"] / len(val_records) if val_records else math.nan
            metrics = IterationMetrics(
                iteration=i,
                beta=beta,
                episodes=len(records),
                new_samples=new,
                dataset_samples=len(self.dataset),
                invalid_labels=sum(r.invalid_labels for r in records),
                expert_fraction=float(executed.mean()) if executed.size else math.nan,
                rollout_outcomes=_outcomes(records),
                rollout_wall_s=rollout_s,
                rollout_samples_per_s=new / rollout_s if rollout_s > 0 else math.nan,
                train_loss_before=before,
                train_loss_after=after,
                train_wall_s=train_s,
                val_loss=val_loss,
                val_episodes=len(val_records),
                val_outcomes=val_outcomes,
                val_goal_rate=goal_rate,
                val_wall_s=val_s,
                agent_path=str(agent_path.relative_to(self.out_dir)),
            )
            self.history.append(metrics)
            score = (
                -1.0 if math.isnan(goal_rate) else goal_rate,
                -math.inf if math.isnan(val_loss) else -val_loss,
                i,
            )
            if self.best is None or score[:2] > self.best[:2]:
                self.best = score
                # The shipped candidate carries its validation metrics in its contract.
                self._export(
                    self.out_dir / BEST_AGENT,
                    {"train_bc_loss": after, "val_bc_loss": val_loss, "val_goal_rate": goal_rate},
                )
            self._checkpoint(i)
            self.log(
                f"iter {i}: beta {beta:.3f}, +{new} samples ({metrics.rollout_samples_per_s:.0f}/s), "
                f"D {len(self.dataset)}, BC loss {before:.4f} -> {after:.4f}, val loss {val_loss:.4f}, "
                f"val goal {val_outcomes['goal']}/{len(val_records)}"
            )
        if self.best is None:
            raise RuntimeError("no iteration ran (the run was already complete and has no best record)")
        best_it = self.best[2]
        return DaggerResult(self.out_dir, self.history, best_it, self.out_dir / BEST_AGENT, resumed_from=done)


def _revision() -> str:
    # Imported lazily: it shells out to git, and only matters when a model is written.
    from training.cvae.export import code_revision

    return code_revision()


# ------------------------------------------------------------------------------------------------ CLI


DAGGER_FLAGS_EXCLUDED: tuple[str, ...] = (
    "a_max_m_s2",
    "control_rate_hz",
    *(f"expert.{f.name}" for f in dataclasses.fields(ExpertConfig) if f.name != "no_route_retry_s"),
)
"""Settings with no flag: the contract's action scale and control rate are the vehicle's, not a run's, and
of the expert only its retry wait is a run's choice."""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="latentpilot-train-dagger",
        description="DAgger training of the agent (thesis algorithm 5). The settings' defaults shown are the "
        "small preset's (the default --preset); a flag given replaces the preset's value.",
    )
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--encoder", type=Path, help="encoder.onnx with its contract")
    src.add_argument("--test-encoder", action="store_true", help="use the analytic test encoder")
    parser.add_argument("--out", type=Path, required=True, help="run directory (resumed if it has a run)")
    parser.add_argument(
        "--preset", choices=sorted(PRESETS), default="small", help="the run's settings (default: small)"
    )
    add_config_flags(parser, DaggerConfig, defaults=PRESETS["small"], exclude=DAGGER_FLAGS_EXCLUDED)
    parser.add_argument("--no-resume", action="store_true", help="start over even if out has a run")
    parser.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        help="processes flying the rollouts and validation episodes side by side (the same run, sooner); "
        "with --ray-address, Ray actors (default: 1)",
    )
    parser.add_argument(
        "--ray-address", help="run on Ray: auto | HOST:PORT | ray://HOST:PORT | local (default: none)"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``latentpilot-train-dagger --encoder encoder.onnx --out runs/dagger [--preset small|full]``.

    Without ``--encoder``, ``--test-encoder`` trains against the analytic test encoder of
    ``onboard.testing_models`` (smoke runs; the agent is then only useful with that encoder).
    """
    line_buffered_stdout()
    parser = _parser()
    args = parser.parse_args(argv)
    config = config_from_args(parser, args, base=PRESETS[args.preset])
    out: Path = args.out
    if args.no_resume and out.exists():
        for sub in (CHECKPOINT_DIR, DATA_DIR, AGENT_DIR):
            shutil.rmtree(out / sub, ignore_errors=True)
        (out / LATEST).unlink(missing_ok=True)
    encoder = args.encoder
    if args.test_encoder:
        from onboard.testing_models import build_test_encoder

        out.mkdir(parents=True, exist_ok=True)
        encoder = out / "test_encoder.onnx"
        build_test_encoder(encoder)
    t0 = time.perf_counter()
    trainer = DaggerTrainer(
        config,
        encoder,
        out,
        log=lambda m: print(m, flush=True),
        workers=args.workers,
        ray_address=args.ray_address,
    )
    result = trainer.run(resume=not args.no_resume)
    summary = {
        "best_iteration": result.best_iteration,
        "best_agent": str(result.best_agent_path),
        "iterations": len(result.history),
        "dataset_samples": result.history[-1].dataset_samples if result.history else 0,
        "wall_s": time.perf_counter() - t0,
    }
    json.dump(summary, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
