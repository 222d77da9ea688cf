"""The near-field observation: cells against hand-computed cases and a per-point brute force, its contract,
the observation builder, and the core's cells against a brute force over the whole TSDF."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from onboard import testing_models as tm
from onboard.contract import ContractError, ModelContract, NearFieldSpec, ObservationSlice
from onboard.perception.near_field import near_field_proximity
from onboard.policy import ObservationBuilder

SPEC = NearFieldSpec()  # 16 sectors, bands [-90, -20), [-20, 20), [20, 90], 3 m


def cell(band: int, sector: int, spec: NearFieldSpec = SPEC) -> int:
    return band * spec.azimuth_sectors + sector


def brute_force(points: np.ndarray, position: np.ndarray, spec: NearFieldSpec) -> np.ndarray:
    """One point at a time, with the definitions of the contract's docstring."""
    out = np.zeros(spec.size)
    width = 360.0 / spec.azimuth_sectors
    for p in points:
        dx, dy, dz = (float(c) for c in p - position)
        r = math.sqrt(dx * dx + dy * dy + dz * dz)
        if r > spec.range_m:
            continue
        azimuth = math.degrees(math.atan2(dy, dx))
        sector = math.floor((azimuth + width / 2) / width) % spec.azimuth_sectors
        elevation = math.degrees(math.atan2(dz, math.hypot(dx, dy)))
        band = 0
        while band < spec.bands - 1 and elevation >= spec.elevation_edges_deg[band + 1]:
            band += 1
        k = cell(band, sector, spec)
        out[k] = max(out[k], 1.0 - r / spec.range_m)
    return out


def test_hand_computed_cells() -> None:
    position = np.array([10.0, -5.0, 1.5])
    points = position + np.array(
        [
            [1.0, 0.0, 0.0],  # east, level, 1 m
            [2.0, 0.0, 0.0],  # behind it in the same cell: the nearer one counts
            [0.0, 1.5, 0.0],  # north: sector 4 of 16
            [-2.0, 0.0, 0.0],  # west: sector 8
            [0.0, 0.0, -1.2],  # straight down: the low band; atan2(0, 0) = 0 puts it in sector 0
            [0.0, -2.0, 2.0 * math.tan(math.radians(20.0)) + 1e-9],  # just at +20 degrees: the high band
            [0.0, 0.0, 3.5],  # beyond the range
        ]
    )
    out = near_field_proximity(points, position, SPEC)
    expected = np.zeros(SPEC.size)
    expected[cell(1, 0)] = 1.0 - 1.0 / 3.0
    expected[cell(1, 4)] = 1.0 - 1.5 / 3.0
    expected[cell(1, 8)] = 1.0 - 2.0 / 3.0
    expected[cell(0, 0)] = 1.0 - 1.2 / 3.0
    expected[cell(2, 12)] = 1.0 - math.hypot(2.0, 2.0 * math.tan(math.radians(20.0))) / 3.0
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, expected, atol=1e-6)


def test_sector_edges_are_half_open() -> None:
    # Sector k spans [22.5 k - 11.25, 22.5 k + 11.25) degrees: 11.25 exactly is sector 1, -11.25 sector 0;
    # sector 8 is [168.75, 191.25), i.e. -168.76 is in it and -168.74 in sector 9.
    for azimuth_deg, sector in (
        (11.25, 1),
        (-11.25, 0),
        (11.2499, 0),
        (180.0, 8),
        (-168.76, 8),
        (-168.74, 9),
        (-11.26, 15),
    ):
        a = math.radians(azimuth_deg)
        out = near_field_proximity(np.array([[math.cos(a), math.sin(a), 0.0]]), np.zeros(3), SPEC)
        assert np.flatnonzero(out).tolist() == [cell(1, sector)], azimuth_deg


def test_matches_a_per_point_brute_force_on_random_clouds() -> None:
    rng = np.random.default_rng(7)
    for spec in (SPEC, NearFieldSpec(azimuth_sectors=7, elevation_edges_deg=(-90.0, 0.0, 90.0), range_m=2.0)):
        for _ in range(20):
            position = rng.uniform(-3, 3, 3)
            points = position + rng.uniform(-4, 4, (int(rng.integers(0, 300)), 3))
            np.testing.assert_allclose(
                near_field_proximity(points, position, spec), brute_force(points, position, spec), atol=1e-6
            )


def test_no_points_gives_zeros_and_out_is_filled() -> None:
    out = np.full(SPEC.size, 7.0, dtype=np.float32)
    assert near_field_proximity(np.zeros((0, 3)), np.zeros(3), SPEC, out=out) is out
    assert not out.any()
    with pytest.raises(ValueError, match="out must be a float32 array"):
        near_field_proximity(np.zeros((0, 3)), np.zeros(3), SPEC, out=np.zeros(3, dtype=np.float32))
    with pytest.raises(ValueError, match="out must be a float32 array"):
        near_field_proximity(np.zeros((0, 3)), np.zeros(3), SPEC, out=np.zeros(SPEC.size))


# --- contract -----------------------------------------------------------------------------------------------


def near_contract(spec: NearFieldSpec | None = SPEC, size: int | None = None) -> ModelContract:
    base = tm.go_to_goal_contract()
    assert base.observation is not None
    observation = (*base.observation, ObservationSlice("near_field", size or SPEC.size, 1.0, "ENU"))
    return dataclasses.replace(base, observation=observation, near_field=spec)


