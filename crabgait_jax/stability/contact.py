"""Contact forces of the standing feet: the friction they need and the joint torques they cost.

The loads the margins use (weight, buoyancy, drag: :class:`crabgait_jax.loads.Loads`, or
``forces (..., L, 3)`` acting at ``points (..., L, 3)``) are balanced by one force ``f_i`` per
standing foot: ``Σ f_i = −Σ F`` and ``Σ p_i × f_i = −Σ p × F``. A foot holds while its force lies
in its Coulomb cone about the ground normal ``n_i``: ``|f_t,i| ≤ μ f_n,i``.

- :func:`required_friction` — the smallest ``μ`` for which some balancing distribution has every
  standing foot inside its cone: ``min_f max_i |f_t,i| / f_n,i``; ``inf`` where no distribution
  with every ``f_n,i ≥ 0`` exists (the robot tips, or fewer than three feet span no support).
- :func:`stiffness_distribution` — the distribution a position-servoed robot has: the body
  settles by a small twist ``δ`` on the legs' joint stiffness (``[servo].kp``), each foot pushing
  back with ``K_i (δ_p + δ_θ × p_i)``, ``K_i = (J_i K_q⁻¹ J_iᵀ)⁻¹``; a foot the twist would pull
  off the ground is unloaded and the rest re-solved (twice at most).
- :func:`friction_ratio`, :func:`joint_torques` — ``max_i |f_t,i| / f_n,i`` of a distribution
  and ``τ = −J_iᵀ f_i`` of each leg.

How :func:`required_friction` solves it: for a fixed ``μ``, whether the feet hold is a
second-order cone programme (``max s : μ f_n,i − |f_t,i| ≥ s`` over the balancing distributions
``f = f_0 + P y``, ``P`` the projector onto those that change no net force or moment), solved by
a log-barrier path with damped Newton steps; its optimum ``s(μ)`` is continuous and increasing,
and regula falsi (Illinois) finds its root between 0 and the ratio of a distribution that stands
(found first by the same path on ``max min_i f_n,i``: where that is not positive, it tips). On a
level support (``level=True``: normals +z, the standing feet on one plane) the normal forces
alone carry ``F_z, M_x, M_y`` and the tangential ones ``F_x, F_y, M_z``, so with ``f_t = μ h``
and ``ν = 1/μ`` it is one cone programme, ``max ν`` (about 25 times less work; the two agree to
1e-4, tested). Fixed iteration counts: ``jit``/``vmap``-able and NaN-free. Computed in float64
where JAX has it (``jax_enable_x64``), the result cast back: in float32 the barrier's last stages
drown in rounding. Tested against linear programmes with 256-sided pyramids in place of the
cones (scipy's HiGHS) over random supports, heights and loads: within 2e-4.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["required_friction", "friction_from_wrench", "stiffness_distribution", "friction_ratio",
           "joint_torques", "net_wrench"]

_STEPS = np.array([1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.0])  # backtracking, 0 = stay
_FALSI = 28  # regula falsi steps on the friction coefficient (a bisection after each that does not halve)
_PATH = (1.0, 1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7)  # the barrier's weights, one stage each


def _path(dtype):
    """The barrier weights for ``dtype``: down to 1e-7 in float64, 1e-4 in float32 (below it the
    barrier's gradient drowns in float32's rounding)."""
    return _PATH if jnp.dtype(dtype) == jnp.float64 else _PATH[:5]


def net_wrench(forces, points):
    """``(Σ F, Σ p × F)`` of loads ``forces (..., L, 3)`` acting at ``points (..., L, 3)``:
    ``(..., 3)`` each, the moment about G's origin."""
    return jnp.sum(forces, -2), jnp.sum(jnp.cross(points, forces), -2)


def _frame(normal):
    """Unit normal and two tangents ``(3,)`` each, orthonormal, from ``normal (3,)``."""
    n = normal / jnp.linalg.norm(normal)
    helper = jnp.where(jnp.abs(n[0]) < 0.9, jnp.array([1.0, 0.0, 0.0], n.dtype), jnp.array([0.0, 1.0, 0.0], n.dtype))
    t1 = jnp.cross(n, helper)
    t1 = t1 / jnp.linalg.norm(t1)
    return n, t1, jnp.cross(n, t1)


