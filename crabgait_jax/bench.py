"""``crabgait bench``: side-by-side throughput in one run, as ratios and medians.

One *robot-sample* is one robot configuration at one time instant. Every JAX figure is measured
after a warm-up call (compile time is reported apart), as the median of several repeats, float32.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["run_bench"]


def _median_time(fn, repeats: int, min_time: float = 0.0, warmup: bool = True) -> float:
    if warmup:  # (compile; NumPy code has nothing to warm up)
        fn()
    ts = []
    t_all = time.perf_counter()
    while len(ts) < repeats or (time.perf_counter() - t_all < min_time and len(ts) < 50):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def _random_q(robot, n, seed=0):
    from .ik import sample_workspace_q

    return sample_workspace_q(robot, n, seed, dtype=np.float32)


def bench_fk(robot, n, repeats, loop_n):
    import jax
    import jax.numpy as jnp

    from . import _numpy_ref as ref
    from ._optional import require

    mujoco = require("mujoco", "the FK benchmark's MuJoCo rows")
    from .kinematics import forward_kinematics
    from .mjcf import _import_mjx, mjx_model

    mjx = _import_mjx()
    q = jnp.asarray(_random_q(robot, n))
    fk = jax.jit(lambda x: forward_kinematics(robot, x))
    t_cg = _median_time(lambda: fk(q).block_until_ready(), repeats)
    m, mx, qadr, sids = mjx_model(robot)
    d0 = mjx.make_data(mx)
    qadr_j = jnp.asarray(qadr)

    def one(qv):
        qpos = jnp.zeros_like(d0.qpos).at[qadr_j].set(qv.reshape(-1).astype(d0.qpos.dtype))
        return mjx.kinematics(mx, d0.replace(qpos=qpos)).site_xpos[sids]

    mj = jax.jit(jax.vmap(one))
    t_mjx = _median_time(lambda: mj(q).block_until_ready(), repeats)
    ref_out = np.asarray(fk(q))
    assert np.abs(np.asarray(mj(q)) - ref_out).max() < 1e-4
    d = mujoco.MjData(m)
    qn = np.asarray(q, np.float64)
    k = min(loop_n, n)

    def loop():
        for i in range(k):
            d.qpos[qadr] = qn[i].reshape(-1)
            mujoco.mj_kinematics(m, d)

    t_c = _median_time(loop, max(3, repeats // 2))
    rn = ref._np(robot)
    t_np = _median_time(lambda: ref.leg_points(rn, np.asarray(q)), repeats)
    return {"crabgait_per_s": n / t_cg, "mjx_per_s": n / t_mjx, "mujoco_c_per_s": k / t_c,
            "numpy_per_s": n / t_np, "batch": n, "mujoco_c_loop_samples": k}


def ik_targets(robot, n, seed=1, share=0.6):
    """``n`` robots' foot targets ``(n, 6, 3)`` (float64 NumPy) from random joint vectors drawn
    uniformly inside the middle ``share`` of every joint range: reachable within the limits by
    construction, and mostly off the IK rule's foot angle."""
    import jax
    import jax.numpy as jnp

    from .kinematics import foot_positions

    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(robot.q_min, np.float64), np.asarray(robot.q_max, np.float64)
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * share
    q = rng.uniform(mid - half, mid + half, (n, 6, 4))
    r64 = robot.astype(jnp.float64) if jax.config.jax_enable_x64 else robot
    return np.asarray(jax.jit(lambda x: foot_positions(r64, x))(jnp.asarray(q)), np.float64)


