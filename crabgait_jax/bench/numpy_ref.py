"""An independent, vectorised NumPy implementation of the straight-walking pipeline (no posture
offset): schedule tables → trajectory → complete closed-form IK → leg points → loads → margins →
cycle minima.

It exists for the benchmark (the "NumPy script" users would otherwise write) and as a second
implementation the JAX pipeline is checked against, so it imports nothing of the implementation
but the robot's arrays and the gait vectors (``L_pair``, ``S``, continuous or not): its schedule
tables, IK (planar geometry in complex numbers, the limit-aware candidates as circle
intersections), loads (every load and the point where it acts) and margins (the energy margin
summed load by load) are written again here. Shapes: ``N`` parameter sets × ``K`` samples.
"""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np

PAIRS = np.array(list(itertools.combinations(range(6), 2)))


def _np(robot):
    import jax

    return jax.tree_util.tree_map(lambda x: np.asarray(x), robot)


def tables(schedule, n):
    """The cycle tables of a gait from its vectors alone: each phase of ``S`` swings the legs of
    its ``L_pair`` row (the row past the last is the body phase); the body moves in every phase
    of a continuous gait, in the body phases of a discontinuous one; eq 6 profiles at
    ``u = j / n``."""
    P, body_row = len(schedule.S), len(schedule.L_pair) + 1
    swing = np.zeros((P, 6), bool)
    for p, row in enumerate(schedule.S):
        if row != body_row:
            swing[p, [leg - 1 for leg in schedule.L_pair[row - 1]]] = True
    moves = np.ones(P) if schedule.continuous else np.array([row == body_row for row in schedule.S], float)
    frac = moves / moves.sum()
    u = np.tile(np.arange(n) / n, P)
    phase = np.repeat(np.arange(P), n)
    start = np.cumsum(frac) - frac
    beta = start[phase] + frac[phase] * 0.5 * (1 - np.cos(np.pi * u))
    leg_phase = swing.argmax(0)
    sigma = np.clip(phase[:, None] - leg_phase[None, :] + 0.5 * (1 - np.cos(np.pi * u))[:, None], 0, 1)
    sigma = np.where(phase[:, None] == leg_phase[None], 0.5 * (1 - np.cos(np.pi * u))[:, None], sigma)
    lift = np.where(swing[phase], 0.5 * (1 - np.cos(2 * np.pi * u))[:, None], 0.0)
    # each foot is seen at its nominal place half-way through its stance (the previous cycle's
    # body progress: the stance runs from the end of its swing phase round to its start)
    beta_mid = (2 * start[leg_phase] + frac[leg_phase] - 1.0) / 2.0
    return SimpleNamespace(u=u, phase=phase, beta=beta, sigma=sigma, lift=lift,
                           contact=~swing[phase], beta_mid=beta_mid)


def trajectory(r, schedule, n, stride, period, lift, height):
    """Feet in G and body position for straight walking: (N, K, 6, 3), (N, K, 3), t (N, K)."""
    tabs = tables(schedule, n)
    N = stride.shape[0]
    dt = stride.dtype
    nom = _nominal(r).astype(dt)
    s = np.stack([stride, np.zeros_like(stride)], -1)  # (N, 2)
    bm = tabs.beta_mid.astype(dt)
    pre = nom[None, :, :2] + bm[None, :, None] * s[:, None, :]
    post = pre + s[:, None, :]
    sig = tabs.sigma.astype(dt)[None, :, :, None]
    xy = pre[:, None] + sig * (post - pre)[:, None]
    z = lift[:, None, None] * tabs.lift.astype(dt)[None]
    feet = np.concatenate([xy, z[..., None]], -1)
    body = np.zeros((N, tabs.beta.shape[0], 3), dt)
    body[..., 0] = tabs.beta.astype(dt)[None] * stride[:, None]
    body[..., 2] = height[:, None]
    t = (tabs.u + tabs.phase).astype(dt)[None] * period[:, None]
    return feet, body, t, tabs.contact


def _nominal(r):
    q = r.q_nominal
    pts, _ = leg_points(r, q[None])
    f = pts[0, :, 4].copy()
    f[:, 2] = 0.0
    return f


def _wrap(x):
    return np.angle(np.exp(1j * x))


def _circles(c1, r1, c2, r2):
    """Both intersections of the circles (centre ``c1``, radius ``r1``) and (``c2``, ``r2``),
    complex; NaN where they do not meet."""
    d = np.abs(c2 - c1)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = (r1**2 - r2**2 + d**2) / (2 * d)
        h = np.sqrt(r1**2 - a**2)
        e = (c2 - c1) / d
    mid = c1 + a * e
    return mid + 1j * h * e, mid - 1j * h * e


