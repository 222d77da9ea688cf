"""The analytic ray caster against MuJoCo's ``mj_multiRay``, the reference it replaces on primitive worlds.

Every expected value is what ``mj_multiRay`` returns for the same rays in the same model: the geom hit (or the
miss) must agree on every ray and the distance within 1 mm. Scenes: every registered world kind from poses
inside it, hand-placed grazing rays, rays that start inside solids, the floor and the ceiling, rotated solids.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import numpy.typing as npt
import pytest

from sim_bridge.airframe import VEHICLE_BODY
from sim_bridge.lidar import LidarConfig, SimulatedOusterLidar
from sim_bridge.raycast import PrimitiveCaster, RayBundle, UnsupportedGeomError
from sim_bridge.simulator import SimConfig, Simulator
from sim_bridge.worlds import WORLD_KINDS

FloatArray = npt.NDArray[np.float64]
_CUTOFF_M = 121.0
_TOLERANCE_M = 1e-3


def _reference(
    model: mujoco.MjModel, data: mujoco.MjData, pnt: FloatArray, dirs_world: FloatArray, exclude_body: int
) -> tuple[npt.NDArray[np.int32], FloatArray]:
    n = dirs_world.shape[0]
    geomid = np.empty(n, dtype=np.int32)
    dist = np.empty(n)
    vec = np.ascontiguousarray(dirs_world, dtype=np.float64).reshape(-1)
    mujoco.mj_multiRay(model, data, pnt, vec, None, True, exclude_body, geomid, dist, None, n, _CUTOFF_M)
    return geomid, dist


def _analytic(
    caster: PrimitiveCaster, pnt: FloatArray, rot: FloatArray, dirs_sensor: FloatArray
) -> tuple[npt.NDArray[np.int32], FloatArray, FloatArray, FloatArray]:
    n = dirs_sensor.shape[0]
    dist = np.empty(n)
    geomid = np.empty(n, dtype=np.int32)
    vec = np.empty((n, 3))
    normal = np.empty((n, 3))
    caster.cast(pnt, rot, RayBundle.of(dirs_sensor), _CUTOFF_M, dist, geomid, vec, normal)
    return geomid, dist, vec, normal


def _assert_same_hits(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    caster: PrimitiveCaster,
    pnt: FloatArray,
    rot: FloatArray,
    dirs_sensor: FloatArray,
    exclude_body: int = -1,
) -> int:
    """Both casters on the same rays; returns how many rays hit something."""
    gid, dist, vec, _ = _analytic(caster, pnt, rot, dirs_sensor)
    np.testing.assert_allclose(vec, dirs_sensor @ rot.T, atol=1e-12)
    ref_gid, ref_dist = _reference(model, data, pnt, dirs_sensor @ rot.T, exclude_body)
    differ = np.flatnonzero(gid != ref_gid)
    assert differ.size == 0, (
        f"{differ.size} rays hit other geoms, e.g. ray {differ[0]}: analytic {gid[differ[0]]} at "
        f"{dist[differ[0]]}, mj_multiRay {ref_gid[differ[0]]} at {ref_dist[differ[0]]}"
    )
    hit = ref_gid >= 0
    assert np.all(dist[~hit] == -1.0)
    if hit.any():
        assert float(np.abs(dist[hit] - ref_dist[hit]).max()) <= _TOLERANCE_M
    return int(hit.sum())


def _random_rotation(rng: np.random.Generator) -> FloatArray:
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def _os1_directions() -> FloatArray:
    """Unit directions of a whole 64 x 512 frame, sensor frame, in packet order (as the simulator casts)."""
    cfg = LidarConfig()
    alt = np.radians(cfg.altitude_angles_deg())
    az = np.radians(cfg.azimuth_angles_deg())[:, None] + np.linspace(
        0, 2 * np.pi, cfg.columns, endpoint=False
    )
    el = np.broadcast_to(alt[:, None], az.shape)
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    return np.ascontiguousarray(dirs.reshape(-1, 3))


@pytest.mark.parametrize("kind", sorted(WORLD_KINDS))
def test_every_world_kind_agrees_with_mj_multiray_on_every_beam(kind: str) -> None:
    sim = Simulator(SimConfig(lidar=None))
    sim.reset(kind, seed=3, airborne=True)
    model, data = sim.model, sim.data
    body = model.body(VEHICLE_BODY).id
    caster = PrimitiveCaster(model, data, exclude_body=body)
    world = sim.world
    assert world is not None
    lo = np.asarray(world.interior_min_enu_m) + 0.05
    hi = np.asarray(world.interior_max_enu_m) - 0.05
    rng = np.random.default_rng(11)
    dirs = _os1_directions()
    hits = 0
    for pose in range(6):
        # Poses anywhere in the interior, some inside obstacles (rays from inside a solid), any attitude.
        pnt = lo + rng.random(3) * (hi - lo)
        if pose == 0:
            pnt = np.asarray(sim.true_state.position_enu_m, dtype=np.float64)
        rot = _random_rotation(rng) if pose % 2 else np.eye(3)
        # The frame in packets of 1024 rays, as SimulatedOusterLidar casts it, so the cone culling is exercised
        # on narrow bundles.
        for start in range(0, dirs.shape[0], 1024):
            hits += _assert_same_hits(model, data, caster, pnt, rot, dirs[start : start + 1024], body)
    assert hits > 0.5 * 6 * dirs.shape[0]


def _scene(body_xml: str) -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{body_xml}</worldbody></mujoco>")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


_SOLIDS_XML = """
<geom name="floor" type="plane" size="10 10 0.1"/>
<geom name="ceiling" type="box" pos="0 0 6.1" size="10 10 0.1"/>
<geom name="crate" type="box" pos="3 0 1" size="0.5 0.4 1" euler="10 20 30"/>
<geom name="pole" type="cylinder" pos="0 3 1.5" size="0.15 1.5"/>
<geom name="pipe" type="cylinder" pos="-3 0 2" size="0.3 1.2" euler="70 15 0"/>
<geom name="ball" type="sphere" pos="0 -3 2" size="0.6"/>
"""


def _fan(centre: FloatArray, n: int = 4001, spread_rad: float = 0.6) -> FloatArray:
    """A dense fan of unit directions around ``centre`` in two planes, so that many pass close to edges."""
    c = centre / np.linalg.norm(centre)
    helper = np.array([0.0, 0.0, 1.0]) if abs(c[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(c, helper)
    u /= np.linalg.norm(u)
    v = np.cross(c, u)
    angles = np.linspace(-spread_rad, spread_rad, n)
    fan_u = np.cos(angles)[:, None] * c + np.sin(angles)[:, None] * u
    fan_v = np.cos(angles)[:, None] * c + np.sin(angles)[:, None] * v
    return np.ascontiguousarray(np.concatenate([fan_u, fan_v]))


@pytest.mark.parametrize(
    "target",
    [(3.0, 0.0, 1.0), (0.0, 3.0, 1.5), (-3.0, 0.0, 2.0), (0.0, -3.0, 2.0), (0.0, 3.0, 3.0), (3.0, 0.4, 2.0)],
)
def test_grazing_fans_across_edges_and_silhouettes_agree(target: tuple[float, float, float]) -> None:
    model, data = _scene(_SOLIDS_XML)
    caster = PrimitiveCaster(model, data)
    pnt = np.array([0.1, 0.2, 1.3])
    dirs = _fan(np.asarray(target) - pnt)
    assert _assert_same_hits(model, data, caster, pnt, np.eye(3), dirs) > 0


def test_rays_tangent_to_a_cylinder_and_a_sphere_agree_just_inside_and_outside() -> None:
    model, data = _scene(_SOLIDS_XML)
    caster = PrimitiveCaster(model, data)
    pnt = np.array([0.0, 0.0, 1.5])
    # The pole's axis is at (0, 3); a horizontal ray at lateral offset d from the axis grazes it at d = 0.15.
    for radius_m, target in ((0.15, np.array([0.0, 3.0, 1.5])), (0.6, np.array([0.0, -3.0, 2.0]))):
        along = target - pnt
        along[2] = 0.0 if radius_m == 0.15 else along[2]
        dist_m = float(np.linalg.norm(along))
        axis = along / dist_m
        side = np.cross(axis, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        dirs = []
        for offset in (radius_m - 1e-6, radius_m + 1e-6, -radius_m + 1e-6, -radius_m - 1e-6):
            angle = math.asin(offset / dist_m)
            dirs.append(math.cos(angle) * axis + math.sin(angle) * side)
        gid, _, _, _ = _analytic(caster, pnt, np.eye(3), np.asarray(dirs))
        assert list(gid >= 0) == [True, False, True, False]
        _assert_same_hits(model, data, caster, pnt, np.eye(3), np.asarray(dirs))


@pytest.mark.parametrize(
    ("origin", "name"),
    [
        ((3.0, 0.0, 1.0), "crate"),
        ((0.0, 3.0, 1.0), "pole"),
        ((0.0, -3.0, 2.1), "ball"),
        ((-3.0, 0.0, 2.0), "pipe"),
    ],
)
def test_rays_from_inside_a_solid_report_its_exit_like_mujoco(
    origin: tuple[float, float, float], name: str
) -> None:
    model, data = _scene(_SOLIDS_XML)
    caster = PrimitiveCaster(model, data)
    dirs = _os1_directions()[::7]
    gid, dist, _, _ = _analytic(caster, np.asarray(origin), np.eye(3), dirs)
    inside = model.geom(name).id
    # Every ray leaves the solid first, at most its diameter away.
    assert np.all(gid == inside)
    assert float(dist.max()) <= 2.0 * float(model.geom_rbound[inside])
    _assert_same_hits(model, data, caster, np.asarray(origin), np.eye(3), dirs)


def test_floor_and_ceiling_straight_down_and_up_and_the_finite_plane_edge() -> None:
    model, data = _scene(_SOLIDS_XML)
    caster = PrimitiveCaster(model, data)
    pnt = np.array([5.0, 5.0, 1.5])
    dirs = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.6, 0.0, -0.8], [0.0, 0.6, 0.8]])
    gid, dist, _, normal = _analytic(caster, pnt, np.eye(3), dirs)
    assert list(gid[:2]) == [model.geom("floor").id, model.geom("ceiling").id]
    np.testing.assert_allclose(dist[:2], [1.5, 4.5], atol=1e-12)
    np.testing.assert_allclose(np.abs(normal[:2, 2]), [1.0, 1.0], atol=1e-12)
    _assert_same_hits(model, data, caster, pnt, np.eye(3), dirs)
    # Beyond the plane's drawn 10 m x 10 m the floor is not there for mj_ray; nor for the analytic caster.
    far = np.array([[0.99, 0.0, -math.sqrt(1 - 0.99**2)]])
    gid_far, _, _, _ = _analytic(caster, np.array([9.0, 0.0, 1.5]), np.eye(3), far)
    assert gid_far[0] == -1
    _assert_same_hits(model, data, caster, np.array([9.0, 0.0, 1.5]), np.eye(3), far)


def test_normals_are_unit_and_match_mujoco_incidence() -> None:
    model, data = _scene(_SOLIDS_XML)
    caster = PrimitiveCaster(model, data)
    pnt = np.array([0.1, 0.2, 1.3])
    dirs = _os1_directions()
    gid, _, vec, normal = _analytic(caster, pnt, np.eye(3), dirs)
    n = dirs.shape[0]
    ref_gid = np.empty(n, dtype=np.int32)
    ref_dist = np.empty(n)
    ref_normal = np.empty(3 * n)
    mujoco.mj_multiRay(
        model, data, pnt, dirs.reshape(-1), None, True, -1, ref_gid, ref_dist, ref_normal, n, 121.0
    )
    hit = gid >= 0
    np.testing.assert_allclose(np.linalg.norm(normal[hit], axis=1), 1.0, atol=1e-9)
    cos_analytic = np.abs(np.einsum("ij,ij->i", normal, vec))[hit]
    cos_mujoco = np.abs(np.einsum("ij,ij->i", ref_normal.reshape(-1, 3), dirs))[hit]
    # A ray through an edge may be given either face's normal: all but a handful agree to rounding.
    close = np.abs(cos_analytic - cos_mujoco) < 1e-6
    assert close.mean() > 0.999


def test_moving_geoms_are_cast_where_the_kinematics_put_them_and_the_excluded_body_is_ignored() -> None:
    model, data = _scene(
        _SOLIDS_XML
        + '<body name="cart" pos="1 1 1"><freejoint/><geom name="cart_box" type="box" size="0.3 0.3 0.3"/></body>'
        + '<body name="self" pos="0 0 1.2"><freejoint/><geom name="hull" type="box" size="0.2 0.2 0.05"/></body>'
    )
    own = model.body("self").id
    caster = PrimitiveCaster(model, data, exclude_body=own)
    pnt = np.array([0.0, 0.0, 1.2])
    dirs = _os1_directions()[::3]
    for x_m in (1.0, 2.5):
        data.qpos[0] = x_m
        mujoco.mj_kinematics(model, data)
        gid, _, _, _ = _analytic(caster, pnt, np.eye(3), dirs)
        assert model.geom("cart_box").id in set(gid.tolist())
        assert model.geom("hull").id not in set(gid.tolist())
        _assert_same_hits(model, data, caster, pnt, np.eye(3), dirs, exclude_body=own)


def test_invisible_geoms_and_excluded_groups_are_skipped_like_mujoco() -> None:
    model, data = _scene(
        '<geom name="floor" type="plane" size="0 0 0.1"/>'
        '<geom name="ghost" type="box" pos="2 0 1" size="0.5 0.5 0.5" rgba="1 1 1 0"/>'
        '<geom name="other_group" type="sphere" pos="-2 0 1" size="0.5" group="3"/>'
        '<geom name="seen" type="sphere" pos="0 2 1" size="0.5"/>'
    )
    groups = np.array([1, 1, 1, 0, 1, 1], dtype=np.uint8)
    caster = PrimitiveCaster(model, data, geomgroup=groups)
    assert set(caster.geom_ids.tolist()) == {model.geom("floor").id, model.geom("seen").id}
    n_dirs = 512
    dirs = _os1_directions()[:: 64 * 512 // n_dirs]
    pnt = np.array([0.0, 0.0, 1.0])
    gid, _, _, _ = _analytic(caster, pnt, np.eye(3), dirs)
    ref_gid = np.empty(dirs.shape[0], dtype=np.int32)
    ref_dist = np.empty(dirs.shape[0])
    mujoco.mj_multiRay(
        model, data, pnt, dirs.reshape(-1), groups, True, -1, ref_gid, ref_dist, None, dirs.shape[0], 121.0
    )
    np.testing.assert_array_equal(gid, ref_gid)


def test_a_scene_with_other_geom_types_is_refused_by_analytic_and_auto_falls_back_to_mujoco() -> None:
    xml = """
    <mujoco><worldbody>
      <geom name="floor" type="plane" size="0 0 0.1"/>
      <geom name="rod" type="capsule" pos="2 0 1" size="0.1 0.5"/>
      <body name="vehicle" pos="0 0 1"><freejoint/><geom type="box" size="0.1 0.1 0.03"/>
        <site name="lidar" pos="0 0 0.05"/></body>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with pytest.raises(UnsupportedGeomError, match="rod"):
        PrimitiveCaster(model, data)
    with pytest.raises(UnsupportedGeomError, match="mj_multiRay"):
        SimulatedOusterLidar(model, data, rng=np.random.default_rng(0), caster="analytic")
    lidar = SimulatedOusterLidar(model, data, rng=np.random.default_rng(0), caster="auto")
    assert lidar.caster_name == "mujoco"
    with pytest.raises(ValueError, match="caster must be one of"):
        SimulatedOusterLidar(model, data, rng=np.random.default_rng(0), caster="fast")  # type: ignore[arg-type]


