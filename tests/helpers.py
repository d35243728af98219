"""Shared by the tests that run sweeps in subprocesses: a tiny one-gait sweep and result checks."""

import numpy as np

# the suite's XLA_FLAGS (conftest: LLVM -O0) without a forced device count, followed by extra
# flags: for subprocesses that set their own, so that every run of one comparison compiles alike
from crabgait_jax.bench.processes import _xla_flags as xla_flags  # noqa: F401


def tiny_sweep(stride="start = 0.1\nstop = 0.5\nnum = 5", heights="[0.5, 0.6]", chunk_size=4) -> str:
    """A one-gait (3c), four-samples-per-phase sweep TOML: the cheapest real kernel."""
    return (f'robot = "cr200"\ngaits = ["3c"]\nsamples_per_phase = 4\nchunk_size = {chunk_size}\n'
            f"[fixed]\nperiod = 2.0\nlift = 0.2\n[axes.stride]\n{stride}\n"
            f"[axes.body_height]\nvalues = {heights}\n")


def results(d) -> dict:
    """A sweep folder's results.npz, without its meta."""
    with np.load(d / "results.npz") as z:
        return {k: z[k] for k in z.files if k != "meta"}


def assert_same_bits(a: dict, b: dict):
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].tobytes() == b[k].tobytes(), k
