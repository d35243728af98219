"""The persistent compilation cache: where compiled kernels are kept between runs.

JAX's own cache (``jax_compilation_cache_dir``) keyed by the lowered program, the compile options
and the JAX/XLA versions, so a cached executable is the one a fresh compile would build — the same
bits (tested). On by default for the CLI, under ``$CRABGAIT_CACHE_DIR``, else
JAX's own ``$JAX_COMPILATION_CACHE_DIR``, else ``$XDG_CACHE_HOME/crabgait``, else
``~/.cache/crabgait``; ``--no-cache`` (or
``CRABGAIT_CACHE_DIR=off``) turns it off. Library users opt in with :func:`enable`.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir", "enable", "describe", "MIN_COMPILE_SECONDS"]

# Programs that took at least this long to compile are kept: every one. The sweep, optimiser and
# run kernels take seconds; the optimiser's few dozen helper programs (its step's small programs,
# eager operations on arrays) 10-150 ms each to compile and a few ms to load, ≈ 1 s of a warm
# `crabgait optimize` (measured: medians 9.2 s against 10.2 s, four interleaved pairs, with 41
# more entries, 0.2 MB); under the earlier 0.3 s they were compiled anew in every process.
MIN_COMPILE_SECONDS = 0.0
_OFF = ("off", "none", "0", "false", "no")


def cache_dir() -> Path | None:
    """The cache folder this environment asks for, or ``None`` when it is turned off."""
    env = os.environ.get("CRABGAIT_CACHE_DIR")
    if env is not None:
        if env.strip().lower() in _OFF or not env.strip():
            return None
        return Path(env).expanduser()
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "crabgait"


def enable(path: str | Path | None = None) -> Path | None:
    """Turn JAX's persistent compilation cache on at ``path`` (default :func:`cache_dir`);
    returns the folder, or ``None`` when the environment turns it off or the folder cannot be
    made (the run then compiles as usual)."""
    import jax

    d = Path(path) if path is not None else cache_dir()
    if d is None:
        return None
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(d, os.W_OK):
        return None
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return d


def describe(path: Path | None) -> str:
    """One line: where the cache lives, its entries and size (or that it is off)."""
    if path is None:
        return "compile cache: off"
    files = [p for p in path.glob("*") if p.is_file()] if path.is_dir() else []
    kernels = list((path / "kernels").glob("*.jaxexport")) if (path / "kernels").is_dir() else []
    size = sum(p.stat().st_size for p in files + kernels)
    return (f"compile cache: {path} ({len(files)} entries, {len(kernels)} traced kernels, "
            f"{size / 1e6:.1f} MB)")
