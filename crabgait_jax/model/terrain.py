"""The seabed under the robot: heights, slopes and ground normals.

The ground is ``z = h(x, y)`` in G: a plane through G's origin rising at ``slope`` toward the
ground direction ``direction`` (rad from +x of G, counter-clockwise),
``tan(slope) · (x cos direction + y sin direction)``, plus an optional height map ``heights
(ny, nx)`` (m), whose entry ``heights[j, i]`` is the height at ``(origin_x + i · cell,
origin_y + j · cell)`` — rows along y, as MuJoCo's ``hfield`` — interpolated bilinearly (held at
its edge value beyond the map; the commands refuse plans that leave it). Flat ground is no
terrain at all (``None`` everywhere a terrain is taken): the programs of a level floor at z = 0
are those of a robot that knows nothing of terrain.

Functions of coordinate arrays that broadcast (any batch layout, legs first or last), in JAX or
NumPy (``xp``); the slope and direction of a :class:`Terrain` broadcast against the coordinates
(:func:`at_sets` shapes them for a batch).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Terrain", "terrain", "at_sets", "surface", "height", "plane_gradient", "support_gradient",
           "fit_gradient", "unit_normal", "tilt", "ground_frame", "SLOPE_MAX", "ATTITUDES",
           "HeightMap", "outside_map"]

SLOPE_MAX = math.radians(60.0)  # rad, exclusive: steeper ground is no ground a walking robot stands on
ATTITUDES = ("level", "follow")  # the body's attitude on terrain: the paper's level body, or parallel to the feet's plane


@dataclasses.dataclass(frozen=True)
class Terrain:
    """The ground (a pytree): ``slope (...)`` rad, ``direction (...)`` rad in G (where the plane
    rises to), ``heights (ny, nx)`` m or ``None`` (no height map); ``cell`` m and ``origin (x, y)``
    m of the map (static)."""

    slope: jax.Array
    direction: jax.Array
    heights: jax.Array | None = None
    cell: float = 1.0
    origin: tuple = (0.0, 0.0)

    @property
    def has_map(self) -> bool:
        return self.heights is not None


jax.tree_util.register_dataclass(Terrain, data_fields=["slope", "direction", "heights"],
                                 meta_fields=["cell", "origin"])


def terrain(slope=0.0, direction=0.0, heights=None, cell: float = 1.0, origin=(0.0, 0.0), dtype=None,
            xp=jnp) -> Terrain:
    """A :class:`Terrain` from Python or array values (``xp``: the array module of its leaves)."""
    dt = dtype or (jnp.result_type(float) if xp is jnp else np.float64)
    f = lambda v: None if v is None else xp.asarray(v, dt)  # noqa: E731
    return Terrain(f(slope), f(direction), f(heights), float(cell), (float(origin[0]), float(origin[1])))


def at_sets(t: Terrain, shape) -> Terrain:
    """``t`` with its slope and direction reshaped to ``shape`` (e.g. ``(1, B, 1)`` against
    legs-first ``(6, B, K)`` coordinates of ``B`` sets)."""
    return dataclasses.replace(t, slope=t.slope.reshape(shape), direction=t.direction.reshape(shape))


def plane_gradient(t: Terrain, xp=jnp):
    """The plane's gradient ``(dh/dx, dh/dy)``, shaped as ``t.slope``."""
    g = xp.tan(t.slope)
    return g * xp.cos(t.direction), g * xp.sin(t.direction)


def _bilinear(t: Terrain, x, y, xp):
    """The height map's height and gradient at ``x, y`` (bilinear in each cell; the edge value
    beyond the map)."""
    H = t.heights
    ny, nx = H.shape
    fx = (x - t.origin[0]) / t.cell
    fy = (y - t.origin[1]) / t.cell
    i = xp.clip(xp.floor(fx), 0, nx - 2)
    j = xp.clip(xp.floor(fy), 0, ny - 2)
    u = xp.clip(fx - i, 0.0, 1.0)
    v = xp.clip(fy - j, 0.0, 1.0)
    k = (j * nx + i).astype(np.int32)
    flat = H.reshape(-1)
    h00, h10 = xp.take(flat, k), xp.take(flat, k + 1)
    h01, h11 = xp.take(flat, k + nx), xp.take(flat, k + nx + 1)
    inside_x = (fx >= 0) & (fx <= nx - 1)
    inside_y = (fy >= 0) & (fy <= ny - 1)
    h = (1 - v) * ((1 - u) * h00 + u * h10) + v * ((1 - u) * h01 + u * h11)
    gx = xp.where(inside_x, ((1 - v) * (h10 - h00) + v * (h11 - h01)) / t.cell, 0.0)
    gy = xp.where(inside_y, ((1 - u) * (h01 - h00) + u * (h11 - h10)) / t.cell, 0.0)
    return h, gx, gy


def surface(t: Terrain, x, y, xp=jnp):
    """The ground's height and gradient at ``x, y`` (arrays that broadcast with ``t.slope``):
    ``(h, dh/dx, dh/dy)``."""
    gx, gy = plane_gradient(t, xp)
    h = gx * x + gy * y
    gx, gy = gx + 0.0 * x, gy + 0.0 * y
    if t.has_map:
        hm, mx, my = _bilinear(t, x, y, xp)
        h, gx, gy = h + hm, gx + mx, gy + my
    return h, gx, gy


