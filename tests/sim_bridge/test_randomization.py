"""Domain randomisation: within its bounds, a pure function of the seed, and felt by the simulated vehicle."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim_bridge.airframe import AirframeConfig
from sim_bridge.estimator import EstimatorConfig
from sim_bridge.lidar import LidarConfig
from sim_bridge.randomization import DomainRandomization, randomized_sim_config
from sim_bridge.simulator import SimConfig, Simulator
from sim_bridge.state import AttitudeSetpoint, PositionSetpoint

BASE = SimConfig(lidar=LidarConfig(), param_overrides={"MPC_XY_P": 0.9})
DEFAULT = DomainRandomization()


def _fixed(**values: float) -> DomainRandomization:
    """Ranges of zero width: one known vehicle (the other properties at their nominal scales)."""
    nominal = {
        "mass_scale": 1.0,
        "hover_thrust_scale": 1.0,
        "estimator_latency_s": BASE.estimator.latency_s,
        "lidar_range_noise_scale": 1.0,
        "lidar_dropout_prob": LidarConfig().dropout_prob,
    }
    nominal.update(values)
    return DomainRandomization(**{k: (v, v) for k, v in nominal.items()})


def test_the_defaults_are_the_issues_ranges() -> None:
    assert DEFAULT.mass_scale == (0.85, 1.15)
    assert DEFAULT.hover_thrust_scale == (0.85, 1.15)
    assert DEFAULT.estimator_latency_s == (0.005, 0.030)


def test_every_draw_stays_within_its_bounds_and_spans_them() -> None:
    nominal = BASE.airframe
    update_dt_s = BASE.physics_dt_s * BASE.outer_loop_divisor
    drawn: dict[str, list[float]] = {}
    for seed in range(400):
        cfg, rec = randomized_sim_config(BASE, DEFAULT, seed)
        for name in (f.name for f in dataclasses.fields(DEFAULT)):
            low, high = getattr(DEFAULT, name)
            assert low <= rec[name] <= high, (seed, name, rec[name])
            drawn.setdefault(name, []).append(rec[name])
        # The configuration carries what the record says, and the hover fraction is the drawn one: +-15 %.
        af = cfg.airframe
        assert af.mass_kg == rec["mass_kg"] == pytest.approx(nominal.mass_kg * rec["mass_scale"])
        assert af.max_thrust_per_rotor_n == rec["max_thrust_per_rotor_n"]
        assert af.hover_thrust_norm == pytest.approx(nominal.hover_thrust_norm * rec["hover_thrust_scale"])
        assert 0.85 * 0.5 - 1e-12 <= af.hover_thrust_norm <= 1.15 * 0.5 + 1e-12
        assert cfg.estimator.latency_s == rec["estimator_latency_s"]
        steps = rec["estimator_latency_applied_s"] / update_dt_s
        assert steps == pytest.approx(round(steps)) and 1 <= round(steps) <= 8
        assert cfg.lidar is not None
        assert cfg.lidar.range_noise_sigma_m == pytest.approx(0.015 * rec["lidar_range_noise_scale"])
        assert cfg.lidar.dropout_prob == rec["lidar_dropout_prob"]
        # Nothing else changes: rates, PX4 parameters, inertia, the other noises, the sensor's geometry.
        assert (
            dataclasses.replace(
                af, mass_kg=nominal.mass_kg, max_thrust_per_rotor_n=nominal.max_thrust_per_rotor_n
            )
            == nominal
        )
        assert dataclasses.replace(cfg.estimator, latency_s=BASE.estimator.latency_s) == BASE.estimator
        assert dataclasses.replace(cfg.lidar, range_noise_sigma_m=0.015, dropout_prob=0.001) == BASE.lidar
        assert (cfg.physics_dt_s, cfg.outer_loop_divisor, cfg.param_overrides) == (
            0.001,
            4,
            {"MPC_XY_P": 0.9},
        )
    # Uniform over the whole range: 400 draws come within 2 % of both ends.
    for name, values in drawn.items():
        low, high = getattr(DEFAULT, name)
        assert min(values) < low + 0.02 * (high - low) and max(values) > high - 0.02 * (high - low), name


def test_a_pure_function_of_the_seed() -> None:
    first = randomized_sim_config(BASE, DEFAULT, 7)
    others = [randomized_sim_config(BASE, DEFAULT, s) for s in (8, 9, 2**31 - 1)]
    assert randomized_sim_config(BASE, DEFAULT, 7) == first  # the same seed after others: the same vehicle
    records = [first[1], *(rec for _, rec in others)]
    for name in records[0]:
        assert len({rec[name] for rec in records}) == len(records), name  # every seed its own vehicle
    # The draws do not depend on the base: without a LiDAR the same seed flies the same airframe.
    no_lidar, rec = randomized_sim_config(dataclasses.replace(BASE, lidar=None), DEFAULT, 7)
    assert no_lidar.lidar is None and "lidar_dropout_prob" not in rec
    assert no_lidar.airframe == first[0].airframe and no_lidar.estimator == first[0].estimator
    # A stream of its own: not the one Simulator.reset draws the episode's noise from with the same seed.
    assert rec["mass_scale"] != np.random.default_rng(7).uniform(0.85, 1.15)


def _settled_hover_thrust(config: SimConfig) -> tuple[float, float]:
    """Holds a position for 3 s (the PX4 mimic's velocity integrator finds the hover) and then flies
    0.5 s at the PX4 hover parameter's thrust; returns (settled collective, vertical speed at the end)."""
    sim = Simulator(config)
    sim.reset("empty", seed=1, spawn_enu_m=(0.0, 0.0, 1.5), airborne=True)
    hold = PositionSetpoint(position_enu_m=np.array([0.0, 0.0, 1.5]), yaw_enu_rad=0.0)
    thrust = []
    for _ in range(150):
        sim.step(hold, duration_s=0.02)
        thrust.append(sim.collective_thrust_norm)
    level = AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), sim.params["MPC_THR_HOVER"])
    sim.step(level, duration_s=0.5)
    return float(np.mean(thrust[-25:])), float(sim.true_state.velocity_enu_m_s[2])


