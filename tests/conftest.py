"""Strict JAX for every test: float64, no implicit rank promotion, CPU only, one persistent
compilation cache for the session (shared with the CLI subprocesses the tests start).

The suite's process compiles XLA's CPU code at LLVM -O0 with XLA's loop emitters
(``--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false``), inherited by the
subprocesses: the tests are compile-bound, and these settings compile the sweep kernels in about
half the time. The same XLA operations run; only the machine code differs, which can move float
results in the last place, far below every tolerance here (the bit-for-bit comparisons compare
runs compiled alike). The end-to-end tests of the main job and the benchmark strip these flags
and run the shipped settings; ``CRABGAIT_TEST_FULL_OPT=1`` runs the whole suite at them.
"""

import os
import sys
import tempfile
from pathlib import Path

# the tests mirror the packages in folders; their shared helpers (tests/helpers.py) sit here
sys.path.insert(0, str(Path(__file__).resolve().parent))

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
