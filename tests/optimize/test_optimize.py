"""optax tuning: a known optimum, hard-metric verdicts, gradients, bounds, determinism, errors."""

import copy
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from crabgait_jax.io.config import ConfigError, config_dir, read_toml
from crabgait_jax.gaits import get_schedule
from crabgait_jax.optimize import Problem, bounded, optimize_gait, parse_optimize_config
from crabgait_jax.model.robot import load_robot

RAW = read_toml(config_dir() / "optimize" / "smoke.toml")


@pytest.fixture(scope="module")
def smoke():
    cfg = parse_optimize_config(copy.deepcopy(RAW), "smoke.toml")
    return cfg, optimize_gait(cfg, "3c")


def test_reaches_known_optimum(smoke):
    """max speed = stride / (2 T) over stride in [0.1, 0.3], T in [2, 3]: optimum (0.3, 2.0),
    where every constraint holds."""
    _, r = smoke
    assert r["feasible"]
    assert r["params"]["stride"] == pytest.approx(0.3, abs=2e-3)
    assert r["params"]["period"] == pytest.approx(2.0, abs=2e-2)
    assert r["speed"] == pytest.approx(0.3 / 4.0, rel=1e-2)


def test_result_is_feasible_under_hard_metrics(smoke):
    cfg, r = smoke
    assert r["reachable"] and r["joint_speed_ratio"] <= 1.0
    assert r["margins_hard_min"]["ssm"] >= cfg.margin_floor
    assert r["slack"]["margin"] >= 0 and r["slack"]["joint_speed"] >= 0
    assert r["nonfinite_gradients"] == 0


def test_report_has_every_margins_cycle_minimum(smoke):
    """The optimiser's kernel computes the problem's metrics only (its margin, the verdict's ssm
    and ssm_fluid); the report's other margins are the best start's run's cycle minima. Each of
    the six equals the per-set pipeline's cycle minimum at the best parameters (float64, 1e-12),
    and a run's cycle gives the pipeline's margins at random sets across wide ranges too."""
    import jax

    from crabgait_jax.optimize import run_cycle_minima
    from crabgait_jax.engine.params import to_model
    from crabgait_jax.engine.pipeline import MARGIN_NAMES, cycle_metrics

    from crabgait_jax.optimize import best_run

    cfg, r = smoke
    robot, sched = load_robot(cfg.robot), get_schedule("3c", cfg.motion)
    names = Problem(cfg, robot, sched).metric_names
    assert {"ssm_min", "ssm_soft", "ssm_fluid_min", "feasible", "speed"} <= set(names)
    assert not {"nesm_min", "nesm_fluid_soft", "force_angle_min", "longitudinal_min"} & set(names)
    ref_fn = jax.jit(lambda p, c: cycle_metrics(robot, sched, p, c, cfg.samples_per_phase, cfg.temperature))
    K = sched.num_phases * cfg.samples_per_phase

    def reference(params_si):
        return ref_fn(*to_model(params_si, jnp.float64))

    ref = reference(r["params_si"])
    cycle = run_cycle_minima(r["run"], K)
    for k in MARGIN_NAMES:
        assert r["margins_hard_min"][k] == pytest.approx(float(ref[f"{k}_min"]), abs=1e-12), k
        assert cycle[k] == pytest.approx(float(ref[f"{k}_min"]), abs=1e-12), k
    # the run's cycle is the kernel's far from the optimum too: sets across wide ranges (strides
    # past the workspace, low and high bodies, strong currents from any side), both verdicts
    rng = np.random.default_rng(7)
    reach = []
    for _ in range(8):
        p = {"stride": rng.uniform(0.02, 2.0), "period": rng.uniform(0.6, 3.0),
             "lift": rng.uniform(0.05, 0.3), "body_height": rng.uniform(0.3, 1.0),
             "current_speed": rng.uniform(0.0, 1.5), "current_direction_deg": rng.uniform(0.0, 360.0)}
        ref = reference(p)
        cycle = run_cycle_minima(best_run(cfg, "3c", p), K)
        reach.append(bool(ref["reachable"]))
        for k in MARGIN_NAMES:
            assert cycle[k] == pytest.approx(float(ref[f"{k}_min"]), abs=1e-12), (k, p)
    assert any(reach) and not all(reach), reach


