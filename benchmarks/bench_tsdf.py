"""Timing of the local TSDF: integrate (fast on 1 and N threads, an older kernel, the reference), recenter, binarize.

Usage:
    .venv/bin/python benchmarks/bench_tsdf.py [--runs 500] [--cpus 0,1] [--reference-runs 3]
        [--baseline-rev REV | --no-baseline] [--json out.json]

One 64 x 512 scan (the simulator's +-22.5 deg OS1 geometry, from ouster-sdk metadata) of an analytic room with
pillars, integrated into the default 64 x 64 x 16 grid. The pose changes every run (yaw sweep plus a little
roll/pitch), so the full per-voxel projection is redone each time, as in flight. The fast integration is timed
on one thread and on every allowed core in the same run, interleaved scan by scan so that a change in the
machine's load affects both alike; the speed-up is their ratio.

The baseline is the TSDF of an older revision (default: the last one with the scalar per-voxel kernel), taken
from git (``git show REV:onboard/perception/...``) into a temporary package, so no old code stays in the tree.
It is timed on one thread, interleaved with the current kernel scan by scan, on the same scans, and its grid is
checked against the current one (same weights, distances within 1e-5 m). Its first run compiles it (numba
caches it under the system's temporary directory for the next run).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numba
import numpy as np
import ouster.sdk.core as core

from onboard.perception import LidarGeometry, LocalTsdf, TsdfConfig, binarize
from onboard.perception.tsdf_reference import TsdfReference

# The last revision whose TSDF projects voxel by voxel in scalar code (about 2 ms a scan on one thread).
_DEFAULT_BASELINE_REV = "41ba541"
_REPO = Path(__file__).resolve().parents[1]


def _sim_metadata_json() -> str:
    info = core.SensorInfo.from_default(core.LidarMode("512x10"))
    meta = json.loads(info.to_json_string())
    meta["beam_intrinsics"]["beam_altitude_angles"] = list(np.linspace(22.5, -22.5, 64))
    meta["beam_intrinsics"]["beam_azimuth_angles"] = [0.0] * 64
    return json.dumps(meta)


def _sim_geometry() -> LidarGeometry:
    return LidarGeometry.from_metadata_json(_sim_metadata_json())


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


def _load_baseline(rev: str) -> ModuleType:
    """The ``onboard.perception`` TSDF, its kernels and LiDAR geometry of git revision ``rev``, as a temporary package.

    Revisions before ``tsdf_kernels.py`` existed kept the kernels in ``tsdf.py``; from it on, the revision's own
    kernels are taken too (imported from the tree, they would time the current kernels twice).

    Raises:
        RuntimeError: when git cannot produce the files (not a git checkout, unknown revision).
    """
    name = f"latentpilot_tsdf_baseline_{rev}"
    root = Path(tempfile.gettempdir()) / "latentpilot_bench_tsdf"
    pkg = root / name
    pkg.mkdir(parents=True, exist_ok=True)
    for module in ("tsdf", "lidar_geometry", "tsdf_kernels"):
        try:
            text = subprocess.run(
                ["git", "show", f"{rev}:onboard/perception/{module}.py"],
                cwd=_REPO, check=True, capture_output=True, text=True,
            ).stdout  # fmt: skip
        except (OSError, subprocess.CalledProcessError) as exc:
            if module == "tsdf_kernels":  # an older revision: its kernels are in its tsdf.py
                continue
            raise RuntimeError(f"git show {rev}:onboard/perception/{module}.py failed: {exc}") from exc
        for sibling in ("lidar_geometry", "tsdf_kernels"):
            text = text.replace(f"onboard.perception.{sibling}", f"{name}.{sibling}")
        target = pkg / f"{module}.py"
        # Rewrite only on change: numba's on-disk cache is keyed on the file's modification time.
        if not target.exists() or target.read_text(encoding="utf-8") != text:
            target.write_text(text, encoding="utf-8")
    (pkg / "__init__.py").touch()
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    importlib.import_module(f"{name}.lidar_geometry")
    return importlib.import_module(f"{name}.tsdf")


def _stats_ms(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e3
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "min_ms": float(a.min()),
            "n": int(a.size)}  # fmt: skip


Scan = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(position ENU m, quaternion w x y z, range image m) of one benchmark scan."""

_N_POSES = 16


def _parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=500)
    parser.add_argument("--reference-runs", type=int, default=3)
    parser.add_argument("--cpus", type=str, default=None, help="pin the process to these cores, e.g. 0,1")
    parser.add_argument("--json", type=str, default=None, help="also write the results here")
    parser.add_argument(
        "--baseline-rev",
        type=str,
        default=_DEFAULT_BASELINE_REV,
        help="git revision whose TSDF kernel is timed beside the current one (one thread)",
    )
    parser.add_argument("--no-baseline", action="store_true", help="do not time an older revision's kernel")
    return parser.parse_args(argv)


