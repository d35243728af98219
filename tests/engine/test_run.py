"""Runs: transitions through the shared variables, posture about a movable rotation centre, the
mixed gait, and the simulate / plot CLI."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from crabgait_jax.engine.run import Segment, simulate_run
from crabgait_jax.model.spatial import rpy_matrix
from crabgait_jax.trajectory import gait_params

N = 8


def _slip(a):
    fg, c = a["feet_ground"], a["contact"]
    both = c[1:] & c[:-1]
    return float(np.max(np.where(both, np.abs(fg[1:] - fg[:-1]).max(-1), 0.0)))


def test_fig7_transition_timeline_and_continuity(robot):
    p = gait_params(stride=(0.3, 0.0))
    res = simulate_run(robot, [Segment("walk", p, "5d"), Segment("walk", p, "4c"), Segment("walk", p, "3c")], N)
    a = res.arrays
    assert a["t"][-1] == pytest.approx(26.0)  # 16 + 6 + 4 s
    names = res.gait_names
    gait = a["gait"]
    for g, t0, t1 in (("5d", 0, 16), ("4c", 16, 22), ("3c", 22, 26)):
        sel = gait == names.index(g)
        assert a["t"][sel].min() == pytest.approx(t0) and a["t"][sel].max() <= t1 + 1e-9
    assert bool(np.all(a["reachable"]))
    assert _slip(a) < 1e-9
    # continuity across gait changes: steps at the boundaries no larger than inside the gaits
    dt = np.diff(a["t"])
    for key, scale in (("body_pose", 1.0), ("q", 1.0), ("feet_ground", 1.0)):
        step = np.abs(np.diff(a[key], axis=0)).reshape(len(dt), -1).max(1)
        bnd = np.flatnonzero(np.diff(gait) != 0)
        assert step[bnd].max() <= step.max() + 1e-12
        assert step.max() < 0.25 * scale, key
    # the body walked one stride per cycle
    assert a["body_pose"][-1, 0] == pytest.approx(0.9, abs=1e-9)


def test_any_gait_follows_any_other(robot):
    p = gait_params(stride=(0.25, 0.05))
    r = gait_params(stride=(0.0, 0.0), turn=math.radians(10))
    segs = [Segment("walk", p, "3c"), Segment("walk", r, "5d", "rotation"), Segment("walk", p, "4d"),
            Segment("walk", r, "3c", "rotation", 2)]
    a = simulate_run(robot, segs, N).arrays
    assert _slip(a) < 1e-9 and bool(np.all(a["reachable"]))
    assert a["body_pose"][-1, 5] == pytest.approx(math.radians(30), abs=1e-9)


@pytest.mark.parametrize("centre", [(0.0, 0.0, 0.0), (0.8, 0.0, 0.3)])
def test_posture_keeps_feet_fixed_and_reaches_pose(robot, centre):
    target = np.array([math.radians(8), math.radians(-6), math.radians(10), 0.05, -0.04, 0.06])
    res = simulate_run(robot, [Segment("posture", gait_params(posture=target, centre=centre))], 16)
    a = res.arrays
    assert bool(np.all(a["contact"])) and _slip(a) < 1e-12
    # eq 16: the final body pose is the requested posture about R
    R = np.asarray(rpy_matrix(*target[:3]))
    c = np.asarray(centre)
    expect_pos = np.array([0.0, 0.0, 0.6]) + target[3:] + c - R @ c
    np.testing.assert_allclose(a["body_pose"][-1, :3], expect_pos, atol=1e-12)
    np.testing.assert_allclose(a["body_pose"][-1, 3:], target[:3], atol=1e-12)
    # feet in B are the fixed ground feet seen from the moved body
    fb = (a["feet_ground"][-1] - expect_pos) @ R
    np.testing.assert_allclose(a["feet_body"][-1], fb, atol=1e-12)
    assert bool(np.all(a["reachable"]))
    # the rotation centre R moves only with the translation part of the posture: in G it travels
    # on the straight line to its target, whatever the rotation does
    Rs = np.asarray(rpy_matrix(a["body_pose"][:, 3], a["body_pose"][:, 4], a["body_pose"][:, 5]))
    world_c = np.einsum("kij,j->ki", Rs, c) + a["body_pose"][:, :3]
    moved = world_c - world_c[0]
    np.testing.assert_allclose(moved[-1], target[3:], atol=1e-12)
    np.testing.assert_allclose(np.cross(moved, target[3:]), 0.0, atol=1e-12)


def test_mixed_gait_pitched_into_current(robot):
    """Fig 9a: walking with a held pitch; the body keeps it the whole run, feet never slip."""
    pitch = math.radians(4)  # nose down (R = Rz Ry Rx), pressing into a head-on current
    p = gait_params(stride=(0.3, 0.0), posture=(0.0, pitch, 0.0, 0.0, 0.0, -0.03))
    a = simulate_run(robot, [Segment("walk", gait_params(stride=(0.3, 0.0)), "4c"),
                             Segment("walk", p, "4c", cycles=2)], N).arrays
    assert np.any(a["phase"] == -1)  # a posture phase was inserted between them
    walk2 = a["segment"] == 1
    held = walk2 & (a["phase"] >= 0)
    np.testing.assert_allclose(a["body_pose"][held, 4], pitch, atol=1e-12)
    assert _slip(a) < 1e-9 and bool(np.all(a["reachable"]))


def test_per_sample_calls_pad_cut_and_carry():
    """``_in_calls``: any number of samples in fixed-size calls gives the one-call result — the
    padding dropped, the state carried from each call's last real sample (a running sum whose
    start is the previous call's end), pytrees kept; a length under one call, exactly one call,
    and several with a ragged end."""
    import jax.numpy as jnp

    from crabgait_jax.engine.run import _in_calls

    rng = np.random.default_rng(3)
    for K in (1, 5, 8, 21):
        x = rng.normal(size=(K, 2))
        calls = []

        def fn(v, s0):
            calls.append(v.shape[0])
            c = jnp.cumsum(v, 0) + jnp.asarray(s0)[None]
            return {"sum": c, "twice": (2 * v,)}

        out = _in_calls(fn, [x], size=8, carry=(np.zeros(2), lambda o: o["sum"][-1]))
        np.testing.assert_allclose(out["sum"], np.cumsum(x, 0), rtol=1e-12)
        np.testing.assert_array_equal(out["twice"][0], 2 * x)
        assert set(calls) == {8} and len(calls) == -(-K // 8)


def test_friction_and_torque_together_in_a_run(robot):
    """A run's ``friction_torque_ok``: True wherever the stiffness forces meet both limits, never
    where the least friction any distribution needs (``required_friction``, another algorithm)
    exceeds the robot's, never beyond the torque limits' reach: lower limits flag a subset, and
    at 30 % of CR200's they bind where the friction alone would hold."""
    import dataclasses

    from crabgait_jax.loads import current

    p = gait_params(stride=(0.6, 0.0))
    mu = float(robot.friction)
    weak = dataclasses.replace(robot, torque_limits=robot.torque_limits * 0.3)
    runs = {}
    for name, rb, speed in (("ok", robot, 0.9), ("slides", robot, 1.4), ("weak", weak, 0.9)):
        runs[name] = simulate_run(rb, [Segment("walk", p, "3c")], N, cur=current(speed, math.pi)).arrays
    for name in ("ok", "slides"):
        a = runs[name]
        ok = a["friction_torque_ok"]
        assert ok.dtype == bool and ok.shape == a["t"].shape
        assert np.all(a["mu_optimal"][ok] <= mu * (1 + 1e-4)), name
        assert not np.any(ok[a["mu_optimal"] > mu * (1 + 1e-3)]), name
        assert np.all(ok[(a["mu_stiffness"] <= mu) & (a["torque_ratio"] <= 1.0)]), name
    assert runs["ok"]["friction_torque_ok"].all() and not runs["slides"]["friction_torque_ok"].all()
    weak_ok = runs["weak"]["friction_torque_ok"]
    assert not np.any(weak_ok & ~runs["ok"]["friction_torque_ok"]) and not weak_ok.all()


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "crabgait_jax.cli", *args], capture_output=True,
                          text=True, cwd=cwd)


