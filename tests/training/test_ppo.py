"""PPO fine-tuning: the environment (API, thesis reward), the DAgger -> SB3 weight transfer, updates, export."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from gymnasium.spaces import Box
from gymnasium.utils.env_checker import check_env
from stable_baselines3 import PPO

from onboard.contract import read_contract
from onboard.policy import load_models
from sim_bridge.worlds import make_world
from training.agent.dagger import PRESETS as DAGGER_PRESETS
from training.agent.dagger import DaggerTrainer
from training.agent.rollout import EpisodeSpec, RolloutConfig
from training.ppo.env import (
    REWARD_TERMS,
    EnvConfig,
    LatentPilotEnv,
    RewardConfig,
    nearest_occupied_m,
    thesis_reward,
)
from training.ppo.train import (
    INIT_AGENT,
    PRESETS,
    PpoConfig,
    PpoTrainer,
    actor_to_agent,
    load_dagger_checkpoint,
)

ENCODER = Path(__file__).resolve().parents[2] / "onboard" / "models" / "encoder.onnx"
"""The shipped encoder: the export must load with it in the onboard start-up gate."""

# One 1 s DAgger episode and no validation: a real checkpoint and its exported student in a few seconds.
TINY_DAGGER = dataclasses.replace(
    DAGGER_PRESETS["small"],
    iterations=1,
    episodes_per_iteration=1,
    val_layouts=0,
    max_episode_s=1.0,
    epochs_per_iteration=3,
)


@pytest.fixture(scope="module")
def dagger_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dagger")
    DaggerTrainer(TINY_DAGGER, ENCODER, out).run()
    return out


def _env(agent: Path, max_time_s: float = 4.0, specs: list[EpisodeSpec] | None = None) -> LatentPilotEnv:
    config = EnvConfig(rollout=RolloutConfig(max_time_s=max_time_s))
    return LatentPilotEnv(ENCODER, agent, config, specs=specs)


def _fly(env: LatentPilotEnv, u: tuple[float, float, float], max_steps: int) -> list[dict[str, Any]]:
    env.reset(seed=0)
    infos = []
    for _ in range(max_steps):
        _, reward, terminated, truncated, info = env.step(np.asarray(u, dtype=np.float32))
        info["reward"] = reward
        info["terminated"], info["truncated"] = terminated, truncated
        infos.append(info)
        if terminated or truncated:
            break
    return infos


# ------------------------------------------------------------------------------------------- reward


def test_thesis_reward_terms_by_hand() -> None:
    w = RewardConfig(
        q_position_per_s=(-1.0, -2.0, -3.0),
        q_velocity_per_s=(-0.5, -0.5, -1.0),
        r_input_per_s=(-0.1, -0.2, -0.3),
        alpha_per_s=-4.0,
    )

    def reward(
        eps: list[float], goal: bool = False, crash: bool = False, closeness_m: float = 0.0
    ) -> tuple[float, dict[str, float]]:
        return thesis_reward(
            w,
            reached_goal=goal,
            collided=crash,
            position_minus_goal_enu_m=eps,
            velocity_enu_m_s=[1.0, 0.0, 2.0],
            action_u=[1.0, -1.0, 0.5],
            obstacle_closeness_m=closeness_m,
            dt_s=0.02,
        )

    total, terms = reward([1.0, 1.0, -1.0], closeness_m=0.25)
    assert set(terms) == set(REWARD_TERMS)
    # x^T Q x = -(1 + 2 + 3) - (0.5 + 4) per second; u^T R u = -(0.1 + 0.2 + 0.075); alpha delta = -1.
    assert terms["state"] == pytest.approx(0.02 * -10.5)
    assert terms["input"] == pytest.approx(0.02 * -0.375)
    assert terms["obstacle"] == pytest.approx(0.02 * -1.0)
    assert terms["goal"] == 0.0 and terms["collision"] == 0.0
    assert total == pytest.approx(sum(terms.values()))
    # Eq. 4.28 and 4.29: the sparse terms are the thesis's +-100, on the tick they happen.
    _, goal = reward([0.5, 0.0, 0.0], goal=True)
    _, crash = reward([3.0, 0.0, 0.0], crash=True, closeness_m=0.9)
    assert goal["goal"] == 100.0 and goal["collision"] == 0.0 and goal["obstacle"] == 0.0
    assert crash["collision"] == -100.0 and crash["goal"] == 0.0 and crash["obstacle"] < 0.0
    # Progress: the same tick 1 m closer to the goal scores higher, by 0.02 * (9 - 4) * |q_x|.
    near, _ = reward([2.0, 0.0, 0.0])
    far, _ = reward([3.0, 0.0, 0.0])
    assert near - far == pytest.approx(0.02 * (9.0 - 4.0))


def test_reward_weights_must_be_penalties() -> None:
    with pytest.raises(ValueError, match="<= 0"):
        RewardConfig(alpha_per_s=1.0)
    with pytest.raises(ValueError, match="<= 0"):
        RewardConfig(q_position_per_s=(0.0, 0.1, 0.0))


def test_nearest_occupied_voxel_ignores_unknown_and_out_of_box_voxels() -> None:
    shape = (6, 10, 10)  # (z, y, x), 0.2 m voxels from the origin
    dist = np.full(shape, 0.5, dtype=np.float32)
    weight = np.ones(shape, dtype=np.float32)
    dist[1, 5, 7] = 0.0  # observed, occupied: centre (1.5, 1.1, 0.3)
    weight[1, 5, 6] = 0.0  # unknown (nearer): occupied only for the encoder, not an obstacle here
    dist[1, 5, 6] = 0.0
    dist[5, 5, 5] = -0.05  # occupied but 0.8 m above: outside a 0.6 m vertical reach
    args = (dist, weight, (0.0, 0.0, 0.0), 0.2, 0.1)
    assert nearest_occupied_m(*args, (1.1, 1.1, 0.3), 1.0, 0.6) == pytest.approx(0.4)
    # A horizontal reach of 0.3 m leaves out the voxel 0.4 m east; a vertical reach of 0.9 m takes in the one above.
    assert nearest_occupied_m(*args, (1.1, 1.1, 0.3), 0.3, 0.9) == pytest.approx(0.8)
    # Nothing occupied inside the box -> +inf; the box is clipped at the grid's edge.
    assert nearest_occupied_m(*args, (-1.5, -1.5, 0.3), 1.0, 0.6) == math.inf
    assert nearest_occupied_m(*args, (0.2, 0.2, 0.3), 0.3, 0.3) == math.inf


# ---------------------------------------------------------------------------------------------- env


def test_env_passes_the_gymnasium_checker(dagger_run: Path) -> None:
    env = _env(dagger_run / "agent.onnx", max_time_s=1.0)
    assert env.observation_space.shape == (env.policy.observation.size,)
    box = env.action_space
    assert isinstance(box, Box) and box.shape == (3,)
    assert np.array_equal(box.low, -np.ones(3)) and np.array_equal(box.high, np.ones(3))
    with warnings.catch_warnings():
        # The latent is unbounded, so the observation box is too; the checker only advises against it.
        warnings.filterwarnings("ignore", message=".*Box observation space m.*infinity")
        check_env(env, skip_render_check=True)


def test_env_flown_by_the_agent_is_the_rollout_engines_episode(dagger_run: Path) -> None:
    # The agent's own deterministic action through step() flies exactly the engine's student-only episode:
    # same reset, perception, observation, action conversion and end rule (no forked flying code).
    spec = EpisodeSpec(make_world("pillar", 0), np.array([0.0, 0.0, 1.5]), np.array([0.0, 7.0, 1.5]), 5, 6)
    env = _env(dagger_run / "agent.onnx", max_time_s=1.0)
    obs, _ = env.reset(options={"spec": spec})
    flight = env.flight
    assert flight is not None
    agent = env.policy.agent
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(agent.act(obs) / agent.a_max_m_s2)
        done = terminated or truncated
    reference = env.engine.fly_student(env.policy, spec)
    assert info["outcome"] == reference.outcome == "timeout"
    assert np.array_equal(np.asarray(flight.recorder.positions), reference.positions_enu_m)


def test_collision_terminates_with_the_thesis_penalty_after_a_proximity_cost(dagger_run: Path) -> None:
    # Full acceleration north into the slab whose face is y = 3 m.
    spec = EpisodeSpec(
        make_world("wall_ahead", 0), np.array([0.0, 0.0, 1.5]), np.array([0.0, 6.0, 1.5]), 1, 2
    )
    infos = _fly(_env(dagger_run / "agent.onnx", specs=[spec]), (0.0, 1.0, 0.0), 200)
    last = infos[-1]
    assert last["outcome"] == "collision" and last["terminated"] and not last["truncated"]
    terms = last["reward_terms"]
    assert isinstance(terms, dict) and terms["collision"] == -100.0 and terms["goal"] == 0.0
    assert last["reward"] == pytest.approx(sum(terms.values())) and last["is_success"] is False
    # The onboard TSDF saw the wall coming: the eq. 4.32 term was paid before the crash, and not far from it.
    obstacle = [i["reward_terms"]["obstacle"] for i in infos]
    assert obstacle[0] == 0.0 and min(obstacle[:-1]) < 0.0
    assert all(i["outcome"] is None for i in infos[:-1])


def test_goal_terminates_with_the_thesis_bonus(dagger_run: Path) -> None:
    spec = EpisodeSpec(make_world("empty", 0), np.array([0.0, 0.0, 1.5]), np.array([0.0, 2.5, 1.5]), 3, 4)
    infos = _fly(_env(dagger_run / "agent.onnx", specs=[spec]), (0.0, 0.6, 0.0), 200)
    last = infos[-1]
    assert last["outcome"] == "goal" and last["terminated"] and last["is_success"] is True
    assert last["reward_terms"]["goal"] == 100.0
    episode = last["episode_terms"]
    assert isinstance(episode, dict) and episode["goal"] == 100.0 and episode["collision"] == 0.0
    assert last["episode_return"] == pytest.approx(sum(episode.values()))


def test_flying_towards_the_goal_earns_more_than_flying_away(dagger_run: Path) -> None:
    spec = EpisodeSpec(make_world("empty", 0), np.array([0.0, 0.0, 1.5]), np.array([0.0, 5.0, 1.5]), 3, 4)
    env = _env(dagger_run / "agent.onnx", specs=[spec])
    towards = _fly(env, (0.0, 0.5, 0.0), 40)
    away = _fly(env, (0.0, -0.5, 0.0), 40)
    assert len(towards) == len(away) == 40
    state = [sum(i["reward_terms"]["state"] for i in run) for run in (towards, away)]
    assert state[0] > state[1]
    # Same speed profile and same |u|: the velocity and input penalties are the same either way.
    inputs = [sum(i["reward_terms"]["input"] for i in run) for run in (towards, away)]
    assert inputs[0] == pytest.approx(inputs[1])


# ----------------------------------------------------------------------------------- transfer + PPO


def _small(total_steps: int = 128) -> PpoConfig:
    return dataclasses.replace(PRESETS["small"], total_steps=total_steps, max_episode_s=1.0)


def test_transferred_weights_act_as_the_dagger_agent(dagger_run: Path, tmp_path: Path) -> None:
    ckpt = dagger_run / "checkpoints" / "iter_000.pt"
    trainer = PpoTrainer(PRESETS["small"], ENCODER, ckpt, tmp_path)
    trainer.export(trainer.init_model, tmp_path / INIT_AGENT)
    env = trainer.make_vec_env()
    try:
        model = trainer.new_model(env)
        # Observations the environment really produces, plus random ones far outside the data.
        n = trainer.agent_config.observation_size
        obs = [np.asarray(env.reset())[0]]
        for _ in range(30):
            obs.append(np.asarray(env.step(np.zeros((1, 3), dtype=np.float32))[0])[0])
        batch = np.concatenate(
            [np.stack(obs).reshape(-1, n), np.random.default_rng(0).normal(size=(32, n))]
        ).astype(np.float32)
        deterministic, _ = model.predict(batch, deterministic=True)
    finally:
        env.close()
    # The student DAgger itself exported (agents/iter_000.onnx), through the onboard session.
    original = load_models(ENCODER, dagger_run / "agents" / "iter_000.onnx")
    expected = np.stack([original.agent.act(o) / original.agent.a_max_m_s2 for o in batch])
    assert np.max(np.abs(deterministic - expected)) < 1e-5
    assert np.max(np.abs(expected)) > 0.05  # not a trivially zero policy
    # The SB3 mean network and the checkpoint's MLP are the same function, and the round trip is exact.
    _, mlp, meta = load_dagger_checkpoint(ckpt)
    assert meta["iteration"] == 0
    back = actor_to_agent(model.policy, trainer.agent_config)
    for a, b in zip(mlp.state_dict().values(), back.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_a_few_ppo_updates_checkpoint_resume_and_export_for_the_onboard_gate(
    dagger_run: Path, tmp_path: Path
) -> None:
    ckpt = dagger_run / "checkpoints" / "iter_000.pt"
    out = tmp_path / "ppo"
    result = PpoTrainer(_small(128), ENCODER, ckpt, out).run()
    phases = [(h.phase, h.steps) for h in result.history]
    assert phases == [("init", 0), ("warmup", 64), ("ppo", 128)]
    assert all(h.validation.episodes == 1 for h in result.history)
    assert result.history[-1].sb3["n_updates"] > 0 and np.isfinite(result.history[-1].sb3["value_loss"])
    # Warm-up trains the critic only; PPO then moves the actor.
    init = PPO.load(out / "checkpoints" / "step_00000000.zip", device="cpu").policy.state_dict()
    warm = PPO.load(out / "checkpoints" / "step_00000064.zip", device="cpu").policy.state_dict()
    tuned = PPO.load(out / "checkpoints" / "step_00000128.zip", device="cpu").policy.state_dict()
    actor = [k for k in init if k.startswith(("mlp_extractor.policy_net", "action_net", "log_std"))]
    critic = [k for k in init if k.startswith(("mlp_extractor.value_net", "value_net"))]
    assert actor and critic
    assert all(torch.equal(init[k], warm[k]) for k in actor)
    assert any(not torch.equal(init[k], warm[k]) for k in critic)
    assert any(not torch.equal(warm[k], tuned[k]) for k in actor)
    # Every exported policy passes the onboard start-up gate with the shipped encoder and the agent contract.
    for path in (out / "agent.onnx", out / "agents" / "step_00000128.onnx"):
        policy = load_models(ENCODER, path)
        contract = read_contract(path)
        assert contract.role == "agent" and contract.action is not None and contract.action.a_max_m_s2 == 3.0
        assert "PPO" in str(contract.training["method"])
        assert policy.agent.act(np.zeros(policy.observation.size, dtype=np.float32)).shape == (3,)
    doc = json.loads((out / "history.json").read_text())
    assert doc["config"]["reward"]["goal"] == 100.0 and doc["config"]["reward"]["collision"] == -100.0
    assert len(doc["history"]) == 3
    # Resume continues after the latest checkpoint instead of starting over.
    again = PpoTrainer(_small(192), ENCODER, ckpt, out).run()
    assert again.resumed_from == 128
    assert [h.steps for h in again.history] == [0, 64, 128, 192]


def test_the_cli_flags_come_from_the_config_and_keep_their_old_spellings() -> None:
    from configflags import config_from_args
    from training.ppo.train import _parser

    parser = _parser()
    head = ["--encoder", "e.onnx", "--init", "c.pt", "--out", "unused"]
    old = [*head, "--steps", "1000", "--eval-every", "100", "--value-warmup", "0", "--subprocess"]
    new = [
        *head,
        "--total-steps",
        "1000",
        "--eval-every-steps",
        "100",
        "--value-warmup-steps",
        "0",
        "--subprocess",
    ]
    configs = [config_from_args(parser, parser.parse_args(a), base=PRESETS["short"]) for a in (old, new)]
    assert (
        configs[0]
        == configs[1]
        == dataclasses.replace(
            PRESETS["short"], total_steps=1000, eval_every_steps=100, value_warmup_steps=0, subprocess=True
        )
    )
    for action in parser._actions:
        if action.option_strings and action.dest not in (
            "help",
            "encoder",
            "init",
            "out",
            "reference",
            "no_resume",
        ):
            assert action.help and "default" in action.help, action.option_strings
