"""Analytic ray casting against a MuJoCo model's primitive geoms: the fast path of the simulated LiDAR.

``mujoco.mj_multiRay`` is general (meshes, height fields, any body layout) and stays the reference. The worlds
this project flies are made of planes, boxes, cylinders and spheres only, for which a ray's first hit has a
closed form. ``PrimitiveCaster`` evaluates exactly the closed forms MuJoCo's ``engine_ray.c`` evaluates, with
the same rules for which geoms a ray may hit (the excluded body, invisible geoms, geom groups, static geoms,
the distance cutoff) and the same answer for a ray that starts inside a solid (its exit point). What differs is
the loop order: geoms outside, rays inside, every branch written as a select, so the compiler vectorises the
inner loop over rays (SIMD lanes of rays against one geom), and a whole packet is one compiled call instead of
one Python call per packet plus numpy post-processing.

The answer agrees with ``mj_multiRay`` to floating-point rounding (``tests/sim_bridge/test_raycast.py`` checks
every beam of frames in every world kind, grazing rays, rays from inside solids, the floor and the ceiling);
``benchmarks/bench_lidar.py`` measures both casters on the same poses.

Geoms are read from ``MjData`` (``geom_xpos``, ``geom_xmat``) at every cast, so geoms on moving bodies are
cast where the kinematics put them, as ``mj_multiRay`` does. A model with a geom type the closed forms do not
cover (mesh, height field, capsule, ellipsoid, SDF) among the geoms the rays may hit is refused with
``UnsupportedGeomError``; ``SimulatedOusterLidar(caster="auto")`` then falls back to ``mj_multiRay``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import mujoco
import numba
import numpy as np
import numpy.typing as npt

__all__ = [
    "SUPPORTED_GEOM_TYPES",
    "PrimitiveCaster",
    "RayBundle",
    "UnsupportedGeomError",
    "analytic_packet",
    "cast_rays",
    "packet_ranges",
    "surface_normals",
]

# MuJoCo's mjtGeom values, as plain ints for the compiled kernels.
_PLANE: Final = int(mujoco.mjtGeom.mjGEOM_PLANE)
_SPHERE: Final = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_CYLINDER: Final = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_BOX: Final = int(mujoco.mjtGeom.mjGEOM_BOX)
SUPPORTED_GEOM_TYPES: Final = frozenset({_PLANE, _SPHERE, _CYLINDER, _BOX})
"""Geom types with a closed-form ray intersection here (plane, sphere, cylinder, box)."""

DEFAULT_CHUNK_RAYS: Final = 128
"""Rays per culling chunk: small enough that most geoms miss most chunks' cones, large enough to vectorise."""
# MuJoCo's mjMINVAL: the tolerance its ray code uses for "parallel" and for a vanishing discriminant.
_MINVAL: Final = 1e-15
_MAX_GROUP: Final = 5  # mjNGROUP - 1


class UnsupportedGeomError(ValueError):
    """The model has a geom the rays may hit whose type has no closed form in this caster."""


@numba.njit(cache=True, inline="always")
def _safe(v: float) -> float:
    """``v``, or +-mjMINVAL where it is smaller: keeps 1/v finite so that slab bounds never read 0 * inf."""
    return v if abs(v) > _MINVAL else (_MINVAL if v >= 0.0 else -_MINVAL)


@numba.njit(cache=True, inline="always")
def _first_crossing(t_near: float, t_far: float) -> float:
    """First non-negative crossing of a convex solid's surface given the ray's entry and exit parameters.

    A ray that starts inside the solid (entry behind it) reports its exit, as MuJoCo's ray functions do.
    """
    hit = (t_near <= t_far) & (t_far >= 0.0)
    t = t_near if t_near >= 0.0 else t_far
    return t if hit else -1.0


@numba.njit(cache=True, inline="always")
def _keep_nearer(
    i: int,
    t: float,
    g: int,
    dist: npt.NDArray[np.float64],
    geomid: npt.NDArray[np.int32],
) -> None:
    # Bitwise operators, not `and`/`or`: no short-circuit branches, so the ray loop stays vectorisable.
    # Ties go to the lower id, as mj_multiRay's loop over geoms in id order decides them.
    closer = (t >= 0.0) & ((dist[i] < 0.0) | (t < dist[i]) | ((t == dist[i]) & (g < geomid[i])))
    dist[i] = t if closer else dist[i]
    geomid[i] = g if closer else geomid[i]


