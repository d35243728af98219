"""Physics replay: the dynamic model against the kinematic one and MuJoCo's own kinematics, the
per-body water loads against the static load model, physics checks (the feet carry the
submerged weight, a nominal walk stands, a strong side current upsets it), MJX against MuJoCo C,
and the replay / validate CLIs."""

import dataclasses
import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from crabgait_jax.cli import main
from crabgait_jax.model.dynamics import Dynamics, load_dynamics
from crabgait_jax.model.hydro import body_wrenches
from crabgait_jax.kinematics import foot_positions, leg_points
from crabgait_jax.loads import current, net_load
from crabgait_jax.model.mjcf import joint_names
from crabgait_jax.replay import ReplayModel, plan_from_run, replay
from crabgait_jax.engine.run import Segment, save_run_npz, simulate_run
from crabgait_jax.model.spatial import rpy_matrix
from crabgait_jax.trajectory import gait_params

from helpers import tiny_sweep


@pytest.fixture(scope="module")
def model(robot):
    return ReplayModel(robot, load_dynamics("cr200"))


@pytest.fixture(scope="module")
def walk_3c(robot):
    """Two cycles of the nominal 3c walk (0.3 m per cycle, T = 2 s, 0.6 m body height)."""
    gp = gait_params(stride=[0.3, 0.0], period=2.0, lift=0.2, body_height=0.6)
    return simulate_run(robot, [Segment("walk", gp, "3c", "straight", 2)], 8)


def _submerged_weight(robot):
    return float((robot.total_mass - robot.water_density * robot.total_volume) * robot.gravity)


# -- the model --------------------------------------------------------------------------------

def test_dynamic_mjcf_carries_limits_masses_and_servos(robot, model):
    m, dyn = model.mj, model.dyn
    assert m.nq == 7 + 24 and m.nu == 24 and m.nsensordata == 6
    for i, name in enumerate(joint_names()):
        j = m.joint(name)
        leg, k = divmod(i, 4)
        assert np.allclose(j.range, [robot.q_min[leg, k], robot.q_max[leg, k]])
        assert m.dof_armature[j.dofadr[0]] == dyn.armature[k]
        a = m.actuator(name)
        assert a.gainprm[0] == dyn.kp[k] and np.allclose(a.ctrlrange, j.range)
        assert m.actuator_forcelimited[a.id] and np.allclose(a.forcerange, [-dyn.torque_limits[k], dyn.torque_limits[k]])
    assert math.isclose(float(np.sum(m.body_mass)), float(robot.total_mass), rel_tol=1e-9)
    assert m.geom("foot1").friction[0] == dyn.friction
    assert m.opt.timestep == dyn.timestep and m.opt.density == 0.0


def test_mujoco_kinematics_places_feet_and_link_coms_where_the_model_does(robot, model):
    """MuJoCo's C kinematics is the oracle: foot tips and link COMs (where the water loads are
    applied) at a random pose equal the package's FK; the foot spheres' lowest points are the tips."""
    rng = np.random.default_rng(3)
    m = model.mj
    d = mujoco.MjData(m)
    for _ in range(3):
        q = rng.uniform(np.asarray(robot.q_min), np.asarray(robot.q_max))
        pose = np.r_[rng.normal(0, 0.3, 3), rng.normal(0, 0.3, 3)]
        d.qpos[:] = model.initial_qpos(type("P", (), {"body_pose": pose[None], "q": q[None]})())
        mujoco.mj_kinematics(m, d)
        R = np.asarray(rpy_matrix(*[jnp.asarray(v) for v in pose[3:]]))
        feet = np.asarray(foot_positions(robot, jnp.asarray(q))) @ R.T + pose[:3]
        sites = np.stack([d.site(f"foot_{i}").xpos for i in range(1, 7)])
        assert np.abs(sites - feet).max() < 1e-9
        _, coms = leg_points(robot, jnp.asarray(q))
        coms_g = np.asarray(coms).reshape(24, 3) @ R.T + pose[:3]
        assert np.abs(d.xipos[model.body_ids[1:]] - coms_g).max() < 1e-9
    # the nominal stance: foot link vertical, sphere bottom = tip
    d.qpos[:] = np.r_[0, 0, 0.6, 1, 0, 0, 0, np.asarray(robot.q_nominal).ravel()]
    mujoco.mj_kinematics(m, d)
    r = model.dyn.foot_radius
    for i in range(1, 7):
        assert abs(d.geom(f"foot{i}").xpos[2] - r - d.site(f"foot_{i}").xpos[2]) < 1e-9


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
       st.floats(0.0, 2.5), st.floats(-math.pi, math.pi), st.integers(0, 2**31 - 1))
