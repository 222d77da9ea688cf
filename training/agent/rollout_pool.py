"""Episodes flown side by side in worker processes: DAgger's rollouts and validation, the evaluation harness.

An episode is a pure function of its :class:`~training.agent.rollout.EpisodeSpec` and of the models (the
simulator is reset from the spec's seeds, the TSDF and the ONNX sessions run on one thread each), so the
records do not depend on which process flew them or in what order: ``RolloutPool(workers=N).fly(...)``
returns what ``workers=1`` (the in-process engine) returns, in the order of the specs.

Workers are started with "spawn" (the caller may hold onnxruntime sessions and torch thread pools, which a
fork would copy mid-state), once per pool; each builds one :class:`RolloutEngine` and opens the models it
is asked to fly, keeping the set it flew last (DAgger exports a new student each iteration, under a new name).
"""

from __future__ import annotations

import multiprocessing
import os
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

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

    def load(self) -> Policy:
        """Opens and cross-checks the models (``onboard.policy.load_models``)."""
        return load_models(self.encoder, self.agent, self.decoder)


class _Flyer:
    """One process's engine and the last model set it opened."""

    def __init__(self, rollout: RolloutConfig) -> None:
        self.engine = RolloutEngine(rollout)
        self._models: tuple[ModelFiles, Policy] | None = None

    def policy(self, models: ModelFiles) -> Policy:
        if self._models is None or self._models[0] != models:
            self._models = (models, models.load())
        return self._models[1]

    def fly(
        self, models: ModelFiles, spec: EpisodeSpec, beta: float, expert_alongside: bool
    ) -> EpisodeRecord:
        policy = self.policy(models)
        if beta == 0.0 and not expert_alongside:
            return self.engine.fly_student(policy, spec)
        return self.engine.fly(policy, spec, beta)


_WORKER: dict[str, _Flyer] = {}


def _start_worker(rollout: RolloutConfig) -> None:
    _WORKER["flyer"] = _Flyer(rollout)


def _fly_in_worker(
    models: ModelFiles, spec: EpisodeSpec, beta: float, expert_alongside: bool
) -> EpisodeRecord:
    return _WORKER["flyer"].fly(models, spec, beta, expert_alongside)


class RolloutPool:
    """Flies episodes with one rollout configuration, in this process or in ``workers`` processes.

    Args:
        rollout: the episode rules.
        workers: processes; 1 flies in this process (no pool is started).

    Raises:
        ValueError: workers below 1.
    """

    def __init__(self, rollout: RolloutConfig, workers: int = 1) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.rollout = rollout
        self.workers = workers
        self._local: _Flyer | None = None
        self._pool: ProcessPoolExecutor | None = None

    def fly(
        self, models: ModelFiles, specs: Sequence[EpisodeSpec], beta: float, expert_alongside: bool = True
    ) -> list[EpisodeRecord]:
        """Flies every spec; the records in the order of ``specs`` (see :meth:`fly_each`)."""
        return list(self.fly_each(models, specs, beta, expert_alongside))

    def fly_each(
        self, models: ModelFiles, specs: Sequence[EpisodeSpec], beta: float, expert_alongside: bool = True
    ) -> Iterator[EpisodeRecord]:
        """Flies every spec, yielding each record as soon as it and those before it are done.

        Args:
            models: the model files.
            specs: the episodes.
            beta: probability that a tick executes the expert's action (0: the student flies).
            expert_alongside: with beta 0, still run the expert beside the student (its labels and timing);
                False flies the student alone (``RolloutEngine.fly_student``).

        Raises:
            Whatever an episode raised; the episodes not yet started are cancelled first.
        """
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
                initargs=(self.rollout,),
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

    def close(self) -> None:
        """Stops the worker processes (a pool can be used again: it starts new ones)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> RolloutPool:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