def ik_verdicts(n, seed=1):
    """The IK's verdicts on ``n`` robots of reachable targets (:func:`ik_targets`) and on the
    same targets moved 10 m away, in float64 (a subprocess: the bench itself runs float32):
    solved share (residual ≤ 1e-6 m and within the limits), false "reachable" flags (checked by
    forward kinematics and the limits), and the share of far targets flagged."""
    code = f"""
import json, jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from crabgait_jax import load_robot, solve_ik, forward_kinematics
from crabgait_jax.bench import ik_targets
r = load_robot("cr200")
t = jnp.asarray(ik_targets(r, {n}, {seed}))
out = {{}}
for name, tgt in (("reachable_targets", t), ("far_targets", t + 10.0)):
    res = solve_ik(r, tgt)
    err = jnp.linalg.norm(forward_kinematics(r, res.q) - tgt, axis=-1)
    inside = jnp.all((res.q >= r.q_min - 1e-9) & (res.q <= r.q_max + 1e-9), -1)
    true_ok = (err <= 1e-6) & inside
    out[name] = {{"flagged_reachable": float(jnp.mean(res.reachable)),
                  "solved_within_limits": float(jnp.mean(true_ok & res.reachable)),
                  "false_reachable": int(jnp.sum(res.reachable & ~true_ok))}}
print(json.dumps(out))
"""
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    out = json.loads(p.stdout.strip().splitlines()[-1])
    out.update(leg_targets=6 * n, dtype="float64", tolerance_m=1e-6, joint_share=0.6)
    return out


