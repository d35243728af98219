"""Inverse kinematics: round trips, closed form vs numerical, unreachable targets, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

import crabgait_jax as cg
from crabgait_jax.ik import sample_workspace_q


def _rule_q(robot, n, seed=0, margin=0.02):
    """Reachable targets over the walking workspace (see ``sample_workspace_q``)."""
    return sample_workspace_q(robot, n, seed, margin)


def test_numerical_ik_converges_on_workspace(robot):
    """100 % convergence to 1e-6 m in float64 on reachable targets sampled over the workspace."""
    q = _rule_q(robot, 500)
    targets = cg.forward_kinematics(robot, jnp.asarray(q))
    res = cg.solve_ik(robot, targets)
    assert bool(jnp.all(res.reachable)), float(jnp.mean(res.reachable))
    err = jnp.linalg.norm(cg.forward_kinematics(robot, res.q) - targets, axis=-1)
    assert float(jnp.max(err)) < 1e-6
    assert float(jnp.max(res.residual)) < 1e-6


def test_round_trip_q_fk_ik_fk(robot):
    q = jnp.asarray(_rule_q(robot, 64, seed=1))
    f = cg.forward_kinematics(robot, q)
    for method in ("numerical", "closed_form"):
        r = cg.solve_ik(robot, f, method=method)
        np.testing.assert_allclose(cg.forward_kinematics(robot, r.q), f, atol=1e-6)
        np.testing.assert_allclose(r.q, q, atol=1e-6)  # the rule makes the solution unique


def test_closed_form_agrees_with_numerical(robot):
    q = jnp.asarray(_rule_q(robot, 300, seed=2))
    f = cg.forward_kinematics(robot, q)
    a = cg.solve_ik(robot, f, method="closed_form")
    b = cg.solve_ik(robot, f, method="numerical")
    both = np.asarray(a.reachable & b.reachable)
    assert both.mean() > 0.99
    np.testing.assert_allclose(np.asarray(a.q)[both], np.asarray(b.q)[both], atol=1e-9)


def test_warm_start(robot):
    q = jnp.asarray(_rule_q(robot, 16, seed=3, margin=0.15))
    f = cg.forward_kinematics(robot, q)
    r = cg.solve_ik(robot, f + 0.01, q_init=q)
    assert bool(jnp.all(r.reachable))
    # a warm start needs fewer iterations than a cold one
    from crabgait_jax.ik import solve_ik_numerical

    warm = solve_ik_numerical(robot, f + 0.01, q_init=q, iterations=6)
    cold = solve_ik_numerical(robot, f + 0.01, iterations=6)
    assert float(jnp.max(warm.residual)) <= float(jnp.max(cold.residual)) + 1e-12


@pytest.mark.parametrize("method", [pytest.param("numerical", marks=pytest.mark.slow), "closed_form"])
def test_unreachable_flagged_finite(robot, method):
    nominal = cg.forward_kinematics(robot, robot.q_nominal)
    far = nominal.at[0].set(jnp.array([5.0, 5.0, -0.6]))  # leg 1 far out of reach
    base = nominal.at[1].set(robot.base_pos[1])  # leg 2 at its own base: singular
    for tgt in (far, base):
        r = cg.solve_ik(robot, tgt, method=method)
        assert bool(jnp.all(jnp.isfinite(r.q))) and bool(jnp.all(jnp.isfinite(r.residual)))
    r = cg.solve_ik(robot, far, method=method)
    assert not bool(r.reachable[0]) and bool(jnp.all(r.reachable[1:]))
    g = _ik_jacobian(robot, method)(far)
    assert bool(jnp.all(jnp.isfinite(g)))


_JACS = {}


def _ik_jacobian(robot, method):
    """d q / d targets through the solver (one compiled function per method for all tests)."""
    if method not in _JACS:
        _JACS[method] = jax.jit(jax.jacrev(lambda t: cg.solve_ik(robot, t, method=method).q))
    return _JACS[method]


def test_check_grads_ik(robot):
    """Closed form: analytic; numerical: unrolled Levenberg-Marquardt iterations."""
    f = cg.forward_kinematics(robot, robot.q_nominal) + jnp.array([0.05, -0.03, 0.02])[None, :] * 0
    f = f + 0.01
    check_grads(lambda t: cg.solve_ik(robot, t, method="closed_form").q, (f,), order=1,
                modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)
    check_grads(lambda t: cg.solve_ik(robot, t, method="numerical").q, (f,), order=1,
                modes=("fwd",), atol=1e-4, rtol=1e-4)


def test_numerical_gradient_matches_closed_form(robot):
    f = cg.forward_kinematics(robot, robot.q_nominal) + 0.02
    ga = _ik_jacobian(robot, "closed_form")(f)
    gb = _ik_jacobian(robot, "numerical")(f)  # reverse mode through the unrolled iterations
    np.testing.assert_allclose(ga, gb, atol=1e-6)


def test_nominal_rule_reaches_targets():
    import copy
    import tomllib

    from crabgait_jax.io.config import config_dir
    from crabgait_jax.model.robot import robot_from_dict

    raw = tomllib.loads((config_dir() / "robot" / "cr200.toml").read_text())
    raw = copy.deepcopy(raw)
    raw["ik"]["rule"] = "nominal"
    r = robot_from_dict(raw)
    assert not r.closed_form
    f = cg.forward_kinematics(r, r.q_nominal) + jnp.array([0.05, 0.03, 0.04])[None, :]
    res = cg.solve_ik(r, f)
    assert bool(jnp.all(res.reachable))
    with pytest.raises(ValueError, match="closed-form"):
        cg.solve_ik(r, f, method="closed_form")


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-0.15, 0.15), min_size=3, max_size=3))
def test_property_small_offsets_round_trip(robot, offset):
    f = cg.forward_kinematics(robot, robot.q_nominal) + jnp.asarray(offset)[None, :]
    r = cg.solve_ik(robot, f, method="closed_form")
    err = jnp.linalg.norm(cg.forward_kinematics(robot, r.q) - f, axis=-1)
    assert bool(jnp.all(jnp.where(r.reachable, err < 1e-9, True)))
    assert bool(jnp.all(r.reachable))


# ---------------------------------------------------------------------------------------------
# the complete, limit-aware IK (the default)
# ---------------------------------------------------------------------------------------------

def _mid_range_targets(robot, n, seed, share=0.6):
    """FK of random joints in the middle ``share`` of every range: reachable within the limits
    by construction, mostly off the rule's foot angle."""
    from crabgait_jax.bench import ik_targets

    return jnp.asarray(ik_targets(robot, n, seed, share))