def ik(r, p):
    """Complete, limit-aware closed-form IK (foot-angle rule) for feet in B ``(..., 6, 3)`` → q,
    reachable: the rule's solution where it is within the limits, else the feasible foot angle
    nearest to it over both knee and both yaw branches (see :func:`_search`)."""
    dt = p.dtype
    lim = 1e-5 if dt == np.float32 else 1e-9
    q, ok = _search(r, p.reshape(-1, 6, 3), np.tile(np.arange(6), (p.size // 18, 1)), preferred=True)
    q, ok = q.reshape(p.shape[:-1] + (4,)), ok.reshape(p.shape[:-1])
    need = ~ok
    if need.any():
        legs = np.broadcast_to(np.arange(6), p.shape[:-1])[need]
        q2, ok2 = _search(r, p[need][:, None], legs[:, None], preferred=False)
        q[need] = np.where(ok2[:, 0, None], q2[:, 0], q[need])
        ok[need] = ok2[:, 0]
    # the verdict, as the implementation's: foot within tolerance and joints within limits
    err = np.linalg.norm(leg_points(r, q.astype(np.float64))[0][..., 4, :] - p, axis=-1)
    ok &= (err <= float(r.ik_tolerance)) & np.all((q >= r.q_min - lim) & (q <= r.q_max + lim), -1)
    return q.astype(dt), ok


def _search(r, p, legs, preferred):
    """IK of targets ``p (M, L, 3)`` of legs ``legs (M, L)``; ``preferred``: the rule's solution
    only, else every candidate: the rule's foot angle on both knees, and each foot angle at which
    a joint of 2-4 sits on a limit (joint 3 also at 0 and π), found as a circle intersection."""
    dt = p.dtype
    lim = 1e-5 if dt == np.float32 else 1e-9
    L = lambda a: np.asarray(a, np.float64)[legs]  # noqa: E731  per-leg constant per target
    sig = np.sign(np.sin(L(r.dh_alpha[:, 0])))
    off = L(r.dh_theta + np.stack([r.base_yaw, *([np.zeros(6)] * 3)], -1))
    qn, qlo, qhi = L(r.q_nominal), L(r.q_min) - lim, L(r.q_max) + lim
    a0, a1, a2, a3 = (L(r.dh_a[:, k]) for k in range(4))
    lat = L(r.dh_d[:, 1] + r.dh_d[:, 2] + r.dh_d[:, 3])
    rel = p.astype(np.float64) - L(r.base_pos)
    rad2 = rel[..., 0] ** 2 + rel[..., 1] ** 2 - lat**2
    phi0 = sig * L(np.broadcast_to(r.foot_angle, (6,)))
    knee = np.where(np.sin(L(r.q_nominal[:, 2]) + off[..., 2]) < 0, -1.0, 1.0)
    th_lim = [(qlo[..., k] + lim + off[..., k], qhi[..., k] - lim + off[..., k]) for k in range(4)]
    best_cost = np.full(p.shape[:-1], np.inf)
    best_q = None
    for flip in ((0,) if preferred else (0, 1)):
        rad = (-1.0) ** flip * np.sqrt(np.maximum(rad2, 0.0))
        th1 = np.arctan2(rel[..., 1], rel[..., 0]) - np.arctan2(-sig * lat, rad)
        P = (rad - a0) + 1j * sig * (rel[..., 2] - L(r.dh_d[:, 0]))
        cands = []  # (θ2, θ3 + θ2, φ) in the leg plane
        for s in ((1.0,) if preferred else (1.0, -1.0)):  # the rule's foot angle, each knee
            W = P - a3 * np.exp(1j * phi0)
            with np.errstate(invalid="ignore"):
                t3 = s * knee * np.arccos((np.abs(W) ** 2 - a1**2 - a2**2) / (2 * a1 * a2))
            t2 = np.angle(W) - np.angle(a1 + a2 * np.exp(1j * t3))
            cands.append((t2, t2 + t3, phi0))
        if not preferred:
            for t in (*th_lim[2], 0.0 * a1, np.pi + 0.0 * a1):  # θ3 on a bound
                for W in _circles(0 * P, np.abs(a1 + a2 * np.exp(1j * t)), P, a3):
                    t2 = np.angle(W) - np.angle(a1 + a2 * np.exp(1j * t))
                    cands.append((t2, t2 + t, np.angle(P - W)))
            for t in th_lim[1]:  # θ2 on a bound
                E = a1 * np.exp(1j * t)
                for W in _circles(E, a2, P, a3):
                    cands.append((t, np.angle(W - E), np.angle(P - W)))
            for t in th_lim[3]:  # θ4 on a bound
                link = a2 + a3 * np.exp(1j * t)
                for E in _circles(0 * P, a1, P, np.abs(link)):
                    t23 = np.angle(P - E) - np.angle(link)
                    cands.append((np.angle(E), t23, t23 + t))
        for t2, t23, phi in cands:
            th = np.stack([th1, t2, t23 - t2, phi - t23], -1)
            q = qn + _wrap(th - off - qn)
            tip = a1 * np.exp(1j * t2) + a2 * np.exp(1j * t23) + a3 * np.exp(1j * phi)
            with np.errstate(invalid="ignore"):
                ok = (np.all((q >= qlo) & (q <= qhi), -1) & (rad2 >= 0)
                      & (np.abs(tip - P) <= float(r.ik_tolerance)))
            cost = np.abs(_wrap(phi - phi0)) + 1e-6 * (_wrap(t23 - t2) * knee < 0) + 2e-6 * flip
            cost = np.where(ok, cost, np.inf)
            if best_q is None:
                best_q = np.nan_to_num(q)
            take = cost < best_cost
            best_cost = np.where(take, cost, best_cost)
            best_q = np.where(take[..., None], q, best_q)
    return best_q.astype(dt), np.isfinite(best_cost)


def leg_points(r, q):
    """Frame origins (..., 6, 5, 3) and link COMs (..., 6, 4, 3) by the DH chain (eq 1-3)."""
    dt = q.dtype
    th = q + (r.dh_theta + np.stack([r.base_yaw, *([np.zeros(6)] * 3)], -1)).astype(dt)
    ct, st = np.cos(th), np.sin(th)
    ca, sa = np.cos(r.dh_alpha).astype(dt), np.sin(r.dh_alpha).astype(dt)
    p = np.broadcast_to(r.base_pos.astype(dt), q.shape[:-1] + (3,)).copy()
    R = np.broadcast_to(np.eye(3, dtype=dt), q.shape[:-1] + (3, 3)).copy()
    origins, coms = [p], []
    for k in range(4):
        c, s = ct[..., k], st[..., k]
        z = np.zeros_like(c)
        Rk = np.stack([np.stack([c, -ca[:, k] * s, sa[:, k] * s], -1),
                       np.stack([s, ca[:, k] * c, -sa[:, k] * c], -1),
                       np.stack([z, z + sa[:, k], z + ca[:, k]], -1)], -2)
        local = np.stack([r.dh_a[:, k] * c, r.dh_a[:, k] * s, z + r.dh_d[:, k]], -1).astype(dt)
        p = p + np.einsum("...ij,...j->...i", R, local)
        R = np.einsum("...ij,...jk->...ik", R, Rk)
        origins.append(p)
        coms.append(p + np.einsum("...lij,lj->...li", R, r.link_com[:, k].astype(dt)))
    return np.stack(origins, -2), np.stack(coms, -2)


def loads(r, q, body, speed, direction, rot=None, parts=False):
    """Net force, moment about G's origin and COM in G: (..., 3) each. The body is at ``body
    (..., 3)`` with attitude ``rot (..., 3, 3)`` (default level); every point is moved to G and
    the drag is evaluated there (the JAX core works in B: an independent formulation).
    ``parts``: also every load and where it acts, ``forces``, ``points (..., 27, 3)`` (gravity at
    the COM, buoyancy at the centre of buoyancy, hull drag at the centre of pressure, the 24
    link drags at the link mid-points)."""
    dt = q.dtype
    org, com_l = leg_points(r, q)
    if rot is None:
        rot = np.broadcast_to(np.eye(3, dtype=dt), body.shape[:-1] + (3, 3))

    def to_g(x, lead):  # points (..., *lead, 3) in B -> G
        R = rot.reshape(rot.shape[:-2] + (1,) * lead + (3, 3))
        return np.einsum("...ij,...j->...i", R, x) + body.reshape(body.shape[:-1] + (1,) * lead + (3,))

    com_l = to_g(com_l, 2)
    org = to_g(org, 2)
    m = r.link_mass.astype(dt)
    mt = r.body_mass + m.sum()
    com = (r.body_mass * to_g(r.body_com.astype(dt), 0) + np.einsum("...lkj,lk->...j", com_l, m)) / mt
    vol = r.link_volume.astype(dt)
    vt = r.body_volume + vol.sum()
    cob = (r.body_volume * to_g(r.body_cob.astype(dt), 0) + np.einsum("...lkj,lk->...j", com_l, vol)) / vt
    g, rho = float(r.gravity), float(r.water_density)
    zero = np.zeros(com.shape[:-1], dt)
    fg = np.stack([zero, zero, zero - mt * g], -1)
    fb = np.stack([zero, zero, zero + rho * g * vt], -1)

    cop = to_g(r.body_cop.astype(dt), 0)
    sb = speed * (np.maximum(cop[..., 2], 0.02) / r.current_ref_height) ** r.current_exponent
    vb = np.stack([sb * np.cos(direction), sb * np.sin(direction), zero], -1)
    L, W, H = r.body_size
    vh = vb / np.sqrt((vb**2).sum(-1, keepdims=True) + 1e-24)
    vh_b = np.einsum("...ji,...j->...i", rot, vh)  # the flow direction seen by the hull's faces
    area = np.abs(vh_b[..., 0]) * W * H + np.abs(vh_b[..., 1]) * L * H + np.abs(vh_b[..., 2]) * L * W
    fbody = 0.5 * rho * r.body_cd * area[..., None] * np.sqrt((vb**2).sum(-1, keepdims=True) + 1e-24) * vb
    seg = org[..., 1:, :] - org[..., :-1, :]
    mid = 0.5 * (org[..., 1:, :] + org[..., :-1, :])
    length = np.sqrt((seg**2).sum(-1) + 1e-24)
    e = seg / length[..., None]
    sl = speed[..., None, None] * (np.maximum(mid[..., 2], 0.02) / r.current_ref_height) ** r.current_exponent
    vl = np.stack([sl * np.cos(direction)[..., None, None], sl * np.sin(direction)[..., None, None],
                   np.zeros_like(sl)], -1)
    vp = vl - (vl * e).sum(-1, keepdims=True) * e
    fleg = 0.5 * rho * r.leg_cd * (r.leg_diameter * length)[..., None] * np.sqrt((vp**2).sum(-1, keepdims=True) + 1e-24) * vp
    F = fg + fb + fbody + fleg.sum((-3, -2))
    M = np.cross(com, fg) + np.cross(cob, fb) + np.cross(cop, fbody) + np.cross(mid, fleg).sum((-3, -2))
    if not parts:
        return F, M, com
    lead = fleg.shape[:-3]
    forces = np.concatenate([np.stack([fg, fb, fbody], -2), fleg.reshape(lead + (24, 3))], -2)
    points = np.concatenate([np.stack([com, cob, cop], -2), mid.reshape(lead + (24, 3))], -2)
    return F, M, com, forces, points


def margins(feet, contact, com, F, M, forces=None, points=None):
    """ssm, ssm_fluid, nesm, force_angle per sample (..., K) by the same hull-edge rule; with
    ``forces``, ``points (..., K, L, 3)`` also the energy margin under them (``nesm_fluid``),
    summed load by load."""
    dt = feet.dtype
    i, j = PAIRS[:, 0], PAIRS[:, 1]
    xy = feet[..., :2]
    a, b = xy[..., i, :], xy[..., j, :]
    e = b - a
    rel = xy[..., None, :, :] - a[..., :, None, :]
    s = e[..., :, None, 0] * rel[..., 1] - e[..., :, None, 1] * rel[..., 0]
    lim = 1e-5 if dt == np.float32 else 1e-9  # the side tolerance per edge length, and metres
    tol = lim * ((e**2).sum(-1)[..., None] + 1e-30)
    idx = np.arange(6)
    others = contact[..., None, :] & (idx[None, :] != i[:, None]) & (idx[None, :] != j[:, None])
    left = np.all(np.where(others, s >= -tol, True), -1)
    right = np.all(np.where(others, s <= tol, True), -1)
    both = contact[..., i] & contact[..., j] & ((e**2).sum(-1) > lim * lim)  # closer: one point
    A = np.concatenate([a, b], -2)
    E = np.concatenate([e, -e], -2)
    valid = np.concatenate([both & left, both & right], -1)

    def ssm_at(p):
        n = np.sqrt((E**2).sum(-1) + 1e-30)
        ld = (E[..., 0] * (p[..., None, 1] - A[..., 1]) - E[..., 1] * (p[..., None, 0] - A[..., 0])) / n
        inside = np.all(np.where(valid, ld >= 0, True), -1)
        d_in = np.min(np.where(valid, ld, 1e6), -1)
        t = np.clip(((p[..., None, :] - A) * E).sum(-1) / ((E**2).sum(-1) + 1e-30), 0, 1)
        dd = np.sqrt(((p[..., None, :] - (A + t[..., None] * E)) ** 2).sum(-1) + 1e-30)
        d_out = np.min(np.where(valid, dd, 1e6), -1)
        return np.where(inside, d_in, -d_out), ld

    s0, ld = ssm_at(com[..., :2])
    down = F[..., 2] < -1e-9
    fz = np.where(down, F[..., 2], -1.0)
    gp = np.stack([-M[..., 1] / fz, M[..., 0] / fz], -1)
    sf = np.where(down, ssm_at(gp)[0], -1e3)
    a3 = np.concatenate([feet[..., i, :], feet[..., j, :]], -2)
    b3 = np.concatenate([feet[..., j, :], feet[..., i, :]], -2)
    u = b3 - a3
    u = u / np.sqrt((u**2).sum(-1, keepdims=True) + 1e-30)
    rr = com[..., None, :] - a3
    fp = a3 + (rr * u).sum(-1, keepdims=True) * u
    rad = np.sqrt(((com[..., None, :] - fp) ** 2).sum(-1) + 1e-30)
    rise = fp[..., 2] + rad * np.sqrt(np.maximum(1 - u[..., 2] ** 2, 0)) - com[..., None, 2]
    inside = np.all(np.where(valid, ld >= 0, True), -1)
    ne = np.where(inside, np.min(np.where(valid, rise, 1e6), -1),
                  -np.min(np.where(valid & (ld < 0), rise, 1e6), -1))
    Mc = M - np.cross(com, F)
    lv = a3 - com[..., None, :]
    lv = lv - (lv * u).sum(-1, keepdims=True) * u
    ll = np.sqrt((lv**2).sum(-1, keepdims=True) + 1e-30)
    lh = lv / ll
    fi = F[..., None, :] - (F[..., None, :] * u).sum(-1, keepdims=True) * u
    ni = (Mc[..., None, :] * u).sum(-1, keepdims=True) * u
    fs = fi + np.cross(lh, ni) / ll
    fh = fs / np.sqrt((fs**2).sum(-1, keepdims=True) + 1e-30)
    th = np.arccos(np.clip((fh * lh).sum(-1), -1 + 1e-12, 1 - 1e-12))
    mx = (np.cross(com[..., None, :] - a3, fs) * u).sum(-1)
    fa = np.min(np.where(valid, np.where(mx <= 0, th, -th), 1e6), -1)
    support = np.any(valid, -1)  # no hull edge: no feet, one foot, coincident feet
    s0, sf, ne, fa = (np.where(support, x, -1e3) for x in (s0, sf, ne, fa))
    if forces is None:
        return s0, sf, ne, fa
    # each edge turned by θ with the loads fixed: W(θ) = (1 − cos θ) A − sin θ B
    rk = points[..., None, :, :] - a3[..., :, None, :]  # (..., 30, L, 3)
    uk = u[..., :, None, :]
    r_perp = rk - (rk * uk).sum(-1, keepdims=True) * uk
    Fk = forces[..., None, :, :]
    A = (Fk * r_perp).sum((-2, -1))
    B = (Fk * np.cross(uk, rk)).sum((-2, -1))
    E = (A + np.sqrt(A**2 + B**2)) / np.linalg.norm(forces.sum(-2), axis=-1)[..., None]
    degenerate = np.concatenate([both & left & right] * 2, -1)
    holds = np.all(np.where(valid, B <= 0, True), -1) & ~np.any(degenerate & valid, -1)
    nf = np.where(holds, np.min(np.where(valid, E, 1e6), -1),
                  -np.min(np.where(valid & ((B > 0) | degenerate), E, 1e6), -1))
    nf = np.where(support & down, nf, -1e3)
    return s0, sf, ne, fa, nf


def pipeline(robot, schedule, n, stride, period, lift, height, speed, direction):
    """Cycle minima (N,) of ssm, ssm_fluid, nesm, force_angle, nesm_fluid, and reachable (N,)."""
    r = _np(robot)
    feet, body, t, contact = trajectory(r, schedule, n, stride, period, lift, height)
    fb = feet - body[:, :, None, :]
    q, ok = ik(r, fb)
    F, M, com, forces, points = loads(r, q, body, speed[:, None], direction[:, None], parts=True)
    c = np.broadcast_to(contact, feet.shape[:-1])
    fg = np.where(c[..., None], np.concatenate([feet[..., :2], np.zeros_like(feet[..., 2:])], -1), feet)
    s0, sf, ne, fa, nf = margins(fg, c, com, F, M, forces, points)
    return {"ssm_min": s0.min(-1), "ssm_fluid_min": sf.min(-1), "nesm_min": ne.min(-1),
            "force_angle_min": fa.min(-1), "nesm_fluid_min": nf.min(-1), "reachable": ok.all((-2, -1))}
