"""Contact forces: the required friction against an independent linear programme (scipy's HiGHS
with pyramids in place of the cones), hand-derived supports, the stiffness-weighted distribution
and the joint torques against finite differences of the kinematics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from crabgait_jax.margins import (friction_from_wrench, friction_ratio, joint_torques, required_friction,
                                  stiffness_distribution)

SIDES = 256  # the pyramids' sides: a circumscribed pyramid's μ is within 1/cos(π/256) − 1 = 7.5e-5
BATCH = 24  # every call is padded to this many support states: one compiled program per path


@jax.jit
def _general(feet, contact, F, M):
    return friction_from_wrench(feet, contact, F, M)


@jax.jit
def _level(feet, contact, F, M):
    return friction_from_wrench(feet, contact, F, M, level=True)


def _solve(path, feet, contact, F, M):
    """``path`` on up to BATCH support states (padded with copies of the first)."""
    n = len(feet)
    pad = lambda v: jnp.asarray(np.concatenate([v, np.repeat(v[:1], BATCH - n, 0)]))  # noqa: E731
    return np.asarray(path(*(pad(np.asarray(v)) for v in (feet, contact, F, M))))[:n]


@jax.jit
def _general_normals(feet, contact, F, M, normals):
    return friction_from_wrench(feet, contact, F, M, normals=normals)


def _basis(n):
    """``(n̂, t1, t2)``: an orthonormal frame about the normal ``n`` (NumPy, the test's own)."""
    n = n / np.linalg.norm(n)
    t1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    t1 /= np.linalg.norm(t1)
    return n, t1, np.cross(n, t1)


def _lp_required_friction(feet, contact, F, M, hi=1e3, normals=None):
    """Bisection on μ of the feasibility of ``Σ λ_ik g_ik = w``, ``λ ≥ 0``, with the generators of
    ``SIDES``-sided pyramids circumscribing the cones about each foot's normal (default +z): a
    lower bound on the true μ, within 7.5e-5 of it. ``inf`` where the normal forces alone
    (tangential forces free) cannot stand."""
    from scipy.optimize import linprog

    idx = np.flatnonzero(contact)
    w = -np.concatenate([F, M])
    ang = 2 * np.pi * np.arange(SIDES) / SIDES
    grow = 1.0 / np.cos(np.pi / SIDES)
    frames = [_basis(np.array([0.0, 0.0, 1.0]) if normals is None else normals[i]) for i in range(6)]

    def feasible(mu):
        cols = []
        for i in idx:
            n, t1, t2 = frames[i]
            g = (np.cos(ang)[:, None] * t1 + np.sin(ang)[:, None] * t2) * mu * grow + n
            cols.append(np.concatenate([g.T, np.cross(feet[i], g).T], 0))
        A = np.concatenate(cols, 1)
        return linprog(np.zeros(A.shape[1]), A_eq=A, b_eq=w, bounds=(0, None), method="highs").status == 0

    def stands():  # f_n ≥ 0, f_t free
        cols = []
        for i in idx:
            n, t1, t2 = frames[i]
            for e, lo in ((t1, None), (t2, None), (n, 0)):
                cols.append((np.concatenate([e, np.cross(feet[i], e)]), lo))
        A = np.stack([c for c, _ in cols], 1)
        return linprog(np.zeros(A.shape[1]), A_eq=A, b_eq=w, bounds=[(lo, None) for _, lo in cols],
                       method="highs").status == 0

    if len(idx) < 3 or not stands():
        return np.inf
    lo, up = 0.0, hi
    if not feasible(up):
        return np.inf
    while up - lo > 1e-7 * up:
        mid = 0.5 * (lo + up)
        lo, up = (lo, mid) if feasible(mid) else (mid, up)
    return up


def _random_supports(n, seed, heights=0.1):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        ang = np.sort(rng.uniform(0, 2 * np.pi, 6))
        rad = rng.uniform(0.5, 1.2, 6)
        feet = np.c_[rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-heights, heights, 6)]
        contact = np.zeros(6, bool)
        contact[rng.choice(6, rng.integers(3, 7), replace=False)] = True
        W = rng.uniform(500, 3000)
        F = np.array([rng.normal(0, 0.2 * W), rng.normal(0, 0.2 * W), -W])
        M = np.cross(np.r_[rng.normal(0, 0.5, 2), rng.uniform(0.3, 0.8)], F) + rng.normal(0, 50, 3)
        out.append((feet, contact, F, M))
    return [np.stack(x) for x in zip(*out)]


