"""The CPU-cheap CVAE: height folded into channels, 2-D convolutions, a sub-voxel ("voxel shuffle") output head.

Why: thesis architecture #4 spends two thirds of its training FLOPs in two full-resolution 3-D transposed
convolutions with 8 and 16 channels, which oneDNN runs far below peak on a CPU (``training/cvae/train.py``).
This family never runs a multi-channel layer at the full 16 x 64 x 64 resolution:

Encoder: the (N, 1, Z, Y, X) grid is viewed as an (N, Z, Y, X) image, the Z = 16 height slices as input
channels (the occupancy VAE of OccWorld does the same), then ``Conv2d(k3, s2) + ReLU`` per entry of
``conv_filters`` -> flatten -> ``Linear + ReLU`` per entry of ``dense`` -> mean and log-variance heads.

Decoder: ``Linear + ReLU`` per entry of ``reversed(dense)`` and one more to the flattened feature size ->
reshape -> ``ConvTranspose2d(k4, s2, p1) + ReLU`` (exactly doubles the size) until 1/r of the grid's
horizontal size -> a 1 x 1 ``Conv2d`` to ``outputs * Z * r * r`` channels at 1/r of the horizontal resolution ->
:func:`voxel_shuffle` with factors (1, r, r) -> (N, outputs, Z, Y, X) logits. Each output channel of the
head is one voxel of an r x r column block of one height slice, so the last layer is cheap and the
rearrangement is exact (no interpolation).

``outputs`` is 1 (raw occupancy, the thesis's target) or 2 (raw occupancy and the occupancy inflated by the
airframe's radius plus a margin, ``training.cvae.targets``): the raw head keeps the thesis comparison
honest, the inflated one is what collision avoidance needs.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import nn

if TYPE_CHECKING:  # pragma: no cover - typing only
    from training.cvae.model import CvaeConfig


def voxel_shuffle(x: torch.Tensor, factors: tuple[int, int, int]) -> torch.Tensor:
    """Rearranges sub-voxel channels into voxels: (N, C * rz * ry * rx, D, H, W) -> (N, C, D*rz, H*ry, W*rx).

    The 3-D counterpart of ``torch.nn.functional.pixel_shuffle`` (channel index ``c * rz*ry*rx + (i * ry +
    j) * rx + k`` lands on voxel (d * rz + i, h * ry + j, w * rx + k) of channel c), the rearrangement
    MONAI's ``pixelshuffle(spatial_dims=3)`` performs.

    Args:
        x: (N, C * rz * ry * rx, D, H, W).
        factors: (rz, ry, rx), each >= 1.

    Returns:
        (N, C, D * rz, H * ry, W * rx).
    """
    rz, ry, rx = factors
    n, c_in, d, h, w = x.shape
    r = rz * ry * rx
    if not torch.jit.is_tracing() and c_in % r:  # a traced export has fixed, checked shapes
        raise ValueError(f"{c_in} channels are not divisible by the shuffle volume {r}")
    c = c_in // r
    y = x.reshape(n, c, rz, ry, rx, d, h, w).permute(0, 1, 5, 2, 6, 3, 7, 4)
    return y.reshape(n, c, d * rz, h * ry, w * rx)


def voxel_unshuffle(x: torch.Tensor, factors: tuple[int, int, int]) -> torch.Tensor:
    """The exact inverse of :func:`voxel_shuffle`: (N, C, D*rz, H*ry, W*rx) -> (N, C * rz*ry*rx, D, H, W)."""
    rz, ry, rx = factors
    n, c, dz, hy, wx = x.shape
    if dz % rz or hy % ry or wx % rx:
        raise ValueError(f"spatial shape {(dz, hy, wx)} is not divisible by {factors}")
    d, h, w = dz // rz, hy // ry, wx // rx
    y = x.reshape(n, c, d, rz, h, ry, w, rx).permute(0, 1, 3, 5, 7, 2, 4, 6)
    return y.reshape(n, c * rz * ry * rx, d, h, w)


def folded_spatial_sizes(config: CvaeConfig) -> list[tuple[int, int]]:
    """(Y, X) sizes: the input and after each stride-2 convolution (ceil(n / 2), "same" padding)."""
    sizes = [(config.grid_shape[1], config.grid_shape[2])]
    for _ in config.conv_filters:
        y, x = sizes[-1]
        sizes.append((math.ceil(y / 2), math.ceil(x / 2)))
    return sizes


def folded_flat_size(config: CvaeConfig) -> int:
    """Length of the flattened encoder feature map."""
    y, x = folded_spatial_sizes(config)[-1]
    return config.conv_filters[-1] * y * x


class FoldedEncoder(nn.Module):
    """Occupancy grid -> (mean, log-variance), height slices as channels.

    Args:
        config: the architecture (``kind == "folded2d"``).
    """

    def __init__(self, config: CvaeConfig) -> None:
        super().__init__()
        self.config = config
        k = config.kernel_size
        layers: list[nn.Module] = []
        cin = config.grid_shape[0]
        for f in config.conv_filters:
            layers += [nn.Conv2d(cin, f, k, stride=2, padding=k // 2), nn.ReLU()]
            cin = f
        layers.append(nn.Flatten())
        width = folded_flat_size(config)
        for d in config.dense:
            layers += [nn.Linear(width, d), nn.ReLU()]
            width = d
        self.features = nn.Sequential(*layers)
        self.mean = nn.Linear(width, config.latent_size)
        self.log_var = nn.Linear(width, config.latent_size)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Encodes a batch.

        Args:
            x: (N, 1, Z, Y, X) occupancy; any dtype (integers are converted to float32 here).

        Returns:
            (mean, log_var), each (N, latent_size).
        """
        if not torch.is_floating_point(x):
            x = x.to(torch.float32)
        h = self.features(x.flatten(1, 2))  # (N, 1, Z, Y, X) -> (N, Z, Y, X): slices become channels
        return self.mean(h), self.log_var(h)