def bench_ik(robot, n, repeats, lm_iterations=30, lm_n=None):
    """The default ``solve_ik(robot, feet)`` (float32) against a generic jacfwd
    Levenberg-Marquardt on the same ``n`` robots of reachable targets (:func:`ik_targets`); the
    generic solver on the first ``lm_n`` of them (default all; it is 250-350 x slower, so the
    quick bench gives it a smaller batch of the same targets: its rate is per robot)."""
    import jax
    import jax.numpy as jnp

    from .ik import solve_ik
    from .kinematics import foot_positions

    targets = jnp.asarray(ik_targets(robot, n), robot.q_min.dtype)
    cg = jax.jit(lambda t: solve_ik(robot, t))
    t_cg = _median_time(lambda: cg(targets).q.block_until_ready(), repeats)
    res = cg(targets)
    err = jnp.linalg.norm(foot_positions(robot, res.q) - targets, axis=-1)
    conv_cg = float(jnp.mean((err < 1e-6) & res.reachable))
    # a generic Levenberg-Marquardt: jacfwd Jacobian of each leg's foot, minimum-norm damped steps
    def leg_fk(qi, leg):
        full = jnp.broadcast_to(robot.q_nominal.astype(qi.dtype), (6, 4)).at[leg].set(qi)
        return foot_positions(robot, full)[leg]

    def lm_leg(target, leg):
        def body(_, carry):
            qi, lam = carry
            e = leg_fk(qi, leg) - target
            J = jax.jacfwd(leg_fk)(qi, leg)
            A = J @ J.T + lam * jnp.eye(3, dtype=qi.dtype)
            dq = -J.T @ jnp.linalg.solve(A, e)
            qn = qi + dq
            better = jnp.sum((leg_fk(qn, leg) - target) ** 2) < jnp.sum(e**2)
            return jnp.where(better, qn, qi), jnp.where(better, lam * 0.3, lam * 3.0)

        q0 = robot.q_nominal[leg].astype(target.dtype)
        qf, _ = jax.lax.fori_loop(0, lm_iterations, body, (q0, jnp.asarray(1e-2, target.dtype)))
        return qf

    def lm(t):  # t (N, 6, 3): every leg of every robot, one copy of the solver (vmapped over the
        # leg index too: six unrolled copies compiled 6 x longer, ≈ 11 s of the quick bench at -O0)
        legs = jnp.arange(6)
        return jax.vmap(jax.vmap(lm_leg), in_axes=(0, None))(t, legs)

    lmj = jax.jit(lm)
    lm_n = n if lm_n is None else min(int(lm_n), n)
    lm_t = targets[:lm_n]
    # fewer repeats: the generic solver is 250-350 x slower (seconds per call of the full batch)
    t_lm = _median_time(lambda: lmj(lm_t).block_until_ready(), max(2, repeats // 3))
    ql = lmj(lm_t)
    err_lm = jnp.linalg.norm(foot_positions(robot, ql) - lm_t, axis=-1)
    conv_lm = float(jnp.mean(err_lm < 1e-6))
    return {"crabgait_per_s": n / t_cg, "generic_lm_per_s": lm_n / t_lm, "crabgait_converged": conv_cg,
            "generic_lm_converged": conv_lm, "batch": n, "generic_lm_batch": lm_n,
            "generic_lm_iterations": lm_iterations,
            "tolerance_m": 1e-6, "method": "solve_ik default (complete closed form)",
            "targets": "FK of random joints in the middle 60 % of every range"}


def _pipeline_inputs(n):
    rng = np.random.default_rng(2)
    return {"stride": rng.uniform(0.05, 0.6, n).astype(np.float32),
            "period": rng.uniform(1.0, 3.0, n).astype(np.float32),
            "lift": np.full(n, 0.2, np.float32),
            "body_height": rng.uniform(0.5, 0.75, n).astype(np.float32),
            "current_speed": rng.uniform(0.0, 1.0, n).astype(np.float32),
            "current_direction": np.full(n, np.pi, np.float32)}


def bench_pipeline(robot, schedule, n_sets, spp, repeats, loop_sets):
    """The sweep's own kernel (what ``crabgait sweep`` runs: calls of ``CALL_SETS`` sets, each a
    loop over vmapped sub-batches) against the NumPy pipeline and the per-sample loop."""
    import jax

    from . import _numpy_ref as ref
    from .params import PARAMS
    from .sweep import _KERNELS, BLOCK, CALL_SETS, SweepConfig, make_kernel

    n_sets = CALL_SETS * max(1, round(n_sets / CALL_SETS))  # whole kernel calls
    K = schedule.num_phases * spp
    x = _pipeline_inputs(n_sets)
    # every parameter an input, the rest at their defaults, as the sweep feeds its kernel
    flat = {k: x.get(k, np.full(n_sets, s.default, np.float32)) for k, s in PARAMS.items()}
    # the per-gait program: what sweeps above SHARED_MAX_SETS sets per gait run
    cfg = SweepConfig("cr200", (schedule.gait,), "straight", spp, CALL_SETS, {}, (), dtype="float32",
                      kernel="per_gait")
    # committed to the device, as the sweep's inputs are: the same program, so a sweep of these
    # shapes finds it in the compile cache
    blocks = [{k: jax.device_put(v[i:i + CALL_SETS], jax.devices()[0]) for k, v in flat.items()}
              for i in range(0, n_sets, CALL_SETS)]
    _KERNELS.clear()  # trace and compile from scratch
    t0 = time.perf_counter()
    lowered = make_kernel(robot, schedule, cfg, use_store=False).lower(blocks[0])
    t1 = time.perf_counter()
    kern = lowered.compile()
    t2 = time.perf_counter()
    compile_info = {"trace_lower_s": t1 - t0, "compile_s": t2 - t1,
                    "stablehlo_lines": lowered.as_text().count("\n"),
                    "samples_per_phase": spp, "sets_per_call": CALL_SETS}
    cost = kern.cost_analysis()
    # XLA's cost analysis counts a loop body once: the body is one vmapped sub-batch of BLOCK sets
    per_sample = {name: float(cost.get(key, float("nan"))) / (BLOCK * K)
                  for name, key in (("flops", "flops"), ("transcendentals", "transcendentals"),
                                    ("bytes_accessed", "bytes accessed"))}

    def run():
        return jax.block_until_ready([kern(blk) for blk in blocks])

    r0, w0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    t_cg = _median_time(run, repeats)
    r1, wall = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter() - w0
    # cores kept busy by one JAX device: the headroom a second device on the same cores can use
    cpu_per_wall = ((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)) / wall
    res = run()
    out = {k: np.concatenate([np.asarray(r[k]) for r in res]) for k in res[0]}

    def np_run(sl=slice(None)):
        return ref.pipeline(robot, schedule, spp, x["stride"][sl], x["period"][sl], x["lift"][sl],
                            x["body_height"][sl], x["current_speed"][sl], x["current_direction"][sl])

    t_np = _median_time(np_run, max(1, repeats // 2), warmup=False)  # quick: one call (≈ 1.1 s)
    o_np = np_run()
    agree = max(float(np.max(np.abs(np.asarray(out[k], np.float64) - o_np[k]))) for k in
                ("ssm_min", "ssm_fluid_min", "nesm_min", "force_angle_min", "nesm_fluid_min"))
    # the per-sample loop a MATLAB-style user writes: one parameter set, one time instant at a time
    k_loop = min(loop_sets, n_sets)

    def loop():
        r = ref._np(robot)
        for i in range(k_loop):
            sl = slice(i, i + 1)
            feet, body, _, contact = ref.trajectory(r, schedule, spp, x["stride"][sl], x["period"][sl],
                                                    x["lift"][sl], x["body_height"][sl])
            for k in range(K):
                fb = feet[:, k:k + 1] - body[:, k:k + 1, None, :]
                q, _ = ref.ik(r, fb)
                F, M, com, forces, points = ref.loads(r, q, body[:, k:k + 1], x["current_speed"][sl, None],
                                                      x["current_direction"][sl, None], parts=True)
                c = contact[k:k + 1][None]
                ref.margins(feet[:, k:k + 1], c, com, F, M, forces, points)

    t_loop = _median_time(loop, 3)
    shared = _bench_shared(robot, schedule, spp, blocks, repeats, out)
    return {"crabgait_per_s": n_sets * K / t_cg, "numpy_per_s": n_sets * K / t_np, "shared": shared,
            "shared_per_s": n_sets * K / shared.pop("seconds"),
            "loop_per_s": k_loop * K / t_loop, "parameter_sets": n_sets, "samples_per_set": K,
            "gait": schedule.gait, "loop_parameter_sets_timed": k_loop,
            "loop_extrapolation": f"timed {k_loop} sets x {K} samples; rate per robot-sample",
            "numpy_max_abs_difference": agree, "compile": compile_info,
            "kernel": f"the sweep kernel: calls of {CALL_SETS} sets, lax.map over vmapped sub-batches",
            "xla_cost_per_sample": per_sample, "cpu_per_wall": cpu_per_wall}


def _bench_shared(robot, schedule, spp, blocks, repeats, per_gait_out) -> dict:
    """The same sets through the shared program of the default sweep's six gaits (what sweeps up
    to ``SHARED_MAX_SETS`` sets per gait run): ``schedule``'s cycle padded to the longest gait's,
    margins on six feet with contact masks. Its compile time, the time of the sets (``seconds``)
    and the largest difference from the per-gait program's results ``per_gait_out``."""
    import jax

    from .sweep import _KERNELS, CALL_SETS, SweepConfig, load_sweep_config, make_kernel, shared_samples

    gaits = load_sweep_config("default").gaits
    cfg = SweepConfig("cr200", tuple(gaits), "straight", spp, CALL_SETS, {}, (), dtype="float32",
                      kernel="shared")
    _KERNELS.clear()
    t0 = time.perf_counter()
    fn = make_kernel(robot, schedule, cfg, use_store=False)
    kern = fn.lower(blocks[0]).compile()
    t_compile = time.perf_counter() - t0

    def run():
        return jax.block_until_ready([kern(blk, fn.stacked) for blk in blocks])

    t = _median_time(run, repeats)
    res = run()
    out = {k: np.concatenate([np.asarray(r[k]) for r in res]) for k in res[0]}
    diff = max(float(np.max(np.abs(np.asarray(out[k], np.float64) - np.asarray(per_gait_out[k], np.float64))))
               for k in out)
    return {"seconds": t, "compile_s": t_compile, "gaits": list(gaits),
            "samples_padded_to": shared_samples(cfg), "max_abs_difference_from_per_gait": diff}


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


def bench_transcendentals(n, repeats):
    """ns per float32 element of ``jnp``'s ``sin`` + ``cos``, ``arctan2`` and ``arccos`` against
    :mod:`crabgait_jax._fastmath`'s (what the hot path uses), and of ``exp`` and a multiply for scale."""
    import jax
    import jax.numpy as jnp

    from . import _fastmath as fm

    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.uniform(-0.99, 0.99, n).astype(np.float32))
    y = jnp.asarray(rng.uniform(-2.0, 2.0, n).astype(np.float32))
    fns = {"multiply": lambda a, b: a * b, "exp": lambda a, b: jnp.exp(a),
           "jnp_sin_cos": lambda a, b: (jnp.sin(b), jnp.cos(b)), "fast_sin_cos": lambda a, b: fm.sin_cos(b),
           "jnp_arctan2": jnp.arctan2, "fast_atan2": fm.atan2,
           "jnp_arccos": lambda a, b: jnp.arccos(a), "fast_arccos": lambda a, b: fm.arccos(a)}
    out = {}
    for name, f in fns.items():
        g = jax.jit(f)
        jax.block_until_ready(g(x, y))
        out[name + "_ns"] = 1e9 * _median_time(lambda g=g: jax.block_until_ready(g(x, y)), repeats) / n
    out["max_abs_error"] = {
        "sin_cos": float(max(np.max(np.abs(np.asarray(v, np.float64) - w(np.asarray(y, np.float64))))
                             for v, w in zip(fm.sin_cos(y), (np.sin, np.cos)))),
        "atan2": float(np.max(np.abs(np.asarray(fm.atan2(x, y), np.float64)
                                     - np.arctan2(np.asarray(x, np.float64), np.asarray(y, np.float64))))),
        "arccos": float(np.max(np.abs(np.asarray(fm.arccos(x), np.float64) - np.arccos(np.asarray(x, np.float64)))))}
    return out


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
    from .config import config_dir, read_toml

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
    from .config import config_dir, read_toml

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
    the second run. ``quick``: MuJoCo C at 1 and 16 worlds only (MJX compiles for ≈ 30 s per size)."""
    import jax.numpy as jnp

    from .dynamics import load_dynamics
    from .replay import HOLD_STEPS, Plan, ReplayModel, plan_from_run, replay
    from .robot import load_robot
    from .run import Segment, simulate_run
    from .trajectory import gait_params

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
        if "mjx_sim_s_per_s" in row:
            row["mujoco_vs_mjx"] = row["mujoco_sim_s_per_s"] / row["mjx_sim_s_per_s"]
        rows.append(row)
        log(f"  {w} worlds: " + ", ".join(f"{b} {row[f'{b}_sim_s_per_s']:.3g} sim-s/s" for b in backends))
    return {"rows": rows, "timestep_s": model.dt, "load_update_s": HOLD_STEPS * model.dt,
            "mjx": "mjx" in backends}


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


def run_bench(quick: bool, out_dir: str | Path, log=print) -> dict:

    from .gaits import get_schedule
    from .provenance import machine, versions
    from .robot import load_robot

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    robot = load_robot("cr200").astype("float32")
    sched = get_schedule("4c")
    if quick:
        sizes = dict(fk=2048, ik=2048, ik_lm=256, ik_verdicts=1024, sets=512, spp=4, rep=3, loop=2, loop_c=1000,
                     scaling=[500, 2000], scaling_spp=4, dev_n=2048, dev_rep=1, trans_n=1 << 18)
    else:
        sizes = dict(fk=65536, ik=4096, ik_lm=4096, ik_verdicts=4096, sets=4096, spp=16, rep=7, loop=5, loop_c=20000,
                     scaling=[1000, 10000, 100000, 1000000, 10000000], scaling_spp=4, dev_n=100000,
                     dev_rep=5, trans_n=1 << 20)
    res = {"quick": quick, "sizes": sizes}
    log("bench: FK ...")
    res["fk"] = bench_fk(robot, sizes["fk"], sizes["rep"], sizes["loop_c"])
    log("bench: IK ...")
    res["ik"] = bench_ik(robot, sizes["ik"], sizes["rep"], lm_n=sizes["ik_lm"])
    res["ik"]["verdicts"] = ik_verdicts(sizes["ik_verdicts"])
    v = res["ik"]["verdicts"]
    log(f"  IK verdicts (float64, {v['leg_targets']} leg targets): "
        f"{100 * v['reachable_targets']['solved_within_limits']:.3f} % solved within limits, "
        f"{v['reachable_targets']['false_reachable'] + v['far_targets']['false_reachable']} false 'reachable', "
        f"{100 * (1 - v['far_targets']['flagged_reachable']):.1f} % of 10 m targets flagged")
    log("bench: pipeline ...")
    res["pipeline"] = bench_pipeline(robot, sched, sizes["sets"], sizes["spp"], sizes["rep"], sizes["loop"])
    res["compile"] = res["pipeline"].pop("compile")  # the sweep kernel's, measured there
    res["compile_s"] = res["compile"]["compile_s"]
    import jax

    with tempfile.TemporaryDirectory(prefix="crabgait-bench-cache-") as tmp_cache:
        # the fresh interpreters use this process's compile cache when it has one (the CLI's, or
        # the caller's): the pipeline row's kernel compiled above is the scaling runs' program
        cache = jax.config.jax_compilation_cache_dir or tmp_cache
        log("bench: scaling ...")
        res["scaling"] = []
        for n in sizes["scaling"]:
            r = _scaling_run(n, sizes["scaling_spp"], cache_dir=cache)
            res["scaling"].append(r)
            log(f"  N = {n}: {r['seconds']:.1f} s ({r['run_s']:.1f} s run), peak RSS {r['peak_rss_mb']:.0f} MB")
        log("bench: devices ...")
        # at the pipeline's samples per phase, so that its CPU time / wall time is the headroom;
        # each a fresh interpreter, the four kinds interleaved, medians of dev_rep rounds
        two_flags = {"XLA_FLAGS": _xla_flags("--xla_force_host_platform_device_count=2")}
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        kinds = {"one": ({}, None), "two": (two_flags, None)}
        if len(cpus) >= 2:  # the same pair with one core per device: 1 device on 1 core, 2 on 2
            kinds.update(one_core=({}, cpus[:1]), two_cores=(two_flags, cpus[:2]))
        runs = {k: [] for k in kinds}
        for _ in range(sizes["dev_rep"]):
            for k, (env, cores) in kinds.items():
                runs[k].append(_scaling_run(sizes["dev_n"], sizes["spp"], env, cache_dir=cache,
                                            cores=cores)["run_s"])
        t = {k: float(np.median(v)) for k, v in runs.items()}
    per_core = None
    if "one_core" in t:
        per_core = {"one_device_one_core_s": t["one_core"], "two_devices_two_cores_s": t["two_cores"],
                    "speedup": t["one_core"] / max(t["two_cores"], 1e-9),
                    "one_device_all_cores_vs_one_core": t["one_core"] / max(t["one"], 1e-9)}
    res["devices"] = {"one_device_s": t["one"], "two_devices_s": t["two"], "n": sizes["dev_n"],
                      "samples_per_phase": sizes["spp"], "speedup": t["one"] / max(t["two"], 1e-9),
                      "headroom": (os.cpu_count() or 1) / max(res["pipeline"]["cpu_per_wall"], 1e-9),
                      "per_core": per_core, "repeats": sizes["dev_rep"], "runs_s": runs}
    log("bench: time to the first answer ...")
    res["time_to_answer"] = bench_time_to_answer(quick, log)
    log("bench: physics replay ...")
    res["replay"] = bench_replay(quick, log)
    log("bench: transcendentals ...")
    res["transcendentals"] = bench_transcendentals(sizes["trans_n"], sizes["rep"])
    res["versions"] = versions()
    res["machine"] = {**machine(), "python": platform.python_version()}
    res["ratios"] = {
        "fk_vs_mjx": res["fk"]["crabgait_per_s"] / res["fk"]["mjx_per_s"],
        "fk_vs_mujoco_c": res["fk"]["crabgait_per_s"] / res["fk"]["mujoco_c_per_s"],
        "fk_vs_numpy": res["fk"]["crabgait_per_s"] / res["fk"]["numpy_per_s"],
        "ik_vs_generic_lm": res["ik"]["crabgait_per_s"] / res["ik"]["generic_lm_per_s"],
        "pipeline_vs_numpy": res["pipeline"]["crabgait_per_s"] / res["pipeline"]["numpy_per_s"],
        "pipeline_vs_loop": res["pipeline"]["crabgait_per_s"] / res["pipeline"]["loop_per_s"],
        "two_vs_one_device": res["devices"]["speedup"],
        "two_vs_one_device_one_core_each": (res["devices"]["per_core"] or {}).get("speedup", float("nan")),
        "atan2_jnp_vs_fast": res["transcendentals"]["jnp_arctan2_ns"] / res["transcendentals"]["fast_atan2_ns"],
        "arccos_jnp_vs_fast": res["transcendentals"]["jnp_arccos_ns"] / res["transcendentals"]["fast_arccos_ns"],
        "sin_cos_jnp_vs_fast": res["transcendentals"]["jnp_sin_cos_ns"] / res["transcendentals"]["fast_sin_cos_ns"],
    }
    (out / "bench.json").write_text(json.dumps(res, indent=2))
    _scaling_plot(out / "scaling.png", res["scaling"])
    return res


def _scaling_plot(path, rows):
    from ._optional import require

    mujoco = require("mujoco", "the FK benchmark's MuJoCo rows")

    matplotlib = require("matplotlib", "the benchmark's scaling plot")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = np.array([r["n"] for r in rows], float)
    t = np.array([r["run_s"] for r in rows], float)
    rss = np.array([r["peak_rss_mb"] for r in rows], float)
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].loglog(n, np.maximum(t, 1e-4), "o-", label="sweep run time (compile excluded)")
    if len(n) > 1:
        ax[0].loglog(n, t[-1] * n / n[-1], "k--", lw=0.8, label="linear")
    ax[0].set_xlabel("parameter sets N")
    ax[0].set_ylabel("seconds")
    ax[0].legend(fontsize=8)
    ax[1].semilogx(n, rss, "o-")
    ax[1].set_xlabel("parameter sets N")
    ax[1].set_ylabel("peak RSS [MB]")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def format_table(res: dict) -> str:
    fk, ik, pl, r = res["fk"], res["ik"], res["pipeline"], res["ratios"]
    c = pl["xla_cost_per_sample"]
    lines = [
        "| what | crabgait_jax | other | ratio |",
        "|---|---|---|---|",
        f"| FK (robot-samples/s) | {fk['crabgait_per_s']:.3g} | MJX {fk['mjx_per_s']:.3g} | {r['fk_vs_mjx']:.1f} x |",
        f"| FK | | MuJoCo C loop {fk['mujoco_c_per_s']:.3g} | {r['fk_vs_mujoco_c']:.1f} x |",
        f"| FK | | NumPy {fk['numpy_per_s']:.3g} | {r['fk_vs_numpy']:.1f} x |",
        f"| IK (robot-samples/s) | {ik['crabgait_per_s']:.3g} ({100 * ik['crabgait_converged']:.1f} % conv.) "
        f"| generic LM {ik['generic_lm_per_s']:.3g} ({100 * ik['generic_lm_converged']:.1f} % conv.) "
        f"| {r['ik_vs_generic_lm']:.1f} x |",
        f"| IK verdicts, float64, {ik['verdicts']['leg_targets']} reachable leg targets | "
        f"{100 * ik['verdicts']['reachable_targets']['solved_within_limits']:.3f} % solved within limits, "
        f"{ik['verdicts']['reachable_targets']['false_reachable']} false 'reachable' | "
        f"10 m away: {100 * (1 - ik['verdicts']['far_targets']['flagged_reachable']):.1f} % flagged | |",
        f"| pipeline (robot-samples/s) | {pl['crabgait_per_s']:.3g} | NumPy {pl['numpy_per_s']:.3g} | "
        f"{r['pipeline_vs_numpy']:.1f} x |",
        f"| pipeline | | per-sample loop {pl['loop_per_s']:.3g} | {r['pipeline_vs_loop']:.0f} x |",
        f"| pipeline, the shared program ({pl['gait']} padded to {pl['shared']['samples_padded_to']} samples; "
        f"compile {pl['shared']['compile_s']:.1f} s) | {pl['shared_per_s']:.3g} | per-gait program "
        f"{pl['crabgait_per_s']:.3g} | {pl['shared_per_s'] / pl['crabgait_per_s']:.2f} x |",
        f"| pipeline, CPU time / wall time (one device) | {pl['cpu_per_wall']:.2f} | | |",
        f"| pipeline, XLA cost per robot-sample | {c['flops']:.0f} flops, {c['transcendentals']:.0f} "
        f"transcendentals, {c['bytes_accessed'] / 1e3:.1f} kB accessed | | |",
        f"| sweep kernel compile ({res['compile']['samples_per_phase']} samples/phase) | "
        f"{res['compile_s']:.1f} s | | |",
        f"| 2 vs 1 forced host devices | {res['devices']['two_devices_s']:.2f} s | "
        f"{res['devices']['one_device_s']:.2f} s | {r['two_vs_one_device']:.2f} x |",
    ]
    pc = res["devices"].get("per_core")
    if pc:
        lines.append(f"| 2 devices on 2 cores vs 1 device on 1 core | {pc['two_devices_two_cores_s']:.2f} s | "
                     f"{pc['one_device_one_core_s']:.2f} s | {pc['speedup']:.2f} x |")
    tta = res.get("time_to_answer")
    if tta:
        c_, w_ = tta["cold"], tta["warm"]
        lines.append(f"| `crabgait sweep {tta['config']}` ({len(tta['gaits'])} gaits), empty compile cache | "
                     f"{c_['wall_s']:.1f} s wall (compile {c_['compile_s']:.1f} s, run {c_['run_s']:.2f} s) | | |")
        lines.append(f"| the same shapes, other values, cache warm | {w_['wall_s']:.1f} s wall (compile "
                     f"{w_['compile_s']:.1f} s, run {w_['run_s']:.2f} s) | cold {c_['wall_s']:.1f} s | "
                     f"{c_['wall_s'] / max(w_['wall_s'], 1e-9):.1f} x |")
        o = tta.get("optimize")
        if o:
            for label in [k for k in ("cold", "warm") if k in o]:
                r_ = o[label]
                lines.append(f"| `crabgait optimize {o['config']}` ({', '.join(o['gaits'])}), {label} | "
                             f"{r_['wall_s']:.1f} s wall (optimiser {r_['optimizer_wall_s']:.1f} s: compile "
                             f"{r_['compile_s']:.1f} s, steps {r_['steps_s']:.1f} s, polish "
                             f"{r_['polish_s']:.1f} s) | | |")
    rp = res.get("replay")
    if rp:
        for row in rp["rows"]:
            c_ = f"{row['mujoco_sim_s_per_s']:.3g} (MuJoCo C rollout)"
            if "mjx_sim_s_per_s" in row:
                lines.append(f"| replay, {row['worlds']} world(s) (simulated s x worlds / wall s) | {c_} | "
                             f"MJX {row['mjx_sim_s_per_s']:.3g} | {row['mujoco_vs_mjx']:.1f} x |")
            else:
                lines.append(f"| replay, {row['worlds']} world(s) (simulated s x worlds / wall s) | {c_} | "
                             "MJX not run (--quick) | |")
    t = res["transcendentals"]
    for name, a, b in (("sin + cos", "jnp_sin_cos_ns", "fast_sin_cos_ns"), ("atan2", "jnp_arctan2_ns", "fast_atan2_ns"),
                       ("arccos", "jnp_arccos_ns", "fast_arccos_ns")):
        lines.append(f"| float32 {name} (ns/element) | {t[b]:.2f} (_fastmath) | jnp {t[a]:.2f} | {t[a] / t[b]:.1f} x |")
    for s in res["scaling"]:
        lines.append(f"| sweep N = {s['n']} | {s['run_s']:.2f} s run | peak RSS {s['peak_rss_mb']:.0f} MB | |")
    return "\n".join(lines)