@numba.njit(cache=True, fastmath={"contract"})
def cast_rays(
    pnt: npt.NDArray[np.float64],
    rot_world_sensor: npt.NDArray[np.float64],
    dirs_sensor_x: npt.NDArray[np.float64],
    dirs_sensor_y: npt.NDArray[np.float64],
    dirs_sensor_z: npt.NDArray[np.float64],
    chunk_axis_sensor: npt.NDArray[np.float64],
    chunk_cos: npt.NDArray[np.float64],
    chunk_sin: npt.NDArray[np.float64],
    chunk_size: int,
    geom_ids: npt.NDArray[np.int32],
    geom_types: npt.NDArray[np.int32],
    geom_xpos: npt.NDArray[np.float64],
    geom_xmat: npt.NDArray[np.float64],
    geom_size: npt.NDArray[np.float64],
    geom_rbound: npt.NDArray[np.float64],
    cutoff_m: float,
    dist: npt.NDArray[np.float64],
    geomid: npt.NDArray[np.int32],
    vec_world: npt.NDArray[np.float64],
) -> None:
    """Casts rays from one point against the candidate geoms; writes the nearest hit of each ray.

    Each solid is intersected as an interval along the ray (slabs for boxes, the quadratic for spheres and the
    round side of cylinders, slabs for the caps), the first non-negative end of the interval being the hit.
    That is what MuJoCo's face-by-face tests compute, up to rays through an edge exactly.

    Culling changes the work, never the answer: geoms are visited nearest bounding sphere first, and a chunk
    of rays skips a geom whose bounding sphere lies outside the chunk's cone, whose faces the whole cone turns
    away from (walls behind and beside), or which lies wholly beyond every hit the chunk already has. Ties go
    to the lower geom id, as in ``mj_multiRay``'s loop, whatever the visiting order.

    Args:
        pnt: ray origin in the world frame (3,).
        rot_world_sensor: rotation (3, 3) taking the sensor-frame directions to the world frame.
        dirs_sensor_x: x components of the unit ray directions in the sensor frame (n,).
        dirs_sensor_y: y components, likewise.
        dirs_sensor_z: z components, likewise.
        chunk_axis_sensor: (c, 3) unit axes, sensor frame, of cones around consecutive chunks of ``chunk_size``
            rays (``RayBundle``): a geom is cast against a chunk only if it can be hit within its cone.
        chunk_cos: (c,) cosines of the chunks' half angles.
        chunk_sin: (c,) their sines.
        chunk_size: rays per chunk (the last may be shorter).
        geom_ids: MuJoCo ids of the candidate geoms (k,), already filtered by body, visibility and group.
        geom_types: their mjtGeom types (k,); only plane, sphere, cylinder and box.
        geom_xpos: world positions of *all* geoms (ngeom, 3), from ``MjData``.
        geom_xmat: world orientations of all geoms (ngeom, 9), row-major, from ``MjData``.
        geom_size: sizes of all geoms (ngeom, 3), from ``MjModel``.
        geom_rbound: bounding-sphere radii of all geoms (ngeom,), for MuJoCo's cutoff rule.
        cutoff_m: geoms whose bounding sphere lies wholly beyond this distance are skipped (mj_multiRay).
        dist: out (n,): distance along the ray to the first hit, -1 for a miss.
        geomid: out (n,): id of the geom hit, -1 for a miss.
        vec_world: out (n, 3): the world-frame ray directions (for normals and intensities).
    """
    n = dirs_sensor_x.shape[0]
    dxw, dyw, dzw = _rotate_rays(rot_world_sensor, dirs_sensor_x, dirs_sensor_y, dirs_sensor_z, vec_world)
    for i in range(n):
        dist[i] = -1.0
        geomid[i] = -1
    n_chunks = chunk_cos.shape[0]
    cux, cuy, cuz = _rotate_rays(
        rot_world_sensor, chunk_axis_sensor[:, 0], chunk_axis_sensor[:, 1], chunk_axis_sensor[:, 2], None
    )
    # The farthest current hit of each chunk (inf while one of its rays has none).
    chunk_far = np.full(n_chunks, np.inf)
    nearest = _nearest_first(pnt, geom_ids, geom_types, geom_xpos, geom_rbound)
    for j in np.argsort(nearest):
        g = geom_ids[j]
        kind = geom_types[j]
        ox = pnt[0] - geom_xpos[g, 0]
        oy = pnt[1] - geom_xpos[g, 1]
        oz = pnt[2] - geom_xpos[g, 2]
        centre_m = np.sqrt(ox * ox + oy * oy + oz * oz)
        bound_m = geom_rbound[g]
        if centre_m > cutoff_m + bound_m:
            continue
        x = geom_xmat[g]
        mat = (x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8])
        # Ray origin in the geom frame (mat' * (pnt - pos)); constant over the rays of this cast.
        lx = mat[0] * ox + mat[3] * oy + mat[6] * oz
        ly = mat[1] * ox + mat[4] * oy + mat[7] * oz
        lz = mat[2] * ox + mat[5] * oy + mat[8] * oz
        size = (geom_size[g, 0], geom_size[g, 1], geom_size[g, 2])
        sin_bound = bound_m / centre_m if centre_m > bound_m else 1.0
        cos_bound = np.sqrt(1.0 - sin_bound * sin_bound)
        for c in range(n_chunks):
            if nearest[j] > chunk_far[c]:
                continue
            axis = (cux[c], cuy[c], cuz[c])
            ca, sa = chunk_cos[c], chunk_sin[c]
            if kind != _PLANE and centre_m > bound_m:
                # Outside the cone: the angle to the centre exceeds the half angle plus the sphere's angular
                # radius (compared as cosines while that sum is below pi; o points from the centre).
                cos_axis = -(axis[0] * ox + axis[1] * oy + axis[2] * oz) / centre_m
                if (
                    sa * cos_bound + ca * sin_bound > 0.0
                    and cos_axis < ca * cos_bound - sa * sin_bound - 1e-12
                ):
                    continue
            if kind == _BOX and ca >= 0.0 and _cone_turns_away((lx, ly, lz), size, mat, axis, sa):
                continue
            start = c * chunk_size
            stop = min(start + chunk_size, n)
            if kind == _PLANE:
                _hit_plane(dxw, dyw, dzw, start, stop, mat, (lx, ly, lz), size, g, dist, geomid)
            elif kind == _SPHERE:
                _hit_sphere(dxw, dyw, dzw, start, stop, (ox, oy, oz), size, g, dist, geomid)
            elif kind == _CYLINDER:
                _hit_cylinder(dxw, dyw, dzw, start, stop, mat, (lx, ly, lz), size, g, dist, geomid)
            elif kind == _BOX:
                _hit_box(dxw, dyw, dzw, start, stop, mat, (lx, ly, lz), size, g, dist, geomid)
            far = 0.0
            for i in range(start, stop):
                far = max(far, dist[i] if dist[i] >= 0.0 else np.inf)
            chunk_far[c] = far


