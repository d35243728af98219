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
- :func:`required_friction` — the least Coulomb coefficient the standing feet need to hold the
  same loads (``inf`` where it tips), :func:`friction_torque_feasible` (whether some distribution
  holds within friction and the joints' torque limits together), with :func:`stiffness_distribution`, :func:`friction_ratio`,
  :func:`joint_torques` and the contact verdict's batch forms (:func:`stiffness_forces_soa`,
  :func:`sliding_friction_soa`, :func:`contact_ratios_soa`): :mod:`crabgait_jax.stability.contact`,
  re-exported here.
- :func:`hard_min` / :func:`soft_min` — cycle reductions; ``soft_min`` is
  ``−τ log Σ exp(−x/τ)``, within ``τ log K`` below the hard minimum (default τ = 0.01).

Hull edges are found without sorting: the segment between two contact feet is an edge when every
other contact foot lies on one side of it. The batch forms (:func:`all_margins_soa`,
:func:`all_margins_masked_soa`: the pipeline's, whose feet in contact lie on z = 0) then keep
the valid pairs in one slot per foot — the edge that starts there: six edges evaluated, not 15
pairs — which gives the same margins (see ``_per_foot``). All functions broadcast over leading
batch dims: feet ``(..., 6, 3)`` (or ``(..., 6, 2)``), contact ``(..., 6)``, points ``(..., 2)``/
``(..., 3)``.
If fewer than two feet are in contact the margins are ``NO_SUPPORT`` (a large negative number),
never NaN.
"""

from __future__ import annotations

import itertools
from functools import lru_cache
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model.fastmath import arccos
from ..compile.policy import keep
from ..model.loads import Loads
from .contact import (contact_ratios_soa, friction_from_wrench, friction_ratio, friction_torque_feasible,
                      friction_torque_from_wrench, friction_torque_margin, joint_torques, required_friction, sliding_friction_soa,
                      stiffness_distribution, stiffness_forces_soa)

__all__ = [
    "ssm", "longitudinal_margin", "ssm_fluid", "nesm", "energy_margin", "force_angle", "ground_point",
    "all_margins", "all_margins_soa", "all_margins_masked_soa", "hard_min", "soft_min", "NO_SUPPORT",
    "SOFT_MIN_TEMPERATURE", "required_friction", "friction_from_wrench", "stiffness_distribution",
    "friction_ratio", "joint_torques", "sliding_friction_soa", "stiffness_forces_soa", "contact_ratios_soa",
    "friction_torque_margin", "friction_torque_feasible", "friction_torque_from_wrench",
]

NO_SUPPORT = -1.0e3
SOFT_MIN_TEMPERATURE = 0.01
_BIG = 1e6


@lru_cache(maxsize=None)
def _pair_tables(n: int):
    """Static index tables for ``n`` feet: pairs ``i, j (P,)`` and the other feet ``(P, n − 2)``."""
    pairs = np.array(list(itertools.combinations(range(n), 2)), int).reshape(-1, 2)
    others = np.array([[k for k in range(n) if k not in p] for p in pairs], int).reshape(len(pairs), n - 2)
    return pairs[:, 0], pairs[:, 1], others


class _Edges(NamedTuple):
    """Hull edges of the contact feet, one per slot — a foot pair (``P = n(n−1)/2`` slots) or,
    compacted, a foot (``n`` slots: the edge that starts there; see :func:`_edges`) — one array
    per coordinate (structure of arrays: XLA CPU vectorises these as wide element-wise loops):
    start ``ax, ay, az``, counter-clockwise edge vector ``ex, ey, ez`` (interior on the left in
    the ground plane), ``valid`` (the slot holds a hull edge) and ``degenerate`` (every contact
    foot lies on its line: the support is a segment, seen from both sides)."""

    ax: jax.Array
    ay: jax.Array
    az: jax.Array
    ex: jax.Array
    ey: jax.Array
    ez: jax.Array
    valid: jax.Array
    degenerate: jax.Array


def _edges(feet, contact, per_foot: bool = False) -> _Edges:
    """Hull edges of ``feet (n, 2 or 3)`` (or ``(n, 2 or 3, ...)``: any trailing batch axes);
    ``contact (n,)`` bool (broadcasting against them), or ``None`` when every foot is in contact
    (a static support pattern: the masks vanish at trace time).

    Without sorting: the segment between two contact feet is an edge when every other contact foot
    lies on one side of it (within 1e-9 of its length in float64, 1e-5 in float32); it is
    oriented so that they lie on its left. Two feet closer than 1e-9 m (float64; 1e-5 m in
    float32) are one point: their pair is no edge (a pair a hair apart would be an edge of any
    direction through the corner it sits at). ``per_foot``: the valid pairs compacted to one slot
    per foot (:func:`_per_foot`; where ``n > 3``, which gives fewer slots than the ``n(n−1)/2``
    pairs: six instead of 15 for six feet) — the same margins when the feet in contact lie on one
    plane (the pipeline's: z = 0).
    """
    n = feet.shape[0]
    i, j, oth = _pair_tables(n)
    fx, fy = feet[:, 0], feet[:, 1]
    fz = feet[:, 2] if feet.shape[1] > 2 else jnp.zeros_like(fx)
    ax, ay, az, bx, by, bz = fx[i], fy[i], fz[i], fx[j], fy[j], fz[j]
    ex, ey = bx - ax, by - ay
    side = ex[:, None] * (fy[oth] - ay[:, None]) - ey[:, None] * (fx[oth] - ax[:, None])  # (P, n-2)
    ee = ex * ex + ey * ey
    rel = 1e-9 if feet.dtype == jnp.float64 else 1e-5
    tol = (rel * (ee + 1e-30))[:, None]
    apart = ee > rel * rel  # feet closer than `rel` metres are one point: their pair is no edge
    if contact is None:
        left, right = jnp.all(side >= -tol, 1), jnp.all(side <= tol, 1)
        both = apart
    else:
        others = contact[oth]
        left = jnp.all(jnp.where(others, side >= -tol, True), 1)
        right = jnp.all(jnp.where(others, side <= tol, True), 1)
        both = contact[i] & contact[j] & apart
    valid = both & (left | right)
    if per_foot and n > 3:
        return _per_foot(fx, fy, fz, valid, left, right)
    flip = ~left
    pick = lambda u, v: jnp.where(flip, v, u)  # noqa: E731
    sgn = jnp.where(flip, -1.0, 1.0).astype(feet.dtype)
    return _Edges(pick(ax, bx), pick(ay, by), pick(az, bz), sgn * ex, sgn * ey, sgn * (bz - az),
                  valid, valid & left & right)


def _per_foot(fx, fy, fz, valid, left, right) -> _Edges:
    """The pair edges of :func:`_edges` (``valid``, ``left``, ``right``, each ``(P, ...)``; feet
    ``fx, fy, fz (n, ...)``) in one slot per foot: the valid pair oriented to start at that foot
    — the last in pair order where several do (its other foot the highest-indexed it can be):
    six edges evaluated instead of 15 pairs.

    With the feet in contact on one plane the margins are those of the pair slots. Every margin
    is a minimum (or an "all") over the edges of terms that depend on an edge's *line* only —
    the signed distances, the tip-over axes (the energy terms ``A``, ``B`` and the force angle's
    lever do not change when the axis point slides along the axis) — except the distances to the
    segments outside the support and the longitudinal margin's ray hits, which depend on the
    segments' union. A foot starts two or more valid pairs only where further contact feet lie
    on its edge's line (within the tolerance). Along a hull edge with feet ``p1 … pm`` in
    counter-clockwise order each ``pa`` starts pairs to later ones only, so whichever it keeps,
    the kept segments join every foot of the edge to ``pm``: their union is the whole edge, and
    its line keeps a slot. A support that is a segment (every pair seen from both sides) orients
    its pairs by index, and each foot keeps a pair to a higher-indexed foot wherever one lies
    apart from it, so again the kept segments join every foot to the highest-indexed one: the
    whole segment. Hence: exactly the same floats where no foot starts two pairs (the same start,
    and ``−(b − a) = a − b``), the same up to rounding on collinear feet, and within the
    tolerance (1e-5 of the edge in float32, 1e-9 in float64) on nearly collinear ones — tested
    against the pair slots on lattice feet. (Feet in contact at different heights and in line
    in the plan view are not on one line in space: there the pairs keep the chord over the middle
    foot as a tip-over axis too, the slots only the axes between neighbours — why the per-sample
    functions, which take any feet, keep the pairs.)
    """
    n = fx.shape[0]
    pair, end, first = _foot_tables(n)  # (n, n − 1): the pairs that may start at each foot
    first = first.reshape(first.shape + (1,) * (valid.ndim - 1))  # against (n, n − 1, ...)
    ok = valid[pair] & (left[pair] == first)  # valid, and oriented to start at the slot's foot
    deg = left[pair] & right[pair]
    bx, by, bz, dg = fx, fy, fz, jnp.zeros_like(valid[:n])
    ex, ey, ez = fx[end], fy[end], fz[end]
    for c in range(n - 1):  # the last valid one in pair order: one pair per slot
        bx, by, bz = (jnp.where(ok[:, c], v[:, c], u) for u, v in ((bx, ex), (by, ey), (bz, ez)))
        dg = jnp.where(ok[:, c], deg[:, c], dg)
    has = jnp.any(ok, 1)
    return _Edges(fx, fy, fz, bx - fx, by - fy, bz - fz, has, has & dg)


@lru_cache(maxsize=None)
def _foot_tables(n: int):
    """For each foot ``s`` the ``n − 1`` pairs holding it: pair index, the other foot, and whether
    ``s`` is the pair's first foot (``(n, n − 1)`` each)."""
    i, j, _ = _pair_tables(n)
    rows = [[(p, j[p] if i[p] == s else i[p], i[p] == s) for p in range(len(i)) if s in (i[p], j[p])]
            for s in range(n)]
    pair, end, first = (np.array([[r[k] for r in row] for row in rows]) for k in range(3))
    return pair, end, first.astype(bool)


def _line_dist(ed: _Edges, px, py):
    """Signed distance of ``(px, py)`` to each edge line, positive on the interior (left) side."""
    px, py = px[None], py[None]
    n = jnp.sqrt(ed.ex * ed.ex + ed.ey * ed.ey + 1e-30)
    return (ed.ex * (py - ed.ay) - ed.ey * (px - ed.ax)) / n


def _seg_dist(ed: _Edges, px, py):
    rx, ry = px[None] - ed.ax, py[None] - ed.ay
    t = jnp.clip((rx * ed.ex + ry * ed.ey) / (ed.ex * ed.ex + ed.ey * ed.ey + 1e-30), 0.0, 1.0)
    dx, dy = rx - t * ed.ex, ry - t * ed.ey
    return jnp.sqrt(dx * dx + dy * dy + 1e-30)


def _has_support(ed: _Edges):
    """Whether the contact feet span a support at all: at least one hull edge of non-zero length
    (none: fewer than two distinct contact feet — no feet, one foot, or coincident feet)."""
    return jnp.any(ed.valid, 0)


def _inside(ed: _Edges, ld):
    """Whether the point is inside the support polygon (never inside a degenerate segment)."""
    return jnp.all(jnp.where(ed.valid, ld >= 0, True), 0) & ~jnp.any(ed.degenerate, 0)


def _ssm_edges(ed: _Edges, p):
    ld = _line_dist(ed, p[0], p[1])
    d_in = jnp.min(jnp.where(ed.valid, ld, _BIG), 0)
    d_out = jnp.min(jnp.where(ed.valid, _seg_dist(ed, p[0], p[1]), _BIG), 0)
    out = jnp.where(_inside(ed, ld), d_in, -d_out)
    return jnp.where(_has_support(ed), out, NO_SUPPORT), ld


def _ssm_core(xy, contact, p):
    return _ssm_edges(_edges(xy, contact), p)[0]


def ssm(feet, contact, point):
    """Static stability margin ``(...)`` m of ``point (..., 2+)`` for feet ``(..., 6, 2+)``."""
    f = jnp.vectorize(_ssm_core, signature="(6,2),(6),(2)->()")
    return f(feet[..., :2], contact, point[..., :2])


def _long_edges(ed: _Edges, p, direction, s):
    nd = jnp.sqrt(direction[0] ** 2 + direction[1] ** 2 + 1e-30)
    dx, dy = (direction[0] / nd)[None], (direction[1] / nd)[None]
    den = dx * ed.ey - dy * ed.ex
    ok = ed.valid & (jnp.abs(den) > 1e-12)
    rx, ry = ed.ax - p[0][None], ed.ay - p[1][None]
    safe = jnp.where(ok, den, 1.0)
    t = (rx * ed.ey - ry * ed.ex) / safe
    lam = (rx * dy - ry * dx) / safe
    hit = ok & (lam >= -1e-12) & (lam <= 1 + 1e-12)
    ahead = jnp.min(jnp.where(hit & (t >= 0), t, _BIG), 0)
    behind = jnp.min(jnp.where(hit & (t <= 0), -t, _BIG), 0)
    return jnp.where(s >= 0, jnp.minimum(ahead, behind), s)


def _long_core(xy, contact, p, direction):
    ed = _edges(xy, contact)
    return _long_edges(ed, p, direction, _ssm_edges(ed, p)[0])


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


def _unit_axes(ed: _Edges):
    n = jnp.sqrt(ed.ex * ed.ex + ed.ey * ed.ey + ed.ez * ed.ez + 1e-30)
    return ed.ex / n, ed.ey / n, ed.ez / n


def _nesm_edges(ed: _Edges, ld, com):
    ux, uy, uz = _unit_axes(ed)
    rx, ry, rz = com[0][None] - ed.ax, com[1][None] - ed.ay, com[2][None] - ed.az
    ru = rx * ux + ry * uy + rz * uz
    qx, qy, qz = rx - ru * ux, ry - ru * uy, rz - ru * uz  # from the axis to the COM, normal to it
    radius = jnp.sqrt(qx * qx + qy * qy + qz * qz + 1e-30)
    top = ed.az + ru * uz + radius * jnp.sqrt(jnp.maximum(1.0 - uz * uz, 0.0))
    rise = top - com[2][None]
    d_in = jnp.min(jnp.where(ed.valid, rise, _BIG), 0)
    d_out = jnp.min(jnp.where(ed.valid & ((ld < 0) | ed.degenerate), rise, _BIG), 0)
    out = jnp.where(_inside(ed, ld), d_in, -d_out)
    return jnp.where(_has_support(ed), out, NO_SUPPORT)


def _nesm_core(feet, contact, com):
    ed = _edges(feet, contact)
    return _nesm_edges(ed, _line_dist(ed, com[0], com[1]), com)


def nesm(feet, contact, com):
    """Normalised energy stability margin ``(...)`` m for feet ``(..., 6, 3)`` and COM ``(..., 3)``."""
    f = jnp.vectorize(_nesm_core, signature="(6,3),(6),(3)->()")
    return f(feet, contact, com)


def _fa_edges(ed: _Edges, com, force, moment_com):
    ux, uy, uz = _unit_axes(ed)

    def proj(vx, vy, vz):  # the part normal to the axis
        vu = vx * ux + vy * uy + vz * uz
        return vx - vu * ux, vy - vu * uy, vz - vu * uz

    com, force, moment_com = ([v[i][None] for i in range(3)] for v in (com, force, moment_com))
    lx, ly, lz = proj(ed.ax - com[0], ed.ay - com[1], ed.az - com[2])  # from the COM to the axis
    l_len = jnp.sqrt(lx * lx + ly * ly + lz * lz + 1e-30)
    lx, ly, lz = lx / l_len, ly / l_len, lz / l_len
    fx, fy, fz = proj(force[0], force[1], force[2])
    mu = (moment_com[0] * ux + moment_com[1] * uy + moment_com[2] * uz) / l_len  # n_i = mu u
    # f* = f_i + (l̂ × n_i) / |l|
    sx = fx + (ly * uz - lz * uy) * mu
    sy = fy + (lz * ux - lx * uz) * mu
    sz = fz + (lx * uy - ly * ux) * mu
    s_len = jnp.sqrt(sx * sx + sy * sy + sz * sz + 1e-30)
    cosang = jnp.clip((sx * lx + sy * ly + sz * lz) / s_len, -1.0 + 1e-12, 1.0 - 1e-12)
    # tipping moment of f* (applied at the COM) about the counter-clockwise axis: < 0 restores;
    # a degenerate (segment) support tips to whichever side the force leans.
    cx, cy, cz = com[0] - ed.ax, com[1] - ed.ay, com[2] - ed.az
    m_axis = (cy * sz - cz * sy) * ux + (cz * sx - cx * sz) * uy + (cx * sy - cy * sx) * uz
    restoring = (m_axis <= 0) & ~ed.degenerate
    # the signed angle is ±arccos(cos); order the edges by a key monotone in it, so that one
    # arccos per sample is taken instead of one per edge
    key = jnp.where(restoring, -cosang, cosang - 2.0)
    kmin = jnp.min(jnp.where(ed.valid, key, _BIG), 0)
    out = jnp.where(kmin >= -1.0, arccos(jnp.clip(-kmin, -1.0, 1.0)),
                    -arccos(jnp.clip(kmin + 2.0, -1.0, 1.0)))
    return jnp.where(_has_support(ed), out, NO_SUPPORT)


def _fa_core(feet, contact, com, force, moment_com):
    return _fa_edges(_edges(feet, contact), com, force, moment_com)


def force_angle(feet, contact, com, loads: Loads):
    """Force-angle stability ``(...)`` rad: min over tip-over axes of the signed angle between the
    net force (gravity + buoyancy + drag, with the moment term) and the axis normal."""
    moment_com = loads.moment - jnp.cross(com, loads.force)
    f = jnp.vectorize(_fa_core, signature="(6,3),(6),(3),(3),(3)->()")
    return f(feet, contact, com, loads.force, moment_com)


def _energy_edges(ed: _Edges, force, tensor, down):
    """Energy margin per support state from the loads' resultant ``force`` (3) and moment tensor
    ``tensor`` (3 × 3, ``Σ p_k ⊗ F_k`` about G's origin; entries broadcast against the edges).

    Per edge (unit axis u through a): with r_k = p_k − a, ``A = Σ F_k · r⊥_k`` and
    ``B = Σ F_k · (u × r_k) = u · (M − a × F)``, the work against the loads of a rigid rotation
    θ about the edge is ``W(θ) = (1 − cos θ) A − sin θ B``, whose barrier is
    ``E = A + √(A² + B²)``; ``A = tr T − F·a − uᵀ T u + (F·u)(a·u)`` from the tensor. The
    loads hold the robot down about the edge when ``B ≤ 0`` (``W'(0) = −B ≥ 0``).
    """
    ux, uy, uz = _unit_axes(ed)
    u, a = (ux, uy, uz), (ed.ax, ed.ay, ed.az)
    F = [force[i][None] for i in range(3)]
    T = [[tensor[i][j][None] for j in range(3)] for i in range(3)]
    trace = T[0][0] + T[1][1] + T[2][2]
    moment = (T[1][2] - T[2][1], T[2][0] - T[0][2], T[0][1] - T[1][0])  # Σ p × F
    fa = F[0] * a[0] + F[1] * a[1] + F[2] * a[2]
    fu = F[0] * u[0] + F[1] * u[1] + F[2] * u[2]
    au = a[0] * u[0] + a[1] * u[1] + a[2] * u[2]
    utu = sum(u[i] * (T[i][0] * u[0] + T[i][1] * u[1] + T[i][2] * u[2]) for i in range(3))
    A = trace - fa - utu + fu * au
    m_a = [moment[0] - (a[1] * F[2] - a[2] * F[1]), moment[1] - (a[2] * F[0] - a[0] * F[2]),
           moment[2] - (a[0] * F[1] - a[1] * F[0])]
    B = u[0] * m_a[0] + u[1] * m_a[1] + u[2] * m_a[2]
    tiny = 1e-30
    E = A + jnp.sqrt(A * A + B * B + tiny)
    norm = jnp.sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2] + tiny)
    m = E / norm
    holds = jnp.all(jnp.where(ed.valid, B <= 0, True), 0) & ~jnp.any(ed.degenerate, 0)
    d_in = jnp.min(jnp.where(ed.valid, m, _BIG), 0)
    d_out = jnp.min(jnp.where(ed.valid & ((B > 0) | ed.degenerate), m, _BIG), 0)
    out = jnp.where(holds, d_in, -d_out)
    return jnp.where(_has_support(ed) & down, out, NO_SUPPORT)


