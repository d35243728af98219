"""``crabgait optimize``: tune the cosine-trajectory parameters of one or more gaits."""

from __future__ import annotations

import os
import sys

from ..io.atomic import savez, write_text
from ..io.optional import MissingExtra
from .common import _common, _out_dir, _setup_jax


def cmd_optimize(args) -> int:
    from ..viz.plot_worker import PlotWorkers
    from ..optimize.config import parse_optimize_config
    from ..sweep import default_plot_workers
    from .common import config_with_slope

    cfg = config_with_slope(args.config, "optimize", args.slope, lambda raw, name, _: parse_optimize_config(raw, name))
    out = _out_dir(args.out)
    # the convergence plot is drawn by a worker process started now: its matplotlib import runs
    # beside JAX's start-up, its drawing beside the writing of the other files (≈ 1-2 s of a warm
    # run measured; a worker that cannot start or fails leaves the plot to this process)
    with PlotWorkers(min(default_plot_workers(), 1)) as workers:  # one plot: one worker
        _setup_jax(cfg.dtype == "float64")
        quiet = args.quiet or bool(os.environ.get("CI"))
        log = (lambda s: None) if quiet else (lambda s: print(s, flush=True))
        print(f"optimize {cfg.file}: {cfg.objective} on {cfg.margin}, {len(cfg.gaits)} gait(s), "
              f"{cfg.starts} starts x {cfg.steps} steps ({cfg.optimizer}, {cfg.schedule} lr "
              f"{cfg.learning_rate}) -> {out}", flush=True)
        code, skipped = _optimize_gaits(cfg, out, log, workers)
    if skipped:
        print(f"crabgait optimize: {skipped}", file=sys.stderr)
    print(f"wrote {out / 'best.json'}, history.npz, " + ("" if skipped else "convergence.png, ")
          + "best_<gait>.npz")
    return code


def _optimize_gaits(cfg, out, log, workers) -> int:
    """:func:`cmd_optimize`'s work: each gait's optimisation and run file, then ``best.json``,
    ``history.npz`` and the convergence plot (by ``workers``, beside the files); the exit code and
    ``None``, or why the plot was skipped (a missing extra: the results stand without it)."""
    from ..compile.threads import in_thread
    from ..optimize.loop import optimize_gait
    from ..io.provenance import provenance, to_json
    from ..model.robot import load_robot
    from ..engine.run import save_run_npz

    results, hist = {}, {}
    robot = load_robot(cfg.robot)
    for g in cfg.gaits:
        r = optimize_gait(cfg, g, log)
        h, run = r.pop("history"), r.pop("run")
        for k, v in h.items():
            hist[f"{g}_{k}"] = v
        for k in ("all_params", "all_feasible", "all_objective_hard"):
            v = r.pop(k)
            if isinstance(v, dict):
                for name, arr in v.items():
                    hist[f"{g}_final_{name}"] = arr
            else:
                hist[f"{g}_{k.replace('all_', 'final_')}"] = v
        results[g] = r
        verdict = "feasible" if r["feasible"] else "NO FEASIBLE START: least-violating shown"
        print(f"{g}: {verdict}; speed {r['speed']:.4f} m/s, {cfg.margin}_min "
              f"{r['margins_hard_min'][cfg.margin]:.3f} m, params "
              + ", ".join(f"{k}={v:.4g}" for k, v in r["params"].items())
              + f" ({r['feasible_starts']}/{cfg.starts} starts feasible, {r['wall_s']:.1f} s)", flush=True)
        save_run_npz(out / f"best_{g}.npz", robot, run,
                     {"robot": cfg.robot, "from": "optimize", "gait": g, "params_si": r["params_si"],
                      "optimize_config": cfg.canonical(), "samples_per_phase": cfg.samples_per_phase})
    drawn = in_thread(workers.run, [("convergence", (out / "convergence.png", hist, list(cfg.gaits)), {})],
                      name="crabgait-plot")
    best = {"results": results, **provenance(cfg.canonical())}
    write_text(out / "best.json", to_json(best))
    savez(out / "history.npz", **hist)
    try:
        drawn.result()
        skipped = None
    except MissingExtra as e:
        skipped = f"convergence plot skipped: {e}"
    return (0 if all(r["feasible"] for r in results.values()) else 1), skipped


def register(sub):
    o = sub.add_parser("optimize", parents=[_common()], help="tune gait parameters with optax under margin and joint constraints")
    o.add_argument("config", help="optimisation TOML, or a shipped name (speed, smoke)")
    o.add_argument("--out", required=True, help="results folder: best.json, history.npz, plots")
    o.add_argument("--quiet", action="store_true", help="no per-step progress lines")
    o.add_argument("--slope", default=None, metavar="DEG,DIR_DEG",
                   help="tune on a plane rising at DEG toward DIR_DEG from the walking direction "
                        "(replaces the config's [terrain] plane)")
    o.set_defaults(func=cmd_optimize)
