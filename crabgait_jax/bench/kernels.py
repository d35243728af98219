"""The in-process rows of ``crabgait bench``: FK, IK, the per-set pipeline against the independent
NumPy reference, the shared program, and the float32 transcendentals — each compared side by side
in one run."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
import numpy as np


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
    from ..model.ik import sample_workspace_q

    return sample_workspace_q(robot, n, seed, dtype=np.float32)


def bench_fk(robot, n, repeats, loop_n):
    import jax
    import jax.numpy as jnp

    from . import numpy_ref as ref
    from ..io.optional import require

    mujoco = require("mujoco", "the FK benchmark's MuJoCo rows")
    from ..model.kinematics import forward_kinematics
    from ..model.mjcf import _import_mjx, mjx_model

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

    from ..model.kinematics import foot_positions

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

    from ..model.ik import solve_ik
    from ..model.kinematics import foot_positions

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

    from . import numpy_ref as ref
    from ..engine.params import PARAMS
    from ..engine.kernel import _KERNELS, BLOCK, CALL_SETS, KernelSpec, make_kernel

    n_sets = CALL_SETS * max(1, round(n_sets / CALL_SETS))  # whole kernel calls
    K = schedule.num_phases * spp
    x = _pipeline_inputs(n_sets)
    # every parameter an input, the rest at their defaults, as the sweep feeds its kernel
    flat = {k: x.get(k, np.full(n_sets, s.default, np.float32)) for k, s in PARAMS.items()}
    # the per-gait program: what sweeps above SHARED_MAX_SETS sets per gait run
    cfg = KernelSpec(spp, 0.01, "float32")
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
    k_loop = min(loop_sets, n_sets)
    t_loop = _median_time(lambda: _per_sample_loop(robot, schedule, spp, x, k_loop), 3)
    shared = _bench_shared(robot, schedule, spp, blocks, repeats, out)
    plain = _bench_without_contact(robot, schedule, spp, blocks, repeats, out)
    slope = _bench_terrain(robot, schedule, spp, blocks, repeats)
    return {"crabgait_per_s": n_sets * K / t_cg, "numpy_per_s": n_sets * K / t_np, "shared": shared,
            "without_contact_per_s": n_sets * K / plain.pop("seconds"), "without_contact": plain,
            "shared_per_s": n_sets * K / shared.pop("seconds"),
            "terrain_per_s": n_sets * K / slope.pop("seconds"), "terrain": slope,
            "loop_per_s": k_loop * K / t_loop, "parameter_sets": n_sets, "samples_per_set": K,
            "gait": schedule.gait, "loop_parameter_sets_timed": k_loop,
            "loop_extrapolation": f"timed {k_loop} sets x {K} samples; rate per robot-sample",
            "numpy_max_abs_difference": agree, "compile": compile_info,
            "kernel": f"the sweep kernel: calls of {CALL_SETS} sets, lax.map over vmapped sub-batches",
            "xla_cost_per_sample": per_sample, "cpu_per_wall": cpu_per_wall}


def _per_sample_loop(robot, schedule, spp: int, x: dict, sets: int):
    """The per-sample loop a MATLAB-style user writes, on the NumPy reference: one parameter set,
    one time instant at a time (the first ``sets`` of ``x``)."""
    from . import numpy_ref as ref

    r = ref._np(robot)
    K = schedule.num_phases * spp
    for i in range(sets):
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


def _bench_without_contact(robot, schedule, spp, blocks, repeats, out) -> dict:
    """The same sets through the same per-gait kernel without the contact verdict (``verdict =
    "margins"``, none of ``mu_required_max``, ``torque_ratio_max``, ``joint_lag_max`` returned: XLA
    drops their computation): its time of the sets (``seconds``), its compile time, and the largest relative
    difference of every other metric from the kernel's own."""
    import jax

    from ..engine.kernel import RESULT_METRICS, KernelSpec, make_kernel

    spec = KernelSpec(spp, 0.01, "float32", verdict="margins")
    metrics = tuple(k for k in RESULT_METRICS if k not in ("mu_required_max", "torque_ratio_max", "joint_lag_max"))
    t0 = time.perf_counter()
    kern = make_kernel(robot, schedule, spec, use_store=False, metrics=metrics).lower(blocks[0]).compile()
    compile_s = time.perf_counter() - t0
    t = _median_time(lambda: jax.block_until_ready([kern(blk) for blk in blocks]), repeats)
    res = [kern(blk) for blk in blocks]
    diff = 0.0  # the same arithmetic, fused otherwise: float32 rounding apart
    for k in metrics:
        if k == "feasible" or np.asarray(out[k]).dtype == bool:
            continue
        a = np.concatenate([np.asarray(r[k], np.float64) for r in res])
        b = np.asarray(out[k], np.float64)
        fin = np.isfinite(a) & np.isfinite(b)
        diff = max(diff, float(np.max(np.abs(a[fin] - b[fin]) / np.maximum(np.abs(b[fin]), 1.0), initial=0.0)))
    return {"seconds": t, "compile_s": compile_s, "other_metrics_max_rel_difference": diff}


