"""The batch-minor pipeline: its IK stages against each other, its trajectory against the posture
module's eq 13 / 16, its loads against the per-sample call, float32 against float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crabgait_jax import ik as ik_mod
from crabgait_jax.gaits import get_schedule


def _random_flat(n, seed):
    from crabgait_jax.engine.params import PARAMS

    rng = np.random.default_rng(seed)
    flat = {k: np.full(n, s.default) for k, s in PARAMS.items()}
    flat.update(stride=rng.uniform(0.0, 0.8, n), period=rng.uniform(0.5, 3, n),
                body_height=rng.uniform(0.4, 0.9, n), current_speed=rng.uniform(0, 1.5, n),
                current_direction=rng.uniform(-3, 3, n), roll=rng.uniform(-0.2, 0.2, n),
                pitch=rng.uniform(-0.2, 0.2, n), yaw=rng.uniform(-0.3, 0.3, n),
                heave=rng.uniform(-0.1, 0.1, n), turn=rng.uniform(-0.3, 0.3, n),
                stride_direction=rng.uniform(-3, 3, n), centre_x=rng.uniform(-0.2, 0.2, n))
    return flat


@pytest.mark.slow
@pytest.mark.heavy
@pytest.mark.parametrize("gait", ["3c"])  # continuous; discontinuous gaits: the trajectory tests
def test_pipeline_numerical_ik_equals_closed_form(robot, gait):
    """The pipeline with the numerical IK (Levenberg-Marquardt warm-started along each cycle)
    gives the closed form's metrics wherever both reach every sample: float64 to 1e-12 (measured
    ≈ 5e-15; the sliding friction to 1e-6), on postures, turns and currents of any direction; the per-set call is the batch's
    set for set; the closed form reaches more sets (its limit search), and some sets are
    infeasible."""
    from crabgait_jax.engine.params import to_model
    from crabgait_jax.engine.pipeline import cycle_metrics, cycle_metrics_batch

    s = get_schedule(gait)
    gp, cur = to_model(_random_flat(48, 3), jnp.float64)
    a = jax.jit(lambda p, c: cycle_metrics_batch(robot, s, p, c, 4))(gp, cur)
    b = jax.jit(lambda p, c: cycle_metrics_batch(robot, s, p, c, 4, ik="numerical"))(gp, cur)
    # a second trace of the numerical stage in this process (a batch of one): its compiled solver
    # must not carry the first trace's values (an escaped tracer once did)
    one = cycle_metrics(robot, s, jax.tree.map(lambda v: v[5], gp), jax.tree.map(lambda v: v[5], cur), 4,
                        ik="numerical")
    assert set(a) == set(b) == set(one)
    both = np.asarray(a["reachable"]) & np.asarray(b["reachable"])
    assert 10 <= both.sum() < np.asarray(a["reachable"]).sum() < 48
    for k in a:
        assert b[k].shape == (48,), k
        # the sliding friction stops per sample on its own gain (1e-12 a step): inputs 1e-15
        # apart can cost or save it a step, which where it converges slowly (the slip centre
        # near a foot) moves it by up to 1e-7 relative (measured 5e-8)
        tol = 1e-6 if k.startswith("mu_required") else 1e-12
        x, y = np.asarray(b[k], float)[both], np.asarray(a[k], float)[both]
        if k.startswith("torque_ratio"):  # beyond the limits, legs near a singular pose, whose
            # stiffness (J K_q⁻¹ Jᵀ)⁻¹ amplifies the two solvers' 1e-15: 1e-5 there
            far = y > 1.0
            np.testing.assert_allclose(x[far], y[far], rtol=1e-5, err_msg=k)
            x, y, tol = x[~far], y[~far], 1e-10
        np.testing.assert_allclose(x, y, rtol=tol, atol=1e-12, err_msg=k)
        tol = 1e-5 if k.startswith("torque_ratio") else tol
        np.testing.assert_allclose(np.asarray(one[k], float), np.asarray(b[k][5], float), rtol=tol,
                                   atol=1e-12, err_msg=k)
    feas = np.asarray(a["feasible"])
    assert 0 < feas.sum() < feas.size


def test_loads_soa_equals_per_sample_loads(robot):
    """loads_soa (the batch kernel's) and net_load (the per-sample core) are one model."""
    from crabgait_jax.kinematics import joint_thetas, leg_chain_soa
    from crabgait_jax.loads import body_frame, current, loads_soa, net_load

    rng = np.random.default_rng(5)
    q = jnp.asarray(ik_mod.sample_workspace_q(robot, 32, 2))
    pose = jnp.asarray(np.c_[rng.uniform(-1, 1, (32, 2)), rng.uniform(0.4, 0.9, 32),
                             rng.uniform(-0.4, 0.4, (32, 3))])
    cur = current(rng.uniform(0, 1.5, 32), rng.uniform(-3, 3, 32))
    ref_l = net_load(robot, q, pose, cur)
    off = joint_thetas(robot, jnp.zeros((6, 4)))
    th = jnp.moveaxis(q, 0, -1) + off[:, :, None]  # (6, 4, 32)
    origins, coms = leg_chain_soa(robot, [th[:, k] for k in range(4)])
    R, p = body_frame(pose)
    got = loads_soa(robot, origins, coms, [[R[:, i, j] for j in range(3)] for i in range(3)],
                    [p[:, i] for i in range(3)], cur.speed, cur.direction)
    for name, v in zip(got._fields, got):
        v = np.stack([np.stack(row, -1) for row in v], -2) if name == "tensor" else np.stack(v, -1)
        np.testing.assert_allclose(v, np.asarray(getattr(ref_l, name)), rtol=1e-12,
                                   atol=1e-9, err_msg=name)


@pytest.mark.parametrize("gait", ["4c", "3d"])
def test_cycle_kinematics_body_and_feet(robot, gait):
    """The trajectory against eq 13 and 16 as :mod:`crabgait_jax.gait.posture` writes them (its
    own rotation products), from a walking pose and given feet: the feet in B are the feet in G
    seen from the body, the body pose is the walking pose (eq 6, n = 1, from the cycle tables'
    body progress) composed with the posture; the feet in contact do not move in G; the cycle
    ends one stride on (float64, 1e-12). The per-set form is the batch's set for set."""
    from crabgait_jax.engine.params import to_model
    from crabgait_jax.gait.posture import body_pose_vector, feet_in_body
    from crabgait_jax.trajectory import cycle_kinematics, cycle_kinematics_soa, cycle_tables

    s = get_schedule(gait)
    gp, _ = to_model(_random_flat(16, 7), jnp.float64)
    rng = np.random.default_rng(8)
    wxy, wyaw = jnp.asarray(rng.uniform(-1, 1, (16, 2))), jnp.asarray(rng.uniform(-3, 3, 16))
    feet0 = jnp.asarray(rng.uniform(-1, 1, (16, 6, 3)))
    soa = cycle_kinematics_soa(robot, s, gp, 4, wxy, wyaw, feet0, jnp.arange(16) % 2 == 0)
    tol = dict(rtol=1e-12, atol=1e-12)
    fg, fb = (np.moveaxis(np.stack([np.asarray(c) for c in soa[k]], -1), 0, 2)
              for k in ("feet_ground", "feet_body"))  # (B, K, 6, 3)
    beta = cycle_tables(s, 4).beta[None, :]
    c, sn = np.cos(np.asarray(wyaw))[:, None], np.sin(np.asarray(wyaw))[:, None]
    bx, by = beta * np.asarray(gp.stride[:, 0, None]), beta * np.asarray(gp.stride[:, 1, None])
    walk = np.stack([np.asarray(wxy[:, 0, None]) + c * bx - sn * by,
                     np.asarray(wxy[:, 1, None]) + sn * bx + c * by], -1)  # (B, K, 2)
    yaw = np.asarray(wyaw)[:, None] + beta * np.asarray(gp.turn)[:, None]
    K = beta.shape[1]
    per_k = lambda v: jnp.broadcast_to(v[:, None], (16, K) + v.shape[1:])  # noqa: E731
    args = (walk, yaw, per_k(gp.body_height), per_k(gp.posture), per_k(gp.centre))
    np.testing.assert_allclose(fb, feet_in_body(jnp.asarray(fg), *args), **tol)
    pose = np.asarray(body_pose_vector(*args))
    np.testing.assert_allclose(np.stack(soa["p"], -1), pose[..., :3], **tol)
    contact = cycle_tables(s, 4).contact  # (K, 6)
    stays = contact[1:] & contact[:-1]  # (K − 1, 6): on the ground at samples k and k + 1
    assert stays.any()
    step = (fg[:, 1:] - fg[:, :-1])[:, stays]  # (B, n, 3)
    np.testing.assert_allclose(step, 0.0, atol=1e-12)
    np.testing.assert_allclose(fg[:, contact, 2], 0.0, atol=1e-12)
    steady = np.asarray(jnp.arange(16) % 2 == 0)
    np.testing.assert_allclose(fg[~steady, 0, :, :2][:, contact[0]], np.asarray(feet0)[~steady][:, contact[0], :2], **tol)
    one = cycle_kinematics(robot, s, jax.tree.map(lambda v: v[3], gp), 4, wxy[3], wyaw[3], feet0[3], False)
    np.testing.assert_allclose(np.asarray(one["feet_body"]), fb[3], **tol)
    np.testing.assert_allclose(np.asarray(one["body_pose"]), pose[3], **tol)
    np.testing.assert_allclose(np.asarray(one["feet"]), np.asarray(soa["feet"][3]), **tol)
    end = np.asarray(one["walk_xy"]) - np.asarray(wxy[3])
    np.testing.assert_allclose(np.hypot(*end), np.hypot(*np.asarray(gp.stride[3])), **tol)


@pytest.mark.slow
def test_float32_kernel_agrees_with_float64(robot, robot32):
    """A float32 sweep gives the float64 verdicts: on a varied random sample (postures, turns,
    currents, crouched bodies where the complete IK's limit search runs) the margins agree to
    2e-6 m (measured: ≈ 3e-7 m), the contact verdict's friction ratio to 1e-3 relative
    (measured 9e-5) and its torque ratio to 1e-3 wherever the stiffness forces hold the load, and
    reachability, limits and feasibility are the same set for set, except where
    float64 puts a margin within 1e-5 m of its threshold or a ratio within 1e-3 of its limit."""
    from crabgait_jax.engine.params import to_model
    from crabgait_jax.engine.pipeline import cycle_metrics_batch

    s = get_schedule("4c")
    flat = _random_flat(256, 11)
    flat["body_height"] = np.random.default_rng(12).uniform(0.35, 0.9, 256)  # crouched too
    out = {}
    for name, rb, dt in (("f64", robot, jnp.float64), ("f32", robot32, jnp.float32)):
        gp, cur = to_model({k: np.asarray(v, dt) for k, v in flat.items()}, dt)
        out[name] = jax.jit(lambda p, c, rb=rb: cycle_metrics_batch(rb, s, p, c, 4))(gp, cur)
    a, b = out["f64"], out["f32"]
    both = np.asarray(a["reachable"]) & np.asarray(b["reachable"])
    assert both.mean() > 0.5  # the comparison is not vacuous
    worst = 0.0
    for k in ("ssm_min", "ssm_fluid_min", "nesm_min", "nesm_fluid_min", "longitudinal_min"):
        d = np.abs(np.asarray(a[k], np.float64) - np.asarray(b[k], np.float64))[both]
        worst = max(worst, float(d.max()))
    assert worst < 2e-6, worst
    # the contact verdict's ratios (an unrolled Cholesky solve of the body's stiffness per
    # sample): to 1e-3 relative wherever both hold the load, inf at the same sets
    mu_a, mu_b = (np.asarray(m["mu_required_max"], np.float64)[both] for m in (a, b))
    np.testing.assert_array_equal(np.isinf(mu_a), np.isinf(mu_b))
    fin = np.isfinite(mu_a)
    assert fin.mean() > 0.5
    np.testing.assert_allclose(mu_b[fin], mu_a[fin], rtol=1e-3)
    # torques: 1e-3 wherever the stiffness forces hold the load (measured 1.3e-6); where they
    # cannot (friction inf: infeasible whatever the torques; a foot is unloaded at a threshold
    # float32 crosses at other samples) 1e-1 (measured up to 4.5e-2)
    ta, tb = np.asarray(a["torque_ratio_max"])[both], np.asarray(b["torque_ratio_max"], np.float64)[both]
    assert fin.sum() > 100 and (~fin).sum() > 5
    for sel, tol in ((fin, 1e-3), (~fin, 1e-1)):
        np.testing.assert_allclose(tb[sel], ta[sel], rtol=tol)
    near = np.zeros(256, bool)
    for k in ("ssm_min", "ssm_fluid_min"):
        near |= np.abs(np.asarray(a[k])) < 1e-5
    near |= np.abs(np.asarray(a["mu_required_max"]) / float(robot.friction) - 1) < 1e-3
    near |= np.abs(np.asarray(a["torque_ratio_max"]) - 1) < 1e-3
    for k in ("reachable", "within_limits", "feasible"):
        diff = np.asarray(a[k]) != np.asarray(b[k])
        assert not np.any(diff & ~near), (k, np.nonzero(diff & ~near))


@pytest.mark.heavy
@pytest.mark.slow
def test_shared_program_equals_per_gait_program(robot):
    """One program for every gait (the schedule as data, every cycle padded cyclically to the
    longest, margins on six feet with contact masks) gives the per-gait programs' metrics: float64
    to 1e-13 (within 1e-15 under XLA's default CPU fusion emitters; up to 1.4e-14 on
    force_angle_min under the legacy emitters the suite compiles with, which order a few float
    operations differently in the two programs; the soft companions, sums over the cycle's own
    samples, to 1e-11: 1.3e-13 measured there),
    verdicts identical; gaits padded by a whole number of cycles (3c) and by a part of one (4c: 12 samples
    into 32; unpadded tables are the optimiser's, tested there)."""
    from crabgait_jax.engine.params import to_model
    from crabgait_jax.engine.pipeline import cycle_metrics_batch
    from crabgait_jax.trajectory import schedule_tables

    n, K = 4, 32
    gp, cur = to_model(_random_flat(48, 7), jnp.float64)
    shared = jax.jit(lambda t, p, c: cycle_metrics_batch(robot, t, p, c, n))
    for gait in ("3c", "4c"):
        s = get_schedule(gait)
        a = jax.jit(lambda p, c, s=s: cycle_metrics_batch(robot, s, p, c, n))(gp, cur)
        b = shared(schedule_tables(s, n, K), gp, cur)
        assert set(b) == set(a)
        for k in b:
            if b[k].dtype == bool:
                np.testing.assert_array_equal(b[k], a[k], err_msg=f"{gait} {k}")
            else:  # the soft companions sum over samples: the padding is masked out of them
                tol = 1e-11 if k.endswith("_soft") else 1e-13
                if k.startswith(("torque_ratio", "mu_required")):  # the stiffness of a leg near
                    tol = 1e-5  # a singular pose amplifies the programs' rounding (measured 1.2e-6)
                np.testing.assert_allclose(np.asarray(b[k]), np.asarray(a[k]), rtol=tol, atol=tol,
                                           err_msg=f"{gait} {k}")
        feas = np.asarray(b["feasible"])
        assert 0 < feas.sum() < feas.size, gait


def test_schedule_tables_padding():
    """Padded tables repeat the cycle (sample k holds sample k mod k_gait) and refuse fewer samples
    than the cycle has."""
    from crabgait_jax.trajectory import cycle_tables, schedule_tables

    s = get_schedule("4c")
    t = schedule_tables(s, 4, 32)
    ref = cycle_tables(s, 4)
    assert t.beta.shape == (32,) and int(t.last) == 11 and float(t.num_phases) == 3.0
    np.testing.assert_array_equal(t.contact[12:24], ref.contact)
    np.testing.assert_array_equal(t.valid, np.arange(32) < 12)
    with pytest.raises(ValueError, match="num_samples = 8"):
        schedule_tables(s, 4, 8)


@pytest.mark.parametrize("k_gait,pad,seed", [(1, 0, 0), (1, 5, 1), (5, 0, 2), (7, 3, 3), (12, 20, 4),
                                             (16, 16, 5)])
def test_padded_periodic_rate_is_the_cycles_own(k_gait, pad, seed):
    """On a cycle padded with copies of its samples the periodic rate wraps at the cycle's end
    (not the padded one) and is 0 on the padding: the cycle's own values, bit for bit."""
    from crabgait_jax.trajectory import ScheduleTables, padded_periodic_rate, periodic_rate

    rng = np.random.default_rng(seed)
    q = rng.uniform(-3, 3, (6, 2, k_gait))
    K = k_gait + pad
    qp = q[..., np.arange(K) % k_gait]
    tabs = ScheduleTables(*([None] * 5), valid=np.arange(K) < k_gait, last=np.int32(k_gait - 1),
                          num_phases=None)
    got = np.asarray(padded_periodic_rate(jnp.asarray(qp), 0.1, tabs))
    np.testing.assert_array_equal(got[..., :k_gait], np.asarray(periodic_rate(jnp.asarray(q), 0.1, -1)))
    assert np.all(got[..., k_gait:] == 0)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 50), st.integers(1, 40), st.integers(1, 60))
