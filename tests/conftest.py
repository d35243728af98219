"""Strict JAX for every test: float64, no implicit rank promotion, CPU only."""

import os

import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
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
