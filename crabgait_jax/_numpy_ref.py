"""An independent, vectorised NumPy implementation of the straight-walking pipeline (no posture
offset): trajectory → closed-form IK → leg points → loads → margins → cycle minima.

It exists for the benchmark (the "NumPy script" users would otherwise write) and as a second
implementation the JAX pipeline is checked against. Shapes: ``N`` parameter sets × ``K`` samples.
"""

from __future__ import annotations

import itertools

import numpy as np

from .trajectory import cycle_tables

PAIRS = np.array(list(itertools.combinations(range(6), 2)))


def _np(robot):
    import jax

    return jax.tree_util.tree_map(lambda x: np.asarray(x), robot)


def trajectory(r, schedule, n, stride, period, lift, height):
    """Feet in G and body position for straight walking: (N, K, 6, 3), (N, K, 3), t (N, K)."""
    tabs = cycle_tables(schedule, n)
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


def ik(r, p):
    """Closed-form IK (foot-angle rule) for feet in B ``(..., 6, 3)`` → q, reachable."""
    dt = p.dtype
    sig = np.sign(np.sin(r.dh_alpha[:, 0])).astype(dt)
    rel = p - r.base_pos.astype(dt)
    d, a = r.dh_d.astype(dt), r.dh_a.astype(dt)
    lat = d[:, 1] + d[:, 2] + d[:, 3]
    rad2 = rel[..., 0] ** 2 + rel[..., 1] ** 2 - lat**2
    rad = np.sqrt(np.maximum(rad2, 1e-6))
    th1 = np.arctan2(rel[..., 1], rel[..., 0]) - np.arctan2(-sig * lat, rad)
    X = rad - a[:, 0]
    Y = sig * (rel[..., 2] - d[:, 0])
    phi = sig * r.foot_angle.astype(dt)
    Xw, Yw = X - a[:, 3] * np.cos(phi), Y - a[:, 3] * np.sin(phi)
    c3 = (Xw**2 + Yw**2 - a[:, 1] ** 2 - a[:, 2] ** 2) / (2 * a[:, 1] * a[:, 2])
    ok = (np.abs(c3) <= 1) & (rad2 > 0)
    th_off = r.dh_theta.copy()
    th_off[:, 0] += r.base_yaw
    knee = np.where(np.sin(r.q_nominal[:, 2] + th_off[:, 2]) < 0, -1.0, 1.0).astype(dt)
    th3 = knee * np.arccos(np.clip(c3, -1 + 1e-6, 1 - 1e-6))
    th2 = np.arctan2(Yw, Xw) - np.arctan2(a[:, 2] * np.sin(th3), a[:, 1] + a[:, 2] * np.cos(th3))
    th4 = phi - th2 - th3
    q = np.stack([th1, th2, th3, th4], -1) - th_off.astype(dt)
    qn = r.q_nominal.astype(dt)
    dq = q - qn
    q = qn + np.arctan2(np.sin(dq), np.cos(dq))
    ok &= np.all((q >= r.q_min - 1e-5) & (q <= r.q_max + 1e-5), -1)
    return q.astype(dt), ok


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


def loads(r, q, body, speed, direction, rot=None):
    """Net force, moment about G's origin and COM in G: (..., 3) each. The body is at ``body
    (..., 3)`` with attitude ``rot (..., 3, 3)`` (default level); every point is moved to G and
    the drag is evaluated there (the JAX core works in B: an independent formulation)."""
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
    return F, M, com


def margins(feet, contact, com, F, M):
    """ssm, ssm_fluid, nesm, force_angle per sample (..., K) by the same hull-edge rule."""
    dt = feet.dtype
    i, j = PAIRS[:, 0], PAIRS[:, 1]
    xy = feet[..., :2]
    a, b = xy[..., i, :], xy[..., j, :]
    e = b - a
    rel = xy[..., None, :, :] - a[..., :, None, :]
    s = e[..., :, None, 0] * rel[..., 1] - e[..., :, None, 1] * rel[..., 0]
    tol = (1e-5 if dt == np.float32 else 1e-9) * ((e**2).sum(-1)[..., None] + 1e-30)
    idx = np.arange(6)
    others = contact[..., None, :] & (idx[None, :] != i[:, None]) & (idx[None, :] != j[:, None])
    left = np.all(np.where(others, s >= -tol, True), -1)
    right = np.all(np.where(others, s <= tol, True), -1)
    both = contact[..., i] & contact[..., j]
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
    return s0, sf, ne, fa


def pipeline(robot, schedule, n, stride, period, lift, height, speed, direction):
    """Cycle minima (N,) of ssm, ssm_fluid, nesm, force_angle, and reachable (N,)."""
    r = _np(robot)
    feet, body, t, contact = trajectory(r, schedule, n, stride, period, lift, height)
    fb = feet - body[:, :, None, :]
    q, ok = ik(r, fb)
    F, M, com = loads(r, q, body, speed[:, None], direction[:, None])
    c = np.broadcast_to(contact, feet.shape[:-1])
    fg = np.where(c[..., None], np.concatenate([feet[..., :2], np.zeros_like(feet[..., 2:])], -1), feet)
    s0, sf, ne, fa = margins(fg, c, com, F, M)
    return {"ssm_min": s0.min(-1), "ssm_fluid_min": sf.min(-1), "nesm_min": ne.min(-1),
            "force_angle_min": fa.min(-1), "reachable": ok.all((-2, -1))}