def test_pad_index_repeats_the_last_item(start, size, n):
    """A padded call's indices: ``start …`` up to the last item, then copies of the last."""
    from crabgait_jax.model.batching import pad_index

    start = min(start, n - 1)
    idx = pad_index(start, size, n)
    assert idx.shape == (size,) and idx.min() >= 0 and idx.max() <= n - 1
    real = min(size, n - start)
    np.testing.assert_array_equal(idx[:real], np.arange(start, start + real))
    assert np.all(idx[real:] == n - 1)


def test_contact_verdict_and_the_margins_alone(robot):
    """``feasible`` under ``verdict="contact"`` (the default) is reachable, within the joint
    limits, both margins positive and the contact checks: the servo targets within 5° of the plan
    (in place of the paper's joint speed limit), the friction the stiffness-weighted forces need
    within ``[contact].friction``, the torques within ``[servo].torque_limits``;
    ``verdict="margins"`` is the paper's (the planned joint speeds within their limits), every
    other metric the same. The sample is varied enough that each check decides some sets."""
    from crabgait_jax.engine.params import to_model
    from crabgait_jax.engine.pipeline import cycle_metrics_batch

    s = get_schedule("3c")
    flat = _random_flat(32, 5)
    gp, cur = to_model(flat, jnp.float64)
    run = lambda v: jax.jit(lambda p, c: cycle_metrics_batch(robot, s, p, c, 2, verdict=v))(gp, cur)  # noqa: E731
    a, b = run("contact"), run("margins")
    base = (np.asarray(a["reachable"]) & np.asarray(a["within_limits"])
            & (np.asarray(a["ssm_min"]) > 0) & (np.asarray(a["ssm_fluid_min"]) > 0))
    fast = np.asarray(a["joint_speed_ratio"]) <= 1
    follows = np.asarray(a["joint_lag_max"]) <= np.radians(5.0)
    holds = np.asarray(a["mu_required_max"]) <= float(robot.friction)
    strong = np.asarray(a["torque_ratio_max"]) <= 1.0
    np.testing.assert_array_equal(np.asarray(b["feasible"]), base & fast)
    np.testing.assert_array_equal(np.asarray(a["feasible"]), base & follows & holds & strong)
    assert (base & ~holds).any() and (base & holds).any()
    # the lag and the planned speeds decide differently (at 2 samples a phase the plan linear
    # between them moves in steps that lag where its central-difference speed does not)
    assert (base & ~follows).any() and (base & follows).any() and (base & (fast != follows)).any()
    for k in a:
        if k != "feasible":
            np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)
    with pytest.raises(ValueError, match="verdict = 'tipping'"):
        cycle_metrics_batch(robot, s, gp, cur, 2, verdict="tipping")