def _energy_core(feet, contact, forces, points):
    force = jnp.sum(forces, 0)
    tensor = jnp.sum(points[:, :, None] * forces[:, None, :], 0)
    return _energy_edges(_edges(feet, contact), force, tensor, force[2] < -1e-9)


def energy_margin(feet, contact, forces, points):
    """Energy stability margin ``(...)`` m under any constant loads: feet ``(..., 6, 3)``,
    ``contact (..., 6)``, ``forces (..., L, 3)`` N in G and ``points (..., L, 3)`` m in G where each
    acts.

    Per support edge i (the axis through two adjacent hull feet, unit ``u_i``, through ``a_i``)
    the robot is turned rigidly about the edge with every load held constant in G; the work done
    against the loads is ``W_i(θ) = (1 − cos θ) A_i − sin θ B_i``, ``A_i = Σ_k F_k · r⊥_k``,
    ``B_i = Σ_k F_k · (u_i × r_k)``, ``r_k = p_k − a_i``, and ``E_i = A_i + √(A_i² + B_i²)`` is its
    barrier. The margin is ``min_i E_i / |Σ_k F_k|`` when the loads hold the robot down about
    every edge (``B_i ≤ 0``), else ``−min E_i / |Σ F|`` over the edges it tips about. With the
    weight alone at the COM it is Hirose's :func:`nesm`. ``NO_SUPPORT`` when the feet span no
    support or the loads do not press the robot down (``Σ F_z ≥ 0``); never positive on a
    segment (collinear feet).
    """
    f = jnp.vectorize(_energy_core, signature="(6,3),(6),(l,3),(l,3)->()")
    return f(feet, contact, forces, points)


