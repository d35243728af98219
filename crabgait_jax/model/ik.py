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

from ..model.fastmath import atan2, sin_cos
from ..compile.policy import keep, search_loop
from ..model.kinematics import foot_positions, joint_thetas, leg_frames
from ..model.batching import batched, per_leg
from ..model.robot import Robot
from ..model.spatial import wrap_angle

__all__ = ["IKResult", "solve_ik", "solve_ik_closed_form", "closed_form_soa", "solve_ik_numerical", "analytic_jacobian",
           "sample_workspace_q"]


class IKResult(NamedTuple):
    """``q (..., 6, 4)`` joint angles, ``residual (..., 6)`` foot error in m, ``reachable (..., 6)``."""

    q: jax.Array
    residual: jax.Array
    reachable: jax.Array


# a stored program (crabgait_jax.compile.kernel_store.stored_jit) may return one
jax.export.register_namedtuple_serialization(IKResult, serialized_name="crabgait_jax.ik.IKResult")


def _angle_diff(y1, x1, y2, x2):
    """``atan2(y1, x1) − atan2(y2, x2)`` modulo 2π, with one ``atan2``."""
    return atan2(y1 * x2 - x1 * y2, x1 * x2 + y1 * y2)


def within_joint_limits(robot: Robot, qs, legs_first: bool = False):
    """Whether every joint is within its limits, to the IK's tolerance (a solution on a limit is
    within it), per sample: ``qs`` 4 joint-angle arrays of one shape, the leg axis last
    (``(..., 6)``) or, with ``legs_first``, first (``(6, *batch)``) → bool of that shape."""
    ref = qs[0]
    if legs_first:
        col = lambda c: per_leg(c, ref)  # noqa: E731
    else:
        col = lambda c: jnp.broadcast_to(jnp.asarray(c, ref.dtype), ref.shape)  # noqa: E731
    lim_tol = _limit_tol(ref.dtype)
    ok = None
    for k, qk in enumerate(qs):
        inside = (qk >= col(robot.q_min[:, k] - lim_tol)) & (qk <= col(robot.q_max[:, k] + lim_tol))
        ok = inside if ok is None else ok & inside
    return ok


def ik_verdict(robot: Robot, qs, ds, extra_ok=True, legs_first: bool = False):
    """Residual and reachable flag from joint angles and foot errors, per coordinate.

    ``qs``: 4 joint-angle arrays, ``ds``: 3 foot-error arrays (reached − target), all of one shape
    with the leg axis last (``(..., 6)``) or, with ``legs_first``, first (``(6, *batch)``, structure
    of arrays). Returns ``residual`` (m; ``inf`` where not finite) and
    ``reachable`` = residual ≤ tolerance ∧ within the joint limits ∧ ``extra_ok``.
    """
    ss = ds[0] * ds[0] + ds[1] * ds[1] + ds[2] * ds[2]
    pos = ss > 0
    res = jnp.where(pos, jnp.sqrt(jnp.where(pos, ss, 1.0)), 0.0)  # |d| with a finite gradient at 0
    ok = (res <= robot.ik_tolerance) & extra_ok & jnp.isfinite(res) & within_joint_limits(robot, qs, legs_first)
    return jnp.where(jnp.isfinite(res), res, jnp.inf), ok


def _finish(robot: Robot, q, target, extra_ok=True):
    """:class:`IKResult` of a candidate solution ``q (..., 6, 4)`` for targets ``(..., 6, 3)``: the
    residual and reachable flag of :func:`ik_verdict`, non-finite angles replaced by the nominal
    stance's."""
    q = jnp.where(jnp.isfinite(q), q, robot.q_nominal.astype(q.dtype))
    d = foot_positions(robot, q) - target
    res, ok = ik_verdict(robot, [q[..., k] for k in range(4)], [d[..., i] for i in range(3)], extra_ok)
    return IKResult(q, res, ok)


