"""The rows of ``crabgait bench`` that need fresh interpreters: device scaling, time to the first
answer (cold and warm compile cache), and the physics replay's throughput."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


_SCALING_SCRIPT = r"""
import json, os, resource, sys, time
if os.environ.get("CRABGAIT_BENCH_CPUS"):  # pinned before JAX starts its thread pools
    os.sched_setaffinity(0, {int(c) for c in os.environ["CRABGAIT_BENCH_CPUS"].split(",")})
from crabgait_jax.sweep import parse_sweep_config, run_sweep
n, out, spp = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
cfg = parse_sweep_config({"gaits": ["4c"], "samples_per_phase": spp, "chunk_size": 65536,
    "kernel": "per_gait", "sampling": "random", "num_samples": n, "seed": 0,
    "fixed": {"current_speed": 0.5, "current_direction_deg": 180.0},
    "axes": {"stride": {"start": 0.05, "stop": 0.6}, "body_height": {"start": 0.5, "stop": 0.75}}}, "bench")
t0 = time.perf_counter()
s = run_sweep(cfg, out, overwrite=True, progress=False)
wall = time.perf_counter() - t0
def peak_rss_mb():
    # VmHWM: this process image's own high-water mark (ru_maxrss survives execve, so after a
    # vfork/exec it can report the parent's peak instead)
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
print(json.dumps({"n": n, "seconds": wall, "run_s": s["run_s"], "compile_s": sum(s["compile_s"].values()),
                  "peak_rss_mb": peak_rss_mb(), "devices": s["devices"]}))
