"""optax tuning: a known optimum, hard-metric verdicts, gradients, bounds, determinism, errors."""

import copy
import json
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from crabgait_jax.config import ConfigError, config_dir, read_toml
from crabgait_jax.gaits import get_schedule
from crabgait_jax.optimize import Problem, bounded, optimize_gait, parse_optimize_config
from crabgait_jax.robot import load_robot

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


def test_check_grads_on_objective():
    cfg = parse_optimize_config(copy.deepcopy(RAW), "smoke.toml")
    prob = Problem(cfg, load_robot("cr200"), get_schedule("3c"))

    def f(x):
        return prob.loss({"stride": x[0], "period": x[1]}, 100.0)[0]

    check_grads(f, (jnp.array([0.3, -0.4]),), order=1, modes=("fwd",), atol=1e-5, rtol=1e-5)


BAD = [
    ({"bounds": {"stride": [0.5, 0.1]}}, "bounds.stride = [0.5, 0.1]", "bounds crossed"),
    ({"bounds": {"wingspan": [0.1, 0.2]}}, "bounds.wingspan", "unknown parameter"),
    ({"objective": "fastest"}, "objective = 'fastest'", "expected one of"),
    ({"starts": 0}, "starts = 0", ">= 1"),
    ({"margin": "vibes"}, "margin = 'vibes'", "expected one of"),
    ({"bounds": {}}, "bounds", "no parameter to tune"),
]


@pytest.mark.parametrize("over,field,msg", BAD)
def test_bad_configs(over, field, msg):
    raw = {**copy.deepcopy(RAW), **over}
    with pytest.raises(ConfigError) as e:
        parse_optimize_config(raw, "opt.toml")
    assert field in str(e.value) and msg in str(e.value), str(e.value)


def test_cli_outputs(tmp_path):
    cfg = tmp_path / "o.toml"
    text = (config_dir() / "optimize" / "smoke.toml").read_text().replace("steps = 60", "steps = 5")
    cfg.write_text(text)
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
