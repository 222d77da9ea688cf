"""CVAE architecture and loss: parameter counts, shapes for every table-3.2 preset, loss arithmetic."""

from __future__ import annotations

import math

import pytest
import torch

from training.cvae.losses import cvae_loss, kl_divergence, weighted_bce_with_logits
from training.cvae.model import (
    PRESETS,
    THESIS_PARAMETER_COUNTS,
    Cvae,
    CvaeConfig,
    count_parameters,
    expected_parameter_count,
)


def _conv(cin: int, cout: int) -> int:
    return cin * cout * 27 + cout


def _dense(a: int, b: int) -> int:
    return a * b + b


def test_arch4_parameter_count_matches_layer_by_layer_formula_and_thesis() -> None:
    # Written out by hand for architecture #4 (input 16x64x64 -> 64 x 1 x 4 x 4 = 1024 after four convs).
    encoder = (
        _conv(1, 8)
        + _conv(8, 16)
        + _conv(16, 32)
        + _conv(32, 64)
        + _dense(1024, 256)
        + _dense(256, 128)
        + 2 * _dense(128, 50)  # mean and log-variance heads
    )
    decoder = (
        _dense(50, 128)
        + _dense(128, 256)
        + _dense(256, 1024)
        + _conv(64, 64)
        + _conv(64, 32)
        + _conv(32, 16)
        + _conv(16, 8)  # stride-2 transposed convs
        + _conv(8, 1)  # stride-1 output layer
    )
    model = Cvae()
    assert count_parameters(model.encoder) == encoder == 381108
    assert count_parameters(model.decoder) == decoder == 486225
    assert count_parameters(model) == expected_parameter_count(CvaeConfig()) == 867333
    assert THESIS_PARAMETER_COUNTS["arch4"] == 867333


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_module_count_equals_formula_for_every_preset(name: str) -> None:
    config = CvaeConfig.preset(name)
    assert count_parameters(Cvae(config)) == expected_parameter_count(config)


@pytest.mark.parametrize("name", ["arch2", "arch3", "arch4", "arch7", "arch8", "arch11", "arch12"])
def test_reproduces_thesis_counts_where_the_table_is_consistent(name: str) -> None:
    assert expected_parameter_count(CvaeConfig.preset(name)) == THESIS_PARAMETER_COUNTS[name]


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_forward_shapes_for_every_preset(name: str) -> None:
    config = CvaeConfig.preset(name)
    torch.manual_seed(0)
    model = Cvae(config).eval()
    x = (torch.rand(2, 1, 16, 64, 64) < 0.3).to(torch.uint8)  # uint8 in: the encoder casts
    with torch.no_grad():
        out = model(x, sample=False)
        prob = model.reconstruct(x)
    assert out.logits.shape == (2, config.outputs, 16, 64, 64)
    assert out.mean.shape == out.log_var.shape == out.z.shape == (2, config.latent_size)
    assert torch.equal(out.z, out.mean)
    assert prob.shape == (2, config.outputs, 16, 64, 64)
    assert float(prob.min()) >= 0.0 and float(prob.max()) <= 1.0


def test_decoder_mirrors_odd_grid_sizes() -> None:
    config = CvaeConfig(name="custom", conv_filters=(4, 8), dense=(16,), latent_size=3, grid_shape=(5, 9, 12))
    out = Cvae(config)(torch.zeros(1, 1, 5, 9, 12))
    assert out.logits.shape == (1, 1, 5, 9, 12)


def test_sampling_uses_generator_and_mean_is_deterministic() -> None:
    torch.manual_seed(0)
    model = Cvae(
        CvaeConfig(name="custom", conv_filters=(4,), dense=(8,), latent_size=4, grid_shape=(4, 8, 8))
    )
    x = torch.ones(1, 1, 4, 8, 8)
    a = model(x, generator=torch.Generator().manual_seed(1)).z
    b = model(x, generator=torch.Generator().manual_seed(1)).z
    c = model(x, generator=torch.Generator().manual_seed(2)).z
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert torch.equal(model(x, sample=False).z, model(x, sample=False).z)


def test_unknown_preset_is_a_clear_error() -> None:
    with pytest.raises(KeyError, match="arch13"):
        CvaeConfig.preset("arch13")


def test_config_round_trips_through_dict() -> None:
    config = CvaeConfig.preset("arch9")
    assert CvaeConfig.from_dict(config.to_dict()) == config


def test_weighted_bce_uses_60_40_weights() -> None:
    target = torch.tensor([[1.0, 1.0, 0.0, 0.0, 0.0]])
    logits = torch.zeros_like(target)  # p = 0.5 everywhere: BCE = ln 2 per voxel
    got = weighted_bce_with_logits(logits, target)
    assert got.shape == (1,)
    assert float(got[0]) == pytest.approx(math.log(2) * (2 * 0.6 + 3 * 0.4), rel=1e-6)


def test_missed_obstacle_costs_more_than_phantom_obstacle() -> None:
    confident = torch.logit(torch.tensor([[0.9]]))
    missed = weighted_bce_with_logits(-confident, torch.tensor([[1.0]]))  # obstacle predicted p = 0.1
    phantom = weighted_bce_with_logits(confident, torch.tensor([[0.0]]))  # free predicted p = 0.9
    assert float(missed[0]) == pytest.approx(1.5 * float(phantom[0]), rel=1e-5)


def test_kl_is_zero_at_the_prior_and_matches_closed_form() -> None:
    assert float(kl_divergence(torch.zeros(1, 5), torch.zeros(1, 5))[0]) == 0.0
    mean, log_var = torch.tensor([[1.0, -2.0]]), torch.tensor([[0.5, -1.0]])
    expected = sum(0.5 * (math.exp(lv) + m * m - 1 - lv) for m, lv in ((1.0, 0.5), (-2.0, -1.0)))
    assert float(kl_divergence(mean, log_var)[0]) == pytest.approx(expected, rel=1e-6)


def test_total_loss_is_reconstruction_plus_beta_kl() -> None:
    torch.manual_seed(0)
    logits, target = torch.randn(3, 1, 2, 2, 2), (torch.rand(3, 1, 2, 2, 2) > 0.5).float()
    mean, log_var = torch.randn(3, 4), torch.randn(3, 4)
    loss = cvae_loss(logits, target, mean, log_var, beta=0.25)
    assert float(loss.total) == pytest.approx(float(loss.reconstruction) + 0.25 * float(loss.kl), rel=1e-6)