def test_wrenches_at_rest_sum_to_the_static_load(robot, rpy, speed, direction, seed):
    """With the robot at rest the per-body buoyancy and drag, plus gravity, have the force and
    moment of :func:`net_load` (the static model), at any attitude, joint angles and current."""
    rng = np.random.default_rng(seed)
    q = jnp.asarray(rng.uniform(np.asarray(robot.q_min), np.asarray(robot.q_max)))
    pose = jnp.asarray([*rng.normal(0, 0.5, 2), 0.3 + rng.uniform(0, 0.6), *rpy])
    cur = current(speed, direction)
    R = rpy_matrix(pose[3], pose[4], pose[5])
    w = body_wrenches(robot, R, pose[:3], q, jnp.zeros(3), jnp.zeros(3), jnp.zeros((6, 4)), cur)
    masses = np.r_[float(robot.body_mass), np.asarray(robot.link_mass).ravel()]
    f = np.asarray(w.force) - masses[:, None] * np.array([0, 0, float(robot.gravity)])
    moment = np.cross(np.asarray(w.point), f) + np.asarray(w.torque)
    ref = net_load(robot, q, pose, cur)
    scale = 1.0 + float(jnp.max(jnp.abs(ref.force)))
    assert np.abs(f.sum(0) - np.asarray(ref.force)).max() < 1e-9 * scale
    assert np.abs(moment.sum(0) - np.asarray(ref.moment)).max() < 1e-8 * scale


_wrenches, _net_load = jax.jit(body_wrenches), jax.jit(net_load)  # one compile for every example


def _summed(robot, w):
    """The per-body wrenches ``w`` plus gravity: force and moment about G's origin."""
    masses = np.r_[float(robot.body_mass), np.asarray(robot.link_mass).ravel()]
    f = np.asarray(w.force) - masses[:, None] * np.array([0, 0, float(robot.gravity)])
    return f.sum(0), (np.cross(np.asarray(w.point), f) + np.asarray(w.torque)).sum(0)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-0.4, 0.4), min_size=3, max_size=3), st.floats(0.0, 2.0),
       st.floats(-math.pi, math.pi), st.floats(0.0, 2.0), st.floats(-math.pi, math.pi),
       st.integers(0, 2**31 - 1))
def test_the_walking_load_is_the_replays_on_a_moving_body(robot, rpy, speed, direction, v, heading, seed):
    """``net_load(..., body_velocity)``, the contact verdict's loads, against the replay's model
    of a body moving through the water (per-body drag on the relative velocity, w = 0, q̇ = 0):
    the same force and moment to 1e-9 of the load, under CR200's 1/7 profile and a uniform
    current, at any attitude, joint angles, current and body velocity up to 2 m/s (the fastest
    gaits' peak)."""
    rng = np.random.default_rng(seed)
    q = jnp.asarray(rng.uniform(np.asarray(robot.q_min), np.asarray(robot.q_max)))
    pose = jnp.asarray([*rng.normal(0, 0.5, 2), 0.3 + rng.uniform(0, 0.6), *rpy])
    cur = current(speed, direction)
    R = rpy_matrix(pose[3], pose[4], pose[5])
    vel = np.array([v * math.cos(heading), v * math.sin(heading)])
    for rb in (dataclasses.replace(robot, current_exponent=jnp.zeros(())), robot):
        w = _wrenches(rb, R, pose[:3], q, jnp.asarray([*vel, 0.0]), jnp.zeros(3), jnp.zeros((6, 4)), cur)
        f, m = _summed(rb, w)
        ref = _net_load(rb, q, pose, cur, jnp.asarray(vel))
        scale = 1.0 + float(jnp.max(jnp.abs(ref.force)))
        assert np.abs(f - np.asarray(ref.force)).max() < 1e-9 * scale
        assert np.abs(m - np.asarray(ref.moment)).max() < 2e-9 * scale


