"""ONNX Runtime inference for the encoder and the agent, and the observation the agent was trained on.

``load_models`` is the start-up gate: it opens the three files, reads and cross-checks their contracts,
checks the graphs' shapes against them and runs each model once, raising :class:`ModelLoadError` (with what
is wrong and where) before anything can arm. In flight, ``EncoderSession.encode`` and ``AgentSession.act``
either return finite numbers or raise :class:`InferenceError`; the flight loop catches it and brakes.

Scaling (see ``onboard.contract``): observation slices are multiplied by their contract ``scale`` here, in
:class:`ObservationBuilder`, the single builder used by training and flight; the agent graph outputs the
normalized action in [-1, 1] and :class:`AgentSession` multiplies by the contract's ``a_max_m_s2``.

Sessions run sequentially with a configurable intra-op thread count (the budget is 2 cores for the whole
pipeline) and bind preallocated input/output buffers, so inference allocates no arrays per call.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from onboard.contract import (
    ContractError,
    ModelContract,
    check_compatible,
    check_graph_io,
    contract_from_metadata,
    expected_io_shapes,
)

FloatArray = npt.NDArray[np.float32]

# The agent's tanh output may exceed 1 by float rounding only; anything more means the graph is not what the
# contract says.
_TANH_TOLERANCE = 1e-5


class ModelLoadError(RuntimeError):
    """A model cannot be used: missing or corrupt file, missing or inconsistent contract, wrong graph."""


class InferenceError(RuntimeError):
    """One inference cannot be trusted: a runtime error, non-finite input or output, an out-of-range action.

    The flight loop catches this and commands brake-and-hover for the tick.
    """


def make_session_options(threads: int = 1) -> ort.SessionOptions:
    """Returns the session options used for every onboard model.

    Args:
        threads: intra-op threads (>= 1). Inter-op parallelism is off: the graphs are small and sequential.
    """
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3  # errors only; warnings about unused initializers are noise on the vehicle
    return options


def _open_session(
    path: str | os.PathLike[str], role: str, threads: int
) -> tuple[ort.InferenceSession, ModelContract]:
    p = Path(path)
    if not p.is_file():
        raise ModelLoadError(f"{role} model {p}: no such file")
    try:
        session = ort.InferenceSession(
            str(p), make_session_options(threads), providers=["CPUExecutionProvider"]
        )
    except Exception as e:  # onnxruntime raises Fail/InvalidProtobuf/RuntimeException/... for bad files
        raise ModelLoadError(f"{role} model {p}: not a valid ONNX model ({type(e).__name__}: {e})") from e
    try:
        contract = contract_from_metadata(session.get_modelmeta().custom_metadata_map, f"{role} model {p}")
        if contract.role != role:
            raise ContractError(
                f"{role} model {p}: its contract says role {contract.role!r}, expected {role!r}"
            )
        check_graph_io(session, contract, f"{role} model {p}")
    except ContractError as e:
        raise ModelLoadError(str(e)) from e
    return session, contract


class _BoundSession:
    """One input, first output, both preallocated and bound once (IOBinding: no allocation per run)."""

    def __init__(
        self, session: ort.InferenceSession, contract: ModelContract, input_dtype: type[np.generic]
    ) -> None:
        self.session = session
        self.contract = contract
        in_shape, out_shape = expected_io_shapes(contract)
        self.input_name: str = session.get_inputs()[0].name
        self.output_name: str = session.get_outputs()[0].name
        self.input_buffer = np.zeros(in_shape, dtype=input_dtype)
        self.output_buffer = np.zeros(out_shape, dtype=np.float32)
        self._binding = session.io_binding()
        # OrtValues created from numpy arrays share their memory, so writing the buffers is all a run needs.
        self._in_value = ort.OrtValue.ortvalue_from_numpy(self.input_buffer)
        self._out_value = ort.OrtValue.ortvalue_from_numpy(self.output_buffer)
        self._binding.bind_ortvalue_input(self.input_name, self._in_value)
        self._binding.bind_ortvalue_output(self.output_name, self._out_value)
        # Extra outputs (e.g. an encoder's log-variance) still have to go somewhere; let ORT allocate them.
        for extra in session.get_outputs()[1:]:
            self._binding.bind_output(extra.name, "cpu")

    def run(self, what: str) -> None:
        try:
            self.session.run_with_iobinding(self._binding)
        except Exception as e:  # any runtime failure is one untrusted tick, reported as such
            raise InferenceError(f"{what}: onnxruntime failed ({type(e).__name__}: {e})") from e
        if not bool(np.all(np.isfinite(self.output_buffer))):
            raise InferenceError(f"{what}: non-finite output {self.output_buffer.ravel()[:8].tolist()}...")


class EncoderSession:
    """The CVAE encoder: binarised occupancy grid -> latent mean z.

    Args:
        session: an onnxruntime session whose graph was checked against ``contract``.
        contract: the encoder's contract.
    """

    def __init__(self, session: ort.InferenceSession, contract: ModelContract) -> None:
        input_type = session.get_inputs()[0].type
        dtype: type[np.generic] = np.uint8 if input_type == "tensor(uint8)" else np.float32
        self._bound = _BoundSession(session, contract, dtype)
        self.contract = contract
        self.input_dtype = np.dtype(dtype)
        self.grid_shape = contract.grid_shape
        self.latent_size = contract.latent_size

    def encode(self, occupancy: npt.NDArray[np.generic], out: FloatArray | None = None) -> FloatArray:
        """Encodes one occupancy grid.

        Args:
            occupancy: the grid, shape ``grid_shape`` (z, y, x) or (1, 1, *grid_shape); uint8/bool (0/1) or
                float. Converted to the graph's input type.
            out: optional (latent_size,) float32 array to write z into.

        Returns:
            z, shape (latent_size,), float32: ``out`` if given, else a new array.

        Raises:
            ValueError: wrong shape (a programming error).
            InferenceError: non-finite input, or the model failed or produced non-finite values.
        """
        grid = np.asarray(occupancy)
        buf = self._bound.input_buffer
        if grid.shape != self.grid_shape and grid.shape != buf.shape:
            raise ValueError(f"occupancy must have shape {self.grid_shape} or {buf.shape}, got {grid.shape}")
        if grid.dtype.kind == "f" and not bool(np.all(np.isfinite(grid))):
            raise InferenceError("encoder: occupancy grid contains non-finite values")
        np.copyto(buf.reshape(self.grid_shape), grid.reshape(self.grid_shape), casting="unsafe")
        self._bound.run("encoder")
        z = self._bound.output_buffer.reshape(self.latent_size)
        if out is None:
            return z.copy()
        np.copyto(out, z)
        return out


class AgentSession:
    """The agent: observation -> acceleration command in ENU.

    Args:
        session: an onnxruntime session whose graph was checked against ``contract``.
        contract: the agent's contract (gives the observation size and a_max).
    """

    def __init__(self, session: ort.InferenceSession, contract: ModelContract) -> None:
        if contract.action is None:
            raise ValueError("agent contract has no action layout")
        self._bound = _BoundSession(session, contract, np.float32)
        self.contract = contract
        self.observation_size = contract.observation_size
        self.a_max_m_s2 = contract.action.a_max_m_s2

    def act(self, observation: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Runs the agent once.

        Args:
            observation: (observation_size,) vector as built by :class:`ObservationBuilder`.

        Returns:
            (3,) acceleration command, ENU, m/s^2: ``a_max_m_s2 * u`` with u the graph's tanh output.

        Raises:
            ValueError: wrong shape.
            InferenceError: non-finite observation, model failure, non-finite output, or an output outside
                [-1, 1] (the graph does not end in the tanh its contract promises).
        """
        obs = np.asarray(observation)
        if obs.shape != (self.observation_size,):
            raise ValueError(f"observation must have shape ({self.observation_size},), got {obs.shape}")
        if not bool(np.all(np.isfinite(obs))):
            raise InferenceError("agent: observation contains non-finite values")
        np.copyto(self._bound.input_buffer[0], obs, casting="same_kind")
        self._bound.run("agent")
        u = self._bound.output_buffer[0]
        peak = float(np.max(np.abs(u)))
        if peak > 1.0 + _TANH_TOLERANCE:
            raise InferenceError(f"agent: output {u.tolist()} outside [-1, 1]; the contract promises a tanh")
        return np.clip(u.astype(np.float64), -1.0, 1.0) * self.a_max_m_s2