def test_complete_ik_solves_every_reachable_target(robot):
    """Float64, 6 x 2000 leg targets from joints inside the middle 60 % of every range: every one
    solved within the limits to 1e-9 m (the rule alone flags ~4 % of them), and every
    'reachable' flag true by forward kinematics and the limits."""
    t = _mid_range_targets(robot, 2000, seed=11)
    res = cg.solve_ik(robot, t)
    err = jnp.linalg.norm(cg.forward_kinematics(robot, res.q) - t, axis=-1)
    q, lo, hi = np.asarray(res.q), np.asarray(robot.q_min), np.asarray(robot.q_max)
    assert float(jnp.mean(res.reachable)) == 1.0
    assert float(jnp.max(err)) < 1e-9 and np.all((q >= lo - 1e-9) & (q <= hi + 1e-9))
    rule = cg.solve_ik_numerical(robot, t)  # the rule kept exactly: misses the off-rule targets
    assert float(jnp.mean(rule.reachable)) < 0.99


def test_complete_ik_issue_example(robot):
    """Leg 1, target [1.219, 0.99, -0.302] in B: the foot-vertical solution breaks joint 2's
    limit, q = [0.0198, 1.2434, -2.0590, -1.2858] reaches it within every limit."""
    q = robot.q_nominal.at[0].set(jnp.array([0.0198, 1.2434, -2.0590, -1.2858]))
    f = cg.forward_kinematics(robot, q)
    np.testing.assert_allclose(f[0], [1.219, 0.99, -0.302], atol=1e-3)
    res = cg.solve_ik(robot, f)
    assert bool(jnp.all(res.reachable))
    assert float(res.residual[0]) < 1e-12
    assert float(res.q[0, 1]) == pytest.approx(1.4, abs=1e-9)  # joint 2 on its upper limit
    # the rule-only solution is outside the limits
    rule = cg.solve_ik_numerical(robot, f)
    assert not bool(rule.reachable[0])