@pytest.mark.parametrize("heights", [0.1, 0.0])
def test_required_friction_equals_linear_programme(heights):
    """On random supports of 3-6 feet (uneven or level), random loads: the required friction lies
    between the circumscribed pyramids' μ and the inscribed ones' (7.5e-5 apart), within 1e-4
    relative where it stands; inf exactly where the programme tips (both occur on level ground)."""
    feet, contact, F, M = _random_supports(BATCH, 1, heights)
    got = _solve(_general, feet, contact, F, M)
    ref = np.array([_lp_required_friction(*c) for c in zip(feet, contact, F, M)])
    assert np.array_equal(np.isinf(got), np.isinf(ref)), (got, ref)
    fin = np.isfinite(ref)
    assert fin.sum() >= 5
    if heights == 0.0:  # on level ground a load line outside the support tips (at other heights
        assert fin.sum() < len(ref)  # the feet's sideways forces can hold a moment: finite, large)
    upper = ref[fin] / np.cos(np.pi / SIDES)
    assert np.all(got[fin] >= ref[fin] * (1 - 1e-4)) and np.all(got[fin] <= upper * (1 + 1e-4)), \
        np.c_[got[fin], ref[fin]]


def _tilted_supports():
    """The random supports of 3-6 feet at uneven heights, each foot on its own ground normal (up to
    25° off +z, random directions): ``(feet, contact, F, M, normals)``."""
    feet, contact, F, M = _random_supports(BATCH, 2, 0.15)
    rng = np.random.default_rng(4)
    tilt = np.radians(rng.uniform(0.0, 25.0, (BATCH, 6)))
    az = rng.uniform(-np.pi, np.pi, (BATCH, 6))
    normals = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], -1)
    return feet, contact, F, M, normals


def test_required_friction_about_tilted_normals_equals_linear_programme():
    """Each foot's own ground normal (up to 25° off +z, random directions: uneven ground) on the
    random supports: within the pyramids' bounds (1e-4 relative) wherever the friction needed is
    one a seabed offers (μ ≤ 2), inf where the programme tips; and every foot on one tilted plane
    in still water needs tan(tilt)."""
    feet, contact, F, M, normals = _tilted_supports()
    n = len(feet)
    got = np.asarray(_general_normals(*(jnp.asarray(v) for v in (feet, contact, F, M, normals))))[:n]
    ref = np.array([_lp_required_friction(*c[:4], normals=c[4]) for c in zip(feet, contact, F, M, normals)])
    # between tilted normals the feet can squeeze: under these random loads some supports hold only
    # by forces many times the load (μ of 8 to hundreds); the package caps each foot's force at 100
    # loads, which binds there (measured: 4 % high at μ = 7.8, inf at 370), so those are left out
    seabed = ref <= 2.0
    assert np.array_equal(np.isinf(got[seabed | np.isinf(ref)]), np.isinf(ref[seabed | np.isinf(ref)]))
    assert seabed.sum() >= 5
    upper = ref[seabed] / np.cos(np.pi / SIDES)
    assert np.all(got[seabed] >= ref[seabed] * (1 - 1e-4)) and np.all(got[seabed] <= upper * (1 + 1e-4)), \
        np.c_[got[seabed], ref[seabed]]
    # a plane of slope 20° rising to +y, the weight alone: tan 20° (any support that stands)
    th = np.radians(20.0)
    plane = np.broadcast_to([0.0, -np.sin(th), np.cos(th)], (BATCH, 6, 3))
    on = feet.copy()
    on[..., 2] = np.tan(th) * on[..., 1]
    W = np.broadcast_to([0.0, 0.0, -1500.0], (BATCH, 3))
    com = np.c_[on[..., :2].mean(1) * 0.3, np.full(BATCH, 0.6)]
    mu = np.asarray(_general_normals(*(jnp.asarray(v) for v in (on, np.ones((BATCH, 6), bool), W,
                                                                 np.cross(com, W), plane))))
    stands = np.isfinite(mu)  # (a few random footprints leave the weight's line outside them: inf)
    assert stands.sum() >= BATCH - 4
    np.testing.assert_allclose(mu[stands], np.tan(th), rtol=1e-4)