@pytest.mark.parametrize("emit_packets", [False, True])
def test_a_flight_gives_the_same_frames_and_packets_with_either_caster(emit_packets: bool) -> None:
    """Same world, seed and setpoints: the two casters give the same range images (to 1 mm) and packets."""
    runs = {}
    for caster in ("analytic", "mujoco"):
        sim = Simulator(SimConfig(lidar=LidarConfig(), emit_lidar_packets=emit_packets, lidar_caster=caster))
        sim.reset("room", seed=1_100_007, airborne=True)
        assert sim.lidar is not None and sim.lidar.caster_name == caster
        payloads: list[bytes] = []
        sim.on_lidar_packets = payloads.extend
        hover = sim.hover_setpoint()
        sim.step(hover, duration_s=0.45)
        runs[caster] = (sim.take_lidar_frames(), payloads, sim.true_state.position_enu_m.copy())
    frames_a, payloads_a, pos_a = runs["analytic"]
    frames_m, payloads_m, pos_m = runs["mujoco"]
    assert len(frames_a) == len(frames_m) >= 3
    for fa, fm in zip(frames_a, frames_m, strict=True):
        diff = np.abs(fa.range_mm.astype(np.int64) - fm.range_mm.astype(np.int64))
        assert int(diff.max()) <= 1
        assert np.array_equal(fa.range_mm > 0, fm.range_mm > 0)
    # The LiDAR does not act on the physics: the flights are the same to the bit.
    np.testing.assert_array_equal(pos_a, pos_m)
    assert len(payloads_a) == len(payloads_m)
    assert len(payloads_a) >= (3 * 32 if emit_packets else 0)


