"""The persistent compilation cache and the platform choice, through the CLI in subprocesses
(both must be applied before JAX starts a backend, which only a fresh process shows)."""

import os
import subprocess
import sys

import numpy as np
import pytest
from helpers import tiny_sweep

def _env(**kw):
    env = {k: v for k, v in os.environ.items()
           if k not in ("CRABGAIT_CACHE_DIR", "JAX_COMPILATION_CACHE_DIR", "JAX_PLATFORMS")}
    env.update(kw)
    return env


def _cli(args, env):
    return subprocess.run([sys.executable, "-m", "crabgait_jax.cli", *args], capture_output=True,
                          text=True, env=env)


def _entries(d):
    return sorted(p.name for p in d.glob("*") if p.is_file())


@pytest.mark.slow
@pytest.mark.heavy
def test_cached_executable_gives_the_bits_of_a_fresh_compile(tmp_path):
    cache = tmp_path / "cache"
    env = _env(CRABGAIT_CACHE_DIR=str(cache))
    for name, stride in (("a", "start = 0.1\nstop = 0.5\nnum = 4"), ("b", "values = [0.15, 0.35, 0.45]")):
        (tmp_path / f"{name}.toml").write_text(tiny_sweep(stride, chunk_size=7))
    cold = _cli(["sweep", str(tmp_path / "a.toml"), "--out", str(tmp_path / "cold"), "--quiet"], env)
    assert cold.returncode == 0, cold.stderr[-2000:]
    kept = _entries(cache)
    assert kept, "the sweep kernel was not written to the cache"
    assert f"compile cache: {cache} ({len(kept)} entries" in cold.stdout
    warm = _cli(["sweep", str(tmp_path / "a.toml"), "--out", str(tmp_path / "warm"), "--quiet"],
                {**env, "JAX_LOG_COMPILES": "1"})
    # the program readied beside the store's opening (sweep._prepare_shared) is the one the
    # sweep's calls use: lowered once, loaded from the cache once
    assert warm.stderr.count("Compiling jit(call)") == 1, warm.stderr[-3000:]
    assert warm.stderr.count("Persistent compilation cache hit for 'jit_call'") == 1, warm.stderr[-3000:]
    fresh = _cli(["sweep", str(tmp_path / "a.toml"), "--out", str(tmp_path / "fresh"), "--quiet",
                  "--no-cache"], env)
    assert warm.returncode == 0 and fresh.returncode == 0, warm.stderr[-2000:] + fresh.stderr[-2000:]
    assert "compile cache: off" in fresh.stdout
    # other axis values, the same gait and shapes: nothing new is compiled
    other = _cli(["sweep", str(tmp_path / "b.toml"), "--out", str(tmp_path / "other"), "--quiet"], env)
    assert other.returncode == 0, other.stderr[-2000:]
    assert _entries(cache) == kept
    traced = sorted((cache / "kernels").glob("*.jaxexport"))  # the traced kernel, kept too
    assert len(traced) == 1
    with np.load(tmp_path / "cold" / "results.npz") as a, np.load(tmp_path / "warm" / "results.npz") as b, \
            np.load(tmp_path / "fresh" / "results.npz") as c:
        for k in a.files:
            if k == "meta":
                continue
            assert a[k].tobytes() == b[k].tobytes() == c[k].tobytes(), k


def test_version_shows_platform_and_cache(tmp_path):
    p = _cli(["--version"], _env(CRABGAIT_CACHE_DIR=str(tmp_path / "c")))
    assert p.returncode == 0
    assert "platform: cpu" in p.stdout and f"compile cache: {tmp_path / 'c'}" in p.stdout
    assert "compile cache: off" in _cli(["--no-cache", "--version"], _env()).stdout
    assert "compile cache: off" in _cli(["--version"], _env(CRABGAIT_CACHE_DIR="off")).stdout


def test_platform_choice_applies_after_the_package_imported_jax():
    code = ("import crabgait_jax, jax\n"  # the package imports JAX before the CLI sets it up
            "from crabgait_jax.cli.common import _setup_jax\n"
            "_setup_jax(False)\n"
            "print(jax.config.jax_platforms, jax.default_backend())\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env=_env(CRABGAIT_PLATFORM="cpu", CRABGAIT_CACHE_DIR="off"))
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split() == ["cpu", "cpu"]


def test_platform_that_is_not_here_is_one_line(tmp_path):
    import jax
    import pytest

    if any(d.platform == "tpu" for d in jax.devices()):
        pytest.skip("the check needs a platform this machine lacks")
    for value, needle in (("tpu", "no such JAX backend here"), ("bogus", "expected one of")):
        p = _cli(["demo", "--out", str(tmp_path)], _env(CRABGAIT_PLATFORM=value, CRABGAIT_CACHE_DIR="off"))
        assert p.returncode == 2, p.stderr[-2000:]
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0] and value in lines[0], p.stderr
