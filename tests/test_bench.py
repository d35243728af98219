"""The benchmark smoke-runs and reports every key with finite positive values (no timing
assertions), and the NumPy reference pipeline it races agrees with the JAX pipeline."""

import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

from crabgait_jax.bench import numpy_ref as ref
from crabgait_jax.gaits import get_schedule
from crabgait_jax.engine.params import to_model
from crabgait_jax.engine.pipeline import cycle_metrics


def test_numpy_reference_agrees_with_jax_pipeline(robot):
    s = get_schedule("3d")
    N = 16
    rng = np.random.default_rng(0)
    x = {"stride": rng.uniform(0.05, 0.7, N), "period": rng.uniform(1, 3, N), "lift": np.full(N, 0.2),
         "body_height": rng.uniform(0.5, 0.75, N), "current_speed": rng.uniform(0, 1.5, N),
         "current_direction": rng.uniform(-np.pi, np.pi, N)}
    gp, cur = to_model(x, jnp.float64)
    m = jax.jit(jax.vmap(lambda p, c: cycle_metrics(robot, s, p, c, 4)))(gp, cur)
    o = ref.pipeline(robot, s, 4, *(x[k] for k in ("stride", "period", "lift", "body_height",
                                                   "current_speed", "current_direction")))
    for k in ("ssm_min", "ssm_fluid_min", "nesm_min", "force_angle_min", "nesm_fluid_min"):
        np.testing.assert_allclose(np.asarray(m[k]), o[k], atol=1e-9, err_msg=k)
    np.testing.assert_array_equal(np.asarray(m["reachable"]), o["reachable"])


def test_bench_quick_smoke(tmp_path):
    p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "bench", "--quick", "--out", str(tmp_path)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((tmp_path / "bench.json").read_text())
    for sec, keys in {"fk": ("crabgait_per_s", "mjx_per_s", "mujoco_c_per_s", "numpy_per_s"),
                      "ik": ("crabgait_per_s", "generic_lm_per_s", "crabgait_converged", "generic_lm_converged"),
                      "pipeline": ("crabgait_per_s", "numpy_per_s", "loop_per_s"),
                      "devices": ("one_device_s", "two_devices_s")}.items():
        for k in keys:
            v = res[sec][k]
            assert isinstance(v, float) and math.isfinite(v) and v > 0, (sec, k, v)
    assert math.isfinite(res["compile_s"]) and res["compile_s"] > 0
    assert res["scaling"] and all(r["n"] > 0 and r["seconds"] > 0 and r["peak_rss_mb"] > 0 for r in res["scaling"])
    assert res["versions"]["jax"] and res["machine"]["cpu_count"]
    assert res["pipeline"]["numpy_max_abs_difference"] < 1e-4
    cost = res["pipeline"]["xla_cost_per_sample"]
    assert set(cost) == {"flops", "transcendentals", "bytes_accessed"}
    assert all(math.isfinite(v) and v > 0 for v in cost.values()), cost
    assert 0 < res["pipeline"]["cpu_per_wall"] <= (res["machine"]["cpu_count"] or 1) + 0.5
    t = res["transcendentals"]
    assert all(math.isfinite(v) and v > 0 for k, v in t.items() if k.endswith("_ns")), t
    assert t["max_abs_error"]["atan2"] < 1e-6 and t["max_abs_error"]["arccos"] < 1e-6
    assert t["max_abs_error"]["sin_cos"] < 1e-6
    if len(os.sched_getaffinity(0)) >= 2:  # one device per core: both runs pinned
        pc = res["devices"]["per_core"]
        assert all(math.isfinite(pc[k]) and pc[k] > 0 for k in
                   ("one_device_one_core_s", "two_devices_two_cores_s", "speedup")), pc
    rp = res["replay"]["rows"]
    assert [r["worlds"] for r in rp] == [1, 16]  # --quick: MuJoCo C only
    assert all(math.isfinite(r["mujoco_sim_s_per_s"]) and r["mujoco_sim_s_per_s"] > 0 for r in rp)
    assert all(r["mujoco_slip_max"] < 0.01 for r in rp)  # the nominal walk stands
    assert "replay, 16 world(s)" in p.stdout
    assert (tmp_path / "scaling.png").stat().st_size > 1000
    sh = res["pipeline"]["shared"]  # the shared program: the per-gait program's values
    assert res["pipeline"]["shared_per_s"] > 0 and sh["compile_s"] > 0 and sh["samples_padded_to"] == 8 * 4
    assert sh["max_abs_difference_from_per_gait"] < 1e-5, sh
    assert "optimize" not in res["time_to_answer"]  # --quick: the sweep's only
    assert "the shared program" in p.stdout
