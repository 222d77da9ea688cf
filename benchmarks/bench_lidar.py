"""Benchmark of the simulated OS1-64: ms per 64x512 frame for ray casting alone and with packet building.

Run by hand: ``.venv/bin/python benchmarks/bench_lidar.py [--frames N]``. The scene is the thesis room
(8 m x 22 m, 10 m walls, two cylinders and two 1 x 1 x 6 m cuboids) with the sensor flying and yawing through
it at 1 kHz physics, so the pose changes between packets as in a flight. Every number is measured on the same
poses: the bare ``mj_multiRay`` calls (the floor no simulator can go below), one call per frame for comparison
(what the rolling shutter would cost if it were dropped), ``advance`` without and with packets.
"""

from __future__ import annotations

import argparse
import statistics
import time

import mujoco
import numpy as np

from sim_bridge.lidar import LidarConfig, SimulatedOusterLidar

_ROOM_XML = """
<mujoco model="bench_room">
  <option timestep="0.001" gravity="0 0 0"/>
  <worldbody>
    <geom name="floor" type="plane" size="4 11 0.1" rgba="0.5 0.5 0.5 1"/>
    <geom name="ceiling" type="box" pos="0 0 10.05" size="4 11 0.05" rgba="0.6 0.6 0.6 1"/>
    <geom name="wall_w" type="box" pos="-4.05 0 5" size="0.05 11 5" rgba="0.7 0.7 0.7 1"/>
    <geom name="wall_e" type="box" pos="4.05 0 5" size="0.05 11 5" rgba="0.7 0.7 0.7 1"/>
    <geom name="wall_s" type="box" pos="0 -11.05 5" size="4 0.05 5" rgba="0.7 0.7 0.7 1"/>
    <geom name="wall_n" type="box" pos="0 11.05 5" size="4 0.05 5" rgba="0.7 0.7 0.7 1"/>
    <geom name="cyl_big" type="cylinder" pos="-1.5 -3 4" size="1.5 4" rgba="0.8 0.3 0.3 1"/>
    <geom name="cyl_small" type="cylinder" pos="2 4 3.5" size="1 3.5" rgba="0.3 0.8 0.3 1"/>
    <geom name="cube_a" type="box" pos="1.5 -6 3" size="0.5 0.5 3" rgba="0.3 0.3 0.8 1"/>
    <geom name="cube_b" type="box" pos="-2 6 3" size="0.5 0.5 3" rgba="0.8 0.8 0.3 1"/>
    <body name="vehicle" pos="0.5 -9 1.5">
      <freejoint/>
      <geom type="box" size="0.15 0.15 0.04" mass="1.5" contype="0" conaffinity="0"/>
      <site name="lidar" pos="0 0 0.06"/>
    </body>
  </worldbody>
</mujoco>
"""


def _bare_casts_ms(
    model: mujoco.MjModel, data: mujoco.MjData, lidar: SimulatedOusterLidar
) -> tuple[float, float]:
    """ms for one frame's rays at the current pose: 32 calls of 1024 rays, and one call of 32768 rays."""
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "lidar")
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "vehicle")
    rot = data.site_xmat[site].reshape(3, 3)
    pnt = np.array(data.site_xpos[site])
    vecs = [np.ascontiguousarray(slot.dirs_sensor @ rot.T).reshape(-1) for slot in lidar._slots]
    rays = vecs[0].size // 3
    geomid = np.empty(rays, dtype=np.int32)
    dist = np.empty(rays)
    cutoff = lidar.config.max_range_m + 1.0
    t0 = time.perf_counter()
    for vec in vecs:
        mujoco.mj_multiRay(model, data, pnt, vec, None, True, body, geomid, dist, None, rays, cutoff)
    t1 = time.perf_counter()
    all_vec = np.concatenate(vecs)
    all_geomid = np.empty(all_vec.size // 3, dtype=np.int32)
    all_dist = np.empty(all_vec.size // 3)
    t2 = time.perf_counter()
    mujoco.mj_multiRay(
        model, data, pnt, all_vec, None, True, body, all_geomid, all_dist, None, all_dist.size, cutoff
    )
    t3 = time.perf_counter()
    return (t1 - t0) * 1e3, (t3 - t2) * 1e3


def _run(frames: int) -> dict[str, list[float]]:
    """Flies two sensors (without and with packets) in lockstep; returns ms per frame of each stage.

    Interleaving the two on the same poses pairs their timings, so load from other processes hits both alike.
    """
    model = mujoco.MjModel.from_xml_string(_ROOM_XML)
    datas = [mujoco.MjData(model), mujoco.MjData(model)]
    lidars = [
        SimulatedOusterLidar(model, d, LidarConfig(), rng=np.random.default_rng(0), emit_packets=emit)
        for d, emit in zip(datas, (False, True), strict=True)
    ]
    for data in datas:
        data.qvel[1] = 2.0  # m/s north through the room
        data.qvel[5] = 0.5  # rad/s yaw, so the attitude changes too
    step_ns = round(model.opt.timestep * 1e9)
    steps_per_frame = LidarConfig().frame_period_ns // step_ns
    out: dict[str, list[float]] = {"cast": [], "packets": [], "bare32": [], "bare1": [], "step": []}
    for frame in range(frames + 1):
        spent = [0.0, 0.0]
        stepped = 0.0
        for _ in range(steps_per_frame):
            for i, (data, lidar) in enumerate(zip(datas, lidars, strict=True)):
                t0 = time.perf_counter()
                mujoco.mj_step(model, data)
                t1 = time.perf_counter()
                lidar.advance(round(data.time * 1e9))
                spent[i] += time.perf_counter() - t1
                stepped += (t1 - t0) / 2
        bare32, bare1 = _bare_casts_ms(model, datas[0], lidars[0])
        if frame == 0:
            continue  # the sensor starts its first revolution at the first whole frame period
        out["cast"].append(spent[0] * 1e3)
        out["packets"].append(spent[1] * 1e3)
        out["step"].append(stepped * 1e3)
        out["bare32"].append(bare32)
        out["bare1"].append(bare1)
    return out


def main() -> None:
    """Prints a table of ms per frame."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=30)
    args = parser.parse_args()
    res = _run(args.frames)

    def row(label: str, values: list[float]) -> None:
        print(
            f"{label:<48}{statistics.median(values):>8.2f}{np.percentile(values, 90):>8.2f}"
            f"{min(values):>8.2f}"
        )

    print(f"OS1-64 512x10 in the 8 x 22 m room with 4 obstacles, {args.frames} frames, ms per frame")
    print(f"{'stage':<48}{'median':>8}{'p90':>8}{'min':>8}")
    row("bare mj_multiRay, 1 call x 32768 rays", res["bare1"])
    row("bare mj_multiRay, 32 calls x 1024 rays", res["bare32"])
    row("advance(), emit_packets=False (cast + frame)", res["cast"])
    row("advance(), emit_packets=True (+ 32 packets)", res["packets"])
    row(
        "  paired difference: packet building",
        [b - a for a, b in zip(res["cast"], res["packets"], strict=True)],
    )
    row("mj_step x 100 (reference)", res["step"])


if __name__ == "__main__":
    main()