def _balance(feet, contact, force, moment):
    """The balance ``A f = w`` about the standing feet's centroid: ``A (6, 18)`` (columns of feet
    off the ground zero), ``w (6,)``, and the feet relative to the centroid ``(6, 3)``."""
    c = contact.astype(feet.dtype)
    centre = jnp.sum(feet * c[:, None], 0) / jnp.maximum(jnp.sum(c), 1.0)
    r = feet - centre[None]
    m = moment - jnp.cross(centre, force)
    eye = jnp.eye(3, dtype=feet.dtype)
    cross = jnp.stack([jnp.cross(r, jnp.broadcast_to(eye[k], r.shape)) for k in range(3)], -1)  # (6, 3, 3): [r]x
    A = jnp.concatenate([jnp.concatenate([eye * ci for ci in c], 1),
                         jnp.concatenate([cross[i] * c[i] for i in range(6)], 1)], 0)
    return A, -jnp.concatenate([force, m]), r


def _newton(obj, t0, damping, iters: int, feasible):
    """``iters`` Levenberg-Marquardt-damped Newton steps on ``obj (n,) → ()`` from ``t0``: the
    Hessian shifted to positive definite plus ``damping`` times its largest eigenvalue (divided
    by 16 after a full step, multiplied by 16 after a failed one), each step a backtracking
    search over :data:`_STEPS` that keeps ``feasible(t)`` and never increases ``obj``. Returns
    the point and the damping reached."""
    grad, hess = jax.grad(obj), jax.hessian(obj)
    eye = jnp.eye(t0.shape[0], dtype=t0.dtype)
    steps = jnp.asarray(_STEPS, t0.dtype)

    def step(carry, _):
        t, lm = carry
        g, H = grad(t), hess(t)
        ev = jnp.linalg.eigvalsh(0.5 * (H + H.T))
        top = jnp.maximum(jnp.abs(ev[-1]), 1e-300)
        shift = jnp.maximum(-ev[0], 0.0) + lm * top + 1e-14 * top
        d = -jnp.linalg.solve(H + shift * eye, g)
        d = jnp.where(jnp.all(jnp.isfinite(d)), d, 0.0)
        trial = t[None] + steps[:, None] * d[None]
        vals = jax.vmap(obj)(trial)
        good = jax.vmap(feasible)(trial) & (vals < obj(t)) & jnp.isfinite(vals)
        k = jnp.argmax(good.at[-1].set(True))
        lm = jnp.clip(jnp.where(k == 0, lm / 16.0, jnp.where(k == steps.shape[0] - 1, lm * 16.0, lm)), 1e-12, 1e6)
        return (trial[k], lm), None

    (t, lm), _ = jax.lax.scan(step, (t0, jnp.asarray(damping, t0.dtype)), None, length=iters)
    return t, lm


def _affine_space(E, e, on):
    """A point ``x0`` of ``{x : E x = e}`` (least norm; zero off ``on``), whether it solves it, and
    the projector onto the directions that keep ``E x`` and the components off ``on`` fixed
    (``E (m, n)`` with zero columns off ``on``)."""
    EEt = E @ E.T
    eps = 1e-12 * (jnp.trace(EEt) / E.shape[0] + 1e-30)
    inv = jnp.linalg.inv(EEt + eps * jnp.eye(E.shape[0], dtype=E.dtype))
    x0 = E.T @ (inv @ e)
    ok = jnp.linalg.norm(E @ x0 - e) <= 1e-6 * (jnp.linalg.norm(e) + 1e-30)
    return x0, ok, jnp.diag(on) - E.T @ inv @ E


