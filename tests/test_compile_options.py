"""Per-program XLA compile options (:mod:`crabgait_jax.compile_options`): the caller's
``XLA_FLAGS`` win, a preset reaches XLA's compile through ``stored_jit`` and the sweep kernel,
and the optimiser's kernel and the run's programs ask for theirs.

(The suite's own ``XLA_FLAGS`` set both options for every program — ``conftest.py`` — so these
tests clear them where a preset must apply.)"""

import jax.numpy as jnp
import pytest

from crabgait_jax import kernel_store, run, sweep
from crabgait_jax.compile_options import FEW_CALLS, ONE_CALL, for_program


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
    from crabgait_jax.config import config_dir
    from crabgait_jax.gaits import get_schedule
    from crabgait_jax.optimize import Problem, load_optimize_config
    from crabgait_jax.robot import load_robot

    monkeypatch.setenv("XLA_FLAGS", "")
    seen = []

    def fake(fn, example, desc, use_store=True, name=None, compiler_options=None):
        seen.append(compiler_options)
        return lambda *a: None

    monkeypatch.setattr(kernel_store, "exported_kernel", fake)
    monkeypatch.setattr(sweep, "_KERNELS", {})
    cfg = load_optimize_config(config_dir() / "optimize" / "smoke.toml")
    robot = load_robot(cfg.robot).astype(cfg.dtype)
    sched = get_schedule(cfg.gaits[0], cfg.motion)
    prob = Problem(cfg, robot, sched)
    prob.kernel()
    scfg = sweep.SweepConfig(cfg.robot, (sched.gait,), cfg.motion, cfg.samples_per_phase, sweep.CALL_SETS,
                             {}, (), dtype=cfg.dtype, temperature=cfg.temperature, kernel=cfg.program)
    # the same program without the preset (as the sweep's are): another entry, XLA's defaults
    sweep.make_kernel(robot, sched, scfg, metrics=prob.metric_names)
    assert seen == [FEW_CALLS, None] and len(sweep._KERNELS) == 2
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
from crabgait_jax.compile_options import FEW_CALLS, ONE_CALL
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