def test_required_friction_does_not_depend_on_the_batch():
    """Each support state's answer computed in a batch of 24 and alone (a program compiled for one)
    agree to 1e-6 relative: the barrier's rounding differs between the two programs, and the
    falsi's last bracket may stay 3e-4 wide in one of them (seen on these tilted supports at -O0:
    the bracket's upper end alone was 2.7e-4 high, failing the linear programme's bound); its
    secant root does not move."""
    args = _tilted_supports()
    mixed = np.asarray(_general_normals(*(jnp.asarray(v) for v in args)))
    seabed = np.flatnonzero(mixed <= 2.0)
    assert len(seabed) >= 5
    alone = [np.asarray(_general_normals(*(jnp.asarray(v[i:i + 1]) for v in args)))[0] for i in seabed]
    np.testing.assert_allclose(mixed[seabed], alone, rtol=1e-6)


def test_level_path_equals_general_path():
    """The one-programme level path and the general path agree to 3e-4 on level supports (the
    general one, the secant's root in its last bracket, is never below by more than 1e-5)."""
    sup = _random_supports(BATCH, 2, 0.0)
    a, b = _solve(_level, *sup), _solve(_general, *sup)
    assert np.array_equal(np.isinf(a), np.isinf(b)) and np.isfinite(b).sum() >= 5
    fin = np.isfinite(b)
    np.testing.assert_allclose(a[fin], b[fin], rtol=3e-4)
    assert np.all(b[fin] >= a[fin] * (1 - 1e-5))


def test_hand_derived_supports():
    """A square of four feet with the load through its centre at ground level: each foot
    carries W/4 and H/4, so μ = H/W (and no less: Σ|f_t| ≥ H, Σ f_n = W); a vertical load needs
    none; the load outside the support tips (inf); two feet are no support (inf)."""
    sq = np.asarray([[1.0, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0], [0, 0, 0], [0, 0, 0]])
    four, two = np.asarray([True] * 4 + [False] * 2), np.asarray([True] * 2 + [False] * 4)
    W, H = 2000.0, 300.0
    side, down = np.asarray([H, 0.0, -W]), np.asarray([0.0, 0.0, -W])
    out = np.cross([1.5, 0.0, 0.5], down)  # the load's line 0.5 m outside the square
    cases = [(sq, four, side, np.zeros(3)), (sq, four, down, np.zeros(3)), (sq, four, down, out),
             (sq, two, down, np.zeros(3))]
    sup = [np.stack(v) for v in zip(*cases)]
    for path in (_general, _level):
        mu = _solve(path, *sup)
        assert mu[0] == pytest.approx(H / W, rel=1e-5) and mu[1] == pytest.approx(0.0, abs=1e-5)
        assert np.isinf(mu[2]) and np.isinf(mu[3])
    # the loads-and-points form: the same number
    mu = required_friction(sq, four, jnp.asarray([[H, 0.0, -W]]), jnp.zeros((1, 3)), level=True)
    assert float(mu) == pytest.approx(H / W, rel=1e-5)


