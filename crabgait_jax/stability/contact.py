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
and regula falsi (Illinois) brackets its root between 0 and the ratio of a distribution that stands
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

__all__ = ["required_friction", "friction_from_wrench", "friction_torque_margin", "friction_torque_feasible",
           "friction_torque_from_wrench", "stiffness_distribution", "stiffness_forces_soa",
           "sliding_friction_soa", "contact_ratios_soa", "friction_ratio", "joint_torques", "net_wrench"]

_STEPS = np.array([1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.0])  # backtracking, 0 = stay
_FALSI = 28  # regula falsi steps on the friction coefficient (a bisection after each that does not halve)
_PATH = (1.0, 1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7)  # the barrier's weights, one stage each
_FORCE_CAP = 100.0  # the largest force on one foot, in units of the net load (see _required_core)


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


def _support_programme(feet, contact, force, moment, normals):
    """What the cone programmes of one support state share: the balance (the loads normalised
    by their net force), the variables ``x = (f (18), s)`` as ``x0 + P y``, each foot's normal
    and tangential parts ``parts(x) → (f_n (6,), f_t (6, 2))``, the force caps ``capped(x, u,
    v)``, a distribution ``x`` with every standing foot's normal force as large as it can be,
    and whether it stands (balances on ≥ 3 feet, every normal force positive). Returns
    ``(P, parts, capped, x, stands, scale)``."""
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

    # Where the normals differ, internal squeezing forces between the feet can raise every normal
    # force (and every cone's margin) without bound, and a barrier path would run off along them:
    # every foot's force is kept within _FORCE_CAP times the (normalised) load, a bound no
    # distribution of a robot's loads on its own feet reaches, and s within the load
    def capped(x, u, v):  # the cones (u, v) and |f_i| < cap, v padded to 3 components
        f = x[:18].reshape(6, 3)
        v = jnp.concatenate([v, jnp.zeros((v.shape[0], 3 - v.shape[1]), dt)], 1)
        return jnp.concatenate([u, jnp.full(6, _FORCE_CAP, dt)]), jnp.concatenate([v, f])

    # a distribution with every normal force positive, if one exists: max s : f_n,i ≥ s
    cones_n = lambda x: capped(x, jnp.concatenate([jnp.where(contact, parts(x)[0] - x[18], 1.0),  # noqa: E731
                                                   (1.0 - x[18])[None]]), jnp.zeros((7, 1), dt))
    start = jnp.minimum(jnp.min(jnp.where(contact, parts(x0)[0], jnp.inf)), 1.0)
    x = _barrier_path(_below(x0, start), P, lambda x: -x[18], cones_n, _PATH[:5], 8)
    fn, _ = parts(x)
    stands = balances & (jnp.min(jnp.where(contact, fn, jnp.inf)) > 1e-6) & (jnp.sum(contact) >= 3)
    return P, parts, capped, x, stands, scale


def _below(x, s):
    """``x`` with its ``s`` (its last entry) just under ``s``: strictly inside the cones."""
    return x.at[-1].set(s - 0.1)