@jax.jit
def solve_ik_closed_form(robot: Robot, feet_body) -> IKResult:
    """The complete, limit-aware closed-form IK (rule ``foot_angle``, legs with
    ``alpha = [±π/2, 0, 0, 0]``): see :func:`closed_form_soa`.

    ``feet_body (..., 6, 3)`` → :class:`IKResult`; angles wrapped to within π of the nominal
    stance. The whole batch is solved as one structure-of-arrays problem (legs first, every
    target of a leg in one row), so the search for the few targets the rule leaves unsolved is
    shared by the batch.
    """
    p = jnp.asarray(feet_body)
    batch = p.shape[:-2]
    rows = jnp.moveaxis(p.reshape((-1, 6, 3)), 0, -1)  # (6, 3, N)
    q, found = closed_form_soa(robot, rows[:, 0], rows[:, 1], rows[:, 2])
    q = jnp.moveaxis(jnp.stack(q, 1), -1, 0).reshape(batch + (6, 4))
    return _finish(robot, q, p, jnp.moveaxis(found, -1, 0).reshape(batch + (6,)))


def _limit_tol(dtype):
    """Tolerance (rad) of every joint-limit test — the IK's candidate check, its verdict and the
    cycle's ``within_limits`` — so that a solution on a limit passes all three alike."""
    return 1e-9 if dtype == jnp.float64 else 1e-5


