"""The 3-D convolutional variational autoencoder (CVAE) of thesis section 3.5 and table 3.2.

Input: a binarised occupancy grid, shape (N, 1, Z, Y, X) = (N, 1, 16, 64, 64), axes (z, y, x) as in
``onboard.perception.occupancy.GRID_AXES`` and the model contract. 1 = occupied or unknown, 0 = free.

Encoder (table 3.1: kernel 3, stride 2, "same" padding, ReLU inside):
``Conv3d(k3, s2) + ReLU`` per entry of ``conv_filters`` -> [``MaxPool3d(2)`` if ``max_pool``] -> flatten ->
``Linear + ReLU`` per entry of ``dense`` -> two linear heads, mean and log-variance of z.

Decoder (the mirror image; sigmoid output): ``Linear + ReLU`` per entry of ``reversed(dense)`` and one more
to the flattened feature size -> reshape -> [nearest ``Upsample`` if ``max_pool``] -> ``ConvTranspose3d(k3,
s2) + ReLU`` per entry of ``reversed(conv_filters)`` -> ``ConvTranspose3d(k3, s1)`` to one channel -> sigmoid.

Parameter count of the default (thesis architecture #4): 867 333, equal to the thesis's figure. The decoder's
transposed convolutions are the Keras-VAE-example layout: the first one keeps the deepest width (64 -> 64),
the next ones step down (64 -> 32 -> 16 -> 8), and a final stride-1 transposed convolution maps 8 -> 1
channel. A "strict" mirror without the 64 -> 64 layer and with a stride-2 8 -> 1 output layer has 756 677
parameters; the difference, 110 656 = 64 * 64 * 27 + 64, is exactly that one layer, which is how the
thesis's count identifies the layout. See :func:`expected_parameter_count` for the layer-by-layer formula
and ``THESIS_PARAMETER_COUNTS`` for which table-3.2 rows it reproduces.

Max pooling (table 3.2 "Maxpooling Y"): one ``MaxPool3d(2)`` after the last convolution (and a parameter-free
nearest-neighbour upsampling at the mirrored place in the decoder). With this reading the formula reproduces
rows 2, 3, 7 and 8 exactly (their flattened feature map is 64 x 1 x 4 x 4 = 1024); pooling after every
convolution would shrink the 16-voxel z axis to nothing.

"Same" padding: PyTorch's ``padding=1`` with stride 2 gives the Keras "same" output size ceil(n / 2) but pads
symmetrically where Keras pads one voxel at the end only; the parameter count and shapes are identical, the
learned filters are not interchangeable with a Keras model's (there is none to import).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, replace
from typing import Any, NamedTuple

import torch
from torch import nn

from training.cvae.folded import FoldedDecoder, FoldedEncoder, folded_flat_size

GRID_SHAPE: tuple[int, int, int] = (16, 64, 64)
KERNEL_SIZE = 3
ARCHITECTURE_KINDS = ("conv3d", "folded2d")


@dataclass(frozen=True)
class CvaeConfig:
    """Architecture of one CVAE.

    Attributes:
        name: preset name ("arch1".."arch12") or "custom".
        conv_filters: filters of each encoder convolution (stride 2 each).
        dense: widths of the encoder's dense layers after flattening (the decoder uses them reversed).
        latent_size: dimension of z.
        max_pool: one 2x2x2 max pooling after the last convolution (table 3.2 "Maxpooling").
        grid_shape: input grid (z, y, x).
        kernel_size: convolution kernel edge (table 3.1: 3).
        kind: "conv3d" (the thesis family of this module) or "folded2d" (``training.cvae.folded``: height
            slices as channels, 2-D convolutions, a voxel-shuffle head).
        subvoxel: folded2d only: the head predicts r x r voxel blocks at 1/r of the horizontal resolution.
        outputs: decoder output channels: 1 (raw occupancy) or 2 (raw, then inflated occupancy,
            ``training.cvae.targets``). conv3d supports 1 only.
    """

    name: str = "arch4"
    conv_filters: tuple[int, ...] = (8, 16, 32, 64)
    dense: tuple[int, ...] = (256, 128)
    latent_size: int = 50
    max_pool: bool = False
    grid_shape: tuple[int, int, int] = GRID_SHAPE
    kernel_size: int = KERNEL_SIZE
    kind: str = "conv3d"
    subvoxel: int = 1
    outputs: int = 1

    def __post_init__(self) -> None:
        """Validates sizes so that a bad config fails here, not deep inside a forward pass."""
        if not self.conv_filters or any(f <= 0 for f in self.conv_filters):
            raise ValueError(f"conv_filters must be non-empty and positive, got {self.conv_filters}")
        if any(d <= 0 for d in self.dense):
            raise ValueError(f"dense widths must be positive, got {self.dense}")
        if self.latent_size <= 0:
            raise ValueError(f"latent_size must be positive, got {self.latent_size}")
        if len(self.grid_shape) != 3 or any(n <= 0 for n in self.grid_shape):
            raise ValueError(f"grid_shape must be 3 positive sizes, got {self.grid_shape}")
        if self.kernel_size % 2 != 1:
            raise ValueError(f"kernel_size must be odd (for 'same' padding), got {self.kernel_size}")
        if self.kind not in ARCHITECTURE_KINDS:
            raise ValueError(f"kind must be one of {ARCHITECTURE_KINDS}, got {self.kind!r}")
        if self.outputs not in (1, 2) or (self.kind == "conv3d" and self.outputs != 1):
            raise ValueError(f"outputs must be 1 (or 2 for folded2d), got {self.outputs} for {self.kind}")
        if self.subvoxel < 1 or (self.kind == "conv3d" and self.subvoxel != 1):
            raise ValueError(f"subvoxel must be >= 1 (1 for conv3d), got {self.subvoxel} for {self.kind}")
        if self.kind == "folded2d" and self.max_pool:
            raise ValueError("max_pool is a conv3d option; folded2d has none")

    @staticmethod
    def preset(name: str) -> CvaeConfig:
        """Returns a named table-3.2 architecture.

        Raises:
            KeyError: unknown name (the message lists the known ones).
        """
        try:
            return PRESETS[name]
        except KeyError:
            raise KeyError(f"unknown CVAE preset {name!r}; known: {', '.join(PRESETS)}") from None

    def __str__(self) -> str:
        """The name (a preset's key): what ``--arch`` takes and ``--help`` shows as its default."""
        return self.name

    def to_dict(self) -> dict[str, Any]:
        """Returns a JSON-ready dictionary (stored in checkpoints and the ONNX contract)."""
        d = asdict(self)
        d["conv_filters"] = list(self.conv_filters)
        d["dense"] = list(self.dense)
        d["grid_shape"] = list(self.grid_shape)
        return d

    @staticmethod
    def from_dict(data: dict[str, Any]) -> CvaeConfig:
        """Inverse of :meth:`to_dict`."""
        return CvaeConfig(
            name=str(data["name"]),
            conv_filters=tuple(int(v) for v in data["conv_filters"]),
            dense=tuple(int(v) for v in data["dense"]),
            latent_size=int(data["latent_size"]),
            max_pool=bool(data["max_pool"]),
            grid_shape=(int(data["grid_shape"][0]), int(data["grid_shape"][1]), int(data["grid_shape"][2])),
            kernel_size=int(data["kernel_size"]),
            # Absent in contracts and checkpoints written before the folded family existed.
            kind=str(data.get("kind", "conv3d")),
            subvoxel=int(data.get("subvoxel", 1)),
            outputs=int(data.get("outputs", 1)),
        )

    def with_grid(self, grid_shape: tuple[int, int, int]) -> CvaeConfig:
        """Returns a copy for another grid shape (tests use small grids)."""
        return replace(self, grid_shape=grid_shape)


def _arch(
    n: int, conv: tuple[int, ...], dense: tuple[int, int], latent: int, max_pool: bool
) -> tuple[str, CvaeConfig]:
    name = f"arch{n}"
    return name, CvaeConfig(name=name, conv_filters=conv, dense=dense, latent_size=latent, max_pool=max_pool)


# Table 3.2 as printed, except arch12: the table lists [512, 256] dense, which would make it identical to
# arch11 yet with a different parameter count; its count, 990 825, is exactly what [256, 256] gives, so that
# is what the preset uses.
PRESETS: dict[str, CvaeConfig] = dict(
    [
        _arch(1, (8, 16, 32), (512, 256), 50, True),
        _arch(2, (16, 32, 64), (512, 256), 50, True),
        _arch(3, (16, 32, 64), (512, 512), 50, True),
        _arch(4, (8, 16, 32, 64), (256, 128), 50, False),
        _arch(5, (8, 16, 32, 64), (256, 256), 50, False),
        _arch(6, (8, 16, 32), (512, 256), 100, True),
        _arch(7, (16, 32, 64), (512, 256), 100, True),
        _arch(8, (16, 32, 64), (512, 512), 100, True),
        _arch(9, (32, 64, 128), (512, 512), 100, True),
        _arch(10, (16, 32, 64), (512, 256), 100, False),
        _arch(11, (8, 16, 32, 64), (512, 256), 100, False),
        _arch(12, (8, 16, 32, 64), (256, 256), 100, False),
    ]
)
# The folded family (training/cvae/folded.py): not in the thesis. "fold2d" predicts raw occupancy only (the
# thesis's target), "fold2d_collision" also the inflated occupancy of training/cvae/targets.py.
PRESETS["fold2d"] = CvaeConfig(
    name="fold2d", conv_filters=(32, 64, 128, 128), dense=(256,), latent_size=50, kind="folded2d", subvoxel=2
)
PRESETS["fold2d_collision"] = replace(PRESETS["fold2d"], name="fold2d_collision", outputs=2)
PRESETS["fold2d_collision_z100"] = replace(
    PRESETS["fold2d_collision"], name="fold2d_collision_z100", latent_size=100
)

# "Total number of parameters" of table 3.2. The formula of this module reproduces arch2, 3, 4, 7, 8, 11 and
# 12 exactly. For arch1, 5, 6, 9 and 10 no flattened size, pooling placement or dense/latent combination in
# this family of layouts gives the printed figure (checked by exhaustive search over the plausible options),
# so those rows are taken to be transcription or bookkeeping slips in the table; the presets follow the
# printed layer structure and their counts differ.
THESIS_PARAMETER_COUNTS: dict[str, int] = {
    "arch1": 1180037,
    "arch2": 1601701,
    "arch3": 1902757,
    "arch4": 867333,
    "arch5": 952055,
    "arch6": 1218537,
    "arch7": 1640201,
    "arch8": 1979657,
    "arch9": 3030345,
    "arch10": 4447208,
    "arch11": 1646697,
    "arch12": 990825,
}


def encoder_spatial_shapes(config: CvaeConfig) -> list[tuple[int, int, int]]:
    """Spatial (z, y, x) sizes: the input, after each stride-2 convolution, and after pooling if any.

    A "same" stride-2 convolution maps n to ceil(n / 2); pooling (ceil mode) does the same.
    """
    shapes = [config.grid_shape]
    for _ in config.conv_filters:
        z, y, x = shapes[-1]
        shapes.append((math.ceil(z / 2), math.ceil(y / 2), math.ceil(x / 2)))
    if config.max_pool:
        z, y, x = shapes[-1]
        shapes.append((math.ceil(z / 2), math.ceil(y / 2), math.ceil(x / 2)))
    return shapes


def flat_size(config: CvaeConfig) -> int:
    """Length of the flattened encoder feature map (channels x z x y x)."""
    z, y, x = encoder_spatial_shapes(config)[-1]
    return config.conv_filters[-1] * z * y * x


def expected_parameter_count(config: CvaeConfig) -> int:
    """Counts the trainable parameters layer by layer, independently of the module code.

    Conv / transposed conv with cin -> cout channels: ``cin * cout * k^3 + cout``; dense a -> b: ``a * b + b``.

    Args:
        config: the architecture.

    Returns:
        The total over encoder and decoder.
    """
    if config.kind == "folded2d":
        return _folded_parameter_count(config)
    k3 = config.kernel_size**3
    total = 0
    cin = 1
    for f in config.conv_filters:  # encoder convolutions
        total += cin * f * k3 + f
        cin = f
    widths = [flat_size(config), *config.dense]
    for a, b in itertools.pairwise(widths):  # encoder dense layers
        total += a * b + b
    total += 2 * (widths[-1] * config.latent_size + config.latent_size)  # mean and log-variance heads
    dec = [config.latent_size, *reversed(config.dense), flat_size(config)]
    for a, b in itertools.pairwise(dec):  # decoder dense layers
        total += a * b + b
    cin = config.conv_filters[-1]
    for f in reversed(config.conv_filters):  # decoder stride-2 transposed convolutions
        total += cin * f * k3 + f
        cin = f
    total += cin * 1 * k3 + 1  # stride-1 output layer
    return total


def _folded_parameter_count(config: CvaeConfig) -> int:
    """The folded family's count: 2-D convolutions ``cin * cout * k^2 + cout``, 4 x 4 transposed ones."""
    k2 = config.kernel_size**2
    flat = folded_flat_size(config)
    total = 0
    cin = config.grid_shape[0]
    for f in config.conv_filters:
        total += cin * f * k2 + f
        cin = f
    widths = [flat, *config.dense]
    for a, b in itertools.pairwise(widths):
        total += a * b + b
    total += 2 * (widths[-1] * config.latent_size + config.latent_size)
    dec = [config.latent_size, *reversed(config.dense), flat]
    for a, b in itertools.pairwise(dec):
        total += a * b + b
    # Upsampling stages: from the deepest size to 1/subvoxel of the grid, doubling each time.
    stages = len(config.conv_filters) - int(math.log2(config.subvoxel))
    cin = config.conv_filters[-1]
    for f in list(reversed(config.conv_filters[:-1]))[:stages]:
        total += cin * f * 16 + f
        cin = f
    head = config.outputs * config.grid_shape[0] * config.subvoxel**2
    return total + cin * head + head  # the 1 x 1 head


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters of a module."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


class Encoder(nn.Module):
    """Occupancy grid -> (mean, log-variance) of q(z | x).

    Args:
        config: the architecture.
    """

    def __init__(self, config: CvaeConfig) -> None:
        super().__init__()
        self.config = config
        pad = config.kernel_size // 2
        layers: list[nn.Module] = []
        cin = 1
        for f in config.conv_filters:
            layers += [nn.Conv3d(cin, f, config.kernel_size, stride=2, padding=pad), nn.ReLU()]
            cin = f
        if config.max_pool:
            layers.append(nn.MaxPool3d(2, ceil_mode=True))
        layers.append(nn.Flatten())
        width = flat_size(config)
        for d in config.dense:
            layers += [nn.Linear(width, d), nn.ReLU()]
            width = d
        self.features = nn.Sequential(*layers)
        self.mean = nn.Linear(width, config.latent_size)
        self.log_var = nn.Linear(width, config.latent_size)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Encodes a batch.

        Args:
            x: (N, 1, Z, Y, X) occupancy; any dtype (uint8 is converted to float32 here).

        Returns:
            (mean, log_var), each (N, latent_size).
        """
        if not torch.is_floating_point(x):
            x = x.to(torch.float32)
        h = self.features(x)
        return self.mean(h), self.log_var(h)


class Decoder(nn.Module):
    """z -> occupancy logits / probabilities.

    Args:
        config: the architecture.
    """

    def __init__(self, config: CvaeConfig) -> None:
        super().__init__()
        self.config = config
        shapes = encoder_spatial_shapes(config)
        self._feature_shape = (config.conv_filters[-1], *shapes[-1])
        dense: list[nn.Module] = []
        width = config.latent_size
        for d in (*reversed(config.dense), flat_size(config)):
            dense += [nn.Linear(width, d), nn.ReLU()]
            width = d
        self.dense = nn.Sequential(*dense)
        pad = config.kernel_size // 2
        layers: list[nn.Module] = []
        conv_shapes = shapes[: len(config.conv_filters) + 1]  # without the pooled shape
        if config.max_pool:
            layers.append(nn.Upsample(size=conv_shapes[-1], mode="nearest"))
        cin = config.conv_filters[-1]
        for i, f in enumerate(reversed(config.conv_filters)):
            n_in = conv_shapes[-1 - i]
            n_out = conv_shapes[-2 - i]
            # A stride-2 transposed conv gives 2n - 1 + output_padding; choose it per axis to land exactly on
            # the encoder's size at this depth (so odd grid sizes work too).
            pz, py, px = (o - (2 * n - 1) for o, n in zip(n_out, n_in, strict=True))
            out_pad = (pz, py, px)
            if any(p not in (0, 1) for p in out_pad):
                raise ValueError(f"cannot mirror {n_out} <- {n_in} with a stride-2 transposed convolution")
            layers += [
                nn.ConvTranspose3d(cin, f, config.kernel_size, stride=2, padding=pad, output_padding=out_pad),
                nn.ReLU(),
            ]
            cin = f
        layers.append(nn.ConvTranspose3d(cin, 1, config.kernel_size, stride=1, padding=pad))
        self.deconv = nn.Sequential(*layers)

    def logits(self, z: torch.Tensor) -> torch.Tensor:
        """Pre-sigmoid output, (N, 1, Z, Y, X): the loss uses it for numerical stability."""
        h = self.dense(z)
        return self.deconv(h.view(h.shape[0], *self._feature_shape))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Decodes z to occupancy probabilities in [0, 1], (N, 1, Z, Y, X)."""
        return torch.sigmoid(self.logits(z))


class CvaeOutput(NamedTuple):
    """What a training forward pass returns.

    Attributes:
        logits: (N, 1, Z, Y, X) decoder logits.
        mean: (N, latent) posterior mean.
        log_var: (N, latent) posterior log-variance.
        z: (N, latent) the latent fed to the decoder (sampled, or the mean).
    """

    logits: torch.Tensor
    mean: torch.Tensor
    log_var: torch.Tensor
    z: torch.Tensor


class Cvae(nn.Module):
    """Encoder + reparameterised sampling + decoder.

    Args:
        config: the architecture (default: thesis architecture #4); ``config.kind`` picks the family.
    """

    encoder: Encoder | FoldedEncoder
    decoder: Decoder | FoldedDecoder

    def __init__(self, config: CvaeConfig | None = None) -> None:
        super().__init__()
        self.config = config or CvaeConfig()
        if self.config.kind == "folded2d":
            self.encoder = FoldedEncoder(self.config)
            self.decoder = FoldedDecoder(self.config)
        else:
            self.encoder = Encoder(self.config)
            self.decoder = Decoder(self.config)

    def forward(
        self, x: torch.Tensor, sample: bool = True, generator: torch.Generator | None = None
    ) -> CvaeOutput:
        """Runs the autoencoder.

        Args:
            x: (N, 1, Z, Y, X) occupancy.
            sample: draw z = mean + eps * sigma (training); False uses the mean (inference, thesis 3.5.1
                step 3: no noise, so a constant input gives a constant output).
            generator: the random generator of eps (determinism and exact resume).

        Returns:
            The :class:`CvaeOutput`.
        """
        mean, log_var = self.encoder(x)
        if sample:
            eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
            z = mean + eps * torch.exp(0.5 * log_var)
        else:
            z = mean
        return CvaeOutput(self.decoder.logits(z), mean, log_var, z)

    @torch.no_grad()
    def reconstruct(self, x: torch.Tensor) -> torch.Tensor:
        """Deterministic reconstruction probabilities (decoder of the mean), (N, outputs, Z, Y, X)."""
        mean, _ = self.encoder(x)
        return self.decoder(mean)