@pytest.mark.parametrize("objective", ["max_speed", "max_margin", "weighted"])
@pytest.mark.parametrize("margin", ["ssm", "ssm_fluid", "nesm", "force_angle", "nesm_fluid"])
def test_the_problem_reads_only_the_metrics_its_kernel_computes(objective, margin):
    """Every objective on every margin: the penalties (soft and hard) and the verdict run on a
    dict of the problem's ``metric_names`` alone (a KeyError here would be a metric the
    optimiser's kernel no longer returns)."""
    cfg = parse_optimize_config({**copy.deepcopy(RAW), "objective": objective, "margin": margin,
                                 "required_speed": 0.05}, "smoke.toml")
    prob = Problem(cfg, load_robot("cr200"), get_schedule("3c"))
    names = prob.metric_names
    assert len(set(names)) == len(names) and {f"{margin}_min", f"{margin}_soft"} <= set(names)
    m = {k: np.full(3, 0.5) for k in names}
    m.update(reachable=np.ones(3, bool), within_limits=np.ones(3, bool), feasible=np.ones(3, bool))
    for soft in (True, False):
        obj, viol = prob.terms(m, soft)
        assert np.asarray(obj).shape == (3,) and np.asarray(viol).shape[1] == 3
    assert prob.verdict({k: v[0] for k, v in m.items()})["feasible"] in (True, False)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("objective", ["max_speed", "max_margin", "weighted"])
def test_hard_objective_on_the_host_is_the_device_terms(objective, dtype):
    """The hard objective and violations computed by NumPy on the host (``Problem.hard_objective``,
    ``terms(..., xp=np)``) are the ``jnp`` ones at random metrics across every range — margins far
    below and above the floor (and infinite: no support pattern), speeds from 0 to past the
    required one, joint-speed ratios from 0 to 3, unreachable sets: the same violated constraints
    and infinities, values within a few ulps of their scale (NumPy divides by a scalar correctly
    rounded; XLA multiplies by its reciprocal, one ulp off in 15 % of float32 quotients)."""
    rng = np.random.default_rng(7)
    cfg = parse_optimize_config({**copy.deepcopy(RAW), "objective": objective, "margin": "ssm_fluid",
                                 "required_speed": 0.05, "margin_floor": 0.1}, "smoke.toml")
    prob = Problem(cfg, load_robot("cr200"), get_schedule("3c"))
    n = 4096
    m = {k: rng.uniform(-2.0, 2.0, n).astype(dtype) for k in prob.metric_names}
    m["speed"] = rng.uniform(0.0, 0.3, n).astype(dtype)
    m["joint_speed_ratio"] = rng.uniform(0.0, 3.0, n).astype(dtype)
    m["ik_residual_max"] = rng.uniform(0.0, 0.1, n).astype(dtype)
    m["ssm_fluid_min"][:8] = [np.inf, -np.inf, 0.1, 0.0, -0.0, 1e-30, -1e30, 1e30]
    m.update(reachable=rng.random(n) < 0.7, within_limits=rng.random(n) < 0.7, feasible=rng.random(n) < 0.5)
    host_obj, host_viol = prob.terms(m, soft=False, xp=np)
    dev_obj, dev_viol = prob.terms({k: jnp.asarray(v) for k, v in m.items()}, soft=False)
    dev_obj, dev_viol = np.asarray(dev_obj), np.asarray(dev_viol)
    assert host_obj.dtype == dev_obj.dtype == host_viol.dtype == dev_viol.dtype == dtype
    np.testing.assert_array_equal(host_viol > 0, dev_viol > 0)  # the same constraints violated
    np.testing.assert_array_equal(np.isinf(host_viol), np.isinf(dev_viol))
    np.testing.assert_array_equal(np.isinf(host_obj), np.isinf(dev_obj))
    # a few ulps of the array's scale (the weighted objective is a difference of terms ~20)
    eps = 8 * np.finfo(dtype).eps
    for h, d in ((host_obj, dev_obj), (host_viol, dev_viol)):
        np.testing.assert_allclose(h, d, rtol=eps, atol=eps * np.max(np.abs(h[np.isfinite(h)])))
    np.testing.assert_array_equal(prob.hard_objective(m), host_obj.astype(float))


def test_bounds_never_left(smoke):
    cfg, r = smoke
    for k, (lo, hi) in cfg.bounds.items():
        v = r["all_params"][k]
        assert np.all(v >= lo) and np.all(v <= hi)


@settings(max_examples=50, deadline=None)
@given(st.floats(-1e3, 1e3), st.floats(-5, 5), st.floats(0.01, 5))
def test_reparametrisation_stays_in_bounds(z, lo, width):
    x = float(bounded(jnp.asarray(z), lo, lo + width))
    assert lo <= x <= lo + width


def test_same_seed_same_result(smoke):
    cfg, r = smoke
    again = optimize_gait(cfg, "3c")
    for k in r["params"]:
        assert again["params"][k] == r["params"][k]
    np.testing.assert_array_equal(again["history"]["objective"], r["history"]["objective"])