def _safe_sqrt(x):
    """``√x`` for ``x > 0``, 0 otherwise, with a finite gradient everywhere (0 where ``x ≤ 0``)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _circle_cut(cx, cy, dist, c):
    """The unit vectors at ``± arccos(c)`` from the direction of ``(cx, cy)`` (length ``dist``),
    as two ``(cos, sin)`` pairs; they exist where ``|c| ≤ 1``."""
    s = _safe_sqrt(1.0 - c * c)
    ux, uy = cx / dist, cy / dist
    return (ux * c - uy * s, uy * c + ux * s), (ux * c + uy * s, uy * c - ux * s)


def _planar_candidates(X, Y, a1, a2, a3, phi0, knee, bounds, full=True):
    """Candidate solutions of the planar 3R chain of joints 2-4 (links ``a1, a2, a3``, DH angles
    ``θ2, θ3, θ4``, foot angle ``φ = θ2 + θ3 + θ4``) that put the foot at ``(X, Y)``:

    - (a) the preferred foot angle ``phi0`` on both knee branches;
    - (b) θ3 on a bound: the wrist at a fixed distance from joint 2, the foot link's far end on a
      circle round the foot (2 solutions per bound);
    - (c) θ2 on a bound: the knee fixed, the wrist on its circle of radius ``a2`` (2 each);
    - (d) θ4 on a bound: tibia and foot link one rigid link from the knee (2 each).

    ``bounds``: per joint 2-4 the DH angles θ of its limits stacked on a leading axis (joint 3
    also 0 and π, the stretched and folded knee, where the two knee branches meet). The foot angles at which a target is
    reachable within the limits form intervals whose ends are points where some joint is on a
    bound, so the feasible foot angle nearest ``phi0`` is ``phi0`` itself or one of (b)-(d).

    Returns a list of ``(θ2, θ3, θ4, φ, exists)``, each of the targets' shape, or for (b)-(d)
    with the bounds' leading axis; ``full`` False: the first only (the preferred foot angle on
    the preferred knee branch).
    """
    tiny = jnp.asarray(1e-30 if X.dtype == jnp.float64 else 1e-20, X.dtype)
    rho2 = X * X + Y * Y
    rho = jnp.sqrt(rho2 + tiny)
    rho2, rho = keep((rho2, rho))
    zero = jnp.zeros_like(X)
    out = []
    cp, sp = jnp.cos(phi0), jnp.sin(phi0)  # (a)
    Wx, Wy = X - a3 * cp, Y - a3 * sp
    c3 = (Wx * Wx + Wy * Wy - a1 * a1 - a2 * a2) / (2 * a1 * a2)
    s3 = knee * _safe_sqrt(1.0 - c3 * c3)
    for s3k in (s3, -s3):
        th3 = atan2(s3k, c3 + zero)
        th2 = _angle_diff(Wy, Wx, a2 * s3k, a1 + a2 * c3)
        out.append((th2, th3, phi0 - th2 - th3, phi0 + zero, jnp.abs(c3) <= 1.0))
        if not full:  # the rule's own solution only
            return out
    t = bounds[1]  # (b), every bound at once along a leading axis
    ct, st = jnp.cos(t), jnp.sin(t)
    c = (rho2 + a3 * a3 - (a1 * a1 + a2 * a2 + 2 * a1 * a2 * ct)) / (2 * a3 * rho)
    for cf, sf in _circle_cut(X, Y, rho, c):
        th2 = _angle_diff(Y - a3 * sf, X - a3 * cf, a2 * st, a1 + a2 * ct)
        phi = atan2(sf, cf)
        out.append((th2, t + zero, phi - th2 - t, phi, jnp.abs(c) <= 1.0))
    t = bounds[0]  # (c)
    ct, st = jnp.cos(t), jnp.sin(t)
    Dx, Dy = X - a1 * ct, Y - a1 * st
    dd = Dx * Dx + Dy * Dy
    dist = jnp.sqrt(dd + tiny)
    c = (dd + a3 * a3 - a2 * a2) / (2 * a3 * dist)
    for cf, sf in _circle_cut(Dx, Dy, dist, c):
        th3 = _angle_diff(Dy - a3 * sf, Dx - a3 * cf, st + zero, ct + zero)
        phi = atan2(sf, cf)
        out.append((t + zero, th3, phi - t - th3, phi, jnp.abs(c) <= 1.0))
    t = bounds[2]  # (d)
    ct, st = jnp.cos(t), jnp.sin(t)
    c = (rho2 + a1 * a1 - (a2 * a2 + a3 * a3 + 2 * a2 * a3 * ct)) / (2 * a1 * rho)
    for c2, s2 in _circle_cut(X, Y, rho, c):
        th2 = atan2(s2, c2)
        # the tibia's direction: knee → foot, turned back by the rigid link's bend
        th23 = _angle_diff(Y - a1 * s2, X - a1 * c2, a3 * st + zero, a2 + a3 * ct + zero)
        out.append((th2, th23 - th2, t + zero, th23 + t, jnp.abs(c) <= 1.0))
    return out


#: the search buffer holds this share of a batch's targets (one pass; more passes as needed)
_SEARCH_SHARE = 32
#: tie-breaks between candidates of equal foot-angle distance (rad): the nominal stance's knee
#: branch, then its yaw branch (joint 1 facing the target rather than away from it)
_KNEE_TIE, _YAW_TIE = 1e-6, 2e-6


def closed_form_soa(robot: Robot, x, y, z):
    """The complete, limit-aware closed-form IK in structure-of-arrays form: target coordinates in
    B ``x, y, z (6, *batch)`` → joint angles (a list of 4 ``(6, *batch)`` arrays, wrapped to
    within π of the nominal stance) and ``found (6, *batch)``: a solution within the joint limits
    exists. No residual check: see :func:`solve_ik_closed_form`.

    The leg is a yaw joint and three parallel pitch joints, so a 3-D target leaves one free
    variable, the foot angle ``φ = θ2 + θ3 + θ4`` in the leg plane. The configured rule's angle
    (``robot.foot_angle``) is the preference: where its solution (on the nominal stance's knee
    branch) is within the limits, it is the answer. Otherwise the feasible foot angle nearest
    to it is taken, over both knee branches and both yaw branches (joint 1 facing the target, or
    turned by π with the leg reaching back): every candidate of :func:`_planar_candidates` is
    solved in closed form and checked against all four joint ranges, and the feasible one with
    the smallest ``|φ − φ_rule|`` wins (ties: the nominal knee, then the facing yaw). A target
    is flagged only when no foot angle on any branch is within the limits. Differentiable where
    the chosen candidate is smooth in the target; NaN-free everywhere (unreachable targets
    return the rule's solution on the nominal branches with ``found`` False).

    The search is the costly part (36 closed-form candidates instead of one), and almost every
    target of a gait is solved by the rule itself: so the rule's solution is computed for all
    targets, and the search only for those it leaves unsolved, gathered into a buffer of an
    32nd of the targets (``jnp.nonzero`` with a static size) and scattered back, pass after
    pass until none is left (a ``lax.scan`` of ``lax.cond``, so passes with nothing left cost
    nothing; the same values as searching every target, by the same code).

    Where the engine's compile policy asks for it (:mod:`crabgait_jax.compile.policy`), the
    search's two yaw branches are traced as two passes of one loop body instead of unrolled: the
    same candidates and the same choice.
    """
    col = lambda c: per_leg(c, x)  # noqa: E731
    q, found = _search(robot, col, x, y, z, False)
    shape, n = x.shape, x.size
    legs = shape[0]
    per = n // legs
    cap = min(n, max(64, -(-n // _SEARCH_SHARE)))
    passes = -(-n // cap)
    flat = [v.reshape(n) for v in (x, y, z)]

    def work(carry):
        qf, fd, todo = carry
        idx = jnp.nonzero(todo, size=cap, fill_value=n)[0]  # n: out of range, dropped below
        safe = jnp.minimum(idx, n - 1)
        leg = safe // per
        # per-leg constants per gathered target, with a leading candidate axis of 1
        col_g = lambda c: jnp.broadcast_to(jnp.asarray(c, x.dtype), (legs,))[leg][None]  # noqa: E731
        qs, ok = _search(robot, col_g, *(v[safe][None] for v in flat), True, search_loop())
        qf = [qk.at[idx].set(v, mode="drop") for qk, v in zip(qf, qs)]
        return qf, fd.at[idx].set(ok, mode="drop"), todo.at[idx].set(False, mode="drop")

    def step(carry, _):
        return jax.lax.cond(jnp.any(carry[2]), work, lambda c: c, carry), None

    init = ([qk.reshape(n) for qk in q], found.reshape(n), ~found.reshape(n))
    (qf, fd, _), _ = jax.lax.scan(step, init, None, length=passes)
    return [qk.reshape(shape) for qk in qf], fd.reshape(shape)


def _search(robot: Robot, col, x, y, z, full: bool, loop: bool = False):
    """:func:`closed_form_soa` on targets ``x, y, z``, per-leg constants shaped by ``col``:
    ``full`` False the rule's solution (targets ``(6, *batch)``), True the search over every
    candidate (targets ``(1, M)``, candidates along the leading axis; returns ``(M,)``); ``loop``:
    its two yaw branches by one loop body (:func:`closed_form_soa`'s ``search_loop``)."""
    dtype = x.dtype
    tol = _limit_tol(dtype)
    d, a = robot.dh_d, robot.dh_a
    sig = col(jnp.sign(jnp.sin(robot.dh_alpha[:, 0])))
    rx, ry, rz = x - col(robot.base_pos[:, 0]), y - col(robot.base_pos[:, 1]), z - col(robot.base_pos[:, 2])
    lateral = col(d[:, 1] + d[:, 2] + d[:, 3])
    radial2 = rx * rx + ry * ry - lateral * lateral
    radial = _safe_sqrt(radial2)  # a1 + x in the leg plane
    Y = sig * (rz - col(d[:, 0]))
    rx, ry, radial2, radial, Y = keep((rx, ry, radial2, radial, Y))
    phi0 = sig * col(robot.foot_angle)
    a0, a1, a2, a3 = (col(a[:, k]) for k in range(4))
    th_nom = joint_thetas(robot, robot.q_nominal)
    knee = col(jnp.where(jnp.sin(th_nom[:, 2]) < 0, -1.0, 1.0))
    off = joint_thetas(robot, jnp.zeros_like(robot.q_nominal))
    qn = [col(robot.q_nominal[:, k]) for k in range(4)]
    lo = [col(robot.q_min[:, k]) - tol for k in range(4)]
    hi = [col(robot.q_max[:, k]) + tol for k in range(4)]
    offs = [col(off[:, k]) for k in range(4)]
    bounds = None
    if full:  # targets (1, M): the bounds along the leading candidate axis, (n_bounds, M)
        bounds = [jnp.concatenate([col(robot.q_min[:, k] + off[:, k]), col(robot.q_max[:, k] + off[:, k])])
                  for k in (1, 2, 3)]
        bounds[1] = jnp.concatenate([bounds[1], col(jnp.zeros(6)), col(jnp.full(6, jnp.pi))])

    def to_q(k, th):
        return qn[k] + wrap_angle(th - offs[k] - qn[k])

    def branch(r, flip):
        """The candidates of one yaw branch — joint 1 facing the target (``r = radial``, ``flip``
        0) or turned by π (``r = −radial``, ``flip`` 1) — along a leading axis: ``(cost (C, *t),
        [q1, q2, q3, q4] (C, *t))``, the cost ∞ where infeasible."""
        q1 = keep(to_q(0, _angle_diff(ry, rx, -sig * lateral, r)))
        q1_ok = (q1 >= lo[0]) & (q1 <= hi[0]) & (radial2 >= 0)
        X = r - a0
        cands = _planar_candidates(X, Y, a1, a2, a3, phi0, knee, bounds, full)
        th2, th3, th4, phi, exists = (jnp.concatenate([jnp.broadcast_to(c[i], c[0].shape) for c in cands])
                                      for i in range(5))
        q = [jnp.broadcast_to(q1, th2.shape), to_q(1, th2), to_q(2, th3), to_q(3, th4)]
        ok = q1_ok & exists
        if full:  # near a tangency a rounded |c| ≤ 1 can pass: check the planar foot itself
            (s2, c2), (s23, c23), (sf, cf) = sin_cos(th2), sin_cos(th2 + th3), sin_cos(phi)
            ex, ey = a1 * c2 + a2 * c23 + a3 * cf - X, a1 * s2 + a2 * s23 + a3 * sf - Y
            ok = ok & (ex * ex + ey * ey <= robot.ik_tolerance ** 2)
        for k in (1, 2, 3):
            ok = ok & (q[k] >= lo[k]) & (q[k] <= hi[k])
        cost = (jnp.abs(wrap_angle(phi - phi0)) + _KNEE_TIE * (wrap_angle(th3) * knee < 0)
                + _YAW_TIE * flip)
        return jnp.where(ok, cost, jnp.inf), q

    if not full:  # the rule's own solution, (6, *batch)
        cost, q = branch(radial, 0)
        return keep(q), jnp.isfinite(cost)

    def first_cheapest(cost, q):  # the first candidate of least cost along the leading axis
        best = jnp.argmin(cost, axis=0)
        pick = lambda v: jnp.take_along_axis(v, best[None], 0)[0]  # noqa: E731
        return pick(cost), [pick(v) for v in q]

    # The facing branch's first candidate is the rule's own solution: the answer where nothing
    # is feasible.
    if not loop:  # both branches' 36 candidates along one axis
        (c0, q0), (c1, q1) = branch(radial, 0), branch(-radial, 1)
        cost, q = first_cheapest(jnp.concatenate([c0, c1]), [jnp.concatenate(u) for u in zip(q0, q1)])
        return keep(q), jnp.isfinite(cost)
    # the two branches as two passes of one loop body (XLA compiles the candidates' code once):
    # each pass keeps its first cheapest; the turned branch wins only where strictly cheaper —
    # the candidate the argmin over both branches' 36 in order picks
    _, (cost, q) = jax.lax.scan(lambda _, flip: (None, first_cheapest(*branch((1.0 - 2.0 * flip) * radial, flip))),
                                None, jnp.asarray([0.0, 1.0], x.dtype))
    turned = cost[1] < cost[0]
    return keep([jnp.where(turned, v[1], v[0]) for v in q]), jnp.isfinite(jnp.minimum(cost[0], cost[1]))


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


def solve_ik(robot: Robot, feet_body, q_init=None, method: str = "auto") -> IKResult:
    """IK for all six legs: feet in B ``(..., 6, 3)`` → :class:`IKResult` (``q (..., 6, 4)``).

    ``method``: ``"auto"`` (default: the complete closed form where the robot admits it, else
    numerical), ``"closed_form"`` (rule ``foot_angle`` on a yaw + three pitch joints leg: the
    rule's solution where it is within the joint limits, else the feasible foot angle nearest
    to it; see :func:`closed_form_soa`) or ``"numerical"`` (Levenberg-Marquardt, any DH
    structure and rule, warm-startable with ``q_init``; it keeps the rule exactly and so does
    not search other foot angles).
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