def test_rays_nearly_parallel_to_a_long_wall_still_hit_it_far_away() -> None:
    """The culling of boxes a bundle turns away from must keep rays that approach a face at a shallow angle."""
    model, data = _scene('<geom name="wall" type="box" pos="0 1.1 0" size="100 0.1 5"/>')
    caster = PrimitiveCaster(model, data)
    angles = np.radians(np.linspace(1.0, 3.0, 16))
    dirs = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    gid, dist, _, _ = _analytic(caster, np.zeros(3), np.eye(3), dirs)
    assert np.all(gid == model.geom("wall").id)
    np.testing.assert_allclose(dist, 1.0 / np.sin(angles), rtol=1e-9)
    _assert_same_hits(model, data, caster, np.zeros(3), np.eye(3), dirs)


_COMPILE_PROBE = """
import json, sys
from sim_bridge import lidar, raycast
from sim_bridge.lidar import LidarConfig
from sim_bridge.simulator import SimConfig, Simulator

kernels = (raycast.analytic_packet, raycast.packet_ranges, raycast.surface_normals)
before = [len(k.signatures) for k in kernels]
sim = Simulator(SimConfig(lidar=LidarConfig(), emit_lidar_packets=sys.argv[1] == "1"))
sim.reset("room", seed=1_100_001, airborne=True)
built = [len(k.signatures) for k in kernels]
sim.step(sim.hover_setpoint(), duration_s=0.25)
frames = len(sim.take_lidar_frames())
print(json.dumps({"before": before, "built": built, "flown": [len(k.signatures) for k in kernels], "frames": frames}))
"""


