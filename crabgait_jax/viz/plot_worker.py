"""Plot workers: Python processes that draw a sweep's maps beside it.

A sweep's pictures cost more than its warm computation: importing matplotlib (≈ 1 s) and drawing
the default sweep's 30 heatmaps and Pareto front (≈ 1.7 s), on one core, after the last gait.
:class:`PlotWorkers` starts its processes when the sweep starts, so their matplotlib import runs
beside JAX's start-up and the computation, and splits the drawing between them. They import
:mod:`crabgait_jax.viz.plots` without JAX (the package's public names load lazily) and run only the
functions of that module, by name, on arrays the sweep sends them (``pickle`` over a pipe).
Anything a worker cannot do — it did not start, died, or raised — is drawn in this process
instead, so the files are the same either way (the same code draws them: tested pixel for pixel).
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

__all__ = ["PlotWorkers", "serve"]

_BOOT = "from crabgait_jax.viz.plot_worker import serve; serve()"


def serve():
    """The worker's loop: import the plots, say so, then answer ``(function name, args, kwargs)``
    requests from stdin with ``("ok", result)`` or ``("error", message)`` until stdin closes."""
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # the pipe carries the replies only
    try:  # the lowest priority: the import takes only cores the sweep leaves idle
        os.nice(int(os.environ.get("CRABGAIT_PLOT_NICE", "19")))
    except (OSError, AttributeError, ValueError):
        pass
    try:
        from ..viz import plots
    except Exception as e:  # noqa: BLE001 (matplotlib missing or broken: the sweep draws itself)
        pickle.dump(("error", f"{type(e).__name__}: {e}"), out)
        out.flush()
        return
    pickle.dump(("ready", os.getpid()), out)
    out.flush()
    while True:
        try:
            name, args, kwargs = pickle.load(inp)
        except EOFError:
            return
        try:
            reply = ("ok", getattr(plots, name)(*args, **kwargs))
        except Exception as e:  # noqa: BLE001 (reported to the sweep, which draws it itself)
            reply = ("error", f"{type(e).__name__}: {e}")
        pickle.dump(reply, out)
        out.flush()


class PlotWorkers:
    """``n`` plot worker processes (none when ``n`` is 0 or they cannot start). :meth:`run` runs
    :mod:`crabgait_jax.viz.plots` functions on them; :meth:`close` (or leaving a ``with`` block) ends
    them."""

    def __init__(self, n: int):
        self.procs = []
        self._ready_state = {}  # pid -> whether the worker imported the plots
        pkg_root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([pkg_root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        for _ in range(max(int(n), 0)):
            try:
                self.procs.append(subprocess.Popen([sys.executable, "-c", _BOOT], stdin=subprocess.PIPE,
                                                   stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                                   env=env))
            except OSError:
                break

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def run(self, tasks: list) -> list:
        """Each task ``(plots function name, args, kwargs)``, task ``i`` on worker ``i mod n``;
        returns their results in order. A task whose worker is missing, dead or raised runs in this
        process (and raises here if it fails here too)."""
        results = [None] * len(tasks)
        local = []
        sent = []  # (task index, worker) in the order sent
        alive = [p for p in self.procs if self._ready(p)]
        for i, t in enumerate(tasks):
            if not alive:
                local.append(i)
                continue
            p = alive[i % len(alive)]
            try:
                pickle.dump(t, p.stdin)
                p.stdin.flush()
                sent.append((i, p))
            except (OSError, pickle.PicklingError):
                local.append(i)
        for i, p in sent:
            try:
                status, value = pickle.load(p.stdout)
            except Exception:  # noqa: BLE001 (a worker that died: drawn here)
                status, value = "error", "worker ended"
            if status == "ok":
                results[i] = value
            else:
                local.append(i)
        if local:
            from . import plots  # (only then: its import is what the workers spare this process)
        for i in sorted(local):
            name, args, kwargs = tasks[i]
            results[i] = getattr(plots, name)(*args, **kwargs)
        return results

    def _ready(self, p) -> bool:
        """Wait for worker ``p``'s import; ``False`` when it ended or failed to import the plots."""
        if p.pid not in self._ready_state:
            try:
                status, _ = pickle.load(p.stdout)
                self._ready_state[p.pid] = status == "ready"
            except Exception:  # noqa: BLE001
                self._ready_state[p.pid] = False
        return self._ready_state[p.pid]

    def close(self):
        """End the workers. Every file they drew was written before its reply came back, so they
        are killed rather than left to tear matplotlib down (0.2 s measured)."""
        for p in self.procs:
            for f in (p.stdin, p.stdout):
                try:
                    f.close()
                except OSError:
                    pass
            p.kill()
        for p in self.procs:
            p.wait()
        self.procs = []
