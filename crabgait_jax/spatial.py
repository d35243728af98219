"""Rotations and rigid transforms used by the gait engine (``R = Rz(yaw) · Ry(pitch) · Rx(roll)``).

All functions broadcast over leading batch dimensions: angles ``(...)``, matrices ``(..., 3, 3)``.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["rot_x", "rot_y", "rot_z", "rpy_matrix", "matrix_rpy", "apply", "apply_inverse"]


def _rot(c, s, axis):
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    if axis == 0:
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == 1:
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def rot_x(a):
    a = jnp.asarray(a)
    return _rot(jnp.cos(a), jnp.sin(a), 0)


def rot_y(a):
    a = jnp.asarray(a)
    return _rot(jnp.cos(a), jnp.sin(a), 1)


def rot_z(a):
    a = jnp.asarray(a)
    return _rot(jnp.cos(a), jnp.sin(a), 2)


def rpy_matrix(roll, pitch, yaw):
    """Body attitude ``Rz(yaw) · Ry(pitch) · Rx(roll)`` ``(..., 3, 3)`` (the digest's R_ypr)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def matrix_rpy(R):
    """Inverse of :func:`rpy_matrix`: ``(..., 3, 3)`` → roll, pitch, yaw ``(..., 3)``."""
    pitch = jnp.arcsin(jnp.clip(-R[..., 2, 0], -1.0, 1.0))
    roll = jnp.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = jnp.arctan2(R[..., 1, 0], R[..., 0, 0])
    return jnp.stack([roll, pitch, yaw], -1)


def apply(R, p, x):
    """``R x + p`` for points ``x (..., n, 3)`` and a transform ``R (..., 3, 3)``, ``p (..., 3)``."""
    return jnp.einsum("...ij,...nj->...ni", R, x) + p[..., None, :]


def apply_inverse(R, p, x):
    """``Rᵀ (x − p)``: points in G → the frame (R, p)."""
    return jnp.einsum("...ji,...nj->...ni", R, x - p[..., None, :])