@pytest.mark.slow
def test_check_grads_on_objective():
    """Forward-mode derivatives of the penalised loss (the smoke config: the margins' constraints;
    the contact verdict's derivatives: tests/stability/test_contact.py)."""
    cfg = parse_optimize_config(copy.deepcopy(RAW), "smoke.toml")
    prob = Problem(cfg, load_robot("cr200"), get_schedule("3c"))

    def f(x):
        return prob.loss({"stride": x[0], "period": x[1]}, 100.0)[0]

    check_grads(jax.jit(f), (jnp.array([0.3, -0.4]),), order=1, modes=("fwd",), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kernel", [pytest.param("per_gait", marks=[pytest.mark.slow, pytest.mark.heavy]),
                                    pytest.param("shared", marks=[pytest.mark.slow, pytest.mark.heavy])])
def test_batch_metrics_and_central_differences_match_the_per_set_model(kernel):
    """The optimiser's step evaluates the batch kernel — the per-gait program (``kernel =
    "auto"`` for one gait) or the shared one (the schedule as data) — at the starts and their
    ± h neighbours: its loss is the per-set pipeline's (float64 to 1e-12), and its
    central-difference gradient of the penalised loss is forward-mode AD's of the per-set loss
    (float64, h = 1e-5: to 1e-6), at points across the bounds, infeasible ones included."""
    import jax

    from crabgait_jax.optimize import central_difference, fd_stencil

    raw = {**copy.deepcopy(RAW), "bounds": {"stride": [0.1, 0.8], "period": [0.6, 3.0],
                                            "body_height": [0.4, 0.8]},
           "fixed": {"lift": 0.2, "current_speed": 0.8}, "margin": "ssm_fluid", "margin_floor": 0.1,
           "kernel": kernel}
    cfg = parse_optimize_config(raw, "fd.toml")
    assert cfg.program == kernel and parse_optimize_config({**raw, "kernel": "auto"}).program == "per_gait"
    assert parse_optimize_config({**{k: v for k, v in raw.items() if k != "gait"}, "gaits": ["3c", "4c"],
                                  "kernel": "auto"}).program == "shared"
    assert cfg.gradient == "central_difference" and cfg.fd_step == 1e-5  # float64 default
    prob = Problem(cfg, load_robot("cr200"), get_schedule("3d"))
    rng = np.random.default_rng(3)
    z = {k: jnp.asarray(rng.uniform(-3, 3, 12)) for k in prob.names}
    # the kernel's metrics are the per-set pipeline's (its loss's forward-mode gradient below
    # differentiates the per-set path: equal gradients need equal values around every point)
    feas = np.asarray(prob.metrics_batch(z)["feasible"])
    assert 0 < feas.sum() < feas.size
    mu = 30.0
    m = prob.metrics_batch(fd_stencil(z, prob.names, cfg.fd_step, jnp.float64))
    obj, viol = prob.terms(m)
    g = central_difference((obj + mu * jnp.sum(viol**2, 0)).reshape(1 + 2 * len(prob.names), -1),
                           prob.names, cfg.fd_step)
    val, ref = jax.jit(jax.vmap(lambda zz: (prob.loss(zz, mu)[0], jax.jacfwd(lambda y: prob.loss(y, mu)[0])(zz))))(z)
    np.testing.assert_allclose(np.asarray(val), np.asarray(obj + mu * jnp.sum(viol**2, 0))[:12], rtol=1e-12,
                               atol=1e-12)  # the batch kernel's loss at the points: the per-set one's
    for k in prob.names:
        np.testing.assert_allclose(np.asarray(g[k]), np.asarray(ref[k]), rtol=1e-6, atol=1e-6, err_msg=k)


BAD = [
    ({"bounds": {"stride": [0.5, 0.1]}}, "bounds.stride = [0.5, 0.1]", "bounds crossed"),
    ({"bounds": {"wingspan": [0.1, 0.2]}}, "bounds.wingspan", "unknown parameter"),
    ({"objective": "fastest"}, "objective = 'fastest'", "expected one of"),
    ({"starts": 0}, "starts = 0", ">= 1"),
    ({"margin": "vibes"}, "margin = 'vibes'", "expected one of"),
    ({"bounds": {}}, "bounds", "no parameter to tune"),
    ({"gradient": "magic"}, "gradient = 'magic'", "expected one of"),
    ({"fd_step": 0.5}, "fd_step = 0.5", "too large"),
    ({"fd_step": 0.0}, "fd_step = 0.0", "positive number"),
    ({"kernel": "fast"}, "kernel = 'fast'", "expected one of"),
]


