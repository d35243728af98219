"""Gaits and verdicts on a slope: the friction a slope needs (≥ tan θ in still water, at every
sample), the verdict that follows from it, the kernel's plane program on level ground against
the flat program, and the per-sample path (a run's margins) against the batch kernel."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from crabgait_jax.gaits import get_schedule
from crabgait_jax.loads import current

SLOPES = np.radians([0.0, 0.0, 10.0, 10.0, 20.0, 25.0, 25.0, 30.0])
DIRS = np.radians([0.0, 120.0, 0.0, 90.0, 180.0, 45.0, 270.0, 200.0])


@pytest.fixture(scope="module")
def still(robot):
    """CR200 without drag: the walking body meets no flow in still water (the contact verdict
    takes the water's velocity relative to the walking body), so its net load is vertical."""
    zero = jnp.zeros((), robot.body_cd.dtype)
    return dataclasses.replace(robot, body_cd=zero, leg_cd=zero)


@pytest.fixture(scope="module")
def metrics(still):
    """3c at its defaults on each slope, still water and no drag, the body following the ground:
    the plane program (float64, 4 samples per phase) for two frictions, and the flat program."""
    robot = still
    from crabgait_jax.engine.params import PARAMS, terrain_of, to_model
    from crabgait_jax.engine.pipeline import cycle_metrics_batch

    flat = {k: np.full(len(SLOPES), s.default) for k, s in PARAMS.items()}
    flat.update(slope=SLOPES, slope_direction=DIRS)
    gp, cur = to_model(flat, jnp.float64)
    ground = terrain_of(flat, gp.stride, dtype=jnp.float64)
    run = jax.jit(lambda r, gp, cur, t: cycle_metrics_batch(r, get_schedule("3c"), gp, cur, 4, terrain=t,
                                                            attitude="follow"))
    slippery = dataclasses.replace(robot, friction=jnp.asarray(0.3, robot.friction.dtype))
    flat_run = jax.jit(lambda gp, cur: cycle_metrics_batch(robot, get_schedule("3c"), gp, cur, 4))
    return run(robot, gp, cur, ground), run(slippery, gp, cur, ground), flat_run(gp, cur)


def test_slope_needs_tan_theta_and_the_verdict_follows(metrics):
    """In still water without drag the net load is vertical: the feet need μ ≥ tan θ (equal: the stiffness
    forces' normal and the sliding limit's tangential parts carry it); with μ = 0.3 < tan 20° the
    stance feasible on flat ground and on 10° is infeasible at 20° and beyond, and with 0.6 it
    stays feasible to 30° (tan 30° = 0.577) with the body following the ground."""
    m, slippery, _ = metrics
    mu = np.asarray(m["mu_required_max"])
    assert np.all(mu >= np.tan(SLOPES) - 1e-9)
    np.testing.assert_allclose(mu, np.tan(SLOPES), atol=1e-6)
    assert np.all(np.asarray(m["feasible"]))
    np.testing.assert_array_equal(np.asarray(slippery["feasible"]), np.tan(SLOPES) <= 0.3)
    assert not np.asarray(slippery["feasible"])[SLOPES > math.radians(17)].any()


def test_plane_program_on_level_ground_is_the_flat_program(metrics):
    """Slope 0 (any direction) through the plane program gives the flat program's metrics."""
    m, _, f = metrics
    for k in f:
        a, b = np.asarray(m[k], float)[:2], np.asarray(f[k], float)[:2]
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=k)


