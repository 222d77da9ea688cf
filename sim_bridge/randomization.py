"""Domain randomisation of what differs between the simulated vehicle and a real one (issue 18, item 4).

A real airframe is not the nominal one: its mass depends on the battery and payload, its motors and
propellers give a different thrust per unit of command (so it hovers at another collective), its state
estimate arrives later or sooner, and its LiDAR is noisier or cleaner. An agent trained on one exact vehicle
can learn that vehicle. ``randomized_sim_config`` draws one vehicle per episode from the ranges of a
:class:`DomainRandomization`, as a pure function of (base configuration, ranges, seed).

Only the *simulated vehicle* is randomised. The PX4 parameters (``MPC_THR_HOVER``) and everything the onboard
side assumes (``AttitudeParams.hover_thrust_norm``) stay as configured: a vehicle that hovers at 0.575 while
the onboard core converts accelerations with 0.5 is exactly the mismatch the agent should learn to absorb.

What "hover thrust within +-15 %" became: the rotor thrust is linear in the command
(``thrust = command * max_thrust_per_rotor_n``, ``sim_bridge.airframe``), so the collective that hovers is
``m g / (4 max_thrust_per_rotor_n)``. The mass and this hover fraction are drawn independently, each as a
scale of the base airframe's, and the rotors' thrust constant is the one that realises both:
``max_thrust_per_rotor_n = m g / (4 hover)``. The hover fraction, which is what the onboard assumption
misses, then varies by exactly its range (+-15 %, 0.425..0.575 on the default airframe), while the thrust
constant spans the ratio of the two (0.74..1.35 of nominal). Drawing mass and thrust constant each +-15 %
instead would let the hover fraction reach +-35 %, outside the brief. The inertia is not scaled: the mass a
real vehicle gains or lacks is mostly battery and payload near the centre, and with a fixed inertia the mass
draw also changes the attitude response (the rotors' torque per unit of command grows with their thrust
constant, the inertia does not), which the PX4 rate loop's fixed gains then track a little faster or slower.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from sim_bridge.airframe import GRAVITY_M_S2
from sim_bridge.estimator import EstimatorConfig
from sim_bridge.simulator import SimConfig

__all__ = ["DomainRandomization", "randomized_sim_config"]

# The second word of the generator's seed. numpy's SeedSequence pads its entropy with zero words, so
# ``[seed, 0]`` would give the very stream of ``default_rng(seed)``, which ``Simulator.reset`` draws the
# episode's sensor and estimator noise from; a non-zero tag ("DOMR" in ASCII) keeps this stream apart from
# every integer seed below 2**32 and from the ``[seed, ...]`` sequences elsewhere, which use small tags.
_SEED_TAG = 0x444F4D52

Range = tuple[float, float]


@dataclass(frozen=True, slots=True)
class DomainRandomization:
    """Uniform ranges of the vehicle properties drawn per episode (each as ``(low, high)``, low <= high).

    A range with low == high fixes that property (to the base's value for a scale of 1). Values are drawn in
    the order of the fields, one uniform draw each, whatever the base configuration holds; a field added
    later goes last so that the earlier draws of a seed stay as they were.

    Attributes:
        mass_scale: the vehicle's mass as a multiple of the base airframe's (default +-15 %).
        hover_thrust_scale: the collective that hovers (``AirframeConfig.hover_thrust_norm``) as a multiple of
            the base airframe's (default +-15 %); the rotors' thrust constant follows from it and the mass.
        estimator_latency_s: the estimate's latency in seconds, absolute (default 5 to 30 ms). The estimator
            delays by whole outer-loop updates (4 ms at the default rates), so the applied latency is the
            drawn one rounded to that step; the record carries both.
        lidar_range_noise_scale: the LiDAR's range-noise standard deviation as a multiple of the base
            sensor's (default 0.5 to 2: 7.5 to 30 mm on the 15 mm datasheet sigma).
        lidar_dropout_prob: probability that a valid return is reported as no return, absolute (default
            0.05 % to 0.5 %, half to five times the base sensor's 0.1 %: darker or wetter surfaces).
    """

    mass_scale: Range = (0.85, 1.15)
    hover_thrust_scale: Range = (0.85, 1.15)
    estimator_latency_s: Range = (0.005, 0.030)
    lidar_range_noise_scale: Range = (0.5, 2.0)
    lidar_dropout_prob: Range = (0.0005, 0.005)

    def __post_init__(self) -> None:
        """Refuses ranges that are malformed or that no vehicle could have.

        Raises:
            ValueError: a range that is not two finite numbers with low <= high, a non-positive mass or hover
                scale, a negative latency or noise scale, or a dropout outside [0, 1).
        """
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, tuple) and len(value) == 2):
                raise ValueError(f"DomainRandomization.{f.name} must be a (low, high) pair, got {value!r}")
            low, high = value
            if not (math.isfinite(low) and math.isfinite(high)):
                raise ValueError(f"DomainRandomization.{f.name} must be finite, got {value}")
            if low > high:
                raise ValueError(f"DomainRandomization.{f.name} must have low <= high, got {value}")
        for name in ("mass_scale", "hover_thrust_scale"):
            if getattr(self, name)[0] <= 0.0:
                raise ValueError(f"DomainRandomization.{name} must be > 0, got {getattr(self, name)}")
        for name in ("estimator_latency_s", "lidar_range_noise_scale"):
            if getattr(self, name)[0] < 0.0:
                raise ValueError(f"DomainRandomization.{name} must be >= 0, got {getattr(self, name)}")
        low, high = self.lidar_dropout_prob
        if not (low >= 0.0 and high < 1.0):
            raise ValueError(f"DomainRandomization.lidar_dropout_prob must be in [0, 1), got {(low, high)}")


def randomized_sim_config(
    base: SimConfig, randomization: DomainRandomization, seed: int
) -> tuple[SimConfig, dict[str, float]]:
    """Draws one vehicle: the base configuration with its airframe, estimator and LiDAR randomised.

    A pure function of its arguments: the same (base, randomization, seed) always gives the same vehicle.
    Rates, world, PX4 parameters and everything not named in ``DomainRandomization`` are the base's.

    Args:
        base: the nominal simulator configuration.
        randomization: the ranges.
        seed: the draw's seed (an episode's ``sim_seed``), >= 0.

    Returns:
        The randomised configuration, and the values drawn and applied, for the episode's record:
        ``mass_scale``, ``mass_kg``, ``hover_thrust_scale``, ``hover_thrust_norm``,
        ``max_thrust_per_rotor_n``, ``estimator_latency_s`` (drawn), ``estimator_latency_applied_s``
        (rounded to whole estimator updates) and, when the base has a LiDAR, ``lidar_range_noise_scale``,
        ``lidar_range_noise_sigma_m`` and ``lidar_dropout_prob``.

    Raises:
        ValueError: a negative seed, or a hover range whose top would leave the base airframe unable to
            hover (hover fraction >= 1), refused for every seed rather than only for the seeds that draw it.
    """
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    airframe = base.airframe
    if airframe.hover_thrust_norm * randomization.hover_thrust_scale[1] >= 1.0:
        raise ValueError(
            f"hover_thrust_scale up to {randomization.hover_thrust_scale[1]} on a vehicle hovering at "
            f"{airframe.hover_thrust_norm:.3f} would need more than full thrust to hover"
        )
    rng = np.random.default_rng([seed, _SEED_TAG])
    # One draw per field, in field order, whatever the base holds: the draws of a seed do not depend on it.
    drawn = {f.name: float(rng.uniform(*getattr(randomization, f.name))) for f in fields(randomization)}

    mass_kg = airframe.mass_kg * drawn["mass_scale"]
    hover = airframe.hover_thrust_norm * drawn["hover_thrust_scale"]
    max_thrust_n = mass_kg * GRAVITY_M_S2 / (4.0 * hover)
    new_airframe = replace(airframe, mass_kg=mass_kg, max_thrust_per_rotor_n=max_thrust_n)

    latency_s = drawn["estimator_latency_s"]
    update_dt_s = base.physics_dt_s * base.outer_loop_divisor
    estimator: EstimatorConfig = replace(base.estimator, latency_s=latency_s)

    record = {
        "mass_scale": drawn["mass_scale"],
        "mass_kg": mass_kg,
        "hover_thrust_scale": drawn["hover_thrust_scale"],
        # The collective that hovers the drawn vehicle (the PX4 parameter and the onboard side keep theirs).
        "hover_thrust_norm": new_airframe.hover_thrust_norm,
        "max_thrust_per_rotor_n": max_thrust_n,
        "estimator_latency_s": latency_s,
        # sim_bridge.estimator delays by round(latency / update period) whole updates.
        "estimator_latency_applied_s": round(latency_s / update_dt_s) * update_dt_s,
    }
    lidar = base.lidar
    if lidar is not None:
        sigma_m = lidar.range_noise_sigma_m * drawn["lidar_range_noise_scale"]
        lidar = replace(lidar, range_noise_sigma_m=sigma_m, dropout_prob=drawn["lidar_dropout_prob"])
        record["lidar_range_noise_scale"] = drawn["lidar_range_noise_scale"]
        record["lidar_range_noise_sigma_m"] = sigma_m
        record["lidar_dropout_prob"] = drawn["lidar_dropout_prob"]
    config = replace(base, airframe=new_airframe, estimator=estimator, lidar=lidar)
    return config, record
