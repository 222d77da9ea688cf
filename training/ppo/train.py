"""PPO fine-tuning of an early DAgger agent (thesis 4.4.6 and 4.5: IL first, then RL from unconverged weights).

The actor is the agent MLP of `training.agent.model` inside a Stable-Baselines3 ``ActorCriticPolicy``: the
same ReLU hidden layers (``mlp_extractor.policy_net``) and a ``Linear -> tanh`` head (``action_net``), so the
Gaussian's *mean* is the agent's tanh output and the deterministic policy is, weight for weight, the DAgger
agent it starts from. Exploration adds state-independent Gaussian noise (``log_std``); the sampled action is
clipped to [-1, 1] (SB3 clips Box actions; the environment clips again), the range the tanh and the onboard
``AgentSession`` allow. The critic is a separate MLP, so its warm-up and updates never touch the actor.

A run (``PpoTrainer.run``), into ``out_dir``:

1. ``init_agent.onnx``: the DAgger checkpoint's weights exported with their contract (the environment's
   observation layout and a_max come from it), validated once: the "before" goal rate;
2. optional value warm-up: PPO updates with the actor frozen, so the critic learns the start policy's
   returns before the first policy gradient (an untrained critic's advantages would otherwise push the
   pretrained actor around at random);
3. PPO in chunks of ``eval_every_steps`` environment steps; after each chunk the policy's mean network is
   exported (``agents/step_NNNNNNNN.onnx``, the ``training.agent.model.export_agent`` contract) and flown by
   the onboard core, alone, on held-out validation layouts (val-split seeds; the same construction as DAgger's,
   so the first 12 episodes are DAgger's validation set). The best by validation (goal rate, then fewer
   collisions; the start counts as a candidate) is copied to ``agent.onnx``;
4. after each chunk a checkpoint (``checkpoints/step_NNNNNNNN.zip``: SB3's weights, optimiser and counters)
   plus ``latest.json`` and ``history.json``; ``resume`` continues from the latest one.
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
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv
from torch import nn

from configflags import add_config_flags, config_from_args, flag
from onboard.contract import ModelContract, read_contract
from onboard.policy import Policy, load_models
from sim_bridge.worlds import make_world, seeds_for
from training.agent.model import AgentConfig, AgentMLP, agent_contract, export_agent
from training.agent.rollout import EpisodeRecord, EpisodeSpec, RolloutConfig, RolloutEngine, sample_episode
from training.atomic import atomic_write_bytes
from training.console import line_buffered_stdout
from training.ppo.env import EnvConfig, LatentPilotEnv, RewardConfig

CHECKPOINT_DIR = "checkpoints"
AGENT_DIR = "agents"
LATEST = "latest.json"
HISTORY = "history.json"
BEST_AGENT = "agent.onnx"
INIT_AGENT = "init_agent.onnx"


# ------------------------------------------------------------------------------------------- the policy


class TanhMeanPolicy(ActorCriticPolicy):
    """SB3 actor-critic whose Gaussian mean is ``tanh(Linear(...))``, the agent MLP's output layer.

    Build it with ``net_arch={"pi": hidden, "vf": ...}`` and ``activation_fn=nn.ReLU`` to match an
    ``AgentMLP``; :func:`load_actor` then copies the agent's weights in.
    """

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        # The optimiser built above already holds the Linear's parameters; the Tanh has none.
        self.action_net = nn.Sequential(self.action_net, nn.Tanh())


def _actor_linears(policy: ActorCriticPolicy) -> list[nn.Linear]:
    head = policy.action_net
    modules = [*policy.mlp_extractor.policy_net, *(head if isinstance(head, nn.Sequential) else [head])]
    return [m for m in modules if isinstance(m, nn.Linear)]


def _agent_linears(model: AgentMLP) -> list[nn.Linear]:
    return [m for m in model.net if isinstance(m, nn.Linear)]


def load_actor(policy: ActorCriticPolicy, model: AgentMLP) -> None:
    """Copies an agent MLP's weights into the policy's actor (hidden layers and head), layer by layer.

    Raises:
        ValueError: the architectures differ.
    """
    src, dst = _agent_linears(model), _actor_linears(policy)
    shapes = [tuple(m.weight.shape) for m in src], [tuple(m.weight.shape) for m in dst]
    if shapes[0] != shapes[1]:
        raise ValueError(f"agent layers {shapes[0]} do not match the policy's actor {shapes[1]}")
    with torch.no_grad():
        for a, b in zip(src, dst, strict=True):
            b.weight.copy_(a.weight)
            b.bias.copy_(a.bias)


def actor_to_agent(policy: ActorCriticPolicy, config: AgentConfig) -> AgentMLP:
    """The policy's mean action network as an ``AgentMLP`` (the network ``export_agent`` writes)."""
    model = AgentMLP(config)
    src, dst = _actor_linears(policy), _agent_linears(model)
    if [tuple(m.weight.shape) for m in src] != [tuple(m.weight.shape) for m in dst]:
        raise ValueError("the policy's actor does not have the agent's architecture")
    with torch.no_grad():
        for a, b in zip(src, dst, strict=True):
            b.weight.copy_(a.weight.detach().cpu())
            b.bias.copy_(a.bias.detach().cpu())
    model.eval()
    return model