def test_drag_is_on_the_velocity_relative_to_the_water(robot):
    """Galilean check (uniform current, no profile): a robot moving at u through still water
    meets the drag of a robot at rest in a current of −u; buoyancy does not depend on motion."""
    flat = dataclasses.replace(robot, current_exponent=jnp.zeros(()))
    q = jnp.asarray(robot.q_nominal)
    R, p = rpy_matrix(0.1, -0.05, 0.3), jnp.asarray([0.0, 0.0, 0.6])
    u = 0.7
    moving = body_wrenches(flat, R, p, q, jnp.asarray([u, 0.0, 0.0]), jnp.zeros(3), jnp.zeros((6, 4)),
                           current(0.0, 0.0))
    still = body_wrenches(flat, R, p, q, jnp.zeros(3), jnp.zeros(3), jnp.zeros((6, 4)),
                          current(u, math.pi))
    np.testing.assert_allclose(moving.force, still.force, atol=1e-9)
    np.testing.assert_allclose(moving.torque, still.torque, atol=1e-9)
    # a swinging joint drags its leg: joint 1 turning gives the leg links a drag against it
    qd = jnp.zeros((6, 4)).at[0, 0].set(1.0)
    swing = body_wrenches(flat, R, p, q, jnp.zeros(3), jnp.zeros(3), qd, current(0.0, 0.0))
    assert float(jnp.abs(swing.force[1:5, :2]).max()) > 1.0
    assert float(jnp.abs(swing.force[5:, :2]).max()) < 1e-9


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-0.6, 0.6), min_size=3, max_size=3), st.floats(0.0, 2.5),
       st.floats(-math.pi, math.pi), st.floats(0.25, 1.2), st.integers(0, 2**31 - 1))
def test_galilean_drag_anywhere_in_the_domain(robot, rpy, u, heading, height, seed):
    """The relative-velocity drag over the whole input domain (joints anywhere within their
    limits, any attitude up to ±0.6 rad, any heading and speed up to 2.5 m/s, body 0.25-1.2 m up):
    moving at u through still water = at rest in a current of −u (uniform profile), and the
    buoyancy is the same."""
    flat = dataclasses.replace(robot, current_exponent=jnp.zeros(()))
    rng = np.random.default_rng(seed)
    q = jnp.asarray(rng.uniform(np.asarray(robot.q_min), np.asarray(robot.q_max)))
    R, p = rpy_matrix(*[jnp.asarray(a) for a in rpy]), jnp.asarray([0.1, -0.2, height])
    vel = jnp.asarray([u * math.cos(heading), u * math.sin(heading), 0.0])
    moving = body_wrenches(flat, R, p, q, vel, jnp.zeros(3), jnp.zeros((6, 4)), current(0.0, 0.0))
    still = body_wrenches(flat, R, p, q, jnp.zeros(3), jnp.zeros(3), jnp.zeros((6, 4)),
                          current(u, heading + math.pi))
    scale = 1.0 + float(jnp.abs(still.force).max())
    np.testing.assert_allclose(moving.force, still.force, atol=1e-9 * scale)
    np.testing.assert_allclose(moving.torque, still.torque, atol=1e-9 * scale)
    np.testing.assert_allclose(moving.point, still.point, atol=0)


# -- physics ------------------------------------------------------------------------------------

def test_feet_carry_the_submerged_weight_and_a_nominal_walk_stands(robot, model, walk_3c):
    rep = replay(model, [plan_from_run(walk_3c.arrays, (0.0, 0.0))], "mujoco")[0]
    w = _submerged_weight(robot)
    assert 1700 < w < 1850  # ≈ 181 kg × g, not 620 kg × g
    carried = np.median(rep["record_contact_force"][rep["record_t"] >= 0].sum(1))
    assert abs(carried - w) < 0.03 * w, (carried, w)
    assert not rep["tipped"]
    assert rep["slip_max"] < 0.02
    assert rep["body_error_max"] < 0.03 and rep["attitude_error_max"] < math.radians(1)
    end, plan_end = rep["body_pose"][-1], walk_3c.arrays["body_pose"][-1]
    assert abs(end[0] - plan_end[0]) < 0.03 and plan_end[0] > 0.55  # it advanced as planned


