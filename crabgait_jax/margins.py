"""Stability margins per time sample, and their cycle reductions.

- :func:`ssm` — static stability margin (McGhee & Frank 1968): signed distance in the ground
  plane from a point (the centre-of-mass projection) to the boundary of the support polygon (the
  convex hull of the feet in contact); positive inside, negative outside (then the distance to
  the polygon), metres.
- :func:`longitudinal_margin` — distance from the point to the polygon boundary along the
  direction of motion, the smaller of ahead and behind (negative outside: the SSM).
- :func:`ssm_fluid` — :func:`ssm` of the point where the line of action of the net non-contact
  load (gravity, buoyancy, drag; see :mod:`crabgait_jax.loads`) meets the ground plane.
- :func:`nesm` — normalised energy stability margin (Hirose, Tsukagoshi & Yoneda 1998): the least
  rise of the centre of mass when the robot tips about any support edge, metres (negative outside).
- :func:`force_angle` — the force-angle measure (Papadopoulos & Rey 1996): the smallest signed
  angle between the net force (with the moment term) and the tip-over axis normals, radians.
- :func:`hard_min` / :func:`soft_min` — cycle reductions; ``soft_min`` is
  ``−τ log Σ exp(−x/τ)``, within ``τ log K`` below the hard minimum (default τ = 0.01).

Hull edges are found without sorting: the segment between two contact feet is an edge when every
other contact foot lies on one side of it. All functions broadcast over leading batch dims:
feet ``(..., 6, 3)`` (or ``(..., 6, 2)``), contact ``(..., 6)``, points ``(..., 2)``/``(..., 3)``.
If fewer than two feet are in contact the margins are ``NO_SUPPORT`` (a large negative number),
never NaN.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from .loads import Loads

__all__ = [
    "ssm", "longitudinal_margin", "ssm_fluid", "nesm", "force_angle", "ground_point",
    "all_margins", "hard_min", "soft_min", "NO_SUPPORT", "SOFT_MIN_TEMPERATURE",
]

NO_SUPPORT = -1.0e3
SOFT_MIN_TEMPERATURE = 0.01
_PAIRS = np.array(list(itertools.combinations(range(6), 2)))  # (15, 2)


def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _edges(xy, contact):
    """Candidate hull edges of the contact feet ``xy (6, 2)``.

    Returns ``a (30, 2)`` start, ``e (30, 2)`` counter-clockwise edge vector (interior on the
    left), ``valid (30,)``: each of the 15 foot pairs in both orientations.
    """
    i, j = _PAIRS[:, 0], _PAIRS[:, 1]
    a, b = xy[i], xy[j]
    e = b - a
    rel = xy[None, :, :] - a[:, None, :]  # (15, 6, 2)
    s = _cross2(jnp.broadcast_to(e[:, None, :], rel.shape), rel)  # (15, 6) left of a→b is > 0
    scale = jnp.sum(e * e, -1)[:, None] + 1e-30
    tol = (1e-9 if xy.dtype == jnp.float64 else 1e-5) * scale
    others = contact[None, :] & (np.arange(6)[None, :] != i[:, None]) & (np.arange(6)[None, :] != j[:, None])
    left = jnp.all(jnp.where(others, s >= -tol, True), -1)
    right = jnp.all(jnp.where(others, s <= tol, True), -1)
    both = contact[i] & contact[j] & (jnp.sum(e * e, -1) > 0)
    A = jnp.concatenate([a, b])
    E = jnp.concatenate([e, -e])
    valid = jnp.concatenate([both & left, both & right])
    return A, E, valid


def _line_dist(A, E, p):
    """Signed distance of ``p (2,)`` to each edge line, positive on the interior (left) side."""
    n = jnp.sqrt(jnp.sum(E * E, -1) + 1e-30)
    return _cross2(E, p[None, :] - A) / n


def _seg_dist(A, E, p):
    t = jnp.clip(jnp.sum((p[None, :] - A) * E, -1) / (jnp.sum(E * E, -1) + 1e-30), 0.0, 1.0)
    d = p[None, :] - (A + t[:, None] * E)
    return jnp.sqrt(jnp.sum(d * d, -1) + 1e-30)


def _ssm_core(xy, contact, p):
    return _ssm_edges(*_edges(xy, contact), contact, p)


def _ssm_edges(A, E, valid, contact, p):
    big = jnp.asarray(1e6, A.dtype)
    ld = _line_dist(A, E, p)
    inside = jnp.all(jnp.where(valid, ld >= 0, True))
    d_in = jnp.min(jnp.where(valid, ld, big))
    d_out = jnp.min(jnp.where(valid, _seg_dist(A, E, p), big))
    n_contact = jnp.sum(contact)
    out = jnp.where(inside, d_in, -d_out)
    return jnp.where(n_contact >= 2, out, NO_SUPPORT)


def ssm(feet, contact, point):
    """Static stability margin ``(...)`` m of ``point (..., 2+)`` for feet ``(..., 6, 2+)``."""
    f = jnp.vectorize(_ssm_core, signature="(6,2),(6),(2)->()")
    return f(feet[..., :2], contact, point[..., :2])


def _long_core(xy, contact, p, direction):
    A, E, valid = _edges(xy, contact)
    return _long_edges(A, E, valid, p, direction, _ssm_edges(A, E, valid, contact, p))


def _long_edges(A, E, valid, p, direction, s):
    d = direction / jnp.sqrt(jnp.sum(direction * direction) + 1e-30)
    den = _cross2(jnp.broadcast_to(d, E.shape), E)
    ok = valid & (jnp.abs(den) > 1e-12)
    rel = A - p[None, :]
    safe = jnp.where(ok, den, 1.0)
    t = _cross2(rel, E) / safe
    lam = _cross2(rel, jnp.broadcast_to(d, E.shape)) / safe
    hit = ok & (lam >= -1e-12) & (lam <= 1 + 1e-12)
    big = jnp.asarray(1e6, A.dtype)
    ahead = jnp.min(jnp.where(hit & (t >= 0), t, big))
    behind = jnp.min(jnp.where(hit & (t <= 0), -t, big))
    return jnp.where(s >= 0, jnp.minimum(ahead, behind), s)


def longitudinal_margin(feet, contact, point, direction):
    """Margin along ``direction (..., 2)`` through ``point (..., 2+)``: min(ahead, behind), m."""
    f = jnp.vectorize(_long_core, signature="(6,2),(6),(2),(2)->()")
    return f(feet[..., :2], contact, point[..., :2], direction[..., :2])


def ground_point(loads: Loads):
    """Where the line of action of the net load meets z = 0 ``(..., 2)``, and whether it presses
    down (``F_z < 0``) ``(...)``."""
    F, M = loads.force, loads.moment
    down = F[..., 2] < -1e-9
    fz = jnp.where(down, F[..., 2], -1.0)
    return jnp.stack([-M[..., 1] / fz, M[..., 0] / fz], -1), down


def ssm_fluid(feet, contact, loads: Loads):
    """:func:`ssm` of :func:`ground_point`; ``NO_SUPPORT`` if the net load lifts the robot."""
    pt, down = ground_point(loads)
    return jnp.where(down, ssm(feet, contact, pt), NO_SUPPORT)


def _nesm_core(feet, contact, com):
    return _nesm_edges(*_edges(feet[:, :2], contact), feet, contact, com)


def _axes3(feet):
    """The 30 candidate tip-over axes in 3-D, in :func:`_edges`' order: start points and unit
    directions ``(30, 3)``."""
    i, j = _PAIRS[:, 0], _PAIRS[:, 1]
    a3 = jnp.concatenate([feet[i], feet[j]])
    u = jnp.concatenate([feet[j], feet[i]]) - a3
    return a3, u / jnp.sqrt(jnp.sum(u * u, -1, keepdims=True) + 1e-30)


def _nesm_edges(A2, E2, valid, feet, contact, com):
    a3, u = _axes3(feet)
    r = com[None, :] - a3
    foot_pt = a3 + jnp.sum(r * u, -1, keepdims=True) * u
    radius = jnp.sqrt(jnp.sum((com[None, :] - foot_pt) ** 2, -1) + 1e-30)
    top = foot_pt[:, 2] + radius * jnp.sqrt(jnp.maximum(1.0 - u[:, 2] ** 2, 0.0))
    rise = top - com[2]
    ld = _line_dist(A2, E2, com[:2])
    inside = jnp.all(jnp.where(valid, ld >= 0, True))
    big = jnp.asarray(1e6, feet.dtype)
    d_in = jnp.min(jnp.where(valid, rise, big))
    d_out = jnp.min(jnp.where(valid & (ld < 0), rise, big))
    out = jnp.where(inside, d_in, -d_out)
    return jnp.where(jnp.sum(contact) >= 2, out, NO_SUPPORT)


def nesm(feet, contact, com):
    """Normalised energy stability margin ``(...)`` m for feet ``(..., 6, 3)`` and COM ``(..., 3)``."""
    f = jnp.vectorize(_nesm_core, signature="(6,3),(6),(3)->()")
    return f(feet, contact, com)


def _fa_core(feet, contact, com, force, moment_com):
    return _fa_edges(_edges(feet[:, :2], contact)[2], feet, contact, com, force, moment_com)


def _fa_edges(valid, feet, contact, com, force, moment_com):
    a3, ahat = _axes3(feet)
    proj = lambda v: v - jnp.sum(v * ahat, -1, keepdims=True) * ahat  # noqa: E731
    l_vec = proj(a3 - com[None, :])  # from the COM to the axis, normal to it
    l_len = jnp.sqrt(jnp.sum(l_vec * l_vec, -1, keepdims=True) + 1e-30)
    lhat = l_vec / l_len
    f_i = proj(jnp.broadcast_to(force, ahat.shape))
    n_i = jnp.sum(moment_com[None, :] * ahat, -1, keepdims=True) * ahat
    f_n = jnp.cross(lhat, n_i) / l_len
    f_star = f_i + f_n
    fhat = f_star / jnp.sqrt(jnp.sum(f_star * f_star, -1, keepdims=True) + 1e-30)
    cosang = jnp.clip(jnp.sum(fhat * lhat, -1), -1.0 + 1e-12, 1.0 - 1e-12)
    theta = jnp.arccos(cosang)
    # tipping moment of f* (applied at the COM) about the counter-clockwise axis: < 0 restores
    m_axis = jnp.sum(jnp.cross(com[None, :] - a3, f_star) * ahat, -1)
    signed = jnp.where(m_axis <= 0, theta, -theta)
    out = jnp.min(jnp.where(valid, signed, jnp.asarray(1e6, feet.dtype)))
    return jnp.where(jnp.sum(contact) >= 2, out, NO_SUPPORT)


def force_angle(feet, contact, com, loads: Loads):
    """Force-angle stability ``(...)`` rad: min over tip-over axes of the signed angle between the
    net force (gravity + buoyancy + drag, with the moment term) and the axis normal."""
    moment_com = loads.moment - jnp.cross(com, loads.force)
    f = jnp.vectorize(_fa_core, signature="(6,3),(6),(3),(3),(3)->()")
    return f(feet, contact, com, loads.force, moment_com)


def _all_core(feet, contact, com, gpt, down, direction, force, moment_com):
    A, E, valid = _edges(feet[:, :2], contact)
    s = _ssm_edges(A, E, valid, contact, com[:2])
    return (s, _long_edges(A, E, valid, com[:2], direction, s),
            jnp.where(down, _ssm_edges(A, E, valid, contact, gpt), NO_SUPPORT),
            _nesm_edges(A, E, valid, feet, contact, com),
            _fa_edges(valid, feet, contact, com, force, moment_com))


def all_margins(feet, contact, com, loads: Loads, direction) -> dict:
    """Every margin of one support state at once, sharing the hull-edge search: a dict of
    ``ssm``, ``longitudinal``, ``ssm_fluid``, ``nesm``, ``force_angle`` ``(...)``."""
    gpt, down = ground_point(loads)
    moment_com = loads.moment - jnp.cross(com, loads.force)
    f = jnp.vectorize(_all_core, signature="(6,3),(6),(3),(2),(),(2),(3),(3)->(),(),(),(),()")
    out = f(feet, contact, com, gpt, down, direction[..., :2], loads.force, moment_com)
    return dict(zip(("ssm", "longitudinal", "ssm_fluid", "nesm", "force_angle"), out))


def hard_min(x, axis: int = -1):
    """The minimum over the cycle (the verdict)."""
    return jnp.min(x, axis=axis)


def soft_min(x, temperature: float = SOFT_MIN_TEMPERATURE, axis: int = -1):
    """Smooth minimum ``−τ log Σ exp(−x/τ)`` for gradients; ``hard_min − τ log K ≤ soft_min ≤ hard_min``."""
    return -temperature * jax.nn.logsumexp(-x / temperature, axis=axis)
