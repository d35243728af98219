"""Parameter sweeps: grids or seeded random samples over the flat parameters × gaits, evaluated
in fixed-size chunks (bounded memory), sharded over every JAX device, checkpointed per chunk.

Layout of ``DIR``::

    sweep.json          the canonical config and its hash (a different config is refused)
    results.zarr/       the labelled results store, written chunk by chunk: the checkpoint and
                        the result (see crabgait_jax.store; xarray.open_zarr reads it)
    results.npz         every parameter set: axis values, gait, metrics (up to 10^6 sets)
    summary.json        config, versions, git revision, N, timings, best feasible set per gait
    heatmaps/*.png      margins over each pair of grid axes per gait (infeasible cells grey)
    pareto.png          speed against ssm_fluid_min, one front per gait

The sets of a chunk are computed from its index range (grid index → values, or a counter-based
seeded random stream), never the whole table, so memory is bounded by the chunk size. Resuming
re-runs only the chunks that are not provably this config's; every chunk is computed with the
same static shapes, so a resumed sweep is bit-identical to an uninterrupted one.

Several hosts: start every process with ``jax.distributed.initialize(...)`` (or the
``CRABGAIT_COORDINATOR``/``CRABGAIT_NUM_PROCESSES``/``CRABGAIT_PROCESS_ID`` environment variables
read by the CLI). The device mesh then spans all hosts' devices. Process 0 decides which chunks
remain and broadcasts the list, so every process makes the same collective calls; each process
feeds its slice of every kernel call (``jax.make_array_from_process_local_data``), the results
are gathered to every process, and only process 0 writes — no shared file system is needed, and
one writer keeps the store's markers and metadata consistent.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..io import atomic as _atomic
from ..io.config import ConfigError
from ..engine.params import PARAMS
from ..engine.kernel import (_BOOL_METRICS, BLOCK, CALL_SETS, RESULT_METRICS, _dispatch_sharded,
                             _prepare_shared, _results_of, _tables, make_kernel)
from .config import SweepConfig, _schedules, config_hash, shared_samples
from .summary import _best_of, write_plots

__all__ = ["SweepConfig", "load_sweep_config", "parse_sweep_config", "run_sweep", "expand",
           "open_finished", "set_values", "evaluate_sets"]


def open_finished(out_dir: str | Path):
    """``(config, results store, summary)`` of a finished sweep folder, read-only; anything else
    (no sweep there, not finished, a store of another config) is one :class:`ConfigError` line."""
    from .store import STORE_NAME, ResultsStore

    out = Path(out_dir)
    meta, summ = out / "sweep.json", out / "summary.json"
    if not out.is_dir():
        raise ConfigError(f"{out}: no such sweep folder")
    if not meta.is_file():
        raise ConfigError(f"{out}: not a sweep folder (no sweep.json; crabgait sweep writes one)")
    try:
        m = json.loads(meta.read_text())
        cfg = SweepConfig.from_canonical(m["config"], m.get("file", ""))
        h = m["hash"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"{meta}: not a sweep.json written by crabgait sweep ({e})") from None
    if not summ.is_file():
        raise ConfigError(f"{out}: the sweep is not finished (no summary.json); run crabgait sweep "
                          "again with the same --out to complete it")
    summary = json.loads(summ.read_text())
    store = ResultsStore(out / STORE_NAME, cfg, h, RESULT_METRICS, _metric_dtypes(cfg))
    if not store.open_readonly():
        raise ConfigError(f"{out / STORE_NAME}: missing, unreadable or of another config than "
                          f"{meta.name}")
    return cfg, store, summary


def _metric_dtypes(cfg: SweepConfig) -> dict:
    """The stored dtype of every result metric: the verdicts bool, the rest the sweep's dtype."""
    return {k: (bool if k in _BOOL_METRICS else cfg.dtype) for k in RESULT_METRICS}


def _flat_values(cfg: SweepConfig, sets: dict, n: int) -> dict:
    """Every flat parameter in SI ``{canonical name: (n,)}``: the defaults, the config's fixed
    values, and the axis values ``sets`` (config units, ``{axis name: (n,)}``) times their factors."""
    full = {k: np.full(n, np.float64(cfg.fixed.get(k, spec.default))) for k, spec in PARAMS.items()}
    for a in cfg.axes:
        full[a.canonical] = np.asarray(sets[a.name], np.float64) * a.factor
    return full