def test_a_strong_side_current_upsets_the_walk(robot, model, walk_3c):
    """3 m/s across the robot: drag on the hull alone exceeds what friction can hold."""
    R, p = rpy_matrix(0.0, 0.0, 0.0), jnp.asarray([0.0, 0.0, 0.6])
    w = body_wrenches(robot, R, p, jnp.asarray(robot.q_nominal), jnp.zeros(3), jnp.zeros(3),
                      jnp.zeros((6, 4)), current(3.0, math.pi / 2))
    hull_drag = float(jnp.linalg.norm(w.force[0, :2]))
    assert hull_drag > model.dyn.friction * _submerged_weight(robot)
    rep = replay(model, [plan_from_run(walk_3c.arrays, (3.0, math.pi / 2))], "mujoco")[0]
    assert rep["slip_max"] > 0.5 and rep["body_error_max"] > 0.5
    assert rep["body_pose"][-1][1] > 0.5  # carried off towards +y, where the water flows


def test_worlds_in_one_batch_match_worlds_alone(model, walk_3c, robot):
    """A batch of worlds of different runs and currents gives each the result it gets alone."""
    gp = gait_params(stride=[0.2, 0.1], period=1.5, lift=0.15, body_height=0.55)
    other = simulate_run(robot, [Segment("walk", gp, "3c", "straight", 1)], 8)  # shorter
    plans = [plan_from_run(walk_3c.arrays, (0.5, 3.0)), plan_from_run(other.arrays, (0.0, 0.0))]
    both = replay(model, plans, "mujoco")
    for pl, b in zip(plans, both):
        alone = replay(model, [pl], "mujoco")[0]
        assert abs(alone["slip_max"] - b["slip_max"]) < 1e-9
        np.testing.assert_allclose(alone["body_pose"], b["body_pose"], atol=1e-9)


@pytest.mark.slow
@pytest.mark.heavy
def test_mjx_and_mujoco_c_agree(robot, model):
    """The same one-cycle 3c run in a 0.5 m/s current: body path within 1 cm, foot forces close."""
    gp = gait_params(stride=[0.3, 0.0], period=2.0, lift=0.2, body_height=0.6)
    res = simulate_run(robot, [Segment("walk", gp, "3c", "straight", 1)], 4)
    plan = plan_from_run(res.arrays, (0.5, 3.0))
    c = replay(model, [plan], "mujoco", settle_s=0.5)[0]
    x = replay(model, [plan], "mjx", settle_s=0.5)[0]
    d = np.linalg.norm(c["record_body_pose"][:, :3] - x["record_body_pose"][:, :3], axis=-1)
    assert d.max() < 0.01, d.max()
    assert abs(c["slip_max"] - x["slip_max"]) < 0.005
    w = _submerged_weight(robot)
    live = c["record_t"] >= 0
    assert abs(np.median(x["record_contact_force"][live].sum(1)) - w) < 0.03 * w


# -- CLIs -----------------------------------------------------------------------------------------

def test_replay_cli_writes_the_contract(tmp_path, capsys, robot, walk_3c):
    run = tmp_path / "run.npz"
    save_run_npz(run, robot, walk_3c, {"robot": "cr200"})
    assert main(["replay", str(run), "--out", str(tmp_path / "rep"), "--backend", "mujoco"]) == 0
    with np.load(tmp_path / "rep" / "replay.npz") as z:
        K = len(walk_3c.arrays["t"])
        shapes = {"t": (K,), "body_pose": (K, 6), "body_pose_plan": (K, 6), "feet_ground": (K, 6, 3),
                  "contact_force": (K, 6), "tipped": (), "slip_max": (), "body_error_max": (),
                  "attitude_error_max": ()}
        for k, shp in shapes.items():
            assert z[k].shape == shp, k
        assert z["tipped"].dtype == bool and not z["tipped"]
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert s["backend"] == "mujoco" and s["slip_max"] < 0.02
    assert (tmp_path / "rep" / "replay.png").stat().st_size > 10_000
    assert "tipped False" in capsys.readouterr().out


@pytest.mark.parametrize("what, needle", [("sweep", "sweep's results.npz"), ("text", "not a zip"),
                                          ("unreachable", "unreachable run")])