def _bench_terrain(robot, schedule, spp, blocks, repeats) -> dict:
    """The same sets through the per-gait kernel on a slope — each set's own ``slope`` (0 to 30°)
    and ``slope_direction`` (any), the body following the ground: what a sweep over the slope
    axes runs — its compile time and the time of the sets (``seconds``)."""
    import jax

    from ..engine.kernel import KernelSpec, make_kernel

    rng = np.random.default_rng(11)
    on = [{**b, "slope": jax.device_put(rng.uniform(0.0, 0.52, b["slope"].shape).astype(np.float32), jax.devices()[0]),
           "slope_direction": jax.device_put(rng.uniform(-np.pi, np.pi, b["slope"].shape).astype(np.float32),
                                             jax.devices()[0])} for b in blocks]
    spec = KernelSpec(spp, 0.01, "float32", terrain="plane", attitude="follow")
    t0 = time.perf_counter()
    kern = make_kernel(robot, schedule, spec, use_store=False).lower(on[0]).compile()
    compile_s = time.perf_counter() - t0
    t = _median_time(lambda: jax.block_until_ready([kern(blk) for blk in on]), repeats)
    res = [kern(blk) for blk in on]
    feasible = float(np.mean(np.concatenate([np.asarray(r["feasible"]) for r in res])))
    return {"seconds": t, "compile_s": compile_s, "slopes_deg": [0.0, 30.0], "attitude": "follow",
            "feasible_share": feasible}


def _bench_shared(robot, schedule, spp, blocks, repeats, per_gait_out) -> dict:
    """The same sets through the shared program of the default sweep's six gaits (what sweeps up
    to ``SHARED_MAX_SETS`` sets per gait run): ``schedule``'s cycle padded to the longest gait's,
    margins on six feet with contact masks. Its compile time, the time of the sets (``seconds``)
    and the largest difference from the per-gait program's results ``per_gait_out``."""
    import jax

    from ..engine.kernel import _KERNELS, make_kernel
    from ..sweep.config import SweepConfig, load_sweep_config, shared_samples

    gaits = load_sweep_config("default").gaits
    scfg = SweepConfig("cr200", tuple(gaits), "straight", spp, 0, {}, (), dtype="float32", kernel="shared")
    cfg = scfg.kernel_spec()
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
            "samples_padded_to": shared_samples(scfg), "max_abs_difference_from_per_gait": diff}


def bench_transcendentals(n, repeats):
    """ns per float32 element of ``jnp``'s ``sin`` + ``cos``, ``arctan2`` and ``arccos`` against
    :mod:`crabgait_jax.model.fastmath`'s (what the hot path uses), and of ``exp`` and a multiply for scale."""
    import jax
    import jax.numpy as jnp

    from ..model import fastmath as fm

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