@pytest.mark.slow
@pytest.mark.parametrize("emit_packets", [False, True])
def test_the_sensor_compiles_its_kernels_when_built_and_nothing_during_a_flight(emit_packets: bool) -> None:
    """In a fresh interpreter (numba's dispatchers are per process): kernels appear at construction only."""
    import json
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _COMPILE_PROBE, "1" if emit_packets else "0"],
        capture_output=True,
        text=True,
        check=True,
        timeout=240,
    )
    probe = json.loads(out.stdout.strip().splitlines()[-1])
    assert probe["before"] == [0, 0, 0]
    assert probe["built"][0] >= 1 and (probe["built"][2] >= 1) == emit_packets
    assert probe["flown"] == probe["built"]
    assert probe["frames"] >= 1


def test_coincident_geoms_tie_to_the_lower_id_like_mujoco_whatever_the_visiting_order() -> None:
    # The bigger twin is visited first (its bounding sphere is nearer) but loses every tie on the shared face.
    model, data = _scene(
        '<geom name="first" type="box" pos="3 0 1" size="0.5 0.5 0.5"/>'
        '<geom name="twin" type="box" pos="3 0 1.5" size="0.5 0.5 1.0"/>'
    )
    caster = PrimitiveCaster(model, data)
    dirs = _fan(np.array([1.0, 0.0, 0.0]), n=501, spread_rad=0.12)
    gid, _, _, _ = _analytic(caster, np.array([0.0, 0.0, 1.0]), np.eye(3), dirs)
    assert model.geom("first").id in set(gid.tolist())
    _assert_same_hits(model, data, caster, np.array([0.0, 0.0, 1.0]), np.eye(3), dirs)