class DecoderSession:
    """The CVAE decoder: z -> reconstructed occupancy probabilities (ground station and evaluation).

    Args:
        session: an onnxruntime session whose graph was checked against ``contract``.
        contract: the decoder's contract.
    """

    def __init__(self, session: ort.InferenceSession, contract: ModelContract) -> None:
        self._bound = _BoundSession(session, contract, np.float32)
        self.contract = contract
        self.latent_size = contract.latent_size
        self.grid_shape = contract.grid_shape

    def decode(self, z: npt.ArrayLike) -> FloatArray:
        """Decodes one latent vector.

        Args:
            z: (latent_size,) latent.

        Returns:
            A new float32 array of shape ``grid_shape`` (z, y, x).

        Raises:
            ValueError: wrong shape.
            InferenceError: non-finite input or output, or a model failure.
        """
        latent = np.asarray(z)
        if latent.shape != (self.latent_size,):
            raise ValueError(f"z must have shape ({self.latent_size},), got {latent.shape}")
        if not bool(np.all(np.isfinite(latent))):
            raise InferenceError("decoder: z contains non-finite values")
        np.copyto(self._bound.input_buffer[0], latent, casting="same_kind")
        self._bound.run("decoder")
        return self._bound.output_buffer.reshape(self.grid_shape).copy()