def height(t: Terrain, x, y, xp=jnp):
    """The ground's height at ``x, y``."""
    return surface(t, x, y, xp)[0]


def fit_gradient(x, y, z, axis: int = 0, xp=jnp):
    """The gradient ``(dh/dx, dh/dy)`` of the least-squares plane ``z = c + gx x + gy y`` through
    points ``x, y, z`` along ``axis`` (e.g. the six feet, legs first)."""
    mx, my, mz = (xp.mean(v, axis, keepdims=True) for v in (x, y, z))
    dx, dy, dz = x - mx, y - my, z - mz
    sxx, syy, sxy = xp.sum(dx * dx, axis), xp.sum(dy * dy, axis), xp.sum(dx * dy, axis)
    sxz, syz = xp.sum(dx * dz, axis), xp.sum(dy * dz, axis)
    det = sxx * syy - sxy * sxy
    ok = det > 1e-12 * (sxx * syy + 1e-30)
    det = xp.where(ok, det, 1.0)
    return xp.where(ok, (syy * sxz - sxy * syz) / det, 0.0), xp.where(ok, (sxx * syz - sxy * sxz) / det, 0.0)


def support_gradient(t: Terrain, fx, fy, axis: int = 0, xp=jnp):
    """The gradient of the plane the feet at ``fx, fy`` stand on (``axis``: the legs): the
    terrain plane's own, or with a height map the least-squares plane through the ground under
    the six feet (:func:`fit_gradient`)."""
    if not t.has_map:
        gx, gy = plane_gradient(t, xp)
        return xp.take(gx + 0.0 * fx, 0, axis), xp.take(gy + 0.0 * fy, 0, axis)  # one leg's: the same for all
    h = surface(t, fx, fy, xp)[0]
    return fit_gradient(fx, fy, h, axis, xp)


def unit_normal(gx, gy, xp=jnp):
    """The upward unit normal ``[nx, ny, nz]`` of ground of gradient ``gx, gy``."""
    inv = 1.0 / xp.sqrt(1.0 + gx * gx + gy * gy)
    return [-gx * inv, -gy * inv, inv]


def tilt(gx, gy, yaw, xp=jnp):
    """``(roll, pitch)`` that turn a body of heading ``yaw`` parallel to ground of gradient
    ``gx, gy`` (its z axis on the normal: ``R = Rz(yaw) · Ry(pitch) · Rx(roll)``)."""
    s, c = xp.sin(yaw), xp.cos(yaw)
    gxw, gyw = c * gx + s * gy, -s * gx + c * gy  # the gradient in the heading frame
    return xp.arctan2(gyw, xp.sqrt(1.0 + gxw * gxw)), -xp.arctan(gxw)


def ground_frame(n, xp=jnp):
    """Two unit tangents ``t1, t2`` (lists of 3) completing the upward normal ``n`` (its z
    component positive) to a right-handed frame: ``t1`` in the x–z plane of G."""
    r = 1.0 / xp.sqrt(n[2] * n[2] + n[0] * n[0])
    t1 = [n[2] * r, 0.0 * n[1], -n[0] * r]
    t2 = [n[1] * t1[2] - n[2] * t1[1], n[2] * t1[0] - n[0] * t1[2], n[0] * t1[1] - n[1] * t1[0]]
    return t1, t2


@dataclasses.dataclass(frozen=True, eq=False)
class HeightMap:
    """A fixed height map (the host's copy): ``heights (ny, nx)`` m, ``heights[j, i]`` at
    ``(origin[0] + i · cell, origin[1] + j · cell)``; ``source`` the file it was read from.
    Compared and hashed by its content (:attr:`digest`): the key of a compiled program."""

    heights: np.ndarray
    cell: float
    origin: tuple
    source: str = ""

    @property
    def digest(self) -> str:
        import hashlib

        h = hashlib.sha256(np.ascontiguousarray(self.heights, np.float64).tobytes())
        h.update(repr((self.heights.shape, float(self.cell), tuple(map(float, self.origin)))).encode())
        return h.hexdigest()[:16]

    def __hash__(self):
        return hash(self.digest)

    def __eq__(self, other):
        return isinstance(other, HeightMap) and self.digest == other.digest

    def extent(self):
        """``(x_min, x_max, y_min, y_max)``, m."""
        ny, nx = self.heights.shape
        return (self.origin[0], self.origin[0] + (nx - 1) * self.cell,
                self.origin[1], self.origin[1] + (ny - 1) * self.cell)

    def describe(self) -> dict:
        """What a result records of the map."""
        return {"file": self.source, "shape": list(self.heights.shape), "cell": self.cell,
                "origin": list(self.origin), "sha256_16": self.digest}


def outside_map(hm: HeightMap, x, y, margin: float = 0.0):
    """Where points ``x, y`` (NumPy) lie outside the map (by more than ``margin``): a bool array."""
    x0, x1, y0, y1 = hm.extent()
    x, y = np.asarray(x), np.asarray(y)
    return (x < x0 - margin) | (x > x1 + margin) | (y < y0 - margin) | (y > y1 + margin)