def _all_core(feet, contact, com, gpt, down, direction, force, moment_com, tensor, per_foot=False):
    """Every margin of one support state, sharing one edge search. ``contact`` may be ``None``;
    the edges are kept in memory where the engine's policy materialises (:mod:`crabgait_jax.compile.policy`);
    ``per_foot``: the edge slots (:func:`_edges`): every valid pair (the per-sample functions'),
    or one per foot (the batch forms')."""
    ed = keep(_edges(feet, contact, per_foot))
    s, ld = _ssm_edges(ed, com)
    return (s, _long_edges(ed, com, direction, s),
            jnp.where(down, _ssm_edges(ed, gpt)[0], NO_SUPPORT),
            _nesm_edges(ed, ld, com),
            _fa_edges(ed, com, force, moment_com),
            _energy_edges(ed, force, tensor, down))


_ORDER = ("ssm", "longitudinal", "ssm_fluid", "nesm", "force_angle", "nesm_fluid")


def _soa_loads(com, loads: Loads, direction):
    """The per-sample arrays ``com (..., 3)``, ``loads`` and ``direction (..., 2)`` as the
    structure-of-arrays drivers take them: one ``(...)`` array per coordinate and tensor entry."""
    vec = lambda v, n: [v[..., i] for i in range(n)]  # noqa: E731
    return (vec(com, 3), vec(loads.force, 3), vec(loads.moment, 3), vec(direction, 2),
            [vec(loads.tensor[..., i, :], 3) for i in range(3)])


