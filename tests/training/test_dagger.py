"""DAgger: labelled rollouts through the onboard core, aggregation, BC training, checkpoints, resume."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from configflags import config_from_args
from onboard.contract import read_contract
from onboard.policy import load_models
from onboard.testing_models import build_go_to_goal_agent, build_test_encoder
from sim_bridge.worlds import make_world
from training.agent.dagger import (
    PRESETS,
    DaggerConfig,
    DaggerTrainer,
    _parser,
    load_shard,
    main,
    normalise_labels,
)
from training.agent.rollout import EpisodeSpec, RolloutConfig, RolloutEngine
from training.expert import ExpertConfig

# Two 3 s episodes per iteration and one 2 s validation episode keep an iteration to a few seconds.
TINY = dataclasses.replace(
    PRESETS["small"],
    iterations=1,
    episodes_per_iteration=2,
    val_layouts=1,
    val_episodes_per_layout=1,
    max_episode_s=3.0,
    epochs_per_iteration=30,
)


@pytest.fixture(scope="module")
def encoder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("enc") / "encoder.onnx"
    build_test_encoder(path)
    return path


def test_normalised_labels_are_clipped_to_the_tanh_range() -> None:
    y = normalise_labels([[6.0, -1.5, 0.0], [-9.0, 3.0, 0.3]], 3.0)
    assert np.allclose(y, [[1.0, -0.5, 0.0], [-1.0, 1.0, 0.1]])


def test_rollout_observations_come_from_the_onboard_builder_and_the_scans(
    encoder: Path, tmp_path: Path
) -> None:
    # The go-to-goal agent flies (beta = 0) towards the pillar fixture's far side; the expert labels.
    build_go_to_goal_agent(tmp_path / "agent.onnx")
    policy = load_models(encoder, tmp_path / "agent.onnx")
    engine = RolloutEngine(RolloutConfig(max_time_s=1.5))
    spec = EpisodeSpec(make_world("pillar", 0), np.array([0.0, 0.0, 1.5]), np.array([0.0, 7.0, 1.5]), 1, 2)
    rec = engine.fly(policy, spec, beta=0.0)
    assert rec.outcome == "timeout" and rec.ticks == 75  # 1.5 s at 50 Hz
    n = len(rec.observations)
    assert n + rec.invalid_labels == rec.ticks and n > 60
    assert not rec.expert_executed.any()
    # Observation layout of the contract: goal slice is 0.1 * (goal - estimated position), near the truth.
    goal_offset = rec.observations[:, 50:53] / 0.1
    truth = spec.goal_enu_m - rec.positions_enu_m[: rec.ticks]
    assert np.max(np.abs(goal_offset[:10] - truth[:10])) < 0.1
    # The latent slice is the encoder's output of the scans: it changes once scans arrive (10 Hz).
    latents = rec.observations[:, :50]
    assert len({tuple(np.round(z, 4)) for z in latents}) >= 10
    assert len(rec.tsdf_s) >= 13 and len(rec.encode_s) == len(rec.tsdf_s)
    # The expert wants to go around the pillar, i.e. mostly +y, and its labels are finite and bounded.
    assert np.all(np.linalg.norm(rec.labels_accel_enu_m_s2, axis=1) <= 3.0 + 1e-9)


def test_the_student_flies_the_same_episode_with_or_without_the_expert_beside_it(
    encoder: Path, tmp_path: Path
) -> None:
    # Evaluations with and without expert timing (--no-expert-timing) are compared episode by episode
    # (latentpilot-compare-evals): that holds only if the expert at beta 0 never touches the flight.
    build_go_to_goal_agent(tmp_path / "agent.onnx")
    policy = load_models(encoder, tmp_path / "agent.onnx")
    engine = RolloutEngine(RolloutConfig(max_time_s=1.5))
    spec = EpisodeSpec(make_world("pillar", 0), np.array([0.0, 0.0, 1.5]), np.array([0.0, 7.0, 1.5]), 1, 2)
    alongside, alone = engine.fly(policy, spec, beta=0.0), engine.fly_student(policy, spec)
    assert alongside.ticks == alone.ticks and alongside.outcome == alone.outcome
    np.testing.assert_array_equal(alongside.positions_enu_m, alone.positions_enu_m)
    # The expert did plan beside the first flight, and only there.
    assert len(alongside.planning_s) > 0 and len(alone.planning_s) == 0


def test_one_iteration_aggregates_trains_checkpoints_and_resumes(encoder: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    first = DaggerTrainer(TINY, encoder, out).run()
    (m0,) = first.history
    assert m0.beta == 1.0 and m0.expert_fraction == 1.0  # iteration 0 is the expert's (algorithm 5)
    assert m0.episodes == 2 and m0.new_samples > 200 and m0.dataset_samples == m0.new_samples
    obs, labels = load_shard(out / "data" / "iter_000.npz")
    assert obs.shape == (m0.new_samples, 56) and labels.shape == (m0.new_samples, 3)
    assert np.all(np.abs(labels) <= 1.0)
    # Training on D reduces the BC loss on D.
    assert m0.train_loss_after < 0.5 * m0.train_loss_before
    assert np.isfinite(m0.val_loss) and m0.val_episodes == 1
    assert (out / "checkpoints" / "iter_000.pt").is_file()
    assert json.loads((out / "latest.json").read_text())["iteration"] == 0
    c = read_contract(out / "agent.onnx")
    assert (
        c.role == "agent" and "val_bc_loss" in c.metrics and c.training["dataset_samples"] == m0.new_samples
    )

    # A run written before the expert's settings were nested stored them flat: it resumes all the same, and
    # its stored config reads back as the run's.
    ckpt = out / "checkpoints" / "iter_000.pt"
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    flat = dict(state["dagger_config"])
    flat["expert_no_route_retry_s"] = flat.pop("expert")["no_route_retry_s"]
    torch.save({**state, "dagger_config": flat}, ckpt)
    assert DaggerConfig.from_dict(flat) == TINY

    # Resume: a two-iteration run in the same directory continues at iteration 1 with D restored.
    second = DaggerTrainer(dataclasses.replace(TINY, iterations=2), encoder, out).run()
    assert second.resumed_from == 0
    assert [h.iteration for h in second.history] == [0, 1]
    m1 = second.history[1]
    assert m1.beta == pytest.approx(TINY.beta_decay)
    assert 0.0 < m1.expert_fraction < 1.0  # the mixture: some ticks flown by the student
    assert m1.dataset_samples == m0.new_samples + m1.new_samples
    assert second.history[0] == m0
    assert (out / "checkpoints" / "iter_001.pt").is_file()
    assert json.loads((out / "latest.json").read_text())["iteration"] == 1
    # The student after iteration 1 loads onboard with the encoder.
    load_models(encoder, out / "agents" / "iter_001.onnx")


def test_worker_processes_fly_the_same_run(encoder: Path, tmp_path: Path) -> None:
    # Iteration 1 mixes expert and student ticks (beta 0.7), so the student's exported ONNX flies in the workers.
    config = dataclasses.replace(TINY, iterations=2)
    runs = {w: DaggerTrainer(config, encoder, tmp_path / f"w{w}", workers=w).run() for w in (1, 2)}
    for i in range(2):
        serial = load_shard(tmp_path / "w1" / "data" / f"iter_{i:03d}.npz")
        parallel = load_shard(tmp_path / "w2" / "data" / f"iter_{i:03d}.npz")
        for a, b in zip(serial, parallel, strict=True):
            np.testing.assert_array_equal(a, b)
    for a, b in zip(runs[1].history, runs[2].history, strict=True):
        assert (a.rollout_outcomes, a.val_outcomes, a.new_samples) == (
            b.rollout_outcomes,
            b.val_outcomes,
            b.new_samples,
        )
        assert a.val_loss == b.val_loss and a.train_loss_after == b.train_loss_after


def test_cli_refuses_an_architecture_change_on_resume(encoder: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = ["--encoder", str(encoder), "--out", str(out), "--iterations", "1", "--episodes", "1"]
    args += ["--max-episode-s", "1.0", "--epochs", "2", "--val-layouts", "0"]
    assert main(args) == 0
    assert (out / "checkpoints" / "iter_000.pt").is_file()
    with pytest.raises(ValueError, match="differs"):
        main([*args, "--iterations", "2", "--architecture", "small"])


def test_a_run_continues_from_an_earlier_one_with_its_data_and_best_weights(
    encoder: Path, tmp_path: Path
) -> None:
    earlier = tmp_path / "earlier"
    first = DaggerTrainer(TINY, encoder, earlier).run()
    prior_samples = first.history[0].dataset_samples
    cont = dataclasses.replace(TINY, continue_from=(str(earlier),), beta0=0.0, train_layout_offset=50)

    # Before its first iteration the student is the earlier run's best and D holds the earlier data.
    trainer = DaggerTrainer(cont, encoder, tmp_path / "later")
    trainer._load_prior_runs(load_weights=True)
    assert len(trainer.dataset) == prior_samples
    best = torch.load(earlier / "checkpoints" / "iter_000.pt", weights_only=False)["model"]
    assert all(torch.equal(v, trainer.model.state_dict()[k]) for k, v in best.items())

    result = DaggerTrainer(cont, encoder, tmp_path / "later").run()
    (m0,) = result.history
    assert m0.beta == 0.0 and m0.expert_fraction == 0.0  # the continued student flies from the start
    assert m0.dataset_samples == prior_samples + m0.new_samples
    # Resuming the continued run restores the earlier data too.
    again = DaggerTrainer(dataclasses.replace(cont, iterations=2), encoder, tmp_path / "later").run()
    assert again.history[1].dataset_samples == m0.dataset_samples + again.history[1].new_samples


def test_continuing_refuses_a_run_of_another_observation_layout(encoder: Path, tmp_path: Path) -> None:
    earlier = tmp_path / "earlier"
    DaggerTrainer(dataclasses.replace(TINY, val_layouts=0), encoder, earlier).run()
    other = dataclasses.replace(TINY, continue_from=(str(earlier),), latent_history=1)
    with pytest.raises(ValueError, match="differs"):
        DaggerTrainer(other, encoder, tmp_path / "later").run()
    with pytest.raises(ValueError, match="not a DAgger run"):
        DaggerTrainer(
            dataclasses.replace(TINY, continue_from=(str(tmp_path),)), encoder, tmp_path / "x"
        ).run()


def test_the_students_rollouts_fly_without_the_stuck_recovery_unless_asked(
    encoder: Path, tmp_path: Path
) -> None:
    # DAgger labels the states the student gets itself into; the recovery would fly it out of them unlabelled.
    agent = tmp_path / "a.onnx"
    build_go_to_goal_agent(agent)
    policy = load_models(encoder, agent)
    spec = EpisodeSpec(make_world("empty", 0), np.array([0.0, 0.0, 1.5]), np.array([0.0, 5.0, 1.5]), 0, 0)
    for enabled in (False, True):
        trainer = DaggerTrainer(
            dataclasses.replace(TINY, progress_recovery=enabled), encoder, tmp_path / str(enabled)
        )
        core = RolloutEngine(trainer.rollout_config).start(policy, spec).core
        assert (core.recovery is not None) is enabled


def test_the_world_kind_and_the_experts_retry_reach_the_layouts_and_the_rollouts(
    encoder: Path, tmp_path: Path
) -> None:
    config = dataclasses.replace(
        TINY, world_kind="baffles", expert=dataclasses.replace(TINY.expert, no_route_retry_s=0.5)
    )
    trainer = DaggerTrainer(config, encoder, tmp_path / "run")
    assert trainer.rollout_config.expert.no_route_retry_s == 0.5
    assert trainer.rollout_config.expert.commit  # the rest of the expert's settings are kept
    for spec in [*trainer._train_specs(0), *trainer._val_specs()]:
        assert spec.world.kind == "baffles"
    assert trainer.contract().training["world_kind"] == "baffles"


@pytest.mark.parametrize(
    ("flags", "message"),
    [(["--world", "maze"], "invalid choice"), (["--expert-retry-s", "-1"], "no_route_retry_s must be >= 0")],
)
def test_cli_refuses_an_unknown_world_or_a_negative_retry(
    encoder: Path, tmp_path: Path, flags: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit):
        main(["--encoder", str(encoder), "--out", str(tmp_path / "run"), *flags])
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_world_mix_flies_its_families_in_turn_and_validates_on_each(encoder: Path, tmp_path: Path) -> None:
    config = dataclasses.replace(
        TINY, world_mix=("room", "poles", "trap"), episodes_per_iteration=4, val_layouts=2
    )
    trainer = DaggerTrainer(config, encoder, tmp_path / "run")
    # Episode n of the run flies family n mod 3, across iterations too.
    assert [s.world.kind for s in trainer._train_specs(0)] == ["room", "poles", "trap", "room"]
    assert [s.world.kind for s in trainer._train_specs(1)] == ["poles", "trap", "room", "poles"]
    assert [s.world.kind for s in trainer._val_specs()] == ["room"] * 2 + ["poles"] * 2 + ["trap"] * 2
    assert trainer.contract().training["world_kind"] == "room,poles,trap"
    with pytest.raises(ValueError, match="distinct layout families"):
        dataclasses.replace(TINY, world_mix=("room", "room"))


def test_a_near_field_run_records_the_cells_and_exports_their_contract(encoder: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = DaggerTrainer(dataclasses.replace(TINY, near_field=True, world_kind="poles"), encoder, out).run()
    obs, _ = load_shard(out / "data" / "iter_000.npz")
    c = read_contract(result.best_agent_path)
    assert c.near_field is not None and c.observation is not None
    assert obs.shape[1] == 56 + c.near_field.size == c.observation_size
    cells = obs[:, 56:]
    # Proximities: in [0, 1]; among poles something is near at some point, and not in every cell.
    assert cells.min() >= 0.0 and cells.max() <= 1.0
    assert cells.max() > 0.3 and (cells == 0.0).mean() > 0.3
    load_models(encoder, result.best_agent_path)


def test_cli_takes_a_world_list_and_refuses_an_unknown_family(
    encoder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit):
        main(["--encoder", str(encoder), "--out", str(tmp_path / "run"), "--worlds", "room,maze"])
    assert "expected layout families of" in capsys.readouterr().err


def test_the_cli_flags_come_from_the_config_and_keep_their_old_spellings() -> None:
    parser = _parser()
    old = ["--test-encoder", "--out", "unused", "--preset", "full", "--episodes", "14", "--val-episodes", "3"]
    old += ["--epochs", "4", "--latent-noise", "0.5", "--worlds", "room,poles", "--expert-retry-s", "0.5"]
    old += [
        "--no-collision-guard",
        "--progress-recovery",
        "--continue-from",
        "runs/a/",
        "--continue-from",
        "b",
    ]
    new = ["--test-encoder", "--out", "unused", "--preset", "full", "--episodes-per-iteration", "14"]
    new += ["--val-episodes-per-layout", "3", "--epochs-per-iteration", "4", "--latent-noise-std", "0.5"]
    new += ["--world-mix", "room,poles", "--expert-no-route-retry-s", "0.5", "--no-collision-guard"]
    new += ["--progress-recovery", "--continue-from", "runs/a", "--continue-from", "b"]
    configs = [config_from_args(parser, parser.parse_args(a), base=PRESETS["full"]) for a in (old, new)]
    assert (
        configs[0]
        == configs[1]
        == dataclasses.replace(
            PRESETS["full"],
            episodes_per_iteration=14,
            val_episodes_per_layout=3,
            epochs_per_iteration=4,
            latent_noise_std=0.5,
            world_mix=("room", "poles"),
            expert=dataclasses.replace(PRESETS["full"].expert, no_route_retry_s=0.5),
            collision_guard=False,
            progress_recovery=True,
            continue_from=("runs/a", "b"),
        )
    )
    # Every flag says what it sets and its default (the small preset's, the CLI's default preset).
    text = parser.format_help()
    assert "(default: 2)" in text.split("--episodes-per-iteration")[2]
    for action in parser._actions:
        if action.option_strings and action.dest not in (
            "help",
            "test_encoder",
            "encoder",
            "out",
            "no_resume",
        ):
            assert action.help and "default" in action.help, action.option_strings


def test_a_checkpoint_written_before_the_flags_came_from_the_config_still_states_a_valid_config() -> None:
    # The flat keys a checkpoint's "dagger_config" (and an agent contract's training["dagger"]) hold since the
    # near field and the world mix came in; resuming reads the agent and the history, and this stays readable.
    old = {
        "iterations": 16, "episodes_per_iteration": 14, "val_layouts": 10, "val_episodes_per_layout": 2,
        "world_kind": "room", "world_mix": [], "beta0": 1.0, "beta_decay": 0.7, "architecture": "large",
        "latent_history": 0, "near_field": True, "latent_noise_std": 0.0, "a_max_m_s2": 3.0,
        "epochs_per_iteration": 8, "batch_size": 256, "learning_rate": 0.001, "weight_decay": 0.0,
        "max_episode_s": None, "mix_hold_s": 0.5, "control_rate_hz": 50.0, "seed": 0, "train_layout_offset": 0,
        "collision_guard": True, "progress_recovery": False, "continue_from": [], "expert_no_route_retry_s": 0.0,
        "domain_randomization": False,
    }  # fmt: skip
    config = DaggerConfig.from_dict(old)
    flat = dataclasses.asdict(config)
    assert flat.pop("expert") == dataclasses.asdict(ExpertConfig(no_route_retry_s=0.0))
    del old["expert_no_route_retry_s"]
    assert flat == {**old, "world_mix": (), "continue_from": ()}
    # The nested form this version stores reads back to the same config, its RRG settings included.
    stored = json.loads(json.dumps(dataclasses.asdict(PRESETS["small"])))
    assert DaggerConfig.from_dict(stored) == PRESETS["small"]
    retry = DaggerConfig.from_dict({**old, "expert_no_route_retry_s": 0.5})
    assert retry.expert == ExpertConfig(no_route_retry_s=0.5)
    with pytest.raises(ValueError, match="does not know: warp_speed"):
        DaggerConfig.from_dict({**old, "warp_speed": 9})
