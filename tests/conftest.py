"""Strict JAX for every test: float64, no implicit rank promotion, CPU only.

The suite compiles XLA's CPU code with LLVM at -O0 (``--xla_backend_optimization_level=0``) and
with XLA's legacy loop emitters instead of its newer fusion emitters
(``--xla_cpu_use_fusion_emitters=false``), both inherited by the CLI subprocesses the tests
start: the tests are compile-bound. -O0 cut the suite's wall time by 15-20 % (pytest 998 s at
-O3, 801 s and 847 s at -O0, this project's 2-core machine, the same day); the legacy emitters
compile the per-gait sweep kernel in 4.3 s instead of 7.5 s at -O0 and cut the suite from
834 s to 591 s (the same day). Neither ships: at -O3 the legacy emitters save little compile
time and run the shared sweep program 1.6 x slower (measured, 4c, 16 samples per phase).
The same XLA operations run; only the code generated for them differs, which moved float32
results in the last bit (≤ 2e-7 on the smoke sweep's metrics, measured) and float64 ones by
≤ 1.4e-14, far below every tolerance here, and the bit-for-bit comparisons compare runs compiled
alike. ``CRABGAIT_TEST_FULL_OPT=1 make test`` runs the suite as shipped (passes too).
"""

import os

import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
if not os.environ.get("CRABGAIT_TEST_FULL_OPT"):
    _flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in _flags:
        _flags += " --xla_backend_optimization_level=0"
    if "xla_cpu_use_fusion_emitters" not in _flags:
        _flags += " --xla_cpu_use_fusion_emitters=false"
    os.environ["XLA_FLAGS"] = _flags.strip()
# One persistent compilation cache for the session, shared with the CLI subprocesses the tests
# start: the same kernels are compiled once.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="crabgait-jax-cache-"))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])

import pytest  # noqa: E402

import crabgait_jax as cg  # noqa: E402


@pytest.fixture(scope="session")
def robot():
    return cg.load_robot("cr200")


@pytest.fixture(scope="session")
def robot32():
    return cg.load_robot("cr200", dtype="float32")