def all_margins(feet, contact, com, loads: Loads, direction) -> dict:
    """Every margin of one support state at once, sharing the hull-edge search: a dict of
    ``ssm``, ``longitudinal``, ``ssm_fluid``, ``nesm``, ``force_angle``, ``nesm_fluid`` ``(...)``
    for ``feet (..., 6, 3)`` in G (any heights), ``contact (..., 6)``, ``com (..., 3)``,
    ``direction (..., 2)``.

    ``contact`` may be traced: :func:`_masked` on the arrays moved coordinates-first. When it is
    a NumPy array of shape ``(K, 6)`` matching the sample axis of ``feet (..., K, 6, 3)`` (a
    gait's static support schedule), :func:`all_margins_static`: same values, a fraction of the
    work. Both keep every foot pair as a candidate edge (feet at any heights).
    """
    if isinstance(contact, np.ndarray) and contact.ndim == 2 and feet.ndim >= 3 \
            and contact.shape == feet.shape[-3:-1]:
        return all_margins_static(feet, contact, com, loads, direction)
    shape = jnp.broadcast_shapes(feet.shape[:-2], jnp.shape(contact)[:-1], com.shape[:-1],
                                 loads.force.shape[:-1], direction.shape[:-1])
    feet = jnp.broadcast_to(feet, shape + (6, 3))
    mask = jnp.moveaxis(jnp.broadcast_to(contact, shape + (6,)), -1, 0)  # (6, ...)
    C, F, M, D, T = _soa_loads(com, loads, direction)
    out = _masked(jnp.moveaxis(feet, (-2, -1), (0, 1)), mask, C, F, M, D, T, per_foot=False)
    return {k: jnp.broadcast_to(v, shape) for k, v in out.items()}


