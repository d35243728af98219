"""``crabgait bench``: side-by-side throughput in one run, as ratios and medians.

One *robot-sample* is one robot configuration at one time instant. Every JAX figure is measured
after a warm-up call (compile time is reported apart), as the median of several repeats, float32.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
from pathlib import Path

import numpy as np

from .kernels import bench_fk, bench_ik, bench_pipeline, bench_transcendentals, ik_verdicts
from .processes import _scaling_run, _xla_flags, bench_replay, bench_time_to_answer

__all__ = ["run_bench"]


def run_bench(quick: bool, out_dir: str | Path, log=print) -> dict:

    from ..gait.gaits import get_schedule
    from ..io.provenance import machine, versions
    from ..model.robot import load_robot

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
        if len(cpus) >= 2 and not quick:  # the same pair, one core per device: 1 device on 1 core, 2 on 2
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
    res["ratios"] = _ratios(res)
    (out / "bench.json").write_text(json.dumps(res, indent=2))
    _scaling_plot(out / "scaling.png", res["scaling"])
    return res


def _ratios(res: dict) -> dict:
    """Every side-by-side ratio of a bench result (crabgait_jax's rate over the other's, or the
    other's time over crabgait_jax's)."""
    return {
        "fk_vs_mjx": res["fk"]["crabgait_per_s"] / res["fk"]["mjx_per_s"],
        "fk_vs_mujoco_c": res["fk"]["crabgait_per_s"] / res["fk"]["mujoco_c_per_s"],
        "fk_vs_numpy": res["fk"]["crabgait_per_s"] / res["fk"]["numpy_per_s"],
        "ik_vs_generic_lm": res["ik"]["crabgait_per_s"] / res["ik"]["generic_lm_per_s"],
        # like for like: the NumPy reference and the loop compute the margins, not the contact verdict
        "pipeline_vs_numpy": res["pipeline"]["without_contact_per_s"] / res["pipeline"]["numpy_per_s"],
        "pipeline_vs_loop": res["pipeline"]["without_contact_per_s"] / res["pipeline"]["loop_per_s"],
        "contact_checks_vs_without": res["pipeline"]["crabgait_per_s"] / res["pipeline"]["without_contact_per_s"],
        "slope_vs_flat": res["pipeline"]["terrain_per_s"] / res["pipeline"]["crabgait_per_s"],
        "two_vs_one_device": res["devices"]["one_device_s"] / max(res["devices"]["two_devices_s"], 1e-9),
        "two_vs_one_device_one_core_each": (res["devices"]["per_core"] or {}).get("speedup", float("nan")),
        "atan2_jnp_vs_fast": res["transcendentals"]["jnp_arctan2_ns"] / res["transcendentals"]["fast_atan2_ns"],
        "arccos_jnp_vs_fast": res["transcendentals"]["jnp_arccos_ns"] / res["transcendentals"]["fast_arccos_ns"],
        "sin_cos_jnp_vs_fast": res["transcendentals"]["jnp_sin_cos_ns"] / res["transcendentals"]["fast_sin_cos_ns"],
    }


def _scaling_plot(path, rows):
    from ..io.optional import require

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
        f"| pipeline, margins only as the references (robot-samples/s) | {pl['without_contact_per_s']:.3g} | NumPy {pl['numpy_per_s']:.3g} | "
        f"{r['pipeline_vs_numpy']:.1f} x |",
        f"| pipeline | | per-sample loop {pl['loop_per_s']:.3g} | {r['pipeline_vs_loop']:.0f} x |",
        f"| pipeline, the shared program ({pl['gait']} padded to {pl['shared']['samples_padded_to']} samples; "
        f"compile {pl['shared']['compile_s']:.1f} s) | {pl['shared_per_s']:.3g} | per-gait program "
        f"{pl['crabgait_per_s']:.3g} | {pl['shared_per_s'] / pl['crabgait_per_s']:.2f} x |",
        f"| pipeline with the contact verdict (friction, torques) | {pl['crabgait_per_s']:.3g} | without "
        f"{pl['without_contact_per_s']:.3g} | {r['contact_checks_vs_without']:.2f} x |",
        f"| pipeline on a slope (each set's slope 0-30 deg and direction, body following the ground; compile "
        f"{pl['terrain']['compile_s']:.1f} s) | {pl['terrain_per_s']:.3g} | level floor {pl['crabgait_per_s']:.3g} | "
        f"{r['slope_vs_flat']:.2f} x |",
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
            lines.append(f"| replay, {row['worlds']} world(s), against bare `mujoco.rollout` (no loads, one call) | "
                         f"{c_} | bare {row['mujoco_bare_sim_s_per_s']:.3g} | {row['mujoco_vs_bare']:.2f} x |")
            if "mjx_sim_s_per_s" in row:
                lines.append(f"| replay, {row['worlds']} world(s) (simulated s x worlds / wall s) | {c_} | "
                             f"MJX {row['mjx_sim_s_per_s']:.3g} | {row['mujoco_vs_mjx']:.1f} x |")
            else:
                lines.append(f"| replay, {row['worlds']} world(s) (simulated s x worlds / wall s) | {c_} | "
                             "MJX not run (--quick) | |")
    t = res["transcendentals"]
    for name, a, b in (("sin + cos", "jnp_sin_cos_ns", "fast_sin_cos_ns"), ("atan2", "jnp_arctan2_ns", "fast_atan2_ns"),
                       ("arccos", "jnp_arccos_ns", "fast_arccos_ns")):
        lines.append(f"| float32 {name} (ns/element) | {t[b]:.2f} (fastmath) | jnp {t[a]:.2f} | {t[a] / t[b]:.1f} x |")
    for s in res["scaling"]:
        lines.append(f"| sweep N = {s['n']} | {s['run_s']:.2f} s run | peak RSS {s['peak_rss_mb']:.0f} MB | |")
    return "\n".join(lines)
