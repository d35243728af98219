"""Strict JAX for every test: float64, no implicit rank promotion, CPU only."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import pytest  # noqa: E402

import crabgait_jax as cg  # noqa: E402


@pytest.fixture(scope="session")
def robot():
    return cg.load_robot("cr200")


@pytest.fixture(scope="session")
def robot32():
    return cg.load_robot("cr200", dtype="float32")
