"""What the vehicle "sees": the latent from DEBUG_FLOAT_ARRAY decoded with decoder.onnx, as a top view.

The decoder maps z (1, latent_size) to the occupancy probability (1, 1, Z, Y, X) of the vehicle-centred,
world-axis-aligned grid (axes z, y, x; ENU; DESIGN.md). The vehicle sits in the central voxels (index n // 2 on
each axis), so the slab at the vehicle's height is ``Z // 2`` and north is +y.

The decoder contract is read here from the ONNX metadata (key ``latentpilot.contract``, JSON) with onnxruntime,
not through ``onboard.contract``: the ground station needs only pymavlink and onnxruntime (DESIGN.md), and it
uses only a few fields (role, grid shape and axes, voxel size, latent size), checked against the graph's
inputs and outputs. Full contract validation is the onboard runtime's and the training exporter's job.

Renderings: :func:`render_text` (plain unicode shades, any terminal or log), :func:`render_rich` (colour
half-blocks, for the live view; rich is imported lazily) and :func:`png_bytes` (a greyscale PNG written with
zlib, so this module does not need matplotlib).
"""

from __future__ import annotations

import json
import math
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

CONTRACT_KEY = "latentpilot.contract"
# Characters from empty to full: plain text for logs and non-colour terminals.
_SHADES = " .:-=+*#%@"


class DecoderError(RuntimeError):
    """The decoder file is missing, has no usable contract, or does not run."""


@dataclass(frozen=True, slots=True)
class DecoderInfo:
    """The parts of the decoder contract the ground station uses.

    Attributes:
        grid_shape: (Z, Y, X) voxels.
        voxel_size_m: voxel edge, m.
        latent_size: length of z.
        code_revision: where the model came from (shown to the operator).
    """

    grid_shape: tuple[int, int, int]
    voxel_size_m: float
    latent_size: int
    code_revision: str = "unknown"

    @property
    def extent_m(self) -> tuple[float, float]:
        """(x, y) extent of the grid, m."""
        return self.grid_shape[2] * self.voxel_size_m, self.grid_shape[1] * self.voxel_size_m


def parse_decoder_contract(metadata: dict[str, str], source: str) -> DecoderInfo:
    """Reads the decoder contract from ONNX ``metadata_props``.

    Args:
        metadata: onnxruntime's ``custom_metadata_map``.
        source: the file, for messages.

    Returns:
        The fields the ground station needs.

    Raises:
        DecoderError: the entry is missing, not JSON, not a decoder's, or inconsistent.
    """
    raw = metadata.get(CONTRACT_KEY)
    if raw is None:
        raise DecoderError(f"{source}: no '{CONTRACT_KEY}' metadata entry; not a latentpilot model")
    try:
        c = json.loads(raw)
        role = c["role"]
        axes = tuple(c["grid_axes"])
        shape = tuple(int(v) for v in c["grid_shape"])
        voxel = float(c["voxel_size_m"])
        latent = int(c["latent_size"])
    except (ValueError, KeyError, TypeError) as exc:
        raise DecoderError(f"{source}: unreadable contract ({exc})") from None
    if role != "decoder":
        raise DecoderError(f"{source}: contract role is {role!r}, expected 'decoder'")
    if axes != ("z", "y", "x") or len(shape) != 3 or min(shape) <= 0:
        raise DecoderError(
            f"{source}: grid {shape} with axes {axes}; the ground station draws (z, y, x) grids"
        )
    if not (math.isfinite(voxel) and voxel > 0 and latent > 0):
        raise DecoderError(f"{source}: voxel size {voxel} or latent size {latent} is not positive")
    return DecoderInfo((shape[0], shape[1], shape[2]), voxel, latent, str(c.get("code_revision", "unknown")))