def test_the_contact_verdict_takes_the_flow_past_the_walking_body(robot):
    """The contact verdict's loads take the drag on the water's velocity relative to the walking
    body, the margins the robot at rest in the current. 3c at 0.6 m strides, 1.0 m/s head-on,
    float64, 4 samples per phase: the kernel's body velocity along the cycle is the central
    difference of its positions (hand-derived from the body progress β(u) = β₀ + f (1 − cos πu) / 2
    of each phase, one cycle back and on at the cycle's ends: its mean is the stride over the
    cycle's time, and inside a phase it is within h² max|β‴| / 6 of the derivative); the
    per-sample path (``sample_margins`` given that velocity) gives
    the kernel's friction and torque maxima (1e-9); walking into the current needs more friction
    than standing in it (its drag grows with the relative flow), walking with it less; and the
    margins are those of the robot at rest."""
    from crabgait_jax.engine.pipeline import cycle_metrics, motion_direction, sample_margins
    from crabgait_jax.gait.trajectory import cycle_kinematics, cycle_tables
    from crabgait_jax.loads import current
    from crabgait_jax.trajectory import gait_params, gait_trajectory

    s, n = get_schedule("3c"), 4
    gp = gait_params(stride=(0.6, 0.0), period=2.0)
    T = float(gp.period)
    v = np.asarray(cycle_kinematics(robot, s, gp, n)["body_velocity"])
    tabs = cycle_tables(s, n)
    frac = np.asarray(s.body_fraction)[tabs.phase]
    start = np.concatenate([[0.0], np.cumsum(s.body_fraction)[:-1]])[tabs.phase]
    beta = start + frac * (1 - np.cos(np.pi * tabs.u)) / 2
    ahead, back = np.r_[beta[1:], beta[0] + 1], np.r_[beta[-1] - 1, beta[:-1]]
    h = T / n
    np.testing.assert_allclose(v[:, 0], 0.6 * (ahead - back) / (2 * h), atol=1e-12)
    np.testing.assert_allclose(v[:, 1], 0.0, atol=1e-12)
    assert v[:, 0].mean() == pytest.approx(0.6 / (s.num_phases * T), rel=1e-9)
    inside = tabs.u > 0  # the derivative d(β · stride)/dt, and the difference's error bound
    exact = 0.6 * frac * 0.5 * np.pi * np.sin(np.pi * tabs.u) / T
    bound = h ** 2 / 6 * 0.6 * frac * 0.5 * (np.pi / T) ** 3
    assert np.all(np.abs(v[inside, 0] - exact[inside]) <= bound[inside])

    @jax.jit
    def per_sample(gp, cur, walking):
        tr = gait_trajectory(robot, s, gp, n)
        K = tr.t.shape[0]
        c = jax.tree.map(lambda x: jnp.broadcast_to(x, (K,)), cur)
        d = motion_direction(gp, tr.body_pose[:, 5])
        vel = cycle_kinematics(robot, s, gp, n)["body_velocity"] * walking
        return sample_margins(robot, tr.q, tr.body_pose, tr.feet_ground, tr.contact, c, d, True, body_velocity=vel)

    head_on, behind = current(1.0, np.pi), current(1.0, 0.0)
    k = cycle_metrics(robot, s, gp, head_on, n)
    walk, rest = per_sample(gp, head_on, 1.0), per_sample(gp, head_on, 0.0)
    assert float(k["mu_required_max"]) == pytest.approx(float(np.max(walk["mu_required"])), rel=1e-9)
    assert float(k["torque_ratio_max"]) == pytest.approx(float(np.max(walk["torque_ratio"])), rel=1e-9)
    assert float(k["ssm_fluid_min"]) == pytest.approx(float(np.min(rest["ssm_fluid"])), abs=1e-12)
    assert np.all(walk["mu_required"] >= rest["mu_required"] - 1e-12)
    assert float(np.max(walk["mu_required"])) > float(np.max(rest["mu_required"])) + 0.05
    assert np.all(np.asarray(walk["ssm_fluid"]) == np.asarray(rest["ssm_fluid"]))
    with_it, still = per_sample(gp, behind, 1.0), per_sample(gp, behind, 0.0)
    assert float(np.max(with_it["mu_required"])) < float(np.max(still["mu_required"]))
