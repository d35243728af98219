"""The benchmark: its rows in process (the float32 transcendentals against jnp, the table it
prints), the NumPy reference pipeline it races against the JAX pipeline, and (slow tier) the
whole `crabgait bench --quick` run, whose figures must say what the benchmark claims: the batched
JAX rows ahead of NumPy and the per-sample loop, the IK complete, the replay standing."""

import json
import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from crabgait_jax.bench import numpy_ref as ref
from crabgait_jax.bench.runner import _ratios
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


@pytest.mark.slow
@pytest.mark.heavy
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
    assert res["devices"]["per_core"] is None  # --quick: the pinned pair is the full bench's
    rp = res["replay"]["rows"]
    assert [r["worlds"] for r in rp] == [1, 16]  # --quick: MuJoCo C only
    assert all(math.isfinite(r["mujoco_sim_s_per_s"]) and r["mujoco_sim_s_per_s"] > 0 for r in rp)
    assert all(r["mujoco_slip_max"] < 0.01 for r in rp)  # the nominal walk stands
    # the replay against bare mujoco.rollout of the same worlds (the limit): a share, under 1.2
    assert all(0 < r["mujoco_vs_bare"] < 1.2 and r["mujoco_bare_sim_s_per_s"] > 0 for r in rp), rp
    assert "against bare `mujoco.rollout`" in p.stdout
    assert "replay, 16 world(s)" in p.stdout
    assert (tmp_path / "scaling.png").stat().st_size > 1000
    sh = res["pipeline"]["shared"]  # the shared program: the per-gait program's values
    assert res["pipeline"]["shared_per_s"] > 0 and sh["compile_s"] > 0 and sh["samples_padded_to"] == 8 * 4
    assert sh["max_abs_difference_from_per_gait"] < 1e-5, sh
    assert "optimize" not in res["time_to_answer"]  # --quick: the sweep's only
    assert "the shared program" in p.stdout
    wo = res["pipeline"]["without_contact"]  # the same kernel without the contact verdict
    assert res["pipeline"]["without_contact_per_s"] > 0 and wo["other_metrics_max_rel_difference"] < 1e-5, wo
    assert 0 < res["ratios"]["contact_checks_vs_without"] < 1.5
    assert "with the contact verdict" in p.stdout
    # figures that can fail: what the table claims, with generous floors that hold even at the
    # suite's -O0 (shipped, on this 2-core machine: 15-50 x, 150-220 x, ≥ 1000 x)
    r = res["ratios"]
    assert r["fk_vs_numpy"] > 2 and r["pipeline_vs_numpy"] > 10 and r["pipeline_vs_loop"] > 100, r
    assert r == pytest.approx(_ratios(res), nan_ok=True) and r["ik_vs_generic_lm"] > 1, r
    assert res["ik"]["crabgait_converged"] == 1.0
    v = res["ik"]["verdicts"]
    assert v["reachable_targets"]["solved_within_limits"] == 1.0 and v["reachable_targets"]["false_reachable"] == 0
    assert v["far_targets"]["flagged_reachable"] == 0.0
    for row in ("FK (robot-samples/s)", "IK verdicts", "pipeline, margins only as the references (robot-samples/s)", "replay, 1 world(s)",
                "float32 atan2"):
        assert row in p.stdout, row


def test_transcendentals_row_is_exact_to_float32():
    """The hot path's float32 sin/cos, atan2 and arccos (``model.fastmath``) against NumPy float64,
    as the bench's row measures them: within 1e-6, every rate finite. (Which is faster is the
    bench's figure at the shipped settings, ``docs/performance.md``: this process compiles at -O0,
    where the polynomials are not vectorised.)"""
    from crabgait_jax.bench.kernels import bench_transcendentals

    t = bench_transcendentals(1 << 14, 1)
    assert all(math.isfinite(v) and v > 0 for k, v in t.items() if k.endswith("_ns")), t
    assert max(t["max_abs_error"].values()) < 1e-6, t["max_abs_error"]


def test_the_table_prints_every_row_with_its_ratio():
    """``format_table`` of a result: one row per figure, the ratio the one of the two figures beside
    it (here a result whose every rate is known)."""
    from crabgait_jax.bench.runner import _ratios, format_table

    res = {
        "fk": {"crabgait_per_s": 8e6, "mjx_per_s": 4e5, "mujoco_c_per_s": 2e5, "numpy_per_s": 1e5},
        "ik": {"crabgait_per_s": 1e6, "generic_lm_per_s": 2e3, "crabgait_converged": 1.0,
               "generic_lm_converged": 1.0,
               "verdicts": {"leg_targets": 6144, "reachable_targets": {"solved_within_limits": 1.0,
                                                                      "false_reachable": 0},
                            "far_targets": {"flagged_reachable": 0.0}}},
        "pipeline": {"crabgait_per_s": 1.2e6, "numpy_per_s": 6e3, "loop_per_s": 600.0, "gait": "4c",
                     "shared": {"samples_padded_to": 128, "compile_s": 9.0}, "shared_per_s": 2e5,
                     "without_contact_per_s": 2e6, "terrain_per_s": 9e5, "terrain": {"compile_s": 12.0},
                     "cpu_per_wall": 1.8, "xla_cost_per_sample": {"flops": 2.7e4, "transcendentals": 199,
                                                                  "bytes_accessed": 26700}},
        "compile": {"samples_per_phase": 16}, "compile_s": 7.9,
        "devices": {"one_device_s": 4.0, "two_devices_s": 3.2, "per_core": None},
        "transcendentals": {"jnp_sin_cos_ns": 6.0, "fast_sin_cos_ns": 1.0, "jnp_arctan2_ns": 13.0,
                            "fast_atan2_ns": 0.9, "jnp_arccos_ns": 10.0, "fast_arccos_ns": 1.1},
        "scaling": [{"n": 1000, "run_s": 0.02, "peak_rss_mb": 500.0}],
    }
    res["ratios"] = _ratios(res)
    assert res["ratios"]["pipeline_vs_numpy"] == 2e6 / 6e3 and res["ratios"]["fk_vs_mjx"] == 20.0
    table = format_table(res)
    lines = table.splitlines()
    assert lines[0] == "| what | crabgait_jax | other | ratio |"
    assert "| pipeline, margins only as the references (robot-samples/s) | 2e+06 | NumPy 6e+03 | 333.3 x |" in lines
    assert "| FK (robot-samples/s) | 8e+06 | MJX 4e+05 | 20.0 x |" in lines
    assert "| 2 vs 1 forced host devices | 3.20 s | 4.00 s | 1.25 x |" in lines
    assert ("| pipeline with the contact verdict (friction, torques) | 1.2e+06 | without 2e+06 | 0.60 x |"
            in lines)
    assert ("| pipeline on a slope (each set's slope 0-30 deg and direction, body following the ground; compile "
            "12.0 s) | 9e+05 | level floor 1.2e+06 | 0.75 x |") in lines
    assert any(ln.startswith("| float32 atan2 (ns/element) | 0.90") and ln.endswith("14.4 x |") for ln in lines)
    assert any("sweep N = 1000" in ln for ln in lines) and all(ln.count("|") == 5 for ln in lines)
