"""The compiled kernels of the privileged expert's planner and tracker (``training.expert.rrg``).

They redo the planner's numpy formulas (kept in the tests as the reference) step by step, in numpy's order, so
that the answers are the same bits as theirs (``tests/training/test_expert_rrg.py``). They sit
in one file on purpose: numba's on-disk cache of a kernel only notices changes to the kernel's own file, so a
kernel calling one from another file could go on running the old callee after an edit.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

_DIM = 3
TERMINAL_EPS_M = 0.01
"""How far below its own clearance a terminal's edges may start (``rrg.relaxed_clearance``), m."""


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nmin(a: float, b: float) -> float:
    """np.minimum of two floats: NaN if either is NaN."""
    return a if a < b or a != a else b


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nmax(a: float, b: float) -> float:
    """np.maximum of two floats: NaN if either is NaN."""
    return a if a > b or a != a else b


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _norm3(x: float, y: float, z: float) -> float:
    """np.linalg.norm of a 3-vector (a row of an (N, 3) array, or a single vector)."""
    return math.sqrt((x * x + y * y) + z * z)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _signed_distance_point(
    x: float,
    y: float,
    z: float,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> float:
    """Signed distance of one point to the nearest primitive (`GroupedSignedDistance`)."""
    out = math.inf
    if len(floor_z):
        out = _nmin(out, z - floor_z[0])
    for k in range(boxes.shape[0]):
        dx = x - boxes[k, 0]
        dy = y - boxes[k, 1]
        c = boxes[k, 6]
        s = boxes[k, 7]
        qx = abs(c * dx + s * dy) - boxes[k, 3]
        qy = abs(c * dy - s * dx) - boxes[k, 4]
        qz = abs(z - boxes[k, 2]) - boxes[k, 5]
        inside = _nmin(_nmax(_nmax(qx, qy), qz), 0.0)
        qx = _nmax(qx, 0.0)
        qy = _nmax(qy, 0.0)
        qz = _nmax(qz, 0.0)
        out = _nmin(out, math.sqrt(qx * qx + qy * qy + qz * qz) + inside)
    for k in range(cyls.shape[0]):
        d_rad = math.hypot(x - cyls[k, 0], y - cyls[k, 1]) - cyls[k, 3]
        d_ax = abs(z - cyls[k, 2]) - cyls[k, 4]
        sd = math.hypot(_nmax(d_rad, 0.0), _nmax(d_ax, 0.0)) + _nmin(_nmax(d_rad, d_ax), 0.0)
        out = _nmin(out, sd)
    for k in range(spheres.shape[0]):
        out = _nmin(out, _norm3(x - spheres[k, 0], y - spheres[k, 1], z - spheres[k, 2]) - spheres[k, 3])
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _clearance_point(
    x: float,
    y: float,
    z: float,
    lo: FloatArray,
    hi: FloatArray,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> float:
    """`ClearanceChecker.clearance_m` of one point: the signed distance capped by the interior box faces."""
    to_lo = _nmin(_nmin(x - lo[0], y - lo[1]), z - lo[2])
    to_hi = _nmin(_nmin(hi[0] - x, hi[1] - y), hi[2] - z)
    return _nmin(_signed_distance_point(x, y, z, floor_z, boxes, cyls, spheres), _nmin(to_lo, to_hi))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _signed_distance_kernel(
    pts: FloatArray, floor_z: FloatArray, boxes: FloatArray, cyls: FloatArray, spheres: FloatArray
) -> FloatArray:
    """`GroupedSignedDistance.__call__`."""
    out = np.empty(pts.shape[0])
    for i in range(pts.shape[0]):
        out[i] = _signed_distance_point(pts[i, 0], pts[i, 1], pts[i, 2], floor_z, boxes, cyls, spheres)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _clearance_kernel(
    pts: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> FloatArray:
    """`ClearanceChecker.clearance_m`."""
    out = np.empty(pts.shape[0])
    for i in range(pts.shape[0]):
        out[i] = _clearance_point(pts[i, 0], pts[i, 1], pts[i, 2], lo, hi, floor_z, boxes, cyls, spheres)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _segment_free(
    ax: float,
    ay: float,
    az: float,
    bx: float,
    by: float,
    bz: float,
    margin: float,
    use_a: bool,
    a_cl: float,
    use_b: bool,
    b_cl: float,
    step: float,
    rate: float,
    lo: FloatArray,
    hi: FloatArray,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> bool:
    """One segment of `ClearanceChecker.segments_free`: every sample point keeps its required clearance."""
    dx = bx - ax
    dy = by - ay
    dz = bz - az
    length = _norm3(dx, dy, dz)
    count = max(2, math.ceil(length / step) + 1)
    for j in range(count):
        t = j / (count - 1)
        need = margin
        if use_a:
            need = _nmin(need, a_cl + rate * t * length)
        if use_b:
            need = _nmin(need, b_cl + rate * (1.0 - t) * length)
        cl = _clearance_point(ax + t * dx, ay + t * dy, az + t * dz, lo, hi, floor_z, boxes, cyls, spheres)
        if not cl >= need:
            return False
    return True


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _segments_free_kernel(
    a: FloatArray,
    b: FloatArray,
    margin: float,
    a_cl: FloatArray,
    b_cl: FloatArray,
    step: float,
    rate: float,
    lo: FloatArray,
    hi: FloatArray,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> BoolArray:
    """`ClearanceChecker.segments_free` (a: 1 or M rows; allowances: 0, 1 or M values)."""
    m = b.shape[0]
    out = np.empty(m, dtype=np.bool_)
    for i in range(m):
        ia = i if a.shape[0] > 1 else 0
        la = a_cl[i if len(a_cl) > 1 else 0] if len(a_cl) else 0.0
        lb = b_cl[i if len(b_cl) > 1 else 0] if len(b_cl) else 0.0
        out[i] = _segment_free(
            a[ia, 0],
            a[ia, 1],
            a[ia, 2],
            b[i, 0],
            b[i, 1],
            b[i, 2],
            margin,
            len(a_cl) > 0,
            la,
            len(b_cl) > 0,
            lb,
            step,
            rate,
            lo,
            hi,
            floor_z,
            boxes,
            cyls,
            spheres,
        )
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _connection_radius(gamma: float, n: int, steer: float) -> float:
    """r = min(gamma (log n / n)^(1/3), eta) of eq. 4.24 (eta alone below two vertices); libm's log and pow."""
    return steer if n < 2 else min(gamma * (math.log(n) / n) ** (1.0 / _DIM), steer)


# The parts of `_grow_kernel`, one step of a sample each. Same flags as the kernel (numpy's error model, no
# fast-math), so each one computes what the kernel's own body did, in the same order.


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nearest_vertex(verts: FloatArray, n: int, rx: float, ry: float, rz: float) -> tuple[int, float]:
    """Nearest of the first n vertices to (rx, ry, rz) and its distance: np.argmin over the row norms (the first
    of equal ones)."""
    i_nearest = 0
    dist = math.inf
    for i in range(n):
        d = _norm3(verts[i, 0] - rx, verts[i, 1] - ry, verts[i, 2] - rz)
        if i == 0 or d < dist:
            i_nearest, dist = i, d
    return i_nearest, dist


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _near_vertices(
    verts: FloatArray, n: int, i_nearest: int, nx: float, ny: float, nz: float, radius: float, near: IntArray
) -> int:
    """Writes the vertices other than ``i_nearest`` within ``radius`` of the new one into ``near``; their count."""
    n_near = 0
    for i in range(n):
        if i != i_nearest and _norm3(verts[i, 0] - nx, verts[i, 1] - ny, verts[i, 2] - nz) <= radius:
            near[n_near] = i
            n_near += 1
    return n_near


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _check_edges(
    nx: float,
    ny: float,
    nz: float,
    verts: FloatArray,
    allowance: FloatArray,
    i_nearest: int,
    near: IntArray,
    n_near: int,
    ok: BoolArray,
    margin: float,
    new_cl: float,
    step: float,
    rate: float,
    lo: FloatArray,
    hi: FloatArray,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> bool:
    """Whether each edge from the new vertex is free (``ok[0]``: to the nearest, then to each near vertex);
    returns ``ok[0]`` (when it is False, the others are not checked)."""
    for c in range(n_near + 1):
        i = i_nearest if c == 0 else near[c - 1]
        end_cl = allowance[i]
        # NaN allowance means "no allowance": the margin, which makes min() a no-op.
        if end_cl != end_cl:
            end_cl = margin
        ok[c] = _segment_free(
            nx,
            ny,
            nz,
            verts[i, 0],
            verts[i, 1],
            verts[i, 2],
            margin,
            True,
            new_cl,
            True,
            end_cl,
            step,
            rate,
            lo,
            hi,
            floor_z,
            boxes,
            cyls,
            spheres,
        )
        if c == 0 and not ok[0]:
            break
    return ok[0]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _add_vertex(
    nx: float,
    ny: float,
    nz: float,
    reaches_goal: bool,
    goal_ok: bool,
    goal: FloatArray,
    goal_cl: float,
    verts: FloatArray,
    allowance: FloatArray,
    n: int,
    edges: IntArray,
    n_edges: int,
    goal_index: int,
    i_nearest: int,
    near: IntArray,
    n_near: int,
    ok: BoolArray,
) -> tuple[int, int, int, IntArray]:
    """Adds the new vertex, its free edges and (``goal_ok``) the goal joined to it; returns (n, n_edges,
    goal_index, edges), edges reallocated when it filled up."""
    if n + (2 if goal_ok else 1) > verts.shape[0]:
        raise RuntimeError("RRG vertex buffer full")
    if n_edges + n_near + 2 > edges.shape[0]:
        grown = np.empty((2 * edges.shape[0] + n_near + 2, 2), dtype=np.int64)
        grown[:n_edges] = edges[:n_edges]
        edges = grown
    j = n
    verts[j, 0], verts[j, 1], verts[j, 2] = nx, ny, nz
    allowance[j] = goal_cl if reaches_goal else math.nan
    n += 1
    if reaches_goal:
        goal_index = j
    for c in range(n_near + 1):
        if ok[c]:
            edges[n_edges, 0] = i_nearest if c == 0 else near[c - 1]
            edges[n_edges, 1] = j
            n_edges += 1
    if goal_ok:
        verts[n, 0], verts[n, 1], verts[n, 2] = goal[0], goal[1], goal[2]
        allowance[n] = goal_cl
        goal_index = n
        edges[n_edges, 0] = j
        edges[n_edges, 1] = n
        n_edges += 1
        n += 1
    return n, n_edges, goal_index, edges


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _grow_kernel(
    pool: FloatArray,
    pool_bias: BoolArray,
    goal: FloatArray,
    verts: FloatArray,
    allowance: FloatArray,
    n: int,
    edges: IntArray,
    n_edges: int,
    goal_index: int,
    drawn: int,
    margin: float,
    goal_cl: float,
    gamma: float,
    steer: float,
    min_samples: int,
    max_samples: int,
    step: float,
    rate: float,
    lo: FloatArray,
    hi: FloatArray,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> tuple[int, int, int, int, IntArray]:
    """The sample loop of `RRGPlanner._grow` over one batch's pool; returns (n, n_edges, goal_index, drawn,
    edges), edges reallocated when it filled up."""
    near = np.empty(verts.shape[0], dtype=np.int64)
    ok = np.empty(verts.shape[0] + 1, dtype=np.bool_)
    for k in range(pool.shape[0]):
        if k > 0 and (drawn >= max_samples or (goal_index >= 0 and drawn >= min_samples)):
            break
        drawn += 1
        is_bias = pool_bias[k]
        if is_bias:
            if goal_index >= 0:
                continue
            rx, ry, rz = goal[0], goal[1], goal[2]
        else:
            rx, ry, rz = pool[k, 0], pool[k, 1], pool[k, 2]
        i_nearest, dist = _nearest_vertex(verts, n, rx, ry, rz)
        if dist < 1e-9:
            continue
        reaches_goal = is_bias and dist <= steer
        if reaches_goal:
            nx, ny, nz = goal[0], goal[1], goal[2]
        else:
            f = min(steer, dist) / dist
            vx, vy, vz = verts[i_nearest, 0], verts[i_nearest, 1], verts[i_nearest, 2]
            nx, ny, nz = vx + f * (rx - vx), vy + f * (ry - vy), vz + f * (rz - vz)
        radius = _connection_radius(gamma, n, steer)
        n_near = _near_vertices(verts, n, i_nearest, nx, ny, nz, radius, near)
        # The goal joins the graph as soon as a new vertex sees it within eta.
        try_goal = (
            goal_index < 0 and not reaches_goal and _norm3(goal[0] - nx, goal[1] - ny, goal[2] - nz) <= steer
        )
        new_cl = goal_cl if reaches_goal else margin
        if not _check_edges(
            nx, ny, nz, verts, allowance, i_nearest, near, n_near, ok, margin, new_cl, step, rate, lo, hi,
            floor_z, boxes, cyls, spheres,
        ):  # fmt: skip
            continue
        goal_ok = try_goal and _segment_free(
            nx, ny, nz, goal[0], goal[1], goal[2], margin, True, new_cl, True, goal_cl, step, rate, lo, hi,
            floor_z, boxes, cyls, spheres,
        )  # fmt: skip
        n, n_edges, goal_index, edges = _add_vertex(
            nx, ny, nz, reaches_goal, goal_ok, goal, goal_cl, verts, allowance, n, edges, n_edges, goal_index,
            i_nearest, near, n_near, ok,
        )  # fmt: skip
    return n, n_edges, goal_index, drawn, edges


# ------------------------------------------------------------------- route kernels (training.expert.expert)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def route_locate(
    points: FloatArray, cum_m: FloatArray, segment: int, px: float, py: float, pz: float
) -> tuple[int, float, float, float, float]:
    """Closest point on a route's segments from ``segment`` on: (segment, x, y, z, arc length).

    The kernel of `training.expert.expert` ``_Route.locate``: each segment's parameter is the clipped
    projection ``dot(p - a, ab) / max(dot(ab, ab), 1e-12)`` (numpy's einsum order), the first segment of the
    least distance wins (np.argmin).
    """
    best_i = -1
    best_d = math.inf
    best_t = 0.0
    best_denom = 1.0
    bx = by = bz = 0.0
    for s in range(segment, points.shape[0] - 1):
        ax, ay, az = points[s, 0], points[s, 1], points[s, 2]
        abx, aby, abz = points[s + 1, 0] - ax, points[s + 1, 1] - ay, points[s + 1, 2] - az
        denom = _nmax((abx * abx + abz * abz) + aby * aby, 1e-12)
        pax, pay, paz = px - ax, py - ay, pz - az
        t = _nmin(_nmax(((pax * abx + paz * abz) + pay * aby) / denom, 0.0), 1.0)
        qx, qy, qz = ax + t * abx, ay + t * aby, az + t * abz
        d = _norm3(qx - px, qy - py, qz - pz)
        if best_i < 0 or d < best_d or (d != d and best_d == best_d):
            best_i, best_d, best_t, best_denom = s, d, t, denom
            bx, by, bz = qx, qy, qz
    sigma = cum_m[best_i] + best_t * math.sqrt(best_denom)
    return best_i, bx, by, bz, sigma


@numba.njit(cache=True, nogil=True, error_model="numpy")
def route_point_at(points: FloatArray, cum_m: FloatArray, sigma: float) -> tuple[float, float, float, int]:
    """Point at arc length sigma (clamped to the ends) and the segment it lies on: (x, y, z, segment).

    The tracker's carrot: the segment is np.searchsorted(cum, sigma, "right") - 1, clipped to the route.
    """
    length = cum_m[cum_m.shape[0] - 1]
    sigma = min(max(sigma, 0.0), length)
    after = 0  # searchsorted, side="right": how many arc lengths are <= sigma (they are non-decreasing)
    while after < cum_m.shape[0] and cum_m[after] <= sigma:
        after += 1
    seg = min(max(after - 1, 0), points.shape[0] - 2)
    seg_len = cum_m[seg + 1] - cum_m[seg]
    t = 0.0 if seg_len <= 0.0 else (sigma - cum_m[seg]) / seg_len
    x = points[seg, 0] + t * (points[seg + 1, 0] - points[seg, 0])
    y = points[seg, 1] + t * (points[seg + 1, 1] - points[seg, 1])
    z = points[seg, 2] + t * (points[seg + 1, 2] - points[seg, 2])
    return x, y, z, seg


@numba.njit(cache=True, nogil=True, error_model="numpy")
def route_track(
    points: FloatArray,
    cum_m: FloatArray,
    segment: int,
    p: FloatArray,
    v: FloatArray,
    margin: float,
    goal_cl: float,
    params: FloatArray,
    step: float,
    rate: float,
    lo: FloatArray,
    hi: FloatArray,
    floor_z: FloatArray,
    boxes: FloatArray,
    cyls: FloatArray,
    spheres: FloatArray,
) -> tuple[int, bool, FloatArray, FloatArray]:
    """The expert's command law on a route (``Expert._track``): (segment, valid, accel, target).

    Args:
        points: (K, 3) route.
        cum_m: (K,) arc length at each point.
        segment: Progress index (the vehicle is located on the segments from it on).
        p: (3,) position.
        v: (3,) velocity.
        margin: The route's margin.
        goal_cl: The route's relaxed clearance at its end.
        params: lookahead (m), v_max (m/s), goal braking deceleration (m/s^2), k_v (1/s), a_max (m/s^2),
            same-point distance (m).
        step: Segment check spacing.
        rate: Terminal recovery rate.
        lo: Interior min (geometry, see `ClearanceChecker.geometry`).
        hi: Interior max.
        floor_z: Floor height (0 or 1 values).
        boxes: Packed boxes.
        cyls: Packed cylinders.
        spheres: Packed spheres.

    Returns:
        The segment the vehicle is located on (the new progress, also when invalid), whether a route point
        ahead is visible, and the acceleration and target (zeros when invalid).
    """
    lookahead, v_max, brake = params[0], params[1], params[2]
    k_v, a_max, same = params[3], params[4], params[5]
    accel = np.zeros(3)
    target = np.zeros(3)
    px, py, pz = p[0], p[1], p[2]
    seg, qx, qy, qz, sigma = route_locate(points, cum_m, segment, px, py, pz)
    length = cum_m[cum_m.shape[0] - 1]
    remaining = length - sigma + _norm3(qx - px, qy - py, qz - pz)
    # relaxed_clearance (Python's min: the margin unless the clearance less epsilon is smaller).
    start_cl = min(
        margin, _clearance_point(px, py, pz, lo, hi, floor_z, boxes, cyls, spheres) - TERMINAL_EPS_M
    )
    if start_cl <= 0.0:
        return seg, False, accel, target
    cx, cy, cz, carrot_seg = route_point_at(points, cum_m, sigma + lookahead)
    # Candidates: the carrot, then the next route node when a corner lies between.
    n_cand = 1 if carrot_seg == seg else 2
    last = points.shape[0] - 1
    found = False
    for c in range(n_cand):
        if c == 0:
            ex, ey, ez = cx, cy, cz
        else:
            ex, ey, ez = points[seg + 1, 0], points[seg + 1, 1], points[seg + 1, 2]
        at_goal = _norm3(ex - points[last, 0], ey - points[last, 1], ez - points[last, 2]) <= same
        if _segment_free(
            px,
            py,
            pz,
            ex,
            ey,
            ez,
            margin,
            True,
            start_cl,
            True,
            goal_cl if at_goal else margin,
            step,
            rate,
            lo,
            hi,
            floor_z,
            boxes,
            cyls,
            spheres,
        ):
            target[0], target[1], target[2] = ex, ey, ez
            found = True
            break
    if not found:
        return seg, False, accel, target
    ox, oy, oz = target[0] - px, target[1] - py, target[2] - pz
    dist = _norm3(ox, oy, oz)
    speed = min(v_max, math.sqrt(2.0 * brake * max(remaining, 0.0)))
    if dist < same:
        dvx, dvy, dvz = 0.0, 0.0, 0.0
    else:
        dvx, dvy, dvz = speed * ox / dist, speed * oy / dist, speed * oz / dist
    ax, ay, az = k_v * (dvx - v[0]), k_v * (dvy - v[1]), k_v * (dvz - v[2])
    norm = _norm3(ax, ay, az)
    if norm > a_max:
        f = a_max / norm
        ax, ay, az = ax * f, ay * f, az * f
    accel[0], accel[1], accel[2] = ax, ay, az
    return seg, True, accel, target
