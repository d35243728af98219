"""Traced kernels kept between runs: the sweep kernel of a gait as a serialized ``jax.export``
artifact, so a later run skips Python tracing and lowering (≈ 1-1.5 s per gait) as well as XLA
compilation (which the persistent compilation cache skips).

The artifact is content-addressed: its key hashes every source file of the package, the JAX and
jaxlib versions, the platform, the precision and the caller's description of the program (robot
fingerprint, schedule, settings, shapes). Any change makes a new key; a file that does not load
is traced anew. The kernel always runs through ``Exported.call`` — a fresh export or a loaded
one — so a run with the store and a run without it execute the same program: the same bits
(tested in ``tests/test_compile_cache.py``).

It lives in ``<compile cache>/kernels/`` and is used only when the compilation cache is on
(``jax_compilation_cache_dir`` set, as the CLI does by default).
"""

from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from pathlib import Path

__all__ = ["exported_kernel", "source_digest"]


@lru_cache(maxsize=1)
def source_digest() -> str:
    """SHA-256 of every ``.py`` file of the package (names and bytes)."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parent
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _folder() -> Path | None:
    import jax

    d = jax.config.jax_compilation_cache_dir
    return Path(d) / "kernels" if d else None


def exported_kernel(fn, example_args: tuple, description: dict, use_store: bool = True):
    """``jax.jit`` of ``Exported.call`` for ``jax.jit(fn)`` at the shapes of ``example_args``
    (``jax.ShapeDtypeStruct`` pytrees): loaded from the store when a matching artifact exists,
    else exported (and stored when the store is on and ``use_store``)."""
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
                from . import _atomic

                folder.mkdir(parents=True, exist_ok=True)
                _atomic.write_bytes(path, bytes(exp.serialize()))
            except OSError:  # a read-only cache: the run goes on without storing
                pass
    return jax.jit(exp.call)
