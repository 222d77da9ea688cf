"""CVAE loss: weighted binary cross-entropy (table 3.1, "60/40") plus the KL divergence (eq. 3.20).

Weighting: the thesis (3.5.1) penalises a missed obstacle (a false negative, Type II) more than a phantom one,
so voxels whose target is occupied weigh 0.6 and free voxels 0.4 in the cross-entropy.

Reduction (the scale of the numbers in table 3.2 suggests per-sample sums, as in the usual ELBO): both terms
are summed over a sample's voxels / latent dimensions and averaged over the batch, so ``reconstruction`` and
``kl`` are per-sample figures. ``beta`` multiplies the KL term (1.0 = the plain VAE of the thesis, the
default).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

OCCUPIED_WEIGHT = 0.6
FREE_WEIGHT = 0.4


class CvaeLoss(NamedTuple):
    """The loss terms of one batch, each a scalar tensor, per sample (batch mean).

    Attributes:
        total: ``reconstruction + beta * kl`` (what is minimised).
        reconstruction: weighted binary cross-entropy, summed over voxels.
        kl: KL(q(z|x) || N(0, I)), summed over latent dimensions.
    """

    total: torch.Tensor
    reconstruction: torch.Tensor
    kl: torch.Tensor


def weighted_bce_with_logits(
    logits: torch.Tensor,
    target: torch.Tensor,
    occupied_weight: float = OCCUPIED_WEIGHT,
    free_weight: float = FREE_WEIGHT,
    voxel_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-sample weighted binary cross-entropy from logits.

    Args:
        logits: (N, ...) decoder logits.
        target: (N, ...) occupancy in {0, 1} (any dtype).
        occupied_weight: weight of voxels whose target is 1.
        free_weight: weight of voxels whose target is 0.
        voxel_weight: optional per-voxel factor broadcast against ``logits`` (e.g. (Z, Y, X) near weights,
            ``training.cvae.targets.near_weights``).

    Returns:
        (N,) the weighted sum over each sample's voxels.
    """
    t = target.to(logits.dtype)
    # From logits, not probabilities: log(sigmoid) saturates to -inf in float32 for confident wrong voxels.
    per_voxel = F.binary_cross_entropy_with_logits(logits, t, reduction="none")
    weights = free_weight + (occupied_weight - free_weight) * t
    if voxel_weight is not None:
        weights = weights * voxel_weight.to(device=logits.device, dtype=logits.dtype)
    return (weights * per_voxel).flatten(1).sum(dim=1)


def kl_divergence(mean: torch.Tensor, log_var: torch.Tensor) -> torch.Tensor:
    """Per-sample KL(N(mean, exp(log_var)) || N(0, I)), (N,)."""
    return -0.5 * torch.sum(1.0 + log_var - mean.pow(2) - log_var.exp(), dim=1)


def cvae_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    mean: torch.Tensor,
    log_var: torch.Tensor,
    beta: float = 1.0,
    occupied_weight: float = OCCUPIED_WEIGHT,
    free_weight: float = FREE_WEIGHT,
    voxel_weight: torch.Tensor | None = None,
) -> CvaeLoss:
    """The full CVAE loss of a batch.

    Args:
        logits: (N, C, Z, Y, X) decoder logits (C output heads, summed).
        target: (N, C, Z, Y, X) targets in {0, 1} (``training.cvae.targets.training_targets``).
        mean: (N, latent) posterior mean.
        log_var: (N, latent) posterior log-variance.
        beta: KL weight.
        occupied_weight: BCE weight of occupied voxels.
        free_weight: BCE weight of free voxels.
        voxel_weight: optional per-voxel factor (see :func:`weighted_bce_with_logits`).

    Returns:
        The batch-mean loss terms.
    """
    recon = weighted_bce_with_logits(logits, target, occupied_weight, free_weight, voxel_weight).mean()
    kl = kl_divergence(mean, log_var).mean()
    return CvaeLoss(recon + beta * kl, recon, kl)