def _as_loads(F, M):
    """Forces ``(n, 3, 3)`` at points ``(n, 3, 3)`` whose net force is ``F (n, 3)`` and net moment
    about the origin ``M (n, 3)``: ``F`` through ``p = F × M / |F|²`` and a couple of unit forces
    for the moment along ``F``."""
    f_hat = F / np.linalg.norm(F, axis=-1, keepdims=True)
    p = np.cross(F, M) / np.sum(F * F, -1, keepdims=True)
    m_par = np.sum(M * f_hat, -1, keepdims=True) * f_hat
    a = np.cross(f_hat, np.where(np.abs(f_hat[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    b = np.cross(a, m_par)  # b × a = m_par (a ⊥ m_par, |a| = 1)
    return np.stack([F, a, -a], 1), np.stack([p, b, np.zeros_like(p)], 1)


def _lp_friction_torque(feet, contact, F, M, T, mu, grow, normals):
    """Whether ``Σ λ_ik g_ik`` balances the loads with ``λ ≥ 0`` (the generators of ``SIDES``-sided
    pyramids about each foot's normal, half-width ``μ · grow``: ``grow = 1/cos(π/SIDES)``
    circumscribes the cones, a relaxation; 1 inscribes them, a restriction) and every joint
    ``|Σ_a f_ia T[i, a, k]| ≤ 1``."""
    from scipy.optimize import linprog

    idx = np.flatnonzero(contact)
    ang = 2 * np.pi * np.arange(SIDES) / SIDES
    gens = []
    for i in idx:
        n, t1, t2 = _basis(normals[i])
        gens.append((np.cos(ang)[:, None] * t1 + np.sin(ang)[:, None] * t2) * mu * grow + n)  # (SIDES, 3)
    A_eq = np.concatenate([np.concatenate([g.T, np.cross(feet[i], g).T], 0) for i, g in zip(idx, gens)], 1)
    A_ub = np.zeros((2 * 4 * len(idx), A_eq.shape[1]))
    for n, (i, g) in enumerate(zip(idx, gens)):
        tau = g @ T[i]  # (SIDES, 4): the joints' τ / τ_max per unit of each generator
        A_ub[8 * n:8 * n + 4, n * SIDES:(n + 1) * SIDES] = tau.T
        A_ub[8 * n + 4:8 * n + 8, n * SIDES:(n + 1) * SIDES] = -tau.T
    r = linprog(np.zeros(A_eq.shape[1]), A_ub=A_ub, b_ub=np.ones(len(A_ub)), A_eq=A_eq,
                b_eq=-np.concatenate([F, M]), bounds=(0, None), method="highs")
    return r.status == 0


def test_friction_and_torque_together_against_linear_programmes():
    """Whether a distribution meets friction and torque limits together, on random supports of 3-6
    feet (uneven; every other support with each foot's ground normal up to 25° off +z), random
    loads, Jacobians (in B, at a random body attitude) and torque limits: feasible wherever the
    inscribed pyramids' LP is (a restriction), infeasible wherever the circumscribed one is not (a
    relaxation); both verdicts occur, and torque limits that bind turn feasible supports
    infeasible. With limits far above every torque it is ``required_friction ≤ μ``."""
    from crabgait_jax.margins import friction_torque_feasible, friction_torque_margin
    from crabgait_jax.model.spatial import rpy_matrix

    feet, contact, F, M = _random_supports(BATCH, 5, 0.1)
    rng = np.random.default_rng(6)
    J_g = rng.normal(0.0, 0.5, (BATCH, 6, 3, 4))  # m: d foot / d q, in G
    R = np.asarray(rpy_matrix(rng.uniform(-1.0, 1.0, BATCH), rng.uniform(-1.0, 1.0, BATCH),
                              rng.uniform(-np.pi, np.pi, BATCH)))  # B to G: any heading, roll and pitch to 57°
    J = np.einsum("nba,nibk->niak", R, J_g)  # the same Jacobians in B: Rᵀ J
    tilt = np.radians(rng.uniform(0.0, 25.0, (BATCH, 6))) * (np.arange(BATCH) % 2)[:, None]
    az = rng.uniform(-np.pi, np.pi, (BATCH, 6))
    normals = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], -1)
    W = -F[:, 2]
    limits = np.c_[W] * rng.uniform(0.1, 0.8, (BATCH, 4))  # N m: some bind, some do not
    mu = rng.uniform(0.3, 1.0, BATCH)
    forces, points = _as_loads(F, M)
    margin = jax.jit(friction_torque_margin)

    got = np.asarray(margin(feet, contact, forces, points, J, limits, mu, normals, R))
    T = J_g / limits[:, None, None, :]
    inner, outer = (np.array([_lp_friction_torque(feet[k], contact[k], F[k], M[k], T[k], mu[k], grow, normals[k])
                              for k in range(BATCH)]) for grow in (1.0, 1 / np.cos(np.pi / SIDES)))
    assert np.all(got[inner] >= 0.0), got[inner]
    assert np.all(got[~outer] < 0.0), got[~outer]
    assert inner.sum() >= 3 and (~outer).sum() >= 3, (inner, outer)
    assert inner[1::2].sum() >= 1 and (~outer[1::2]).sum() >= 1  # both on tilted normals too
    # far above every torque: the friction alone decides
    free = np.asarray(margin(feet, contact, forces, points, J, limits * 1e4, mu, normals, R))
    need = np.asarray(_general_normals(*(jnp.asarray(v) for v in (feet, contact, F, M, normals))))
    clear = np.abs(need - mu) > 1e-3 * mu
    assert np.array_equal((free >= 0.0)[clear], (need <= mu)[clear])
    assert np.sum((free >= 0) & ~(got >= 0)) >= 2  # the torque limits bind somewhere
    ok = friction_torque_feasible(feet[:3], contact[:3], forces[:3], points[:3], J[:3], limits[:3], mu[:3],
                                  normals[:3], R[:3])
    assert np.array_equal(np.asarray(ok), got[:3] >= 0.0)


def test_stiffness_distribution_balances_and_follows_statics(robot):
    """The stiffness-weighted forces balance the load (1e-9 relative); on three feet on level
    ground the normal forces are statics' lever rule whatever the stiffness; equal legs under a
    centred load share it equally; its friction ratio is never below the required friction."""
    from crabgait_jax.ik import sample_workspace_q
    from crabgait_jax.kinematics import foot_positions, leg_jacobian

    q = jnp.asarray(sample_workspace_q(robot, 1, 3)[0])
    J = leg_jacobian(robot, q)
    feet = foot_positions(robot, q).at[:, 2].set(0.0)
    tri = jnp.asarray([True, False, True, False, True, False])
    com = jnp.asarray([0.05, -0.02, 0.5])
    F = jnp.asarray([120.0, -40.0, -2500.0])
    M = jnp.cross(com, F)
    f, standing = stiffness_distribution(feet, tri, F, M, J, (4e4, 6e4, 4e4, 8e3))
    assert np.array_equal(np.asarray(standing), np.asarray(tri))
    np.testing.assert_allclose(np.sum(f, 0), -F, rtol=1e-9)
    np.testing.assert_allclose(np.sum(jnp.cross(feet, f), 0), -M, rtol=1e-9, atol=1e-6)
    idx = np.flatnonzero(tri)
    P = np.asarray(feet)[idx]
    lever = np.linalg.solve(np.stack([np.ones(3), P[:, 0], P[:, 1]]), -np.asarray([F[2], M[1] * -1, M[0]]))
    np.testing.assert_allclose(np.asarray(f)[idx, 2], lever, rtol=1e-9)
    need = _solve(_general, feet[None], tri[None], F[None], M[None])[0]
    assert float(friction_ratio(f, tri)) >= need * (1 - 1e-6)
    # four equal, isotropic legs on a square, the load through its centre: equal shares
    sq = jnp.asarray([[1.0, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0], [0, 0, 0], [0, 0, 0]])
    Jeq = jnp.broadcast_to(jnp.eye(3, 4), (6, 3, 4))
    f, _ = stiffness_distribution(sq, jnp.asarray([True] * 4 + [False] * 2), jnp.asarray([0.0, 0, -400]),
                                  jnp.zeros(3), Jeq, (1e4, 1e4, 1e4, 1e4))
    np.testing.assert_allclose(np.asarray(f)[:4], np.tile([0.0, 0.0, 100.0], (4, 1)), atol=1e-9)


def test_joint_torques_by_virtual_work(robot):
    """τ = −Jᵀ f: each joint's torque is minus the work rate of the foot force along the foot's
    motion for that joint (central differences of the forward kinematics, 1e-6 relative)."""
    from crabgait_jax.ik import sample_workspace_q
    from crabgait_jax.kinematics import foot_positions, leg_jacobian

    q = jnp.asarray(sample_workspace_q(robot, 1, 4)[0])
    f = jnp.asarray(np.random.default_rng(0).normal(0, 300, (6, 3)))
    tau = np.asarray(joint_torques(f, leg_jacobian(robot, q)))
    h = 1e-6
    for k in range(4):
        dq = jnp.zeros((6, 4)).at[:, k].set(h)
        dp = (foot_positions(robot, q + dq) - foot_positions(robot, q - dq)) / (2 * h)
        np.testing.assert_allclose(tau[:, k], -np.sum(np.asarray(f) * np.asarray(dp), -1), rtol=1e-6, atol=1e-6)


def _kkt_forces(feet, on, W, J, kp):
    """The independent form of the stiffness-weighted forces (NumPy, no stiffness inverted): the
    distribution of least compliance energy ``min Σ f_iᵀ C_i f_i``, ``C_i = J_i K_q⁻¹ J_iᵀ``,
    subject to the balance ``A f = W`` about G's origin — its KKT system solved once — a foot
    that pulls unloaded and the rest solved again. ``None`` where the rest cannot balance."""
    on = on.copy()
    for _ in range(3):
        idx = np.flatnonzero(on)
        k = idx.size
        C = np.zeros((3 * k, 3 * k))
        A = np.zeros((6, 3 * k))
        for j, i in enumerate(idx):
            C[3 * j:3 * j + 3, 3 * j:3 * j + 3] = (J[i] / kp) @ J[i].T
            A[:3, 3 * j:3 * j + 3] = np.eye(3)
            A[3:, 3 * j:3 * j + 3] = np.cross(feet[i], np.eye(3)).T  # r × f as a matrix: [r]x
        KKT = np.block([[C, A.T], [A, np.zeros((6, 6))]])
        if np.linalg.matrix_rank(A) < 6:
            return None
        f = np.linalg.solve(KKT, np.concatenate([np.zeros(3 * k), W]))[:3 * k].reshape(k, 3)
        if (f[:, 2] > 0).all():
            out = np.zeros((6, 3))
            out[idx] = f
            return out
        on[idx[f[:, 2] <= 0]] = False
    return None


@pytest.mark.parametrize("dtype,rtol", [(np.float64, 1e-8), (np.float32, 2e-3)])
def test_stiffness_forces_equal_the_least_compliance_energy_solution(robot, dtype, rtol):
    """The stiffness-weighted forces (the body settles on its leg springs) are the distribution
    of least compliance energy (its KKT system in NumPy, float64): over random supports of 3-6
    feet at uneven heights, robot Jacobians at random joint angles and random loads, within
    1e-8 relative in float64 and 2e-3 (of the largest force) in float32; the friction ratio and
    torque ratio of the batch form are those of the forces. Where a foot would pull, the same
    unloading; friction inf where the rest cannot hold the load."""
    from crabgait_jax.ik import sample_workspace_q
    from crabgait_jax.kinematics import leg_jacobian

    rng = np.random.default_rng(7)
    kp = np.asarray(robot.servo_kp)
    n = 16
    q = sample_workspace_q(robot, n, 11)
    J = np.asarray(leg_jacobian(robot, jnp.asarray(q)))  # (n, 6, 3, 4)
    feet = np.concatenate([rng.uniform(-1.2, 1.2, (n, 6, 2)), rng.uniform(-0.05, 0.05, (n, 6, 1))], -1)
    contact = np.ones((n, 6), bool)
    for s in range(n):
        contact[s, rng.choice(6, size=6 - 3 - s % 4, replace=False)] = False  # 3-6 feet
    com = np.concatenate([rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(0.4, 0.8, (n, 1))], -1)
    F = np.concatenate([rng.normal(0, 300, (n, 2)), -rng.uniform(1500, 3000, (n, 1))], -1)
    M = np.cross(com, F)
    f, used = jax.jit(stiffness_distribution)(*(jnp.asarray(v, dtype) for v in (feet, contact, F, M, J, kp)))
    f, used = np.asarray(f, np.float64), np.asarray(used)
    checked = 0
    for s in range(n):
        ref = _kkt_forces(feet[s], contact[s], -np.concatenate([F[s], M[s]]), J[s], kp)
        if ref is None:  # too few feet left, or one still pulls after the last solve: friction inf
            assert np.isnan(f[s]).all() or (f[s][used[s], 2] <= 0).any(), s
            assert float(friction_ratio(jnp.asarray(f[s]), jnp.asarray(used[s]))) == np.inf
            continue
        checked += 1
        np.testing.assert_allclose(f[s], ref, rtol=0, atol=rtol * np.abs(ref).max(), err_msg=str(s))
        assert np.array_equal(used[s], np.abs(ref).sum(-1) > 0), s
    assert checked >= n // 2


def _lp_sliding_friction(x, y, c, F, T):
    """``min t`` with tangential forces in ``SIDES``-gons of radius ``t c_i`` (inscribed in the
    discs: an upper bound on the true μ, within 7.5e-5) balancing ``F`` and ``T``: one LP."""
    from scipy.optimize import linprog

    idx = np.flatnonzero(c > 0)
    k = idx.size
    ang = 2 * np.pi * np.arange(SIDES) / SIDES
    e = np.stack([np.cos(ang), np.sin(ang)], -1)
    A_eq = np.zeros((3, k * SIDES + 1))
    A_ub = np.zeros((k, k * SIDES + 1))
    for j, i in enumerate(idx):
        cols = slice(j * SIDES, (j + 1) * SIDES)
        A_eq[0, cols], A_eq[1, cols] = e[:, 0], e[:, 1]
        A_eq[2, cols] = x[i] * e[:, 1] - y[i] * e[:, 0]
        A_ub[j, cols], A_ub[j, -1] = 1.0, -c[i]
    cost = np.zeros(k * SIDES + 1)
    cost[-1] = 1.0
    r = linprog(cost, A_ub=A_ub, b_ub=np.zeros(k), A_eq=A_eq, b_eq=[F[0], F[1], T], bounds=(0, None),
                method="highs")
    assert r.status == 0
    return r.x[-1]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_sliding_friction_against_a_linear_programme(dtype):
    """The friction feet of given normal forces need to hold a planar load (the sliding limit, by
    reweighted least squares on the body's twist) against an independent LP (scipy's HiGHS,
    256-gons for the discs), over random supports of 2-6 feet, normal forces, forces and yaw
    moments, in float64 and float32: never above the LP (every iterate is a lower bound) and
    within 1e-4 below it (measured 8.5e-5: the LP's own polygons are 7.5e-5 high); a pure
    translation load on equal feet needs exactly |F| / Σ c; no load needs 0; no foot, inf."""
    from crabgait_jax.margins import sliding_friction_soa

    rng = np.random.default_rng(0)
    n = 48
    x, y = rng.uniform(-1.2, 1.2, (6, n)), rng.uniform(-1.0, 1.0, (6, n))
    c = rng.uniform(50, 800, (6, n)) * (rng.uniform(size=(6, n)) > 0.3)
    c[:2] += 100.0  # two feet stand at least
    F = [rng.normal(0, 300, n), rng.normal(0, 300, n)]
    T = rng.normal(0, 300, n) * (rng.uniform(size=n) > 0.2)
    f = jax.jit(lambda *a: sliding_friction_soa(a[0], a[1], a[2], [a[3], a[4]], a[5]))
    mu = np.asarray(f(*(jnp.asarray(v, dtype) for v in (x, y, c, F[0], F[1], T))), np.float64)
    ref = np.array([_lp_sliding_friction(x[:, s], y[:, s], c[:, s], (F[0][s], F[1][s]), T[s]) for s in range(n)])
    rel = mu / ref - 1.0
    assert rel.max() <= 1e-6 and rel.min() >= -1e-4, (rel.min(), rel.max())
    # hand-derived: a load through the normal forces' centre slides every foot alike
    sq = [jnp.asarray(v, dtype)[:, None] for v in ([1.0, -1, -1, 1, 0, 0], [1.0, 1, -1, -1, 0, 0])]
    cc = jnp.asarray([[250.0], [250.0], [250.0], [250.0], [0.0], [0.0]], dtype)
    one = lambda F, T: float(f(*sq, cc, jnp.asarray([F[0]], dtype), jnp.asarray([F[1]], dtype),  # noqa: E731
                               jnp.asarray([T], dtype))[0])
    assert one((300.0, -400.0), 0.0) == pytest.approx(0.5, rel=1e-6)
    assert one((0.0, 0.0), 0.0) == 0.0
    # a pure yaw moment on the square: every foot at √2 from the centre, μ = T / (√2 Σ c)
    assert one((0.0, 0.0), 500.0) == pytest.approx(500.0 / (np.sqrt(2) * 1000.0), rel=1e-5)
    assert float(f(*sq, jnp.zeros_like(cc), *(jnp.asarray([v], dtype) for v in (1.0, 0.0, 0.0)))[0]) == np.inf


def test_contact_verdict_gradients():
    """The contact verdict is differentiable where its solution is smooth: forward and reverse
    mode of the sliding friction and of the stiffness forces' torque share against finite
    differences (``jax.test_util.check_grads``, float64, order 1)."""
    from jax.test_util import check_grads

    from crabgait_jax.margins import sliding_friction_soa

    x = jnp.asarray([[1.0], [-0.8], [-1.1], [0.9], [0.1], [0.0]])
    y = jnp.asarray([[0.9], [1.0], [-0.7], [-1.0], [1.2], [0.0]])
    c = jnp.asarray([[300.0], [200.0], [260.0], [240.0], [120.0], [0.0]])

    def g(load):
        return sliding_friction_soa(x, y, c, [load[0:1], load[1:2]], load[2:3])[0]

    check_grads(g, (jnp.asarray([120.0, -80.0, 90.0]),), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)

    # the stiffness forces and their torque share: smooth in the load where no foot unloads
    from crabgait_jax.margins import contact_ratios_soa, stiffness_forces_soa

    rng = np.random.default_rng(2)
    J = [[jnp.asarray(rng.normal(0, 0.5, (6, 1))) for _ in range(4)] for _ in range(3)]
    r = [x, y, jnp.full((6, 1), -0.6)]
    on = jnp.asarray([[True]] * 5 + [[False]])
    up = [jnp.zeros(1), jnp.zeros(1), jnp.ones(1)]

    def h(load):
        f, used, ok = stiffness_forces_soa(r, J, jnp.asarray([4e4, 6e4, 4e4, 8e3]), on,
                                           [load[i:i + 1] for i in range(6)], up)
        return contact_ratios_soa(f, used, ok, J, up, jnp.asarray([600.0, 900.0, 600.0, 300.0]))[1][0]

    check_grads(h, (jnp.asarray([30.0, -20.0, 2500.0, 40.0, -60.0, 10.0]),), order=1, modes=("fwd", "rev"),
                atol=1e-5, rtol=1e-5)