def _barrier_path(x0, P, objective, cones, taus, iters: int):
    """``min objective(x)`` over ``x0 + P y`` with every cone ``(u_i, v_i) = cones(x)`` strictly
    inside (``u_i > |v_i|``; ``u (k,)``, ``v (k, d)``, unused cones ``u = 1, v = 0``), from a
    strictly feasible ``x0``: the log-barrier ``objective / τ − Σ log(u_i² − |v_i|²)`` minimised by
    :func:`_newton` for each ``τ`` of ``taus`` in turn (``iters`` steps each). Returns ``x``."""
    def inside(y):
        u, v = cones(x0 + P @ y)
        return jnp.all(u > jnp.sqrt(jnp.sum(v * v, -1)))

    def stage(carry, tau):
        def barrier(y):
            x = x0 + P @ y
            u, v = cones(x)
            gap = jnp.maximum(u * u - jnp.sum(v * v, -1), 1e-300)
            return objective(x) / tau - jnp.sum(jnp.log(gap))

        return _newton(barrier, *carry, iters, inside), None

    start = (jnp.zeros(x0.shape[0], x0.dtype), jnp.asarray(1e-9, x0.dtype))
    (y, _), _ = jax.lax.scan(stage, start, jnp.asarray(taus, x0.dtype))
    return x0 + P @ y


def _normal_support(C, wn, contact):
    """Normal forces ``(6,)`` with ``C f_n = wn`` and the smallest as large as it can be (a
    barrier path on ``max s : f_n,i ≥ s``), and whether it is positive (the support stands)."""
    dt = C.dtype
    on = jnp.concatenate([contact.astype(dt), jnp.ones(1, dt)])
    E = jnp.concatenate([C, jnp.zeros((3, 1), dt)], 1)  # x = (f_n (6), s)
    x0, ok, P = _affine_space(E, wn, on)
    x0 = x0.at[6].set(jnp.min(jnp.where(contact, x0[:6], jnp.inf)) - 1.0)  # s below every f_n

    def cones(x):  # f_n,i − s > 0 as the cone (f_n,i − s, [])
        return jnp.where(contact, x[:6] - x[6], 1.0), jnp.zeros((6, 1), dt)

    x = _barrier_path(x0, P, lambda x: -x[6], cones, _PATH[:5], 8)
    fn = jnp.where(contact, x[:6], 0.0)
    return fn, ok & (jnp.min(jnp.where(contact, fn, jnp.inf)) > 1e-6)


def _flat_core(feet, contact, force, moment):
    """:func:`required_friction` of standing feet on one level plane (normals +z): one
    second-order cone programme. With the moments taken about a point of that plane, the
    normal forces alone carry ``F_z, M_x, M_y`` and the tangential ones alone ``F_x, F_y, M_z``;
    writing the tangential forces ``f_t,i = μ h_i`` and ``ν = 1/μ``, the cones become
    ``|h_i| ≤ f_n,i`` and the balance ``B h = ν w_t``: maximise ``ν`` (linear) over convex cones."""
    dt = feet.dtype
    c = contact.astype(dt)
    scale = jnp.linalg.norm(force) + 1e-30
    _, w, r = _balance(feet, contact, force / scale, moment / scale)  # about the feet's centroid
    C = jnp.stack([c, r[:, 1] * c, -r[:, 0] * c])  # (3, 6): F_z, M_x, M_y of unit normal forces
    z6 = jnp.zeros(6, dt)
    B = jnp.stack([jnp.stack([c, z6], -1).reshape(12), jnp.stack([z6, c], -1).reshape(12),
                   jnp.stack([-r[:, 1] * c, r[:, 0] * c], -1).reshape(12)])  # F_x, F_y, M_z of h
    wn, wt = w[jnp.array([2, 3, 4])], w[jnp.array([0, 1, 5])]
    fn, stands = _normal_support(C, wn, contact)
    E = jnp.concatenate([jnp.concatenate([C, jnp.zeros((3, 13), dt)], 1),
                         jnp.concatenate([jnp.zeros((3, 6), dt), B, -wt[:, None]], 1)])
    on = jnp.concatenate([c, jnp.repeat(c, 2), jnp.ones(1, dt)])
    _, _, P = _affine_space(E, jnp.concatenate([wn, jnp.zeros(3, dt)]), on)
    x0 = jnp.concatenate([fn, jnp.zeros(13, dt)])
    nu_max = 1e6

    def cones(x):
        u = jnp.concatenate([jnp.where(contact, x[:6], 1.0), (nu_max - x[18])[None]])
        v = jnp.concatenate([jnp.where(contact[:, None], x[6:18].reshape(6, 2), 0.0), jnp.zeros((1, 2), dt)])
        return u, v

    x = _barrier_path(x0, P, lambda x: -x[18], cones, _path(dt), 6)
    mu = 1.0 / jnp.maximum(x[18], 1.0 / nu_max)
    return jnp.where(stands & (jnp.sum(contact) >= 3), mu, jnp.inf)


