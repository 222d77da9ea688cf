"""Decoding the latent with a decoder.onnx (the test decoder from onboard.testing_models) into top views."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import onnx
import pytest

from groundstation.latent_view import (
    CONTRACT_KEY,
    DecoderError,
    LatentDecoder,
    png_bytes,
    render_rich,
    render_text,
    top_view,
    vehicle_slab_index,
)
from onboard.testing_models import build_test_decoder


@pytest.fixture(scope="module")
def decoder_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("models") / "decoder.onnx"
    build_test_decoder(path, seed=3)
    return path


def test_decoder_contract_is_read_from_the_onnx_metadata(decoder_path: Path) -> None:
    dec = LatentDecoder(decoder_path)
    assert dec.info.grid_shape == (16, 64, 64)
    assert dec.info.latent_size == 50
    assert dec.info.voxel_size_m == pytest.approx(0.2)
    assert dec.info.extent_m == pytest.approx((12.8, 12.8))


def test_decode_matches_onnxruntime_and_is_a_probability_grid(decoder_path: Path) -> None:
    import onnxruntime as ort

    dec = LatentDecoder(decoder_path)
    z = np.random.default_rng(0).normal(size=50).astype(np.float32)
    grid = dec.decode(z)
    assert grid.shape == (16, 64, 64) and grid.dtype == np.float32
    assert np.all((grid >= 0) & (grid <= 1))
    sess = ort.InferenceSession(str(decoder_path), providers=["CPUExecutionProvider"])
    (ref,) = sess.run(None, {"z": z[None]})
    np.testing.assert_array_equal(grid, ref.reshape(16, 64, 64))
    # Different latents give different pictures (the view is not a constant).
    assert not np.allclose(dec.decode(-z), grid)
    with pytest.raises(ValueError, match="50"):
        dec.decode(np.zeros(49))
    with pytest.raises(ValueError, match="non-finite"):
        dec.decode(np.full(50, np.nan))


def test_models_without_a_decoder_contract_are_refused(decoder_path: Path, tmp_path: Path) -> None:
    model = onnx.load(str(decoder_path))
    for prop in model.metadata_props:
        if prop.key == CONTRACT_KEY:
            prop.value = prop.value.replace('"role": "decoder"', '"role": "encoder"')
    wrong_role = tmp_path / "wrong_role.onnx"
    onnx.save(model, str(wrong_role))
    with pytest.raises(DecoderError, match="role"):
        LatentDecoder(wrong_role)
    del model.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(model, str(bare))
    with pytest.raises(DecoderError, match=r"no 'latentpilot\.contract'"):
        LatentDecoder(bare)
    with pytest.raises(DecoderError, match="not found"):
        LatentDecoder(tmp_path / "missing.onnx")


def _grid_with_pillar() -> np.ndarray:
    """An empty grid with a pillar north-east of the vehicle, spanning z 4..11, and a floor slab at z 0."""
    g = np.zeros((16, 64, 64), dtype=np.float32)
    g[4:12, 50:54, 40:44] = 1.0  # y (north) rows 50..53, x (east) columns 40..43
    g[0] = 0.6
    return g


def test_top_views_max_and_vehicle_slab() -> None:
    g = _grid_with_pillar()
    assert vehicle_slab_index(g.shape) == 8
    top = top_view(g, "max")
    assert top.shape == (64, 64)
    assert top[51, 41] == 1.0 and top[10, 10] == pytest.approx(0.6)  # the floor shows in max-over-z
    slab = top_view(g, "slab")
    assert slab[51, 41] == 1.0 and slab[10, 10] == 0.0  # not at the vehicle's height
    assert top_view(g, "slab", z_index=0)[10, 10] == pytest.approx(0.6)
    with pytest.raises(ValueError):
        top_view(g, "side")


def test_text_rendering_is_north_up_with_the_vehicle_in_the_centre() -> None:
    top = top_view(_grid_with_pillar(), "slab")
    lines = render_text(top, pool=2).splitlines()
    assert len(lines) == 16 and all(len(line) == 32 for line in lines)
    # The pillar: pooled rows 25..26 (north of centre) -> top part of the picture; pooled columns 20..21 (east).
    occupied = [(r, c) for r, line in enumerate(lines) for c, ch in enumerate(line) if ch == "@"]
    assert occupied and all(r < 8 and c >= 16 for r, c in occupied)
    assert lines[7][16] == "+"
    text = render_rich(top)
    assert text.plain.count("\u2580") == 32 * 16


def test_png_is_a_valid_greyscale_image(tmp_path: Path) -> None:
    top = top_view(_grid_with_pillar(), "max")
    data = png_bytes(top, scale=2, mark_vehicle=False)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    assert (width, height, depth, colour) == (128, 128, 8, 0)
    # Decode the single IDAT and check that north is up: the pillar's rows are near the top of the image.
    idat_len = struct.unpack(">I", data[33:37])[0]
    raw = zlib.decompress(data[41 : 41 + idat_len])
    img = np.frombuffer(raw, dtype=np.uint8).reshape(128, 129)[:, 1:]
    assert img[(63 - 51) * 2, 41 * 2] == 255 and img[(63 - 10) * 2, 10 * 2] == 153