def set_actor_trainable(policy: ActorCriticPolicy, trainable: bool) -> None:
    """Freezes or unfreezes the actor (hidden layers, head and the exploration log-std)."""
    params = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]
    if isinstance(policy.log_std, nn.Parameter):
        params.append(policy.log_std)
    for p in params:
        p.requires_grad_(trainable)


def load_dagger_checkpoint(path: str | os.PathLike[str]) -> tuple[AgentConfig, AgentMLP, dict[str, Any]]:
    """Reads a DAgger checkpoint (``training.agent.dagger``'s ``checkpoints/iter_NNN.pt``).

    Returns:
        The agent's configuration, the agent with its weights, and the checkpoint's metadata (iteration, the
        DAgger configuration and history).
    """
    state = torch.load(Path(path), map_location="cpu", weights_only=False)
    config = AgentConfig.from_dict(state["agent_config"])
    model = AgentMLP(config)
    model.load_state_dict(state["model"])
    model.eval()
    meta = {k: state.get(k) for k in ("iteration", "dagger_config", "history", "encoder")}
    return config, model, meta


# --------------------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class PpoConfig:
    """A PPO fine-tuning run.

    Attributes:
        total_steps: environment steps (control ticks, all environments together), value warm-up included.
        n_envs: parallel environments.
        subprocess: run the environments in worker processes (SubprocVecEnv) instead of in-process.
        n_steps: steps per environment per rollout.
        batch_size: minibatch size.
        n_epochs: passes over each rollout.
        learning_rate: Adam step size (small: the actor starts from a working policy).
        gamma: discount per 20 ms tick (0.995: a 4 s horizon, the time to cover most of a room episode).
        gae_lambda: GAE lambda.
        clip_range: PPO ratio clip.
        target_kl: stop an update's epochs early past this KL (None: never).
        ent_coef: entropy bonus.
        vf_coef: value-loss weight.
        max_grad_norm: gradient clip (one norm over actor and critic, hence the reward scale below).
        log_std_init: initial log-std of the exploration noise, in units of u (0.1 * a_max = 0.3 m/s^2 per
            20 ms tick; 0.3 cut the start policy's goal rate on training episodes to ~20 % and PPO then
            degraded it, runs/ppo_v1).
        value_hidden: the critic's hidden widths.
        value_warmup_steps: environment steps of critic-only updates before PPO proper (0: none).
        reward_scale: multiplies the thesis reward for learning (the +-100 terms become +-10: value targets of
            order 10 keep the critic's gradients from dominating the shared clip norm); the history reports
            thesis units.
        eval_every_steps: environment steps per chunk between validations and checkpoints.
        val_layouts: held-out validation layouts (val-split seeds).
        val_episodes_per_layout: validation episodes per layout.
        world_kind: layout family.
        train_layouts: size of the train-split pool the environments draw layouts from.
        train_layout_offset: first train-split seed of the pool.
        max_episode_s: cap on episode length (None: the 3 s/m timeout alone).
        seed: the run's seed (PPO, environments, validation episodes).
        reward: the thesis reward weights.
    """

    total_steps: int = field(default=40_960, metadata=flag(aliases=("--steps",)))
    n_envs: int = 1
    subprocess: bool = False
    n_steps: int = 2048
    batch_size: int = 256
    n_epochs: int = 5
    learning_rate: float = 1e-4
    gamma: float = 0.995
    gae_lambda: float = 0.95
    clip_range: float = 0.1
    target_kl: float | None = 0.03
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    # On the command line as the std itself (``--init-std``, a fraction of a_max), not its log.
    log_std_init: float = field(default=math.log(0.1), metadata=flag(skip=True))
    value_hidden: tuple[int, ...] = (256, 256)
    value_warmup_steps: int = field(default=8192, metadata=flag(aliases=("--value-warmup",)))
    reward_scale: float = 0.1
    eval_every_steps: int = field(default=12_288, metadata=flag(aliases=("--eval-every",)))
    val_layouts: int = 10
    val_episodes_per_layout: int = 2
    world_kind: str = "room"
    train_layouts: int = 10_000
    train_layout_offset: int = 0
    max_episode_s: float | None = None
    seed: int = 0
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        """Validates."""
        if self.total_steps < 1 or self.n_envs < 1 or self.n_steps < 2 or self.batch_size < 2:
            raise ValueError("total_steps, n_envs must be >= 1; n_steps, batch_size >= 2")
        if self.eval_every_steps < 1 or self.value_warmup_steps < 0 or not self.reward_scale > 0.0:
            raise ValueError("eval_every_steps >= 1, value_warmup_steps >= 0 and reward_scale > 0 required")
        if self.val_layouts < 0 or self.val_episodes_per_layout < 0:
            raise ValueError("val_layouts and val_episodes_per_layout must be >= 0")

    @property
    def rollout_steps(self) -> int:
        """Environment steps per PPO rollout (all environments)."""
        return self.n_steps * self.n_envs

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        out = asdict(self)
        out["reward"] = self.reward.to_dict()
        return out