def set_values(cfg: SweepConfig, index: np.ndarray) -> dict:
    """Every flat parameter in SI ``{canonical name: (n,)}`` of the sets ``index`` (within a
    gait) — the values the sweep evaluated for them."""
    from .store import sets_for

    index = np.asarray(index, np.int64)
    ones = [sets_for(cfg, int(i), int(i) + 1) for i in index]
    sets = {a.name: np.array([float(np.asarray(o[a.name])[0]) for o in ones]) for a in cfg.axes}
    return _flat_values(cfg, sets, index.size)


def check_on_map(cfg: SweepConfig, robot) -> None:
    """Refuse a sweep on a height map whose cycles could plan a foot off it: every foot of a
    cycle that starts at G's origin lies within the nominal footprint's radius plus twice the
    longest stride of the origin (it starts at most one stride from its nominal place and moves
    one stride; turns keep the radius), so that disc must lie inside the map."""
    from ..gait.trajectory import nominal_footprint

    hm = cfg.ground.heightmap
    if hm is None:
        return
    strides = [a.values if a.values is not None else (a.low, a.high) for a in cfg.axes if a.canonical == "stride"]
    factor = [a.factor for a in cfg.axes if a.canonical == "stride"]
    longest = max(abs(v) * factor[0] for v in strides[0]) if strides else abs(cfg.fixed.get("stride", 0.3))
    nom = np.asarray(nominal_footprint(robot), np.float64)
    radius = float(np.max(np.hypot(nom[:, 0], nom[:, 1]))) + 2.0 * longest
    x0, x1, y0, y1 = hm.extent()
    if -radius < x0 or radius > x1 or -radius < y0 or radius > y1:
        raise ConfigError(f"{cfg.file}: terrain.heightmap = {hm.source!r} covers x {x0:g} to {x1:g} m, y {y0:g} to "
                          f"{y1:g} m: the sweep's feet reach {radius:.3f} m from G's origin (the nominal footprint "
                          f"and twice the longest stride, {longest:g} m); feet would be planned outside the map")


def evaluate_sets(cfg: SweepConfig, gait_index: int, full: dict) -> dict:
    """The sweep kernel's metrics ``{metric: (n,)}`` of parameter sets ``full`` (SI, as from
    :func:`set_values`, any values): the same compiled program and padding rule as the sweep,
    on the default device. The inputs are committed to that device, as the sweep's shards are:
    jit compiles a program per input placement, so this finds the sweep's executable in the
    compile cache (``crabgait validate`` after a sweep: no kernel compile)."""
    import jax

    from ..model.batching import pad_index
    from ..compile.devices import default_device
    from ..model.robot import load_robot

    robot = load_robot(cfg.robot).astype(cfg.dtype)
    kernel = make_kernel(robot, _schedules(cfg)[gait_index], cfg.kernel_spec())
    n = len(next(iter(full.values())))
    dev = default_device()
    out = []
    for lo in range(0, n, CALL_SETS):
        idx = pad_index(lo, CALL_SETS, n)
        res = kernel(jax.device_put({k: np.asarray(v)[idx].astype(cfg.dtype) for k, v in full.items()}, dev))
        out.append({k: np.asarray(v)[:min(CALL_SETS, n - lo)] for k, v in res.items()})
    return {k: np.concatenate([o[k] for o in out]) for k in RESULT_METRICS}


class _Progress:
    """Sets done, rate and ETA (tqdm) over the whole sweep; resumed chunks count as done."""

    def __init__(self, total_sets: int, enabled: bool, stream=sys.stderr):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total_sets, unit="sets", unit_scale=True, file=stream,
                            dynamic_ncols=True, smoothing=0.1)

    def update(self, sets: int, label: str):
        if self.bar is not None:
            self.bar.set_postfix_str(f"gait {label}", refresh=False)
            self.bar.update(sets)

    def close(self):
        if self.bar is not None:
            self.bar.close()


