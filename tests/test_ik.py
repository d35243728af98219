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


@pytest.mark.parametrize("method", ["numerical", "closed_form"])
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

    from crabgait_jax.config import config_dir
    from crabgait_jax.robot import robot_from_dict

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