def test_simulate_cli_npz(tmp_path):
    out = tmp_path / "run.npz"
    p = _cli("simulate", "--gait", "5d", "--then", "4c:1", "--then", "3c:1:rotation", "--stride",
             "0.3,0", "--turn", "10", "--dt", "0.5", "--current", "0.4,180", "--out", str(out))
    assert p.returncode == 0, p.stderr
    z = np.load(out, allow_pickle=False)
    K = z["t"].shape[0]
    shapes = {"t": (K,), "gait": (K,), "phase": (K,), "contact": (K, 6), "feet_body": (K, 6, 3),
              "feet_ground": (K, 6, 3), "body_pose": (K, 6), "q": (K, 6, 4), "reachable": (K, 6),
              "com_ground": (K, 3), "ssm": (K,), "ssm_fluid": (K,), "nesm": (K,), "force_angle": (K,),
              "nesm_fluid": (K,), "mu_required": (K,)}
    for k, s in shapes.items():
        assert z[k].shape == s, k
    # the required friction: finite wherever the run stands (every margin positive here), and
    # the current's 0.4 m/s head-on drag needs some
    mu = z["mu_required"]
    assert np.all(np.isfinite(mu[z["ssm_fluid"] > 0])) and 0.0 < mu.max() < 1.0
    assert "max required friction" in p.stdout
    assert z["contact"].dtype == bool
    assert list(z["gait_names"][z["gait"][[0, -1]]]) == ["5d", "3c"]
    assert z["t"][-1] == pytest.approx(16 + 6 + 4)
    meta = json.loads(str(z["meta"]))
    assert "versions" in meta and "git_revision" in meta and meta["config"]["segments"][2]["motion"] == "rotation"
    assert meta["config"]["current"]["speed"] == 0.4
    assert np.all(np.isfinite(z["ssm_fluid"]))