NPZ_MAX_SETS = 10**6  # results.npz is written up to this many sets; the store holds any size


def run_sweep(cfg: SweepConfig, out_dir: str | Path, overwrite: bool = False,
              progress: bool | None = None, log: Callable[[str], None] | None = None,
              stop_after_chunks: int | None = None, plot_workers=None) -> dict:
    """Run (or resume) a sweep into ``out_dir``; returns the summary dict.

    ``DIR/results.zarr`` (:mod:`crabgait_jax.store`) is written chunk by chunk and is the
    checkpoint: a resumed run recomputes exactly the chunks that are not provably this config's.
    ``stop_after_chunks`` stops after computing that many new chunks (for tests of resuming).
    ``plot_workers``: the processes that draw the maps (:mod:`crabgait_jax.viz.plot_worker`) — a
    ``PlotWorkers`` the caller started (and closes), a count to start here (0: draw in this
    process), or ``None``: :func:`default_plot_workers` of them.
    """
    from ..viz.plot_worker import PlotWorkers

    own = not isinstance(plot_workers, PlotWorkers)
    workers = PlotWorkers(default_plot_workers() if plot_workers is None else plot_workers) \
        if own else plot_workers
    try:
        return _run_sweep(cfg, out_dir, overwrite, progress, log, stop_after_chunks, workers)
    finally:
        if own:
            workers.close()


def default_plot_workers() -> int:
    """Plot workers a sweep starts by default: two (one on a single core), none on the processes
    of a multi-host run other than the first or without matplotlib."""
    import importlib.util

    if os.environ.get("CRABGAIT_PROCESS_ID", "0") not in ("", "0"):
        return 0
    if importlib.util.find_spec("matplotlib") is None:
        return 0
    from ..io.provenance import usable_cores

    return 2 if usable_cores() >= 2 else 1


def _run_sweep(cfg, out_dir, overwrite, progress, log, stop_after_chunks, workers) -> dict:
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from ..io.provenance import provenance
    from ..model.robot import load_robot, require_verdict_fields
    from .store import STORE_NAME, ResultsStore

    log = log or (lambda s: None)
    out = Path(out_dir)
    robot = load_robot(cfg.robot).astype(cfg.dtype)
    require_verdict_fields(robot, cfg.verdict)
    check_on_map(cfg, robot)
    schedules = _schedules(cfg)
    h = config_hash(cfg, robot.fingerprint(), schedules)
    nproc, pid = jax.process_count(), jax.process_index()
    is_main = pid == 0
    prov = provenance(cfg.canonical())
    store = ResultsStore(out / STORE_NAME, cfg, h, RESULT_METRICS, _metric_dtypes(cfg))
    # the shared program being readied (_prepare_shared) beside the store's opening, or None
    prepared = _open_folder(cfg, out, overwrite, robot, schedules, h, store, prov, nproc) if is_main else None
    plan = store.plan
    chunks, todo = _chunks_to_compute(cfg, store, is_main, nproc)
    devices = jax.devices()
    ndev = len(devices)
    # Every kernel call sees the same static shape, CALL_SETS sets per device, whatever the chunk
    # size, the grid or the device count: each parameter set then runs through the same compiled
    # code, so results are bit-identical across chunkings and device counts.
    C = CALL_SETS * ndev
    mesh = Mesh(np.array(devices), ("batch",))
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    bar = _Progress(cfg.total, sys.stderr.isatty() if progress is None else progress)
    t_all = time.perf_counter()
    pause = float(os.environ.get("CRABGAIT_CHUNK_PAUSE", "0") or 0)  # debugging / kill tests
    jobs = [(gi, ci) for (gi, ci), need in zip(chunks, todo) if need]
    for (gi, ci), need in zip(chunks, todo):
        if not need:  # resumed
            bar.update(plan.ranges[ci][1] - plan.ranges[ci][0], cfg.gaits[gi])
    stopped = stop_after_chunks is not None and len(jobs) > stop_after_chunks
    if stopped:
        jobs = jobs[:stop_after_chunks]
    # the shared program: every gait's sub-batches fill the same calls; else a program per gait
    run = _run_mixed if cfg.program == "shared" else _run_per_gait
    extra = {"prepared": prepared} if cfg.program == "shared" else {}
    try:
        compile_s, run_s, computed = run(cfg, robot, schedules, store, plan, jobs, C, sharding, nproc,
                                         pid, is_main, bar, pause, **extra)
    finally:
        if prepared is not None:  # (not left compiling when nothing was to compute)
            prepared.exception()
    bar.close()
    if stopped:
        return {"stopped": True, "computed_chunks": computed}
    summary = {
        "N": int(cfg.total), "per_gait": int(cfg.per_gait), "chunks": len(chunks),
        "chunk_size": cfg.chunk_size, "devices": ndev, "processes": nproc, "computed_chunks": computed,
        "compile_s": compile_s, "run_s": run_s, "wall_s": time.perf_counter() - t_all, "hash": h,
        "store": str(out / STORE_NAME), **prov,
    }
    if is_main:
        _finish(cfg, out, store, summary, prov, workers, log)
    return summary