def _required_core(feet, contact, force, moment, normals):
    """:func:`required_friction` of one support state, any heights and normals: the least ``μ``
    whose cone programme ``max s : μ f_n,i − |f_t,i| ≥ s`` (over balancing ``f``) has ``s ≥ 0``,
    by regula falsi (Illinois) on that ``s(μ)`` — continuous and increasing — between 0 and the
    ratio of a distribution that stands, each ``s(μ)`` by a barrier path; the answer is the
    secant's root in the last bracket."""
    dt = feet.dtype
    P, parts, capped, x, stands, _ = _support_programme(feet, contact, force, moment, normals)
    fn, ft = parts(x)
    tang = jnp.sqrt(jnp.sum(ft * ft, -1))
    hi = jnp.max(jnp.where(contact, tang / jnp.where(fn > 0, fn, 1.0), 0.0)) * (1.0 + 1e-9) + 1e-12

    def s_of(mu, x):  # max s : μ f_n,i − |f_t,i| ≥ s, from the distribution x
        fn, ft = parts(x)
        start = jnp.minimum(jnp.min(jnp.where(contact, mu * fn - jnp.sqrt(jnp.sum(ft * ft, -1)), jnp.inf)), 1.0)
        cones = lambda x: capped(x, jnp.concatenate([jnp.where(contact, mu * parts(x)[0] - x[18], 1.0),  # noqa: E731
                                                     (1.0 - x[18])[None]]),
                                 jnp.concatenate([jnp.where(contact[:, None], parts(x)[1], 0.0), jnp.zeros((1, 2), dt)]))
        x = _barrier_path(_below(x, start), P, lambda x: -x[18], cones, _path(dt), 6)
        return x[18], x

    # regula falsi on s(μ) = 0 in [lo, hi]: s(0) ≤ 0 (no friction holds nothing sideways) ≤ s(hi)
    s_hi, x = s_of(hi, x)
    lo, s_lo = jnp.zeros((), dt), -jnp.max(jnp.where(contact, tang, 0.0)) - 1e-12

    def falsi(_, carry):
        lo, hi, s_lo, s_hi, side, bisect, x, ends = carry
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
        ends = jnp.where(up, jnp.stack([ends[0], s_mu]), jnp.stack([s_mu, ends[1]]))
        return (new_lo, new_hi, s_lo, s_hi, jnp.where(up, 1, -1).astype(jnp.int32), bisect,
                jnp.where(up, x_mu, x), ends)

    # ``ends``: s at the bracket's ends as evaluated (the Illinois halving leaves them alone); at
    # μ = 0 until the lower end first moves, the bound s_lo ≤ s(0) of the distribution that stands
    carry = (lo, hi, s_lo, s_hi, jnp.zeros((), jnp.int32), jnp.zeros((), bool), x, jnp.stack([s_lo, s_hi]))
    lo, hi, *_, (e_lo, e_hi) = jax.lax.fori_loop(0, _FALSI, falsi, carry)
    # the root of the secant through the last bracket: where the falsi stalls on the barrier's
    # rounding (a bracket of 3e-4 relative seen in float64), the upper end alone is that far off
    mu = jnp.clip(hi - e_hi * (hi - lo) / jnp.maximum(e_hi - e_lo, jnp.finfo(dt).tiny), lo, hi)
    return jnp.where(stands, mu, jnp.inf)


def friction_from_wrench(feet, contact, force, moment, normals=None, level: bool = False):
    """:func:`required_friction` of the net load ``force (..., 3)`` and ``moment (..., 3)``
    (about G's origin): ``(...)``. ``normals (..., 6, 3)`` the ground normal under each foot
    (default +z); ``level``: the standing feet lie on one level plane and the normals are +z (the
    one-programme path; see the module docstring)."""
    if level and normals is not None:
        raise ValueError("level=True takes no normals: the level path assumes +z under every foot")
    out_dtype, dt, normals, (feet, force, moment) = _solver_inputs(feet, normals, feet, force, moment)
    contact = jnp.asarray(contact, bool)
    if level:
        f = jnp.vectorize(_flat_core, signature="(6,3),(6),(3),(3)->()")
        return f(feet, contact, force, moment).astype(out_dtype)
    f = jnp.vectorize(_required_core, signature="(6,3),(6),(3),(3),(6,3)->()")
    return f(feet, contact, force, moment, normals).astype(out_dtype)


def _solver_inputs(feet, normals, *arrays):
    """The cone programmes' inputs: ``(out_dtype, dt, normals, arrays)`` — the result's dtype
    (``feet``'s), the dtype they compute in (float64 where JAX has it: in float32 the barrier's
    last stages drown in rounding), each foot's normal ``(..., 6, 3)`` (default +z) and
    ``arrays`` in ``dt``."""
    out_dtype = jnp.asarray(feet).dtype
    dt = jnp.float64 if jax.config.jax_enable_x64 else out_dtype
    arrays = tuple(jnp.asarray(v, dt) for v in arrays)
    shape = jnp.shape(feet)
    normals = (jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], dt), shape) if normals is None
               else jnp.asarray(normals, dt))
    return out_dtype, dt, normals, arrays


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


