"""Posture control about a movable rotation centre (eq 12-16) and the mixed gait.

With all six feet on the ground the body moves in six degrees of freedom — roll φ, pitch χ,
yaw ψ about the rotation frame R (origin ``centre`` in B; the body centre by default) and
surge/sway/heave — while the feet stay fixed in G. A posture offset ``dp_B = [dφ dχ dψ dx dy dz]``
(rad, m) composes with the walking pose ``G_T_B^p``:

    G_T_B = G_T_B^p · B_T_R^init · R_ypr · (B_T_R^init)^-1                       (eq 13, 15)
    B_T_i4 = (G_T_B)^-1 · G_T_B^init · B_T_i4^init                                (eq 12, 16)

The translation part of dp_B is expressed in the walking (heading) frame, so surge is forward.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..model.spatial import apply_inverse, mm, mv, rot_z, rpy_matrix

__all__ = ["posture_transform", "body_transform", "body_pose_vector", "feet_in_body", "cosine_blend"]


def cosine_blend(u):
    """Eq 6 shape with n = 1: ``0.5 (1 − cos(π u))`` for ``u = t / T`` in [0, 1]."""
    return 0.5 * (1.0 - jnp.cos(jnp.pi * u))


def posture_transform(posture, centre):
    """``B_T_R · R_ypr · (B_T_R)^-1`` with the translation offset: (R ``(..., 3, 3)``, p ``(..., 3)``).

    ``posture (..., 6)`` = roll, pitch, yaw, x, y, z; ``centre (..., 3)`` the origin of R in B.
    """
    R = rpy_matrix(posture[..., 0], posture[..., 1], posture[..., 2])
    p = posture[..., 3:6] + centre - mv(R, centre)
    return R, p


def body_transform(walk_xy, walk_yaw, body_height, posture, centre):
    """Eq 13: body pose in G = walking pose (x, y, height, yaw) ∘ posture about R.

    ``walk_xy (..., 2)``, ``walk_yaw (...)``, ``body_height (...)`` → (R ``(..., 3, 3)``, p ``(..., 3)``).
    """
    Rw = rot_z(walk_yaw)
    pw = jnp.concatenate([walk_xy, body_height[..., None]], -1)
    Rp, pp = posture_transform(posture, centre)
    return mm(Rw, Rp), pw + mv(Rw, pp)


def body_pose_vector(walk_xy, walk_yaw, body_height, posture, centre):
    """``body_pose (..., 6)`` = x, y, z, roll, pitch, yaw in G (yaw adds: R = Rz(ψw + dψ) Ry Rx)."""
    _, p = body_transform(walk_xy, walk_yaw, body_height, posture, centre)
    return jnp.concatenate([p, posture[..., 0:1], posture[..., 1:2],
                            (walk_yaw + posture[..., 2])[..., None]], -1)


def feet_in_body(feet_ground, walk_xy, walk_yaw, body_height, posture, centre):
    """Eq 16: feet fixed in G ``(..., 6, 3)`` seen from the moved body, ``(..., 6, 3)`` in B."""
    R, p = body_transform(walk_xy, walk_yaw, body_height, posture, centre)
    return apply_inverse(R, p, feet_ground)
