"""Timing of the local TSDF: integrate (fast on 1 and N threads, and reference), recenter, binarize.

Usage:
    .venv/bin/python benchmarks/bench_tsdf.py [--runs 500] [--cpus 0,1] [--reference-runs 3] [--json out.json]

One 64 x 512 scan (the simulator's +-22.5 deg OS1 geometry, from ouster-sdk metadata) of an analytic room with
pillars, integrated into the default 64 x 64 x 16 grid. The pose changes every run (yaw sweep plus a little
roll/pitch), so the full per-voxel projection is redone each time, as in flight. The fast integration is timed
on one thread and on every allowed core in the same run, interleaved scan by scan so that a change in the
machine's load affects both alike; the speed-up is their ratio.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time

import numba
import numpy as np
import ouster.sdk.core as core

from onboard.perception import LidarGeometry, LocalTsdf, TsdfConfig, binarize
from onboard.perception.tsdf_reference import TsdfReference


def _sim_geometry() -> LidarGeometry:
    info = core.SensorInfo.from_default(core.LidarMode("512x10"))
    meta = json.loads(info.to_json_string())
    meta["beam_intrinsics"]["beam_altitude_angles"] = list(np.linspace(22.5, -22.5, 64))
    meta["beam_intrinsics"]["beam_azimuth_angles"] = [0.0] * 64
    return LidarGeometry.from_metadata_json(json.dumps(meta))


def _rot(roll: float, pitch: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """(matrix, quaternion w x y z) of Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))  # fmt: skip
    m = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    m = m @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    hr, hp, hy = roll / 2, pitch / 2, yaw / 2
    q = np.array(
        [
            math.cos(hr) * math.cos(hp) * math.cos(hy) + math.sin(hr) * math.sin(hp) * math.sin(hy),
            math.sin(hr) * math.cos(hp) * math.cos(hy) - math.cos(hr) * math.sin(hp) * math.sin(hy),
            math.cos(hr) * math.sin(hp) * math.cos(hy) + math.sin(hr) * math.cos(hp) * math.sin(hy),
            math.cos(hr) * math.cos(hp) * math.sin(hy) - math.sin(hr) * math.sin(hp) * math.cos(hy),
        ]
    )
    return m, q


