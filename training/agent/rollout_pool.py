"""Episodes flown side by side in worker processes or on Ray: DAgger's rollouts and validation, the evaluation.

An episode is a pure function of its :class:`~training.agent.rollout.EpisodeSpec` and of the models (the
simulator is reset from the spec's seeds, the TSDF and the ONNX sessions run on one thread each), so the
records do not depend on which process flew them or in what order: ``RolloutPool(workers=N).fly(...)``
returns what ``workers=1`` (the in-process engine) returns, in the order of the specs.

Local workers are started with "spawn" (the caller may hold onnxruntime sessions and torch thread pools,
which a fork would copy mid-state), once per pool; each builds one :class:`RolloutEngine` and opens the
models it is asked to fly, keeping the set it flew last (DAgger exports a new student each iteration, under
a new name).

With ``ray_address`` the workers are ``workers`` Ray actors (one CPU each), the same engine and model cache
in each, kept across calls. The driver ships the ONNX files' bytes through the object store (once per model
set), and an actor opens them from a private temporary copy, so the nodes of a cluster need no filesystem
shared with the driver; they need the ``latentpilot`` package installed, as for the dataset generator.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Generator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from onboard.policy import Policy, load_models
from training.agent.rollout import EpisodeRecord, EpisodeSpec, RolloutConfig, RolloutEngine


@dataclass(frozen=True)
class ModelFiles:
    """The ONNX files an episode flies, with each file's size and modification time (a file rewritten under
    the same name is a different model and is opened again)."""

    encoder: str
    agent: str
    decoder: str | None = None
    stamps: tuple[tuple[int, int], ...] = ()

    @staticmethod
    def of(
        encoder: str | os.PathLike[str],
        agent: str | os.PathLike[str],
        decoder: str | os.PathLike[str] | None = None,
    ) -> ModelFiles:
        """Names the files and records their current size and modification time."""
        paths = [Path(encoder), Path(agent), *([] if decoder is None else [Path(decoder)])]
        stamps = tuple((p.stat().st_size, p.stat().st_mtime_ns) for p in paths)
        return ModelFiles(str(encoder), str(agent), None if decoder is None else str(decoder), stamps)

    def paths(self) -> list[str]:
        """The files, in the order encoder, agent, decoder (if any)."""
        return [self.encoder, self.agent, *([] if self.decoder is None else [self.decoder])]

    def load(self) -> Policy:
        """Opens and cross-checks the models (``onboard.policy.load_models``)."""
        return load_models(self.encoder, self.agent, self.decoder)

    def load_bytes(self, blobs: Sequence[bytes]) -> Policy:
        """Opens and cross-checks the models from the files' contents (a Ray actor on another node).

        The bytes are written to a private temporary directory under the files' own names (so that errors
        name them) and opened there; the directory is removed once the sessions hold the models (ONNX files
        with external data are not supported).

        Args:
            blobs: the bytes of :meth:`paths`, in that order.
        """
        with tempfile.TemporaryDirectory(prefix="latentpilot-models-") as tmp:
            local: list[Path] = []
            for k, (name, blob) in enumerate(zip(self.paths(), blobs, strict=True)):
                path = Path(tmp) / ("encoder", "agent", "decoder")[k] / Path(name).name
                path.parent.mkdir()
                path.write_bytes(blob)
                local.append(path)
            return load_models(local[0], local[1], local[2] if len(local) > 2 else None)


class _Flyer:
    """One process's engine and the last model set it opened."""

    def __init__(self, rollout: RolloutConfig) -> None:
        self.engine = RolloutEngine(rollout)
        self._models: tuple[ModelFiles, Policy] | None = None

    def policy(self, models: ModelFiles, load: Callable[[], Policy] | None = None) -> Policy:
        if self._models is None or self._models[0] != models:
            self._models = (models, models.load() if load is None else load())
        return self._models[1]

    def fly(
        self,
        models: ModelFiles,
        spec: EpisodeSpec,
        beta: float,
        expert_alongside: bool,
        load: Callable[[], Policy] | None = None,
    ) -> EpisodeRecord:
        policy = self.policy(models, load)
        if beta == 0.0 and not expert_alongside:
            return self.engine.fly_student(policy, spec)
        return self.engine.fly(policy, spec, beta)


_WORKER: dict[str, _Flyer] = {}


ORPHAN_CHECK_S = 1.0
"""How often a worker process checks that the process that started it is still there."""


def _start_worker(rollout: RolloutConfig, parent_pid: int) -> None:
    _WORKER["flyer"] = _Flyer(rollout)
    threading.Thread(target=_exit_when_orphaned, args=(parent_pid,), daemon=True).start()


