"""``crabgait sweep``: a parameter sweep, on one host or several (``jax.distributed``)."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from ..io.config import ConfigError
from .common import _STATE, _common, _host_devices, _out_dir, _setup_jax, config_with_slope


def cmd_sweep(args) -> int:
    from ..sweep import format_best_table, run_sweep
    from ..sweep.config import parse_sweep_config

    cfg = config_with_slope(args.config, "sweeps", args.slope, parse_sweep_config)
    _out_dir(args.out)
    cpu_devices = _host_devices(args.host_devices, cfg.chunk_size)
    from ..viz.plot_worker import PlotWorkers
    from ..sweep import default_plot_workers

    # started first: their matplotlib import runs beside JAX's start-up and the sweep
    with PlotWorkers(default_plot_workers()) as workers:
        _setup_distributed()
        _setup_jax(cfg.dtype == "float64", cpu_devices)
        progress = None if not args.quiet else False
        if os.environ.get("CI"):
            progress = False
        print(f"sweep {cfg.file}: {cfg.total} parameter sets ({len(cfg.gaits)} gaits x {cfg.per_gait}), "
              f"chunks of {cfg.chunk_size}, {cfg.dtype} -> {args.out}", flush=True)
        summary = run_sweep(cfg, args.out, overwrite=args.overwrite, progress=progress, plot_workers=workers)
    comp = sum(summary["compile_s"].values())
    if "best_feasible" not in summary:  # a multi-host run's other processes: process 0 reports
        print(f"process {os.environ.get('CRABGAIT_PROCESS_ID')}: {summary['computed_chunks']} chunks "
              f"computed with process 0, compile {comp:.1f} s, run {summary['run_s']:.1f} s")
        return 0
    print(f"done: {summary['computed_chunks']} of {summary['chunks']} chunks computed "
          f"({summary['chunks'] - summary['computed_chunks']} resumed), compile {comp:.1f} s, "
          f"run {summary['run_s']:.1f} s, wall {summary['wall_s']:.1f} s on {summary['devices']} device(s)")
    from ..compile.cache import describe

    print(describe(_STATE["cache_dir"]))
    print(format_best_table(summary))
    plots = ", heatmaps/, pareto.png" if summary.get("plots") == "written" else ""
    if plots == "":
        print(f"crabgait sweep: {summary.get('plots')}", file=sys.stderr)
    print(f"wrote {Path(args.out) / 'results.npz'}, summary.json{plots}")
    return 0


def _setup_distributed():
    """Multi-host: CRABGAIT_COORDINATOR=host:port, CRABGAIT_NUM_PROCESSES, CRABGAIT_PROCESS_ID."""
    coord = os.environ.get("CRABGAIT_COORDINATOR")
    if coord:
        import jax

        vals = {}
        for name in ("CRABGAIT_NUM_PROCESSES", "CRABGAIT_PROCESS_ID"):
            text = os.environ.get(name, "")
            try:
                vals[name] = int(text)
            except ValueError:
                raise ConfigError(f"{name} = {text!r}: expected an integer (CRABGAIT_COORDINATOR "
                                  "is set, so this is a multi-host run)") from None
        n, i = vals["CRABGAIT_NUM_PROCESSES"], vals["CRABGAIT_PROCESS_ID"]
        if n < 1 or not 0 <= i < n:
            raise ConfigError(f"CRABGAIT_PROCESS_ID = {i}, CRABGAIT_NUM_PROCESSES = {n}: expected "
                              "0 <= id < number of processes")
        # a peer that dies is noticed by its missing heartbeats: every process then stops
        # (non-zero exit) within about this many seconds instead of waiting in a collective
        beat = os.environ.get("CRABGAIT_HEARTBEAT_S", "20")
        try:
            beat_s = int(beat)
        except ValueError:
            raise ConfigError(f"CRABGAIT_HEARTBEAT_S = {beat!r}: expected whole seconds") from None
        jax.distributed.initialize(coordinator_address=coord, num_processes=n, process_id=i,
                                   heartbeat_timeout_seconds=max(beat_s, 2))


def register(sub):
    w = sub.add_parser("sweep", parents=[_common()], help="run (or resume) a parameter sweep: margins, heatmaps, Pareto fronts")
    w.add_argument("config", help="sweep TOML, or a shipped name (default, smoke)")
    w.add_argument("--out", required=True, help="results folder (resumes what is there)")
    w.add_argument("--overwrite", action="store_true", help="replace a sweep of another config, or made by other code, in --out")
    w.add_argument("--quiet", action="store_true", help="no progress bar")
    w.add_argument("--slope", default=None, metavar="DEG,DIR_DEG",
                   help="every set on a plane rising at DEG toward DIR_DEG from its walking direction "
                        "(replaces the config's [terrain] plane)")
    w.add_argument("--host-devices", default="1", metavar="N|auto",
                   help="on CPU, split the machine into N JAX devices, each running its shard "
                        "(auto: one per core, at most chunk_size / 512; ignored when XLA_FLAGS "
                        "forces a device count, and auto is 1 for multi-host runs). Results are "
                        "bit-identical for any N. One device per core runs 1.3 x faster on 2 cores, "
                        "but each device compiles its own copy of the kernel (about 8 s per gait): "
                        "worth it past about 10^6 sets per gait")
    w.set_defaults(func=cmd_sweep)
