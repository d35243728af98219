"""Per-program XLA compile options (:mod:`crabgait_jax.compile.options`): the caller's
``XLA_FLAGS`` win, a preset reaches XLA's compile through ``stored_jit`` and the sweep kernel,
and the optimiser's kernel and the run's programs ask for theirs.

(The suite's own ``XLA_FLAGS`` set both options for every program — ``conftest.py`` — so these
tests clear them where a preset must apply.)"""

import jax.numpy as jnp
import pytest

from crabgait_jax.engine import kernel as kernel_mod
from crabgait_jax.compile import kernel_store
from crabgait_jax.engine import run
from crabgait_jax.compile.options import FEW_CALLS, ONE_CALL, for_program


def test_the_callers_xla_flags_win(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "")
    assert for_program(ONE_CALL) == ONE_CALL and for_program(FEW_CALLS) == FEW_CALLS
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=3")
    assert for_program(FEW_CALLS) == {"xla_cpu_use_fusion_emitters": False}
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false")
    assert for_program(FEW_CALLS) is None and for_program(ONE_CALL) is None
    assert for_program(None) is None and for_program({}) is None


def test_a_preset_reaches_xla_through_stored_jit(monkeypatch):
    """An option XLA does not know fails the compile, naming it: the preset was passed on."""
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setattr(kernel_store, "_folder", lambda: None)
    f = kernel_store.stored_jit(lambda x: 2.0 * x, compiler_options={"xla_not_an_option_here": True})
    with pytest.raises(Exception, match="xla_not_an_option_here"):
        f(jnp.ones(3))
    g = kernel_store.stored_jit(lambda x: 2.0 * x, compiler_options=ONE_CALL)  # a real one compiles
    assert g(jnp.ones(3)).tolist() == [2.0, 2.0, 2.0]


def test_the_optimisers_kernel_and_the_runs_programs_ask_for_their_presets(monkeypatch):
    """The optimiser's kernel is the sweep's program compiled with ``FEW_CALLS`` (a separate
    entry of the in-process kernel table from the sweep's own); the run's programs with
    ``ONE_CALL``."""
    from crabgait_jax.io.config import config_dir
    from crabgait_jax.gaits import get_schedule
    from crabgait_jax.optimize import Problem, load_optimize_config
    from crabgait_jax.model.robot import load_robot

    monkeypatch.setenv("XLA_FLAGS", "")
    seen = []

    def fake(fn, example, desc, use_store=True, name=None, compiler_options=None):
        seen.append(compiler_options)
        return lambda *a: None

    monkeypatch.setattr(kernel_store, "exported_kernel", fake)
    monkeypatch.setattr(kernel_mod, "_KERNELS", {})
    cfg = load_optimize_config(config_dir() / "optimize" / "smoke.toml")
    robot = load_robot(cfg.robot).astype(cfg.dtype)
    sched = get_schedule(cfg.gaits[0], cfg.motion)
    prob = Problem(cfg, robot, sched)
    prob.kernel()
    spec = kernel_mod.KernelSpec(cfg.samples_per_phase, cfg.temperature, cfg.dtype,
                                 sched.num_phases * cfg.samples_per_phase if cfg.program == "shared" else None)
    # the same program without the preset (as the sweep's are): another entry, XLA's defaults
    kernel_mod.make_kernel(robot, sched, spec, metrics=prob.metric_names)
    assert seen == [FEW_CALLS, None] and len(kernel_mod._KERNELS) == 2
    for f in (run._walk_cycle, run._posture_phase, run._direction, run._trajectory_ik, run._margins):
        assert f.preset is ONE_CALL, f.name


def test_the_options_are_in_the_compile_caches_key(tmp_path):
    """One function compiled with XLA's defaults and with each preset: three cache entries, so a
    cached executable is never served for other options (a fresh interpreter: its own cache)."""
    import os
    import subprocess
    import sys

    code = f"""
import os, jax, jax.numpy as jnp
from crabgait_jax.compile.options import FEW_CALLS, ONE_CALL
jax.config.update("jax_compilation_cache_dir", {str(tmp_path)!r})
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
x = jnp.linspace(0.0, 1.0, 7)
f = lambda v: jnp.sin(v) * jnp.cos(2.0 * v)
counts = []
for opts in (None, FEW_CALLS, ONE_CALL, FEW_CALLS):
    jax.block_until_ready(jax.jit(f, compiler_options=opts)(x))
    counts.append(len([p for p in os.listdir({str(tmp_path)!r}) if "jit__lambda" in p]))
print(counts)
"""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**env, "JAX_PLATFORMS": "cpu"})
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip().splitlines()[-1] == "[1, 2, 3, 3]"  # the second FEW_CALLS: a hit


@pytest.mark.slow
@pytest.mark.heavy
def test_the_optimisers_kernel_under_its_options_is_the_per_set_model_across_the_domain(monkeypatch):
    """The optimiser's kernel compiled as shipped (``FEW_CALLS``: the suite's flags cleared) gives
    the per-set pipeline's metrics (float64, to 1e-12 relative; every verdict the same) at 256
    random points across wide bounds — stride to 2 m, body 0.3-1 m, periods 0.5-4 s, currents to
    1.5 m/s from any side, each within 0.25 % of its ends — reachable and unreachable, feasible
    and infeasible ones among them."""
    import copy

    import jax
    import numpy as np

    from crabgait_jax.io.config import config_dir, read_toml
    from crabgait_jax.gaits import get_schedule
    from crabgait_jax.optimize import Problem, parse_optimize_config
    from crabgait_jax.model.robot import load_robot

    raw = {**copy.deepcopy(read_toml(config_dir() / "optimize" / "smoke.toml")),
           "bounds": {"stride": [0.02, 2.0], "period": [0.5, 4.0], "body_height": [0.3, 1.0],
                      "current_speed": [0.0, 1.5], "current_direction_deg": [-180.0, 180.0]},
           "fixed": {"lift": 0.2}, "margin": "ssm_fluid", "margin_floor": 0.1, "dtype": "float64"}
    cfg = parse_optimize_config(raw, "domain.toml")
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setattr(kernel_mod, "_KERNELS", {})
    monkeypatch.setattr(kernel_store, "_folder", lambda: None)
    assert for_program(FEW_CALLS) == FEW_CALLS
    prob = Problem(cfg, load_robot("cr200"), get_schedule("4d"))
    rng = np.random.default_rng(11)
    z = {k: jnp.asarray(rng.uniform(-6.0, 6.0, 256)) for k in prob.names}
    got = prob.metrics_batch(z)
    monkeypatch.undo()
    ref = jax.jit(jax.vmap(prob.metrics))(z)
    for k in prob.metric_names:
        a, b = np.asarray(got[k]), np.asarray(ref[k])
        if a.dtype == bool:
            assert np.array_equal(a, b), k
        else:
            assert np.all(np.abs(a - b) <= 1e-12 * np.maximum(1.0, np.abs(b))), (k, np.max(np.abs(a - b)))
    reach, feas = np.asarray(got["reachable"]), np.asarray(got["feasible"])
    assert 0 < reach.sum() < reach.size and 0 < feas.sum() < feas.size