def _required_core(feet, contact, force, moment, normals):
    """:func:`required_friction` of one support state, any heights and normals: the least ``μ``
    whose cone programme ``max s : μ f_n,i − |f_t,i| ≥ s`` (over balancing ``f``) has ``s ≥ 0``,
    by regula falsi (Illinois) on that ``s(μ)`` — continuous and increasing — between 0 and the
    ratio of a distribution that stands, each ``s(μ)`` by a barrier path."""
    dt = feet.dtype
    scale = jnp.linalg.norm(force) + 1e-30
    A, w, _ = _balance(feet, contact, force / scale, moment / scale)
    nrm, t1, t2 = jax.vmap(_frame)(normals)  # (6, 3) each
    c = contact.astype(dt)
    on = jnp.concatenate([jnp.repeat(c, 3), jnp.ones(1, dt)])
    E = jnp.concatenate([A, jnp.zeros((6, 1), dt)], 1)  # x = (f (18), s)
    x0, balances, P = _affine_space(E, w, on)

    def parts(x):
        f = x[:18].reshape(6, 3)
        return jnp.sum(f * nrm, -1), jnp.stack([jnp.sum(f * t1, -1), jnp.sum(f * t2, -1)], -1)

    def below(x, s):  # x with its s just under what the cones allow
        return x.at[18].set(s - 0.1)

    # a distribution with every normal force positive, if one exists: max s : f_n,i ≥ s
    cones_n = lambda x: (jnp.where(contact, parts(x)[0] - x[18], 1.0), jnp.zeros((6, 1), dt))  # noqa: E731
    x = _barrier_path(below(x0, jnp.min(jnp.where(contact, parts(x0)[0], jnp.inf))), P, lambda x: -x[18],
                      cones_n, _PATH[:5], 8)
    fn, ft = parts(x)
    stands = balances & (jnp.min(jnp.where(contact, fn, jnp.inf)) > 1e-6) & (jnp.sum(contact) >= 3)
    tang = jnp.sqrt(jnp.sum(ft * ft, -1))
    hi = jnp.max(jnp.where(contact, tang / jnp.where(fn > 0, fn, 1.0), 0.0)) * (1.0 + 1e-9) + 1e-12

    def s_of(mu, x):  # max s : μ f_n,i − |f_t,i| ≥ s, from the distribution x
        fn, ft = parts(x)
        start = jnp.min(jnp.where(contact, mu * fn - jnp.sqrt(jnp.sum(ft * ft, -1)), jnp.inf))
        cones = lambda x: (jnp.where(contact, mu * parts(x)[0] - x[18], 1.0),  # noqa: E731
                           jnp.where(contact[:, None], parts(x)[1], 0.0))
        x = _barrier_path(below(x, start), P, lambda x: -x[18], cones, _path(dt), 6)
        return x[18], x

    # regula falsi on s(μ) = 0 in [lo, hi]: s(0) ≤ 0 (no friction holds nothing sideways) ≤ s(hi)
    s_hi, x = s_of(hi, x)
    lo, s_lo = jnp.zeros((), dt), -jnp.max(jnp.where(contact, tang, 0.0)) - 1e-12

    def falsi(_, carry):
        lo, hi, s_lo, s_hi, side, bisect, x = carry
        mu = jnp.clip((lo * s_hi - hi * s_lo) / (s_hi - s_lo), lo + 1e-3 * (hi - lo), hi - 1e-3 * (hi - lo))
        mu = jnp.where(bisect, 0.5 * (lo + hi), mu)
        s_mu, x_mu = s_of(mu, x)
        up = s_mu >= 0.0
        # Illinois: halve the value kept at the end that did not move twice running
        s_lo = jnp.where(up & (side == 1), 0.5 * s_lo, jnp.where(up, s_lo, s_mu))
        s_hi = jnp.where(~up & (side == -1), 0.5 * s_hi, jnp.where(up, s_mu, s_hi))
        new_lo, new_hi = jnp.where(up, lo, mu), jnp.where(up, mu, hi)
        # a step that did not halve the bracket is followed by a bisection
        bisect = (new_hi - new_lo) > 0.5 * (hi - lo)
        return (new_lo, new_hi, s_lo, s_hi, jnp.where(up, 1, -1).astype(jnp.int32), bisect,
                jnp.where(up, x_mu, x))

    carry = (lo, hi, s_lo, s_hi, jnp.zeros((), jnp.int32), jnp.zeros((), bool), x)
    _, hi, *_ = jax.lax.fori_loop(0, _FALSI, falsi, carry)
    return jnp.where(stands, hi, jnp.inf)