def _exit_when_orphaned(parent_pid: int) -> None:
    # A parent killed outright (SIGKILL, or SIGTERM without cleanup) cannot shut its pool down; its workers
    # would fly on, or wait, for ever, holding cores a new run needs. Re-parented means the parent is gone.
    while os.getppid() == parent_pid:
        time.sleep(ORPHAN_CHECK_S)
    os._exit(0)


def _fly_in_worker(
    models: ModelFiles, spec: EpisodeSpec, beta: float, expert_alongside: bool
) -> EpisodeRecord:
    return _WORKER["flyer"].fly(models, spec, beta, expert_alongside)


class _RayFlyer:
    """A Ray actor's :class:`_Flyer`: it opens a model set from the bytes the driver put in the object store."""

    def __init__(self, rollout: RolloutConfig) -> None:
        self.flyer = _Flyer(rollout)

    def fly(
        self,
        models: ModelFiles,
        blobs: tuple[Any, ...],
        spec: EpisodeSpec,
        beta: float,
        expert_alongside: bool,
    ) -> bytes:
        """One episode; the record pickled (its arrays come back writable and owned by the caller, not
        read-only views into the object store).

        ``blobs`` holds the files' ObjectRefs inside a tuple, so Ray does not resolve them for every call:
        they are fetched only when this actor has not opened ``models`` yet.
        """

        def load() -> Policy:
            import ray

            return models.load_bytes(ray.get(list(blobs)))

        record = self.flyer.fly(models, spec, beta, expert_alongside, load)
        return pickle.dumps(record, protocol=pickle.HIGHEST_PROTOCOL)