def _open_folder(cfg, out: Path, overwrite: bool, robot, schedules, h: str, store, prov: dict, nproc: int):
    """Process 0's opening of the sweep folder: refuse one of another config or computed by other
    code (the package's source digest; unless ``overwrite``, which recomputes it), clear what a
    killed run or an older layout left, open the store, write
    ``sweep.json``. Returns the shared program being readied beside the store's opening when every
    chunk is to compute (a ``Future``), else ``None``."""
    from ..io.provenance import to_json

    from ..compile.kernel_store import source_digest

    prepared = None
    out.mkdir(parents=True, exist_ok=True)
    meta_path = out / "sweep.json"
    source = source_digest()[:20]  # the code the results come from
    fresh = False
    if meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text())
            old, old_source = meta.get("hash"), meta.get("source")
        except (OSError, ValueError, AttributeError):
            old = old_source = None
        if old != h or old_source != source:
            if not overwrite and old == h:
                raise ConfigError(f"{out}: holds this sweep computed by other code (source digest "
                                  f"{old_source or 'not recorded'}, this one {source}); use --overwrite to "
                                  f"recompute it, or another --out")
            if not overwrite:
                per = dataclasses.replace(cfg, kernel="per_gait")
                if cfg.program == "shared" and old == config_hash(per, robot.fingerprint(), schedules):
                    raise ConfigError(
                        f"{out}: holds this sweep computed with one program per gait (before "
                        f"kernel = \"auto\" chose the shared one); add kernel = \"per_gait\" to "
                        f"the config to resume it, or use another --out or --overwrite")
                raise ConfigError(f"{out}: holds a sweep of another config (hash {old}, "
                                  f"this one {h}); use another --out or --overwrite")
            fresh = True
            for name in ("results.npz", "summary.json"):
                (out / name).unlink(missing_ok=True)
    # a sweep of another config or none here: every chunk is to compute, so the program is
    # readied now, beside the store's opening (a resumed sweep readies it once it knows)
    if (fresh or not meta_path.exists()) and cfg.program == "shared" and nproc == 1:
        prepared = _prepare_shared(robot, schedules, cfg.kernel_spec())
    shutil.rmtree(out / "chunks", ignore_errors=True)  # the layout before results.zarr
    for p in out.glob(".*.tmp"):  # torn temporaries of a killed run
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    store.clean_temporaries()
    store.open({"config": to_json(cfg.canonical()), "file": cfg.file, **{
        k: to_json(v) if not isinstance(v, str) else v for k, v in prov.items() if k != "config"}},
        fresh=fresh)
    _atomic.write_text(meta_path, to_json({"hash": h, "source": source, "config": cfg.canonical(),
                                           "file": cfg.file}))
    return prepared


def _chunks_to_compute(cfg, store, is_main: bool, nproc: int):
    """Every ``(gait, chunk)`` and whether it is to compute: process 0 decides which chunks remain
    and every process follows its list, so the collective calls match whatever each process's
    file system shows."""
    chunks = [(gi, ci) for gi in range(len(cfg.gaits)) for ci in range(len(store.plan.ranges))]
    todo = np.zeros(len(chunks), np.int32)
    if is_main:
        todo[:] = [store.read_chunk(gi, ci) is None for gi, ci in chunks]
    if nproc > 1:
        from jax.experimental import multihost_utils

        todo = np.asarray(multihost_utils.broadcast_one_to_all(todo))
    return chunks, todo


