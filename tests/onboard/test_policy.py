"""ONNX policy runtime: loading gate, observation layout, inference against independent numpy formulas."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from onnx import TensorProto, helper, numpy_helper

from onboard import testing_models as tm
from onboard.contract import read_contract, write_contract
from onboard.mission import GoalSequencer
from onboard.policy import (
    AgentSession,
    EncoderSession,
    InferenceError,
    ModelLoadError,
    ObservationBuilder,
    Policy,
    load_models,
)

A_MAX, KP, KD, GOAL_SCALE, VEL_SCALE = 3.0, 1.0, 2.0, 0.1, 0.5


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("models")
    tm.build_test_encoder(d / "encoder.onnx")
    tm.build_test_encoder(d / "encoder_f32.onnx", input_dtype="float32")
    tm.build_go_to_goal_agent(
        d / "agent.onnx",
        a_max_m_s2=A_MAX,
        kp_1_s2=KP,
        kd_1_s=KD,
        goal_scale=GOAL_SCALE,
        velocity_scale=VEL_SCALE,
    )
    tm.build_test_decoder(d / "decoder.onnx")
    return d


@pytest.fixture(scope="module")
def policy(model_dir: Path) -> Policy:
    return load_models(model_dir / "encoder.onnx", model_dir / "agent.onnx", model_dir / "decoder.onnx")


def go_to_goal_numpy(goal: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """The law the test agent encodes, written out independently: saturated PD, latent ignored."""
    return A_MAX * np.tanh((KP * (goal - pos) - KD * vel) / A_MAX)


def pool_numpy(occ: np.ndarray) -> np.ndarray:
    """Mean over 4 x 8 x 8 voxel blocks of a (16, 64, 64) grid, flattened in (z, y, x) block order."""
    features = np.zeros((4, 8, 8))
    for bz in range(4):
        for by in range(8):
            for bx in range(8):
                features[bz, by, bx] = occ[
                    bz * 4 : (bz + 1) * 4, by * 8 : (by + 1) * 8, bx * 8 : (bx + 1) * 8
                ].mean()
    return features.ravel()


def encoder_numpy(occ: np.ndarray, seed: int = 0) -> np.ndarray:
    w, b = tm.encoder_test_weights(seed=seed)
    return pool_numpy(occ.astype(np.float64)) @ w.astype(np.float64) + b


# --- happy path ---------------------------------------------------------------------------------------------


def test_load_models_reads_contracts(policy: Policy) -> None:
    assert policy.encoder_contract.role == "encoder"
    assert policy.agent_contract.action is not None and policy.agent_contract.action.a_max_m_s2 == A_MAX
    assert policy.encoder.input_dtype == np.uint8
    assert policy.decoder is not None


def test_observation_layout_and_scaling(policy: Policy) -> None:
    builder = policy.observation
    latent = np.arange(50, dtype=np.float32)
    obs = builder.build(latent, [4.0, -2.0, 3.0], [1.0, 1.0, 1.0], [0.5, -1.0, 2.0])
    assert obs.dtype == np.float32 and obs.shape == (56,)
    np.testing.assert_array_equal(obs[:50], latent)
    np.testing.assert_allclose(obs[50:53], np.array([3.0, -3.0, 2.0]) * GOAL_SCALE, rtol=1e-6)
    np.testing.assert_allclose(obs[53:56], np.array([0.5, -1.0, 2.0]) * VEL_SCALE, rtol=1e-6)
    assert builder.slice_of("velocity") == slice(53, 56)


def test_observation_builder_reuses_its_buffer(policy: Policy) -> None:
    a = policy.observation.build(np.zeros(50), np.ones(3), np.zeros(3), np.zeros(3))
    b = policy.observation.build(np.zeros(50), np.zeros(3), np.zeros(3), np.zeros(3))
    assert a is b  # preallocated; documented as valid until the next build


def test_observation_follows_a_reordered_contract() -> None:
    from onboard.contract import ObservationSlice

    c = tm.go_to_goal_contract(
        observation=(
            ObservationSlice("velocity", 3, 2.0, "ENU"),
            ObservationSlice("latent", 50, 0.5, "-"),
            ObservationSlice("goal_minus_position", 3, 1.0, "ENU"),
        )
    )
    obs = ObservationBuilder(c).build(np.ones(50), [1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [1.0, 0.0, -1.0])
    np.testing.assert_allclose(obs[:3], [2.0, 0.0, -2.0])
    np.testing.assert_allclose(obs[3:53], 0.5)
    np.testing.assert_allclose(obs[53:], [1.0, 2.0, 3.0])


finite = st.floats(-30, 30, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)


@settings(max_examples=60, deadline=None)
@given(vec3, vec3, vec3, st.integers(0, 1000))
def test_agent_output_matches_analytic_law(
    policy: Policy, goal: np.ndarray, pos: np.ndarray, vel: np.ndarray, seed: int
) -> None:
    # (A module-scoped fixture: hypothesis only objects to function-scoped ones.)
    latent = np.random.default_rng(seed).normal(0, 5, 50)  # must not matter: zero weights
    accel = policy.act(latent, goal, pos, vel)
    expected = go_to_goal_numpy(goal, pos, vel)
    np.testing.assert_allclose(accel, expected, rtol=1e-5, atol=1e-5)
    assert np.all(np.abs(accel) <= A_MAX)


def test_agent_small_errors_are_linear_pd(policy: Policy) -> None:
    # For small commands tanh(x) ~ x: a = kp e - kd v.
    accel = policy.act(np.zeros(50), [0.01, -0.02, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.005])
    np.testing.assert_allclose(accel, [0.01, -0.02, -0.01], rtol=1e-3)


def test_encoder_matches_numpy(policy: Policy, model_dir: Path) -> None:
    rng = np.random.default_rng(3)
    occ = (rng.random((16, 64, 64)) < 0.3).astype(np.uint8)
    z = policy.encoder.encode(occ)
    assert z.dtype == np.float32 and z.shape == (50,)
    np.testing.assert_allclose(z, encoder_numpy(occ), rtol=1e-4, atol=1e-4)
    # A float-input encoder gives the same answer; both accept either input type.
    enc_f32 = EncoderSession(
        ort.InferenceSession(str(model_dir / "encoder_f32.onnx"), providers=["CPUExecutionProvider"]),
        read_contract(model_dir / "encoder_f32.onnx"),
    )
    assert enc_f32.input_dtype == np.float32
    np.testing.assert_allclose(enc_f32.encode(occ.astype(np.float32)), z, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(enc_f32.encode(occ), z, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(policy.encoder.encode(occ.astype(bool)), z, rtol=1e-6)
    np.testing.assert_allclose(policy.encoder.encode(occ.reshape(1, 1, 16, 64, 64)), z, rtol=1e-6)


def test_encoder_out_buffer_and_fresh_results(policy: Policy) -> None:
    out = np.zeros(50, dtype=np.float32)
    empty = policy.encoder.encode(np.zeros((16, 64, 64), np.uint8), out=out)
    assert empty is out
    full = policy.encoder.encode(np.ones((16, 64, 64), np.uint8))
    # The empty grid gives the bias, the full one bias + column sums: results are not stale buffers.
    w, b = tm.encoder_test_weights()
    np.testing.assert_allclose(out, b, atol=1e-5)
    np.testing.assert_allclose(full, w.sum(axis=0) + b, rtol=1e-4, atol=1e-4)


def test_decoder_shape_and_range(policy: Policy) -> None:
    assert policy.decoder is not None
    rec = policy.decoder.decode(np.zeros(50))
    assert rec.shape == (16, 64, 64)
    np.testing.assert_allclose(rec, 0.5)  # sigmoid(0)


def test_threads_option(model_dir: Path) -> None:
    p = load_models(model_dir / "encoder.onnx", model_dir / "agent.onnx", threads=2)
    assert p.decoder is None
    assert p.encoder._bound.session.get_session_options().intra_op_num_threads == 2


def test_closed_loop_point_mass_reaches_every_goal(policy: Policy) -> None:
    # The test agent flying a double integrator through the sequencer: it reaches each 1 m goal sphere.
    goals = [np.array([6.0, 0.0, 1.5]), np.array([6.0, 6.0, 2.5]), np.array([0.0, 0.0, 1.0])]
    seq = GoalSequencer(goals, reach_radius_m=1.0)
    pos, vel, dt = np.zeros(3), np.zeros(3), 0.02
    z = policy.encoder.encode(np.zeros((16, 64, 64), np.uint8))
    for _ in range(3000):
        update = seq.update(pos)
        if update.done:
            break
        accel = policy.act(z, update.goal_enu_m, pos, vel)
        vel = vel + accel * dt
        pos = pos + vel * dt
    assert seq.done


# --- inference errors ---------------------------------------------------------------------------------------


def test_non_finite_observation_raises(policy: Policy) -> None:
    with pytest.raises(InferenceError, match="observation: velocity contains non-finite values"):
        policy.act(np.zeros(50), np.zeros(3), np.zeros(3), [math.nan, 0.0, 0.0])
    with pytest.raises(InferenceError, match="observation: latent contains non-finite values"):
        policy.act(np.full(50, math.inf), np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(InferenceError, match="agent: observation contains non-finite values"):
        policy.agent.act(np.full(56, math.nan, dtype=np.float32))


def test_non_finite_float_occupancy_raises(model_dir: Path) -> None:
    enc = EncoderSession(
        ort.InferenceSession(str(model_dir / "encoder.onnx"), providers=["CPUExecutionProvider"]),
        read_contract(model_dir / "encoder.onnx"),
    )
    grid = np.zeros((16, 64, 64), np.float32)
    grid[3, 4, 5] = math.nan
    with pytest.raises(InferenceError, match="non-finite"):
        enc.encode(grid)


def test_wrong_shapes_are_value_errors(policy: Policy) -> None:
    with pytest.raises(ValueError, match=r"occupancy must have shape \(16, 64, 64\)"):
        policy.encoder.encode(np.zeros((64, 64, 16), np.uint8))
    with pytest.raises(ValueError, match=r"observation must have shape \(56,\)"):
        policy.agent.act(np.zeros(55))


def _agent_with_graph(path: Path, nodes: list[onnx.NodeProto], inits: list[onnx.TensorProto]) -> Path:
    graph = helper.make_graph(
        nodes,
        "bad_agent",
        [helper.make_tensor_value_info("observation", TensorProto.FLOAT, [1, 56])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 3])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    write_contract(model, tm.go_to_goal_contract())
    onnx.save(model, str(path))
    return path


def _agent_session(path: Path) -> AgentSession:
    return AgentSession(
        ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]), read_contract(path)
    )


def test_agent_without_tanh_is_caught_in_flight(tmp_path: Path) -> None:
    w = np.zeros((56, 3), np.float32)
    w[50, 0] = 1.0
    path = _agent_with_graph(
        tmp_path / "linear.onnx",
        [helper.make_node("MatMul", ["observation", "W"], ["action"])],
        [numpy_helper.from_array(w, "W")],
    )
    agent = _agent_session(path)
    obs = np.zeros(56, np.float32)
    obs[50] = 0.5
    np.testing.assert_allclose(agent.act(obs), [0.5 * 3.0, 0.0, 0.0], rtol=1e-6)
    obs[50] = 5.0
    with pytest.raises(InferenceError, match=r"outside \[-1, 1\]"):
        agent.act(obs)


def _nan_agent(tmp_path: Path) -> Path:
    # sqrt(0 * obs - 1) is NaN for every input.
    return _agent_with_graph(
        tmp_path / "nan.onnx",
        [
            helper.make_node("MatMul", ["observation", "W"], ["zero"]),
            helper.make_node("Sub", ["zero", "one"], ["neg"]),
            helper.make_node("Sqrt", ["neg"], ["action"]),
        ],
        [
            numpy_helper.from_array(np.zeros((56, 3), np.float32), "W"),
            numpy_helper.from_array(np.ones((1, 3), np.float32), "one"),
        ],
    )


def test_non_finite_agent_output_raises(tmp_path: Path) -> None:
    with pytest.raises(InferenceError, match="agent: non-finite output"):
        _agent_session(_nan_agent(tmp_path)).act(np.zeros(56, np.float32))


def test_non_finite_model_is_refused_at_load(tmp_path: Path, model_dir: Path) -> None:
    with pytest.raises(ModelLoadError, match="warm-up inference failed: agent: non-finite output"):
        load_models(model_dir / "encoder.onnx", _nan_agent(tmp_path))


# --- load refusals ------------------------------------------------------------------------------------------


def test_missing_file(tmp_path: Path, model_dir: Path) -> None:
    with pytest.raises(ModelLoadError) as err:
        load_models(model_dir / "encoder.onnx", tmp_path / "agent.onnx")
    assert str(err.value) == f"agent model {tmp_path / 'agent.onnx'}: no such file"


def test_truncated_file(tmp_path: Path, model_dir: Path) -> None:
    data = (model_dir / "encoder.onnx").read_bytes()
    cut = tmp_path / "encoder.onnx"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelLoadError, match=rf"^encoder model {cut}: not a valid ONNX model \("):
        load_models(cut, model_dir / "agent.onnx")


def test_garbage_file(tmp_path: Path, model_dir: Path) -> None:
    junk = tmp_path / "agent.onnx"
    junk.write_bytes(b"this is not onnx")
    with pytest.raises(ModelLoadError, match=rf"^agent model {junk}: not a valid ONNX model"):
        load_models(model_dir / "encoder.onnx", junk)


def test_missing_contract(tmp_path: Path, model_dir: Path) -> None:
    model = onnx.load(str(model_dir / "agent.onnx"))
    del model.metadata_props[:]
    bare = tmp_path / "agent.onnx"
    onnx.save(model, str(bare))
    with pytest.raises(ModelLoadError) as err:
        load_models(model_dir / "encoder.onnx", bare)
    assert str(err.value) == (
        f"agent model {bare}: no 'latentpilot.contract' entry in the ONNX metadata_props "
        "(not a latentpilot model?)"
    )


def test_swapped_files(model_dir: Path) -> None:
    with pytest.raises(ModelLoadError) as err:
        load_models(model_dir / "agent.onnx", model_dir / "encoder.onnx")
    assert str(err.value) == (
        f"encoder model {model_dir / 'agent.onnx'}: its contract says role 'agent', expected 'encoder'"
    )


def test_latent_mismatch_between_encoder_and_agent(tmp_path: Path, model_dir: Path) -> None:
    tm.build_test_encoder(tmp_path / "enc32.onnx", latent_size=32)
    with pytest.raises(ModelLoadError) as err:
        load_models(tmp_path / "enc32.onnx", model_dir / "agent.onnx")
    assert str(err.value).startswith("incompatible models: latent_size: encoder 32, agent 50")


def test_decoder_for_another_lidar(tmp_path: Path, model_dir: Path) -> None:
    from onboard.contract import LidarSpec

    tm.build_test_decoder(tmp_path / "dec.onnx", contract_overrides={"lidar": LidarSpec(columns=1024)})
    with pytest.raises(ModelLoadError) as err:
        load_models(model_dir / "encoder.onnx", model_dir / "agent.onnx", tmp_path / "dec.onnx")
    assert str(err.value) == (
        "incompatible models: lidar: encoder OS1-64 64x512 fov [-22.5, 22.5] deg 10.0 Hz, "
        "decoder OS1-64 64x1024 fov [-22.5, 22.5] deg 10.0 Hz"
    )


def test_graph_disagreeing_with_its_contract(tmp_path: Path, model_dir: Path) -> None:
    # An encoder graph built for a 32 x 32 grid carrying a contract that claims 64 x 64.
    path = tmp_path / "enc.onnx"
    tm.build_test_encoder(path, grid_shape=(16, 32, 32))
    write_contract(path, read_contract(model_dir / "encoder.onnx"))
    with pytest.raises(ModelLoadError) as err:
        load_models(path, model_dir / "agent.onnx")
    assert str(err.value) == (
        f"encoder model {path}: input 'occupancy' has shape (1, 1, 16, 32, 32), "
        "the encoder contract needs (1, 1, 16, 64, 64)"
    )


def test_encoder_with_extra_log_variance_output_uses_the_first(tmp_path: Path, model_dir: Path) -> None:
    # A CVAE encoder exported with (mu, logvar): only mu, the first output, is the latent.
    model = onnx.load(str(model_dir / "encoder.onnx"))
    model.graph.node.append(helper.make_node("Sub", ["z", "z"], ["logvar"]))
    model.graph.output.append(helper.make_tensor_value_info("logvar", TensorProto.FLOAT, [1, 50]))
    path = tmp_path / "encoder_mu_logvar.onnx"
    onnx.save(model, str(path))
    two = load_models(path, model_dir / "agent.onnx")
    occ = (np.random.default_rng(5).random((16, 64, 64)) < 0.2).astype(np.uint8)
    np.testing.assert_allclose(two.encoder.encode(occ), encoder_numpy(occ), rtol=1e-4, atol=1e-4)


def test_the_test_models_are_written_into_folders_that_do_not_exist_yet(tmp_path: Path) -> None:
    # The README's one-liner writes out/agent.onnx on a fresh clone, where out/ is missing.
    from onboard.testing_models import build_go_to_goal_agent, build_test_encoder

    agent = tmp_path / "out" / "agent.onnx"
    encoder = tmp_path / "elsewhere" / "deeper" / "encoder.onnx"
    build_go_to_goal_agent(agent)
    build_test_encoder(encoder)
    policy = load_models(encoder, agent)
    assert policy.agent.a_max_m_s2 > 0.0