def _together_core(feet, contact, force, moment, normals, T, mu):
    """:func:`friction_torque_margin` of one support state: ``max s`` over balancing ``f`` with
    ``μ f_n,i − |f_t,i| ≥ s`` at every standing foot (forces in units of the net load) and
    ``1 − |τ_k| / τ_max,k ≥ s`` at every joint, ``τ_k / τ_max,k = Σ_a f_a T[i, a, k]`` (``T (6,
    3, 4)``, per unit of the net load) — one barrier path from the distribution that stands;
    ``−inf`` where none stands."""
    dt = feet.dtype
    P, parts, capped, x, stands, scale = _support_programme(feet, contact, force, moment, normals)
    Ts = T * scale

    def margins(x):  # the friction cones (u (6,), v (6, 2)) and the joints' |τ| / τ_max (24,)
        fn, ft = parts(x)
        tau = jnp.einsum("ia,iak->ik", x[:18].reshape(6, 3), Ts).reshape(24)
        return jnp.where(contact, mu * fn, 1.0), jnp.where(contact[:, None], ft, 0.0), tau

    def cones(x):
        u_f, v_f, tau = margins(x)
        s = x[18]
        u = jnp.concatenate([jnp.where(contact, u_f - s, 1.0), jnp.full(24, 1.0, dt) - s, (1.0 - s)[None]])
        v = jnp.concatenate([jnp.pad(v_f, ((0, 0), (0, 1))), jnp.pad(tau[:, None], ((0, 0), (0, 2))),
                             jnp.zeros((1, 3), dt)])
        return capped(x, u, v)

    u_f, v_f, tau = margins(x)
    start = jnp.minimum(jnp.minimum(jnp.min(jnp.where(contact, u_f - jnp.sqrt(jnp.sum(v_f * v_f, -1)), jnp.inf)),
                                    1.0 - jnp.max(jnp.abs(tau))), 1.0)
    x = _barrier_path(_below(x, start), P, lambda x: -x[18], cones, _path(dt), 8)
    return jnp.where(stands, x[18], -jnp.inf)


def friction_torque_from_wrench(feet, contact, force, moment, jacobians, torque_limits, mu, normals=None,
                                body_rotation=None):
    """:func:`friction_torque_margin` of the net load ``force (..., 3)`` and ``moment (..., 3)``
    (about G's origin): ``(...)``."""
    out_dtype, dt, normals, (feet, force, moment, J) = _solver_inputs(feet, normals, feet, force, moment, jacobians)
    if body_rotation is not None:
        J = jnp.einsum("...ab,...ibk->...iak", jnp.asarray(body_rotation, dt), J)  # R J: G's axes
    T = J / jnp.broadcast_to(jnp.asarray(torque_limits, dt)[..., None, None, :], J.shape)
    f = jnp.vectorize(_together_core, signature="(6,3),(6),(3),(3),(6,3),(6,3,4),()->()")
    return f(feet, jnp.asarray(contact, bool), force, moment, normals, T, jnp.asarray(mu, dt)).astype(out_dtype)


