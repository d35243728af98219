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