def _support_groups(contact: np.ndarray):
    """Samples of a static schedule ``contact (K, 6)`` grouped by support pattern: a list of
    (legs in contact, contiguous runs ``[a, b)`` of samples), in order of first appearance."""
    contact = np.asarray(contact, bool)
    patterns = {}
    for k in range(contact.shape[0]):
        key = tuple(contact[k])
        runs = patterns.setdefault(key, [])
        if runs and runs[-1][1] == k:
            runs[-1][1] = k + 1
        else:
            runs.append([k, k + 1])
    return [([i for i in range(6) if key[i]], runs) for key, runs in patterns.items()]


def _reassemble(groups, results) -> dict:
    """Per-group margin tuples (samples along the last axis) → the dict of :func:`all_margins`
    in sample order."""
    pieces = {}
    for (_, runs), res in zip(groups, results):
        off = 0
        for a, b in runs:
            pieces[a] = [r[..., off:off + b - a] for r in res]
            off += b - a
    order = sorted(pieces)
    return {name: jnp.concatenate([pieces[a][m] for a in order], -1)
            for m, name in enumerate(_ORDER)}


def all_margins_static(feet, contact: np.ndarray, com, loads: Loads, direction) -> dict:
    """:func:`all_margins` for a static support schedule ``contact (K, 6)`` (NumPy bool):
    :func:`_grouped` on the arrays moved coordinates-first (every foot pair a candidate edge).
    Shapes: ``feet (..., K, 6, 3)``, ``com (..., K, 3)``, ``direction (..., K, 2)``; results
    ``(..., K)``.
    """
    shape = jnp.broadcast_shapes(feet.shape[:-2], com.shape[:-1], loads.force.shape[:-1],
                                 direction.shape[:-1])
    feet = jnp.moveaxis(jnp.broadcast_to(feet, shape + (6, 3)), (-2, -1), (0, 1))  # (6, 3, ..., K)
    C, F, M, D, T = (jax.tree.map(lambda v: jnp.broadcast_to(v, shape), x) for x in _soa_loads(com, loads, direction))
    return _grouped(feet, contact, C, F, M, D, T, per_foot=False)