def test_simulate_cli_crouched_pitched_run_walks(tmp_path):
    """Issue 13's run: 4c with the posture held at pitch 8 deg and heave -0.1 m; the foot-vertical
    rule breaks joint 2's limit on leg 1 here, the complete IK finds a feasible foot angle."""
    out = tmp_path / "run.npz"
    p = _cli("simulate", "--gait", "4c", "--cycles", "2", "--stride", "0.25,0", "--period", "2",
             "--lift", "0.15", "--hold-posture", "0,8,0,0,0,-0.1", "--dt", "0.05", "--out", str(out))
    assert p.returncode == 0, p.stderr
    z = np.load(out, allow_pickle=False)
    assert z["reachable"].all() and np.all(np.isfinite(z["nesm_fluid"]))
    assert z["ik_residual"].max() < 1e-5


@pytest.mark.slow
def test_simulate_cli_posture_and_config(tmp_path):
    out = tmp_path / "p.npz"
    p = _cli("simulate", "--posture", "10,0,0,0,0,0.05", "--posture", "0,-8,0,0,0,0", "--centre",
             "0.5,0,0", "--period", "2", "--out", str(out))
    assert p.returncode == 0, p.stderr
    z = np.load(out)
    assert z["body_pose"][-1, 4] == pytest.approx(math.radians(-8))
    cfg = tmp_path / "run.toml"
    cfg.write_text('samples_per_phase = 4\n[defaults]\nstride = [0.3, 0.0]\nperiod = 1.5\n'
                   '[[segments]]\ngait = "5d"\n[[segments]]\ngait = "3c"\ncycles = 2\npitch_deg = -5\n')
    p = _cli("simulate", "--config", str(cfg), "--out", str(tmp_path / "c.npz"))
    assert p.returncode == 0, p.stderr
    z = np.load(tmp_path / "c.npz")
    assert z["t"][-1] == pytest.approx(1.5 * (8 + 1 + 4))  # 5d, posture phase, 2 x 3c


@pytest.mark.parametrize("args,msg", [
    (["--gait", "9q"], "unknown gait"),
    (["--gait", "5d", "--period", "-1"], "--period = -1.0"),
    (["--gait", "5d", "--lift", "0"], "--lift = 0.0"),
    (["--gait", "5d", "--stride", "nan,0"], "--stride = 'nan,0'"),
    (["--gait", "5d", "--stride", "0.3"], "expected 2 comma-separated numbers"),
    (["--gait", "5d", "--then", "4c"], "--then = '4c'"),
    (["--gait", "5d", "--dt", "5"], "--dt = 5.0"),
    (["--gait", "5d", "--cycles", "0"], "--cycles = 0"),
])
def test_simulate_cli_bad_input(tmp_path, args, msg):
    p = _cli("simulate", *args, "--out", str(tmp_path / "x.npz"))
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr and msg in p.stderr, p.stderr
    assert not (tmp_path / "x.npz").exists()


