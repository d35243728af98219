"""Inverse kinematics (Fig 4): numerical Levenberg-Marquardt with a redundancy rule, and a
closed-form fast path for the same rule.

Four joints for a 3-D foot position leave one redundant degree of freedom. The robot config picks
the rule that removes it:

- ``foot_angle``: the last link keeps a set angle to the body's xy plane
  (``θ2 + θ3 + θ4 = foot_angle`` in the leg plane). This makes the problem square (4 equations,
  4 unknowns) with a unique knee-up/knee-down branch, solved exactly by :func:`solve_ik_closed_form`.
- ``nominal``: the joint vector closest to the nominal stance among those reaching the target
  (damped least squares on the position with a null-space pull towards ``q_nominal``).

Shapes: targets ``(..., 6, 3)`` in B, joint angles ``(..., 6, 4)``, residual and reachable ``(..., 6)``.
Gradients flow through the numerical solver by **unrolled** differentiation of its fixed number
of iterations (``lax.scan``), and through the closed form analytically. Unreachable or singular
targets never give NaN: they are flagged ``reachable = False``.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._fastmath import arccos, atan2
from .kinematics import foot_positions, joint_thetas, leg_frames
from ._batching import batched, per_leg
from .robot import Robot
from .spatial import wrap_angle

__all__ = ["IKResult", "solve_ik", "solve_ik_closed_form", "closed_form_soa", "solve_ik_numerical", "analytic_jacobian",
           "sample_workspace_q"]


class IKResult(NamedTuple):
    """``q (..., 6, 4)`` joint angles, ``residual (..., 6)`` foot error in m, ``reachable (..., 6)``."""

    q: jax.Array
    residual: jax.Array
    reachable: jax.Array


def _angle_diff(y1, x1, y2, x2):
    """``atan2(y1, x1) − atan2(y2, x2)`` modulo 2π, with one ``atan2``."""
    return atan2(y1 * x2 - x1 * y2, x1 * x2 + y1 * y2)


def ik_verdict(robot: Robot, qs, ds, extra_ok=True, legs_first: bool = False):
    """Residual and reachable flag from joint angles and foot errors, per coordinate.

    ``qs``: 4 joint-angle arrays, ``ds``: 3 foot-error arrays (reached − target), all of one shape
    with the leg axis last (``(..., 6)``) or, with ``legs_first``, first (``(6, *batch)``, structure
    of arrays). Returns ``residual`` (m; ``inf`` where not finite) and
    ``reachable`` = residual ≤ tolerance ∧ within the joint limits ∧ ``extra_ok``.
    """
    ref = qs[0]
    col = (lambda c: per_leg(c, ref)) if legs_first else (lambda c: jnp.asarray(c, ref.dtype))  # noqa: E731
    ss = ds[0] * ds[0] + ds[1] * ds[1] + ds[2] * ds[2]
    pos = ss > 0
    res = jnp.where(pos, jnp.sqrt(jnp.where(pos, ss, 1.0)), 0.0)  # |d| with a finite gradient at 0
    lim_tol = 1e-9 if ref.dtype == jnp.float64 else 1e-5
    ok = (res <= robot.ik_tolerance) & extra_ok & jnp.isfinite(res)
    for k, qk in enumerate(qs):
        ok = ok & (qk >= col(robot.q_min[:, k] - lim_tol)) & (qk <= col(robot.q_max[:, k] + lim_tol))
    return jnp.where(jnp.isfinite(res), res, jnp.inf), ok


def _within_limits(robot: Robot, q, tol):
    return jnp.all((q >= (robot.q_min - tol).astype(q.dtype)) & (q <= (robot.q_max + tol).astype(q.dtype)), axis=-1)


def _finish(robot: Robot, q, target, extra_ok=True):
    """Residual, reachable flag, and NaN-free output for a candidate solution ``q (..., 6, 4)``.
    (:func:`ik_verdict` is the same test per coordinate, for the batch-minor kernel; written
    with whole ``(..., 6, 4)`` arrays here, it is 1.3 x faster under ``vmap``: measured.)"""
    q = jnp.where(jnp.isfinite(q), q, robot.q_nominal.astype(q.dtype))
    d = foot_positions(robot, q) - target
    ss = jnp.sum(d * d, axis=-1)
    pos = ss > 0
    res = jnp.where(pos, jnp.sqrt(jnp.where(pos, ss, 1.0)), 0.0)  # |d| with a finite gradient at 0
    tol = robot.ik_tolerance
    lim_tol = jnp.asarray(1e-9, q.dtype) if q.dtype == jnp.float64 else jnp.asarray(1e-5, q.dtype)
    ok = (res <= tol) & _within_limits(robot, q, lim_tol) & extra_ok & jnp.isfinite(res)
    return IKResult(q, jnp.where(jnp.isfinite(res), res, jnp.inf), ok)


@batched("(6,3)->(6,4),(6),(6)")
def _closed_form(robot: Robot, p):
    return tuple(_closed_form_core(robot, p))


@jax.jit
def solve_ik_closed_form(robot: Robot, feet_body) -> IKResult:
    """Closed-form IK for the ``foot_angle`` rule on legs with ``alpha = [±π/2, 0, 0, 0]``.

    ``feet_body (..., 6, 3)`` → :class:`IKResult`. The knee branch is the nominal stance's.
    Angles are wrapped to within π of the nominal stance.
    """
    return IKResult(*_closed_form(robot, feet_body))


def closed_form_soa(robot: Robot, x, y, z):
    """The closed-form IK in structure-of-arrays form: target coordinates in B ``x, y, z
    (6, *batch)`` → joint angles (a list of 4 ``(6, *batch)`` arrays, wrapped to within π of the
    nominal stance) and the geometric feasibility ``(6, *batch)`` (the target is in the leg's
    reach). No residual check: see :func:`solve_ik_closed_form`.
    """
    dtype = x.dtype
    col = lambda c: per_leg(c, x)  # noqa: E731
    eps = jnp.asarray(1e-12 if dtype == jnp.float64 else 1e-6, dtype)
    d, a = robot.dh_d, robot.dh_a
    sig = col(jnp.sign(jnp.sin(robot.dh_alpha[:, 0])))
    rx, ry, rz = x - col(robot.base_pos[:, 0]), y - col(robot.base_pos[:, 1]), z - col(robot.base_pos[:, 2])
    lateral = col(d[:, 1] + d[:, 2] + d[:, 3])
    radial2 = rx * rx + ry * ry - lateral * lateral
    radial = jnp.sqrt(jnp.maximum(radial2, eps))  # a1 + x in the leg plane
    th1 = _angle_diff(ry, rx, -sig * lateral, radial)
    X = radial - col(a[:, 0])
    Y = sig * (rz - col(d[:, 0]))
    phi = sig * col(robot.foot_angle)
    Xw = X - col(a[:, 3]) * jnp.cos(phi)
    Yw = Y - col(a[:, 3]) * jnp.sin(phi)
    a1, a2 = col(a[:, 1]), col(a[:, 2])
    c3 = (Xw * Xw + Yw * Yw - a1 * a1 - a2 * a2) / (2 * a1 * a2)
    geom_ok = (jnp.abs(c3) <= 1) & (radial2 > 0)
    c3c = jnp.clip(c3, -1 + eps, 1 - eps)
    th_nom = joint_thetas(robot, robot.q_nominal)
    knee = col(jnp.where(jnp.sin(th_nom[:, 2]) < 0, -1.0, 1.0))
    th3 = knee * arccos(c3c)
    s3 = knee * jnp.sqrt(1.0 - c3c * c3c)  # sin θ3 (cos θ3 = c3c)
    th2 = _angle_diff(Yw, Xw, a2 * s3, a1 + a2 * c3c)
    th4 = phi - th2 - th3
    off = joint_thetas(robot, jnp.zeros_like(robot.q_nominal))
    q = []
    for k, th in enumerate((th1, th2, th3, th4)):
        qn = col(robot.q_nominal[:, k])
        q.append(qn + wrap_angle(th - col(off[:, k]) - qn))
    return q, geom_ok


def _closed_form_core(robot: Robot, p) -> IKResult:
    q, geom_ok = closed_form_soa(robot, p[:, 0], p[:, 1], p[:, 2])
    return _finish(robot, jnp.stack(q, -1), p, geom_ok)


@batched("(6,4)->(6,3,4)")
def analytic_jacobian(robot: Robot, q):
    """Geometric Jacobian of each foot, ``(..., 6, 3, 4)``: column k = z_{k-1} × (p_foot − o_{k-1})."""
    F = leg_frames(robot, q)
    z = F[:, :4, :3, 2]  # axes of joints 1-4: z of frames 0-3
    o = F[:, :4, :3, 3]
    pf = F[:, 4, :3, 3]
    return jnp.swapaxes(jnp.cross(z, pf[:, None, :] - o), -1, -2)


def _constraint(robot: Robot, q):
    """Foot-angle rule residual ``(..., 6)`` in the leg plane."""
    theta = joint_thetas(robot, q)
    sig = jnp.sign(jnp.sin(robot.dh_alpha[:, 0]))
    return wrap_angle(theta[..., 1] + theta[..., 2] + theta[..., 3] - sig * robot.foot_angle)


@batched("(6,3)->(6,4)")
def _yaw_start(robot: Robot, p):
    """Cold start: the nominal stance with joint 1 turned towards the target (Fig 4's first guess)."""
    rel = p - robot.base_pos.astype(p.dtype)
    off = joint_thetas(robot, jnp.zeros_like(robot.q_nominal)).astype(p.dtype)
    yaw = wrap_angle(jnp.arctan2(rel[:, 1], rel[:, 0]) - off[:, 0])
    qn = robot.q_nominal.astype(p.dtype)
    yaw = jnp.clip(yaw, robot.q_min[:, 0].astype(p.dtype), robot.q_max[:, 0].astype(p.dtype))
    return qn.at[:, 0].set(yaw)


@partial(jax.jit, static_argnames=("iterations",))
def solve_ik_numerical(robot: Robot, feet_body, q_init=None, iterations: int | None = None) -> IKResult:
    """Levenberg-Marquardt IK (Fig 4: iterate on the Jacobian until the foot reaches the target).

    ``feet_body (..., 6, 3)``; ``q_init (..., 6, 4)`` warm start (default: the nominal stance with
    joint 1 turned towards the target).
    A fixed number of iterations (``robot.ik_iterations``) with accept/reject damping updates and
    projection onto the joint limits; differentiable by unrolling.
    """
    p = jnp.asarray(feet_body)
    if q_init is None:
        q0 = _yaw_start(robot, p)
    else:
        q0 = jnp.broadcast_to(jnp.asarray(q_init, p.dtype), p.shape[:-1] + (4,))
    n_iter = robot.ik_iterations if iterations is None else iterations
    core = jnp.vectorize(lambda pp, qq: tuple(_lm_core(robot, pp, qq, n_iter)),
                         signature="(6,3),(6,4)->(6,4),(6),(6)")
    return IKResult(*core(p, q0))


def _lm_core(robot: Robot, p, q0, n_iter: int) -> IKResult:
    dtype = p.dtype
    lam0 = jnp.broadcast_to(robot.ik_damping.astype(dtype), p.shape[:-1])
    eye4 = jnp.eye(4, dtype=dtype)
    qmin, qmax = robot.q_min.astype(dtype), robot.q_max.astype(dtype)
    angle_row = jnp.asarray([0.0, 1.0, 1.0, 1.0], dtype)
    nominal = robot.ik_rule == "nominal"

    def residual(q):
        e = foot_positions(robot, q) - p
        if nominal:
            return e
        return jnp.concatenate([e, _constraint(robot, q)[..., None]], -1)

    def cost(r):
        return jnp.sum(r * r, -1)

    def step(carry, _):
        q, lam = carry
        r = residual(q)
        J = analytic_jacobian(robot, q)  # (..., 6, 3, 4)
        if nominal:
            JJt = J @ jnp.swapaxes(J, -1, -2) + lam[:, None, None] * jnp.eye(3, dtype=dtype)[None]
            dq_task = -jnp.swapaxes(J, -1, -2) @ jnp.linalg.solve(JJt, r[..., None])
            pinv = jnp.swapaxes(J, -1, -2) @ jnp.linalg.inv(JJt)
            null = eye4[None] - pinv @ J
            dq = dq_task[..., 0] + robot.ik_nominal_weight * jnp.einsum(
                "lij,lj->li", null, robot.q_nominal.astype(dtype) - q)
        else:
            Ja = jnp.concatenate([J, jnp.broadcast_to(angle_row, (6, 1, 4))], -2)
            JtJ = jnp.swapaxes(Ja, -1, -2) @ Ja + lam[:, None, None] * eye4[None]
            g = jnp.einsum("lji,lj->li", Ja, r)
            dq = -jnp.linalg.solve(JtJ, g[..., None])[..., 0]
        dq = jnp.where(jnp.isfinite(dq), dq, 0.0)
        q_new = jnp.clip(q + dq, qmin, qmax)
        better = cost(residual(q_new)) < cost(r)
        q = jnp.where(better[:, None], q_new, q)
        lam = jnp.clip(jnp.where(better, lam / 3.0, lam * 4.0), 1e-12, 1e6)
        return (q, lam), None

    (q, _), _ = jax.lax.scan(step, (jnp.clip(q0, qmin, qmax), lam0), None, length=n_iter)
    return _finish(robot, q, p)


def solve_ik(robot: Robot, feet_body, q_init=None, method: str = "numerical") -> IKResult:
    """IK for all six legs: feet in B ``(..., 6, 3)`` → :class:`IKResult` (``q (..., 6, 4)``).

    ``method``: ``"numerical"`` (Levenberg-Marquardt, any DH structure and rule, warm-startable
    with ``q_init``), ``"closed_form"`` (the fast path; rule ``foot_angle`` only) or ``"auto"``
    (closed form where the robot admits it).
    """
    if method == "auto":
        method = "closed_form" if robot.closed_form else "numerical"
    if method == "closed_form":
        if not robot.closed_form:
            raise ValueError(f"robot {robot.name!r}: closed-form IK needs rule 'foot_angle' and "
                             "DH alpha = [±pi/2, 0, 0, 0]; use method='numerical'")
        return solve_ik_closed_form(robot, feet_body)
    if method == "numerical":
        return solve_ik_numerical(robot, feet_body, q_init)
    raise ValueError(f"method = {method!r}: expected 'numerical', 'closed_form' or 'auto'")


def sample_workspace_q(robot: Robot, n: int, seed: int = 0, margin: float = 0.02, dtype=None):
    """``n`` random joint vectors ``(n, 6, 4)`` (NumPy) on the redundancy rule's manifold, within
    the joint limits shrunk by ``margin`` rad, with the foot outboard of the coxa as in every
    stance: their FK is a sample of reachable targets over the walking workspace."""
    import numpy as np

    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(robot.q_min) + margin, np.asarray(robot.q_max) - margin
    a = np.asarray(robot.dh_a)
    out, have = [], 0
    while have < n:
        q = rng.uniform(lo, hi, (4 * n, 6, 4))
        q[..., 3] = np.asarray(robot.foot_angle) - q[..., 1] - q[..., 2]
        planar = (a[:, 1] * np.cos(q[..., 1]) + a[:, 2] * np.cos(q[..., 1] + q[..., 2])
                  + a[:, 3] * np.cos(q[..., 1] + q[..., 2] + q[..., 3]))
        ok = np.all((q >= lo) & (q <= hi), axis=(1, 2)) & np.all(planar > 0.05, axis=1)
        out.append(q[ok])
        have += int(ok.sum())
    q = np.concatenate(out)[:n]
    return q if dtype is None else q.astype(dtype)