class ObservationBuilder:
    """Builds the agent's observation exactly as the contract lays it out, into one preallocated array.

    Each slice is ``raw * scale`` in the contract's order; vectors are ENU. This is the only observation
    builder: training imports it too, so train-time and fly-time inputs cannot drift.

    Args:
        contract: the agent's contract.
    """

    def __init__(self, contract: ModelContract) -> None:
        if contract.observation is None:
            raise ValueError(f"a {contract.role} contract has no observation layout")
        self.contract = contract
        self.size = contract.observation_size
        self.history_length = contract.latent_history_length
        # The near-field cells the layout asks for (None: the agent does not read the near field).
        self.near_field = contract.near_field
        self._buffer = np.zeros(self.size, dtype=np.float32)
        self._slices: dict[str, tuple[slice, float]] = {}
        offset = 0
        for s in contract.observation:
            self._slices[s.name] = (slice(offset, offset + s.size), s.scale)
            offset += s.size

    @property
    def last_observation(self) -> npt.NDArray[np.float32]:
        """The observation the last ``build`` made (the reused buffer: copy it to keep it)."""
        return self._buffer

    def slice_of(self, name: str) -> slice:
        """Returns where a named input sits in the observation vector.

        Raises:
            KeyError: if the layout has no such slice.
        """
        return self._slices[name][0]

    def build(
        self,
        latent: npt.ArrayLike,
        goal_enu_m: npt.ArrayLike,
        position_enu_m: npt.ArrayLike,
        velocity_enu_m_s: npt.ArrayLike,
        near_field: npt.ArrayLike | None = None,
    ) -> FloatArray:
        """Fills the observation.

        Args:
            latent: (latent_size,) encoder output; or the latent stack (1 + k, latent_size), newest scan
                first, which a contract with a k-latent ``latent_history`` requires (``PilotCore.latents``).
            goal_enu_m: (3,) current goal, ENU.
            position_enu_m: (3,) vehicle position, ENU.
            velocity_enu_m_s: (3,) vehicle velocity, ENU.
            near_field: the near-field cells (``onboard.perception.near_field``), which a contract with a
                ``near_field`` slice requires; ignored otherwise.

        Returns:
            The internal float32 buffer (reused: valid until the next ``build``; copy it to keep it).

        Raises:
            ValueError: wrong shapes.
            InferenceError: non-finite inputs (stale or broken state must not reach the network).
        """
        raw: dict[str, npt.NDArray[np.float64]] = {}
        goal = _vec(goal_enu_m, 3, "goal_enu_m")
        position = _vec(position_enu_m, 3, "position_enu_m")
        stack = self._latent_stack(latent)
        for name in self._slices:
            if name == "latent":
                raw[name] = stack[0]
            elif name == "latent_history":
                raw[name] = stack[1:].reshape(-1)
            elif name == "goal_minus_position":
                raw[name] = goal - position
            elif name == "velocity":
                raw[name] = _vec(velocity_enu_m_s, 3, "velocity_enu_m_s")
            elif name == "near_field":
                if near_field is None:
                    raise ValueError("the agent's contract has a near_field slice: pass the near-field cells")
                where = self._slices[name][0]
                raw[name] = _vec(near_field, where.stop - where.start, "near_field")
        for name, value in raw.items():
            if not bool(np.all(np.isfinite(value))):
                raise InferenceError(f"observation: {name} contains non-finite values {value.tolist()}")
            where, scale = self._slices[name]
            np.multiply(value, scale, out=self._buffer[where], casting="same_kind")
        return self._buffer

    def _latent_stack(self, latent: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(1 + k, latent_size) rows, newest first; a bare latent is accepted only without memory."""
        arr = np.asarray(latent, dtype=np.float64)
        n = self.contract.latent_size
        if arr.shape == (n,) and self.history_length == 0:
            return arr.reshape(1, n)
        want = (1 + self.history_length, n)
        if arr.shape != want:
            raise ValueError(
                f"latent must have shape {want} (the newest latent and {self.history_length} previous ones, "
                f"newest first){' or (' + str(n) + ',)' if self.history_length == 0 else ''}, got {arr.shape}"
            )
        return arr


def _vec(value: npt.ArrayLike, n: int, name: str) -> npt.NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return arr


@dataclass
class Policy:
    """The loaded, cross-checked model set.

    Attributes:
        encoder: the encoder session.
        agent: the agent session.
        observation: the observation builder of the agent's contract.
        decoder: the decoder session, if one was loaded.
    """

    encoder: EncoderSession
    agent: AgentSession
    observation: ObservationBuilder
    decoder: DecoderSession | None = None

    @property
    def encoder_contract(self) -> ModelContract:
        """The encoder's contract: the perception configuration (grid, voxel, thresholds, LiDAR)."""
        return self.encoder.contract

    @property
    def agent_contract(self) -> ModelContract:
        """The agent's contract: observation, action, control rate."""
        return self.agent.contract

    def act(
        self,
        latent: npt.ArrayLike,
        goal_enu_m: npt.ArrayLike,
        position_enu_m: npt.ArrayLike,
        velocity_enu_m_s: npt.ArrayLike,
        near_field: npt.ArrayLike | None = None,
    ) -> npt.NDArray[np.float64]:
        """Builds the observation and runs the agent: the per-tick half of the pipeline.

        Returns:
            (3,) acceleration command, ENU, m/s^2.

        Raises:
            InferenceError: see :meth:`ObservationBuilder.build` and :meth:`AgentSession.act`.
        """
        return self.agent.act(
            self.observation.build(latent, goal_enu_m, position_enu_m, velocity_enu_m_s, near_field)
        )


def load_models(
    encoder_path: str | os.PathLike[str],
    agent_path: str | os.PathLike[str],
    decoder_path: str | os.PathLike[str] | None = None,
    threads: int = 1,
) -> Policy:
    """Opens, cross-checks and warms up the model set; the start-up gate before arming.

    Args:
        encoder_path: encoder.onnx.
        agent_path: agent.onnx.
        decoder_path: decoder.onnx, optional.
        threads: intra-op threads per session.

    Returns:
        The policy.

    Raises:
        ModelLoadError: missing file, unreadable/corrupt ONNX, missing or invalid contract, a graph that
            disagrees with its contract, contracts that disagree with each other, or a model that fails (or
            outputs non-finite values) on a zero input.
    """
    enc_session, enc_contract = _open_session(encoder_path, "encoder", threads)
    agent_session, agent_contract = _open_session(agent_path, "agent", threads)
    dec: tuple[ort.InferenceSession, ModelContract] | None = None
    if decoder_path is not None:
        dec = _open_session(decoder_path, "decoder", threads)
    try:
        check_compatible(enc_contract, agent_contract, None if dec is None else dec[1])
    except ContractError as e:
        raise ModelLoadError(str(e)) from e

    policy = Policy(
        encoder=EncoderSession(enc_session, enc_contract),
        agent=AgentSession(agent_session, agent_contract),
        observation=ObservationBuilder(agent_contract),
        decoder=None if dec is None else DecoderSession(*dec),
    )
    # Warm-up: the first run allocates and may hit unsupported kernels; better now than in the air.
    try:
        z = policy.encoder.encode(np.zeros(enc_contract.grid_shape, dtype=np.uint8))
        stack = np.repeat(z[None, :], 1 + policy.observation.history_length, axis=0)
        spec = policy.observation.near_field
        near = None if spec is None else np.zeros(spec.size, dtype=np.float32)
        policy.act(stack, np.zeros(3), np.zeros(3), np.zeros(3), near)
        if policy.decoder is not None:
            policy.decoder.decode(z)
    except InferenceError as e:
        raise ModelLoadError(f"warm-up inference failed: {e}") from e
    return policy


def load_encoder(encoder_path: str | os.PathLike[str], threads: int = 1) -> EncoderSession:
    """Opens an encoder alone (offline evaluation, benchmarks), its graph checked against its own contract.

    Raises:
        ModelLoadError: as :func:`load_models`.
    """
    return EncoderSession(*_open_session(encoder_path, "encoder", threads))


def load_decoder(decoder_path: str | os.PathLike[str], threads: int = 1) -> DecoderSession:
    """Opens a decoder alone (recordings, viewers), its graph checked against its own contract.

    Raises:
        ModelLoadError: as :func:`load_models`.
    """
    return DecoderSession(*_open_session(decoder_path, "decoder", threads))