PRESETS: dict[str, PpoConfig] = {
    # Tests and smoke runs: seconds.
    "small": PpoConfig(
        total_steps=128,
        n_steps=64,
        batch_size=32,
        n_epochs=2,
        value_warmup_steps=64,
        eval_every_steps=64,
        val_layouts=1,
        val_episodes_per_layout=1,
        max_episode_s=2.0,
    ),
    # A short fine-tuning: ~40 k steps, about 40 min on the shared 2-core workstation (20-60 steps/s measured
    # with the machine's load; ~60 steps/s idle), validations included.
    "short": PpoConfig(),
}


@dataclass
class ValidationResult:
    """The closed-loop validation of one exported agent (onboard core, student alone).

    Attributes:
        episodes: validation episodes flown.
        outcomes: counts per outcome.
        goal_rate: goals / episodes (nan without episodes).
        mean_goal_time_s: mean flight time of the episodes that reached the goal (nan without any).
        wall_s: wall time of the validation.
        episode_outcomes: each episode's outcome, in the order of the validation specs.
    """

    episodes: int
    outcomes: dict[str, int]
    goal_rate: float
    mean_goal_time_s: float
    wall_s: float
    episode_outcomes: list[str] = field(default_factory=list)


@dataclass
class ChunkMetrics:
    """One entry of the history (one chunk of PPO, or the start).

    Attributes:
        phase: "init" (the DAgger weights), "warmup" (critic only) or "ppo".
        steps: environment steps done when the entry was written.
        chunk_steps: steps of this chunk.
        chunk_wall_s: its wall time (rollouts and updates).
        steps_per_s: chunk_steps / chunk_wall_s.
        train_episodes: training episodes that ended in the chunk.
        train_outcomes: their outcomes.
        train_mean_return: their mean undiscounted return, thesis units (nan without episodes).
        train_mean_terms: mean per-episode sum of each reward term, thesis units.
        sb3: SB3's last logged training figures (losses, KL, clip fraction, std, explained variance).
        validation: the validation of the policy after the chunk.
        agent_path: the exported agent validated.
    """

    phase: str
    steps: int
    chunk_steps: int
    chunk_wall_s: float
    steps_per_s: float
    train_episodes: int
    train_outcomes: dict[str, int]
    train_mean_return: float
    train_mean_terms: dict[str, float]
    sb3: dict[str, float]
    validation: ValidationResult
    agent_path: str


