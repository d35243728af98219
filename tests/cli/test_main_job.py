"""The README's first command: the main job on the embedded default config, and the demo."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest


@pytest.mark.slow
def test_main_job_default_sweep(tmp_path):
    """`make run` runs `crabgait sweep default --out results/default`; the same command here."""
    out = tmp_path / "default"
    # at the shipped optimisation level and emitters, not the suite's (tests/conftest.py), as `make run`
    # compiles it: -O0 saves 4 s of compile here but runs the 4608 sets 6 x slower (measured, the
    # sweep alone: compile 10.8 s / run 18.0 s at -O0, 15.0 s / 2.8 s shipped; this test 30.7 s
    # against 25.3 s)
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                     if not f.startswith(("--xla_backend_optimization_level", "--xla_cpu_use_fusion_emitters")))
    env = {**os.environ, "XLA_FLAGS": flags}
    p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "sweep", "default", "--out", str(out)],
                       capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "4608 parameter sets (6 gaits x 768)" in p.stdout
    table = [ln for ln in p.stdout.splitlines() if re.match(r"^(5d|5c|4d|4c|3d|3c)\s+\d+", ln)]
    assert len(table) == 6, p.stdout
    s = json.loads((out / "summary.json").read_text())
    assert s["N"] == 4608 and all(s["best_feasible"][g] is not None for g in ("5d", "5c", "4d", "4c", "3d", "3c"))
    z = np.load(out / "results.npz")
    assert z["speed"].shape == (4608,) and z["stride"].shape == (4608,) and z["body_height"].shape == (4608,)
    # the continuous tripod is the fastest feasible gait, as the paper's conclusion expects
    best = {g: b["speed"] for g, b in s["best_feasible"].items()}
    assert max(best, key=best.get) == "3c"
    assert len(list((out / "heatmaps").glob("*.png"))) == 48 and (out / "pareto.png").exists()
    # the contact verdict: in the results, the summary and the table; the default current's
    # sets need far less than the friction there is (μ ≈ 0.1 of 0.6)
    assert np.all(z["mu_required_max"][z["feasible"]] <= 0.6) and np.all(z["torque_ratio_max"][z["feasible"]] <= 1)
    assert np.all(z["joint_lag_max"][z["feasible"]] <= np.radians(5.0))
    assert s["verdict"]["kind"] == "contact" and s["verdict"]["friction"] == 0.6
    # the servo lag admits sets whose planned joint speeds pass their limits for a moment
    assert sum(s["verdict"]["accepted_by_contact"].values()) > 0, s["verdict"]
    assert "mu_required  torque_ratio  lag [deg]" in p.stdout
    # running it again resumes: nothing is recomputed
    p2 = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "sweep", "default", "--out", str(out)],
                        capture_output=True, text=True, env=env)
    assert p2.returncode == 0 and "0 of 6 chunks computed (6 resumed)" in p2.stdout, p2.stdout


def test_demo(tmp_path):
    p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "demo", "--out", str(tmp_path)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "leg 1 (L1): x=+1.2398 y=+0.9898 z=-0.6000" in p.stdout
    m = re.search(r"max foot error ([0-9.e+-]+) m, reachable ([0-9.]+) %", p.stdout)
    assert m and float(m.group(1)) < 1e-6 and float(m.group(2)) == 100.0
    assert (tmp_path / "cr200.xml").exists() and "24 joints, 6 foot sites" in p.stdout


def test_version():
    p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "--version"], capture_output=True, text=True)
    assert p.returncode == 0
    for pkg in ("crabgait_jax", "jax", "mujoco", "mujoco-mjx", "optax", "numpy", "matplotlib"):
        assert pkg in p.stdout
    p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "--help"], capture_output=True, text=True)
    for cmd in ("demo", "export-mjcf", "schedule", "simulate", "plot", "sweep", "optimize", "bench"):
        assert cmd in p.stdout


def test_the_program_ends_with_its_code_and_all_it_wrote(tmp_path):
    """``crabgait`` (``cli.entry``) ends without Python's teardown (``os._exit`` after flushing):
    every line it printed through a pipe, every file it wrote and its exit code are there, the
    same as with the normal exit (``CRABGAIT_CLEAN_EXIT=1``)."""
    import xml.etree.ElementTree as ET

    got = {}
    for clean in ("", "1"):
        env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # a buffered pipe
        env["CRABGAIT_CLEAN_EXIT"] = clean

        def cli(*args):
            return subprocess.run([sys.executable, "-m", "crabgait_jax.cli", *args], capture_output=True,
                                  text=True, env=env)

        sched = cli("schedule", "4c", "--json")
        assert sched.returncode == 0, sched.stderr[-2000:]
        mjcf = tmp_path / f"m{clean}.xml"
        exp = cli("export-mjcf", "--out", str(mjcf))
        assert exp.returncode == 0 and f"wrote {mjcf}" in exp.stdout, exp.stderr[-2000:]
        assert ET.parse(mjcf).getroot().tag == "mujoco"
        bad = cli("sweep", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o"))
        assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
        got[clean] = (json.loads(sched.stdout), mjcf.read_bytes(), bad.stderr)
    assert got[""] == got["1"]


def test_the_normal_exit_is_kept_while_a_thread_still_works(monkeypatch):
    """``cli.entry`` ends at once (``os._exit``) only when no thread but daemons is left: a
    compile an error cut short (its compile-cache entry is written non-atomically) gets the
    normal exit, which waits for it."""
    import threading

    from crabgait_jax import cli

    def fake_exit(code):
        raise RuntimeError(f"os._exit({code})")

    monkeypatch.setattr(cli, "main", lambda: 3)
    monkeypatch.setattr(cli.os, "_exit", fake_exit)
    monkeypatch.delenv("CRABGAIT_CLEAN_EXIT", raising=False)
    monkeypatch.delenv("CRABGAIT_COORDINATOR", raising=False)
    # the threads entry() sees, whatever runs this test (pytest-xdist's own threads included)
    main_thread, daemon = threading.main_thread(), threading.Thread(target=lambda: None, daemon=True)
    stop = threading.Event()
    worker = threading.Thread(target=stop.wait, daemon=False)
    worker.start()
    try:
        if sys.gettrace() is None and sys.getprofile() is None and "coverage" not in sys.modules:
            monkeypatch.setattr(threading, "enumerate", lambda: [main_thread, daemon])
            with pytest.raises(RuntimeError, match=r"os._exit\(3\)"):
                cli.entry()
        monkeypatch.setattr(threading, "enumerate", lambda: [main_thread, daemon, worker])
        with pytest.raises(SystemExit) as e:
            cli.entry()
        assert e.value.code == 3
    finally:
        stop.set()
        worker.join()