def test_samples_on_a_slope_need_tan_theta_and_match_the_kernel(still, metrics):
    """Every sample of a planned cycle on a 20° slope rising downhill (the per-sample path: the
    trajectory, the IK and ``sample_margins`` on the ground) needs μ ≥ tan 20°, and the cycle's
    maxima and minima are the batch kernel's for that set."""
    from crabgait_jax.engine.params import PARAMS, terrain_of, to_model
    from crabgait_jax.engine.pipeline import motion_direction, sample_margins
    from crabgait_jax.trajectory import gait_trajectory

    j = 4  # the fixture's set of 20°, rising toward 180°
    flat = {k: np.asarray(s.default) for k, s in PARAMS.items()}
    flat.update(slope=np.asarray(SLOPES[j]), slope_direction=np.asarray(DIRS[j]))
    gp, cur = to_model(flat, jnp.float64)
    ground = terrain_of(flat, gp.stride, dtype=jnp.float64)
    s = get_schedule("3c")
    robot = still

    @jax.jit
    def per_sample(gp, cur, ground):
        tr = gait_trajectory(robot, s, gp, 4, terrain=ground, attitude="follow")
        K = tr.t.shape[0]
        c = jax.tree.map(lambda v: jnp.broadcast_to(v, (K,)), cur)
        d = motion_direction(gp, tr.body_pose[:, 5])
        return tr, sample_margins(robot, tr.q, tr.body_pose, tr.feet_ground, tr.contact, c, d, True, ground)

    tr, m = per_sample(gp, cur, ground)
    feet = np.asarray(tr.feet_ground)
    on = np.asarray(tr.contact)
    h = np.tan(SLOPES[j]) * (feet[..., 0] * np.cos(DIRS[j]) + feet[..., 1] * np.sin(DIRS[j]))
    np.testing.assert_allclose(feet[..., 2][on], h[on], atol=1e-12)  # the standing feet on the ground
    assert np.all(np.asarray(m["mu_required"]) >= math.tan(math.radians(20.0)) - 1e-9)
    assert np.all(np.asarray(m["mu_optimal"]) >= math.tan(math.radians(20.0)) * (1 - 1e-4))
    k = {name: float(np.asarray(v)[j]) for name, v in metrics[0].items()}
    assert k["mu_required_max"] == pytest.approx(float(np.max(m["mu_required"])), rel=1e-9)
    assert k["torque_ratio_max"] == pytest.approx(float(np.max(m["torque_ratio"])), rel=1e-9)
    assert k["ssm_min"] == pytest.approx(float(np.min(m["ssm"])), abs=1e-12)
    assert k["nesm_fluid_min"] == pytest.approx(float(np.min(m["nesm_fluid"])), abs=1e-12)


@pytest.mark.heavy
def test_on_a_height_map_the_verdict_never_reads_below_the_least_friction(robot, tmp_path):
    """On a map of 8 cm bumps (each foot its own normal) the verdict's friction — the sliding limit
    in the feet's plane, widened by the largest tilt of a foot's ground from it — is at every
    sample at least the least friction any distribution needs (``required_friction`` about each
    foot's normal)."""
    from crabgait_jax.engine.run import Segment, simulate_run
    from crabgait_jax.model.terrain import terrain
    from crabgait_jax.trajectory import gait_params

    x, y = np.arange(41) * 0.1 - 2.0, np.arange(31) * 0.1 - 1.5
    X, Y = np.meshgrid(x, y)
    H = 0.08 * np.sin(2.0 * X) * np.cos(1.5 * Y) + 0.05 * X
    ground = terrain(0.0, 0.0, H, 0.1, (-2.0, -1.5), dtype=jnp.float64)
    gp = gait_params(stride=[0.3, 0.0], period=2.0, lift=0.2, body_height=0.6)
    a = simulate_run(robot, [Segment("walk", gp, "3c", "straight", 2)], 8, terrain=ground, attitude="follow").arrays
    fin = np.isfinite(a["mu_optimal"])
    assert fin.mean() > 0.9 and np.max(a["mu_optimal"][fin]) > 0.05
    assert np.all(a["mu_required"][fin] >= a["mu_optimal"][fin] * (1 - 1e-4))
    # the sweep kernel on the same map: its cycle is the run's first (the steady state at G's origin)
    from crabgait_jax.engine.pipeline import cycle_metrics

    m = cycle_metrics(robot, get_schedule("3c"), gp, current(0.0, 0.0), 8, terrain=ground, attitude="follow")
    K = get_schedule("3c").num_phases * 8
    assert float(m["mu_required_max"]) == pytest.approx(float(np.max(a["mu_required"][:K])), rel=1e-6)
    assert float(m["ssm_min"]) == pytest.approx(float(np.min(a["ssm"][:K])), abs=1e-9)