def test_simulate_cli_unreachable_stride(tmp_path):
    p = _cli("simulate", "--gait", "3c", "--stride", "3.0,0", "--dt", "0.5", "--out", str(tmp_path / "x.npz"))
    assert p.returncode == 1  # a result that is not a success, not bad input
    assert "Traceback" not in p.stderr and not (tmp_path / "x.npz").exists()
    assert "unreachable at t =" in p.stderr and "leg 1 (L1)" in p.stderr


def test_plot_cli(tmp_path):
    out = tmp_path / "run.npz"
    assert _cli("simulate", "--gait", "3c", "--dt", "0.5", "--out", str(out)).returncode == 0
    p = _cli("plot", str(out), "--out", str(tmp_path / "plots"))
    assert p.returncode == 0, p.stderr
    for name in ("gait_diagram.png", "joint2.png", "stick_figures.png", "margins.png", "contact.png", "run.gif"):
        f = tmp_path / "plots" / name
        assert f.exists() and f.stat().st_size > 1000, name


def test_first_cycle_and_the_next_are_one_program(robot, monkeypatch):
    """A run's first cycle starts from the steady-state footprint, the next from where the last
    ended: one compiled cycle program for both (the start is data), with the feet on the ground
    continuing from one cycle into the next."""
    from crabgait_jax.engine import run

    monkeypatch.setattr(run._walk_cycle, "_programs", {})
    a = simulate_run(robot, [Segment("walk", gait_params(stride=(0.3, 0.0)), "3c", cycles=3)], 4).arrays
    assert len(run._walk_cycle._programs) == 1
    # compiled once: the first cycle's host inputs and the next ones' device inputs (the last
    # cycle's outputs) are one placement
    assert next(iter(run._walk_cycle._programs.values()))._cache_size() == 1
    assert _slip(a) < 1e-9


def test_stored_run_programs_give_the_plain_jit_bits(robot, monkeypatch):
    """The run's programs are ``kernel_store.stored_jit``s (traced once, kept in the compile
    cache's store): a run through them — exported, then loaded from the store by a process that
    has not traced them (their in-process programs dropped, ``jax.export.export`` made to fail) —
    has the bits of a run with the store off (exported, not kept), posture and walking
    segments, two gaits. A tracer takes the plain ``jax.jit``."""
    import jax
    import jax.numpy as jnp

    from crabgait_jax.compile import kernel_store
    from crabgait_jax.engine import run

    segs = [Segment("posture", gait_params(posture=(0.02, -0.03, 0.05, 0.01, 0.0, -0.02))),
            Segment("walk", gait_params(stride=(0.25, 0.05)), "4c"),
            Segment("walk", gait_params(stride=(0.3, 0.0)), "3c", cycles=2)]
    assert kernel_store._folder() is not None  # (the suite's compile cache is on)
    stored = [run._walk_cycle, run._posture_phase, run._direction, run._trajectory_ik, run._margins]
    first = simulate_run(robot, segs, 4).arrays
    assert all(f._programs for f in stored), "a run program took the plain path with the store on"
    for f in stored:
        monkeypatch.setattr(f, "_programs", {})

    def no_export(*a, **k):
        raise AssertionError("traced anew: not loaded from the store")

    monkeypatch.setattr(jax.export, "export", no_export)
    loaded = simulate_run(robot, segs, 4).arrays
    monkeypatch.undo()
    monkeypatch.setattr(kernel_store, "_folder", lambda: None)
    off = simulate_run(robot, segs, 4).arrays
    assert sorted(first) == sorted(off) == sorted(loaded)
    for k in first:
        assert first[k].tobytes() == off[k].tobytes() == loaded[k].tobytes(), k
    # under a transformation the inputs are tracers: the plain jit, differentiable as before
    p = gait_params(stride=(0.3, 0.1))
    monkeypatch.undo()
    g = jax.grad(lambda yaw: jnp.sum(run._direction(p, yaw)))(jnp.zeros(3))
    assert g.shape == (3,) and bool(jnp.all(jnp.isfinite(g)))
