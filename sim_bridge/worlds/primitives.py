"""Geometric primitives the worlds are built from: boxes, vertical cylinders, spheres and the floor.

Every primitive has an exact Euclidean signed distance (negative inside, world frame ENU, metres), a MuJoCo
``<geom/>`` string and a surface sampler. The same object feeds the physics (MJCF), the LiDAR (ray casts hit
the MJCF geoms) and the privileged expert (signed distance), so the three cannot disagree about where an
obstacle is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]

# contype/conaffinity bit 1 on both sides: MuJoCo's default free body (contype=1, conaffinity=1) collides with
# every world geom, while static-static pairs are never tested by MuJoCo anyway.
_CONTACT_ATTRS = 'contype="1" conaffinity="1"'


def _fmt(value: float) -> str:
    """Formats a float for MJCF: round-trippable yet stable, so identical worlds give identical strings."""
    text = format(float(value), ".10g")
    # "-0" would make two equal worlds print differently depending on how a zero was computed.
    return "0" if text == "-0" else text


def _fmt_vec(values: tuple[float, ...]) -> str:
    return " ".join(_fmt(v) for v in values)


def _as_vec3(values: tuple[float, ...] | FloatArray, what: str) -> Vec3:
    out = tuple(float(v) for v in values)
    if len(out) != 3 or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} must be 3 finite numbers, got {values!r}")
    return (out[0], out[1], out[2])


def _as_rgba(values: tuple[float, ...]) -> tuple[float, float, float, float]:
    out = tuple(float(v) for v in values)
    if len(out) != 4:
        raise ValueError(f"rgba must be 4 numbers, got {values!r}")
    # Alpha-0 geoms are skipped by mj_ray/mj_multiRay, which would make an obstacle invisible to the LiDAR.
    if out[3] != 1.0:
        raise ValueError(f"rgba alpha must be 1 so the LiDAR rays see the geom, got {out[3]}")
    return (out[0], out[1], out[2], out[3])


def _points(points_enu_m: npt.ArrayLike) -> FloatArray:
    pts = np.asarray(points_enu_m, dtype=np.float64)
    if pts.ndim == 1:
        pts = pts.reshape(1, 3)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    return pts


def _grid_1d(lo: float, hi: float, spacing_m: float) -> FloatArray:
    """Evenly spaced samples including both ends, no further apart than spacing_m."""
    n = max(2, math.ceil((hi - lo) / spacing_m) + 1)
    return np.linspace(lo, hi, n)


def _check_name(name: str) -> None:
    # Geom names end up in XML attributes and in log lines; keep them plain identifiers.
    if not name or not all(c.isalnum() or c == "_" for c in name):
        raise ValueError(f"geom name must be a non-empty [A-Za-z0-9_] identifier, got {name!r}")


@dataclass(frozen=True)
class Box:
    """A box, yawed about the world z axis around its centre.

    Attributes:
        name: MuJoCo geom name (unique within a world).
        center_enu_m: Centre in the world frame.
        half_size_m: Half extents along the box's own x, y, z axes (before yaw).
        yaw_rad: Rotation about +z (counter-clockwise seen from above, ENU convention).
        rgba: Colour; alpha must be 1.
    """

    name: str
    center_enu_m: Vec3
    half_size_m: Vec3
    yaw_rad: float = 0.0
    rgba: tuple[float, float, float, float] = (0.55, 0.45, 0.35, 1.0)

    def __post_init__(self) -> None:
        _check_name(self.name)
        object.__setattr__(self, "center_enu_m", _as_vec3(self.center_enu_m, "center_enu_m"))
        object.__setattr__(self, "half_size_m", _as_vec3(self.half_size_m, "half_size_m"))
        object.__setattr__(self, "yaw_rad", float(self.yaw_rad))
        object.__setattr__(self, "rgba", _as_rgba(self.rgba))
        if min(self.half_size_m) <= 0.0:
            raise ValueError(f"{self.name}: half sizes must be positive, got {self.half_size_m}")

    def _to_local(self, pts: FloatArray) -> FloatArray:
        """Expresses world points in the box frame (origin at the centre, axes along the box edges)."""
        rel = pts - np.asarray(self.center_enu_m)
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        # Inverse yaw rotation R(-yaw) applied to the horizontal components.
        return np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)

    def _to_world(self, local: FloatArray) -> FloatArray:
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        world = np.stack(
            [c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], axis=1
        )
        return world + np.asarray(self.center_enu_m)

    def signed_distance(self, points_enu_m: npt.ArrayLike) -> FloatArray:
        """Returns the exact signed distance (m) from each point to the box surface, negative inside."""
        q = np.abs(self._to_local(_points(points_enu_m))) - np.asarray(self.half_size_m)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(q.max(axis=1), 0.0)
        return outside + inside

    def footprint_corners_enu_m(self) -> FloatArray:
        """Returns the four (x, y) corners of the box's horizontal footprint, shape (4, 2)."""
        hx, hy, _ = self.half_size_m
        local = np.array([[hx, hy, 0.0], [-hx, hy, 0.0], [-hx, -hy, 0.0], [hx, -hy, 0.0]])
        return self._to_world(local)[:, :2]

    @property
    def z_range_m(self) -> tuple[float, float]:
        """Lowest and highest z of the box (m)."""
        return (self.center_enu_m[2] - self.half_size_m[2], self.center_enu_m[2] + self.half_size_m[2])

    @property
    def bounding_radius_m(self) -> float:
        """Radius of the smallest sphere around the centre that contains the box."""
        return float(np.linalg.norm(self.half_size_m))

    def surface_points(self, spacing_m: float) -> FloatArray:
        """Returns points on the six faces, on a grid no coarser than spacing_m, shape (M, 3)."""
        h = self.half_size_m
        faces: list[FloatArray] = []
        for axis in range(3):
            a, b = [i for i in range(3) if i != axis]
            ua = _grid_1d(-h[a], h[a], spacing_m)
            ub = _grid_1d(-h[b], h[b], spacing_m)
            ga, gb = np.meshgrid(ua, ub, indexing="ij")
            for sign in (-1.0, 1.0):
                face = np.empty((ga.size, 3))
                face[:, axis] = sign * h[axis]
                face[:, a] = ga.ravel()
                face[:, b] = gb.ravel()
                faces.append(face)
        return self._to_world(np.concatenate(faces))

    def mjcf(self) -> str:
        """Returns the MuJoCo ``<geom/>`` element for this box."""
        # quat rather than euler: euler's unit depends on <compiler angle=...>, a quaternion does not.
        half_yaw = 0.5 * self.yaw_rad
        quat = (math.cos(half_yaw), 0.0, 0.0, math.sin(half_yaw))
        return (
            f'<geom name="{self.name}" type="box" pos="{_fmt_vec(self.center_enu_m)}" '
            f'size="{_fmt_vec(self.half_size_m)}" quat="{_fmt_vec(quat)}" {_CONTACT_ATTRS} '
            f'rgba="{_fmt_vec(self.rgba)}"/>'
        )


