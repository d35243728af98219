"""Buoyancy and current drag as per-body wrenches on a moving robot (for rigid-body replay).

The static load model (:mod:`crabgait_jax.loads`) sums gravity, buoyancy and drag over a robot
that stands still in the current. Dynamics needs the same physics body by body and relative to
the water: every body gets its own force, applied at its centre of mass (MuJoCo's
``xfrc_applied``), and drag acts on the velocity of the water relative to the moving point.

- Buoyancy ``ρ g V`` upwards at the hull's centre of buoyancy and at each link's COM.
- Hull drag ``½ ρ C_d A |u| u`` at the centre of pressure, ``u = v_water(z) − v_point``, with
  the projected box area ``A = Σ_k |n_k · û| A_k`` of the relative flow direction (as in
  :mod:`~crabgait_jax.loads`, which has the robot at rest: ``u = v_water``).
- Link drag, a cylinder in cross-flow at its mid-point: ``½ ρ C_d D L |u⊥| u⊥``, ``u⊥`` the
  part of the relative flow across the link.
- The current profile is :func:`crabgait_jax.loads.current_at_height` (power law above the floor).

Gravity is left to the physics engine. With the robot at rest the wrenches plus gravity sum to
:func:`crabgait_jax.loads.net_load` (tested at any attitude and current): a second form of the
model, kept because dynamics needs per-body wrenches and relative velocities that the static
sum does not carry.

Shapes: body attitude ``R (..., 3, 3)``, position ``p (..., 3)``, joint angles ``q (..., 6, 4)``;
velocities ``v, w (..., 3)`` (body origin, angular, in G), ``qd (..., 6, 4)``. Results
``(..., 25, 3)``: index 0 the hull, ``1 + 4 i + k`` link k of leg i (0-based).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..model.kinematics import leg_points
from ..model.loads import Current, _drag, _hull_area, current_at_height
from ..model.robot import Robot
from ..model.spatial import mv

__all__ = ["Wrenches", "body_wrenches", "NUM_BODIES"]

NUM_BODIES = 25  # the hull and 24 links


class Wrenches(NamedTuple):
    """``force (..., 25, 3)`` N and ``torque (..., 25, 3)`` N m about each body's COM, in G;
    ``point (..., 25, 3)`` each body's COM in G (where the pair acts)."""

    force: jax.Array
    torque: jax.Array
    point: jax.Array


def body_wrenches(robot: Robot, R, p, q, v, w, qd, cur: Current) -> Wrenches:
    """Buoyancy + drag wrench on every body (see the module docstring), gravity excluded."""
    dt = q.dtype

    # leg points in B (..., 6, 5, 3), (..., 6, 4, 3) and their velocities from the joint rates
    (origins, coms), (d_origins, d_coms) = jax.jvp(lambda qq: leg_points(robot, qq), (q,), (qd,))
    Rx = R[..., None, None, :, :]
    wx = w[..., None, None, :]
    px = p[..., None, None, :]

    def to_g(x_b, xd_b):  # positions and velocities of body-fixed points, in G
        rx = mv(Rx, x_b)
        return rx + px, v[..., None, None, :] + jnp.cross(wx, rx) + mv(Rx, xd_b)

    o_g, o_v = to_g(origins, d_origins)  # (..., 6, 5, 3)
    c_g, _ = to_g(coms, d_coms)  # (..., 6, 4, 3)
    rho, g = robot.water_density, robot.gravity

    # hull: buoyancy at the centre of buoyancy, drag at the centre of pressure
    com_h = mv(R, robot.body_com.astype(dt)) + p
    cob_h = mv(R, robot.body_cob.astype(dt)) + p
    r_cop = mv(R, robot.body_cop.astype(dt))
    cop = r_cop + p
    u_h = current_at_height(robot, cur, cop[..., 2]) - (v + jnp.cross(w, r_cop))
    u_hat_b = jnp.einsum("...ji,...j->...i", R, u_h) / jnp.sqrt(jnp.sum(u_h * u_h, -1, keepdims=True) + 1e-24)
    area = _hull_area(robot, u_hat_b[..., 0], u_hat_b[..., 1], u_hat_b[..., 2])
    f_drag_h = _drag(rho, robot.body_cd, area, u_h)
    f_buoy_h = jnp.zeros_like(f_drag_h).at[..., 2].set(rho * g * robot.body_volume)
    f_h = f_buoy_h + f_drag_h
    t_h = jnp.cross(cob_h - com_h, f_buoy_h) + jnp.cross(cop - com_h, f_drag_h)

    # links: buoyancy at the COM, cross-flow drag at the mid-point
    seg = o_g[..., 1:, :] - o_g[..., :-1, :]  # (..., 6, 4, 3)
    mid = 0.5 * (o_g[..., 1:, :] + o_g[..., :-1, :])
    v_mid = 0.5 * (o_v[..., 1:, :] + o_v[..., :-1, :])
    cur_l = Current(jnp.asarray(cur.speed)[..., None, None], jnp.asarray(cur.direction)[..., None, None])
    u = current_at_height(robot, cur_l, mid[..., 2]) - v_mid
    ss = jnp.sum(seg * seg, -1, keepdims=True) + 1e-24
    u_perp = u - jnp.sum(u * seg, -1, keepdims=True) * seg / ss
    f_drag_l = _drag(rho, robot.leg_cd * robot.leg_diameter, jnp.sqrt(ss[..., 0]), u_perp)
    f_buoy_l = jnp.zeros_like(f_drag_l).at[..., 2].set(
        jnp.broadcast_to(rho * g * robot.link_volume.astype(dt), f_drag_l.shape[:-1]))
    f_l = f_buoy_l + f_drag_l
    t_l = jnp.cross(mid - c_g, f_drag_l)
    batch = f_l.shape[:-3]
    force = jnp.concatenate([f_h[..., None, :], f_l.reshape(batch + (24, 3))], -2)
    torque = jnp.concatenate([t_h[..., None, :], t_l.reshape(batch + (24, 3))], -2)
    point = jnp.concatenate([com_h[..., None, :], c_g.reshape(batch + (24, 3))], -2)
    return Wrenches(force, torque, point)