def friction_torque_margin(feet, contact, forces, points, jacobians, torque_limits, mu, normals=None,
                           body_rotation=None):
    """How well some balancing distribution meets friction and torque limits together: ``(...)``.

    ``max s`` over the distributions that balance the loads (as :func:`required_friction`: ``feet
    (..., 6, 3)`` in G, ``contact (..., 6)``, ``forces``, ``points (..., L, 3)``, ``normals (..., 6,
    3)`` default +z) with every standing foot's force in its cone, ``μ f_n − |f_t| ≥ s`` (forces
    in units of the net load's force), and every joint within its limit, ``1 − |τ_k| / τ_max,k ≥
    s`` (``τ = −J_iᵀ Rᵀ f_i``: ``jacobians (..., 6, 3, 4)`` in B, ``body_rotation (..., 3, 3)`` B
    to G, default identity; ``torque_limits (4,)`` or ``(..., 4)``, N m; ``mu`` the Coulomb
    coefficient, ``()`` or ``(...)``). ``≥ 0``: a distribution exists that holds on every foot
    within every torque limit (:func:`friction_torque_feasible`); ``−inf`` where none stands (it
    tips). One barrier path (to within 1e-5 of the optimum in float64; computed in float64 where
    JAX has it). The torques are the contact forces' share, as the contact verdict's."""
    F, M = net_wrench(jnp.asarray(forces), jnp.asarray(points))
    return friction_torque_from_wrench(feet, contact, F, M, jacobians, torque_limits, mu, normals, body_rotation)


def friction_torque_feasible(feet, contact, forces, points, jacobians, torque_limits, mu, normals=None,
                             body_rotation=None):
    """Whether some distribution balancing the loads holds every standing foot within friction
    ``mu`` and every joint within ``torque_limits`` together: ``(...)`` bool,
    :func:`friction_torque_margin` ``≥ 0`` (the arguments as there)."""
    return friction_torque_margin(feet, contact, forces, points, jacobians, torque_limits, mu, normals,
                                  body_rotation) >= 0.0


def _ridge(dt) -> tuple:
    """Relative ridges added before inverting: to the leg compliances (keeps a near-singular leg's
    stiffness finite) and to the body's stiffness (keeps a two-foot support finite; it then fails
    the balance check): (1e-9, 1e-12) in float64, (1e-6, 1e-7) in float32."""
    return (1e-9, 1e-12) if jnp.dtype(dt) == jnp.float64 else (1e-6, 1e-7)


def _mul(a, b):
    """``a * b`` where ``None`` stands for 0 and the Python float 1.0 for one (no work for either)."""
    if a is None or b is None:
        return None
    if isinstance(a, float) and a == 1.0:
        return b
    if isinstance(b, float) and b == 1.0:
        return a
    return a * b


def _add(*xs):
    """The sum of ``xs``, ``None`` (zero) terms left out; ``None`` if all are."""
    xs = [x for x in xs if x is not None]
    return None if not xs else sum(xs[1:], xs[0])


def _spd_solve(M, b, ridge):
    """Solve ``(M + ridge · tr(M)/n · I) x = b`` for a symmetric positive semi-definite ``M``
    given as a nested list (``M[i][j]``, ``j ≤ i`` read) of arrays that broadcast, by an unrolled
    Cholesky factorisation: ``x`` as a list; every array stays element-wise (batch-minor)."""
    n = len(b)
    shift = ridge * (sum(M[i][i] for i in range(n)) / n) + jnp.finfo(b[0].dtype).tiny
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = M[j][j] + shift - sum((L[j][k] * L[j][k] for k in range(j)), 0.0)
        L[j][j] = jnp.sqrt(jnp.maximum(d, shift))
        for i in range(j + 1, n):
            L[i][j] = (M[i][j] - sum((L[i][k] * L[j][k] for k in range(j)), 0.0)) / L[j][j]
    y = []
    for i in range(n):
        y.append((b[i] - sum((L[i][k] * y[k] for k in range(i)), 0.0)) / L[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), 0.0)) / L[i][i]
    return x


def _foot_stiffness_soa(J, kp, ridge):
    """Each foot's Cartesian stiffness ``K = (J K_q⁻¹ Jᵀ)⁻¹`` from its Jacobian ``J[a][k]`` and
    the joint stiffnesses ``kp (4,)``: a 3 × 3 nested list of arrays shaped as ``J``'s entries.
    The stiffnesses are divided by their largest (the distribution does not depend on the scale)."""
    w = [kp[k] / jnp.max(kp) for k in range(4)]
    C = [[sum(J[a][k] * J[b][k] / w[k] for k in range(4)) for b in range(3)] for a in range(3)]
    tr = (C[0][0] + C[1][1] + C[2][2]) / 3.0
    C = [[C[a][b] + (ridge * tr if a == b else 0.0) for b in range(3)] for a in range(3)]
    adj = [[C[(b + 1) % 3][(a + 1) % 3] * C[(b + 2) % 3][(a + 2) % 3]
            - C[(b + 1) % 3][(a + 2) % 3] * C[(b + 2) % 3][(a + 1) % 3] for b in range(3)] for a in range(3)]
    det = C[0][0] * adj[0][0] + C[0][1] * adj[1][0] + C[0][2] * adj[2][0]
    return [[adj[a][b] / det for b in range(3)] for a in range(3)]