def _finish(cfg, out: Path, store, summary: dict, prov: dict, workers, log):
    """Process 0's end of a sweep: the feasible counts and best sets into ``summary``,
    ``results.npz`` (up to :data:`NPZ_MAX_SETS` sets), the maps, the store's summary and
    ``summary.json``."""
    from ..io.optional import MissingExtra
    from ..io.provenance import to_json
    from ..model.dynamics import load_dynamics
    from .store import STORE_NAME, sets_for
    from .summary import margins_feasible

    per_gait = {}
    feas_count, best = {}, {}
    small = cfg.total <= NPZ_MAX_SETS
    best_keys = ("feasible", "speed", "ssm_min", "ssm_fluid_min", "nesm_min", "force_angle_min",
                 "joint_speed_max", "nesm_fluid_min", "mu_required_max", "torque_ratio_max", "joint_lag_max",
                 "reachable", "within_limits", "joint_speed_ratio")
    friction = load_dynamics(cfg.robot).friction
    rejected, accepted = {}, {}
    for gi, g in enumerate(cfg.gaits):
        m = store.read_gait(gi, None if small else best_keys)  # bounded memory for big sweeps
        feas_count[g] = int(np.sum(m["feasible"]))
        # the sets the paper's margins pass and the contact checks do not (verdict = "contact")
        paper = margins_feasible(m)
        rejected[g] = int(np.sum(paper & ~np.asarray(m["feasible"], bool)))
        # and the sets it passes that the paper's do not: a planned joint speed beyond its limit
        # for a moment, the servo target within 5° of the plan all the same
        accepted[g] = int(np.sum(~paper & np.asarray(m["feasible"], bool)))
        best[g] = _best_of(cfg, gi, m)
        if small:
            per_gait[g] = m
    summary["feasible_count"], summary["best_feasible"] = feas_count, best
    summary["verdict"] = {"kind": cfg.verdict, "friction": friction, "rejected_by_contact": rejected,
                          "accepted_by_contact": accepted}
    arrays = None
    if small:
        sets = sets_for(cfg, 0, cfg.per_gait)
        arrays = {a.name: np.tile(np.asarray(sets[a.name]), len(cfg.gaits)) for a in cfg.axes}
        arrays.update({k: np.concatenate([per_gait[g][k] for g in cfg.gaits]) for k in RESULT_METRICS})
        arrays["gait"] = np.repeat(np.arange(len(cfg.gaits)), cfg.per_gait)
        arrays["gait_names"] = np.array(cfg.gaits)
        summary["results_npz"] = "written"
    else:
        summary["results_npz"] = (f"skipped: {cfg.total} sets > {NPZ_MAX_SETS}; read "
                                  f"{out / STORE_NAME} with xarray.open_zarr")
        log(f"results.npz {summary['results_npz']}")
    try:
        write_plots(cfg, store, out, workers, per_gait or None, friction)
        summary["plots"] = "written"
    except MissingExtra as e:  # the results stand without their pictures
        summary["plots"] = f"plots skipped: {e}"
    if arrays is not None:
        arrays["meta"] = np.array(to_json(summary))
        _atomic.savez(out / "results.npz", **arrays)
    store.finish({"summary": to_json({k: v for k, v in summary.items() if k not in prov})})
    _atomic.write_text(out / "summary.json", to_json(summary))