def _grouped(feet, contact: np.ndarray, com, force, moment, direction, tensor, per_foot: bool) -> dict:
    """The margins of a static support schedule ``contact (K, 6)`` (NumPy bool), each support
    pattern's samples evaluated on its contact feet only (``c (c − 1) / 2`` candidate edges, or
    ``c`` slots with ``per_foot``: :func:`_edges`). Structure of arrays, the samples as the minor
    axis: ``feet (6, 3, ..., K)``; ``com``, ``force``, ``moment`` (about G's origin): 3 arrays
    ``(..., K)``; ``direction``: 2; ``tensor``: 3 × 3."""
    F, C = force, com
    down, gpt, moment_com = _soa_load_terms(force, moment, com)
    groups = _support_groups(contact)
    results = []
    for legs, runs in groups:
        def take(x, runs=runs):  # the group's samples of (..., K)
            return jnp.concatenate([x[..., a:b] for a, b in runs], -1)

        if len(legs) < 2:
            n = sum(b - a for a, b in runs)
            results.append([jnp.full(down.shape[:-1] + (n,), NO_SUPPORT, jnp.result_type(F[2]))] * len(_ORDER))
            continue
        f_g = jnp.stack([jnp.stack([take(feet[i][c]) for c in range(3)]) for i in legs])
        vec = lambda v, n: [take(v[c]) for c in range(n)]  # noqa: E731
        results.append(_all_core(f_g, None, vec(C, 3), vec(gpt, 2), take(down), vec(direction, 2),
                                 vec(F, 3), vec(moment_com, 3), [vec(row, 3) for row in tensor],
                                 per_foot=per_foot))
    return _reassemble(groups, results)