def stiffness_forces_soa(r, J, kp, contact, wrench, normal, passes: int = 3):
    """The stiffness-weighted contact forces in one frame (structure of arrays, legs first).

    ``r [x, y, z]`` the feet relative to a reference point and ``J[a][k]`` their Jacobians
    (d foot_a / d q_k), each ``(6, *batch)``; ``kp (4,)`` the joint stiffnesses; ``contact (6,
    *batch)`` the standing feet; ``wrench`` 6 ``(*batch)`` arrays, the force and the moment about
    the reference point the feet must supply together (minus the loads'); ``normal [x, y, z]``
    the ground normal, ``(*batch)`` each (one for every foot) or ``(6, *batch)`` (each foot's own). The body settles by the twist ``δ`` that solves
    ``(Σ_i G_iᵀ K_i G_i) δ = wrench`` (``G_i δ = δ_p + δ_θ × r_i``, ``K_i`` the foot's stiffness), and
    foot ``i`` pushes back with ``K_i G_i δ``; a foot that would pull (``f · n ≤ 0``) is unloaded
    and the rest solved again, ``passes`` solves in all.

    Returns ``(f, used, balanced)``: ``f [x, y, z]`` of ``(6, *batch)`` (zero off the ground),
    ``used (6, *batch)`` the feet those forces stand on, ``balanced (*batch)`` whether they
    balance the wrench (to 1e-3 relative; False where too few feet are left to hold it)."""
    dt = r[0].dtype
    leg_ridge, ridge = _ridge(dt)
    K = _foot_stiffness_soa(J, kp, leg_ridge)
    # G_i (3 × 6): δ_p, then δ_θ × r_i (None: 0, 1.0: one)
    G = [[1.0 if a == j else None for j in range(3)] for a in range(3)]
    G[0] += [None, r[2], -r[1]]
    G[1] += [-r[2], None, r[0]]
    G[2] += [r[1], -r[0], None]
    KG = [[_add(*(_mul(K[a][b], G[b][j]) for b in range(3))) for j in range(6)] for a in range(3)]
    GKG = [[_add(*(_mul(G[a][i], KG[a][j]) for a in range(3))) for j in range(i + 1)] for i in range(6)]
    c = jnp.asarray(contact, bool)
    scale = jnp.sqrt(sum(w * w for w in wrench)) + jnp.finfo(dt).tiny
    b = [w / scale for w in wrench]
    n = [v if jnp.ndim(v) == r[0].ndim else v[None] for v in normal]  # against the legs' axis

    def solve(used):  # the forces on the feet ``used``, the feet of those that push, the residual
        on = used.astype(dt)
        M = [[jnp.sum(on * GKG[i][j], 0) for j in range(i + 1)] for i in range(6)]
        delta = _spd_solve(M, b, ridge)
        f = [on * sum(KG[a][j] * delta[j][None] for j in range(6)) for a in range(3)]
        Md = [sum((M[max(i, j)][min(i, j)] * delta[j] for j in range(6)), 0.0) for i in range(6)]
        res = jnp.sqrt(sum((m - bi) ** 2 for m, bi in zip(Md, b)))
        return f, used & (f[0] * n[0] + f[1] * n[1] + f[2] * n[2] > 0.0), res

    used = jnp.broadcast_to(c, jnp.broadcast_shapes(c.shape, r[0].shape))
    f, pushing, res = solve(used)

    def again(carry):  # the further passes, run only where some foot of the batch pulls
        f, used, pushing, res = carry
        for _ in range(passes - 1):
            used = pushing
            f, pushing, res = solve(used)
        return f, used, pushing, res

    carry = (f, used, pushing, res)
    f, used, _, res = jax.lax.cond(jnp.any(pushing != used), again, lambda c: c, carry)
    return [fa * scale[None] for fa in f], used, res <= 1e-3


