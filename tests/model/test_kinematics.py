"""Forward kinematics (eq 1-3) against hand-derived values, MuJoCo's C kinematics and MJX."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from jax.test_util import check_grads

import crabgait_jax as cg
from crabgait_jax.ik import analytic_jacobian
from crabgait_jax.kinematics import dh_transform, leg_frames
from crabgait_jax.model.mjcf import joint_names, mjx_model, site_names


def _random_q(robot, n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(np.asarray(robot.q_min), np.asarray(robot.q_max), (n, 6, 4))


def test_dh_transform_matches_digest():
    th, d, a, al = 0.3, 0.1, 0.5, 0.7
    T = np.asarray(dh_transform(th, d, a, al))
    c, s, ca, sa = math.cos(th), math.sin(th), math.cos(al), math.sin(al)
    expect = np.array([[c, -ca * s, sa * s, a * c], [s, ca * c, -sa * c, a * s], [0, sa, ca, d], [0, 0, 0, 1]])
    np.testing.assert_allclose(T, expect, atol=1e-15)


def test_nominal_stance_hand_derived(robot):
    # leg plane: coxa 0.15 out, femur 0.5 up at 45 deg, tibia 0.75 down to 0.5 m below the base,
    # foot link 0.15 straight down; base yaw sets the leg's direction.
    a1, a2, a3, a4 = 0.15, 0.5, 0.75, 0.15
    s3 = (-0.5 + a4 - a2 * math.sin(math.pi / 4)) / a3
    reach = a1 + a2 * math.cos(math.pi / 4) + a3 * math.sqrt(1 - s3 * s3)
    base = np.asarray(robot.base_pos)
    yaw = np.asarray(robot.base_yaw)
    expect = base + np.stack([reach * np.cos(yaw), reach * np.sin(yaw), np.full(6, -0.5)], -1)
    feet = np.asarray(cg.forward_kinematics(robot, robot.q_nominal))
    np.testing.assert_allclose(feet, expect, atol=1e-12)
    np.testing.assert_allclose(feet[:, 2], -0.6, atol=1e-12)  # body centre 0.6 m above the ground


def test_fk_against_mujoco_c(robot):
    """≥1000 random joint vectors within limits: DH feet = MuJoCo mj_kinematics sites to 1e-9 m."""
    m, _, qadr, sids = mjx_model(robot)
    d = mujoco.MjData(m)
    Q = _random_q(robot, 1000)
    feet = np.asarray(cg.forward_kinematics(robot, jnp.asarray(Q)))
    err = 0.0
    for n in range(len(Q)):
        d.qpos[qadr] = Q[n].reshape(-1)
        mujoco.mj_kinematics(m, d)
        err = max(err, float(np.abs(d.site_xpos[sids] - feet[n]).max()))
    assert err < 1e-9, err


def test_com_against_mujoco(robot):
    m, _, qadr, _ = mjx_model(robot)
    d = mujoco.MjData(m)
    Q = _random_q(robot, 20, seed=3)
    com = np.asarray(cg.robot_com(robot, jnp.asarray(Q)))
    body = m.body("body").id
    for n in range(len(Q)):
        d.qpos[qadr] = Q[n].reshape(-1)
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(d.subtree_com[body], com[n], atol=1e-9)
    assert float(m.body_subtreemass[body]) == pytest.approx(float(robot.total_mass))


def test_mjx_backend_matches_dh(robot, robot32):
    Q = _random_q(robot, 64, seed=1)
    ref = np.asarray(cg.forward_kinematics(robot, jnp.asarray(Q)))
    mjx64 = np.asarray(cg.forward_kinematics(robot, jnp.asarray(Q), backend="mjx"))
    np.testing.assert_allclose(mjx64, ref, atol=1e-9)
    q32 = jnp.asarray(Q, jnp.float32)
    dh32 = np.asarray(cg.forward_kinematics(robot32, q32))
    mjx32 = np.asarray(cg.forward_kinematics(robot32, q32, backend="mjx"))
    assert dh32.dtype == np.float32 and mjx32.dtype == np.float32
    np.testing.assert_allclose(mjx32, ref, atol=1e-5)
    np.testing.assert_allclose(dh32, ref, atol=1e-5)


def test_leg_frames_shape_and_foot(robot):
    Q = jnp.asarray(_random_q(robot, 6, seed=2)).reshape(2, 3, 6, 4)
    F = leg_frames(robot, Q)
    assert F.shape == (2, 3, 6, 5, 4, 4)
    np.testing.assert_allclose(F[..., 4, :3, 3], cg.forward_kinematics(robot, Q), atol=1e-13)
    # every frame is a rigid transform
    R = np.asarray(F[..., :3, :3])
    np.testing.assert_allclose(np.einsum("...ji,...jk->...ik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    # eq 1 as written: B_T_i0 · A_i1 · … · A_ik, the 4x4 products of eq 2 and 3
    from crabgait_jax.kinematics import base_transform, joint_thetas

    th = np.asarray(Q) + np.asarray(joint_thetas(robot, jnp.zeros((6, 4))))
    T = np.broadcast_to(np.asarray(base_transform(robot.base_pos)), Q.shape[:-1] + (4, 4))
    for k in range(5):
        np.testing.assert_allclose(np.asarray(F[..., k, :, :]), T, atol=1e-13, err_msg=f"frame {k}")
        if k < 4:
            A = np.asarray(dh_transform(*(jnp.asarray(np.broadcast_to(v, th.shape[:-1])) for v in (
                th[..., k], robot.dh_d[:, k], robot.dh_a[:, k], robot.dh_alpha[:, k]))))
            T = T @ A


@pytest.mark.parametrize("shape", [(), (5,), (2, 3)])
def test_batch_shapes_and_vmap_equals_loop(robot, shape):
    Q = jnp.asarray(_random_q(robot, int(np.prod(shape)) or 1, seed=4)).reshape(shape + (6, 4))
    out = cg.forward_kinematics(robot, Q)
    assert out.shape == shape + (6, 3)
    flat = Q.reshape((-1, 6, 4))
    loop = np.stack([np.asarray(cg.forward_kinematics(robot, flat[i])) for i in range(flat.shape[0])])
    vm = np.asarray(jax.vmap(lambda q: cg.forward_kinematics(robot, q))(flat))
    np.testing.assert_allclose(vm, loop, atol=1e-14)
    np.testing.assert_allclose(np.asarray(out).reshape(loop.shape), loop, atol=1e-14)


def test_jacobian_vs_finite_differences(robot):
    q = jnp.asarray(_random_q(robot, 1, seed=5)[0])
    J = np.asarray(cg.leg_jacobian(robot, q))  # (6, 3, 4)
    h = 1e-6
    for k in range(4):
        dq = np.zeros((6, 4))
        dq[:, k] = h
        fd = (np.asarray(cg.forward_kinematics(robot, q + dq)) - np.asarray(cg.forward_kinematics(robot, q - dq))) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], fd, atol=1e-8)
    np.testing.assert_allclose(np.asarray(analytic_jacobian(robot, q)), J, atol=1e-12)
    # the batch form's Jacobian (the contact verdict's), from the same chain: legs first
    from crabgait_jax.kinematics import joint_thetas, leg_chain_jacobian_soa

    theta = joint_thetas(robot, q)
    origins, _, Js = leg_chain_jacobian_soa(robot, [theta[:, k] for k in range(4)])
    np.testing.assert_allclose(np.stack([np.stack(row, -1) for row in Js], 1), J, atol=1e-12)
    np.testing.assert_allclose(np.stack(origins[4], -1), np.asarray(cg.forward_kinematics(robot, q)), atol=1e-14)


def test_check_grads_fk(robot):
    q = jnp.asarray(_random_q(robot, 1, seed=6)[0])
    check_grads(lambda x: cg.forward_kinematics(robot, x), (q,), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)


def test_fk_float32_jit(robot32):
    q = jnp.asarray(np.asarray(robot32.q_nominal), jnp.float32)
    out = jax.jit(lambda x: cg.forward_kinematics(robot32, x))(q)
    assert out.dtype == jnp.float32


def test_mjcf_names_limits_masses(robot):
    xml = cg.to_mjcf(robot)
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.njnt == 24 and m.nsite == 6
    for i, n in enumerate(joint_names()):
        j = m.joint(n)
        leg, k = divmod(i, 4)
        np.testing.assert_allclose(m.jnt_range[j.id], [float(robot.q_min[leg, k]), float(robot.q_max[leg, k])], atol=1e-15)
        assert m.jnt_limited[j.id]
    for n in site_names():
        m.site(n)
    body = m.body("body")
    assert m.body_mass[body.id] == pytest.approx(float(robot.body_mass))
    np.testing.assert_allclose(sorted(m.body_inertia[body.id]), sorted(np.asarray(robot.body_inertia)), rtol=1e-12)
    link = m.body("leg3_link2")
    assert m.body_mass[link.id] == pytest.approx(float(robot.link_mass[2, 1]))
    np.testing.assert_allclose(sorted(m.body_inertia[link.id]), sorted(np.asarray(robot.link_inertia[2, 1])), rtol=1e-12)
    np.testing.assert_allclose(m.body_pos[body.id], 0.0)