@pytest.mark.parametrize("over,field,msg", BAD)
def test_bad_configs(over, field, msg):
    raw = {**copy.deepcopy(RAW), **over}
    with pytest.raises(ConfigError) as e:
        parse_optimize_config(raw, "opt.toml")
    assert field in str(e.value) and msg in str(e.value), str(e.value)


#: the programs ``crabgait optimize`` compiles (the default central-difference gradient): its
#: own — the optimiser's state, the stencil, the parameters to the kernel's inputs, the kernel
#: (``call``: a stored program), the update, the re-check's parameters, the best run's values —
#: and the best run's five stored programs. An eager JAX operation on the optimiser's path would
#: compile one more (``jit(stack)``, ``jit(dynamic_slice)``, ...): each costs 0.05-0.3 s cold and
#: a cache read warm (47 programs cold before they were removed, 14 since).
_OPTIMIZE_PROGRAMS = {"init_fn", "<lambda>", "flat_batch", "call", "update", "params",
                      "_walk_cycle", "motion_direction", "_posture_phase", "solve_trajectory_ik",
                      "_margins"}


def _compiled_programs(stderr: str) -> list:
    import re

    return re.findall(r"Finished XLA compilation of jit\((.*?)\) in", stderr)


def test_cli_compiles_only_its_own_programs(tmp_path):
    """No eager operation compiles a program of its own on the optimiser's path (a fresh process,
    the compile cache off: every program it runs is compiled and logged)."""
    import os

    cfg = tmp_path / "o.toml"
    cfg.write_text((config_dir() / "optimize" / "smoke.toml").read_text().replace("steps = 60", "steps = 3"))
    p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "optimize", str(cfg), "--out",
                        str(tmp_path / "o"), "--quiet", "--no-cache"], capture_output=True, text=True,
                       env={**os.environ, "JAX_LOG_COMPILES": "1"})
    assert p.returncode in (0, 1), p.stderr[-3000:]
    names = _compiled_programs(p.stderr)
    assert "call" in names and "_margins" in names, names  # the log is read
    assert set(names) <= _OPTIMIZE_PROGRAMS, sorted(set(names) - _OPTIMIZE_PROGRAMS)
    best = json.loads((tmp_path / "o" / "best.json").read_text())["results"]["3c"]
    assert best["polish_steps"] > 0  # the polish ran (its evaluations compile nothing new)
    assert len(names) <= len(_OPTIMIZE_PROGRAMS) + 1, names  # each once (two lambdas)


@pytest.mark.heavy
@pytest.mark.slow
def test_cli_outputs(tmp_path):
    cfg = tmp_path / "o.toml"
    # the forward-mode AD step (gradient = "forward"; the smoke fixture runs the default one)
    text = (config_dir() / "optimize" / "smoke.toml").read_text().replace("steps = 60", "steps = 5")
    cfg.write_text('gradient = "forward"\n' + text)
    p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "optimize", str(cfg), "--out",
                        str(tmp_path / "o"), "--quiet"], capture_output=True, text=True)
    assert p.returncode in (0, 1), p.stderr
    best = json.loads((tmp_path / "o" / "best.json").read_text())
    r = best["results"]["3c"]
    for k in ("params", "speed", "margins_hard_min", "slack", "steps", "wall_s", "feasible"):
        assert k in r
    for k in ("config", "versions", "git_revision"):
        assert k in best
    h = np.load(tmp_path / "o" / "history.npz")
    assert h["3c_objective"].shape == (5, 8)
    run = np.load(tmp_path / "o" / "best_3c.npz", allow_pickle=False)
    assert run["q"].shape[1:] == (6, 4) and "ssm" in run.files
    assert (tmp_path / "o" / "convergence.png").stat().st_size > 1000
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("starts = 8", "starts = 0"))
    p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "optimize", str(bad), "--out",
                        str(tmp_path / "b")], capture_output=True, text=True)
    assert p.returncode == 2 and "starts = 0" in p.stderr and "Traceback" not in p.stderr