@dataclass
class PpoResult:
    """What a run produced."""

    out_dir: Path
    history: list[ChunkMetrics]
    best_steps: int
    best_agent_path: Path
    resumed_from: int | None


# ------------------------------------------------------------------------------------------ helpers


class _ScaleReward(gym.RewardWrapper[Any, Any]):
    """Multiplies the reward by a constant (learning scale; the info keeps thesis units)."""

    def __init__(self, env: gym.Env[Any, Any], scale: float) -> None:
        super().__init__(env)
        self.scale = scale

    def reward(self, reward: Any) -> float:
        return float(reward) * self.scale


def _make_env(
    encoder_path: Path, agent_path: Path, env_config: EnvConfig, scale: float
) -> Callable[[], gym.Env[Any, Any]]:
    def make() -> gym.Env[Any, Any]:
        torch.set_num_threads(1)
        return _ScaleReward(LatentPilotEnv(encoder_path, agent_path, env_config), scale)

    return make


class _EpisodeStats(BaseCallback):
    """Collects the outcomes and reward terms of the training episodes that end."""

    def __init__(self) -> None:
        super().__init__()
        self.reset_stats()

    def reset_stats(self) -> None:
        self.outcomes: dict[str, int] = {"goal": 0, "collision": 0, "timeout": 0}
        self.returns: list[float] = []
        self.terms: list[dict[str, float]] = []

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            outcome = info.get("outcome")
            if outcome is not None:
                self.outcomes[outcome] = self.outcomes.get(outcome, 0) + 1
                self.returns.append(float(info["episode_return"]))
                self.terms.append(dict(info["episode_terms"]))
        return True


def validation_specs(config: PpoConfig) -> list[EpisodeSpec]:
    """The held-out validation episodes: DAgger's construction (val-split layouts, the same rng stream)."""
    rng = np.random.default_rng([config.seed, 1_000_003])
    specs = []
    for seed in seeds_for("val", config.val_layouts):
        world = make_world(config.world_kind, seed)
        specs += [sample_episode(world, rng) for _ in range(config.val_episodes_per_layout)]
    return specs


def validate(engine: RolloutEngine, policy: Policy, specs: Sequence[EpisodeSpec]) -> ValidationResult:
    """Flies each spec with the student alone through the onboard core; counts the outcomes."""
    t0 = time.perf_counter()
    records: list[EpisodeRecord] = [engine.fly_student(policy, spec) for spec in specs]
    outcomes = {"goal": 0, "collision": 0, "timeout": 0}
    for r in records:
        outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
    goal_times = [r.time_s for r in records if r.outcome == "goal"]
    return ValidationResult(
        episodes=len(records),
        outcomes=outcomes,
        goal_rate=outcomes["goal"] / len(records) if records else math.nan,
        mean_goal_time_s=float(np.mean(goal_times)) if goal_times else math.nan,
        wall_s=time.perf_counter() - t0,
        episode_outcomes=[r.outcome for r in records],
    )


def _score(v: ValidationResult) -> tuple[float, float]:
    # Goal rate first, then fewer collisions (a timeout is safer than a crash).
    rate = -1.0 if math.isnan(v.goal_rate) else v.goal_rate
    return rate, -v.outcomes.get("collision", 0) / max(v.episodes, 1)