def all_margins_soa(feet, contact: np.ndarray, com, force, moment, direction, tensor) -> dict:
    """Every margin of a static support schedule ``contact (K, 6)`` (NumPy bool), coordinates
    first and the samples as the minor axis (structure of arrays): ``feet (6, 3, ..., K)`` in G,
    ``com``, ``force``, ``moment`` (about G's origin) ``(3, ..., K)``, ``direction (2, ..., K)``
    and the loads' ``tensor`` (3 × 3 of ``(..., K)``; see :class:`crabgait_jax.loads.Loads`)
    — arrays or lists of ``(..., K)`` arrays. Returns the dict of :func:`all_margins`, ``(..., K)``,
    by :func:`_grouped` with the hull edges in one slot per foot (``_per_foot``): the feet in
    contact must lie on one plane, as the pipeline's do (z = 0 by construction).
    """
    return _grouped(feet, contact, com, force, moment, direction, tensor, per_foot=True)


def _soa_load_terms(F, M, C):
    """Structure-of-arrays :func:`ground_point` and the moment about the centre of mass: ``down``
    (the net force points down), the ground point ``[x, y]`` and ``moment_com [x, y, z]``."""
    down = F[2] < -1e-9
    fz = jnp.where(down, F[2], -1.0)
    gpt = [-M[1] / fz, M[0] / fz]  # where the line of action meets the ground (see ground_point)
    moment_com = [M[0] - (C[1] * F[2] - C[2] * F[1]), M[1] - (C[2] * F[0] - C[0] * F[2]),
                  M[2] - (C[0] * F[1] - C[1] * F[0])]
    return down, gpt, moment_com