@dataclass(frozen=True)
class Cylinder:
    """A solid cylinder with a vertical (world z) axis.

    Attributes:
        name: MuJoCo geom name (unique within a world).
        center_enu_m: Centre of the cylinder (mid-height on the axis).
        radius_m: Radius.
        half_height_m: Half the height; the cylinder spans center z +- half_height_m.
        rgba: Colour; alpha must be 1.
    """

    name: str
    center_enu_m: Vec3
    radius_m: float
    half_height_m: float
    rgba: tuple[float, float, float, float] = (0.35, 0.5, 0.65, 1.0)

    def __post_init__(self) -> None:
        _check_name(self.name)
        object.__setattr__(self, "center_enu_m", _as_vec3(self.center_enu_m, "center_enu_m"))
        object.__setattr__(self, "radius_m", float(self.radius_m))
        object.__setattr__(self, "half_height_m", float(self.half_height_m))
        object.__setattr__(self, "rgba", _as_rgba(self.rgba))
        if self.radius_m <= 0.0 or self.half_height_m <= 0.0:
            raise ValueError(f"{self.name}: radius and half height must be positive")

    def signed_distance(self, points_enu_m: npt.ArrayLike) -> FloatArray:
        """Returns the exact signed distance (m) to the capped cylinder, negative inside."""
        rel = _points(points_enu_m) - np.asarray(self.center_enu_m)
        d_radial_m = np.hypot(rel[:, 0], rel[:, 1]) - self.radius_m
        d_axial_m = np.abs(rel[:, 2]) - self.half_height_m
        outside = np.hypot(np.maximum(d_radial_m, 0.0), np.maximum(d_axial_m, 0.0))
        inside = np.minimum(np.maximum(d_radial_m, d_axial_m), 0.0)
        return outside + inside

    @property
    def z_range_m(self) -> tuple[float, float]:
        """Lowest and highest z of the cylinder (m)."""
        return (self.center_enu_m[2] - self.half_height_m, self.center_enu_m[2] + self.half_height_m)

    @property
    def bounding_radius_m(self) -> float:
        """Radius of the smallest sphere around the centre that contains the cylinder."""
        return math.hypot(self.radius_m, self.half_height_m)

    def surface_points(self, spacing_m: float) -> FloatArray:
        """Returns points on the side and both caps, no coarser than spacing_m, shape (M, 3)."""
        n_around = max(8, math.ceil(2.0 * math.pi * self.radius_m / spacing_m))
        theta = np.linspace(0.0, 2.0 * math.pi, n_around, endpoint=False)
        z = _grid_1d(-self.half_height_m, self.half_height_m, spacing_m)
        tt, zz = np.meshgrid(theta, z, indexing="ij")
        side = np.stack(
            [self.radius_m * np.cos(tt).ravel(), self.radius_m * np.sin(tt).ravel(), zz.ravel()], 1
        )
        caps: list[FloatArray] = [side]
        for radius in _grid_1d(0.0, self.radius_m, spacing_m)[:-1]:
            ring_n = max(1, math.ceil(2.0 * math.pi * radius / spacing_m))
            ring_t = np.linspace(0.0, 2.0 * math.pi, ring_n, endpoint=False)
            for z_cap in (-self.half_height_m, self.half_height_m):
                caps.append(
                    np.stack([radius * np.cos(ring_t), radius * np.sin(ring_t), np.full(ring_n, z_cap)], 1)
                )
        return np.concatenate(caps) + np.asarray(self.center_enu_m)

    def mjcf(self) -> str:
        """Returns the MuJoCo ``<geom/>`` element (MuJoCo cylinders are z-aligned by default)."""
        return (
            f'<geom name="{self.name}" type="cylinder" pos="{_fmt_vec(self.center_enu_m)}" '
            f'size="{_fmt(self.radius_m)} {_fmt(self.half_height_m)}" {_CONTACT_ATTRS} '
            f'rgba="{_fmt_vec(self.rgba)}"/>'
        )


