"""Stability margins against hand computations."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crabgait_jax.loads import Current, Loads, net_load
from crabgait_jax.margins import (NO_SUPPORT, all_margins, force_angle, ground_point, hard_min, longitudinal_margin,
                                  nesm, soft_min, ssm, ssm_fluid)

SQUARE = np.array([[1.0, 1.0, 0], [-1.0, 1.0, 0], [-1.0, -1.0, 0], [1.0, -1.0, 0], [0.0, 0.0, 0], [0.0, 0.0, 0]])
SQ_CONTACT = np.array([True, True, True, True, False, False])


def _f(x):
    return jnp.asarray(x, jnp.float64)


def test_ssm_square():
    c = jnp.asarray(SQ_CONTACT)
    assert float(ssm(_f(SQUARE), c, _f([0.0, 0.0]))) == pytest.approx(1.0)
    assert float(ssm(_f(SQUARE), c, _f([0.3, -0.5]))) == pytest.approx(0.5)
    # outside: the (negative) Euclidean distance to the polygon, also past a corner
    assert float(ssm(_f(SQUARE), c, _f([1.5, 0.0]))) == pytest.approx(-0.5)
    assert float(ssm(_f(SQUARE), c, _f([2.0, 2.0]))) == pytest.approx(-math.sqrt(2))
    # the two unused feet (in the middle) do not count, and foot order does not matter
    perm = np.array([4, 2, 0, 5, 3, 1])
    assert float(ssm(_f(SQUARE[perm]), jnp.asarray(SQ_CONTACT[perm]), _f([0.3, -0.5]))) == pytest.approx(0.5)


def test_ssm_triangle_and_collinear_points():
    tri = np.array([[0, 0, 0], [4, 0, 0], [0, 3, 0], [2, 0, 0], [9, 9, 0], [9, 9, 0]], float)
    c = jnp.asarray([True, True, True, True, False, False])  # (2, 0) lies on an edge
    # incircle of the 3-4-5 triangle: radius 1 at (1, 1)
    assert float(ssm(_f(tri), c, _f([1.0, 1.0]))) == pytest.approx(1.0)
    assert float(ssm(_f(tri), c, _f([1.0, 0.25]))) == pytest.approx(0.25)
    assert float(ssm(_f(tri), c, _f([1.0, -0.5]))) == pytest.approx(-0.5)
    # hypotenuse 3x + 4y = 12
    assert float(ssm(_f(tri), c, _f([2.0, 1.4]))) == pytest.approx((12 - 6 - 5.6) / 5)


def test_ssm_batched_and_degenerate():
    feet = jnp.broadcast_to(_f(SQUARE), (3, 2, 6, 3))
    c = jnp.broadcast_to(jnp.asarray(SQ_CONTACT), (3, 2, 6))
    pts = jnp.zeros((3, 2, 2))
    out = ssm(feet, c, pts)
    assert out.shape == (3, 2)
    one = jnp.asarray([True, False, False, False, False, False])
    assert float(ssm(_f(SQUARE), one, _f([0.0, 0.0]))) == NO_SUPPORT
    two = jnp.asarray([True, False, True, False, False, False])  # a diagonal: zero-area support
    assert float(ssm(_f(SQUARE), two, _f([0.5, 0.0]))) < 0
    assert bool(jnp.isfinite(jax.grad(lambda p: ssm(_f(SQUARE), jnp.asarray(SQ_CONTACT), p))(_f([0.2, 0.1]))).all())


def test_longitudinal_margin():
    c = jnp.asarray(SQ_CONTACT)
    assert float(longitudinal_margin(_f(SQUARE), c, _f([0.3, 0.2]), _f([1.0, 0.0]))) == pytest.approx(0.7)
    diag = _f([1.0, 1.0])
    assert float(longitudinal_margin(_f(SQUARE), c, _f([0.0, 0.0]), diag)) == pytest.approx(math.sqrt(2))
    assert float(longitudinal_margin(_f(SQUARE), c, _f([3.0, 0.0]), _f([1.0, 0.0]))) == pytest.approx(-2.0)


def test_nesm_flat_and_tilted():
    c = jnp.asarray(SQ_CONTACT)
    h = 0.8
    # flat square, COM at height h above the centre: rise = sqrt(1 + h^2) - h over every edge
    assert float(nesm(_f(SQUARE), c, _f([0.0, 0.0, h]))) == pytest.approx(math.sqrt(1 + h * h) - h)
    # tilted: the edge x = +1 is raised by 0.4 (feet at z = 0.4). Tipping over it, the COM at
    # (0.2, 0, h) swings on a circle about that horizontal axis (x = 1, z = 0.4):
    tilt = SQUARE.copy()
    tilt[[0, 3], 2] = 0.4
    com = np.array([0.2, 0.0, h])
    r = math.hypot(1 - 0.2, h - 0.4)
    rise_plus = 0.4 + r - h
    # the opposite edge x = -1 (z = 0): r = hypot(1.2, 0.8)
    rise_minus = math.hypot(1.2, h) - h
    # side edges y = +-1 are sloped (from z 0.4 at x = 1 to 0 at x = -1): axis direction u
    u = np.array([2.0, 0.0, 0.4]) / math.hypot(2.0, 0.4)
    a = np.array([-1.0, 1.0, 0.0])
    foot = a + np.dot(com - a, u) * u
    rad = np.linalg.norm(com - foot)
    rise_side = foot[2] + rad * math.sqrt(1 - u[2] ** 2) - h
    expect = min(rise_plus, rise_minus, rise_side)
    assert float(nesm(_f(tilt), c, _f(com))) == pytest.approx(expect, abs=1e-12)
    assert float(nesm(_f(SQUARE), c, _f([1.5, 0.0, h]))) < 0  # outside: negative


def _gravity_loads(com, m=100.0, g=9.81):
    com = _f(com)
    F = _f([0.0, 0.0, -m * g])
    return Loads(F, jnp.cross(com, F), com, F, jnp.zeros(3), jnp.zeros(3), jnp.outer(com, F))


def test_force_angle_geometric_picture():
    c = jnp.asarray(SQ_CONTACT)
    com = np.array([0.25, -0.1, 0.8])
    L = _gravity_loads(com)
    # gravity only on flat ground: the angle to each edge is atan(horizontal distance / height)
    d = min(1 - 0.25, 1 + 0.25, 1 - 0.1, 1 + 0.1)
    assert float(force_angle(_f(SQUARE), c, _f(com), L)) == pytest.approx(math.atan2(d, 0.8))
    # COM outside: negative
    out = np.array([1.3, 0.0, 0.8])
    assert float(force_angle(_f(SQUARE), c, _f(out), _gravity_loads(out))) == pytest.approx(-math.atan2(0.3, 0.8))
    # a sideways push tilts the force towards one edge
    F = _f([50.0, 0.0, -981.0])
    push = Loads(F, jnp.cross(_f(com), F), _f(com), F, jnp.zeros(3), jnp.zeros(3), jnp.outer(_f(com), F))
    expect = math.atan2(0.75, 0.8) - math.atan2(50.0, 981.0)
    assert float(force_angle(_f(SQUARE), c, _f(com), push)) == pytest.approx(expect, abs=1e-9)


def test_ground_point_and_fluid_margin_equals_ssm_without_current(robot):
    """Zero current, centre of buoyancy above the COM: ssm_fluid == ssm."""
    import crabgait_jax as cg
    from crabgait_jax.model.robot import Robot

    neutral = jax.tree_util.tree_map(lambda x: x, robot)
    neutral = Robot(**{**{f: getattr(robot, f) for f in robot.__dataclass_fields__},
                       "body_cob": robot.body_com.at[2].add(0.3),
                       "link_volume": jnp.zeros_like(robot.link_volume)})
    q = robot.q_nominal
    pose = _f([0.1, -0.2, 0.6, 0.0, 0.0, 0.3])
    cur = Current(_f(0.0), _f(0.0))
    loads = net_load(neutral, q, pose, cur)
    pt, down = ground_point(loads)
    assert bool(down)
    np.testing.assert_allclose(pt, loads.com[:2], atol=1e-12)
    from crabgait_jax.loads import body_frame
    from crabgait_jax.model.spatial import apply

    R, p = body_frame(pose)
    feet = apply(R, p, cg.forward_kinematics(neutral, q))
    contact = jnp.ones(6, bool)
    assert float(ssm_fluid(feet, contact, loads)) == pytest.approx(float(ssm(feet, contact, loads.com)), abs=1e-12)


def test_loads_hand_values(robot):
    q = robot.q_nominal
    pose = _f([0.0, 0.0, 0.6, 0.0, 0.0, 0.0])
    L = net_load(robot, q, pose, Current(_f(0.0), _f(0.0)))
    assert float(L.gravity[2]) == pytest.approx(-620.0 * 9.81)
    V = 0.32 + 6 * (0.002 + 0.006 + 0.008 + 0.002)
    assert float(L.buoyancy[2]) == pytest.approx(1025.0 * 9.81 * V)
    np.testing.assert_allclose(L.drag, 0.0, atol=1e-9)
    # a 1 m/s current at the reference height on the hull's side face, head-on in +x
    v = 1.0 * (0.6 / 1.0) ** 0.142857
    L = net_load(robot, q, pose, Current(_f(1.0), _f(0.0)))
    hull = 0.5 * 1025.0 * 1.05 * (0.9 * 0.5) * v * v
    assert float(L.drag[0]) > hull  # hull plus the legs
    assert float(L.drag[0]) < hull + 0.5 * 1025 * 1.2 * 0.12 * 1.55 * 6 * 1.0
    assert abs(float(L.drag[1])) < 1e-6 * float(L.drag[0])


def test_current_pushes_fluid_point_downstream(robot):
    q = robot.q_nominal
    pose = _f([0.0, 0.0, 0.6, 0.0, 0.0, 0.0])
    p0, _ = ground_point(net_load(robot, q, pose, Current(_f(0.0), _f(0.0))))
    p1, _ = ground_point(net_load(robot, q, pose, Current(_f(1.0), _f(math.pi / 2))))  # flowing to +y
    assert float(p1[1]) > float(p0[1]) + 0.05
    # crouching (lower body) reduces the shift
    low = _f([0.0, 0.0, 0.45, 0.0, 0.0, 0.0])
    from crabgait_jax.ik import solve_ik
    import crabgait_jax as cg

    feet = cg.forward_kinematics(robot, q).at[:, 2].set(-0.45)
    ql = solve_ik(robot, feet, method="closed_form").q
    p2, _ = ground_point(net_load(robot, ql, low, Current(_f(1.0), _f(math.pi / 2))))
    p2b, _ = ground_point(net_load(robot, ql, low, Current(_f(0.0), _f(0.0))))
    assert float(p2[1] - p2b[1]) < float(p1[1] - p0[1])


def test_soft_min_approaches_hard_min():
    x = _f(np.random.default_rng(0).normal(size=200))
    hard = float(hard_min(x))
    prev = None
    for tau in (0.5, 0.1, 0.01, 0.001):
        s = float(soft_min(x, tau))
        assert s <= hard + 1e-12
        assert hard - s <= tau * math.log(200) + 1e-12
        if prev is not None:
            assert s >= prev
        prev = s
    assert abs(float(soft_min(x, 1e-4)) - hard) < 1e-3


def test_all_margins_equals_individual_functions(robot):
    from crabgait_jax.margins import all_margins
    from crabgait_jax.gaits import get_schedule
    from crabgait_jax.trajectory import gait_params, gait_trajectory

    tr = gait_trajectory(robot, get_schedule("4d"), gait_params(stride=(0.4, 0.1), posture=(0.05, 0.04, 0, 0, 0, 0)), 4)
    K = tr.q.shape[0]
    loads = net_load(robot, tr.q, tr.body_pose, Current(jnp.full(K, 0.8), jnp.full(K, 2.0)))
    d = jnp.broadcast_to(_f([0.9, 0.1]), (K, 2))
    feet = tr.feet_ground.at[..., 2].set(jnp.where(tr.contact, 0.0, tr.feet_ground[..., 2]))
    allm = all_margins(feet, tr.contact, loads.com, loads, d)
    # the same arithmetic on coordinates-first arrays: equal to rounding (at XLA's full
    # optimisation the two layouts contract to fused multiply-adds differently: 1 ulp seen)
    same = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-15)  # noqa: E731
    same(allm["ssm"], ssm(feet, tr.contact, loads.com))
    same(allm["longitudinal"], longitudinal_margin(feet, tr.contact, loads.com, d))
    same(allm["ssm_fluid"], ssm_fluid(feet, tr.contact, loads))
    same(allm["nesm"], nesm(feet, tr.contact, loads.com))
    same(allm["force_angle"], force_angle(feet, tr.contact, loads.com, loads))
    assert float(jnp.min(allm["ssm_fluid"])) < float(jnp.min(allm["ssm"]))  # the current costs margin


@pytest.mark.slow
@pytest.mark.heavy
def test_static_support_patterns_equal_traced_contact(robot):
    """The per-pattern fast path (NumPy contact schedule) and contact-as-data give the same
    values, for supports of 3 (3c), 5 and 6 feet (5d) (float64, 1e-9); 4 feet are covered by the
    4c sweeps checked against the NumPy pipeline."""
    from crabgait_jax.gaits import get_schedule
    from crabgait_jax.loads import current
    from crabgait_jax.engine.pipeline import cycle_metrics
    from crabgait_jax.trajectory import gait_params

    for g in ("5d", "3c"):
        s = get_schedule(g)
        # one compiled program per gait and form (the same shapes for both sets)
        static, traced = (jax.jit(lambda p, c, st=st: cycle_metrics(robot, s, p, c, 4, static_support=st))
                          for st in (True, False))
        for stride, h, v in ((0.3, 0.6, 0.0), (0.55, 0.7, 1.2)):
            p = gait_params(stride=(stride, 0.08), body_height=h, posture=(0.03, -0.04, 0, 0.02, 0, 0))
            cur = current(v, 2.5)
            a, b = static(p, cur), traced(p, cur)
            for k in a:
                np.testing.assert_allclose(np.asarray(a[k], float), np.asarray(b[k], float), atol=1e-9,
                                           err_msg=f"{g} {k}")


def _random_loads(rng, n):
    """Random points and loads of ``n`` samples: ``com (n, 3)``, a force ``F`` at it and a couple
    beside it — the moment ``M`` about G's origin and the :class:`Loads` whose tensor Σ p ⊗ F has
    ``M`` as its antisymmetric part."""
    com = np.concatenate([rng.uniform(-1.0, 1.0, (n, 2)), rng.uniform(0.4, 0.9, (n, 1))], -1)
    F = np.concatenate([rng.uniform(-300, 300, (n, 2)), -rng.uniform(500, 2000, (n, 1))], -1)
    dm = rng.uniform(-50, 50, (n, 3))
    M = np.cross(com, F) + dm
    couple = 0.5 * np.stack([np.stack([0 * dm[:, 0], dm[:, 2], -dm[:, 1]], -1),
                             np.stack([-dm[:, 2], 0 * dm[:, 0], dm[:, 0]], -1),
                             np.stack([dm[:, 1], -dm[:, 0], 0 * dm[:, 0]], -1)], -2)
    tensor = com[:, :, None] * F[:, None, :] + couple
    return com, F, M, tensor, Loads(_f(F), _f(M), _f(com), _f(F), _f(F), _f(F), _f(tensor))


def test_margins_agree_with_numpy_reference_on_random_supports():
    """Random feet and random contact sets (2 to 6 feet, collinear pairs included) against the
    independent NumPy implementation, which keeps both orientations of every foot pair."""
    from crabgait_jax.bench import numpy_ref as ref
    from crabgait_jax.margins import all_margins

    rng = np.random.default_rng(5)
    n = 400
    feet = rng.uniform(-1.5, 1.5, (n, 6, 3))
    feet[..., 2] = rng.uniform(-0.05, 0.05, (n, 6))
    contact = rng.random((n, 6)) < 0.6
    contact[:, :2] = True  # at least two feet
    com, F, M, _, loads = _random_loads(rng, n)
    s0, sf, ne, fa = ref.margins(feet, contact, com, F, M)[:4]
    d = jnp.broadcast_to(_f([1.0, 0.0]), (n, 2))
    m = all_margins(_f(feet), jnp.asarray(contact), _f(com), loads, d)
    np.testing.assert_allclose(m["ssm"], s0, atol=1e-9)
    np.testing.assert_allclose(m["ssm_fluid"], sf, atol=1e-9)
    np.testing.assert_allclose(m["nesm"], ne, atol=1e-9)
    np.testing.assert_allclose(m["force_angle"], fa, atol=1e-7)
    # a two-foot support is a segment: on it the margin is 0, beside it minus the distance
    two = np.zeros(6, bool)
    two[:2] = True
    seg = np.array([[0, 0, 0], [2, 0, 0]] + [[9, 9, 0]] * 4, float)
    assert float(ssm(_f(seg), jnp.asarray(two), _f([1.0, 0.0]))) == pytest.approx(0.0, abs=1e-9)
    assert float(ssm(_f(seg), jnp.asarray(two), _f([1.0, 0.3]))) == pytest.approx(-0.3)


def test_loads_agree_with_numpy_reference_at_any_attitude(robot):
    """The body-frame load core against the NumPy reference, which moves every point to G and
    evaluates the drag there: random joint angles, poses with roll/pitch/yaw up to 0.5 rad,
    currents of any direction (float64, relative 1e-10)."""
    from crabgait_jax.bench import numpy_ref as ref
    from crabgait_jax.ik import sample_workspace_q
    from crabgait_jax.model.spatial import rpy_matrix

    rng = np.random.default_rng(7)
    n = 64
    q = sample_workspace_q(robot, n, 3)
    pose = np.concatenate([rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(0.3, 0.9, (n, 1)),
                           rng.uniform(-0.5, 0.5, (n, 3))], -1)
    speed, direction = rng.uniform(0.0, 1.5, n), rng.uniform(-np.pi, np.pi, n)
    L = net_load(robot, q, _f(pose), Current(_f(speed), _f(direction)))
    R = np.asarray(rpy_matrix(_f(pose[:, 3]), _f(pose[:, 4]), _f(pose[:, 5])))
    F, M, com = ref.loads(ref._np(robot), np.asarray(q, np.float64), pose[:, :3], speed, direction, rot=R)
    for got, want in ((L.force, F), (L.moment, M), (L.com, com)):
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
    assert np.abs(np.asarray(L.drag)).max() > 10.0  # the currents are strong enough to matter



# ---------------------------------------------------------------------------------------------
# the energy margin under water loads, and no false stability
# ---------------------------------------------------------------------------------------------

def _random_support(rng, tilt=0.3):
    """Six feet on a tilted, bumpy patch and a contact set of at least three feet."""
    xy = rng.uniform(-1.2, 1.2, (6, 2))
    z = tilt * (xy[:, 0] * rng.uniform(-1, 1) + xy[:, 1] * rng.uniform(-1, 1)) + rng.uniform(-0.05, 0.05, 6)
    contact = rng.random(6) < 0.7
    contact[rng.choice(6, 3, replace=False)] = True
    return np.c_[xy, z], contact


def test_energy_margin_equals_nesm_for_the_weight_alone():
    from crabgait_jax.margins import energy_margin

    rng = np.random.default_rng(21)
    for _ in range(40):
        feet, contact = _random_support(rng)
        com = np.r_[rng.uniform(-0.8, 0.8, 2), rng.uniform(0.4, 1.0)]
        w = np.array([[0.0, 0.0, -rng.uniform(500, 6000)]])
        e = float(energy_margin(_f(feet), jnp.asarray(contact), _f(w), _f(com[None])))
        assert e == pytest.approx(float(nesm(_f(feet), jnp.asarray(contact), _f(com))), abs=1e-12)


def _theta_scan_margin(feet, contact, forces, points, n_theta=20001):
    """Independent: every hull edge of the contact feet by brute force (all other contact feet
    on one side), the robot turned rigidly about it by θ ∈ [0, π] (Rodrigues) with the loads
    fixed in G, the work done against them W(θ) = −Σ F·Δp; the barrier is its maximum."""
    idx = np.flatnonzero(contact)
    best, tips = np.inf, []
    F = forces.sum(0)
    th = np.linspace(0, np.pi, n_theta)
    for i in idx:
        for j in idx:
            if i == j:
                continue
            a, b = feet[i], feet[j]
            e2 = b[:2] - a[:2]
            side = [e2[0] * (feet[k, 1] - a[1]) - e2[1] * (feet[k, 0] - a[0]) for k in idx if k not in (i, j)]
            if not all(s > 1e-12 for s in side):  # counter-clockwise edges only, interior on the left
                continue
            u = (b - a) / np.linalg.norm(b - a)
            r = points - a
            rot = (r[None] * np.cos(th)[:, None, None] + np.cross(u, r)[None] * np.sin(th)[:, None, None]
                   + (r @ u)[None, :, None] * u * (1 - np.cos(th))[:, None, None])
            W = -np.sum(forces[None] * (rot - r[None]), axis=(1, 2))
            dW0 = W[1] - W[0]
            if dW0 > 0:  # the loads hold the robot down about this edge
                best = min(best, W.max() / np.linalg.norm(F))
            else:  # it tips: the barrier of turning it back the other way
                Wn = -np.sum(forces[None] * ((r[None] * np.cos(th)[:, None, None] - np.cross(u, r)[None] * np.sin(th)[:, None, None]
                                              + (r @ u)[None, :, None] * u * (1 - np.cos(th))[:, None, None]) - r[None]), axis=(1, 2))
                tips.append(Wn.max() / np.linalg.norm(F))
    return -min(tips) if tips else best


def test_energy_margin_against_a_rigid_rotation_scan():
    """Tilted supports, gravity at a COM, buoyancy at a centre above it and sideways drags at
    three points: the closed form equals a θ scan of the rigid rotation to the scan's
    resolution."""
    from crabgait_jax.margins import energy_margin

    rng = np.random.default_rng(22)
    checked = 0
    for _ in range(30):
        feet, contact = _random_support(rng)
        com = np.r_[rng.uniform(-0.5, 0.5, 2), rng.uniform(0.4, 0.9)]
        pts = np.array([com, com + [0, 0, 0.1], *(com + rng.uniform(-0.6, 0.6, (3, 3)))])
        forces = np.array([[0, 0, -6000.0], [0, 0, 4300.0], *rng.uniform(-250, 250, (3, 3))])
        e = float(energy_margin(_f(feet), jnp.asarray(contact), _f(forces), _f(pts)))
        scan = _theta_scan_margin(feet, contact, forces, pts)
        assert e == pytest.approx(scan, abs=2e-6), (e, scan)
        checked += e > 0
    assert checked >= 5  # stable and tipping cases both seen


def test_energy_margin_buoyancy_hand_values():
    """Square support (edges 1 m from the centre), weight 6082 N at 0.6 m, buoyancy 4300 N at
    0.7 m: per edge A = −6082·0.6 + 4300·0.7 = −639.4 J, B = −(6082 − 4300)·1 = −1782 J, so
    E = A + √(A² + B²) = 1253.8 J — less energy to tip than dry (6082 (√1.36 − 0.6) = 3443 J),
    but more per newton of net weight (0.7036 m against 0.5662 m): buoyancy acting above the
    COM is a lower effective centre of gravity."""
    from crabgait_jax.margins import energy_margin

    c = jnp.asarray(SQ_CONTACT)
    com = _f([0.0, 0.0, 0.6])
    dry = float(energy_margin(_f(SQUARE), c, _f([[0, 0, -6082.0]]), com[None]))
    wet = float(energy_margin(_f(SQUARE), c, _f([[0, 0, -6082.0], [0, 0, 4300.0]]),
                              jnp.stack([com, com + _f([0, 0, 0.1])])))
    assert dry == pytest.approx(float(nesm(_f(SQUARE), c, com)), abs=1e-12)
    A, B = -6082 * 0.6 + 4300 * 0.7, -(6082 - 4300.0)
    assert wet == pytest.approx((A + math.hypot(A, B)) / 1782.0, abs=1e-12)
    assert wet * 1782.0 < dry * 6082.0 and wet > dry


def test_degenerate_supports_never_read_stable():
    """Two contact feet at one point with the COM 3.2 m away (the issue's case), or 1e-10 m
    apart, one foot, no foot: NO_SUPPORT for every margin; two distinct feet: minus the distance
    to the segment."""
    from crabgait_jax.margins import NO_SUPPORT, energy_margin

    feet = np.array(SQUARE, float)
    feet[1] = feet[0]
    com = _f([feet[0, 0] + 3.2, feet[0, 1], 0.6])
    L = _gravity_loads(com)
    cases = [[True, True, False, False, False, False], [True] + [False] * 5, [False] * 6]
    for contact in cases + ["apart"]:
        if contact == "apart":  # 1e-10 m apart: one point too (closer than 1e-9 m)
            feet[1, 1] += 1e-10
            contact = cases[0]
        c = jnp.asarray(contact)
        m = all_margins(_f(feet), c, com, L, _f([1.0, 0.0]))
        for name, v in m.items():
            assert float(v) == NO_SUPPORT, (contact, name, float(v))
        assert float(energy_margin(_f(feet), c, L.force[None], com[None])) == NO_SUPPORT
    two = jnp.asarray([True, False, True, False, False, False])
    m = all_margins(_f(SQUARE), two, _f([0.1, 0.3, 0.6]), _gravity_loads([0.1, 0.3, 0.6]), _f([1.0, 0.0]))
    assert all(float(v) <= 0 for v in m.values()), m


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_property_no_margin_positive_unless_strictly_inside(seed):
    """Random supports (2-6 feet, some collinear or coincident) and random points: every margin
    is ≤ 0 whenever the point is not strictly inside the hull of the contact feet (the fluid
    margins judged at the loads' ground point, the others at the COM)."""
    from crabgait_jax.margins import energy_margin, ground_point

    rng = np.random.default_rng(seed)
    feet = np.c_[rng.uniform(-1, 1, (6, 2)), np.zeros(6)]
    kind = rng.integers(0, 4)
    if kind == 1:  # collinear
        t = rng.uniform(-1, 1, 6)
        feet[:, :2] = np.outer(t, rng.normal(size=2)) + rng.normal(size=2)
    elif kind == 2:  # coincident pairs
        feet[1::2] = feet[0::2]
    contact = rng.random(6) < rng.uniform(0.2, 1.0)
    com = np.r_[rng.uniform(-1.5, 1.5, 2), rng.uniform(0.3, 1.0)]
    if kind == 3 and contact.any():  # on a contact foot: on the hull, not strictly inside
        com[:2] = feet[np.flatnonzero(contact)[0], :2]
    F = np.r_[rng.uniform(-400, 400, 2), -rng.uniform(500, 3000)]
    loads = Loads(_f(F), _f(np.cross(com, F)), _f(com), _f(F), _f(F), _f(F), _f(np.outer(com, F)))
    m = all_margins(_f(feet), jnp.asarray(contact), _f(com), loads, _f([1.0, 0.0]))
    m["energy"] = energy_margin(_f(feet), jnp.asarray(contact), _f(F[None]), _f(com[None]))

    def strictly_inside(p):
        pts = feet[contact, :2]
        if len(pts) < 3:
            return False
        from itertools import combinations
        # inside every hull edge by more than rounding, and the hull has area
        edges = 0
        for i, j in combinations(range(len(pts)), 2):
            e = pts[j] - pts[i]
            if np.hypot(*e) < 1e-9:
                continue
            s = e[0] * (pts[:, 1] - pts[i, 1]) - e[1] * (pts[:, 0] - pts[i, 0])
            if np.all(s >= -1e-12) or np.all(s <= 1e-12):
                sp = e[0] * (p[1] - pts[i, 1]) - e[1] * (p[0] - pts[i, 0])
                inward = 1 if np.all(s >= -1e-12) else -1
                if np.all(np.abs(s) <= 1e-12) or inward * sp <= 1e-9 * np.hypot(*e):
                    return False
                edges += 1
        return edges >= 3

    gp = np.asarray(ground_point(loads)[0])
    for name, v in m.items():
        p = gp if name in ("ssm_fluid", "nesm_fluid", "energy", "force_angle") else com[:2]  # force angle: the net force line
        if not strictly_inside(p):
            assert float(v) <= 0.0, (name, float(v), kind, contact)


_ALL_SIG = "(6,3),(6),(3),(2),(),(2),(3),(3),(3,3)->(),(),(),(),(),()"


def _margins_by_form(feet, contact, com, loads, direction, per_foot):
    """``all_margins``' values with the pair slots (``per_foot=False``, every valid foot pair an
    edge: the per-sample functions') or the per-foot slots (``True``: the batch forms')."""
    import functools

    from crabgait_jax.margins import _ORDER, _all_core

    gpt, down = ground_point(loads)
    moment_com = loads.moment - jnp.cross(com, loads.force)
    f = jnp.vectorize(functools.partial(_all_core, per_foot=per_foot), signature=_ALL_SIG)
    out = f(feet, contact, com, gpt, down, direction[..., :2], loads.force, moment_com, loads.tensor)
    return dict(zip(_ORDER, (np.asarray(v) for v in out)))


def _lattice_supports(seed, n, jitter=0.0):
    """Feet in contact on z = 0 (as the pipeline's), on a 5 × 5 lattice of 0.5 m (exact floats:
    many feet in line along hull edges, coincident feet, supports that are segments), random
    contact sets, centres of mass (some on lattice points: on edges and corners) and loads;
    ``jitter``: each foot moved by up to that (nearly collinear feet, within the edge search's
    tolerance)."""
    rng = np.random.default_rng(seed)
    feet = np.zeros((n, 6, 3))
    feet[..., :2] = rng.integers(-2, 3, (n, 6, 2)) * 0.5
    line = rng.random(n) < 0.2  # every foot on one lattice line
    t = rng.integers(-2, 3, (n, 6, 1)) * 0.5
    d = rng.integers(-1, 2, (n, 1, 2))
    d[(d == 0).all(-1)[:, 0]] = [1, 1]
    feet[line, :, :2] = (rng.integers(-1, 2, (n, 1, 2)) * 0.5 + t * d)[line]
    feet[..., :2] += rng.uniform(-jitter, jitter, (n, 6, 2))
    contact = rng.random((n, 6)) < rng.uniform(0.3, 1.0, (n, 1))
    feet[..., 2] = np.where(contact, 0.0, rng.uniform(0.05, 0.4, (n, 6)))  # lifted feet anywhere
    com = np.concatenate([rng.uniform(-1.2, 1.2, (n, 2)), rng.uniform(0.4, 0.9, (n, 1))], -1)
    on = rng.random(n) < 0.25
    com[on, :2] = rng.integers(-2, 3, (int(on.sum()), 2)) * 0.5
    F = np.concatenate([rng.uniform(-300, 300, (n, 2)), -rng.uniform(500, 2000, (n, 1))], -1)
    dm = rng.uniform(-50, 50, (n, 3))
    couple = 0.5 * np.stack([np.stack([0 * dm[:, 0], dm[:, 2], -dm[:, 1]], -1),
                             np.stack([-dm[:, 2], 0 * dm[:, 0], dm[:, 0]], -1),
                             np.stack([dm[:, 1], -dm[:, 0], 0 * dm[:, 0]], -1)], -2)
    M = np.cross(com, F) + dm
    loads = Loads(_f(F), _f(M), _f(com), _f(F), _f(F), _f(F), _f(com[:, :, None] * F[:, None, :] + couple))
    direction = rng.normal(size=(n, 2))
    return feet, contact, com, loads, direction


@pytest.mark.parametrize("jitter, atol", [(0.0, 1e-12), (1e-11, 1e-9), (1e-6, 1e-8)])
def test_per_foot_edges_give_the_pair_edges_margins(jitter, atol):
    """The per-foot slots (at most six edges, the hull edge that starts at each foot) against
    every valid foot pair as an edge, on lattice feet — collinear along hull edges, coincident,
    all in one line — with random contact sets and points on edges and corners (float64): the
    same values to rounding, and to the edge search's tolerance where the feet are moved a
    little (by up to 1e-11 m: nearly collinear, and nearly coincident feet are one point; by up
    to 1e-6 m: apart, and a few nearly collinear within the tolerance). The
    sweep's masked form (structure of arrays, contact as data) gives them too."""
    from crabgait_jax.margins import _ORDER, all_margins_masked_soa

    feet, contact, com, loads, direction = _lattice_supports(11, 3000, jitter)
    args = (_f(feet), jnp.asarray(contact), _f(com), loads, _f(direction))
    pairs = _margins_by_form(*args, per_foot=False)
    slots = _margins_by_form(*args, per_foot=True)
    soa = all_margins_masked_soa(_f(np.moveaxis(feet, 0, -1)), jnp.asarray(contact), _f(com.T),
                                 loads.force.T, loads.moment.T, _f(direction.T),
                                 [[loads.tensor[:, r, c] for c in range(3)] for r in range(3)])
    strict = []
    for name in _ORDER:
        np.testing.assert_allclose(slots[name], pairs[name], rtol=0, atol=atol, err_msg=name)
        np.testing.assert_allclose(np.asarray(soa[name]), pairs[name], rtol=0, atol=atol, err_msg=name)
        strict.append(np.mean((pairs[name] > 0) & (pairs[name] != NO_SUPPORT)))
    # the cases are there: supports, stable and not, segments, feet in line along an edge
    assert min(strict) > 0.05 and np.mean(pairs["ssm"] == NO_SUPPORT) < 0.2
    assert np.mean(pairs["ssm"] < 0) > 0.2


def test_uneven_feet_in_line_keep_the_chord_axis():
    """Feet in contact at different heights: a rectangle with a fifth foot in the middle of its
    front edge, raised 0.1 m. In the plan view the three front feet are in line, in space they
    are not: the per-sample margins keep every pair as a tip-over axis, the chord between the
    front corners included (here it decides NESM: the smallest rise, computed by hand), where the
    per-foot slots — for the pipeline's feet, on z = 0 — keep the axes between neighbours only."""
    from crabgait_jax.margins import energy_margin

    feet = np.array([[1.0, 0.8, 0.0], [5.0, 5.0, 0.5], [-1.0, 0.8, 0.0], [-1.0, -0.8, 0.0], [1.0, -0.8, 0.0],
                     [0.0, 0.8, 0.1]])  # foot 2 lifted; the front edge is feet 1, 6, 3
    contact = np.array([True, False, True, True, True, True])
    com = np.array([0.1, 0.55, 0.6])

    def rise(a, b):  # the least rise of the COM turning about the axis a → b (Hirose)
        u = (b - a) / np.linalg.norm(b - a)
        r = com - a
        q = r - (r @ u) * u
        return a[2] + (r @ u) * u[2] + np.linalg.norm(q) * math.sqrt(1 - u[2] ** 2) - com[2]

    hull = [0, 5, 2, 3, 4]  # counter-clockwise seen from above
    neighbours = min(rise(feet[hull[k]], feet[hull[(k + 1) % 5]]) for k in range(5))
    chord = rise(feet[2], feet[0])
    assert 0 < chord < neighbours
    g = _gravity_loads(com)
    c = jnp.asarray(contact)
    assert float(nesm(_f(feet), c, _f(com))) == pytest.approx(chord, abs=1e-12)
    assert float(energy_margin(_f(feet), c, g.force[None], _f(com[None]))) == pytest.approx(chord, abs=1e-12)
    assert float(all_margins(_f(feet), c, _f(com), g, _f([1.0, 0.0]))["nesm"]) == pytest.approx(chord, abs=1e-12)
    slots = _margins_by_form(_f(feet), c, _f(com), g, _f([1.0, 0.0]), True)
    assert float(slots["nesm"]) == pytest.approx(neighbours, abs=1e-12)


@pytest.mark.parametrize("uneven", [0.0, 0.1])
def test_margins_on_tilted_and_uneven_ground_agree_with_numpy_reference(uneven):
    """Feet on planes up to 40° in any direction (and up to 10 cm off them: uneven ground), random
    contact sets, loads and points: the per-sample margins and the sweep kernel's masked form
    (six per-foot slots) against the independent NumPy implementation (every pair, both ways)."""
    from crabgait_jax.bench import numpy_ref as ref
    from crabgait_jax.margins import _ORDER, all_margins, all_margins_masked_soa

    rng = np.random.default_rng(7)
    n = 300
    ang = np.sort(rng.uniform(0, 2 * np.pi, (n, 6)), -1)
    rad = rng.uniform(0.6, 1.4, (n, 6))
    feet = np.stack([rad * np.cos(ang), rad * np.sin(ang), np.zeros((n, 6))], -1)
    slope, d = np.radians(rng.uniform(0, 40, (n, 1))), rng.uniform(-np.pi, np.pi, (n, 1))
    feet[..., 2] = np.tan(slope) * (feet[..., 0] * np.cos(d) + feet[..., 1] * np.sin(d)) \
        + rng.uniform(-uneven, uneven, (n, 6))
    contact = rng.random((n, 6)) < 0.7
    contact[:, :3] = True
    com, F, M, tensor, loads = _random_loads(rng, n)
    s0, sf, ne, fa = ref.margins(feet, contact, com, F, M)[:4]
    direction = np.broadcast_to([1.0, 0.0], (n, 2))
    per_sample = all_margins(_f(feet), jnp.asarray(contact), _f(com), loads, _f(direction))
    soa = all_margins_masked_soa(_f(np.moveaxis(feet, 0, -1)), jnp.asarray(contact), _f(com.T), _f(F.T), _f(M.T),
                                 _f(direction.T), [[_f(tensor[:, r, c]) for c in range(3)] for r in range(3)])
    for name, want, tol in (("ssm", s0, 1e-9), ("ssm_fluid", sf, 1e-9), ("nesm", ne, 1e-9), ("force_angle", fa, 1e-7)):
        np.testing.assert_allclose(per_sample[name], want, atol=tol, err_msg=name)
        np.testing.assert_allclose(np.asarray(soa[name]), want, atol=tol, err_msg=f"{name} (kernel form)")
    assert np.mean(s0 > 0) > 0.3 and np.mean(s0 < 0) > 0.05
    assert set(_ORDER) >= {"ssm", "nesm"}