def test_a_heavier_vehicle_needs_more_thrust_to_hover_and_sinks_at_the_nominal_one() -> None:
    base = SimConfig(estimator=EstimatorConfig.perfect())
    nominal_thrust, nominal_vz = _settled_hover_thrust(base)
    assert nominal_thrust == pytest.approx(0.5, abs=0.002) and abs(nominal_vz) < 0.02
    heavy, rec = randomized_sim_config(base, _fixed(mass_scale=1.15, hover_thrust_scale=1.15), 0)
    assert rec["hover_thrust_norm"] == pytest.approx(0.575)
    thrust, vz = _settled_hover_thrust(heavy)
    # The PX4 hover parameter stayed 0.5; the vehicle hovers at 0.575 and sinks at 0.5.
    assert thrust == pytest.approx(0.575, abs=0.003)
    assert vz < -0.3
    light, _ = randomized_sim_config(base, _fixed(mass_scale=0.85, hover_thrust_scale=0.85), 0)
    thrust, vz = _settled_hover_thrust(light)
    assert thrust == pytest.approx(0.425, abs=0.003) and vz > 0.3


def test_the_mass_alone_keeps_the_hover_fraction() -> None:
    # Mass and hover fraction are independent draws; the thrust constant realises both.
    cfg, rec = randomized_sim_config(BASE, _fixed(mass_scale=1.15), 0)
    assert cfg.airframe.hover_thrust_norm == pytest.approx(0.5)
    assert rec["max_thrust_per_rotor_n"] == pytest.approx(1.15 * AirframeConfig().max_thrust_per_rotor_n)


@pytest.mark.parametrize(("latency_s", "lag_updates"), [(0.005, 1), (0.02, 5), (0.03, 8)])
def test_the_latency_reaches_the_estimator(latency_s: float, lag_updates: int) -> None:
    base = SimConfig(estimator=EstimatorConfig.perfect())
    cfg, rec = randomized_sim_config(base, _fixed(estimator_latency_s=latency_s), 3)
    assert rec["estimator_latency_applied_s"] == pytest.approx(lag_updates * 0.004)
    sim = Simulator(cfg)
    sim.reset("empty", seed=1, spawn_enu_m=(0.0, 0.0, 1.5), airborne=True)
    # Falling at a low thrust, the noise-free estimate is the true height of ``lag_updates`` updates ago.
    true_z, est_z = [], []
    for _ in range(60):
        sim.step(AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), 0.3), duration_s=0.004)
        true_z.append(sim.true_state.position_enu_m[2])
        est_z.append(sim.estimated_state.position_enu_m[2])
    lag = [k for k in range(12) if np.array_equal(est_z[20:], true_z[20 - k : len(true_z) - k])]
    assert lag == [lag_updates]


def test_the_lidar_noise_reaches_the_sensor() -> None:
    cfg, rec = randomized_sim_config(BASE, DEFAULT, 11)
    sim = Simulator(cfg)
    sim.reset("empty", seed=1, spawn_enu_m=(0.0, 0.0, 1.5), airborne=True)
    assert sim.lidar is not None
    assert sim.lidar.config.range_noise_sigma_m == rec["lidar_range_noise_sigma_m"]
    assert sim.lidar.config.dropout_prob == rec["lidar_dropout_prob"]


@pytest.mark.parametrize(
    ("ranges", "message"),
    [
        ({"mass_scale": (1.2, 0.8)}, r"mass_scale must have low <= high"),
        ({"mass_scale": (0.0, 1.1)}, r"mass_scale must be > 0"),
        ({"hover_thrust_scale": (-0.1, 1.1)}, r"hover_thrust_scale must be > 0"),
        ({"estimator_latency_s": (-0.001, 0.01)}, r"estimator_latency_s must be >= 0"),
        ({"estimator_latency_s": (0.0, float("nan"))}, r"estimator_latency_s must be finite"),
        ({"lidar_range_noise_scale": (-1.0, 2.0)}, r"lidar_range_noise_scale must be >= 0"),
        ({"lidar_dropout_prob": (0.0, 1.0)}, r"lidar_dropout_prob must be in \[0, 1\)"),
        ({"mass_scale": (0.9,)}, r"mass_scale must be a \(low, high\) pair"),
    ],
)
def test_bad_ranges_are_refused(ranges: dict[str, tuple[float, ...]], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        DomainRandomization(**ranges)  # type: ignore[arg-type]


def test_a_vehicle_that_could_not_hover_or_a_negative_seed_is_refused() -> None:
    with pytest.raises(ValueError, match="more than full thrust to hover"):
        randomized_sim_config(BASE, DomainRandomization(hover_thrust_scale=(1.0, 2.0)), 0)
    with pytest.raises(ValueError, match="seed must be >= 0"):
        randomized_sim_config(BASE, DEFAULT, -1)