class LatentDecoder:
    """decoder.onnx in onnxruntime: latent -> occupancy probability grid (Z, Y, X).

    Args:
        path: the decoder ONNX file.
        threads: intra-op threads (one is plenty for a display at 10 Hz, and leaves the CPU to the UI).

    Raises:
        DecoderError: see :func:`parse_decoder_contract`; also a graph whose input or output shape
            disagrees with its contract.
    """

    def __init__(self, path: str | os.PathLike[str], threads: int = 1) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise DecoderError(f"decoder model {self.path} not found")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        try:
            self._session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for bad files
            raise DecoderError(f"{self.path}: onnxruntime cannot load it ({exc})") from None
        self.info = parse_decoder_contract(self._session.get_modelmeta().custom_metadata_map, str(self.path))
        inputs, outputs = self._session.get_inputs(), self._session.get_outputs()
        if len(inputs) != 1 or len(outputs) != 1:
            raise DecoderError(f"{self.path}: expected one input and one output")
        self._input = inputs[0].name
        in_shape = [d if isinstance(d, int) else -1 for d in inputs[0].shape]
        out_elems = math.prod(d for d in outputs[0].shape if isinstance(d, int))
        if in_shape[-1] not in (-1, self.info.latent_size):
            raise DecoderError(
                f"{self.path}: input {inputs[0].shape} does not take z of {self.info.latent_size}"
            )
        if all(isinstance(d, int) for d in outputs[0].shape) and out_elems != math.prod(self.info.grid_shape):
            raise DecoderError(
                f"{self.path}: output {outputs[0].shape} is not the contract's grid {self.info.grid_shape}"
            )

    def decode(self, z: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Decodes one latent.

        Args:
            z: (latent_size,) latent vector.

        Returns:
            (Z, Y, X) float32 occupancy probabilities.

        Raises:
            ValueError: wrong length or non-finite values (a corrupted telemetry frame).
        """
        latent = np.asarray(z, dtype=np.float32).reshape(-1)
        if latent.shape[0] != self.info.latent_size:
            raise ValueError(
                f"latent has {latent.shape[0]} values, the decoder takes {self.info.latent_size}"
            )
        if not np.all(np.isfinite(latent)):
            raise ValueError("latent contains non-finite values")
        (out,) = self._session.run(None, {self._input: latent[None, :]})
        return np.asarray(out, dtype=np.float32).reshape(self.info.grid_shape)


def vehicle_slab_index(grid_shape: tuple[int, int, int]) -> int:
    """The z index of the slab the vehicle is in (the grid is centred on it: index Z // 2)."""
    return grid_shape[0] // 2


def top_view(grid: npt.ArrayLike, mode: str = "max", z_index: int | None = None) -> npt.NDArray[np.float32]:
    """Projects a (Z, Y, X) occupancy grid onto the ground plane.

    Args:
        grid: (Z, Y, X) occupancy probabilities.
        mode: "max" (max over z: anything above or below) or "slab" (the slab at ``z_index``).
        z_index: the slab for "slab"; the vehicle's slab (Z // 2) when None.

    Returns:
        (Y, X) float32, row 0 = southmost (+y is north), as the grid stores it.

    Raises:
        ValueError: unknown mode, bad shape or slab index.
    """
    g = np.asarray(grid, dtype=np.float32)
    if g.ndim != 3:
        raise ValueError(f"grid must be (Z, Y, X), got shape {g.shape}")
    if mode == "max":
        return g.max(axis=0)
    if mode == "slab":
        k = vehicle_slab_index((g.shape[0], g.shape[1], g.shape[2])) if z_index is None else int(z_index)
        if not 0 <= k < g.shape[0]:
            raise ValueError(f"z_index {k} outside 0..{g.shape[0] - 1}")
        return g[k].copy()
    raise ValueError(f"mode must be 'max' or 'slab', got {mode!r}")


def _pool(top: npt.NDArray[np.float32], factor: int) -> npt.NDArray[np.float32]:
    """Max-pools by ``factor`` (an occupied voxel must stay visible when shrunk for the terminal)."""
    if factor <= 1:
        return top
    ny, nx = top.shape[0] // factor * factor, top.shape[1] // factor * factor
    t = top[:ny, :nx].reshape(ny // factor, factor, nx // factor, factor)
    return t.max(axis=(1, 3))


def render_text(top: npt.ArrayLike, pool: int = 2, mark_vehicle: bool = True) -> str:
    """Renders a top view as plain text: north up, east right, one character per (pooled) cell.

    Terminal characters are about twice as tall as wide, so each line stands for two rows of cells and every
    cell is one character: the picture keeps its aspect ratio.

    Args:
        top: (Y, X) probabilities in [0, 1].
        pool: max-pooling factor before drawing (64 x 64 -> 32 x 32 with 2).
        mark_vehicle: draw "+" at the vehicle (the grid centre).

    Returns:
        Lines joined by newlines.
    """
    t = _pool(np.clip(np.nan_to_num(np.asarray(top, dtype=np.float32)), 0.0, 1.0), pool)
    ny, nx = t.shape
    # Two cell rows per line: take the max so thin walls along x do not vanish.
    rows = [np.maximum(t[j], t[j + 1]) if j + 1 < ny else t[j] for j in range(0, ny, 2)]
    lines = []
    cy, cx = (ny // 2) // 2, nx // 2
    for r, row in enumerate(reversed(rows)):
        chars = [_SHADES[min(int(v * len(_SHADES)), len(_SHADES) - 1)] for v in row]
        if mark_vehicle and r == len(rows) - 1 - cy:
            chars[cx] = "+"
        lines.append("".join(chars))
    return "\n".join(lines)


def render_rich(top: npt.ArrayLike, pool: int = 2, mark_vehicle: bool = True) -> Any:
    """Renders a top view as a ``rich.text.Text`` of colour half-blocks (two cells per character, north up).

    Args:
        top: (Y, X) probabilities in [0, 1].
        pool: max-pooling factor before drawing.
        mark_vehicle: draw the vehicle's cell in red.

    Returns:
        A ``rich.text.Text``.
    """
    from rich.text import Text

    t = _pool(np.clip(np.nan_to_num(np.asarray(top, dtype=np.float32)), 0.0, 1.0), pool)
    t = t[::-1]  # north up: row 0 of the output is the northmost
    ny, nx = t.shape
    vy, vx = ny - 1 - ny // 2, nx // 2

    def colour(j: int, i: int) -> str:
        if mark_vehicle and (j, i) == (vy, vx):
            return "rgb(255,40,40)"
        level = round(30 + 225 * float(t[j, i])) if j < ny else 0
        return f"rgb({level},{level},{level})"

    out = Text()
    for j in range(0, ny, 2):
        for i in range(nx):
            # Upper half block: foreground is the upper cell, background the lower one.
            lower = colour(j + 1, i) if j + 1 < ny else "rgb(0,0,0)"
            out.append("\u2580", style=f"{colour(j, i)} on {lower}")
        if j + 2 < ny:
            out.append("\n")
    return out


def png_bytes(top: npt.ArrayLike, scale: int = 4, mark_vehicle: bool = True) -> bytes:
    """Encodes a top view as an 8-bit greyscale PNG (white = occupied), north up, ``scale`` pixels per cell.

    Args:
        top: (Y, X) probabilities in [0, 1].
        scale: pixels per cell edge.
        mark_vehicle: draw a small black cross at the vehicle.

    Returns:
        The PNG file's bytes.
    """
    t = np.clip(np.nan_to_num(np.asarray(top, dtype=np.float32)), 0.0, 1.0)
    img = (t[::-1] * 255.0 + 0.5).astype(np.uint8)
    img = np.kron(img, np.ones((scale, scale), dtype=np.uint8))
    if mark_vehicle:
        h, w = img.shape
        # The vehicle is at the corner shared by the central cells; after the flip that is row h/2.
        cy, cx = h // 2, w // 2
        arm = max(2, scale)
        img[cy, max(0, cx - arm) : cx + arm] = 128
        img[max(0, cy - arm) : cy + arm, cx] = 128
    h, w = img.shape
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(h))  # filter type 0 per scanline

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)
        )

    header = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)  # 8-bit greyscale, no interlace
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw, 6))
        + chunk(b"IEND", b"")
    )


def write_png(top: npt.ArrayLike, path: str | os.PathLike[str], scale: int = 4) -> Path:
    """Writes :func:`png_bytes` to ``path`` (parents created) and returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(png_bytes(top, scale))
    return p


def occupied_fraction(top: npt.ArrayLike, threshold: float = 0.5) -> float:
    """Fraction of cells whose probability is at least ``threshold`` (a one-number summary for text lines)."""
    t = np.asarray(top, dtype=np.float32)
    return float(np.mean(t >= threshold)) if t.size else math.nan