class RolloutPool:
    """Flies episodes with one rollout configuration, in this process, in ``workers`` processes or on Ray.

    Args:
        rollout: the episode rules.
        workers: processes; 1 flies in this process (no pool is started). With ``ray_address``: Ray actors
            (one CPU each; also the CPUs of a locally started instance).
        ray_address: fly the episodes on Ray actors: "auto" (the cluster this machine belongs to),
            "HOST:PORT", "ray://HOST:PORT", or "local" (start a local instance). If Ray is already
            initialised in this process, that instance is used whatever the address. Ray is started at the
            first flight and shut down by :meth:`close` only if this pool started it. The model files are
            read here and shipped to the actors through the object store, so a cluster's nodes need not see
            the driver's paths (they need ``latentpilot`` installed).

    Raises:
        ValueError: workers below 1.
    """

    def __init__(self, rollout: RolloutConfig, workers: int = 1, ray_address: str | None = None) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.rollout = rollout
        self.workers = workers
        self.ray_address = ray_address
        self._local: _Flyer | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._actors: list[Any] = []  # Ray actor handles of _RayFlyer
        self._ray_started = False
        self._blobs: tuple[ModelFiles, tuple[Any, ...]] | None = None  # the last model set put in Ray

    @property
    def backend(self) -> str:
        """Where the episodes fly: "inline" (this process), "processes" (local workers) or "ray"."""
        if self.ray_address is not None:
            return "ray"
        return "inline" if self.workers == 1 else "processes"

    def fly(
        self, models: ModelFiles, specs: Sequence[EpisodeSpec], beta: float, expert_alongside: bool = True
    ) -> list[EpisodeRecord]:
        """Flies every spec; the records in the order of ``specs`` (see :meth:`fly_each`)."""
        return list(self.fly_each(models, specs, beta, expert_alongside))

    def fly_each(
        self, models: ModelFiles, specs: Sequence[EpisodeSpec], beta: float, expert_alongside: bool = True
    ) -> Generator[EpisodeRecord, None, None]:
        """Flies every spec, yielding each record as soon as it and those before it are done.

        Args:
            models: the model files.
            specs: the episodes.
            beta: probability that a tick executes the expert's action (0: the student flies).
            expert_alongside: with beta 0, still run the expert beside the student (its labels and timing);
                False flies the student alone (``RolloutEngine.fly_student``).

        Raises:
            Whatever an episode raised, in its turn (the records of the specs before it are yielded first;
            on Ray it is a ``ray.exceptions.RayTaskError`` that is also an instance of the episode's exception
            type). The episodes not yet started are cancelled first, as when the caller stops early (closes
            the generator); on Ray the actors still flying one are killed (the next call starts new ones).
        """
        if self.ray_address is not None:
            yield from self._fly_ray(models, specs, beta, expert_alongside)
            return
        if self.workers == 1:
            if self._local is None:
                self._local = _Flyer(self.rollout)
            for spec in specs:
                yield self._local.fly(models, spec, beta, expert_alongside)
            return
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_start_worker,
                initargs=(self.rollout, os.getpid()),
            )
        pending = deque(
            self._pool.submit(_fly_in_worker, models, spec, beta, expert_alongside) for spec in specs
        )
        try:
            while pending:
                # Popped before it is yielded: a long run does not keep every record it handed out.
                yield pending.popleft().result()
        finally:
            # An episode failed, or the caller stopped early (an exception, Ctrl-C): fly no more of them.
            for f in pending:
                f.cancel()

    # ------------------------------------------------------------------------------------------- Ray

    def _ray_actors(self) -> list[Any]:
        """Starts (or joins) Ray and tops the actors up to ``workers``."""
        import ray

        assert self.ray_address is not None
        if not ray.is_initialized():
            if self.ray_address == "local":
                ray.init(num_cpus=self.workers, include_dashboard=False)
            else:
                ray.init(address=self.ray_address)
            self._ray_started = True
        # One CPU each: the simulator, the TSDF and the sessions are single-threaded. An actor lost with its
        # node is restarted and its episode flown again: the record is a pure function of the spec.
        remote = ray.remote(num_cpus=1, max_restarts=2, max_task_retries=2)(_RayFlyer)
        while len(self._actors) < self.workers:
            self._actors.append(remote.remote(self.rollout))
        return list(self._actors)

    def _ray_blobs(self, models: ModelFiles) -> tuple[Any, ...]:
        """The ObjectRefs of the files' bytes, put once per model set."""
        import ray

        if self._blobs is None or self._blobs[0] != models:
            self._blobs = None  # the previous set's objects are released before the new ones are read
            refs = tuple(ray.put(Path(p).read_bytes()) for p in models.paths())
            self._blobs = (models, refs)
        return self._blobs[1]

    def _fly_ray(
        self, models: ModelFiles, specs: Sequence[EpisodeSpec], beta: float, expert_alongside: bool
    ) -> Generator[EpisodeRecord, None, None]:
        import ray

        idle = self._ray_actors()
        blobs = self._ray_blobs(models)
        running: dict[Any, tuple[int, Any]] = {}  # ObjectRef -> (index of the spec, actor)
        # Finished before an earlier episode, held until that one is yielded: a record, or what was raised.
        done: dict[int, EpisodeRecord | Exception] = {}
        submitted = yielded = 0
        failed = False

        def submit() -> None:
            # One episode per actor at a time, handed out in the order of the specs: an actor that finishes
            # takes the next one (long and short episodes balance), and nothing waits in an actor's queue.
            # After a failure no more are handed out: those before it are still flown and yielded.
            nonlocal submitted
            while idle and submitted < len(specs) and not failed:
                actor = idle.pop()
                ref = actor.fly.remote(models, blobs, specs[submitted], beta, expert_alongside)
                running[ref] = (submitted, actor)
                submitted += 1

        try:
            submit()
            while yielded < len(specs):
                # The next episode to yield is in flight (the specs are handed out in order): wait for any.
                ready, _ = ray.wait(list(running), num_returns=1)
                index, actor = running.pop(ready[0])
                try:
                    done[index] = pickle.loads(ray.get(ready[0]))
                    idle.append(actor)
                except ray.exceptions.RayActorError as e:
                    # Died for good (its restarts spent): the next call starts a new one in its place.
                    self._actors.remove(actor)
                    done[index], failed = e, True
                except Exception as e:  # what the episode raised, as a RayTaskError of the same type
                    idle.append(actor)
                    done[index], failed = e, True
                submit()  # before yielding: the actors fly on while the caller handles the records
                while yielded in done:
                    item = done.pop(yielded)
                    if isinstance(item, Exception):
                        raise item
                    yield item
                    yielded += 1
        finally:
            # An episode failed, or the caller stopped early: the specs not handed out are never flown, and
            # the actors still flying one are killed (a running actor task cannot be interrupted; cancelled
            # first, so that Ray does not retry it).
            for ref, (_, actor) in running.items():
                ray.cancel(ref)
                ray.kill(actor)
                self._actors.remove(actor)

    def close(self) -> None:
        """Stops the worker processes or kills the Ray actors, and shuts Ray down if this pool started it
        (a pool can be used again: it starts new ones)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._actors or self._ray_started or self._blobs is not None:
            import ray

            if ray.is_initialized():  # else whoever started it has shut it down, actors and all
                for actor in self._actors:
                    ray.kill(actor)
            self._actors = []
            self._blobs = None
            if self._ray_started:
                ray.shutdown()
                self._ray_started = False

    def __enter__(self) -> RolloutPool:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
