"""Traced kernels kept between runs: the sweep kernel (:func:`exported_kernel`) and the run
simulation's programs (:class:`stored_jit`) as serialized ``jax.export`` artifacts, so a later
run skips Python tracing and lowering (≈ 1-1.5 s per sweep kernel, ≈ 2 s for a best run's
programs) as well as XLA compilation (which the persistent compilation cache skips).

The artifact is content-addressed: its key hashes every source file of the package, the JAX and
jaxlib versions, the platform, the precision and the caller's description of the program (robot
fingerprint, schedule, settings, shapes). Any change makes a new key; a file that does not load
is traced anew. The kernel always runs through ``Exported.call`` — a fresh export or a loaded
one — so a run with the store and a run without it execute the same program: the same bits
(tested in ``tests/test_compile_cache.py`` and ``tests/test_run.py``).

It lives in ``<compile cache>/kernels/`` and is used only when the compilation cache is on
(``jax_compilation_cache_dir`` set, as the CLI does by default).
"""

from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from pathlib import Path

from ..compile import options as compile_options
from ..compile.devices import default_device

__all__ = ["exported_kernel", "source_digest", "stored_jit"]


@lru_cache(maxsize=1)
def source_digest() -> str:
    """SHA-256 of every ``.py`` file of the package (names and bytes)."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[1]  # the package folder
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _folder() -> Path | None:
    import jax

    d = jax.config.jax_compilation_cache_dir
    return Path(d) / "kernels" if d else None


def exported_kernel(fn, example_args: tuple, description: dict, use_store: bool = True,
                    name: str | None = None, compiler_options: dict | None = None):
    """``jax.jit`` of ``Exported.call`` for ``jax.jit(fn)`` at the shapes of ``example_args``
    (``jax.ShapeDtypeStruct`` pytrees): loaded from the store when a matching artifact exists,
    else exported (and stored when the store is on and ``use_store``). ``name``: the compiled
    program's (``jit_<name>`` in the compile cache; default ``call``). ``compiler_options``: a
    preset of :mod:`crabgait_jax.compile.options` for the compile, resolved here
    (:func:`~crabgait_jax.compile.options.preset_jit`; the stored artifact is the traced
    program, the same whatever the options)."""
    import jax
    from jax import export

    blob = json.dumps({"program": description, "source": source_digest(), "jax": jax.__version__,
                       "jaxlib": jax.lib.__version__ if hasattr(jax.lib, "__version__") else "",
                       "platform": jax.default_backend(), "x64": bool(jax.config.jax_enable_x64)},
                      sort_keys=True, default=str)
    key = hashlib.sha256(blob.encode()).hexdigest()[:32]
    folder = _folder() if use_store else None
    path = folder / f"{key}.jaxexport" if folder else None
    exp = None
    if path is not None and path.is_file():
        try:
            exp = export.deserialize(bytearray(path.read_bytes()))
        except Exception:  # torn or foreign: traced anew below
            exp = None
    if exp is None:
        exp = export.export(jax.jit(fn))(*example_args)
        if path is not None:
            try:
                from ..io import atomic as _atomic

                folder.mkdir(parents=True, exist_ok=True)
                _atomic.write_bytes(path, bytes(exp.serialize()))
            except (OSError, ValueError):  # a read-only cache, or a result type export cannot
                pass  # serialize: the run goes on without storing
    if name is None:
        return compile_options.preset_jit(exp.call, compiler_options)

    def call(*args):
        return exp.call(*args)

    call.__name__ = call.__qualname__ = name
    return compile_options.preset_jit(call, compiler_options)


class stored_jit:
    """``jax.jit(fn, static_argnames=...)`` whose traced program is kept between runs too, for
    the programs a command traces on every start (the run simulation's: ≈ 1.5 s of Python tracing
    and lowering for one best run, warm). Called with concrete arrays, it runs
    :func:`exported_kernel` of ``fn`` at those arrays' shapes and the static arguments' values (one
    per combination, kept for the process; stored when the compile cache is on), the inputs
    flattened to their leaves (the pytrees' static parts, such as a robot's IK rule, are in the
    key): with the store or without it, fresh or loaded, the same program and the same bits
    (tested). Tracers (a call under another transformation) and weak-typed Python scalars take
    the plain ``jax.jit`` — the same function, compiled as part of the caller's program (float
    rounding may differ in the last place, as between any two programs). ``compiler_options``: a
    preset of :mod:`crabgait_jax.compile.options` for the stored programs' compiles."""

    def __init__(self, fn, static_argnames: tuple = (), compiler_options: dict | None = None):
        import inspect

        import jax

        self.fn, self.static, self.preset = fn, tuple(static_argnames), compiler_options
        self.jitted = jax.jit(fn, static_argnames=self.static)
        self.signature = inspect.signature(fn)
        self.name = f"{fn.__module__}.{fn.__qualname__}"
        self._programs = {}

    def __call__(self, *args, **kwargs):
        import jax
        import numpy as np

        bound = self.signature.bind(*args, **kwargs)
        bound.apply_defaults()
        statics = {k: bound.arguments[k] for k in self.static}
        dynamic = {k: v for k, v in bound.arguments.items() if k not in self.static}
        leaves, tree = jax.tree.flatten(dynamic)
        avals = []
        for x in leaves:
            if isinstance(x, jax.core.Tracer) or not hasattr(x, "dtype") or getattr(x, "weak_type", False):
                return self.jitted(*args, **kwargs)
            avals.append((tuple(np.shape(x)), np.dtype(x.dtype).name))
        key = (repr(sorted(statics.items())), str(tree), tuple(avals))
        prog = self._programs.get(key)
        if prog is None:
            fn = self.fn

            def flat(*xs):
                return fn(**jax.tree.unflatten(tree, list(xs)), **statics)

            example = tuple(jax.ShapeDtypeStruct(s, np.dtype(d)) for s, d in avals)
            prog = exported_kernel(flat, example, {"kind": "stored_jit", "fn": self.name,
                                                  "static": key[0], "tree": key[1], "avals": key[2]},
                                   name=self.fn.__name__,
                                   compiler_options=self.preset)
            self._programs[key] = prog
        # every input committed to the default device: jit compiles a program per input placement,
        # and a run mixes host arrays with the previous program's outputs (a second cycle compiled
        # the cycle program again: 0.4 s cold, a cache read warm)
        return prog(*jax.device_put(leaves, default_device()))
