"""The thesis 4.5.4 rule that tells encoder-caused collisions from agent-caused ones.

For the last 5 scans before a collision, the 10 x 10 x 3 voxel neighbourhood around the vehicle (2 m square,
+-0.3 m) of the binarised TSDF the encoder saw is compared with the same neighbourhood of the decoder's
reconstruction of the encoder's latent, voxel by voxel, with XNOR (1 where both agree: both occupied or both
free). The mean agreement over the 5 x 300 voxels is the *similarity*. Below 85 % the obstacle was not
represented well enough in the latent: an encoder-caused collision. At or above it the agent had what it
needed: an agent-caused collision.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from onboard.policy import DecoderSession
from training.agent.rollout import NEIGHBOURHOOD_XYZ, ScanWindow, cut_window

SIMILARITY_THRESHOLD = 0.85
"""Thesis 4.5.4: above 90 % the neighbourhood was captured well, under 80 % often missed; cut at 85 %."""
DECODED_OCCUPIED_P = 0.5
"""The decoder outputs occupancy probabilities; >= 0.5 is occupied."""

AGENT_COLLISION = "agent_collision"
ENCODER_COLLISION = "encoder_collision"


def xnor_similarity(inputs: Sequence[npt.ArrayLike], decoded: Sequence[npt.ArrayLike]) -> float:
    """Mean XNOR agreement of binarised input and decoded neighbourhoods over several steps.

    Args:
        inputs: per step, the binarised input neighbourhood (0/1, any shape).
        decoded: per step, the decoded neighbourhood, binarised (0/1) or probabilities (>= 0.5 occupied).

    Returns:
        Agreement in [0, 1]; nan when no steps are given.

    Raises:
        ValueError: different step counts or shapes.
    """
    if len(inputs) != len(decoded):
        raise ValueError(f"{len(inputs)} input steps but {len(decoded)} decoded steps")
    if not inputs:
        return float("nan")
    agree = 0
    total = 0
    for a, b in zip(inputs, decoded, strict=True):
        x = np.asarray(a) >= DECODED_OCCUPIED_P
        y = np.asarray(b) >= DECODED_OCCUPIED_P
        if x.shape != y.shape:
            raise ValueError(f"input neighbourhood {x.shape} != decoded {y.shape}")
        agree += int(np.count_nonzero(~(x ^ y)))
        total += x.size
    return agree / total


def classify_collision(similarity: float, threshold: float = SIMILARITY_THRESHOLD) -> str:
    """Encoder-caused below the threshold, agent-caused at or above it.

    A collision with no scan at all to judge (nan) is put on the encoder: nothing was represented.
    """
    if not similarity >= threshold:
        return ENCODER_COLLISION
    return AGENT_COLLISION


def window_similarity(
    windows: Sequence[ScanWindow],
    decoder: DecoderSession,
    size_xyz: tuple[int, int, int] = NEIGHBOURHOOD_XYZ,
) -> float:
    """Decodes each window's latent and returns the XNOR similarity of the neighbourhoods (thesis 4.5.4)."""
    inputs = []
    decoded = []
    for w in windows:
        grid = decoder.decode(w.latent)
        inputs.append(w.occupancy)
        decoded.append(cut_window(grid, w.index_zyx, size_xyz, fill=1.0))
    return xnor_similarity(inputs, decoded)