def friction_from_wrench(feet, contact, force, moment, normals=None, level: bool = False):
    """:func:`required_friction` of the net load ``force (..., 3)`` and ``moment (..., 3)``
    (about G's origin): ``(...)``. ``normals (..., 6, 3)`` the ground normal under each foot
    (default +z); ``level``: the standing feet lie on one level plane and the normals are +z (the
    one-programme path; see the module docstring)."""
    feet = jnp.asarray(feet)
    out_dtype = feet.dtype
    dt = jnp.float64 if jax.config.jax_enable_x64 else feet.dtype
    feet, force, moment = (jnp.asarray(v, dt) for v in (feet, force, moment))
    contact = jnp.asarray(contact, bool)
    if level:
        if normals is not None:
            raise ValueError("level=True takes no normals: the level path assumes +z under every foot")
        f = jnp.vectorize(_flat_core, signature="(6,3),(6),(3),(3)->()")
        return f(feet, contact, force, moment).astype(out_dtype)
    normals = (jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], dt), feet.shape) if normals is None
               else jnp.asarray(normals, dt))
    f = jnp.vectorize(_required_core, signature="(6,3),(6),(3),(3),(6,3)->()")
    return f(feet, contact, force, moment, normals).astype(out_dtype)


def required_friction(feet, contact, forces, points, normals=None, level: bool = False):
    """The smallest Coulomb coefficient with which the standing feet hold the loads: ``(...)``.

    ``feet (..., 6, 3)`` in G, ``contact (..., 6)`` the standing feet, ``forces (..., L, 3)``
    the non-contact loads acting at ``points (..., L, 3)`` (:func:`net_wrench`), ``normals
    (..., 6, 3)`` the ground normal under each foot (default +z; ``level``: see
    :func:`friction_from_wrench`). ``min`` over balancing distributions of ``max`` over standing
    feet of ``|f_t| / f_n`` (a foot that carries nothing needs no friction); ``inf`` where no
    distribution with every ``f_n ≥ 0`` exists (it tips), so one number says both "it tips"
    (inf) and "it slides" (> μ).
    """
    F, M = net_wrench(jnp.asarray(forces), jnp.asarray(points))
    return friction_from_wrench(feet, contact, F, M, normals, level)


def _foot_stiffness(J, kp):
    """Cartesian stiffness ``(3, 3)`` of a foot held by joint stiffnesses ``kp (4,)`` through its
    Jacobian ``J (3, 4)``: ``(J K_q⁻¹ Jᵀ)⁻¹``."""
    C = (J / kp[None, :]) @ J.T
    eps = 1e-9 * (jnp.trace(C) / 3.0 + 1e-30)
    return jnp.linalg.inv(C + eps * jnp.eye(3, dtype=J.dtype))


