"""Leg kinematics of the paper's eq 1-3: DH link transforms, leg and whole-robot FK, Jacobians.

All functions broadcast over any leading batch shape: joint angles ``q`` are ``(..., 6, 4)``,
feet ``(..., 6, 3)``, link frames ``(..., 6, 5, 4, 4)``. They are pure and ``jit``/``vmap``/
``grad``-able in float32 and float64.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..model.batching import batched, per_leg
from ..model.fastmath import sin_cos
from ..compile.policy import keep, plain
from ..model.robot import Robot

__all__ = [
    "dh_transform",
    "base_transform",
    "joint_thetas",
    "leg_frames",
    "forward_kinematics",
    "foot_positions",
    "leg_jacobian",
    "link_coms",
    "leg_points",
    "leg_points_soa",
    "leg_chain_soa",
    "leg_chain_jacobian_soa",
    "robot_com",
]


def dh_transform(theta, d, a, alpha):
    """Eq 3: the Denavit-Hartenberg link transform ``(..., 4, 4)``.

    ``[[cθ, -cα sθ, sα sθ, a cθ], [sθ, cα cθ, -sα cθ, a sθ], [0, sα, cα, d], [0, 0, 0, 1]]``
    (the paper prints α where ``a`` belongs in the last column; the digest settles it).
    """
    theta, d, a, alpha = jnp.broadcast_arrays(theta, d, a, alpha)
    (st, ct), ca, sa = sin_cos(theta), jnp.cos(alpha), jnp.sin(alpha)
    z, o = jnp.zeros_like(theta), jnp.ones_like(theta)
    rows = [
        jnp.stack([ct, -ca * st, sa * st, a * ct], -1),
        jnp.stack([st, ca * ct, -sa * ct, a * st], -1),
        jnp.stack([z, sa, ca, d], -1),
        jnp.stack([z, z, z, o], -1),
    ]
    return jnp.stack(rows, -2)


def base_transform(base_pos):
    """Eq 2: ``B_T_i0 = [[I, B_p_i0], [0, 1]]`` for base positions ``(..., 3)`` → ``(..., 4, 4)``."""
    eye = jnp.broadcast_to(jnp.eye(3, dtype=base_pos.dtype), base_pos.shape[:-1] + (3, 3))
    top = jnp.concatenate([eye, base_pos[..., :, None]], -1)
    bottom = jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], base_pos.dtype), base_pos.shape[:-1] + (4,))
    return jnp.concatenate([top, bottom[..., None, :]], -2)


def joint_thetas(robot: Robot, q):
    """DH θ of every joint ``(..., 6, 4)``: joint angle + DH offset, plus the base yaw on joint 1."""
    off = robot.dh_theta.at[:, 0].add(robot.base_yaw)
    return q + off.astype(q.dtype)


@plain
@batched("(6,4)->(6,5,4,4)")
def leg_frames(robot: Robot, q):
    """Eq 1, every frame of every leg in B: ``(..., 6, 5, 4, 4)`` = base i0, then after joints 1-4.

    Frame 4 is the foot tip i4: ``B_T_i4 = B_T_i0 · A_i1 · A_i2 · A_i3 · A_i4``, by the
    rotation/position chain of :func:`leg_chain_soa` (the DH products of eq 3 without the 4x4
    rows that stay ``[0, 0, 0, 1]``), assembled into homogeneous transforms. Traced without
    fusion barriers (:func:`crabgait_jax.compile.policy.plain`): it runs inside the numerical IK,
    a compiled function whose cached trace must not hold a barrier of the batch it was first
    traced in.
    """
    q = jnp.asarray(q)
    theta = jnp.moveaxis(joint_thetas(robot, q), (-2, -1), (0, 1))  # (6, 4, ...)
    zero, one = jnp.zeros_like(theta[:, 0]), jnp.ones_like(theta[:, 0])
    eye = [[one if i == j else zero for j in range(3)] for i in range(3)]
    frames = [(eye, _base(robot, theta[:, 0]))]
    frames += list(_chain(robot, [sin_cos(theta[:, k])[::-1] for k in range(4)]))
    rows = lambda R, p: [R[i] + [p[i]] for i in range(3)] + [[zero, zero, zero, one]]  # noqa: E731
    T = jnp.stack([jnp.stack([jnp.stack(r, 0) for r in rows(R, p)], 0) for R, p in frames], 0)
    return jnp.moveaxis(T, (0, 1, 2, 3), (-3, -2, -1, -4))  # (5, 4, 4, 6, ...) -> (..., 6, 5, 4, 4)


def foot_positions(robot: Robot, q):
    """Feet in B ``(..., 6, 3)`` by the fused rotation/position chain (no 4x4 products).

    The foot is the last origin of :func:`leg_points`; under ``jit`` the link COMs and the last
    rotation it also computes are dead code and removed by XLA.
    """
    return leg_points(robot, q)[0][..., 4, :]


def forward_kinematics(robot: Robot, q, backend: str = "jax"):
    """Feet in the body frame B ``(..., 6, 3)`` from joint angles ``q (..., 6, 4)``.

    ``backend="jax"`` (default): the DH chain of eq 1-3 in pure JAX. ``backend="mjx"``: MuJoCo
    MJX's ``kinematics`` on the model exported by :func:`crabgait_jax.to_mjcf`.
    """
    if backend == "jax":
        return _fk_jit(robot, q)
    if backend == "mjx":
        from ..model.mjcf import mjx_forward_kinematics

        return mjx_forward_kinematics(robot, q)
    raise ValueError(f"backend = {backend!r}: expected 'jax' or 'mjx'")


_fk_jit = jax.jit(foot_positions)


def _single_leg_fk(robot: Robot, leg: int):
    def f(q4):
        qs = jnp.zeros((6, 4), q4.dtype).at[leg].set(q4)
        return foot_positions(robot, qs)[leg]

    return f


@batched("(6,4)->(6,3,4)")
def leg_jacobian(robot: Robot, q):
    """d foot / d q per leg, by ``jax.jacfwd``: ``(..., 6, 3, 4)``."""
    return jnp.stack([jax.jacfwd(_single_leg_fk(robot, i))(q[i]) for i in range(6)])


def leg_points_soa(robot: Robot, qf):
    """:func:`leg_points` in structure-of-arrays form for ``qf (n, 6, 4)``: lists of 5 origins and
    4 link COMs, each ``[x, y, z]`` of ``(6, n)`` arrays (B frame); see :func:`leg_chain_soa`."""
    off = robot.dh_theta.at[:, 0].add(robot.base_yaw).astype(qf.dtype)
    theta = jnp.transpose(qf, (1, 2, 0)) + off[:, :, None]  # (6, 4, n)
    return leg_chain_soa(robot, theta)


def leg_chain_soa(robot: Robot, theta):
    """The rotation/position chain of eq 1-3 on DH angles ``theta``: a list of 4 ``(6, *batch)``
    arrays, or one ``(6, 4, *batch)`` array (joint angle + DH offset, base yaw on joint 1).
    Returns 5 origins (base, joints 2-4, foot) and 4 link COMs, each ``[x, y, z]`` of
    ``(6, *batch)`` arrays in B.

    The joints' sines and cosines and the frame origins pass :func:`crabgait_jax.compile.policy.keep`
    (kept in memory where the engine's policy says so; the rotation products are not).

    The batch is the minor axis of every intermediate (one array per matrix entry and
    coordinate), so XLA CPU evaluates the chain as wide element-wise loops instead of many tiny
    3x3 blocks.
    """
    origins, coms, _ = _chain_points(robot, theta)
    return origins, coms


def leg_chain_jacobian_soa(robot: Robot, theta):
    """:func:`leg_chain_soa` and the feet's geometric Jacobians from the same chain: returns
    ``(origins, coms, J)``, ``J[a][k]`` the ``(6, *batch)`` entry d foot_a / d q_k in B —
    column ``k`` is ``z_{k-1} × (p_foot − o_{k-1})`` (joint ``k`` turns about frame ``k-1``'s z
    through its origin; frame 0 is the base, z up), as :func:`crabgait_jax.ik.analytic_jacobian`."""
    origins, coms, axes = _chain_points(robot, theta)
    foot = origins[4]
    cols = []
    for k in range(4):
        z, o = axes[k], origins[k]
        d = [foot[i] - o[i] for i in range(3)]
        cols.append([z[1] * d[2] - z[2] * d[1], z[2] * d[0] - z[0] * d[2], z[0] * d[1] - z[1] * d[0]])
    return origins, coms, [[cols[k][a] for k in range(4)] for a in range(3)]


def _chain_points(robot: Robot, theta):
    """The origins, link COMs and joint axes (z of frames 0-3) of :func:`leg_chain_soa`."""
    if isinstance(theta, (list, tuple)):  # one array per joint
        cos_sin = [keep(sin_cos(t)[::-1]) for t in theta]
    else:  # one (6, 4, *batch) array: its sines and cosines in one pass
        st, ct = sin_cos(theta)
        cos_sin = [(ct[:, k], st[:, k]) for k in range(4)]
    c0 = cos_sin[0][0]
    zero = jnp.zeros_like(c0)
    origins, coms, axes = [_base(robot, c0)], [], [[zero, zero, jnp.ones_like(c0)]]
    for k, (R, p) in enumerate(_chain(robot, cos_sin)):
        origins.append(p)
        axes.append([R[i][2] for i in range(3)])
        cm = [per_leg(robot.link_com[:, k, i], p[0]) for i in range(3)]
        coms.append([p[i] + R[i][0] * cm[0] + R[i][1] * cm[1] + R[i][2] * cm[2] for i in range(3)])
    return origins, coms, axes[:4]


def _base(robot: Robot, like):
    """The legs' base positions (eq 2): ``[x, y, z]`` of ``(6, *batch)`` shaped as ``like``."""
    return [jnp.broadcast_to(per_leg(robot.base_pos[:, i], like), like.shape) for i in range(3)]


def _chain(robot: Robot, cos_sin):
    """The frames after joints 1-4 of eq 1-3 from each joint's ``(cos θ, sin θ)`` of
    ``(6, *batch)``: yields ``(R, p)``, the rotation's entries ``R[i][j]`` and the origin
    ``[x, y, z]`` in B (the origins pass :func:`crabgait_jax.compile.policy.keep`)."""
    t0 = cos_sin[0][0]
    shape = t0.shape

    def col(x):  # per-leg constant (6,) -> (6, 1, ...), broadcast against (6, *batch)
        return per_leg(x, t0)

    ca, sa = jnp.cos(robot.dh_alpha), jnp.sin(robot.dh_alpha)
    d, a = robot.dh_d, robot.dh_a
    p, R = _base(robot, t0), None
    for k in range(4):
        c, s = cos_sin[k]
        cak, sak = col(ca[:, k]), col(sa[:, k])
        # DH rotation of joint k (eq 3); its last row is (0, sin α, cos α)
        Rk = [[c, -cak * s, sak * s], [s, cak * c, -sak * c], [None, sak, cak]]
        local = [col(a[:, k]) * c, col(a[:, k]) * s, col(d[:, k])]
        if R is None:
            p = [p[i] + local[i] for i in range(3)]
            R = [[jnp.zeros_like(c) if Rk[i][j] is None else jnp.broadcast_to(Rk[i][j], shape)
                  for j in range(3)] for i in range(3)]
        else:
            p = [p[i] + R[i][0] * local[0] + R[i][1] * local[1] + R[i][2] * local[2] for i in range(3)]
            R = [[R[i][0] * Rk[0][j] + R[i][1] * Rk[1][j] + (0.0 if Rk[2][j] is None else R[i][2] * Rk[2][j])
                  for j in range(3)] for i in range(3)]
        p = keep(p)
        yield R, p


@plain
def leg_points(robot: Robot, q):
    """Frame origins ``(..., 6, 5, 3)`` (base, joints 2-4, foot) and link COMs ``(..., 6, 4, 3)``
    in B, in one pass of the rotation/position chain (no 4x4 products; see
    :func:`leg_points_soa`, transposed back once at the end)."""
    q = jnp.asarray(q)
    batch = q.shape[:-2]
    origins, coms = leg_points_soa(robot, q.reshape((-1, 6, 4)))

    def aos(points, m):  # m lists of 3 (6, n) arrays -> (..., 6, m, 3)
        x = jnp.stack([jnp.stack(pt, 0) for pt in points], 0)  # (m, 3, 6, n)
        return jnp.transpose(x, (3, 2, 0, 1)).reshape(batch + (6, m, 3))

    return aos(origins, 5), aos(coms, 4)


@batched("(6,4)->(6,4,3)")
def link_coms(robot: Robot, q):
    """Centre of mass of every link in B: ``(..., 6, 4, 3)`` (link k's COM given in DH frame k)."""
    return leg_points(robot, q)[1]


@batched("(6,4)->(3)")
def robot_com(robot: Robot, q):
    """Whole-robot centre of mass in B ``(..., 3)``: body plus the 24 link masses."""
    c = link_coms(robot, q)
    m = robot.link_mass.astype(q.dtype)
    total = robot.body_mass + jnp.sum(m)
    return (robot.body_mass * robot.body_com + jnp.sum(c * m[..., None], axis=(0, 1))) / total