def _scan_oracle(robot, t, n_phi=3600):
    """Independent oracle by brute force: for each leg target, every foot angle on a grid of
    ``n_phi`` (and both knee and yaw branches) solved by 2-link IK in NumPy; returns whether
    some grid angle is within the limits with a 0.01 rad margin on every joint, and the least
    foot-angle distance to the rule's angle among the grid angles within the limits."""
    r = {k: np.asarray(getattr(robot, k), np.float64) for k in
         ("base_pos", "dh_a", "dh_theta", "base_yaw", "q_min", "q_max", "q_nominal", "foot_angle")}
    t = np.asarray(t, np.float64)
    phis = np.linspace(-np.pi, np.pi, n_phi, endpoint=False)
    robust = np.zeros(t.shape[:-1], bool)
    dmin = np.full(t.shape[:-1], np.inf)
    for leg in range(6):
        a0, a1, a2, a3 = r["dh_a"][leg]
        rel = t[:, leg] - r["base_pos"][leg]
        off = r["dh_theta"][leg] + np.array([r["base_yaw"][leg], 0, 0, 0])
        for flip in (1.0, -1.0):
            rad = flip * np.hypot(rel[:, 0], rel[:, 1])
            th1 = np.arctan2(rel[:, 1], rel[:, 0]) - np.arctan2(0.0, rad)
            X, Y = rad - a0, rel[:, 2]
            for knee in (1.0, -1.0):
                wx = X[:, None] - a3 * np.cos(phis)[None]
                wy = Y[:, None] - a3 * np.sin(phis)[None]
                c3 = (wx**2 + wy**2 - a1**2 - a2**2) / (2 * a1 * a2)
                th3 = knee * np.arccos(np.clip(c3, -1, 1))
                th2 = np.arctan2(wy, wx) - np.arctan2(a2 * np.sin(th3), a1 + a2 * np.cos(th3))
                th = np.stack([np.broadcast_to(th1[:, None], th2.shape), th2, th3, phis[None] - th2 - th3], -1)
                qn = r["q_nominal"][leg]
                q = qn + (np.mod(th - off - qn + np.pi, 2 * np.pi) - np.pi)  # wrapped about qn
                ok = (np.abs(c3) <= 1)
                ok_r = ok & np.all((q >= r["q_min"][leg] + 0.01) & (q <= r["q_max"][leg] - 0.01), -1)
                ok_l = ok & np.all((q >= r["q_min"][leg]) & (q <= r["q_max"][leg]), -1)
                robust[:, leg] |= ok_r.any(1)
                d = np.abs(np.angle(np.exp(1j * (phis[None] - r["foot_angle"][leg]))))
                dmin[:, leg] = np.minimum(dmin[:, leg], np.where(ok_l, d, np.inf).min(1))
    return robust, dmin


def test_complete_ik_against_brute_force_scan(robot):
    """Targets scattered over and past the workspace (mid-range stances moved by up to ±0.4 m):
    wherever a brute-force foot-angle scan finds a solution with 0.01 rad to spare on every
    joint, the IK says reachable; every 'reachable' is true by FK and limits; and its foot angle
    is never farther from the rule's than the scan's nearest feasible grid angle."""
    rng = np.random.default_rng(12)
    t = np.asarray(_mid_range_targets(robot, 300, seed=13)) + rng.uniform(-0.4, 0.4, (300, 6, 3))
    res = cg.solve_ik(robot, jnp.asarray(t))
    robust, dmin = _scan_oracle(robot, t)
    reach = np.asarray(res.reachable)
    assert 0.3 < robust.mean() < 0.95  # the sample straddles the workspace boundary
    assert np.all(reach[robust])
    err = np.linalg.norm(np.asarray(cg.forward_kinematics(robot, res.q)) - t, axis=-1)
    assert np.all(err[reach] < 1e-9)
    th = np.asarray(res.q) + np.asarray(robot.dh_theta)
    phi = th[..., 1] + th[..., 2] + th[..., 3]
    d = np.abs(np.angle(np.exp(1j * (phi - np.asarray(robot.foot_angle)))))
    finite = np.isfinite(dmin) & reach
    assert np.all(d[finite] <= dmin[finite] + 1e-9)


def test_complete_ik_equals_independent_numpy_reference(robot):
    """The NumPy reference (complex planar geometry, circle intersections) gives the same
    verdicts and joint angles on targets across the workspace boundary."""
    from crabgait_jax.bench import numpy_ref as ref

    rng = np.random.default_rng(14)
    t = np.asarray(_mid_range_targets(robot, 400, seed=15)) + rng.normal(0, 0.15, (400, 6, 3))
    res = cg.solve_ik(robot, jnp.asarray(t))
    q_ref, ok_ref = ref.ik(ref._np(robot), t)
    np.testing.assert_array_equal(np.asarray(res.reachable), ok_ref)
    both = ok_ref[..., None] & np.ones(4, bool)
    np.testing.assert_allclose(np.where(both, np.asarray(res.q), 0), np.where(both, q_ref, 0), atol=1e-9)


def test_complete_ik_float32_agrees_with_float64(robot, robot32):
    t = _mid_range_targets(robot, 1000, seed=16, share=0.8)
    a = cg.solve_ik(robot, t)
    b = cg.solve_ik(robot32, t.astype(jnp.float32))
    agree = np.asarray(a.reachable) == np.asarray(b.reachable)
    assert agree.mean() > 0.999
    both = np.asarray(a.reachable & b.reachable)
    dq = np.abs(np.asarray(a.q) - np.asarray(b.q, np.float64))[both]
    assert np.median(dq) < 1e-5 and np.mean(dq.max(-1) < 1e-3) > 0.999
    err = np.linalg.norm(np.asarray(cg.forward_kinematics(robot, jnp.asarray(b.q, jnp.float64))) - np.asarray(t),
                         axis=-1)
    assert err[np.asarray(b.reachable)].max() < 1e-6