_IRLS = 40  # reweighted least-squares steps of :func:`sliding_friction_soa`


def sliding_friction_soa(x, y, c, F, T, iters: int = _IRLS):
    """The least Coulomb coefficient with which feet of given normal forces hold a planar load:
    ``min μ`` over tangential forces ``h_i`` with ``|h_i| ≤ μ c_i``, ``Σ h_i = F`` and
    ``Σ (r_i × h_i)_z = T`` (structure of arrays, legs first).

    ``x, y (6, *batch)`` the feet in the ground plane (relative to any point), ``c (6, *batch)``
    their normal forces (0: off the ground), ``F [x, y]`` and ``T``, ``(*batch)`` each, the force
    and the yaw moment about that point the feet must supply together. By the limit theorem of
    Coulomb friction (the feet slide together, with the body's planar twist ``d = (v, ω)``):
    ``μ = max_d ⟨(F, T), d⟩ / Σ_i c_i |v + ω ẑ × r_i|``; solved as ``min Σ c_i |A_i d|`` subject to
    ``⟨(F, T), d⟩ = 1`` by iteratively reweighted least squares (each step a 3 × 3 solve; it never
    increases the sum, and every iterate's ratio is a lower bound on ``μ``; each sample stops when a
    step gains it no more than 1e-12 relative, 1e-5 in float32, or after ``iters``: its value
    does not depend on the rest of the batch), started from the
    rigid-plate distribution (weights ``c_i``: the uniform ratio ``|F| / Σ c`` where the load has
    no yaw moment about the normal forces' centre), and the twists about each standing foot
    taken too (an optimum there is where the reweighting converges slowly). Lengths and forces are normalised (float32
    holds 1e-4). Returns ``(*batch)``: 0 without a tangential load, ``inf`` where no foot stands."""
    dt = x.dtype
    tiny = jnp.finfo(dt).tiny
    cs = jnp.sum(c, 0)
    on = c > 0.0
    w_ = jnp.where(on, c, 0.0) / jnp.where(cs > 0.0, cs, 1.0)[None]
    cx, cy = jnp.sum(w_ * x, 0), jnp.sum(w_ * y, 0)  # the normal forces' centre
    px, py = x - cx[None], y - cy[None]
    L = jnp.sqrt(jnp.sum(w_ * (px * px + py * py), 0) + 1e-12)  # their radius of gyration
    X, Y = px / L[None], py / L[None]
    scale = jnp.where(cs > 0.0, cs, 1.0)
    w = [F[0] / scale, F[1] / scale, (T - (cx * F[1] - cy * F[0])) / (L * scale)]  # about the centre
    load2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    load = jnp.where(load2 > 0.0, jnp.sqrt(jnp.where(load2 > 0.0, load2, 1.0)), 0.0)  # (a NaN-free gradient at 0)
    w = [wi / jnp.where(load > 0.0, load, 1.0) for wi in w]

    def norms(d, X, Y):  # |A_i d| = |(v_x − ω Y_i, v_y + ω X_i)|, (6, *batch)
        ux, uy = d[0][None] - d[2][None] * Y, d[1][None] + d[2][None] * X
        n2 = ux * ux + uy * uy
        return jnp.where(n2 > 0.0, jnp.sqrt(jnp.where(n2 > 0.0, n2, 1.0)), 0.0)

    def ratio(d, g):  # ⟨w, d⟩ / σ(d) of the geometry g = (X, Y, w_, w)
        X, Y, wc, wl = g
        sig = jnp.sum(wc * norms(d, X, Y), 0)
        return (wl[0] * d[0] + wl[1] * d[1] + wl[2] * d[2]) / jnp.maximum(sig, tiny)

    def step(alpha, g):  # d = Q⁻¹ w / (wᵀ Q⁻¹ w), Q = Σ α_i A_iᵀ A_i
        X, Y, _, wl = g
        a0, ax, ay = jnp.sum(alpha, 0), jnp.sum(alpha * X, 0), jnp.sum(alpha * Y, 0)
        a2 = jnp.sum(alpha * (X * X + Y * Y), 0) + 1e-6 * a0 + tiny
        q = _spd_solve([[a0], [jnp.zeros_like(a0), a0], [-ay, ax, a2]], wl, 1e-7)
        den = wl[0] * q[0] + wl[1] * q[1] + wl[2] * q[2]
        den = jnp.where(den > 0.0, den, 1.0)
        return [qi / den for qi in q]

    tol = 1e-12 if jnp.dtype(dt) == jnp.float64 else 1e-5
    # the search runs on constants: the derivative of the optimum is that of the ratio at the
    # optimal twist (the envelope theorem), taken below, forward or reverse, through no loop
    geo = jax.lax.stop_gradient((X, Y, w_, w))

    def body(carry):  # one step of every sample still gaining (the others keep their values)
        k, d, best, d_best, active = carry
        n = norms(d, geo[0], geo[1])
        floor = 1e-4 * jnp.sum(geo[2] * n, 0)[None] + tiny  # the reweighting's floor (a foot at the slip centre)
        new_d = step(geo[2] / jnp.maximum(n, floor), geo)
        r = ratio(new_d, geo)
        gain = active & (r > best)
        d = [jnp.where(active, a, b) for a, b in zip(new_d, d)]
        d_best = [jnp.where(gain, a, b) for a, b in zip(new_d, d_best)]
        return k + 1, d, jnp.where(gain, r, best), d_best, active & (r > best * (1.0 + tol))

    def more(carry):  # while a sample gains more than ``tol``, ``iters`` steps at most
        return (carry[0] < iters) & jnp.any(carry[4])

    d0 = step(geo[2], geo)
    start = (jnp.zeros((), jnp.int32), d0, ratio(d0, geo), d0, jnp.ones(cs.shape, bool))
    d_best = jax.lax.stop_gradient(jax.lax.while_loop(more, body, start)[3])
    best = ratio(d_best, (X, Y, w_, w))
    best = jnp.maximum(best, _foot_twists(X, Y, w_, w, on))
    mu = best * load
    return jnp.where(cs > 0.0, jnp.where(load > 0.0, mu, 0.0), jnp.inf)