"""


def _xla_flags(*extra: str) -> str:
    """The caller's ``XLA_FLAGS`` without a forced host device count (each run chooses its own),
    followed by ``extra``: the bench's fresh interpreters compile with the caller's other flags."""
    kept = [f for f in os.environ.get("XLA_FLAGS", "").split()
            if not f.startswith("--xla_force_host_platform_device_count")]
    return " ".join(kept + list(extra))


def _set_xla_flags(env: dict) -> dict:
    """``env`` with :func:`_xla_flags` as its ``XLA_FLAGS`` (none when that is empty)."""
    env.pop("XLA_FLAGS", None)
    if _xla_flags():
        env["XLA_FLAGS"] = _xla_flags()
    return env


def _scaling_run(n, spp, extra_env=None, cache_dir=None, cores=None):
    """One sweep of ``n`` random sets in a fresh interpreter; ``cores``: the CPU ids it is pinned
    to (``sched_setaffinity`` before JAX starts)."""
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    if cache_dir:  # the runs share compiled kernels (their compile time is excluded anyway)
        env["JAX_COMPILATION_CACHE_DIR"] = str(cache_dir)
    _set_xla_flags(env)
    env.pop("CRABGAIT_BENCH_CPUS", None)
    if cores:
        env["CRABGAIT_BENCH_CPUS"] = ",".join(str(c) for c in cores)
    if extra_env:
        env.update(extra_env)
    with tempfile.TemporaryDirectory() as d:
        p = subprocess.run([sys.executable, "-c", _SCALING_SCRIPT, str(n), d, str(spp)],
                           capture_output=True, text=True, env=env)
    if p.returncode != 0:
        raise RuntimeError(f"scaling run n={n} failed: {p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


_OTHER_VALUES = {"period": 1.5, "lift": 0.15, "current_speed": 0.8}  # the "second sweep"


def bench_time_to_answer(quick: bool, log=print) -> dict:
    """What a user waits for: ``crabgait sweep`` as a fresh process with an empty compile cache
    (cold), then a sweep of other values with the same gaits and shapes (warm: the kernels come
    from the cache), wall time each and the compile / run split per gait. Quick: one gait of the
    smoke sweep; full: the default sweep (the main job)."""
    from ..io.config import config_dir, read_toml

    name = "smoke" if quick else "default"
    raw = read_toml(config_dir() / "sweeps" / f"{name}.toml")
    if quick:
        raw["gaits"] = raw["gaits"][-1:]
    other = {**raw, "fixed": {**raw.get("fixed", {}), **_OTHER_VALUES}}
    out = {"config": name, "gaits": list(raw["gaits"])}
    with tempfile.TemporaryDirectory(prefix="crabgait-bench-tta-") as d:
        env = _set_xla_flags({k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"})
        env.update(CRABGAIT_CACHE_DIR=str(Path(d) / "cache"), JAX_PLATFORMS="cpu")
        for label, cfg in (("cold", raw), ("warm", other)):
            path = Path(d) / f"{label}.toml"
            path.write_text(_to_toml(cfg))
            t0 = time.perf_counter()
            p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "sweep", str(path), "--out",
                                str(Path(d) / label), "--quiet"], capture_output=True, text=True, env=env)
            wall = time.perf_counter() - t0
            if p.returncode != 0:
                raise RuntimeError(f"time-to-answer sweep ({label}) failed: {p.stderr[-2000:]}")
            summ = json.loads((Path(d) / label / "summary.json").read_text())
            out[label] = {"wall_s": wall, "sweep_wall_s": summ["wall_s"], "run_s": summ["run_s"],
                          "compile_s": sum(summ["compile_s"].values()),
                          "compile_s_per_gait": summ["compile_s"]}
            log(f"  {label}: {wall:.1f} s wall (compile {out[label]['compile_s']:.1f} s, run "
                f"{summ['run_s']:.2f} s)")
        if not quick:  # (quick: the sweep only; the optimiser's CLI has its own test)
            out["optimize"] = _optimize_time_to_answer(Path(d), env, log)
    return out


def _optimize_time_to_answer(d: Path, env: dict, log=print) -> dict:
    """``crabgait optimize`` as a fresh process: the speed config restricted to one gait (3c) with
    an empty compile cache of its own (cold), then with other fixed values (warm). Process wall
    time, and the optimiser's own wall / compile / steps / polish / best-run seconds (the rest is
    starting Python and JAX, writing the files and the plot)."""
    from ..io.config import config_dir, read_toml

    name = "speed"
    raw = read_toml(config_dir() / "optimize" / f"{name}.toml")
    raw.pop("gait", None)
    raw["gaits"] = ["3c"]
    other = {**raw, "fixed": {**raw.get("fixed", {}), "current_speed": 0.8}}
    env = {**env, "CRABGAIT_CACHE_DIR": str(d / "optimize-cache")}
    out = {"config": name, "gaits": list(raw.get("gaits", [raw.get("gait")])),
           "starts": raw.get("starts"), "steps": raw.get("steps")}
    for label, cfg in (("cold", raw), ("warm", other)):
        path = d / f"optimize-{label}.toml"
        path.write_text(_to_toml(cfg))
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "optimize", str(path), "--out",
                            str(d / f"optimize-{label}"), "--quiet"], capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t0
        if p.returncode not in (0, 1):
            raise RuntimeError(f"time-to-answer optimize ({label}) failed: {p.stderr[-2000:]}")
        r = next(iter(json.loads((d / f"optimize-{label}" / "best.json").read_text())["results"].values()))
        out[label] = {"wall_s": wall, "optimizer_wall_s": r["wall_s"],
                      **{k: r[k] for k in ("compile_s", "steps_s", "polish_s", "best_run_s")}}
        log(f"  optimize {label}: {wall:.1f} s wall (optimiser {r['wall_s']:.1f} s: compile "
            f"{r['compile_s']:.1f} s, steps {r['steps_s']:.1f} s, polish {r['polish_s']:.1f} s, "
            f"best run {r['best_run_s']:.1f} s)")
    return out


def bench_replay(quick: bool, log=print) -> dict:
    """Physics replay throughput, simulated seconds × worlds per wall second, MuJoCo C
    (``mujoco.rollout`` threads) against MJX (``vmap`` over worlds) at 1, 16 and 256 worlds, on
    one nominal 3c plan (1.2 s: 0.2 s settling and the first second of the walk), loads every
    10 ms. Each size runs once to compile (MJX: its scan; C: the load function) and is timed on
    the second run; beside it, the limit of this CPU: bare ``mujoco.rollout`` of the same model,
    worlds, start states and servo targets in one call, no water loads (``mujoco_bare_sim_s_per_s``,
    and the replay's share of it, ``mujoco_vs_bare``). ``quick``: MuJoCo C at 1 and 16 worlds only
    (MJX compiles for ≈ 30 s per size)."""
    import jax.numpy as jnp

    from ..model.dynamics import load_dynamics
    from ..physics.replay import HOLD_STEPS, Plan, ReplayModel, plan_from_run, replay
    from ..model.robot import load_robot
    from ..engine.run import Segment, simulate_run
    from ..gait.trajectory import gait_params

    robot = load_robot("cr200")
    gp = gait_params(stride=[0.3, 0.0], period=2.0, lift=0.2, body_height=0.6, dtype=jnp.float32)
    run = simulate_run(robot.astype("float32"), [Segment("walk", gp, "3c", "straight", 1)], 8)
    full = plan_from_run(run.arrays, (0.5, 3.0))
    keep = full.t <= 1.0 + 1e-9
    plan = Plan(full.t[keep], full.q[keep], full.body_pose[keep], full.contact[keep],
                full.feet_ground[keep], full.current_speed, full.current_direction)
    settle = 0.2
    model = ReplayModel(robot, load_dynamics("cr200"))
    worlds = [1, 16] if quick else [1, 16, 256]
    backends = ["mujoco"] if quick else ["mujoco", "mjx"]
    rows = []
    for w in worlds:
        row = {"worlds": w, "simulated_s_per_world": settle + plan.duration}
        for b in backends:
            replay(model, [plan] * w, b, settle_s=settle)  # compiles
            t0 = time.perf_counter()
            out = replay(model, [plan] * w, b, settle_s=settle)
            wall = time.perf_counter() - t0
            row[f"{b}_wall_s"] = wall
            row[f"{b}_sim_s_per_s"] = w * (settle + plan.duration) / wall
            row[f"{b}_slip_max"] = float(out[0]["slip_max"])
        row["mujoco_bare_sim_s_per_s"] = _bare_rollout(model, plan, w, settle)
        row["mujoco_vs_bare"] = row["mujoco_sim_s_per_s"] / row["mujoco_bare_sim_s_per_s"]
        if "mjx_sim_s_per_s" in row:
            row["mujoco_vs_mjx"] = row["mujoco_sim_s_per_s"] / row["mjx_sim_s_per_s"]
        rows.append(row)
        log(f"  {w} worlds: " + ", ".join(f"{b} {row[f'{b}_sim_s_per_s']:.3g} sim-s/s" for b in backends))
    return {"rows": rows, "timestep_s": model.dt, "load_update_s": HOLD_STEPS * model.dt,
            "mjx": "mjx" in backends}


def _bare_rollout(model, plan, worlds: int, settle: float) -> float:
    """Simulated seconds × worlds per wall second of one bare ``mujoco.rollout`` call (threads
    as the replay's) over the replay's steps: its start states and servo targets, no water loads,
    no Python between steps (timed on the second call)."""
    import mujoco
    from mujoco import rollout

    from ..physics.replay import _ctrl_table, initial_states

    m = model.mj
    n = int(round((settle + plan.duration) / m.opt.timestep))
    ctrl, _ = _ctrl_table(model, [plan] * worlds, settle, n)
    state = initial_states(m, np.stack([model.initial_qpos(plan)] * worlds), ctrl[:, 0])
    nthread = max(1, min(worlds, os.cpu_count() or 1))
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    with rollout.Rollout(nthread=nthread) as ro:
        ro.rollout([m] * worlds, datas, state, ctrl, nstep=n)
        t0 = time.perf_counter()
        ro.rollout([m] * worlds, datas, state, ctrl, nstep=n)
        wall = time.perf_counter() - t0
    return worlds * n * m.opt.timestep / wall


def _to_toml(d: dict, prefix: str = "") -> str:
    """A sweep config dict as TOML (scalars, lists of scalars and nested tables)."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    lines = [f"{k} = {val(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for k, v in d.items():
        if isinstance(v, dict):
            lines += ["", f"[{prefix}{k}]", _to_toml(v, f"{prefix}{k}.")]
    return "\n".join(lines)