def test_without_matplotlib_the_results_are_written_and_the_plot_is_skipped(tmp_path, monkeypatch, capsys):
    """As ``crabgait sweep`` does: a missing plots extra costs the picture, not the results (the
    optimiser's exit code is its verdict's, the skip one line on stderr)."""
    from crabgait_jax import cli
    from crabgait_jax.sweep import driver

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    import crabgait_jax.viz as viz

    # the plots module forgotten wherever an earlier test imported it: the module table and the
    # package's attribute (``from . import plots`` finds either)
    monkeypatch.delitem(sys.modules, "crabgait_jax.viz.plots", raising=False)
    monkeypatch.delattr(viz, "plots", raising=False)
    monkeypatch.setattr(driver, "default_plot_workers", lambda: 0)
    import crabgait_jax.sweep as sweep_pkg
    monkeypatch.setattr(sweep_pkg, "default_plot_workers", lambda: 0)
    cfg = tmp_path / "o.toml"
    cfg.write_text((config_dir() / "optimize" / "smoke.toml").read_text().replace("steps = 60", "steps = 3"))
    rc = cli.main(["optimize", str(cfg), "--out", str(tmp_path / "o"), "--quiet"])
    out, err = capsys.readouterr()
    assert rc in (0, 1)
    assert "convergence plot skipped: plotting needs matplotlib" in err and "crabgait_jax[plots]" in err
    assert (tmp_path / "o" / "best.json").is_file() and (tmp_path / "o" / "history.npz").is_file()
    assert (tmp_path / "o" / "best_3c.npz").is_file() and not (tmp_path / "o" / "convergence.png").exists()
    assert "convergence.png" not in out


def test_contact_verdict_constraints():
    """Under ``verdict = "contact"`` the problem reads the friction and torque ratios and the servo
    targets' lag: their smooth maxima are penalties (0 within the robot's friction, the torque
    limits and 5° of lag, growing past them; the lag's in place of the joint speed ratio's) and
    their hard maxima part of the verdict; ``verdict = "margins"`` reads none of them."""
    cfg = parse_optimize_config({**copy.deepcopy(RAW), "verdict": "contact"}, "smoke.toml")
    prob = Problem(cfg, load_robot("cr200"), get_schedule("3c"))
    assert {"mu_required_max", "torque_ratio_max", "mu_required_soft", "torque_ratio_soft"} <= set(prob.metric_names)
    plain = Problem(parse_optimize_config(copy.deepcopy(RAW), "smoke.toml"), load_robot("cr200"), get_schedule("3c"))
    assert {"joint_lag_max", "joint_lag_soft"} <= set(prob.metric_names)
    assert not {"mu_required_max", "torque_ratio_max", "joint_lag_max"} & set(plain.metric_names)
    lag = np.radians(5.0)
    m = {"speed": np.array([0.1, 0.1]), "ssm_soft": np.array([0.2, 0.2]), "ssm_min": np.array([0.2, 0.2]),
         "joint_speed_ratio_soft": np.array([1.5, 1.5]), "limit_violation_soft": np.zeros(2),
         "ik_residual_soft": np.zeros(2), "mu_required_soft": np.array([0.3, 0.9]),
         "torque_ratio_soft": np.array([0.5, 1.3]), "joint_lag_soft": np.array([0.5 * lag, 1.2 * lag])}
    _, viol = prob.terms(m, xp=np)
    _, viol0 = plain.terms(m, xp=np)
    assert viol.shape[0] == viol0.shape[0] + 2
    np.testing.assert_allclose(viol0[0], (1.5 - 1.0) / 0.1, rtol=1e-6)  # the paper's speed limit
    np.testing.assert_allclose(viol[0], [0.0, 0.2 / 0.1], rtol=1e-6)  # the lag in its place
    extra = viol[3:5]  # after the joint-speed, limit and IK penalties
    np.testing.assert_allclose(extra[:, 0], 0.0)
    np.testing.assert_allclose(extra[:, 1], [(0.9 - 0.6) / 0.06, (1.3 - 1.0) / 0.1], rtol=1e-6)
    hard = {"reachable": True, "within_limits": True, "joint_speed_ratio": 1.5, "ik_residual_max": 0.0,
            "ssm_min": 0.2, "ssm_fluid_min": 0.2, "speed": 0.1, "torque_ratio_max": 0.5,
            "joint_lag_max": 0.5 * lag}
    assert prob.verdict({**hard, "mu_required_max": 0.5})["feasible"]
    v = prob.verdict({**hard, "mu_required_max": float("inf")})
    assert not v["feasible"] and v["slack"]["friction"] < 0 and np.isfinite(v["violation"])
    v = prob.verdict({**hard, "mu_required_max": 0.5, "joint_lag_max": 1.2 * lag})
    assert not v["feasible"] and v["slack"]["joint_lag_rad"] == pytest.approx(-0.2 * lag)
    assert not plain.verdict({**hard, "mu_required_max": float("inf")})["feasible"]  # 1.5 x the speed limit
    assert plain.verdict({**hard, "joint_speed_ratio": 0.5, "mu_required_max": float("inf")})["feasible"]