def _masked(feet, mask, com, force, moment, direction, tensor, per_foot: bool) -> dict:
    """The margins with the contact flags as data: every sample evaluated on all six feet with
    the masks ``mask (6, ...)`` (broadcasting against the samples), 15 candidate pairs or six
    slots with ``per_foot``. Arguments as :func:`_grouped`'s."""
    F, C = force, com
    down, gpt, moment_com = _soa_load_terms(force, moment, com)
    f_g = jnp.stack([jnp.stack([feet[i][c] for c in range(3)]) for i in range(6)])
    res = _all_core(f_g, mask, list(C), gpt, down, list(direction), list(F), moment_com,
                    [list(row) for row in tensor], per_foot=per_foot)
    return dict(zip(_ORDER, res))


def all_margins_masked_soa(feet, contact, com, force, moment, direction, tensor) -> dict:
    """:func:`all_margins_soa` with the support schedule as *data*: ``contact (K, 6)`` bool (an
    array, traced or not), every sample evaluated on all six feet with the contact masks
    (:func:`_masked`). One program then serves any schedule of ``K`` samples (the sweep's shared
    kernel); the values are those of the per-pattern evaluation (tested). The hull edges in one
    slot per foot, six instead of 15 pairs: the feet in contact on one plane (see
    :func:`all_margins_soa`)."""
    down = force[2] < -1e-9
    mask = jnp.swapaxes(jnp.asarray(contact), 0, 1).reshape((6,) + (1,) * (down.ndim - 1) + (-1,))
    return _masked(feet, mask, com, force, moment, direction, tensor, per_foot=True)


def hard_min(x, axis: int = -1):
    """The minimum over the cycle (the verdict)."""
    return jnp.min(x, axis=axis)


def soft_min(x, temperature: float = SOFT_MIN_TEMPERATURE, axis: int = -1):
    """Smooth minimum ``−τ log Σ exp(−x/τ)`` for gradients; ``hard_min − τ log K ≤ soft_min ≤ hard_min``."""
    return -temperature * jax.nn.logsumexp(-x / temperature, axis=axis)