def _run_per_gait(cfg, robot, schedules, store, plan, jobs, C, sharding, nproc, pid, is_main, bar, pause):
    """The per-gait programs' sweep of the chunks ``jobs`` (``[(gait index, chunk index)]``, in
    order): each chunk in calls of ``C`` sets (its last call padded with its last set) through
    its gait's program, written when its calls are back. Returns what :func:`_run_mixed` does."""
    import jax

    from ..model.batching import pad_index
    from .store import sets_for

    kernels, block_times, run_s, computed = {}, {}, 0.0, 0
    for gi, ci in jobs:
        g = cfg.gaits[gi]
        lo, hi = plan.ranges[ci]
        if gi not in kernels:
            kernels[gi] = make_kernel(robot, schedules[gi], cfg.kernel_spec())
        kernel = kernels[gi]
        sets = sets_for(cfg, lo, hi)
        full = _flat_values(cfg, sets, hi - lo)
        t0 = time.perf_counter()
        pending = []  # every call of the chunk is dispatched before the first is awaited,
        # so the host prepares call i + 1 while the devices compute call i
        for blo in range(0, hi - lo, C):
            idx = pad_index(blo, C, hi - lo)
            per = C // nproc
            local = {k: v[idx][pid * per:(pid + 1) * per].astype(cfg.dtype) for k, v in full.items()}
            arr = {k: jax.make_array_from_process_local_data(sharding, v) for k, v in local.items()}
            tc = time.perf_counter()
            outs = _dispatch_sharded(kernel, arr)
            if g not in block_times:  # a gait's first call compiles: timed on its own
                jax.block_until_ready(outs)
                block_times[g] = [time.perf_counter() - tc]
            pending.append((outs, min(C, hi - lo - blo)))
        parts = [{k: v[:n] for k, v in _results_of(outs, nproc).items()} for outs, n in pending]
        got = {k: np.concatenate([p_[k] for p_ in parts]) for k in RESULT_METRICS}
        dt_chunk = time.perf_counter() - t0
        run_s += dt_chunk
        block_times[g].append((dt_chunk, len(pending)))
        computed += 1
        if is_main:
            store.write_chunk(gi, ci, got, sets)
        if pause:
            time.sleep(pause)
        bar.update(hi - lo, g)
    compile_s = {}
    for g, (first, *rest) in block_times.items():
        # the first call of a gait compiles its kernel (per device): its excess over a steady call
        calls = sum(n for _, n in rest) - 1
        steady = (sum(t for t, _ in rest) - first) / calls if calls > 0 else 0.0
        compile_s[g] = max(first - max(steady, 0.0), 0.0)
    return compile_s, max(run_s - sum(compile_s.values()), 0.0), computed  # run: compilation excluded


