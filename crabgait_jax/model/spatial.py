"""Rotations and rigid transforms used by the gait engine (``R = Rz(yaw) · Ry(pitch) · Rx(roll)``).

All functions broadcast over leading batch dimensions: angles ``(...)``, matrices ``(..., 3, 3)``.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ..model.fastmath import sin_cos

__all__ = ["rot_x", "rot_y", "rot_z", "rpy_matrix", "matrix_rpy", "apply", "apply_inverse", "mm",
           "mv", "mtv", "wrap_angle", "quat_multiply", "quat_x", "quat_z", "quat_matrix", "rpy_quat"]


# Small fixed-size products as broadcast-multiply-and-sum: XLA fuses these into the surrounding
# element-wise loop, where a dot_general on 3x3 / 4x4 blocks is far slower on CPU.
def _dot(terms):
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def mm(A, B):
    """``A @ B`` for ``(..., n, k)`` and ``(..., k, m)`` of equal rank (unrolled)."""
    n, k, m = A.shape[-2], A.shape[-1], B.shape[-1]
    rows = [jnp.stack([_dot([A[..., i, l] * B[..., l, j] for l in range(k)]) for j in range(m)], -1)
            for i in range(n)]
    return jnp.stack(rows, -2)


def mv(A, v):
    """``A @ v`` for ``(..., n, k)`` and ``(..., k)`` of equal batch rank (unrolled)."""
    n, k = A.shape[-2], A.shape[-1]
    return jnp.stack([_dot([A[..., i, l] * v[..., l] for l in range(k)]) for i in range(n)], -1)


def mtv(A, v):
    """``Aᵀ @ v`` for ``(..., k, n)`` and ``(..., k)`` (unrolled)."""
    k, n = A.shape[-2], A.shape[-1]
    return jnp.stack([_dot([A[..., l, i] * v[..., l] for l in range(k)]) for i in range(n)], -1)


def wrap_angle(x):
    """``x`` wrapped to ``[−π, π]`` by subtracting whole turns (no transcendentals; gradient 1)."""
    two_pi = 2.0 * jnp.pi
    return x - two_pi * jnp.round(x / two_pi)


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
    return _rot(*sin_cos(a)[::-1], 0)


def rot_y(a):
    a = jnp.asarray(a)
    return _rot(*sin_cos(a)[::-1], 1)


def rot_z(a):
    a = jnp.asarray(a)
    return _rot(*sin_cos(a)[::-1], 2)


def rpy_matrix(roll, pitch, yaw):
    """Body attitude ``Rz(yaw) · Ry(pitch) · Rx(roll)`` ``(..., 3, 3)`` (the digest's R_ypr)."""
    return mm(mm(rot_z(yaw), rot_y(pitch)), rot_x(roll))


def matrix_rpy(R, xp=jnp):
    """Inverse of :func:`rpy_matrix`: ``(..., 3, 3)`` → roll, pitch, yaw ``(..., 3)`` (``xp``:
    ``jax.numpy``, or ``numpy`` for float64 NumPy records whatever JAX's precision)."""
    pitch = xp.arcsin(xp.clip(-R[..., 2, 0], -1.0, 1.0))
    roll = xp.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = xp.arctan2(R[..., 1, 0], R[..., 0, 0])
    return xp.stack([roll, pitch, yaw], -1)


def apply(R, p, x):
    """``R x + p`` for points ``x (..., n, 3)`` and a transform ``R (..., 3, 3)``, ``p (..., 3)``."""
    return mv(R[..., None, :, :], x) + p[..., None, :]


def apply_inverse(R, p, x):
    """``Rᵀ (x − p)``: points in G → the frame (R, p)."""
    return mtv(R[..., None, :, :], x - p[..., None, :])


# Quaternions are (w, x, y, z), MuJoCo's order.

def quat_multiply(a, b):
    """The Hamilton product ``a b`` of two quaternions ``(4,)`` (NumPy)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def quat_x(a: float):
    """The quaternion of a turn by the scalar angle ``a`` about x."""
    return np.array([math.cos(a / 2), math.sin(a / 2), 0.0, 0.0])


def quat_z(a: float):
    """The quaternion of a turn by the scalar angle ``a`` about z."""
    return np.array([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])


def quat_matrix(qw, xp=jnp):
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``(..., 4)`` (any norm; ``xp``:
    ``jax.numpy`` or ``numpy``)."""
    w, x, y, z = (qw[..., i] for i in range(4))
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n
    return xp.stack([
        xp.stack([1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)], -1),
        xp.stack([s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)], -1),
        xp.stack([s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)], -1),
    ], -2)


def rpy_quat(rpy):
    """The quaternions of ``Rz(yaw) Ry(pitch) Rx(roll)`` for ``rpy (..., 3)`` (NumPy)."""
    r, p, y = (np.asarray(rpy)[..., i] / 2 for i in range(3))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], -1)