_Vec3 = tuple[float, float, float]
_Mat9 = tuple[float, float, float, float, float, float, float, float, float]


@numba.njit(cache=True, inline="always")
def _rotate_rays(
    rot: npt.NDArray[np.float64],
    x: npt.NDArray[np.float64],
    y: npt.NDArray[np.float64],
    z: npt.NDArray[np.float64],
    out: npt.NDArray[np.float64] | None,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``rot @ (x, y, z)`` for each direction, as three component arrays (and into ``out`` (n, 3) if given)."""
    n = x.shape[0]
    wx, wy, wz = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        sx, sy, sz = x[i], y[i], z[i]
        wx[i] = rot[0, 0] * sx + rot[0, 1] * sy + rot[0, 2] * sz
        wy[i] = rot[1, 0] * sx + rot[1, 1] * sy + rot[1, 2] * sz
        wz[i] = rot[2, 0] * sx + rot[2, 1] * sy + rot[2, 2] * sz
    if out is not None:
        for i in range(n):
            out[i, 0] = wx[i]
            out[i, 1] = wy[i]
            out[i, 2] = wz[i]
    return wx, wy, wz


@numba.njit(cache=True, inline="always")
def _nearest_first(
    pnt: npt.NDArray[np.float64],
    geom_ids: npt.NDArray[np.int32],
    geom_types: npt.NDArray[np.int32],
    geom_xpos: npt.NDArray[np.float64],
    geom_rbound: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]:
    """The least distance at which each candidate geom can be hit (its bounding sphere's); planes -inf."""
    nearest = np.empty(geom_ids.shape[0])
    for j in range(geom_ids.shape[0]):
        g = geom_ids[j]
        ox = pnt[0] - geom_xpos[g, 0]
        oy = pnt[1] - geom_xpos[g, 1]
        oz = pnt[2] - geom_xpos[g, 2]
        # Planes (their bounding radius reads 0) first and never culled by distance.
        nearest[j] = (
            -np.inf if geom_types[j] == _PLANE else np.sqrt(ox * ox + oy * oy + oz * oz) - geom_rbound[g]
        )
    return nearest


# The four ray loops below are each one SIMD loop over a chunk of rays against one geom: the geom's matrix,
# local origin and size arrive as scalars (tuples), so that nothing in the loop is reloaded from memory.


@numba.njit(cache=True, inline="always")
def _hit_plane(
    dxw: npt.NDArray[np.float64], dyw: npt.NDArray[np.float64], dzw: npt.NDArray[np.float64], start: int,
    stop: int, m: _Mat9, local: _Vec3, size: _Vec3, g: int, dist: npt.NDArray[np.float64],
    geomid: npt.NDArray[np.int32],
) -> None:  # fmt: skip
    lx, ly, lz = local
    s0, s1 = size[0], size[1]
    for i in range(start, stop):
        vx = m[0] * dxw[i] + m[3] * dyw[i] + m[6] * dzw[i]
        vy = m[1] * dxw[i] + m[4] * dyw[i] + m[7] * dzw[i]
        vz = m[2] * dxw[i] + m[5] * dyw[i] + m[8] * dzw[i]
        # Only the front face counts (MuJoCo): the ray must point against the plane's +z.
        front = vz <= -_MINVAL
        x = -lz / (vz if front else -1.0)
        qx = lx + x * vx
        qy = ly + x * vy
        inside = ((s0 <= 0.0) | (abs(qx) <= s0)) & ((s1 <= 0.0) | (abs(qy) <= s1))
        t = x if (front & (x >= 0.0) & inside) else -1.0
        _keep_nearer(i, t, g, dist, geomid)


@numba.njit(cache=True, inline="always")
def _hit_sphere(
    dxw: npt.NDArray[np.float64], dyw: npt.NDArray[np.float64], dzw: npt.NDArray[np.float64], start: int,
    stop: int, origin: _Vec3, size: _Vec3, g: int, dist: npt.NDArray[np.float64],
    geomid: npt.NDArray[np.int32],
) -> None:  # fmt: skip
    ox, oy, oz = origin
    c = ox * ox + oy * oy + oz * oz - size[0] * size[0]
    for i in range(start, stop):
        a = dxw[i] * dxw[i] + dyw[i] * dyw[i] + dzw[i] * dzw[i]
        b = dxw[i] * ox + dyw[i] * oy + dzw[i] * oz
        det = b * b - a * c
        sq = np.sqrt(max(det, 0.0))
        t = _first_crossing((-b - sq) / a, (-b + sq) / a)
        t = t if det >= _MINVAL else -1.0
        _keep_nearer(i, t, g, dist, geomid)


@numba.njit(cache=True, inline="always")
def _hit_cylinder(
    dxw: npt.NDArray[np.float64], dyw: npt.NDArray[np.float64], dzw: npt.NDArray[np.float64], start: int,
    stop: int, m: _Mat9, local: _Vec3, size: _Vec3, g: int, dist: npt.NDArray[np.float64],
    geomid: npt.NDArray[np.int32],
) -> None:  # fmt: skip
    lx, ly, lz = local
    s0, s1 = size[0], size[1]
    c = lx * lx + ly * ly - s0 * s0
    for i in range(start, stop):
        vx = m[0] * dxw[i] + m[3] * dyw[i] + m[6] * dzw[i]
        vy = m[1] * dxw[i] + m[4] * dyw[i] + m[7] * dzw[i]
        vz = m[2] * dxw[i] + m[5] * dyw[i] + m[8] * dzw[i]
        # The caps as a slab along the axis, the round side as a quadratic: the interval inside both.
        iz = 1.0 / _safe(vz)
        z1 = (-s1 - lz) * iz
        z2 = (s1 - lz) * iz
        a = vx * vx + vy * vy
        b = vx * lx + vy * ly
        det = b * b - a * c
        sq = np.sqrt(max(det, 0.0))
        ia = 1.0 / max(a, _MINVAL)
        # A ray along the axis is inside the round side for ever or never.
        along_axis = a <= _MINVAL
        r_near = -np.inf if along_axis else (-b - sq) * ia
        r_far = np.inf if along_axis else (-b + sq) * ia
        round_hit = (det >= _MINVAL) | (along_axis & (c <= 0.0))
        t = _first_crossing(max(min(z1, z2), r_near), min(max(z1, z2), r_far))
        t = t if round_hit else -1.0
        _keep_nearer(i, t, g, dist, geomid)


@numba.njit(cache=True, inline="always")
def _hit_box(
    dxw: npt.NDArray[np.float64], dyw: npt.NDArray[np.float64], dzw: npt.NDArray[np.float64], start: int,
    stop: int, m: _Mat9, local: _Vec3, size: _Vec3, g: int, dist: npt.NDArray[np.float64],
    geomid: npt.NDArray[np.int32],
) -> None:  # fmt: skip
    lx, ly, lz = local
    s0, s1, s2 = size
    for i in range(start, stop):
        vx = m[0] * dxw[i] + m[3] * dyw[i] + m[6] * dzw[i]
        vy = m[1] * dxw[i] + m[4] * dyw[i] + m[7] * dzw[i]
        vz = m[2] * dxw[i] + m[5] * dyw[i] + m[8] * dzw[i]
        # Slabs: entry is the last of the three near planes, exit the first of the far ones.
        ix = 1.0 / _safe(vx)
        iy = 1.0 / _safe(vy)
        iz = 1.0 / _safe(vz)
        x1 = (-s0 - lx) * ix
        x2 = (s0 - lx) * ix
        y1 = (-s1 - ly) * iy
        y2 = (s1 - ly) * iy
        z1 = (-s2 - lz) * iz
        z2 = (s2 - lz) * iz
        t_near = max(max(min(x1, x2), min(y1, y2)), min(z1, z2))
        t_far = min(min(max(x1, x2), max(y1, y2)), max(z1, z2))
        _keep_nearer(i, _first_crossing(t_near, t_far), g, dist, geomid)


@numba.njit(cache=True, inline="always")
def _cone_turns_away(local: _Vec3, size: _Vec3, m: _Mat9, axis: _Vec3, sin_half_angle: float) -> bool:
    """Whether no ray of a cone (half angle below 90 deg) can reach the box: on an axis where the origin is
    outside the box's slab, every ray of the cone moves away from the slab. Large boxes (walls) have bounding
    spheres that cull nothing; this culls the walls behind and beside a chunk of rays."""
    for k in range(3):
        if abs(local[k]) <= size[k]:
            continue
        # The box's axis k in the world (column k of the geom matrix), pointed from the origin towards the box.
        sign = -1.0 if local[k] > 0.0 else 1.0
        cos_ue = sign * (axis[0] * m[k] + axis[1] * m[3 + k] + axis[2] * m[6 + k])
        # The ray nearest to that axis makes angle (theta - half) with it: it approaches the slab only if that
        # is below 90 deg, i.e. cos(theta) > cos(90 deg + half) = -sin(half).
        if cos_ue <= -sin_half_angle - 1e-12:
            return True
    return False


@numba.njit(cache=True)
def surface_normals(
    pnt: npt.NDArray[np.float64],
    vec_world: npt.NDArray[np.float64],
    dist: npt.NDArray[np.float64],
    geomid: npt.NDArray[np.int32],
    geom_type_by_id: npt.NDArray[np.int32],
    geom_xpos: npt.NDArray[np.float64],
    geom_xmat: npt.NDArray[np.float64],
    geom_size: npt.NDArray[np.float64],
    normal: npt.NDArray[np.float64],
) -> None:
    """Unit surface normals (world frame, pointing out of the solid) at each ray's hit; zeros for a miss.

    Only the packets' synthetic intensities use them (through |cos(incidence)|), so the side a normal points
    to does not matter there.
    """
    for i in range(dist.shape[0]):
        g = geomid[i]
        normal[i, 0] = 0.0
        normal[i, 1] = 0.0
        normal[i, 2] = 0.0
        if g < 0:
            continue
        m = geom_xmat[g]
        hx = pnt[0] + dist[i] * vec_world[i, 0] - geom_xpos[g, 0]
        hy = pnt[1] + dist[i] * vec_world[i, 1] - geom_xpos[g, 1]
        hz = pnt[2] + dist[i] * vec_world[i, 2] - geom_xpos[g, 2]
        lx = m[0] * hx + m[3] * hy + m[6] * hz
        ly = m[1] * hx + m[4] * hy + m[7] * hz
        lz = m[2] * hx + m[5] * hy + m[8] * hz
        kind = geom_type_by_id[g]
        nx, ny, nz = 0.0, 0.0, 1.0
        if kind == _SPHERE:
            nx, ny, nz = lx, ly, lz
        elif kind == _CYLINDER:
            # On a cap when the hit is nearer the cap plane than the round side (in units of each extent).
            if abs(abs(lz) - geom_size[g, 1]) < abs(np.sqrt(lx * lx + ly * ly) - geom_size[g, 0]):
                nx, ny, nz = 0.0, 0.0, np.sign(lz)
            else:
                nx, ny, nz = lx, ly, 0.0
        elif kind == _BOX:
            # The face is the axis on which the hit is closest to the half size.
            ex = abs(abs(lx) - geom_size[g, 0])
            ey = abs(abs(ly) - geom_size[g, 1])
            ez = abs(abs(lz) - geom_size[g, 2])
            if ex <= ey and ex <= ez:
                nx, ny, nz = np.sign(lx), 0.0, 0.0
            elif ey <= ez:
                nx, ny, nz = 0.0, np.sign(ly), 0.0
            else:
                nx, ny, nz = 0.0, 0.0, np.sign(lz)
        norm = np.sqrt(nx * nx + ny * ny + nz * nz)
        if norm <= 0.0:
            nx, ny, nz, norm = 0.0, 0.0, 1.0, 1.0
        # Back to the world frame: mat * n_local.
        normal[i, 0] = (m[0] * nx + m[1] * ny + m[2] * nz) / norm
        normal[i, 1] = (m[3] * nx + m[4] * ny + m[5] * nz) / norm
        normal[i, 2] = (m[6] * nx + m[7] * ny + m[8] * nz) / norm


@dataclass(frozen=True)
class RayBundle:
    """Unit ray directions in the sensor frame, split by component, and cones around chunks of them.

    Attributes:
        x: x components (n,), contiguous float64.
        y: y components.
        z: z components.
        chunk_size: rays per chunk; chunk c holds rays [c * chunk_size, (c + 1) * chunk_size).
        chunk_axis: (chunks, 3) unit axis of each chunk's cone (its normalised mean direction).
        chunk_cos: (chunks,) cosine of each cone's half angle (the largest angle between the axis and a ray).
        chunk_sin: (chunks,) its sine.
    """

    x: npt.NDArray[np.float64]
    y: npt.NDArray[np.float64]
    z: npt.NDArray[np.float64]
    chunk_size: int
    chunk_axis: npt.NDArray[np.float64]
    chunk_cos: npt.NDArray[np.float64]
    chunk_sin: npt.NDArray[np.float64]

    @staticmethod
    def of(dirs_sensor: npt.ArrayLike, chunk_size: int = DEFAULT_CHUNK_RAYS) -> RayBundle:
        """Builds the bundle of the unit directions ``dirs_sensor`` (n, 3), in chunks of ``chunk_size`` rays.

        The LiDAR's packets are beam-major (ray = beam * columns + column), so a chunk of 128 rays of a
        16-column packet is 8 neighbouring beams: a cone of about 6 deg by 11 deg.
        """
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        dirs = np.asarray(dirs_sensor, dtype=np.float64).reshape(-1, 3)
        x, y, z = (np.ascontiguousarray(dirs[:, k]) for k in range(3))
        n_chunks = -(-dirs.shape[0] // chunk_size)
        axes = np.zeros((n_chunks, 3))
        cos_half = np.full(n_chunks, -1.0)  # half angle pi: a cone that culls nothing
        for c in range(n_chunks):
            part = dirs[c * chunk_size : (c + 1) * chunk_size]
            mean = part.sum(axis=0)
            norm = float(np.linalg.norm(mean))
            if norm < 1e-9:  # directions all round
                axes[c] = (0.0, 0.0, 1.0)
                continue
            axes[c] = mean / norm
            # A hair wider than the widest ray, so that rounding never culls a geom a ray can hit.
            cos_half[c] = max(-1.0, float(np.clip(part @ axes[c], -1.0, 1.0).min()) - 1e-12)
        sin_half = np.sqrt(np.maximum(0.0, 1.0 - cos_half * cos_half))
        return RayBundle(x, y, z, chunk_size, axes, cos_half, sin_half)


# The simulated LiDAR's per-packet kernels live here, beside cast_rays, on purpose: numba's on-disk cache of a
# kernel is invalidated by changes to its own file only, so a kernel calling cast_rays from another file would
# go on running the old cast after an edit.


@numba.njit(cache=True)
def packet_ranges(
    dist_m: npt.NDArray[np.float64],
    geomid: npt.NDArray[np.int32],
    range_offset_m: npt.NDArray[np.float64],
    noise_m: npt.NDArray[np.float32],
    keep: npt.NDArray[np.bool_],
    min_range_m: float,
    max_range_m: float,
    range_m: npt.NDArray[np.float64],
    valid: npt.NDArray[np.bool_],
    frame_range_mm: npt.NDArray[np.uint32],
    first_column: int,
) -> None:
    """One packet's ray distances -> ranges (m), validity, and the frame's range image (mm, 0 = no return).

    Ray ``i`` is pixel (row ``i // cpp``, column ``first_column + i % cpp``) of the staggered image, where cpp is
    the packet's column count. A pixel is a return when the ray hit something, survived dropout, and its noisy
    range lies in [min_range_m, max_range_m]; the range is rounded to the mm as the wire carries it.
    """
    rows = frame_range_mm.shape[0]
    cpp = dist_m.shape[0] // rows
    for i in range(dist_m.shape[0]):
        r = dist_m[i] + range_offset_m[i]
        r += np.float64(noise_m[i])
        ok = (geomid[i] >= 0) & keep[i] & (r >= min_range_m) & (r <= max_range_m)
        range_m[i] = r
        valid[i] = ok
        frame_range_mm[i // cpp, first_column + i % cpp] = (
            np.uint32(np.rint(r * 1000.0)) if ok else np.uint32(0)
        )


@numba.njit(cache=True)
def analytic_packet(
    site_pos: npt.NDArray[np.float64],
    site_mat9: npt.NDArray[np.float64],
    origin_sensor_m: npt.NDArray[np.float64],
    dirs_x: npt.NDArray[np.float64],
    dirs_y: npt.NDArray[np.float64],
    dirs_z: npt.NDArray[np.float64],
    chunk_axis: npt.NDArray[np.float64],
    chunk_cos: npt.NDArray[np.float64],
    chunk_sin: npt.NDArray[np.float64],
    chunk_size: int,
    geom_ids: npt.NDArray[np.int32],
    geom_types: npt.NDArray[np.int32],
    geom_xpos: npt.NDArray[np.float64],
    geom_xmat: npt.NDArray[np.float64],
    geom_size: npt.NDArray[np.float64],
    geom_rbound: npt.NDArray[np.float64],
    cutoff_m: float,
    dist_m: npt.NDArray[np.float64],
    geomid: npt.NDArray[np.int32],
    vec_world: npt.NDArray[np.float64],
    range_offset_m: npt.NDArray[np.float64],
    noise_m: npt.NDArray[np.float32],
    keep: npt.NDArray[np.bool_],
    min_range_m: float,
    max_range_m: float,
    range_m: npt.NDArray[np.float64],
    valid: npt.NDArray[np.bool_],
    frame_range_mm: npt.NDArray[np.uint32],
    first_column: int,
) -> None:
    """A whole LiDAR packet with the analytic caster: the origin from the site pose, ``cast_rays``, then
    ``packet_ranges``; one compiled call, so that a packet costs no small-array operations in Python."""
    rot = site_mat9.reshape(3, 3)
    pnt = np.empty(3)
    for a in range(3):
        pnt[a] = site_pos[a] + (
            rot[a, 0] * origin_sensor_m[0] + rot[a, 1] * origin_sensor_m[1] + rot[a, 2] * origin_sensor_m[2]
        )
    cast_rays(
        pnt, rot, dirs_x, dirs_y, dirs_z, chunk_axis, chunk_cos, chunk_sin, chunk_size, geom_ids, geom_types,
        geom_xpos, geom_xmat, geom_size, geom_rbound, cutoff_m, dist_m, geomid, vec_world,
    )  # fmt: skip
    packet_ranges(
        dist_m, geomid, range_offset_m, noise_m, keep, min_range_m, max_range_m, range_m, valid,
        frame_range_mm, first_column,
    )  # fmt: skip


def _geom_visible(model: mujoco.MjModel, g: int) -> bool:
    mat = int(model.geom_matid[g])
    alpha = float(model.mat_rgba[mat, 3]) if mat >= 0 else float(model.geom_rgba[g, 3])
    return alpha != 0.0


class PrimitiveCaster:
    """Casts bundles of rays from one point against a model's primitive geoms, as ``mj_multiRay`` would.

    The geoms a ray may hit are chosen once, at construction, by MuJoCo's ``ray_eliminate`` rules; their
    poses are read from ``data`` at every cast.

    Args:
        model: the MuJoCo model.
        data: its data; ``geom_xpos``/``geom_xmat`` must be current (``mj_kinematics``) when casting.
        geomgroup: six flags of geom groups to include, or None for all (planes are always included).
        flg_static: include geoms of the world body.
        exclude_body: a body id whose geoms the rays ignore, -1 for none.

    Raises:
        UnsupportedGeomError: a geom the rays may hit is not a plane, sphere, cylinder or box.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        geomgroup: npt.ArrayLike | None = None,
        flg_static: bool = True,
        exclude_body: int = -1,
    ) -> None:
        groups = None if geomgroup is None else np.asarray(geomgroup, dtype=np.uint8).reshape(6)
        candidates: list[int] = []
        unsupported: list[str] = []
        for g in range(model.ngeom):
            body = int(model.geom_bodyid[g])
            kind = int(model.geom_type[g])
            if body == exclude_body or not _geom_visible(model, g) or (not flg_static and body == 0):
                continue
            if groups is not None and kind != _PLANE and kind != int(mujoco.mjtGeom.mjGEOM_HFIELD):
                group = min(_MAX_GROUP, max(0, int(model.geom_group[g])))
                if groups[group] == 0:
                    continue
            if kind not in SUPPORTED_GEOM_TYPES:
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom {g}"
                unsupported.append(f"{name} ({mujoco.mjtGeom(kind).name})")
                continue
            candidates.append(g)
        if unsupported:
            raise UnsupportedGeomError(
                "the analytic caster handles planes, spheres, cylinders and boxes only; the rays may hit "
                + ", ".join(unsupported)
                + " (use the mj_multiRay caster for this model)"
            )
        self._model = model
        self._data = data
        self.geom_ids = np.asarray(candidates, dtype=np.int32)
        """MuJoCo ids of the geoms a ray may hit."""
        self.geom_types = np.asarray([int(model.geom_type[g]) for g in candidates], dtype=np.int32)
        """Their mjtGeom types."""
        self.geom_size = np.ascontiguousarray(model.geom_size, dtype=np.float64)
        """Sizes of all the model's geoms (ngeom, 3)."""
        self.geom_rbound = np.ascontiguousarray(model.geom_rbound, dtype=np.float64)
        """Bounding-sphere radii of all the model's geoms (ngeom,)."""
        self._type_by_id = np.asarray(model.geom_type, dtype=np.int32)

    def cast(
        self,
        pnt: npt.NDArray[np.float64],
        rot_world_sensor: npt.NDArray[np.float64],
        bundle: RayBundle,
        cutoff_m: float,
        dist: npt.NDArray[np.float64],
        geomid: npt.NDArray[np.int32],
        vec_world: npt.NDArray[np.float64],
        normal: npt.NDArray[np.float64] | None = None,
    ) -> None:
        """Casts ``rot_world_sensor @ dirs`` from ``pnt``; fills ``dist``, ``geomid``, ``vec_world`` (and normals).

        Args:
            pnt: ray origin, world frame (3,).
            rot_world_sensor: (3, 3) rotation applied to the sensor-frame directions.
            bundle: the rays' sensor-frame directions and the cone around them.
            cutoff_m: mj_multiRay's cutoff (geoms wholly beyond it are skipped).
            dist: out (n,): hit distance, -1 for a miss.
            geomid: out (n,): geom id, -1 for a miss.
            vec_world: out (n, 3): world-frame ray directions.
            normal: out (n, 3) or None: unit surface normals at the hits.
        """
        d = self._data
        xpos = d.geom_xpos
        xmat = d.geom_xmat
        cast_rays(
            pnt,
            rot_world_sensor,
            bundle.x,
            bundle.y,
            bundle.z,
            bundle.chunk_axis,
            bundle.chunk_cos,
            bundle.chunk_sin,
            bundle.chunk_size,
            self.geom_ids,
            self.geom_types,
            xpos,
            xmat,
            self.geom_size,
            self.geom_rbound,
            cutoff_m,
            dist,
            geomid,
            vec_world,
        )
        if normal is not None:
            self.normals(pnt, vec_world, dist, geomid, normal)

    def normals(
        self,
        pnt: npt.NDArray[np.float64],
        vec_world: npt.NDArray[np.float64],
        dist: npt.NDArray[np.float64],
        geomid: npt.NDArray[np.int32],
        normal: npt.NDArray[np.float64],
    ) -> None:
        """Fills ``normal`` (n, 3) with the unit surface normals at the hits of a cast (zeros for misses)."""
        d = self._data
        surface_normals(
            pnt, vec_world, dist, geomid, self._type_by_id, d.geom_xpos, d.geom_xmat, self.geom_size, normal
        )
