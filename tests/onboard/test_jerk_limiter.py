"""Jerk limiter: the jerk (output finite difference) is bounded, targets reached, disabled = identity."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.control import JerkLimiter

DT = 0.02
J_MAX = 20.0
A_MAX = 4.0


def run(lim: JerkLimiter, targets: list[np.ndarray]) -> np.ndarray:
    return np.array([lim.step(t) for t in targets])


def jerks(outputs: np.ndarray, start: np.ndarray) -> np.ndarray:
    return np.diff(np.vstack([start, outputs]), axis=0) / DT


def test_step_target_is_jerk_limited_and_reached_in_near_minimum_time() -> None:
    lim = JerkLimiter(J_MAX, A_MAX, DT)
    target = np.array([3.0, -2.0, 1.0])
    out = run(lim, [target] * 100)
    assert np.abs(jerks(out, np.zeros(3))).max() <= J_MAX * (1 + 1e-12)
    # Minimum time at the jerk limit is 3 / 20 = 0.15 s; the snap limit (default: full jerk in 2 ticks) adds
    # about 2 ticks at each end. It must be there within 0.15 s + 6 ticks, and stay there.
    reached = int(np.argmax(np.all(np.abs(out - target) < 1e-9, axis=1)))
    assert np.all(np.abs(out[reached:] - target) < 1e-9)
    assert reached * DT <= 3.0 / J_MAX + 6 * DT
    assert reached * DT >= 3.0 / J_MAX - DT  # and not faster than physics allows


def test_step_keeps_direction() -> None:
    # Phase synchronisation: moving from 0 to (3, -1, 0) stays on the line through both.
    lim = JerkLimiter(J_MAX, A_MAX, DT)
    out = run(lim, [np.array([3.0, -1.0, 0.0])] * 40)
    cross = out[:, 0] * -1.0 - out[:, 1] * 3.0
    np.testing.assert_allclose(cross, 0.0, atol=1e-9)
    np.testing.assert_allclose(out[:, 2], 0.0, atol=1e-12)


def test_snap_is_limited_on_a_step() -> None:
    snap = 300.0
    lim = JerkLimiter(J_MAX, A_MAX, DT, max_snap_m_s4=snap)
    out = run(lim, [np.array([2.0, 0.0, 0.0])] * 60)
    j = jerks(out, np.zeros(3))
    # Jerk averaged over adjacent ticks can differ by at most snap * dt.
    assert np.abs(np.diff(j, axis=0)).max() <= snap * DT * (1 + 1e-9)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_random_targets_never_exceed_jerk_or_accel_bounds(seed: int) -> None:
    rng = np.random.default_rng(seed)
    lim = JerkLimiter(J_MAX, A_MAX, DT)
    # Piecewise-constant random targets, some beyond the acceleration bound, switching every 1-10 ticks.
    targets: list[np.ndarray] = []
    while len(targets) < 200:
        targets += [rng.uniform(-6.0, 6.0, 3)] * int(rng.integers(1, 11))
    out = run(lim, targets)
    assert np.abs(jerks(out, np.zeros(3))).max() <= J_MAX * (1 + 1e-12)
    assert np.abs(out).max() <= A_MAX
    assert np.all(np.isfinite(out))
    assert lim.fallback_count == 0


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_converges_to_constant_target_after_any_history(seed: int) -> None:
    rng = np.random.default_rng(seed)
    lim = JerkLimiter(J_MAX, A_MAX, DT)
    run(lim, [rng.uniform(-4.0, 4.0, 3) for _ in range(30)])  # a noisy history: non-zero jerk state
    target = rng.uniform(-4.0, 4.0, 3)
    out = run(lim, [target] * 150)
    np.testing.assert_allclose(out[-20:], np.tile(target, (20, 1)), atol=1e-9)


def test_target_beyond_bound_is_clamped() -> None:
    lim = JerkLimiter(J_MAX, A_MAX, DT)
    out = run(lim, [np.array([10.0, -10.0, 0.0])] * 100)
    np.testing.assert_allclose(out[-1], [A_MAX, -A_MAX, 0.0], atol=1e-9)


def test_disabled_is_identity() -> None:
    lim = JerkLimiter(None, A_MAX, DT)
    assert not lim.enabled
    rng = np.random.default_rng(1)
    for _ in range(20):
        t = rng.uniform(-50, 50, 3)  # even beyond the bound: identity means identity
        np.testing.assert_array_equal(lim.step(t), t)


def test_reset_restarts_from_given_accel() -> None:
    lim = JerkLimiter(J_MAX, A_MAX, DT)
    run(lim, [np.array([3.0, 0.0, 0.0])] * 5)
    lim.reset([1.0, 1.0, 1.0])
    np.testing.assert_array_equal(lim.accel_m_s2, [1.0, 1.0, 1.0])
    first = lim.step([1.0, 1.0, 1.0])
    np.testing.assert_allclose(first, [1.0, 1.0, 1.0], atol=1e-12)  # at rest at the target: no motion
    nxt = lim.step([-3.0, 1.0, 1.0])
    assert abs(nxt[0] - 1.0) <= J_MAX * DT * (1 + 1e-12)


def test_non_finite_target_is_refused() -> None:
    lim = JerkLimiter(J_MAX, A_MAX, DT)
    with pytest.raises(ValueError, match="finite"):
        lim.step([math.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        lim.step([0.0, 0.0])


@pytest.mark.parametrize(
    ("jerk", "accel", "dt"), [(0.0, 4.0, 0.02), (-1.0, 4.0, 0.02), (20.0, 0.0, 0.02), (20.0, 4.0, 0.0)]
)
def test_bad_configuration_fails(jerk: float, accel: float, dt: float) -> None:
    with pytest.raises(ValueError, match="JerkLimiter"):
        JerkLimiter(jerk, accel, dt)