def test_contract_round_trip_and_old_contracts_carry_no_key() -> None:
    c = near_contract()
    assert ModelContract.from_json(c.to_json()) == c
    assert json.loads(c.to_json())["near_field"] == {
        "azimuth_sectors": 16,
        "elevation_edges_deg": [-90.0, -20.0, 20.0, 90.0],
        "range_m": 3.0,
    }
    # A contract without the near field writes no key, so that readers from before it parse it unchanged.
    assert "near_field" not in json.loads(tm.go_to_goal_contract().to_json())


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: near_contract(spec=None), "a 'near_field' slice needs the contract's 'near_field' spec"),
        (lambda: near_contract(size=40), "'near_field' has size 48 (sectors x bands), got 40"),
        (
            lambda: dataclasses.replace(tm.go_to_goal_contract(), near_field=SPEC),
            "the spec is set but the observation has no 'near_field' slice",
        ),
        (
            lambda: near_contract(spec=NearFieldSpec(elevation_edges_deg=(-90.0, 30.0, 20.0, 90.0))),
            "must increase from -90 to 90",
        ),
        (lambda: near_contract(spec=NearFieldSpec(azimuth_sectors=0)), "near_field.azimuth_sectors"),
        (lambda: near_contract(spec=NearFieldSpec(range_m=-1.0)), "near_field.range_m: must be > 0"),
        (
            lambda: dataclasses.replace(
                tm.go_to_goal_contract(role="encoder", observation=None, action=None, control_rate_hz=None),
                near_field=SPEC,
            ),
            "near_field: only an agent contract states it",
        ),
    ],
)
def test_contract_refuses_inconsistent_near_fields(make, message: str) -> None:
    with pytest.raises(ContractError, match=message.replace("(", r"\(").replace(")", r"\)")):
        make()


def test_contract_refuses_unknown_near_field_keys() -> None:
    d = near_contract().to_dict()
    d["near_field"]["extra"] = 1
    with pytest.raises(ContractError, match="near_field: unknown field 'extra'"):
        ModelContract.from_json(json.dumps(d))


def test_builder_puts_the_scaled_cells_in_their_slice_and_requires_them() -> None:
    base = near_contract()
    assert base.observation is not None
    c = dataclasses.replace(
        base, observation=(*base.observation[:-1], ObservationSlice("near_field", SPEC.size, 2.0, "ENU"))
    )
    builder = ObservationBuilder(c)
    cells = np.linspace(0.0, 1.0, SPEC.size)
    obs = builder.build(np.zeros(50), np.ones(3), np.zeros(3), np.zeros(3), cells)
    np.testing.assert_allclose(obs[builder.slice_of("near_field")], 2.0 * cells, rtol=1e-6)
    assert builder.slice_of("near_field") == slice(56, 56 + SPEC.size)
    with pytest.raises(ValueError, match="pass the near-field cells"):
        builder.build(np.zeros(50), np.ones(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match=r"near_field must have shape \(48,\)"):
        builder.build(np.zeros(50), np.ones(3), np.zeros(3), np.zeros(3), np.zeros(3))


# --- the core's cells ---------------------------------------------------------------------------------------


def test_core_cells_equal_a_brute_force_over_the_whole_tsdf(models, tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    sim_mod = pytest.importorskip("sim_bridge.simulator")
    from onboard.contract import read_contract
    from onboard.core import PilotCore
    from onboard.perception.lidar_geometry import LidarGeometry
    from onboard.policy import load_models
    from sim_bridge.estimator import EstimatorConfig
    from sim_bridge.lidar import LidarConfig
    from training.agent.model import AgentConfig, AgentMLP, agent_contract, export_agent

    encoder, _ = models
    spec = NearFieldSpec(range_m=4.0)
    cfg = AgentConfig(near_field=spec)
    torch.manual_seed(0)
    agent = tmp_path / "agent.onnx"
    export_agent(AgentMLP(cfg), agent, agent_contract(read_contract(encoder), cfg))

    sim = sim_mod.Simulator(sim_mod.SimConfig(lidar=LidarConfig(), estimator=EstimatorConfig.perfect()))
    sim.reset("wall_ahead", seed=0, spawn_enu_m=(0.0, 0.0, 1.5), yaw_enu_rad=math.pi / 2, airborne=True)
    frames = []
    while not frames:
        sim.step(sim.hover_setpoint(), duration_s=0.02)
        frames = sim.take_lidar_frames()
    meta = tmp_path / "meta.json"
    sim.lidar.write_metadata(meta)
    core = PilotCore(load_models(encoder, agent), LidarGeometry.from_metadata_json(meta))
    state = sim.true_state
    core.integrate_scan(frames[0].range_m_destaggered, state.position_enu_m, state.quat_enu_flu)

    tsdf = core.tsdf
    k, j, i = np.nonzero((tsdf.weights() > 0.0) & (tsdf.distances_m() < tsdf.config.occupancy_threshold_m))
    centres = (np.stack([i, j, k], axis=1) + np.asarray(tsdf.origin_index) + 0.5) * tsdf.config.voxel_size_m
    for offset in ((0.0, 0.0, 0.0), (0.3, 0.5, -0.2)):
        p = state.position_enu_m + np.asarray(offset)
        got = core.near_field(p)
        assert got is not None
        np.testing.assert_allclose(got, brute_force(centres, p, spec), atol=1e-6)
    # The wall's face at y = 3 m is north (sector 4), level; nothing is behind the vehicle (south, sector 12).
    cells = core.near_field(state.position_enu_m)
    assert cells is not None
    assert 1.0 - 3.2 / 4.0 < cells[cell(1, 4, spec)] < 1.0 - 2.9 / 4.0
    assert cells[cell(1, 12, spec)] == 0.0
    # The observation the agent gets carries these cells, and the agent runs on them.
    action = core.act(state.position_enu_m, np.zeros(3), 0.0, np.array([0.0, 5.0, 1.5]))
    assert np.all(np.isfinite(action.accel_enu_m_s2))
