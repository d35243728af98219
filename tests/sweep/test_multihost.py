"""Multi-host for real: two processes with ``jax.distributed.initialize`` on localhost (CPU,
gloo collectives), as `crabgait sweep` runs them on N hosts."""

import os
import signal
import socket
import subprocess
import sys
import time
import pytest

from helpers import assert_same_bits as _same
from helpers import results as _results
from helpers import tiny_sweep


def _port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env(tmp_path, **kw):
    # a compile cache of its own (the suite's -O0 flags kept: 64 s alone against 86 s at the
    # shipped level): JAX writes a cache entry in place (no lock unless the cache has a size
    # limit), and a pair that shared the suite's cache aborted once in CI while other tests wrote
    # the same kernel (the likely cause; not reproduced alone)
    env = {k: v for k, v in os.environ.items() if not k.startswith("CRABGAIT_")}
    env.update(CRABGAIT_CACHE_DIR=str(tmp_path / "cache"), JAX_PLATFORMS="cpu", **kw)
    return env


def _start(tmp_path, out, port, pid, **kw):
    env = _env(tmp_path, CRABGAIT_COORDINATOR=f"localhost:{port}", CRABGAIT_NUM_PROCESSES="2",
               CRABGAIT_PROCESS_ID=str(pid), **kw)
    return subprocess.Popen([sys.executable, "-m", "crabgait_jax.cli", "sweep", str(tmp_path / "t.toml"),
                             "--out", str(out), "--quiet"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _pair(tmp_path, out, **kw):
    port = _port()
    procs = [_start(tmp_path, out, port, i, **kw) for i in (0, 1)]
    return procs


@pytest.mark.slow
@pytest.mark.heavy
def test_two_processes_match_one_and_a_killed_peer_never_hangs(tmp_path):
    (tmp_path / "t.toml").write_text(tiny_sweep())
    one = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "sweep", str(tmp_path / "t.toml"),
                          "--out", str(tmp_path / "one"), "--quiet"], env=_env(tmp_path),
                         capture_output=True, text=True)
    assert one.returncode == 0, one.stderr[-2000:]
    # 1. two processes give the single-process result bit for bit
    procs = _pair(tmp_path, tmp_path / "two")
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    assert "on 2 device(s)" in outs[0][0] and "process 1:" in outs[1][0], outs
    _same(_results(tmp_path / "one"), _results(tmp_path / "two"))
    # 2. one process killed mid-sweep: the other exits non-zero within a minute, never hangs
    out = tmp_path / "killed"
    procs = _pair(tmp_path, out, CRABGAIT_CHUNK_PAUSE="1.0", CRABGAIT_HEARTBEAT_S="5")
    t0 = time.time()
    while time.time() - t0 < 240 and not list((out / "checkpoint").glob("*.json")):
        assert procs[0].poll() is None and procs[1].poll() is None, procs[0].communicate()
        time.sleep(0.05)
    procs[1].send_signal(signal.SIGKILL)
    t_kill = time.time()
    try:
        procs[0].communicate(timeout=60)
    except subprocess.TimeoutExpired:
        procs[0].kill()
        raise AssertionError("the surviving process hung after its peer was killed")
    assert procs[0].returncode != 0
    assert time.time() - t_kill < 60
    procs[1].communicate()
    done = len(list((out / "checkpoint").glob("*.json")))
    assert 1 <= done < 3, done
    # 3. rerunning both finishes the sweep, identical, recomputing only what was missing
    procs = _pair(tmp_path, out)
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    assert f"{3 - done} of 3 chunks computed ({done} resumed)" in outs[0][0], outs[0][0]
    _same(_results(tmp_path / "one"), _results(out))
