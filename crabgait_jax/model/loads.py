"""Non-contact loads on the submerged robot: gravity, buoyancy and current drag.

- Gravity ``−m g`` at the whole-robot centre of mass (body + 24 links).
- Buoyancy ``ρ g V`` at the centre of buoyancy (hull volume at ``body.centre_of_buoyancy``, each
  link's volume at its centre of mass).
- Current drag ``½ ρ C_d A |v| v``: a uniform horizontal current of given speed and direction
  (where the water flows to, rad from +x of G counter-clockwise) with a power-law boundary-layer
  profile ``v(z) = v_ref (z / z_ref)^p`` above the sea floor. The hull's projected area depends on
  its attitude (a box: ``Σ_k |n_k · v̂| A_k``) and it acts at the configured centre of pressure; each
  leg link is a cylinder in cross-flow (``½ ρ C_d D L |v⊥| v⊥``) at its mid-point. Crouching lowers
  the hull into slower water; pitching changes the area the current sees.

One implementation, :func:`loads_soa`, in structure-of-arrays form (one array per coordinate,
the samples as the minor axis), evaluated in the body frame B where the leg points are computed:
the mass- and volume-weighted sums are moved to G once, only the heights of the link mid-points
are taken in G (for the profile), and the leg drag is summed in B and rotated once.
:func:`net_load` is its array-of-structures face, any batch shape. The NumPy reference
(``crabgait_jax.bench.numpy_ref.loads``) moves every point to G instead; a test holds the two
together at any attitude.

Shapes: joint angles ``(..., 6, 4)``, body pose ``(..., 6)``; results ``(..., 3)``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..compile.policy import keep, plain
from ..model.batching import per_leg
from ..model.fastmath import sin_cos
from ..model.kinematics import leg_points_soa
from ..model.robot import Robot
from ..model.spatial import rpy_matrix

__all__ = ["Current", "current", "Loads", "net_load", "loads_soa", "current_at_height", "body_frame"]

_MIN_HEIGHT = 0.02  # m: the profile is evaluated no lower than this above the floor


@dataclasses.dataclass(frozen=True)
class Current:
    """A uniform current: ``speed (...)`` m/s at the reference height, ``direction (...)`` rad
    (where the water flows to, from +x of G, counter-clockwise)."""

    speed: jax.Array
    direction: jax.Array


jax.tree_util.register_dataclass(Current, data_fields=["speed", "direction"], meta_fields=[])


def current(speed=0.0, direction=0.0, dtype=None) -> Current:
    dt = dtype or jnp.result_type(float)
    return Current(jnp.asarray(speed, dt), jnp.asarray(direction, dt))


class Loads(NamedTuple):
    """Net non-contact load in G: ``force (..., 3)`` N, ``moment (..., 3)`` N m about G's origin,
    ``com (..., 3)`` the centre of mass, the parts (``gravity``, ``buoyancy``, ``drag`` forces),
    and ``tensor (..., 3, 3)`` N m: ``Σ_k p_k ⊗ F_k`` over every load ``F_k`` and the point
    ``p_k`` in G where it acts (gravity at the COM, buoyancy at the centre of buoyancy, hull drag
    at the centre of pressure, each link's drag at its mid-point). The moment is its
    antisymmetric part; the energy margin under these loads needs the rest
    (:func:`crabgait_jax.margins.energy_margin`)."""

    force: jax.Array
    moment: jax.Array
    com: jax.Array
    gravity: jax.Array
    buoyancy: jax.Array
    drag: jax.Array
    tensor: jax.Array


def body_frame(body_pose):
    """(R ``(..., 3, 3)``, p ``(..., 3)``) of ``body_pose (..., 6)`` = x, y, z, roll, pitch, yaw."""
    return rpy_matrix(body_pose[..., 3], body_pose[..., 4], body_pose[..., 5]), body_pose[..., :3]


def _profile_speed(robot: Robot, speed, z):
    """Current speed at heights ``z`` above the floor: ``v_ref (z / z_ref)^p``, with the power
    written as ``exp(p log ·)`` (several times cheaper than ``pow`` on XLA CPU)."""
    zc = jnp.maximum(z, _MIN_HEIGHT)
    return speed * jnp.exp(robot.current_exponent * jnp.log(zc / robot.current_ref_height))


def current_at_height(robot: Robot, cur: Current, z):
    """Current velocity ``(..., 3)`` in G at heights ``z (...)`` above the floor (power-law profile)."""
    s = _profile_speed(robot, cur.speed, z)
    return jnp.stack([s * jnp.cos(cur.direction), s * jnp.sin(cur.direction), jnp.zeros_like(s)], -1)


def _hull_area(robot: Robot, dx, dy, dz):
    """Projected area of the hull box seen by a flow along the unit direction (dx, dy, dz) in B:
    ``Σ_k |n_k · d| A_k`` over the faces normal to body x, y and z."""
    L, W, H = robot.body_size.astype(dx.dtype)
    return jnp.abs(dx) * (W * H) + jnp.abs(dy) * (L * H) + jnp.abs(dz) * (L * W)


def _drag(rho, cd, area, v):
    """Quadratic drag ``½ ρ C_d A |v| v`` of velocities ``v (..., 3)`` on areas ``(...)``."""
    speed = jnp.sqrt(jnp.sum(v * v, -1, keepdims=True) + 1e-24)
    return 0.5 * rho * cd * area[..., None] * speed * v


@plain
def net_load(robot: Robot, q, body_pose, cur: Current, body_velocity=None) -> Loads:
    """Gravity + buoyancy + drag on the robot at joint angles ``q (..., 6, 4)`` and pose ``(..., 6)``:
    :class:`Loads` of ``(..., 3)`` fields (``tensor (..., 3, 3)``).

    ``cur`` leaves broadcast against the batch dims of ``body_pose``. ``body_velocity (..., 2)``
    (optional): the body's horizontal velocity in G, the drag then taken on the water's velocity
    relative to it (:func:`loads_soa`). The batch is flattened to the samples axis of
    :func:`loads_soa` (one model for a sample and for the sweep's kernel).
    """
    q, body_pose = jnp.asarray(q), jnp.asarray(body_pose)
    dt = q.dtype
    shapes = () if body_velocity is None else (jnp.shape(body_velocity)[:-1],)
    batch = jnp.broadcast_shapes(q.shape[:-2], body_pose.shape[:-1], jnp.shape(cur.speed),
                                 jnp.shape(cur.direction), *shapes)
    n = math.prod(batch)
    qf = jnp.broadcast_to(q, batch + (6, 4)).reshape(n, 6, 4)
    pose = jnp.broadcast_to(body_pose, batch + (6,)).reshape(n, 6).astype(dt)
    flat = lambda v: jnp.broadcast_to(jnp.asarray(v, dt), batch).reshape(n)  # noqa: E731
    origins, coms = leg_points_soa(robot, qf)
    R, p = body_frame(pose)
    vel = None if body_velocity is None else [flat(body_velocity[..., i]) for i in range(2)]
    ld = loads_soa(robot, origins, coms, [[R[:, i, j] for j in range(3)] for i in range(3)],
                   [p[:, i] for i in range(3)], flat(cur.speed), flat(cur.direction), vel)
    vec = lambda v: jnp.stack(v, -1).reshape(batch + (3,))  # noqa: E731
    tensor = jnp.stack([jnp.stack(row, -1) for row in ld.tensor], -2).reshape(batch + (3, 3))
    return Loads(vec(ld.force), vec(ld.moment), vec(ld.com), vec(ld.gravity), vec(ld.buoyancy),
                 vec(ld.drag), tensor)


def _legsum(x):
    """Sum over the leading leg axis of ``(6, *batch)``, unrolled (stays element-wise for XLA)."""
    out = x[0]
    for i in range(1, x.shape[0]):
        out = out + x[i]
    return out


def _leg_drag_soa(robot: Robot, origins, R, p, speed, d, zero, v_body=None):
    """The links' drag summed over the legs, in B: force, moment about B's origin and
    ``Σ m ⊗ f`` (3 × 3), lists of ``(*batch)`` arrays, for the flow direction ``d`` in B.

    Cylinders in cross-flow at the link mid-points: segment s, mid-point m, flow speed
    v(z_G(m)): v⊥ = v (d − (d·s) s / |s|²), |v⊥| = v √(|s|² − (d·s)²) / |s|, so
    f = ½ ρ C_d D |s| |v⊥| v⊥ = ½ ρ C_d D v² √(|s|² − (d·s)²) (d − (d·s) s / |s|²).
    ``v_body`` (``[x, y, z]`` in B, optional): the body's velocity; the flow is then
    u = v d − v_body and f = ½ ρ C_d D √(|s|² |u|² − (u·s)²) (u − (u·s) s / |s|²)."""
    def cross(u, v):
        return [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]

    def col(x):
        return per_leg(x, origins[0][0])

    f_b, m_b = [zero] * 3, [zero] * 3
    x_b = [[zero] * 3 for _ in range(3)]  # Σ m ⊗ f of the links, in B
    c0 = 0.5 * robot.water_density * robot.leg_cd * robot.leg_diameter
    # per-sample values meet the per-leg (6, *batch) arrays with an explicit leg axis
    R2, p2, sp = [R[2][j][None] for j in range(3)], p[2][None], jnp.asarray(speed)[None]
    dx, dy, dz = (c[None] for c in d)
    vb = None if v_body is None else [c[None] for c in v_body]
    for k in range(4):
        s_ = [origins[k + 1][i] - origins[k][i] for i in range(3)]
        m_ = [0.5 * (origins[k + 1][i] + origins[k][i]) for i in range(3)]
        z_g = R2[0] * m_[0] + R2[1] * m_[1] + R2[2] * m_[2] + p2
        # |s|² is the link's a² + d² (its DH row): a per-leg constant, so d·s / |s|² is a product
        ss = col(robot.dh_a[:, k] ** 2 + robot.dh_d[:, k] ** 2 + 1e-24)
        v_leg = _profile_speed(robot, sp, z_g)
        # only the drag factor (log, exp, sqrt) is kept; the force terms are cheaper recomputed in
        # the sums that use them than stored
        if v_body is None:
            ds = dx * s_[0] + dy * s_[1] + dz * s_[2]
            kk = ds * (1.0 / ss)
            c_leg = keep(c0 * v_leg * v_leg * jnp.sqrt(jnp.maximum(ss - ds * ds, 0.0) + 1e-24))
            f_ = [c_leg * (dx - kk * s_[0]), c_leg * (dy - kk * s_[1]), c_leg * (dz - kk * s_[2])]
        else:
            u = [v_leg * dx - vb[0], v_leg * dy - vb[1], v_leg * dz - vb[2]]
            us = u[0] * s_[0] + u[1] * s_[1] + u[2] * s_[2]
            uu = u[0] * u[0] + u[1] * u[1] + u[2] * u[2]
            c_leg = keep(c0 * jnp.sqrt(jnp.maximum(ss * uu - us * us, 0.0) + 1e-24))
            ku = us * (1.0 / ss)
            f_ = [c_leg * (u[i] - ku * s_[i]) for i in range(3)]
        mf = cross(m_, f_)
        f_b = [f_b[i] + _legsum(f_[i]) for i in range(3)]
        m_b = [m_b[i] + _legsum(mf[i]) for i in range(3)]
        x_b = [[x_b[i][j] + _legsum(m_[i] * f_[j]) for j in range(3)] for i in range(3)]
    return keep((f_b, m_b, x_b))


def _hull_drag_soa(robot: Robot, R, v_hull, flow, d, velocity=None):
    """The hull's drag ``½ ρ C_d A |u| u`` in G, ``[x, y, z]`` of ``(*batch)``, the box's area
    projected along the flow: ``u = v_hull (cos ψ, sin ψ, 0)`` (``flow`` = cos ψ, sin ψ; ``d``
    its direction in B), less the body's ``velocity [vx, vy]`` where given."""
    cd, sd = flow
    zero = jnp.zeros_like(v_hull)
    if velocity is None:
        c_hull = 0.5 * robot.water_density * robot.body_cd * _hull_area(robot, *d) \
            * jnp.sqrt(v_hull * v_hull + 1e-24) * v_hull
        return [c_hull * cd, c_hull * sd, zero]
    ux, uy = v_hull * cd - velocity[0], v_hull * sd - velocity[1]
    u_norm = jnp.sqrt(ux * ux + uy * uy + 1e-24)
    area = _hull_area(robot, *[(R[0][i] * ux + R[1][i] * uy) / u_norm for i in range(3)])
    c_hull = 0.5 * robot.water_density * robot.body_cd * area * u_norm
    return [c_hull * ux, c_hull * uy, zero]


def loads_soa(robot: Robot, origins, coms, R, p, speed, direction, velocity=None) -> Loads:
    """The load model in structure-of-arrays form, evaluated in the body frame B.

    ``origins`` (5) and ``coms`` (4): lists of ``[x, y, z]`` of ``(6, *batch)`` arrays in B, as from
    :func:`crabgait_jax.kinematics.leg_chain_soa`; ``R`` the body attitude as a 3 × 3 nested list
    and ``p`` its position as a list of 3, of ``(*batch)`` arrays; ``speed``, ``direction``
    ``(*batch)``. Returns :class:`Loads` whose fields are lists of 3 ``(*batch)`` arrays (in G;
    ``tensor`` a 3 × 3 nested list).

    ``velocity`` (optional) ``[vx, vy]`` of ``(*batch)``: the body's horizontal velocity in G.
    The drag then acts on the water's velocity relative to the translating body at every point,
    ``u = v(z) (cos ψ, sin ψ, 0) − v_body`` (the hull's projected area along ``û``, each link's
    cross-flow part of ``u``): :mod:`crabgait_jax.model.hydro`'s replay model for a body that
    translates, summed (tested to 1e-9); the body's rotation and the legs' motion relative to
    it are left out.

    The mass- and volume-weighted sums of the link COMs are moved to G once, only the heights of
    the link mid-points are taken in G (for the profile), and the leg drag is summed in B and
    rotated once. The per-link drag terms pass :func:`crabgait_jax.compile.policy.keep`.
    """
    dt = origins[0][0].dtype

    def to_g(v):  # R v + p
        return [R[i][0] * v[0] + R[i][1] * v[1] + R[i][2] * v[2] + p[i] for i in range(3)]

    def rot(v):  # R v
        return [R[i][0] * v[0] + R[i][1] * v[1] + R[i][2] * v[2] for i in range(3)]

    def cross(u, v):
        return [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]

    def col(x):
        return per_leg(x, origins[0][0])

    m_links, v_links = robot.link_mass.astype(dt), robot.link_volume.astype(dt)
    m_tot = robot.body_mass + jnp.sum(m_links)
    v_tot = robot.body_volume + jnp.sum(v_links)
    bcom, bcob, bcop = (robot.body_com.astype(dt), robot.body_cob.astype(dt), robot.body_cop.astype(dt))
    com_b = [(robot.body_mass * bcom[i] + _legsum(sum(col(m_links[:, k]) * coms[k][i] for k in range(4))))
             / m_tot for i in range(3)]
    cob_b = [(robot.body_volume * bcob[i] + _legsum(sum(col(v_links[:, k]) * coms[k][i] for k in range(4))))
             / jnp.maximum(v_tot, 1e-12) for i in range(3)]
    com_b, cob_b = keep((com_b, cob_b))
    com, cob, cop = to_g(com_b), to_g(cob_b), to_g([bcop[i] for i in range(3)])
    g, rho = robot.gravity, robot.water_density
    zero = jnp.zeros_like(com[0])
    f_grav = [zero, zero, zero - m_tot * g]
    f_buoy = [zero, zero, zero + rho * g * v_tot]
    # the flow direction in B: d = Rᵀ (cos ψ, sin ψ, 0)
    cd, sd = keep(sin_cos(direction)[::-1])
    dx, dy, dz = keep([R[0][i] * cd + R[1][i] * sd for i in range(3)])
    f_body = _hull_drag_soa(robot, R, _profile_speed(robot, speed, cop[2]), (cd, sd), (dx, dy, dz), velocity)
    v_body = None if velocity is None else keep([R[0][i] * velocity[0] + R[1][i] * velocity[1]
                                                 for i in range(3)])  # in B
    # leg drag: cylinders in cross-flow at the link mid-points, summed in B and rotated once
    f_b, m_b, x_b = _leg_drag_soa(robot, origins, R, p, speed, (dx, dy, dz), zero, v_body)
    f_leg = rot(f_b)
    m_leg = [a + b for a, b in zip(rot(m_b), cross(p, f_leg))]  # about G's origin
    force = [f_grav[i] + f_buoy[i] + f_body[i] + f_leg[i] for i in range(3)]
    terms = [cross(com, f_grav), cross(cob, f_buoy), cross(cop, f_body), m_leg]
    moment = [sum(t[i] for t in terms) for i in range(3)]
    # Σ p ⊗ F (see Loads): R (Σ m ⊗ f) Rᵀ + p ⊗ F_leg for the links; gravity and buoyancy are vertical
    rx = [rot([x_b[0][j], x_b[1][j], x_b[2][j]]) for j in range(3)]  # columns of R X
    rxr = [[sum(rx[k][i] * R[j][k] for k in range(3)) for j in range(3)] for i in range(3)]
    tensor = [[rxr[i][j] + p[i] * f_leg[j] + cop[i] * f_body[j]
               + (com[i] * f_grav[2] + cob[i] * f_buoy[2] if j == 2 else 0.0)
               for j in range(3)] for i in range(3)]
    return keep(Loads(force, moment, com, f_grav, f_buoy, [f_body[i] + f_leg[i] for i in range(3)],
                      tensor))
