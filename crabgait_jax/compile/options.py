"""Per-program XLA compile options: how hard XLA optimises a program, chosen by how often the
program runs against how long it takes to compile.

The sweep's kernels run over thousands of sets and keep XLA's defaults (LLVM ``-O3``, the MLIR
fusion emitters). Two kinds of program are compile-bound and take cheaper settings, as
``jax.jit(..., compiler_options=...)`` on the CPU backend:

- :data:`FEW_CALLS` — the optimiser's kernel (a few hundred calls of ``CALL_SETS`` sets): LLVM
  ``-O1`` and XLA's loop emitters, about half the compile at about the same speed per call. A
  program made by :func:`crabgait_jax.engine.kernel.make_kernel` with it also takes the IK search
  as a loop (the compile policy's ``ik_search_loop``: less code for the loop emitters).
- :data:`ONE_CALL` — the run simulation's programs (``crabgait simulate``, the optimiser's best
  run: each called once or a few times per command on one run's samples): LLVM ``-O0`` and the
  loop emitters.

The same XLA operations run; only the machine code generated for them differs, which can move
float results in the last place (a cached executable is the one a fresh compile with the same
options builds: the options are in the compile cache's key). Where the caller's ``XLA_FLAGS``
already set an option (the test suite compiles everything at ``-O0``), the caller's value holds.
Off the CPU backend every program keeps the defaults. The measurements behind these choices are
in ``docs/performance.md``.
"""

from __future__ import annotations

import os

__all__ = ["FEW_CALLS", "ONE_CALL", "for_program", "loop_emitters", "preset_jit"]

FEW_CALLS = {"xla_backend_optimization_level": 1, "xla_cpu_use_fusion_emitters": False}
ONE_CALL = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}


def for_program(preset: dict | None) -> dict | None:
    """The options of ``preset`` to pass to ``jax.jit(compiler_options=...)`` here and now:
    without those the caller's ``XLA_FLAGS`` name, ``None`` when nothing is left or the default
    backend is not the CPU. Call it when the program is made (after the backend is chosen)."""
    if not preset:
        return None
    import jax

    if jax.default_backend() != "cpu":
        return None
    flags = os.environ.get("XLA_FLAGS", "")
    kept = {k: v for k, v in preset.items() if f"--{k}" not in flags}
    return kept or None


def loop_emitters(preset: dict | None) -> bool:
    """Whether ``preset`` compiles with XLA CPU's loop emitters here (the CPU backend: elsewhere
    no preset applies, as in :func:`for_program`) — the preset's own choice, whatever the
    caller's ``XLA_FLAGS`` say, so that the traced program does not depend on them. Programs
    traced differently for them: the IK search as a loop (the compile policy's
    ``ik_search_loop``, :mod:`crabgait_jax.compile.policy`)."""
    import jax

    return jax.default_backend() == "cpu" and (preset or {}).get("xla_cpu_use_fusion_emitters", True) is False


def preset_jit(fn, preset: dict | None, **jit_kwargs):
    """``jax.jit(fn, compiler_options=for_program(preset), **jit_kwargs)``: make it when the
    backend is chosen (the options are resolved here)."""
    import jax

    return jax.jit(fn, compiler_options=for_program(preset), **jit_kwargs)