def test_replay_of_anything_but_a_reachable_run(tmp_path, capsys, robot, walk_3c, what, needle):
    path = tmp_path / "x.npz"
    if what == "sweep":
        np.savez(path, feasible=np.ones(3, bool), heatmap=np.zeros(2))
    elif what == "text":
        path.write_text("hello")
    else:
        res = dataclasses.replace(walk_3c, arrays={**walk_3c.arrays})
        res.arrays["reachable"] = res.arrays["reachable"].copy()
        res.arrays["reachable"][3, 2] = False
        save_run_npz(path, robot, res, {"robot": "cr200"})
    assert main(["replay", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_unknown_backend_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["replay", "run.npz", "--out", str(tmp_path), "--backend", "bullet"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bullet" in err[0]


@pytest.mark.heavy
@pytest.mark.slow
def test_validate_cli(tmp_path):
    """A tiny finished sweep: the stratified pick, the static verdict equal to the sweep's own,
    the confusion counts summing to n, the files of the contract; bad folders are one line.
    (The CLI in a fresh process, as users run it: it sets JAX's precision for its process.)"""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(tiny_sweep(stride="start = 0.1\nstop = 0.9\nnum = 4", heights="[0.45]", chunk_size=8))
    out = tmp_path / "val"
    cache = tmp_path / "cache"  # a compile cache of their own: the validation adds no sweep kernel
    env = {**os.environ, "CRABGAIT_CACHE_DIR": str(cache)}
    kernels = []
    for argv in (["sweep", str(cfg), "--out", str(tmp_path / "sw"), "--quiet"],
                 ["validate", str(tmp_path / "sw"), "--sample", "4", "--out", str(out),
                  "--backend", "mujoco", "--quiet", "--batch", "3"]):  # two batches
        p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", *argv], capture_output=True,
                           text=True, env=env)
        assert p.returncode == 0, p.stderr
        kernels.append(sorted(f.name for f in cache.glob("jit_call-*")))
    # the static verdicts re-evaluated by the sweep's own executable, found in the cache
    assert len(kernels[0]) == 1 and kernels[1] == kernels[0], kernels
    v = json.loads((out / "validation.json").read_text())
    assert v["n"] == 4 and sum(v["confusion"].values()) == 4 - v["diverged_not_judged"]
    assert sum(v["outcomes"].values()) == 4 and set(v["contact_models"]) == {"verdict", "stiffness", "optimal"}
    assert set(v["confusion"]) == {"feasible_stable", "feasible_upset", "infeasible_stable",
                                   "infeasible_upset"}
    assert sum(v["per_gait"]["3c"][k] for k in v["confusion"]) == 4
    # the kernel's servo lag (two periodic cycles at the plan's samples) and the replay's (every
    # physics step of the run from standstill) alike: within a fraction of a degree
    assert 0.0 <= v["servo_lag"]["max_abs_difference_rad"] < math.radians(0.5), v["servo_lag"]
    with np.load(out / "validation.npz") as z:
        assert z["slip_max"].shape == (4,) and z["tipped"].shape == (4,)
        np.testing.assert_array_equal(z["static_feasible"], z["stored_feasible"])
        assert z["target_lag_max"].shape == (4,) and z["joint_lag_max"].shape == (4,)
        assert "ssm_fluid_min" in z.files and "nesm_fluid_min" in z.files
    assert (out / "calibration.png").is_file()


def test_validate_refuses_a_folder_that_is_no_sweep(tmp_path, capsys):
    """``crabgait validate`` of a folder without a finished sweep: one line, exit 2."""
    assert main(["validate", str(tmp_path), "--sample", "4", "--out", str(tmp_path / "val")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a sweep folder" in err[0]


@pytest.mark.parametrize("table, key, value, needle", [
    ("servo", "kp", [1.0, 2.0, 3.0], "servo.kp = [1.0, 2.0, 3.0]: expected 4 numbers"),
    ("contact", "friction", -0.2, "contact.friction = -0.2: expected a positive number"),
    ("servo", "timestep", 0.5, "servo.timestep = 0.5: expected at most 0.02"),
    ("contact", "grip", 1.0, "contact.grip = 1.0: unknown key"),
    ("contact", "friction", 0.0, "contact.friction = 0.0: expected a positive number"),
    ("contact", "friction", 2.5, "contact.friction = 2.5: expected at most 2"),
    ("servo", "torque_limits", [600.0, 0.0, 600.0, 300.0], "servo.torque_limits[2] = 0.0: expected a positive number"),
    ("servo", "torque_limits", [600.0, 900.0], "servo.torque_limits = [600.0, 900.0]: expected 4 numbers"),
])
def test_bad_dynamics_tables_are_one_line(table, key, value, needle):
    """The [contact] / [servo] tables are validated with the rest of the robot, field and value
    named; a robot without them gets the defaults, which are the shipped CR200 values."""
    import copy

    from crabgait_jax.io.config import ConfigError, read_toml, resolve_config
    from crabgait_jax.model.dynamics import dynamics_from_dict
    from crabgait_jax.model.robot import robot_from_dict

    raw = read_toml(resolve_config("cr200", "robot"))
    bad = copy.deepcopy(raw)
    bad[table][key] = value
    for load in (robot_from_dict, dynamics_from_dict):
        with pytest.raises(ConfigError) as e:
            load(bad, "bad.toml")
        assert needle in str(e.value) and "\n" not in str(e.value)
    bare = {k: v for k, v in raw.items() if k not in ("contact", "servo")}
    robot_from_dict(bare, "bare.toml")
    assert dynamics_from_dict(bare) == Dynamics() == load_dynamics("cr200")


def test_a_replay_that_is_not_physics_is_no_verdict(robot, model, walk_3c, tmp_path, capsys):
    """The issue's new-user robot — servos of kp 1e8 on rotors of no armature at a 20 ms step,
    each field within its range — cannot be integrated: refused before it runs, in one line
    naming the fields (``crabgait replay`` exits 2); the shipped servos are well inside the bound.
    A replay whose records are not finite, whose feet carry fifty times the weight or whose body
    moves at 20 m/s is ``diverged`` — never stable, never upset — and the outcomes follow their
    thresholds."""
    import dataclasses as dc

    from crabgait_jax.io.config import ConfigError, config_dir
    from crabgait_jax.physics.replay import SERVO_STEP_MAX, _verdicts
    from crabgait_jax.replay import outcome

    assert model.servo_step.max() < SERVO_STEP_MAX
    wild = dc.replace(load_dynamics("cr200"), kp=(1e8,) * 4, timestep=0.02, armature=(0.0,) * 4)
    with pytest.raises(ConfigError, match=r"servo.kp, servo.armature, servo.timestep = 1e\+08, 0, 0.02"):
        ReplayModel(robot, wild)
    text = (config_dir() / "robot" / "cr200.toml").read_text()
    text = text.replace("kp = [40000.0, 60000.0, 40000.0, 8000.0]", "kp = [1e8, 1e8, 1e8, 1e8]")
    text = text.replace("armature = [2.0, 2.0, 2.0, 0.5]", "armature = [0.0, 0.0, 0.0, 0.0]")
    text = text.replace("timestep = 0.002", "timestep = 0.02")
    (tmp_path / "wild.toml").write_text(text)
    save_run_npz(tmp_path / "run.npz", robot, walk_3c, {"robot": "cr200"})
    capsys.readouterr()
    rc = main(["replay", str(tmp_path / "run.npz"), "--robot", str(tmp_path / "wild.toml"), "--backend", "mujoco",
               "--out", str(tmp_path / "rep")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "wild.toml: servo.kp, servo.armature, servo.timestep" in err[0], err
    # records that are not physics
    plan = plan_from_run(walk_3c.arrays)
    n = int(np.ceil((0.5 + plan.duration) / (model.dt * 5))) + 1
    qpos = np.tile(model.initial_qpos(plan), (n, 1))
    touch = np.full((n, 6), 1000.0)
    calm = _verdicts(model, plan, qpos, touch, 0.5, 5, math.radians(30))
    assert not calm["diverged"] and outcome(calm) in ("stable", "lagged", "slipped")
    bad = qpos.copy()
    bad[n // 2:, 0] = np.nan
    assert _verdicts(model, plan, bad, touch, 0.5, 5, math.radians(30))["diverged"]
    heavy = touch.copy()
    heavy[n // 2] = 1e8
    v = _verdicts(model, plan, qpos, heavy, 0.5, 5, math.radians(30))
    assert v["diverged"] and outcome(v) == "diverged"
    # swept away at the water's speed (5 m/s, 10 m and more off the plan) is physics: slipped; a
    # body moving at 25 m/s is not
    for speed, diverged in ((5.0, False), (25.0, True)):
        drift = qpos.copy()
        drift[:, 0] += speed * model.dt * 5 * np.arange(n)
        v = _verdicts(model, plan, drift, touch, 0.5, 5, math.radians(30))
        assert v["diverged"] == diverged and v["body_error_max"] > 10.0, (speed, v["body_error_max"])
        assert outcome(v) == ("diverged" if diverged else "slipped")
    base = {"diverged": False, "tipped": False, "slip_max": 0.0, "body_error_max": 0.0, "attitude_error_max": 0.0}
    assert outcome(base) == "stable" and outcome({**base, "slip_max": 0.06}) == "slipped"
    assert outcome({**base, "body_error_max": 0.3}) == "lagged" and outcome({**base, "tipped": True}) == "tipped"
    assert outcome({**base, "joint_error_max": math.radians(6.0)}) == "lagged"
    assert outcome({**base, "joint_error_max": math.radians(4.0), "target_lag_max": math.radians(6.0)}) == "stable"


# -- terrain ----------------------------------------------------------------------------------

def _surface_by_ray(m, x, y):
    d = mujoco.MjData(m)
    d.qpos[2] = 30.0  # the robot above the rays' start, out of their way
    d.qpos[3] = 1.0
    mujoco.mj_forward(m, d)
    geomid = np.zeros(1, np.int32)
    out = []
    for a, b in zip(np.ravel(x), np.ravel(y)):
        dist = mujoco.mj_ray(m, d, np.array([a, b, 20.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geomid)
        assert geomid[0] == m.geom("floor").id
        out.append(20.0 - dist)
    return np.array(out)


def test_replay_floor_is_the_planned_ground(robot):
    """The replay's floor where the plan's ground is: the plane turned onto a 20° slope rising to
    120° (MuJoCo's own ray casts against the terrain model's heights: 1e-9 m anywhere), and the
    height field of a rough map (0.35 m relief in 0.4 m cells) plus a 5° plane: at the map's
    nodes to 1e-5 m, anywhere within 1 cm (MuJoCo's triangles against the plan's bilinear cells,
    on a grid four times finer than the map's)."""
    from crabgait_jax.model.terrain import HeightMap, height, terrain

    dyn = load_dynamics("cr200")
    plane = terrain(math.radians(20.0), math.radians(120.0), xp=np)
    m = ReplayModel(robot, dyn).world_model(plane)
    x, y = np.random.default_rng(0).uniform(-3, 3, (2, 12))
    np.testing.assert_allclose(_surface_by_ray(m, x, y), height(plane, x, y, np), atol=1e-9)
    H = np.random.default_rng(1).uniform(-0.1, 0.25, (9, 11))
    hm = HeightMap(H, 0.4, (-2.0, -1.6))
    ground = terrain(math.radians(5.0), 0.7, H, 0.4, (-2.0, -1.6), xp=np)
    mm = ReplayModel(robot, dyn, hm).world_model(ground)
    j, i = np.meshgrid(np.arange(1, 8), np.arange(1, 10), indexing="ij")
    xs, ys = -2.0 + 0.4 * i + 1e-7, -1.6 + 0.4 * j + 1e-7
    np.testing.assert_allclose(_surface_by_ray(mm, xs, ys), height(ground, xs, ys, np).ravel(), atol=1e-5)
    xr, yr = np.random.default_rng(2).uniform([-1.9, -1.5], [1.9, 1.5], (200, 2)).T
    np.testing.assert_allclose(_surface_by_ray(mm, xr, yr), height(ground, xr, yr, np), atol=0.01)
    with pytest.raises(ValueError, match="height map"):
        ReplayModel(robot, dyn).world_model(ground)


@pytest.mark.heavy
def test_replays_on_slopes_hold_where_the_friction_does(robot, model):
    """3c across a slope with the body parallel to the ground: at 20° (needs μ = tan 20° = 0.36
    of 0.6) it walks, at 35° (0.70) its feet slide; both are planned on and replayed on the same
    tilted floor."""
    from crabgait_jax.model.terrain import terrain

    plans = []
    for deg in (20.0, 35.0):
        ground = terrain(math.radians(deg), math.pi / 2, xp=np)
        gp = gait_params(stride=[0.3, 0.0], period=2.0, lift=0.2, body_height=0.6)
        res = simulate_run(robot, [Segment("walk", gp, "3c", "straight", 2)], 8, terrain=ground, attitude="follow")
        assert res.arrays["reachable"].all()
        assert np.max(res.arrays["mu_required"]) == pytest.approx(math.tan(math.radians(deg)), rel=1e-4)
        plans.append(plan_from_run(res.arrays, (0.0, 0.0), ground))
    low, steep = replay(model, plans, "mujoco")
    assert low["outcome"] == "stable", low["outcome"]
    assert steep["outcome"] == "slipped", steep["outcome"]