def _scans(geom: LidarGeometry) -> list[Scan]:
    """The benchmark's scans: a yaw sweep with a little roll and pitch, moving slowly across the room."""
    poses = []
    for n in range(_N_POSES):
        pos = np.array([0.3 + 0.05 * n, -0.2 + 0.03 * n, 0.1])
        rot, quat = _rot(0.05 * math.sin(n), 0.04 * math.cos(n), 2 * math.pi * n / _N_POSES)
        poses.append((pos, quat, _room_scan(geom, pos, rot)))
    return poses


def _machine(first_call_s: float) -> dict[str, object]:
    """The machine's description, which the results start with."""
    try:
        threading_layer = numba.threading_layer()
    except ValueError:  # one allowed core: only the single-threaded kernel ran, no thread pool started
        threading_layer = "not started"
    return {
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)),
        "numba_threading_layer": threading_layer,
        "first_call_s": first_call_s,
    }


def _baseline_tsdf(rev: str, first: Scan, results: dict[str, object]) -> tuple[Any, Any]:
    """(TSDF, geometry) of revision ``rev``, its first scan integrated; (None, None) when it cannot be loaded."""
    try:
        old = _load_baseline(rev)
        old_lg = sys.modules[old.__name__.rsplit(".", 1)[0] + ".lidar_geometry"]
        baseline_geom = old_lg.LidarGeometry.from_metadata_json(_sim_metadata_json())
        baseline = old.LocalTsdf(old.TsdfConfig(), threads=1)
        t0 = time.perf_counter()
        baseline.integrate(first[2], baseline_geom, first[0], first[1])
        results["baseline_rev"] = rev
        results["baseline_first_call_s"] = time.perf_counter() - t0
    except Exception as exc:  # a benchmark without its baseline still reports the current figures
        print(f"baseline {rev} not timed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return None, None
    return baseline, baseline_geom


def _check_baseline_grid(
    cfg: TsdfConfig, geom: LidarGeometry, baseline: Any, baseline_geom: Any, poses: list[Scan],
    results: dict[str, object],
) -> None:  # fmt: skip
    """The grids must agree before their timings mean anything: a few scans into fresh grids of both kernels."""
    fresh, fresh_old = LocalTsdf(cfg, threads=1), type(baseline)(type(baseline.config)(), threads=1)
    for pos, quat, scan in poses[:4]:
        fresh.integrate(scan, geom, pos, quat)
        fresh_old.integrate(scan, baseline_geom, pos, quat)
    same_weights = bool(np.array_equal(fresh.weights(), fresh_old.weights()))
    max_dist_diff = float(np.max(np.abs(fresh.distances_m() - fresh_old.distances_m())))
    results["baseline_same_weights"] = same_weights
    results["baseline_max_distance_diff_m"] = max_dist_diff
    if not same_weights or max_dist_diff > 1e-5:
        print("WARNING: the baseline kernel's grid differs from the current one", file=sys.stderr)


def _time_integration(
    tsdf: LocalTsdf, parallel: LocalTsdf, baseline: Any, baseline_geom: Any, geom: LidarGeometry,
    poses: list[Scan], args: argparse.Namespace, results: dict[str, object],
) -> None:  # fmt: skip
    """The fast kernel on one thread and on N, and the baseline's, interleaved scan by scan."""
    samples: list[float] = []
    samples_parallel: list[float] = []
    samples_baseline: list[float] = []
    for n in range(args.runs):
        pos, quat, scan = poses[n % _N_POSES]
        t0 = time.perf_counter()
        tsdf.integrate(scan, geom, pos, quat)
        t1 = time.perf_counter()
        parallel.integrate(scan, geom, pos, quat)
        t2 = time.perf_counter()
        if baseline is not None:
            baseline.integrate(scan, baseline_geom, pos, quat)
            samples_baseline.append(time.perf_counter() - t2)
        samples_parallel.append(t2 - t1)
        samples.append(t1 - t0)
    results["integrate_fast"] = _stats_ms(samples)
    results[f"integrate_fast_{parallel.threads}_threads"] = _stats_ms(samples_parallel)
    results["parallel_speedup_median"] = float(np.median(samples) / np.median(samples_parallel))
    if baseline is not None:
        results[f"integrate_baseline_{args.baseline_rev}"] = _stats_ms(samples_baseline)
        results["speedup_vs_baseline_median"] = float(np.median(samples_baseline) / np.median(samples))


def _time_deskew(tsdf: LocalTsdf, geom: LidarGeometry, first: Scan, runs: int) -> dict[str, float]:
    """De-skew: per-column poses (a 0.5 m / 10 deg sweep across the scan)."""
    frac = (np.arange(geom.columns) + 0.5) / geom.columns
    pos0, quat0, scan0 = first
    col_pos = pos0 + np.outer(frac - 0.5, [0.5, 0.0, 0.0])
    col_quat = np.stack([_rot(0.0, 0.0, math.radians(10) * (f - 0.5))[1] for f in frac])
    tsdf.integrate(scan0, geom, pos0, quat0, col_pos, col_quat)
    samples = []
    for _ in range(max(runs // 5, 20)):
        t0 = time.perf_counter()
        tsdf.integrate(scan0, geom, pos0, quat0, col_pos, col_quat)
        samples.append(time.perf_counter() - t0)
    return _stats_ms(samples)


def _time_reference(cfg: TsdfConfig, geom: LidarGeometry, poses: list[Scan], runs: int) -> dict[str, float]:
    ref = TsdfReference(cfg)
    samples = []
    for n in range(runs):
        pos, quat, scan = poses[n % _N_POSES]
        t0 = time.perf_counter()
        ref.integrate(scan, geom, pos, quat)
        samples.append(time.perf_counter() - t0)
    return _stats_ms(samples)


def _time_recenter(tsdf: LocalTsdf, runs: int) -> dict[str, float]:
    """Alternates between two positions one voxel apart on every axis, so every call shifts."""
    a, b = np.array([0.05, 0.05, 0.05]), np.array([0.25, 0.25, 0.25])
    tsdf.recenter(a)
    samples = []
    for n in range(runs):
        t0 = time.perf_counter()
        tsdf.recenter(b if n % 2 == 0 else a)
        samples.append(time.perf_counter() - t0)
    return _stats_ms(samples)


def _time_binarize(tsdf: LocalTsdf, cfg: TsdfConfig, runs: int) -> dict[str, float]:
    out = np.empty(cfg.grid_shape_zyx, dtype=np.uint8)
    d, w = tsdf.distances_m(), tsdf.weights()
    binarize(d, w, out=out)
    samples = []
    for _ in range(runs):
        t0 = time.perf_counter()
        binarize(d, w, cfg.occupancy_threshold_m, out=out)
        samples.append(time.perf_counter() - t0)
    return _stats_ms(samples)


def _print_results(results: dict[str, object]) -> None:
    for key, value in results.items():
        if isinstance(value, dict):
            print(f"{key:28s} median {value['median_ms']:9.3f} ms   p99 {value['p99_ms']:9.3f} ms   "
                  f"min {value['min_ms']:9.3f} ms   (n={value['n']})")  # fmt: skip
        else:
            print(f"{key:28s} {value}")


def main(argv: list[str] | None = None) -> None:
    """Runs every timing, prints the results (and writes them to ``--json``)."""
    args = _parse_args(argv)
    if args.cpus is not None:
        os.sched_setaffinity(0, {int(c) for c in args.cpus.split(",")})

    geom = _sim_geometry()
    cfg = TsdfConfig()
    poses = _scans(geom)
    tsdf = LocalTsdf(cfg, threads=1)
    t0 = time.perf_counter()
    tsdf.integrate(poses[0][2], geom, poses[0][0], poses[0][1])  # compile or load the numba cache
    first_call_s = time.perf_counter() - t0
    parallel = LocalTsdf(cfg, threads=min(int(numba.config.NUMBA_NUM_THREADS), len(os.sched_getaffinity(0))))
    parallel.integrate(poses[0][2], geom, poses[0][0], poses[0][1])  # start numba's thread pool

    results = _machine(first_call_s)
    baseline: Any = None
    baseline_geom: Any = None
    if not args.no_baseline:
        baseline, baseline_geom = _baseline_tsdf(args.baseline_rev, poses[0], results)
    if baseline is not None:
        _check_baseline_grid(cfg, geom, baseline, baseline_geom, poses, results)
    _time_integration(tsdf, parallel, baseline, baseline_geom, geom, poses, args, results)
    results["integrate_fast_deskew"] = _time_deskew(tsdf, geom, poses[0], args.runs)
    results["integrate_reference"] = _time_reference(cfg, geom, poses, args.reference_runs)
    results["recenter_shift_1_voxel_xyz"] = _time_recenter(tsdf, args.runs)
    results["binarize"] = _time_binarize(tsdf, cfg, args.runs)

    _print_results(results)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