def _foot_twists(X, Y, c, w, on):
    """The best ratio of :func:`sliding_friction_soa`'s twists about each standing foot (where
    its reweighting converges slowly): the yaw moment about foot ``j`` over ``Σ_i c_i |r_i − r_j|``
    (normalised units: ``X, Y, c (6, *batch)``, the load ``w`` 3 of ``(*batch)``; 0 where none)."""
    best = jnp.zeros_like(w[0])
    for j in range(X.shape[0]):
        dx, dy = X - X[j][None], Y - Y[j][None]
        d2 = dx * dx + dy * dy
        dist = jnp.sum(c * jnp.where(d2 > 0.0, jnp.sqrt(jnp.where(d2 > 0.0, d2, 1.0)), 0.0), 0)
        moment = jnp.abs(w[0] * Y[j] - w[1] * X[j] + w[2])
        best = jnp.where(on[j] & (dist > 0.0), jnp.maximum(best, moment / jnp.where(dist > 0.0, dist, 1.0)), best)
    return best


def contact_ratios_soa(f, used, balanced, J, normal, torque_limits):
    """``(mu, torque, fn)`` of stiffness forces (:func:`stiffness_forces_soa`, in the frame of
    ``J``): ``mu (*batch)`` the largest ``|f_t| / f_n`` over the feet they stand on (``inf`` where
    they do not balance the load or a foot pulls; ``normal`` as :func:`stiffness_forces_soa`
    takes it), ``torque (*batch)`` the largest
    ``|τ_k| / τ_max,k`` over the 24 joints, ``τ = −Jᵀ f`` (the contact forces' share; a leg in the
    air carries none), and the normal forces ``fn (6, *batch)`` (0 off the feet they stand on)."""
    n = [v if jnp.ndim(v) == f[0].ndim else v[None] for v in normal]  # one per foot, or one for all
    fn = f[0] * n[0] + f[1] * n[1] + f[2] * n[2]
    t2 = jnp.maximum(f[0] * f[0] + f[1] * f[1] + f[2] * f[2] - fn * fn, 0.0)
    ok = fn > 0.0
    tang = jnp.where(t2 > 0.0, jnp.sqrt(jnp.where(t2 > 0.0, t2, 1.0)), 0.0)  # (a NaN-free gradient at 0)
    ratio = jnp.where(ok, tang / jnp.where(ok, fn, 1.0), jnp.inf)
    mu = jnp.max(jnp.where(used, ratio, 0.0), 0)
    mu = jnp.where(balanced, mu, jnp.inf)
    tau = [jnp.abs(f[0] * J[0][k] + f[1] * J[1][k] + f[2] * J[2][k]) / torque_limits[k] for k in range(4)]
    torque = jnp.max(jnp.stack([jnp.max(t, 0) for t in tau]), 0)
    return mu, torque, jnp.where(used, jnp.maximum(fn, 0.0), 0.0)


