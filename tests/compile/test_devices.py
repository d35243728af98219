"""One rule for the device single-device work runs on (crabgait_jax.compile.devices): JAX's default
device, else the first — the optimiser, its best run's programs (also from its thread) and the
stored run programs all commit their inputs there."""

import os
import subprocess
import sys

import jax
import pytest

from crabgait_jax.compile.devices import default_device, in_thread_on_device


def test_default_device_is_jax_default_or_the_first():
    first = jax.devices()[0]
    assert jax.config.jax_default_device is None
    assert default_device() == first
    cpu = jax.devices("cpu")[0]
    with jax.default_device("cpu"):  # a platform name: its first device
        assert default_device() == cpu
    setting = lambda: jax.config.jax_default_device  # noqa: E731
    for want in (cpu, "cpu"):
        with jax.default_device(want):
            assert default_device() == cpu
            # another thread sees the caller's very setting (a jax.default_device context is
            # thread-local, and the setting is part of jit's cache key)
            assert in_thread_on_device(setting).result() == want
            assert in_thread_on_device(default_device).result() == cpu
    assert in_thread_on_device(setting).result() is None
    assert in_thread_on_device(default_device).result() == first


_SCRIPT = r"""
import copy, sys
import jax
import numpy as np
jax.config.update("jax_enable_x64", True)  # the smoke config's float64, as the CLI sets it
from crabgait_jax.io.config import config_dir, read_toml
from crabgait_jax.optimize import optimize_gait, parse_optimize_config

raw = read_toml(config_dir() / "optimize" / "smoke.toml")
raw["steps"] = 2
cfg = parse_optimize_config(copy.deepcopy(raw), "smoke.toml")
seen = []
put = jax.device_put


def spy(x, device=None, *args, **kwargs):  # every placement on the path that names a device
    if device is not None:  # (None: uncommitted, such as the robot's constants, which follow)
        seen.append(device)
    return put(x, device, *args, **kwargs)


jax.device_put = spy
d1 = jax.devices()[1]
with jax.default_device(d1):
    r = optimize_gait(cfg, "3c")
assert np.isfinite(r["speed"]) and r["run"]["q"].shape[1:] == (6, 4), r["speed"]
assert seen and all(d == d1 for d in seen), sorted({str(d) for d in seen})
print("placements", len(seen))
# the same problem on another device in the same process: the forward-mode step is compiled ahead
# of time for its inputs' device, so the kept compiled functions are per device too
jax.device_put = put
raw["gradient"] = "forward"
fwd = parse_optimize_config(copy.deepcopy(raw), "smoke.toml")
with jax.default_device(d1):
    a = optimize_gait(fwd, "3c")
b = optimize_gait(fwd, "3c")
assert a["speed"] == b["speed"] and a["params"] == b["params"], (a["params"], b["params"])
print("both devices")
"""


@pytest.mark.slow
@pytest.mark.heavy
def test_optimiser_and_its_best_run_commit_to_the_default_device(tmp_path):
    """With two CPU devices and ``jax.default_device(devices[1])``, every input the optimiser,
    its kernel calls and its best run's stored programs (compiled in a thread) commit goes to
    device 1 — none to the first device; the same problem then solved on device 0 in the same
    process (the forward-mode step, compiled ahead of time) gives the same optimum."""
    env = {**os.environ, "JAX_NUM_CPU_DEVICES": "2", "JAX_PLATFORMS": "cpu"}
    p = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "placements" in p.stdout and "both devices" in p.stdout