def _run_mixed(cfg, robot, schedules, store, plan, jobs, C, sharding, nproc, pid, is_main, bar, pause,
               prepared=None):
    """The shared program's sweep of the chunks ``jobs`` (``[(gait index, chunk index)]``, in
    order): each chunk's sets are cut into sub-batches of ``BLOCK`` (its last one padded with its
    last set), and the sub-batches of every chunk, whatever their gait, fill the calls in turn —
    each sub-batch carries its own gait's schedule tables — so only the sweep's very last call is
    padded past its last sub-batch (the default sweep: 4608 sets, 18 sub-batches, none padded;
    per gait they would be 768 sets in calls of 512, a quarter of them padding). Each set runs
    through the same sub-batch code as in a call of its gait alone, so the results are the same
    bits whatever the chunking, the device count or the mix (tested). A chunk is written as soon
    as its last sub-batch is back; one call computes while the next is prepared. ``prepared``:
    the program being readied (:func:`_prepare_shared`), else readied here. Returns
    ``(compile_s {gait: s} of the gaits computed, run_s, chunks computed)``; the compilation
    counts the wait for the program and its first call's excess over a steady call."""
    import jax


    if not jobs:
        return {}, 0.0, 0
    K = shared_samples(cfg)
    t0 = time.perf_counter()
    fn = prepared.result() if prepared is not None else make_kernel(robot, schedules[jobs[0][0]], cfg.kernel_spec()).fn
    tables = {}
    n_blocks = C // BLOCK  # sub-batches per call, all devices
    per, per_blocks = C // nproc, n_blocks // nproc

    def dispatch(call):
        filled = call + [call[-1]] * (n_blocks - len(call))  # the last call: its last sub-batch again
        flat = {k: np.concatenate([c[2][k] for c in filled]) for k in filled[0][2]}
        tabs = {k: np.stack([tables[c[3]][k] for c in filled]) for k in tables[filled[0][3]]}
        arr = {k: jax.make_array_from_process_local_data(sharding, v[pid * per:(pid + 1) * per])
               for k, v in flat.items()}
        tarr = {k: jax.make_array_from_process_local_data(sharding, v[pid * per_blocks:(pid + 1) * per_blocks])
                for k, v in tabs.items()}
        return _dispatch_sharded(fn, arr, tarr), call

    computed = 0

    def collect(outs, call):
        nonlocal computed
        computed += _collect(_results_of(outs, nproc), call, cfg, store if is_main else None, bar, pause)

    first_s, calls, pending, call = None, 0, [], []
    for item in _sub_batches(cfg, plan, jobs, schedules, tables, K):
        call.append(item)
        # (CRABGAIT_CHUNK_PAUSE, the kill tests' hook: every chunk its own calls, so that chunks
        # are written one at a time with the pause between them)
        if len(call) < n_blocks and not (pause and item[1] == item[0]["nb"] - 1):
            continue
        pending.append(dispatch(call))
        call, calls = [], calls + 1
        if first_s is None:  # the first call compiles (or loads) the program: timed on its own
            jax.block_until_ready(pending[0][0])
            first_s = time.perf_counter() - t0
        while len(pending) > 1:
            collect(*pending.pop(0))
    if call:
        pending.append(dispatch(call))
        calls += 1
        if first_s is None:
            jax.block_until_ready(pending[0][0])
            first_s = time.perf_counter() - t0
    for p_ in pending:
        collect(*p_)
    total = time.perf_counter() - t0
    steady = (total - first_s) / (calls - 1) if calls > 1 else 0.0
    compile_s = max(first_s - steady, 0.0)
    # one program for every gait: its compilation is the first gait's, the others' 0
    per_gait = {cfg.gaits[gi]: 0.0 for gi, _ in jobs}
    per_gait[cfg.gaits[jobs[0][0]]] = compile_s
    return per_gait, max(total - compile_s, 0.0), computed


def _sub_batches(cfg, plan, jobs, schedules, tables: dict, K: int):
    """The sub-batches of the chunks ``jobs`` in order: ``(chunk state, sub-batch index,
    {name: (BLOCK,)}, gait index)``, each chunk's last one padded with its last set; the gaits'
    schedule tables are added to ``tables`` as they first appear."""
    from ..model.batching import pad_index
    from .store import sets_for

    for gi, ci in jobs:
        lo, hi = plan.ranges[ci]
        n = hi - lo
        sets = sets_for(cfg, lo, hi)
        full = _flat_values(cfg, sets, n)
        nb = -(-n // BLOCK)
        idx = pad_index(0, nb * BLOCK, n)
        full = {k: np.asarray(v)[idx].astype(cfg.dtype) for k, v in full.items()}
        job = {"gi": gi, "ci": ci, "n": n, "sets": sets, "nb": nb, "left": nb,
               "out": {k: [None] * nb for k in RESULT_METRICS}}
        if gi not in tables:
            tables[gi] = _tables(schedules[gi], cfg.samples_per_phase, cfg.dtype, K)
        for b in range(nb):
            yield job, b, {k: v[b * BLOCK:(b + 1) * BLOCK] for k, v in full.items()}, gi


def _collect(res: dict, call: list, cfg, store, bar, pause: float) -> int:
    """A call's results ``res`` back into its sub-batches' chunks; every chunk whose last sub-batch
    this was is written to ``store`` (``None``: not this process's to write). Returns the number of
    chunks completed."""
    done = 0
    for i, (job, b, _, _) in enumerate(call):
        for k in RESULT_METRICS:
            job["out"][k][b] = res[k][i * BLOCK:(i + 1) * BLOCK]
        job["left"] -= 1
        if job["left"] == 0:
            got = {k: np.concatenate(v)[:job["n"]] for k, v in job["out"].items()}
            if store is not None:
                store.write_chunk(job["gi"], job["ci"], got, job["sets"])
            done += 1
            if pause:
                time.sleep(pause)
            bar.update(job["n"], cfg.gaits[job["gi"]])
    return done