def _room_scan(geom: LidarGeometry, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Range image of an 8 x 22 m room (floor, ceiling) with two pillars, by analytic ray casting."""
    o = geom.ray_origins_sensor_m.reshape(-1, 3) @ rot.T + pos
    d = geom.ray_directions_sensor.reshape(-1, 3) @ rot.T
    best = np.full(o.shape[0], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, bounds in ((0, (-4.0, 4.0)), (1, (-11.0, 11.0)), (2, (-1.5, 3.0))):
            for b in bounds:
                t = (b - o[:, axis]) / d[:, axis]
                best = np.where((t > 0) & (t < best), t, best)
        for cx, cy, r in ((2.0, 3.0, 1.5), (-2.0, -4.0, 1.0)):
            ox, oy = o[:, 0] - cx, o[:, 1] - cy
            a = d[:, 0] ** 2 + d[:, 1] ** 2
            b = 2 * (ox * d[:, 0] + oy * d[:, 1])
            disc = b * b - 4 * a * (ox**2 + oy**2 - r * r)
            t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
            best = np.where((disc > 0) & (t > 0) & (t < best), t, best)
    best[~np.isfinite(best)] = 0.0
    noise = np.random.default_rng(0).normal(0.0, 0.02, best.shape)  # a few cm, as the simulator
    return np.where(best > 0, best + noise, 0.0).reshape(geom.rows, geom.columns).astype(np.float32)


def _stats_ms(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e3
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "min_ms": float(a.min()),
            "n": int(a.size)}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=500)
    parser.add_argument("--reference-runs", type=int, default=3)
    parser.add_argument("--cpus", type=str, default=None, help="pin the process to these cores, e.g. 0,1")
    parser.add_argument("--json", type=str, default=None, help="also write the results here")
    args = parser.parse_args()
    if args.cpus is not None:
        os.sched_setaffinity(0, {int(c) for c in args.cpus.split(",")})

    geom = _sim_geometry()
    cfg = TsdfConfig()
    n_poses = 16
    poses = []
    for n in range(n_poses):
        pos = np.array([0.3 + 0.05 * n, -0.2 + 0.03 * n, 0.1])
        rot, quat = _rot(0.05 * math.sin(n), 0.04 * math.cos(n), 2 * math.pi * n / n_poses)
        poses.append((pos, quat, _room_scan(geom, pos, rot)))

    tsdf = LocalTsdf(cfg, threads=1)
    t0 = time.perf_counter()
    tsdf.integrate(poses[0][2], geom, poses[0][0], poses[0][1])  # compile or load the numba cache
    first_call_s = time.perf_counter() - t0
    parallel = LocalTsdf(cfg, threads=min(int(numba.config.NUMBA_NUM_THREADS), len(os.sched_getaffinity(0))))
    parallel.integrate(poses[0][2], geom, poses[0][0], poses[0][1])  # start numba's thread pool

    results: dict[str, object] = {
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)),
        "numba_threading_layer": numba.threading_layer(),
        "first_call_s": first_call_s,
    }
    samples: list[float] = []
    samples_parallel: list[float] = []
    for n in range(args.runs):
        pos, quat, scan = poses[n % n_poses]
        t0 = time.perf_counter()
        tsdf.integrate(scan, geom, pos, quat)
        t1 = time.perf_counter()
        parallel.integrate(scan, geom, pos, quat)
        samples_parallel.append(time.perf_counter() - t1)
        samples.append(t1 - t0)
    results["integrate_fast"] = _stats_ms(samples)
    results[f"integrate_fast_{parallel.threads}_threads"] = _stats_ms(samples_parallel)
    results["parallel_speedup_median"] = float(np.median(samples) / np.median(samples_parallel))

    # De-skew: per-column poses (a 0.5 m / 10 deg sweep across the scan).
    frac = (np.arange(geom.columns) + 0.5) / geom.columns
    pos0, quat0, scan0 = poses[0]
    col_pos = pos0 + np.outer(frac - 0.5, [0.5, 0.0, 0.0])
    col_quat = np.stack([_rot(0.0, 0.0, math.radians(10) * (f - 0.5))[1] for f in frac])
    tsdf.integrate(scan0, geom, pos0, quat0, col_pos, col_quat)
    samples = []
    for _ in range(max(args.runs // 5, 20)):
        t0 = time.perf_counter()
        tsdf.integrate(scan0, geom, pos0, quat0, col_pos, col_quat)
        samples.append(time.perf_counter() - t0)
    results["integrate_fast_deskew"] = _stats_ms(samples)

    ref = TsdfReference(cfg)
    samples = []
    for n in range(args.reference_runs):
        pos, quat, scan = poses[n % n_poses]
        t0 = time.perf_counter()
        ref.integrate(scan, geom, pos, quat)
        samples.append(time.perf_counter() - t0)
    results["integrate_reference"] = _stats_ms(samples)

    # Recenter: alternate between two positions one voxel apart on every axis, so every call shifts.
    a, b = np.array([0.05, 0.05, 0.05]), np.array([0.25, 0.25, 0.25])
    tsdf.recenter(a)
    samples = []
    for n in range(args.runs):
        t0 = time.perf_counter()
        tsdf.recenter(b if n % 2 == 0 else a)
        samples.append(time.perf_counter() - t0)
    results["recenter_shift_1_voxel_xyz"] = _stats_ms(samples)

    out = np.empty(cfg.grid_shape_zyx, dtype=np.uint8)
    d, w = tsdf.distances_m(), tsdf.weights()
    binarize(d, w, out=out)
    samples = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        binarize(d, w, cfg.occupancy_threshold_m, out=out)
        samples.append(time.perf_counter() - t0)
    results["binarize"] = _stats_ms(samples)

    for key, value in results.items():
        if isinstance(value, dict):
            print(f"{key:28s} median {value['median_ms']:9.3f} ms   p99 {value['p99_ms']:9.3f} ms   "
                  f"min {value['min_ms']:9.3f} ms   (n={value['n']})")  # fmt: skip
        else:
            print(f"{key:28s} {value}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