@dataclass(frozen=True)
class Sphere:
    """A solid sphere.

    Attributes:
        name: MuJoCo geom name (unique within a world).
        center_enu_m: Centre in the world frame.
        radius_m: Radius.
        rgba: Colour; alpha must be 1.
    """

    name: str
    center_enu_m: Vec3
    radius_m: float
    rgba: tuple[float, float, float, float] = (0.6, 0.35, 0.45, 1.0)

    def __post_init__(self) -> None:
        _check_name(self.name)
        object.__setattr__(self, "center_enu_m", _as_vec3(self.center_enu_m, "center_enu_m"))
        object.__setattr__(self, "radius_m", float(self.radius_m))
        object.__setattr__(self, "rgba", _as_rgba(self.rgba))
        if self.radius_m <= 0.0:
            raise ValueError(f"{self.name}: radius must be positive")

    def signed_distance(self, points_enu_m: npt.ArrayLike) -> FloatArray:
        """Returns the exact signed distance (m) to the sphere, negative inside."""
        rel = _points(points_enu_m) - np.asarray(self.center_enu_m)
        return np.linalg.norm(rel, axis=1) - self.radius_m

    @property
    def z_range_m(self) -> tuple[float, float]:
        """Lowest and highest z of the sphere (m)."""
        return (self.center_enu_m[2] - self.radius_m, self.center_enu_m[2] + self.radius_m)

    @property
    def bounding_radius_m(self) -> float:
        """The radius itself."""
        return self.radius_m

    def surface_points(self, spacing_m: float) -> FloatArray:
        """Returns points on the sphere, about spacing_m apart (Fibonacci lattice), shape (M, 3)."""
        # A Fibonacci lattice covers the sphere evenly; cell area ~ spacing^2 keeps gaps below ~spacing.
        n = max(16, math.ceil(4.0 * math.pi * self.radius_m**2 / spacing_m**2 * 1.5))
        i = np.arange(n) + 0.5
        polar = np.arccos(1.0 - 2.0 * i / n)
        azimuth = math.pi * (1.0 + math.sqrt(5.0)) * i
        unit = np.stack(
            [np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1
        )
        return unit * self.radius_m + np.asarray(self.center_enu_m)

    def mjcf(self) -> str:
        """Returns the MuJoCo ``<geom/>`` element for this sphere."""
        return (
            f'<geom name="{self.name}" type="sphere" pos="{_fmt_vec(self.center_enu_m)}" '
            f'size="{_fmt(self.radius_m)}" {_CONTACT_ATTRS} rgba="{_fmt_vec(self.rgba)}"/>'
        )


@dataclass(frozen=True)
class Floor:
    """The ground: the half-space z < height_m, drawn as a finite MuJoCo plane.

    Attributes:
        name: MuJoCo geom name.
        height_m: z of the floor surface (0 in every world here).
        center_xy_enu_m: Centre of the drawn plane.
        half_extent_xy_m: Half extents of the drawn plane. MuJoCo collides with planes as infinite, but
            mj_ray only reports hits inside the given size, so this must cover the whole world.
        rgba: Colour; alpha must be 1.
    """

    name: str
    height_m: float
    center_xy_enu_m: tuple[float, float]
    half_extent_xy_m: tuple[float, float]
    rgba: tuple[float, float, float, float] = (0.3, 0.32, 0.3, 1.0)

    def __post_init__(self) -> None:
        _check_name(self.name)
        object.__setattr__(self, "rgba", _as_rgba(self.rgba))
        if min(self.half_extent_xy_m) <= 0.0:
            raise ValueError("floor half extents must be positive")

    def signed_distance(self, points_enu_m: npt.ArrayLike) -> FloatArray:
        """Returns z - height_m: the distance above the floor, negative below it."""
        return _points(points_enu_m)[:, 2] - self.height_m

    def mjcf(self) -> str:
        """Returns the MuJoCo plane ``<geom/>``."""
        cx, cy = self.center_xy_enu_m
        hx, hy = self.half_extent_xy_m
        return (
            f'<geom name="{self.name}" type="plane" pos="{_fmt(cx)} {_fmt(cy)} {_fmt(self.height_m)}" '
            f'size="{_fmt(hx)} {_fmt(hy)} 0.5" {_CONTACT_ATTRS} rgba="{_fmt_vec(self.rgba)}"/>'
        )


Solid = Box | Cylinder | Sphere
"""A closed primitive that can be an obstacle or a wall."""

Primitive = Box | Cylinder | Sphere | Floor
"""Anything with a signed distance and a geom: what the expert plans against."""


def primitive_gap_m(a: Solid, b: Solid, spacing_m: float = 0.05) -> float:
    """Returns the clearance between two solids (m), negative when they overlap.

    Evaluates each solid's exact signed distance on the other's sampled surface. Because signed distances
    are 1-Lipschitz, the answer overestimates the true gap by at most about ``spacing_m`` and never
    misses an overlap that is deeper than that (a crossing shows up as a negative sample).

    Args:
        a: First solid.
        b: Second solid.
        spacing_m: Surface sample spacing.

    Returns:
        The approximate minimum distance between the two surfaces.
    """
    # A solid wholly inside the other still has its surface samples inside it, so containment reads negative.
    return min(
        float(b.signed_distance(a.surface_points(spacing_m)).min()),
        float(a.signed_distance(b.surface_points(spacing_m)).min()),
    )