def _atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def _revision() -> str:
    # Imported lazily: it shells out to git, and only matters when a model is written.
    from training.cvae.export import code_revision

    return code_revision()


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if values else math.nan


# ------------------------------------------------------------------------------------------ trainer


class PpoTrainer:
    """Runs (or resumes) a PPO fine-tuning from a DAgger checkpoint into an output directory.

    Args:
        config: the run.
        encoder_path: the encoder.onnx the agent flies with (the DAgger agent's encoder).
        init_checkpoint: the DAgger checkpoint (``checkpoints/iter_NNN.pt``) the actor starts from.
        out_dir: output directory.
        rollout: episode rules (``config.max_episode_s`` is applied on top).
        reference_agents: extra agent.onnx files validated once at the start on the same episodes (e.g.
            the converged DAgger agent), for comparison in the history.
        log: progress sink (one line per event).
    """

    def __init__(
        self,
        config: PpoConfig,
        encoder_path: str | os.PathLike[str],
        init_checkpoint: str | os.PathLike[str],
        out_dir: str | os.PathLike[str],
        rollout: RolloutConfig | None = None,
        reference_agents: Sequence[str | os.PathLike[str]] = (),
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.config = config
        self.encoder_path = Path(encoder_path)
        self.init_checkpoint = Path(init_checkpoint)
        self.out_dir = Path(out_dir)
        self.reference_agents = [Path(p) for p in reference_agents]
        self.log = log or (lambda msg: None)
        # The code that runs this process's training, read once: a run outlives commits made meanwhile.
        self.revision = _revision()
        self.rollout_config = dataclasses.replace(rollout or RolloutConfig(), max_time_s=config.max_episode_s)
        self.env_config = EnvConfig(
            world_kind=config.world_kind,
            split="train",
            layouts=config.train_layouts,
            layout_offset=config.train_layout_offset,
            rollout=self.rollout_config,
            reward=config.reward,
        )
        self.encoder_contract: ModelContract = read_contract(self.encoder_path)
        self.agent_config, self.init_model, self.init_meta = load_dagger_checkpoint(self.init_checkpoint)
        self.history: list[ChunkMetrics] = []
        self.references: dict[str, ValidationResult] = {}
        self.best: tuple[float, float, int] | None = None  # (goal rate, -collision rate, steps)
        self._val_engine: RolloutEngine | None = None

    # --------------------------------------------------------------------------------------- exports

    def contract(self, metrics: dict[str, float] | None = None, steps: int = 0) -> ModelContract:
        """The contract exported with every policy: the DAgger agent's layout, this run's training record."""
        cfg = self.config
        return agent_contract(
            self.encoder_contract,
            self.agent_config,
            control_rate_hz=self.rollout_config.control_rate_hz,
            training={
                "method": "PPO (stable-baselines3) from a DAgger checkpoint, thesis reward eq. 4.28-4.33",
                "init_checkpoint": str(self.init_checkpoint),
                "init_dagger_iteration": self.init_meta.get("iteration"),
                "world_kind": cfg.world_kind,
                "train_layouts": f"train split, offsets {cfg.train_layout_offset}.."
                f"{cfg.train_layout_offset + cfg.train_layouts - 1}",
                "val_layouts": f"val split, first {cfg.val_layouts}",
                "encoder": self.encoder_path.name,
                "encoder_revision": self.encoder_contract.code_revision,
                "ppo": cfg.to_dict(),
                "env_steps": steps,
            },
            metrics={k: v for k, v in (metrics or {}).items() if math.isfinite(v)},
            revision=self.revision,
        )

    def export(
        self, model: AgentMLP, path: Path, metrics: dict[str, float] | None = None, steps: int = 0
    ) -> Policy:
        """Writes ``path`` with ``export_agent`` and loads it back through the onboard start-up gate."""
        export_agent(model, path, self.contract(metrics, steps))
        return load_models(self.encoder_path, path)

    def _validate(self, policy: Policy) -> ValidationResult:
        if self._val_engine is None:
            self._val_engine = RolloutEngine(self.rollout_config)
        return validate(self._val_engine, policy, self._val_specs)

    # -------------------------------------------------------------------------------------- the model

    def make_vec_env(self) -> VecEnv:
        """The training environments (train-split layouts, learning-scaled reward); needs ``init_agent.onnx``."""
        cfg = self.config
        fns = [
            _make_env(self.encoder_path, self.out_dir / INIT_AGENT, self.env_config, cfg.reward_scale)
            for _ in range(cfg.n_envs)
        ]
        if cfg.subprocess and cfg.n_envs > 1:
            return SubprocVecEnv(fns, start_method="spawn")
        return DummyVecEnv(fns)

    def new_model(self, env: VecEnv) -> PPO:
        """A fresh SB3 PPO on ``env`` whose actor holds the DAgger checkpoint's weights."""
        cfg = self.config
        model = PPO(
            TanhMeanPolicy,
            env,
            learning_rate=cfg.learning_rate,
            n_steps=cfg.n_steps,
            batch_size=cfg.batch_size,
            n_epochs=cfg.n_epochs,
            gamma=cfg.gamma,
            gae_lambda=cfg.gae_lambda,
            clip_range=cfg.clip_range,
            ent_coef=cfg.ent_coef,
            vf_coef=cfg.vf_coef,
            max_grad_norm=cfg.max_grad_norm,
            target_kl=cfg.target_kl,
            policy_kwargs={
                "net_arch": {"pi": list(self.agent_config.hidden), "vf": list(cfg.value_hidden)},
                "activation_fn": nn.ReLU,
                "log_std_init": cfg.log_std_init,
            },
            seed=cfg.seed,
            device="cpu",
            verbose=0,
        )
        load_actor(model.policy, self.init_model)
        return model

    def _checkpoint(self, model: PPO) -> Path:
        steps = int(model.num_timesteps)
        path = self.out_dir / CHECKPOINT_DIR / f"step_{steps:08d}.zip"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.zip")
        model.save(tmp)
        os.replace(tmp, path)
        state = {
            "steps": steps,
            "checkpoint": path.name,
            "best": self.best,
            "references": {k: asdict(v) for k, v in self.references.items()},
        }
        _atomic_write_text(self.out_dir / LATEST, json.dumps(state) + "\n")
        self._write_history()
        return path

    def _write_history(self) -> None:
        doc = {
            "config": self.config.to_dict(),
            "init_checkpoint": str(self.init_checkpoint),
            "init_dagger_iteration": self.init_meta.get("iteration"),
            "encoder": str(self.encoder_path),
            "references": {k: asdict(v) for k, v in self.references.items()},
            "best_steps": None if self.best is None else self.best[2],
            "history": [asdict(h) for h in self.history],
        }
        _atomic_write_text(self.out_dir / HISTORY, json.dumps(doc, indent=2) + "\n")

    def _resume(self, env: VecEnv) -> PPO | None:
        latest = self.out_dir / LATEST
        if not latest.is_file():
            return None
        info = json.loads(latest.read_text())
        path = self.out_dir / CHECKPOINT_DIR / info["checkpoint"]
        model = PPO.load(path, env=env, device="cpu")
        doc = json.loads((self.out_dir / HISTORY).read_text())
        self.history = []
        for h in doc["history"]:
            h["validation"] = ValidationResult(**h["validation"])
            self.history.append(ChunkMetrics(**h))
        self.references = {k: ValidationResult(**v) for k, v in info.get("references", {}).items()}
        best = info["best"]
        self.best = None if best is None else (float(best[0]), float(best[1]), int(best[2]))
        self.log(f"resumed at {model.num_timesteps} steps from {path.name}")
        return model

    # ------------------------------------------------------------------------------------------ run

    def _chunk(self, model: PPO, stats: _EpisodeStats, steps: int, phase: str) -> ChunkMetrics:
        stats.reset_stats()
        before = int(model.num_timesteps)
        t0 = time.perf_counter()
        model.learn(total_timesteps=steps, callback=stats, reset_num_timesteps=False, progress_bar=False)
        wall = time.perf_counter() - t0
        done = int(model.num_timesteps)
        sb3 = {
            k.split("/", 1)[1]: float(v)
            for k, v in model.logger.name_to_value.items()
            if k.startswith("train/") and isinstance(v, int | float | np.floating) and math.isfinite(float(v))
        }
        agent = actor_to_agent(model.policy, self.agent_config)
        rel = Path(AGENT_DIR) / f"step_{done:08d}.onnx"
        policy = self.export(agent, self.out_dir / rel, steps=done)
        if phase == "warmup":
            # The actor was frozen: the same deterministic policy flies the same episodes as before the chunk.
            val = self.history[-1].validation
        else:
            val = self._validate(policy)
        terms = {k: _mean([t[k] for t in stats.terms]) for k in (stats.terms[0] if stats.terms else {})}
        metrics = ChunkMetrics(
            phase=phase,
            steps=done,
            chunk_steps=done - before,
            chunk_wall_s=wall,
            steps_per_s=(done - before) / wall if wall > 0 else math.nan,
            train_episodes=len(stats.returns),
            train_outcomes=dict(stats.outcomes),
            train_mean_return=_mean(stats.returns),
            train_mean_terms=terms,
            sb3=sb3,
            validation=val,
            agent_path=str(rel),
        )
        self._record(metrics, agent, policy_steps=done)
        self._checkpoint(model)
        self.log(
            f"{phase} @ {done} steps: {metrics.steps_per_s:.1f} steps/s, train {metrics.train_outcomes} "
            f"return {metrics.train_mean_return:.1f}, val goal {val.outcomes['goal']}/{val.episodes} "
            f"collision {val.outcomes['collision']} ({val.wall_s:.0f} s), "
            f"std {sb3.get('std', math.nan):.3f} kl {sb3.get('approx_kl', math.nan):.4f} "
            f"ev {sb3.get('explained_variance', math.nan):.2f}"
        )
        return metrics

    def _record(self, metrics: ChunkMetrics, agent: AgentMLP, policy_steps: int) -> None:
        self.history.append(metrics)
        v = metrics.validation
        score = (*_score(v), policy_steps)
        if self.best is None or score[:2] > self.best[:2]:
            self.best = score
            # The shipped candidate carries its validation metrics in its contract.
            self.export(
                agent,
                self.out_dir / BEST_AGENT,
                {"val_goal_rate": v.goal_rate, "val_episodes": float(v.episodes)},
                steps=policy_steps,
            )

    def run(self, resume: bool = True) -> PpoResult:
        """Runs the remaining steps; returns the history and the best agent.

        Args:
            resume: continue from the latest checkpoint in ``out_dir`` if there is one.
        """
        cfg = self.config
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._val_specs = validation_specs(cfg)
        init_path = self.out_dir / INIT_AGENT
        init_policy = self.export(self.init_model, init_path)
        env = self.make_vec_env()
        try:
            model = self._resume(env) if resume else None
            done = None if model is None else int(model.num_timesteps)
            if model is None:
                model = self.new_model(env)
                for ref in self.reference_agents:
                    res = self._validate(load_models(self.encoder_path, ref))
                    self.references[str(ref)] = res
                    self.log(
                        f"reference {ref}: val goal {res.outcomes['goal']}/{res.episodes} {res.outcomes}"
                    )
                val = self._validate(init_policy)
                self.log(
                    f"init (DAgger iteration {self.init_meta.get('iteration')}): val goal "
                    f"{val.outcomes['goal']}/{val.episodes} {val.outcomes} ({val.wall_s:.0f} s)"
                )
                init = ChunkMetrics("init", 0, 0, 0.0, math.nan, 0, {}, math.nan, {}, {}, val, INIT_AGENT)
                self._record(init, self.init_model, policy_steps=0)
                self._checkpoint(model)
            model.set_logger(configure(str(self.out_dir / "sb3"), ["csv"]))
            stats = _EpisodeStats()
            if cfg.value_warmup_steps > 0 and not any(h.phase == "warmup" for h in self.history):
                set_actor_trainable(model.policy, False)
                try:
                    self._chunk(model, stats, cfg.value_warmup_steps, "warmup")
                finally:
                    set_actor_trainable(model.policy, True)
            while model.num_timesteps < cfg.total_steps:
                steps = min(cfg.eval_every_steps, cfg.total_steps - int(model.num_timesteps))
                self._chunk(model, stats, steps, "ppo")
        finally:
            env.close()
        assert self.best is not None
        return PpoResult(
            self.out_dir, self.history, self.best[2], self.out_dir / BEST_AGENT, resumed_from=done
        )


# ------------------------------------------------------------------------------------------------ CLI


PPO_FLAGS_EXCLUDED: tuple[str, ...] = ("reward",)
"""Settings with no flag: the thesis reward's weights (set in code, recorded in the history and contracts)."""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="latentpilot-train-ppo",
        description="PPO fine-tuning of a DAgger agent (thesis 4.5, eq. 4.33). The settings' defaults shown "
        "are the short preset's (the default --preset); a flag given replaces the preset's value.",
    )
    parser.add_argument("--encoder", type=Path, required=True, help="encoder.onnx with its contract")
    parser.add_argument(
        "--init", type=Path, required=True, help="DAgger checkpoint (checkpoints/iter_NNN.pt)"
    )
    parser.add_argument("--out", type=Path, required=True, help="run directory (resumed if it has a run)")
    parser.add_argument(
        "--preset", choices=sorted(PRESETS), default="short", help="the run's settings (default: short)"
    )
    add_config_flags(parser, PpoConfig, defaults=PRESETS["short"], exclude=PPO_FLAGS_EXCLUDED)
    parser.add_argument(
        "--init-std",
        type=float,
        metavar="STD",
        help="initial exploration std of u, a fraction of a_max (sets log_std_init to its log; default: "
        f"{math.exp(PRESETS['short'].log_std_init):g})",
    )
    parser.add_argument(
        "--reference", type=Path, action="append", default=[], help="agent.onnx to compare (repeatable)"
    )
    parser.add_argument("--no-resume", action="store_true", help="start over even if out has a run")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``latentpilot-train-ppo --encoder encoder.onnx --init runs/dagger/checkpoints/iter_003.pt --out D``."""
    line_buffered_stdout()
    parser = _parser()
    args = parser.parse_args(argv)
    config = config_from_args(parser, args, base=PRESETS[args.preset])
    if args.init_std is not None:
        if not args.init_std > 0.0:
            parser.error("--init-std must be positive")
        config = dataclasses.replace(config, log_std_init=math.log(args.init_std))
    out: Path = args.out
    if args.no_resume and out.exists():
        shutil.rmtree(out / CHECKPOINT_DIR, ignore_errors=True)
        shutil.rmtree(out / AGENT_DIR, ignore_errors=True)
        for name in (LATEST, HISTORY):
            (out / name).unlink(missing_ok=True)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    trainer = PpoTrainer(
        config,
        args.encoder,
        args.init,
        out,
        reference_agents=args.reference,
        log=lambda m: print(m, flush=True),
    )
    result = trainer.run(resume=not args.no_resume)
    init = result.history[0].validation
    best = next(h for h in result.history if h.steps == result.best_steps).validation
    summary = {
        "best_steps": result.best_steps,
        "best_agent": str(result.best_agent_path),
        "val_goal_rate_init": init.goal_rate,
        "val_goal_rate_best": best.goal_rate,
        "val_goal_rate_last": result.history[-1].validation.goal_rate,
        "steps": result.history[-1].steps,
        "wall_s": time.perf_counter() - t0,
    }
    json.dump(summary, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