def stiffness_distribution(feet, contact, force, moment, jacobians, kp, body_rotation=None):
    """The contact forces ``(..., 6, 3)`` in G and the feet that keep standing ``(..., 6)`` of a
    robot whose legs are springs: joint stiffness ``kp (4,)`` (N m/rad, ``[servo].kp``) through
    the leg Jacobians ``jacobians (..., 6, 3, 4)`` (in B; ``body_rotation (..., 3, 3)`` B to G,
    default identity). Net load ``force``, ``moment`` (about G's origin) ``(..., 3)``. NaN forces
    where the standing feet cannot balance the load (see :func:`friction_ratio`: ``inf``).
    :func:`stiffness_forces_soa` on the coordinates, about the standing feet's centroid, in B."""
    feet = jnp.asarray(feet)
    dt = feet.dtype
    J = jnp.asarray(jacobians, dt)
    c = jnp.asarray(contact, bool)
    force, moment = jnp.asarray(force, dt), jnp.asarray(moment, dt)
    R = (jnp.broadcast_to(jnp.eye(3, dtype=dt), feet.shape[:-2] + (3, 3)) if body_rotation is None
         else jnp.asarray(body_rotation, dt))
    on = c.astype(dt)[..., None]
    centre = jnp.sum(feet * on, -2) / jnp.maximum(jnp.sum(on, -2), 1.0)
    to_b = lambda v: jnp.einsum("...ba,...b->...a", R, v)  # noqa: E731  Rᵀ v
    r = jnp.einsum("...ba,...ib->...ia", R, feet - centre[..., None, :])  # (..., 6, 3) in B
    w = jnp.concatenate([-to_b(force), -to_b(moment - jnp.cross(centre, force))], -1)
    legs = lambda x: jnp.moveaxis(x, -1, 0)  # noqa: E731  (..., 6) -> (6, ...)
    f, used, ok = stiffness_forces_soa(
        [legs(r[..., a]) for a in range(3)], [[legs(J[..., a, k]) for k in range(4)] for a in range(3)],
        jnp.asarray(kp, dt), legs(c), [w[..., i] for i in range(6)], [R[..., 2, a] for a in range(3)])
    f_b = jnp.stack([jnp.moveaxis(fa, 0, -1) for fa in f], -1)  # (..., 6, 3)
    f_g = jnp.einsum("...ab,...ib->...ia", R, f_b)
    return jnp.where(ok[..., None, None], f_g, jnp.nan), jnp.moveaxis(used, 0, -1)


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