class FoldedDecoder(nn.Module):
    """z -> occupancy logits (N, outputs, Z, Y, X) through 2-D layers and a voxel-shuffle head.

    Args:
        config: the architecture (``kind == "folded2d"``).
    """

    def __init__(self, config: CvaeConfig) -> None:
        super().__init__()
        self.config = config
        sizes = folded_spatial_sizes(config)
        self._feature_shape = (config.conv_filters[-1], *sizes[-1])
        dense: list[nn.Module] = []
        width = config.latent_size
        for d in (*reversed(config.dense), folded_flat_size(config)):
            dense += [nn.Linear(width, d), nn.ReLU()]
            width = d
        self.dense = nn.Sequential(*dense)
        r = config.subvoxel
        z = config.grid_shape[0]
        target_hw = (config.grid_shape[1] // r, config.grid_shape[2] // r)
        layers: list[nn.Module] = []
        cin = config.conv_filters[-1]
        hw = sizes[-1]
        # Upsample through the encoder's widths in reverse until the head's resolution (1/r of the grid).
        for f in reversed(config.conv_filters[:-1]):
            if hw[0] >= target_hw[0]:
                break
            layers += [nn.ConvTranspose2d(cin, f, 4, stride=2, padding=1), nn.ReLU()]
            cin = f
            hw = (hw[0] * 2, hw[1] * 2)
        if hw != target_hw:
            raise ValueError(
                f"folded2d: the decoder reaches {hw}, not {target_hw} = grid / subvoxel {r}; the grid "
                f"{config.grid_shape} needs sizes that halve exactly through {len(config.conv_filters)} stages"
            )
        # A 1 x 1 head: at the finest resolution a 3 x 3 kernel about doubled the training step (issue 17's
        # measurements, docs/results/perception_obstacle_recall.md); the 4 x 4 transposed convolutions
        # before it already mix neighbouring columns.
        layers.append(nn.Conv2d(cin, config.outputs * z * r * r, 1))
        self.deconv = nn.Sequential(*layers)
        self._factors = (1, r, r)
        self._z = z

    def logits(self, z: torch.Tensor) -> torch.Tensor:
        """Pre-sigmoid output, (N, outputs, Z, Y, X)."""
        h = self.dense(z)
        h = self.deconv(h.view(h.shape[0], *self._feature_shape))  # (N, outputs*Z*r*r, Y/r, X/r)
        n, c, hy, wx = h.shape
        out = voxel_shuffle(h.view(n, c // self._z, self._z, hy, wx), self._factors)
        # Constant sizes (from the config, not from traced shapes) so an exported graph has static shapes
        # apart from the batch, as the onboard contract check requires.
        return out.reshape(-1, self.config.outputs, *self.config.grid_shape)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Decodes z to occupancy probabilities in [0, 1], (N, outputs, Z, Y, X)."""
        return torch.sigmoid(self.logits(z))