def _stiffness_core(feet, contact, force, moment, K):
    """Per-sample :func:`stiffness_distribution`: ``K (6, 3, 3)`` foot stiffnesses in G."""
    dt = feet.dtype
    c = used = contact
    for _ in range(3):  # solve; unload the feet pulled off and solve again, twice
        used = c
        A, w, r = _balance(feet, c, force, moment)
        # column block i of A, transposed: maps the body's twist δ to foot i's motion
        G = jnp.stack([A[:, 3 * i:3 * i + 3].T for i in range(6)])  # (6, 3, 6)
        Mx = jnp.einsum("iak,iab,ibl->kl", G, K, G)
        eps = 1e-12 * (jnp.trace(Mx) / 6.0 + 1e-30)
        delta = jnp.linalg.solve(Mx + eps * jnp.eye(6, dtype=dt), w)
        f = jnp.einsum("iab,ibk,k->ia", K, G, delta) * c[:, None].astype(dt)
        c = c & (f[:, 2] > 0.0)
    ok = jnp.linalg.norm(jnp.einsum("iak,ia->k", G, f) - w) <= 1e-6 * (jnp.linalg.norm(w) + 1e-30)
    return jnp.where(ok, f, jnp.nan), used  # the feet the returned forces stand on


def stiffness_distribution(feet, contact, force, moment, jacobians, kp, body_rotation=None):
    """The contact forces ``(..., 6, 3)`` in G and the feet that keep standing ``(..., 6)`` of a
    robot whose legs are springs: joint stiffness ``kp (4,)`` (N m/rad, ``[servo].kp``) through
    the leg Jacobians ``jacobians (..., 6, 3, 4)`` (in B; ``body_rotation (..., 3, 3)`` B to G,
    default identity). Net load ``force``, ``moment`` (about G's origin) ``(..., 3)``. NaN forces
    where the standing feet cannot balance the load (see :func:`friction_ratio`: ``inf``)."""
    J = jnp.asarray(jacobians)
    kp = jnp.asarray(kp, J.dtype)
    K = jnp.vectorize(lambda j: _foot_stiffness(j, kp), signature="(3,4)->(3,3)")(J)  # B frame
    if body_rotation is not None:
        R = jnp.asarray(body_rotation)[..., None, :, :]
        K = R @ K @ jnp.swapaxes(R, -1, -2)
    f = jnp.vectorize(_stiffness_core, signature="(6,3),(6),(3),(3),(6,3,3)->(6,3),(6)")
    return f(jnp.asarray(feet), jnp.asarray(contact, bool), force, moment, K)


def friction_ratio(forces, contact, normals=None):
    """``max`` over standing feet of ``|f_t| / f_n`` of contact forces ``forces (..., 6, 3)``
    (``inf`` where a standing foot pulls, ``f_n ≤ 0``, or a force is not finite): ``(...)``."""
    f = jnp.asarray(forces)
    if normals is None:
        normals = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], f.dtype), f.shape)
    fn = jnp.sum(f * normals, -1)
    ft = f - fn[..., None] * normals
    t2 = jnp.sum(ft * ft, -1)
    ok = (fn > 0.0) & jnp.isfinite(t2)
    r = jnp.where(ok, jnp.sqrt(jnp.where(ok, t2, 0.0)) / jnp.where(ok, fn, 1.0), jnp.inf)
    return jnp.max(jnp.where(contact, r, 0.0), -1)


def joint_torques(forces, jacobians, body_rotation=None):
    """Joint torques ``(..., 6, 4)`` that hold contact forces ``forces (..., 6, 3)`` (in G, the
    ground on the feet) through the leg Jacobians ``(..., 6, 3, 4)`` in B: ``τ_i = −J_iᵀ Rᵀ f_i``
    (``body_rotation`` R, B to G, default identity)."""
    f = jnp.asarray(forces)
    if body_rotation is not None:
        f = jnp.einsum("...ba,...ib->...ia", jnp.asarray(body_rotation), f)
    return -jnp.einsum("...iak,...ia->...ik", jnp.asarray(jacobians), f)
