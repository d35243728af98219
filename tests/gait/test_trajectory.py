"""Trajectories (eq 6-11): cosine profiles, no slip, speeds, rotation, batching, gradients."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from crabgait_jax.gaits import get_schedule, load_gaits
from crabgait_jax.gait.posture import cosine_blend
from crabgait_jax.trajectory import (cycle_tables, gait_params, gait_trajectory, mean_speed,
                                     nominal_footprint)

N = 8  # samples per phase


def _slip(tr):
    fg, c = np.asarray(tr.feet_ground), np.asarray(tr.contact)
    both = c[1:] & c[:-1]
    d = np.abs(fg[1:] - fg[:-1]).max(-1)
    return float(np.max(np.where(both, d, 0.0)))


def test_eq6_profile_values():
    # x, y: n = 1; z of a swinging foot: n = 2 (peak = lift at T/2); body z: n = 0
    assert float(cosine_blend(0.0)) == 0.0
    assert float(cosine_blend(0.5)) == pytest.approx(0.5)
    assert float(cosine_blend(1.0)) == pytest.approx(1.0)
    tabs = cycle_tables(get_schedule("5d"), N)
    leg1 = tabs.lift[:N, 0]  # leg 1 swings in phase 1
    assert leg1[0] == 0.0 and leg1[N // 2] == pytest.approx(1.0)
    assert tabs.sigma[N // 2, 0] == pytest.approx(0.5)


@pytest.mark.parametrize("gait", ["5d", "5c", "4d", "4c", "3d", "3c"])
def test_swing_foot_and_body_follow_eq6(robot, gait):
    s = get_schedule(gait)
    T, lift, stride = 1.5, 0.17, (0.3, 0.1)
    tr = gait_trajectory(robot, s, gait_params(stride=stride, period=T, lift=lift), N)
    fg = np.asarray(tr.feet_ground)
    leg = int(np.argmax(s.swing[0]))  # a leg that swings in phase 1
    k0 = 0  # phase 1 starts at sample 0; leg swings in it
    # z peaks at the lift height at T/2 and is 0 at the ends
    assert fg[k0 + N // 2, leg, 2] == pytest.approx(lift, abs=1e-12)
    assert fg[k0, leg, 2] == pytest.approx(0.0, abs=1e-12)
    # x, y move half way at T/2
    start, end = fg[k0, leg, :2], fg[k0 + N, leg, :2]
    np.testing.assert_allclose(fg[k0 + N // 2, leg, :2], 0.5 * (start + end), atol=1e-12)
    np.testing.assert_allclose(end - start, stride, atol=1e-12)  # every foot moves one stride
    # the body never moves vertically (n = 0) and ends one stride on
    pose = np.asarray(tr.body_pose)
    np.testing.assert_allclose(pose[:, 2], 0.6, atol=1e-12)
    assert np.allclose(np.asarray(tr.t)[[0, N]], [0.0, T])


@pytest.mark.parametrize("gait", ["5d", "5c", "4d", "4c", "3d", "3c"])
@pytest.mark.parametrize("stride", [(0.3, 0.0), (-0.2, 0.0), (0.0, 0.25), (0.2, -0.2)])
def test_no_slip_and_omnidirectional(robot, gait, stride):
    tr = gait_trajectory(robot, get_schedule(gait), gait_params(stride=stride), N)
    assert _slip(tr) < 1e-9
    assert bool(jnp.all(tr.reachable))


def test_feet_centred_on_nominal_stance(robot):
    for gait in ("5d", "3c"):
        tr = gait_trajectory(robot, get_schedule(gait), gait_params(stride=(0.4, 0.0)), N)
        fb = np.asarray(tr.feet_body)
        nom = np.asarray(nominal_footprint(robot))
        mid = 0.5 * (fb[..., 0].max(0) + fb[..., 0].min(0))
        np.testing.assert_allclose(mid, nom[:, 0], atol=1e-9)


def test_speed_ratios(robot):
    p = gait_params(stride=(0.4, 0.0), period=2.0)
    v = {g: float(mean_speed(get_schedule(g), p)) for g in load_gaits()}
    assert v["3c"] == pytest.approx(4 * v["5d"])
    assert v["5d"] == pytest.approx(0.4 / 16)
    # the body really advances one stride per cycle
    for g in ("5d", "3c"):
        tr = gait_trajectory(robot, get_schedule(g), p, N)
        pose = np.asarray(tr.body_pose)
        assert pose[0, 0] == pytest.approx(0.0)
        tabs = cycle_tables(get_schedule(g), N)
        np.testing.assert_allclose(pose[:, 0], 0.4 * tabs.beta, atol=1e-12)


@pytest.mark.parametrize("gait", ["5d", "4c", "3d"])
def test_rotation_turns_requested_angle(robot, gait):
    turn = math.radians(12.0)
    s = get_schedule(gait, "rotation")
    tr = gait_trajectory(robot, s, gait_params(stride=(0.0, 0.0), turn=turn), N)
    assert _slip(tr) < 1e-9
    tabs = cycle_tables(s, N)
    np.testing.assert_allclose(np.asarray(tr.body_pose)[:, 5], turn * tabs.beta, atol=1e-12)
    np.testing.assert_allclose(np.asarray(tr.body_pose)[:, :2], 0.0, atol=1e-12)
    # each foot's landing point is its take-off point rotated by the turn about the body centre
    fg = np.asarray(tr.feet_ground)
    for leg in range(6):
        p = int(s.swing_phase[leg])
        a, b = fg[p * N, leg], fg[(p + 1) * N if (p + 1) * N < fg.shape[0] else -1, leg]
        if (p + 1) * N < fg.shape[0]:
            assert math.hypot(*a[:2]) == pytest.approx(math.hypot(*b[:2]), abs=1e-12)
            ang = math.atan2(b[1], b[0]) - math.atan2(a[1], a[0])
            assert ang == pytest.approx(turn, abs=1e-12)


def test_vmap_equals_loop(robot):
    s = get_schedule("4c")
    strides = jnp.stack([jnp.linspace(0.05, 0.5, 5), jnp.linspace(-0.1, 0.1, 5)], -1)
    heights = jnp.linspace(0.5, 0.7, 5)
    ps = gait_params(stride=strides, turn=jnp.zeros(5), period=jnp.full(5, 2.0), lift=jnp.full(5, 0.2),
                     body_height=heights, posture=jnp.zeros((5, 6)), centre=jnp.zeros((5, 3)))
    batch = jax.vmap(lambda p: gait_trajectory(robot, s, p, N))(ps)
    for i in range(5):
        one = gait_trajectory(robot, s, jax.tree_util.tree_map(lambda x: x[i], ps), N)
        np.testing.assert_allclose(batch.q[i], one.q, atol=1e-12)
        np.testing.assert_allclose(batch.feet_ground[i], one.feet_ground, atol=1e-12)


def test_large_batch_jit_vmap(robot32):
    """jit(vmap(...)) over 4096 parameter sets (float32, 2 samples per phase to keep CI fast)."""
    s = get_schedule("3c")
    B = 4096
    ps = gait_params(stride=jnp.stack([jnp.linspace(0.05, 0.6, B), jnp.zeros(B)], -1),
                     turn=jnp.zeros(B), period=jnp.full(B, 2.0), lift=jnp.full(B, 0.2),
                     body_height=jnp.full(B, 0.6), posture=jnp.zeros((B, 6)), centre=jnp.zeros((B, 3)),
                     dtype=jnp.float32)
    out = jax.jit(jax.vmap(lambda p: gait_trajectory(robot32, s, p, 2)))(ps)
    assert out.q.shape == (B, 4, 6, 4) and out.q.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(out.q)))


def test_grad_through_trajectory(robot):
    s = get_schedule("3c")

    def f(x):
        p = gait_params(stride=jnp.stack([x[0], x[1]]), period=x[2], lift=x[3], body_height=x[4],
                        posture=jnp.stack([x[5], x[6], 0.0 * x[0], 0.0 * x[0], 0.0 * x[0], 0.0 * x[0]]))
        tr = gait_trajectory(robot, s, p, N)
        return jnp.sum(tr.q ** 2) + jnp.sum(tr.feet_body[..., 2])

    x = jnp.array([0.3, 0.05, 1.7, 0.18, 0.62, 0.03, -0.05])
    g = jax.grad(f)(x)
    assert bool(jnp.all(jnp.isfinite(g)))
    check_grads(f, (x,), order=1, modes=("rev",), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_gait_params_converts_every_kind_of_value_as_jnp_asarray(dtype):
    """``gait_params`` converts host values on the host (no device program) and JAX values and
    tracers with ``jnp.asarray``: every field the bits of ``jnp.asarray(value, dtype)``, for
    Python floats and ints, tuples mixing floats and JAX scalars, NumPy arrays of another
    precision, extreme magnitudes, and under ``jit``."""
    rng = np.random.default_rng(3)
    vals = dict(stride=(float(rng.uniform(-2, 2)), jnp.asarray(rng.uniform(-2, 2))),
                turn=int(rng.integers(-3, 3)), period=np.float64(rng.uniform(0.05, 50.0)),
                lift=1e-30, body_height=np.asarray(1e30), posture=rng.uniform(-1, 1, 6),
                centre=[0.0, -0.0, float(rng.uniform(-5, 5))])
    p = gait_params(**vals, dtype=dtype)
    for k, v in vals.items():
        got, want = np.asarray(getattr(p, k)), np.asarray(jnp.asarray(v, dtype))
        assert got.dtype == want.dtype and got.shape == want.shape, k
        np.testing.assert_array_equal(got, want, err_msg=k)
        assert np.array_equal(np.signbit(got), np.signbit(want)), k
    traced = jax.jit(lambda s, t: gait_params(stride=(s, 0.0), period=t, dtype=dtype))(0.25, 1.5)
    np.testing.assert_array_equal(np.asarray(traced.stride), np.asarray(jnp.asarray((0.25, 0.0), dtype)))
    assert np.asarray(traced.period).dtype == np.dtype(dtype)
