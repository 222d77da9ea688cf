"""The behaviour-cloning half of DAgger: the aggregated dataset D, its shards on disk, the BC loss and the fit.

`training.agent.dagger` runs the iterations (rollouts, aggregation, validation, checkpoints); this module holds
what it does with the labelled samples: the regression target ``clip(a_expert / a_max, -1, 1)``, one ``.npz``
shard per iteration (so D is never rewritten), the mean squared error of the student's tanh output, and the
minibatch Adam fit. Re-exported by ``training.agent.dagger``, where it was first defined.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch

from training.agent.model import AgentMLP
from training.agent.rollout import EpisodeRecord
from training.atomic import atomic_write


@dataclass
class Dataset:
    """The aggregated dataset D: observations and normalised expert labels."""

    observations: npt.NDArray[np.float32]
    labels: npt.NDArray[np.float32]

    @staticmethod
    def empty(obs_size: int) -> Dataset:
        """D = {} (algorithm 5, line 1)."""
        return Dataset(np.zeros((0, obs_size), np.float32), np.zeros((0, 3), np.float32))

    def __len__(self) -> int:
        return int(self.observations.shape[0])

    def extend(self, observations: npt.NDArray[np.float32], labels: npt.NDArray[np.float32]) -> None:
        """D <- D u D_i."""
        self.observations = np.concatenate([self.observations, observations.astype(np.float32)])
        self.labels = np.concatenate([self.labels, labels.astype(np.float32)])


def normalise_labels(accel_enu_m_s2: npt.ArrayLike, a_max_m_s2: float) -> npt.NDArray[np.float32]:
    """The regression target in the network's output space: clip(a / a_max, -1, 1)."""
    a = np.asarray(accel_enu_m_s2, dtype=np.float64).reshape(-1, 3)
    return np.clip(a / a_max_m_s2, -1.0, 1.0).astype(np.float32)


@contextlib.contextmanager
def _single_thread() -> Iterator[None]:
    """Runs torch on one thread: the MLP is tiny and, next to the simulator on 2 cores, intra-op threads
    make each step ~50x slower (measured: 1.7 ms vs 128 ms per Adam step)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def bc_loss(model: AgentMLP, observations: npt.ArrayLike, labels: npt.ArrayLike, batch: int = 8192) -> float:
    """Mean squared error of the model's tanh output against normalised labels (nan on no data)."""
    obs = torch.as_tensor(np.asarray(observations, dtype=np.float32))
    y = torch.as_tensor(np.asarray(labels, dtype=np.float32))
    if obs.shape[0] == 0:
        return math.nan
    model.eval()
    total = 0.0
    with torch.no_grad(), _single_thread():
        for i in range(0, obs.shape[0], batch):
            total += float(torch.sum((model(obs[i : i + batch]) - y[i : i + batch]) ** 2))
    return total / (obs.shape[0] * 3)


def train_epochs(
    model: AgentMLP,
    optimizer: torch.optim.Optimizer,
    data: Dataset,
    epochs: int,
    batch_size: int,
    generator: torch.Generator,
    latent_columns: int = 0,
    latent_noise_std: float = 0.0,
) -> None:
    """Fits the student to D (algorithm 5, line 8): minibatch Adam on the BC loss.

    Args:
        model: the student.
        optimizer: its optimiser.
        data: D.
        epochs: passes over D.
        batch_size: minibatch size.
        generator: shuffling and noise randomness.
        latent_columns: the first this many observation columns are latents (noise goes there only).
        latent_noise_std: Gaussian noise on those columns per minibatch (0: none).
    """
    obs = torch.as_tensor(data.observations)
    y = torch.as_tensor(data.labels)
    n = obs.shape[0]
    if n == 0:
        return
    model.train()
    with _single_thread():
        for _ in range(epochs):
            order = torch.randperm(n, generator=generator)
            for i in range(0, n, batch_size):
                idx = order[i : i + batch_size]
                x = obs[idx]
                if latent_noise_std > 0.0 and latent_columns > 0:
                    x = x.clone()
                    noise = torch.randn(x.shape[0], latent_columns, generator=generator)
                    x[:, :latent_columns] += latent_noise_std * noise
                optimizer.zero_grad(set_to_none=True)
                loss = torch.mean((model(x) - y[idx]) ** 2)
                loss.backward()
                optimizer.step()
    model.eval()


def save_shard(path: Path, records: Sequence[EpisodeRecord], a_max_m_s2: float, obs_size: int) -> int:
    """Writes one iteration's labelled samples (D_i) atomically; returns the sample count."""
    obs = [r.observations for r in records]
    labels = [normalise_labels(r.labels_accel_enu_m_s2, a_max_m_s2) for r in records]
    episode = [np.full(len(r.observations), k, np.int32) for k, r in enumerate(records)]
    arrays = {
        "observations": np.concatenate(obs) if obs else np.zeros((0, obs_size), np.float32),
        "labels": np.concatenate(labels) if labels else np.zeros((0, 3), np.float32),
        "expert_executed": np.concatenate([r.expert_executed for r in records])
        if records
        else np.zeros(0, bool),
        "episode": np.concatenate(episode) if episode else np.zeros(0, np.int32),
    }
    atomic_write(path, lambda h: np.savez(h, **arrays))  # type: ignore[arg-type]
    return int(arrays["observations"].shape[0])


def load_shard(path: Path) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Reads a shard's (observations, normalised labels)."""
    with np.load(path) as z:
        return z["observations"].astype(np.float32), z["labels"].astype(np.float32)