def test_complete_ik_gradients_on_an_active_limit(robot):
    """Where a joint sits on its limit (the issue's example), the solution is smooth in the
    target: gradients check in both modes, the limited joint's derivative is zero."""
    q = robot.q_nominal.at[0].set(jnp.array([0.0198, 1.2434, -2.0590, -1.2858]))
    f = cg.forward_kinematics(robot, q)
    fn = lambda t: cg.solve_ik(robot, t).q  # noqa: E731
    check_grads(fn, (f,), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)
    J = jax.jacfwd(fn)(f)
    np.testing.assert_allclose(J[0, 1], 0.0, atol=1e-12)  # joint 2 of leg 1 stays on its limit
    assert float(jnp.max(jnp.abs(J[0, 2]))) > 0.1


@settings(max_examples=30, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-2.0, 1.0), st.integers(0, 5))
def test_property_complete_ik_finite_and_truthful(robot, x, y, z, leg):
    """Any target anywhere: finite angles, residual and gradient; 'reachable' only when FK puts
    the foot there within the limits."""
    f = cg.forward_kinematics(robot, robot.q_nominal).at[leg].set(jnp.array([x, y, z]))
    res = cg.solve_ik(robot, f)
    assert bool(jnp.all(jnp.isfinite(res.q))) and bool(jnp.all(jnp.isfinite(res.residual)))
    if bool(res.reachable[leg]):
        err = jnp.linalg.norm(cg.forward_kinematics(robot, res.q)[leg] - f[leg])
        assert float(err) < 1e-9
        ql = np.asarray(res.q[leg])
        assert np.all((ql >= np.asarray(robot.q_min[leg]) - 1e-9) & (ql <= np.asarray(robot.q_max[leg]) + 1e-9))
    g = _ik_jacobian(robot, "auto")(f)
    assert bool(jnp.all(jnp.isfinite(g)))


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_search_loop_form_chooses_what_the_unrolled_form_chooses(robot, dtype):
    """The search's two yaw branches as a loop (the policy's ``ik_search_loop``, the optimiser's kernel) pick the
    candidate the unrolled form picks: the same verdicts, the same angles to rounding, on targets
    across the workspace boundary, a fifth of them left to the search, and on targets 3-10 m
    away in any direction (unreachable: both return the rule's solution, finite)."""
    from crabgait_jax.model.batching import per_leg
    from crabgait_jax.compile import policy
    from crabgait_jax.ik import _search, closed_form_soa

    rb = robot.astype(dtype)
    rng = np.random.default_rng(21)
    t = np.asarray(_mid_range_targets(robot, 3000, seed=22)) + rng.normal(0, 0.15, (3000, 6, 3))
    far = rng.normal(0, 1, (200, 6, 3))
    far *= rng.uniform(3, 10, (200, 6, 1)) / np.linalg.norm(far, axis=-1, keepdims=True)
    t = np.concatenate([t, far])
    x, y, z = (jnp.asarray(np.ascontiguousarray(t[..., c].T), dtype) for c in range(3))  # (6, 3200)
    rule = jax.jit(lambda a, b, c: _search(rb, lambda v: per_leg(v, a), a, b, c, False)[1])(x, y, z)
    assert 0.1 < 1 - np.mean(np.asarray(rule)) < 0.6  # the share the search sees (≈ 19 %)
    def traced(a, b, c, lp):
        with policy.applied(ik_search_loop=lp):
            return closed_form_soa(rb, a, b, c)

    forms = [jax.jit(lambda a, b, c, lp=lp: traced(a, b, c, lp))(x, y, z) for lp in (False, True)]
    (q0, ok0), (q1, ok1) = forms
    np.testing.assert_array_equal(np.asarray(ok0), np.asarray(ok1))
    assert 0.5 < np.mean(np.asarray(ok0)) < 0.99 and not np.any(np.asarray(ok0)[:, 3000:])
    assert np.all(np.isfinite(np.stack(q0))) and np.all(np.isfinite(np.stack(q1)))
    dq = np.max(np.abs(np.stack(q0) - np.stack(q1)), axis=0)  # every target, found or not
    tol = 1e-12 if dtype == "float64" else 1e-4  # float32: rounding near tangencies (arccos)
    assert dq.max() < tol, dq.max()
