"""Parameter sweeps: grids or seeded random samples over the flat parameters × gaits, evaluated
in fixed-size chunks (bounded memory), sharded over every JAX device, checkpointed per chunk.

Layout of ``DIR``::

    sweep.json          the canonical config and its hash (a different config is refused)
    chunks/<gait>_<i>.npz   one finished chunk each, written atomically (temp file + rename)
    results.npz         every parameter set: axis values, gait, metrics
    summary.json        config, versions, git revision, N, timings, best feasible set per gait
    heatmaps/*.png      margins over each pair of grid axes per gait (infeasible cells grey)
    pareto.png          speed against ssm_fluid_min, one front per gait

Resuming re-runs only the missing chunks; every chunk is computed with the same static shapes,
so a resumed sweep is bit-identical to an uninterrupted one.

Several hosts: start every process with ``jax.distributed.initialize(...)`` (or the
``CRABGAIT_COORDINATOR``/``CRABGAIT_NUM_PROCESSES``/``CRABGAIT_PROCESS_ID`` environment variables
read by the CLI). The device mesh then spans all hosts' devices; each process feeds its slice of
every chunk (``jax.make_array_from_process_local_data``), results are gathered, and only process 0
writes files.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .config import MISSING, ConfigError, Ctx, read_toml, resolve_config
from .params import PARAMS, check_value, read_values, resolve_name

__all__ = ["SweepConfig", "load_sweep_config", "parse_sweep_config", "run_sweep", "expand"]

BLOCK = 256  # parameter sets per vmapped sub-batch: the unit every set runs through
# sub-batches per device per kernel call, run by ``lax.map`` inside the call: the loop reuses its
# buffers from one sub-batch to the next (measured on 4096 sets: 2.4k page faults instead of
# 87.6k for one vmap) and is 1.2 x faster than one call per sub-batch (4c, 16 samples per phase,
# 2-core CPU; 4 sub-batches: 1.28 x, at twice the padding of the last call)
CALL_BLOCKS = 2
CALL_SETS = BLOCK * CALL_BLOCKS  # parameter sets per device per kernel call
RESULT_METRICS = ("speed", "ssm_min", "ssm_fluid_min", "nesm_min", "force_angle_min",
                  "longitudinal_min", "reachable", "within_limits", "joint_speed_max",
                  "joint_speed_ratio", "ik_residual_max", "feasible", "nesm_fluid_min")


@dataclasses.dataclass(frozen=True)
class Axis:
    name: str  # as written in the config (may end in _deg)
    canonical: str
    factor: float  # config unit -> SI
    values: tuple | None  # grid values in config units (None for random uniform)
    low: float | None = None
    high: float | None = None


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    robot: str
    gaits: tuple
    motion: str
    samples_per_phase: int
    chunk_size: int
    fixed: dict  # canonical name -> SI value
    axes: tuple  # of Axis
    sampling: str = "grid"
    num_samples: int = 0
    seed: int = 0
    dtype: str = "float32"
    temperature: float = 0.01
    raw: dict = dataclasses.field(default_factory=dict)
    file: str = ""

    @property
    def per_gait(self) -> int:
        if self.sampling == "random":
            return self.num_samples
        return int(np.prod([len(a.values) for a in self.axes])) if self.axes else 1

    @property
    def total(self) -> int:
        return self.per_gait * len(self.gaits)

    def canonical(self) -> dict:
        d = {"robot": self.robot, "gaits": list(self.gaits), "motion": self.motion,
             "samples_per_phase": self.samples_per_phase, "chunk_size": self.chunk_size,
             "fixed": self.fixed, "sampling": self.sampling, "num_samples": self.num_samples,
             "seed": self.seed, "dtype": self.dtype, "temperature": self.temperature,
             "axes": [dataclasses.asdict(a) for a in self.axes]}
        return json.loads(json.dumps(d))


_TOP = ("robot", "gaits", "motion", "samples_per_phase", "chunk_size", "fixed", "axes",
        "sampling", "num_samples", "seed", "dtype", "temperature", "gaits_file")


def load_sweep_config(path: str | Path) -> SweepConfig:
    p = resolve_config(path, "sweeps")
    return parse_sweep_config(read_toml(p), p.name)


def parse_sweep_config(raw: dict, file: str = "<sweep>") -> SweepConfig:
    from .gaits import MOTIONS, get_schedule

    c = Ctx(file)
    c.table(raw, required=("gaits",), optional=_TOP)
    robot = c.sub("robot").string(raw.get("robot", "cr200"))
    gl = raw["gaits"]
    if not isinstance(gl, list) or not gl:
        c.sub("gaits").fail(gl, "expected a non-empty list of gait names")
    motion = c.sub("motion").string(raw.get("motion", "straight"), MOTIONS)
    gaits_file = raw.get("gaits_file")
    for i, g in enumerate(gl):
        c.sub("gaits").sub(i + 1).string(g)
        try:
            get_schedule(g, motion, gaits_file)
        except ConfigError as e:
            c.sub("gaits").sub(i + 1).fail(g, str(e).split(": ", 1)[-1].split(" = ", 1)[-1])
    if len(set(gl)) != len(gl):
        c.sub("gaits").fail(gl, "duplicate gait names")
    spp = c.sub("samples_per_phase").integer(raw.get("samples_per_phase", 16), lo=1, hi=4096)
    chunk = c.sub("chunk_size").integer(raw.get("chunk_size", 4096), lo=1, hi=10_000_000)
    sampling = c.sub("sampling").string(raw.get("sampling", "grid"), ("grid", "random"))
    dtype = c.sub("dtype").string(raw.get("dtype", "float32"), ("float32", "float64"))
    temperature = c.sub("temperature").number(raw.get("temperature", 0.01), positive=True)
    seed = c.sub("seed").integer(raw.get("seed", 0), lo=0)
    num_samples = 0
    if sampling == "random":
        if "num_samples" not in raw:
            c.sub("num_samples").fail(MISSING, "missing: random sampling needs num_samples")
        num_samples = c.sub("num_samples").integer(raw["num_samples"], lo=1)
    fixed = read_values(c.sub("fixed"), raw.get("fixed", {}))
    axes = []
    ac = c.sub("axes")
    araw = ac.table(raw.get("axes", {}), optional=list(raw.get("axes", {})))
    seen = set(fixed)
    for name, spec in araw.items():
        sc = ac.sub(name)
        canon, factor = resolve_name(sc, name, spec, seen, "axis",
                                     "is given twice (in [fixed] or as another axis)")
        seen.add(canon)
        if not isinstance(spec, dict):
            sc.fail(spec, "expected a table with start/stop/num or values")
        if "values" in spec:
            sc.table(spec, required=("values",))
            vals = sc.sub("values").vector(spec["values"])
            if not vals:
                sc.sub("values").fail(spec["values"], "empty list of values")
            for i, v in enumerate(vals):
                check_value(sc.sub("values").sub(i + 1), canon, v * factor)
            axes.append(Axis(name, canon, factor, tuple(vals)))
            continue
        if sampling == "random":
            sc.table(spec, required=("start", "stop"))
            lo = sc.sub("start").number(spec["start"])
            hi = sc.sub("stop").number(spec["stop"])
            if not hi > lo:
                sc.fail(spec, "empty range: stop must be above start")
            check_value(sc.sub("start"), canon, lo * factor)
            check_value(sc.sub("stop"), canon, hi * factor)
            axes.append(Axis(name, canon, factor, None, lo, hi))
            continue
        sc.table(spec, required=("start", "stop", "num"))
        lo = sc.sub("start").number(spec["start"])
        hi = sc.sub("stop").number(spec["stop"])
        num = spec["num"]
        if isinstance(num, bool) or not isinstance(num, int) or num <= 0:
            sc.sub("num").fail(num, "expected a positive integer")
        # one rule for grids and random sampling: start < stop (a descending grid is written
        # as values = [...]); start = stop only for a single point
        if num > 1 and not hi > lo:
            sc.fail(spec, "empty range: stop must be above start (num > 1; list descending "
                          "values with values = [...])")
        if num == 1 and hi < lo:
            sc.fail(spec, "stop below start")
        check_value(sc.sub("start"), canon, lo * factor)
        check_value(sc.sub("stop"), canon, hi * factor)
        axes.append(Axis(name, canon, factor, tuple(np.linspace(lo, hi, num).tolist())))
    if sampling == "random" and not axes:
        ac.fail(MISSING, "random sampling needs at least one axis")
    return SweepConfig(robot, tuple(gl), motion, spp, chunk, fixed, tuple(axes), sampling,
                       num_samples, seed, dtype, temperature, raw, file)


def expand(cfg: SweepConfig) -> dict[str, np.ndarray]:
    """The parameter sets of one gait: ``{axis name (config units): (M,)}`` in a fixed order."""
    if cfg.sampling == "random":
        rng = np.random.default_rng(cfg.seed)
        out = {}
        for a in cfg.axes:
            if a.values is not None:
                out[a.name] = np.asarray(a.values)[rng.integers(0, len(a.values), cfg.num_samples)]
            else:
                out[a.name] = rng.uniform(a.low, a.high, cfg.num_samples)
        return out
    if not cfg.axes:
        return {}
    grids = np.meshgrid(*[np.asarray(a.values, np.float64) for a in cfg.axes], indexing="ij")
    return {a.name: g.reshape(-1) for a, g in zip(cfg.axes, grids)}


def config_hash(cfg: SweepConfig, robot_fp: str, schedules: list) -> str:
    blob = json.dumps({"config": cfg.canonical(), "robot": robot_fp,
                       "schedules": [dataclasses.asdict(s) for s in schedules]}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


# ------------------------------------------------------------------------------------------
# the kernel and its sharded, chunked driver
# ------------------------------------------------------------------------------------------

_KERNELS: dict = {}


def make_kernel(robot, schedule, cfg: SweepConfig):
    """``jit(params → metrics)`` for one gait; inputs ``{canonical name: (CALL_SETS,)}``, evaluated
    as ``lax.map`` over ``CALL_BLOCKS`` sub-batches of ``BLOCK`` sets, each by
    :func:`crabgait_jax.pipeline.cycle_metrics_batch`.

    The driver runs this one program on every device, each on its shard of the batch (placed by
    a ``NamedSharding``): the same per-device code on one device or many, so results are
    bit-identical whatever the device count.
    """
    import jax

    from .params import to_model
    from .pipeline import cycle_metrics_batch

    key = (robot.fingerprint(), schedule, cfg.samples_per_phase, cfg.temperature, cfg.dtype)
    if key in _KERNELS:  # one compiled kernel per process for the same gait and settings
        return _KERNELS[key]
    dtype = np.dtype(cfg.dtype)

    def block(flat):  # {name: (BLOCK,)} -> {metric: (BLOCK,)}
        gp, cur = to_model(flat, dtype)
        m = cycle_metrics_batch(robot, schedule, gp, cur, cfg.samples_per_phase, cfg.temperature)
        return {k: m[k] for k in RESULT_METRICS}

    def kernel(flat):  # {name: (CALL_SETS,)}
        split = {k: v.reshape(-1, BLOCK) for k, v in flat.items()}
        return {k: v.reshape(-1) for k, v in jax.lax.map(block, split).items()}

    _KERNELS[key] = jax.jit(kernel)
    return _KERNELS[key]


def _dispatch_sharded(kernel, arrays: dict) -> list:
    """Apply ``kernel`` to every addressable shard of the sharded inputs: one asynchronous
    dispatch per device; returns the per-device outputs in batch order (not yet waited for)."""
    first = next(iter(arrays.values()))
    shards = sorted(first.addressable_shards, key=lambda sh: sh.index[0].start or 0)
    outs = []
    for sh in shards:
        part = {k: next(s for s in v.addressable_shards if s.device == sh.device).data
                for k, v in arrays.items()}
        outs.append(kernel(part))
    return outs


def _gather(outs: list) -> dict:
    """Wait for :func:`_dispatch_sharded`'s outputs and reassemble them (this process's part)."""
    return {k: np.concatenate([np.asarray(o[k]) for o in outs]) for k in outs[0]}


class _Progress:
    def __init__(self, total: int, enabled: bool, stream=sys.stderr):
        self.total, self.enabled, self.stream = total, enabled, stream
        self.done = 0
        self.t0 = time.perf_counter()
        self.sets = 0

    def update(self, chunks: int, sets: int, label: str):
        self.done += chunks
        self.sets += sets
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        rate = self.sets / el if el > 0 else 0.0
        eta = (self.total - self.done) * (el / max(self.done, 1))
        w = 30
        fill = int(w * self.done / max(self.total, 1))
        self.stream.write(f"\r[{'#' * fill}{'.' * (w - fill)}] {self.done}/{self.total} chunks "
                          f"{label:>4} {rate:,.0f} sets/s ETA {eta:5.1f}s ")
        self.stream.flush()

    def close(self):
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def _atomic_savez(path: Path, **arrays):
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _atomic_write_text(path: Path, text: str):
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _load_chunk(path: Path, expected: int):
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
        if all(k in out and out[k].shape == (expected,) for k in RESULT_METRICS):
            return out
    except Exception:  # a torn or foreign file: recompute it
        pass
    return None


def run_sweep(cfg: SweepConfig, out_dir: str | Path, overwrite: bool = False,
              progress: bool | None = None, log: Callable[[str], None] | None = None,
              stop_after_chunks: int | None = None) -> dict:
    """Run (or resume) a sweep into ``out_dir``; returns the summary dict.

    ``stop_after_chunks`` stops after computing that many new chunks (for tests of resuming).
    """
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from .gaits import get_schedule
    from .provenance import provenance, to_json
    from .robot import load_robot

    log = log or (lambda s: None)
    out = Path(out_dir)
    chunks_dir = out / "chunks"
    robot = load_robot(cfg.robot).astype(cfg.dtype)
    gaits_file = cfg.raw.get("gaits_file")
    schedules = [get_schedule(g, cfg.motion, gaits_file) for g in cfg.gaits]
    h = config_hash(cfg, robot.fingerprint(), schedules)
    is_main = jax.process_index() == 0
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        meta_path = out / "sweep.json"
        if meta_path.exists():
            old = json.loads(meta_path.read_text())
            if old.get("hash") != h:
                if not overwrite:
                    raise ConfigError(f"{out}: holds a sweep of another config (hash {old.get('hash')}, "
                                      f"this one {h}); use another --out or --overwrite")
                for p in chunks_dir.glob("*"):
                    p.unlink()
                for name in ("results.npz", "summary.json"):
                    (out / name).unlink(missing_ok=True)
        chunks_dir.mkdir(exist_ok=True)
        for p in chunks_dir.glob(".*.tmp"):
            p.unlink()
        _atomic_write_text(meta_path, to_json({"hash": h, "config": cfg.canonical(),
                                               "file": cfg.file}))

    sets = expand(cfg)
    M = cfg.per_gait
    full = {}
    for k, s in PARAMS.items():
        full[k] = np.full(M, cfg.fixed.get(k, s.default), np.float64)
    for a in cfg.axes:
        full[a.canonical] = np.asarray(sets[a.name], np.float64) * a.factor

    devices = jax.devices()
    ndev = len(devices)
    # Every kernel call sees the same static shape, CALL_SETS sets per device, whatever the chunk
    # size, the grid or the device count: each parameter set then runs through the same compiled
    # code, so results are bit-identical across chunkings and device counts.
    C = CALL_SETS * ndev
    mesh = Mesh(np.array(devices), ("batch",))
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    nproc, pid = jax.process_count(), jax.process_index()
    n_chunks = int(math.ceil(M / cfg.chunk_size))
    total_chunks = n_chunks * len(cfg.gaits)
    bar = _Progress(total_chunks, sys.stderr.isatty() if progress is None else progress)
    compile_s, run_s, block_times = {}, 0.0, {}
    computed = 0
    results = {k: [] for k in RESULT_METRICS}
    t_all = time.perf_counter()
    stopped = False
    pause = float(os.environ.get("CRABGAIT_CHUNK_PAUSE", "0") or 0)  # debugging / kill tests
    for gi, (g, sched) in enumerate(zip(cfg.gaits, schedules)):
        kernel = None
        for ci in range(n_chunks):
            path = chunks_dir / f"{g}_{ci:05d}.npz"
            lo, hi = ci * cfg.chunk_size, min((ci + 1) * cfg.chunk_size, M)
            got = _load_chunk(path, hi - lo) if path.exists() else None
            if got is None:
                if stop_after_chunks is not None and computed >= stop_after_chunks:
                    stopped = True
                    break
                if kernel is None:
                    kernel = make_kernel(robot, sched, cfg)
                t0 = time.perf_counter()
                pending = []  # every call of the chunk is dispatched before the first is awaited,
                # so the host prepares call i + 1 while the devices compute call i
                for blo in range(lo, hi, C):
                    idx = np.minimum(np.arange(blo, blo + C), hi - 1)  # pad with the last set
                    per = C // nproc
                    local = {k: v[idx][pid * per:(pid + 1) * per].astype(cfg.dtype)
                             for k, v in full.items()}
                    arr = {k: jax.make_array_from_process_local_data(sharding, v)
                           for k, v in local.items()}
                    tc = time.perf_counter()
                    outs = _dispatch_sharded(kernel, arr)
                    if g not in block_times:  # a gait's first call compiles: timed on its own
                        jax.block_until_ready(outs)
                        block_times[g] = [time.perf_counter() - tc]
                    pending.append((outs, min(C, hi - blo)))
                parts = []
                for outs, n in pending:
                    res = _gather(outs)
                    if nproc > 1:
                        from jax.experimental import multihost_utils

                        res = multihost_utils.process_allgather(res, tiled=True)
                    parts.append({k: np.asarray(v)[:n] for k, v in res.items()})
                got = {k: np.concatenate([p_[k] for p_ in parts]) for k in RESULT_METRICS}
                dt_chunk = time.perf_counter() - t0
                run_s += dt_chunk
                block_times[g].append((dt_chunk, len(pending)))
                computed += 1
                if is_main:
                    _atomic_savez(path, **got)
                if pause:
                    time.sleep(pause)
            for k in RESULT_METRICS:
                results[k].append(got[k])
            bar.update(1, hi - lo, g)
        if stopped:
            break
    bar.close()
    for g, (first, *chunks) in block_times.items():
        # the first call of a gait compiles its kernel (per device): its excess over a steady call
        calls = sum(n for _, n in chunks) - 1
        steady = (sum(t for t, _ in chunks) - first) / calls if calls > 0 else 0.0
        compile_s[g] = max(first - max(steady, 0.0), 0.0)
    run_s = max(run_s - sum(compile_s.values()), 0.0)  # evaluation time, compilation excluded
    if stopped:
        return {"stopped": True, "computed_chunks": computed}
    res = {k: np.concatenate(v) for k, v in results.items()}
    gait_idx = np.repeat(np.arange(len(cfg.gaits)), M)
    arrays = {a.name: np.tile(np.asarray(sets[a.name]), len(cfg.gaits)) for a in cfg.axes}
    arrays.update(res)
    arrays["gait"] = gait_idx
    arrays["gait_names"] = np.array(cfg.gaits)
    wall = time.perf_counter() - t_all
    summary = {
        "N": int(cfg.total), "per_gait": int(M), "chunks": total_chunks, "chunk_size": cfg.chunk_size,
        "devices": ndev, "processes": nproc, "computed_chunks": computed,
        "compile_s": compile_s, "run_s": run_s, "wall_s": wall,
        "feasible_count": {g: int(np.sum(res["feasible"][gait_idx == i])) for i, g in enumerate(cfg.gaits)},
        "best_feasible": best_feasible(cfg, arrays),
        "hash": h, **provenance(cfg.canonical()),
    }
    if is_main:
        from ._optional import MissingExtra

        try:
            write_plots(cfg, arrays, out)
            summary["plots"] = "written"
        except MissingExtra as e:  # the results stand without their pictures
            summary["plots"] = f"plots skipped: {e}"
        arrays["meta"] = np.array(to_json(summary))
        _atomic_savez(out / "results.npz", **arrays)
        _atomic_write_text(out / "summary.json", to_json(summary))
    return summary


def best_feasible(cfg: SweepConfig, arrays: dict) -> dict:
    """Per gait: the feasible set with the highest speed (ties: the larger ssm_fluid_min)."""
    out = {}
    for i, g in enumerate(cfg.gaits):
        sel = np.flatnonzero((arrays["gait"] == i) & arrays["feasible"].astype(bool))
        if sel.size == 0:
            out[g] = None
            continue
        key = np.lexsort((arrays["ssm_fluid_min"][sel], arrays["speed"][sel]))
        j = sel[key[-1]]
        entry = {a.name: float(arrays[a.name][j]) for a in cfg.axes}
        entry.update({k: float(arrays[k][j]) for k in ("speed", "ssm_min", "ssm_fluid_min",
                                                        "nesm_min", "force_angle_min",
                                                        "joint_speed_max", "nesm_fluid_min")})
        entry["index"] = int(j)
        out[g] = entry
    return out


def write_plots(cfg: SweepConfig, arrays: dict, out: Path):
    from .plots import heatmap, pareto

    hm = out / "heatmaps"
    hm.mkdir(exist_ok=True)
    grid_axes = [a for a in cfg.axes if a.values is not None and len(a.values) > 1] \
        if cfg.sampling == "grid" else []
    margins = ("ssm_fluid_min", "ssm_min", "nesm_min", "nesm_fluid_min", "force_angle_min")
    M = cfg.per_gait
    for gi, g in enumerate(cfg.gaits if grid_axes else ()):
        sl = slice(gi * M, (gi + 1) * M)
        shape = tuple(len(a.values) for a in cfg.axes)
        feas = arrays["feasible"][sl].reshape(shape).astype(bool)
        for i in range(len(grid_axes)):
            for j in range(i + 1, len(grid_axes)):
                ax_i = cfg.axes.index(grid_axes[i])
                ax_j = cfg.axes.index(grid_axes[j])
                other = tuple(k for k in range(len(shape)) if k not in (ax_i, ax_j))
                for mname in margins:
                    v = arrays[mname][sl].reshape(shape)
                    vm = np.where(feas, v, -np.inf)
                    best = np.max(vm, axis=other) if other else vm
                    ok = np.isfinite(best)
                    z = np.where(ok, best, np.max(v, axis=other) if other else v)
                    z = np.moveaxis(z, 0, 1) if ax_i < ax_j else z  # rows: axis j, cols: axis i
                    okz = np.moveaxis(ok, 0, 1) if ax_i < ax_j else ok
                    unit = "rad" if mname == "force_angle_min" else "m"
                    heatmap(hm / f"{g}_{mname}_{grid_axes[i].name}_vs_{grid_axes[j].name}.png",
                            np.asarray(grid_axes[i].values), np.asarray(grid_axes[j].values), z,
                            grid_axes[i].name, grid_axes[j].name,
                            f"{g}: {mname}" + (" (best over other axes)" if other else "")
                            + ", infeasible grey", mask=okz, zlabel=f"{mname} [{unit}]",
                            cmap="RdYlGn")
    groups = {}
    for gi, g in enumerate(cfg.gaits):
        sel = (arrays["gait"] == gi) & arrays["feasible"].astype(bool)
        groups[g] = (arrays["speed"][sel], arrays["ssm_fluid_min"][sel])
    pareto(out / "pareto.png", groups, title="Feasible sets: speed vs fluid stability margin")


def format_best_table(summary: dict) -> str:
    rows = ["gait  feasible  best speed [m/s]  ssm_min [m]  ssm_fluid_min [m]  nesm_min [m]  "
            "nesm_fluid_min [m]  parameters"]
    for g, b in summary["best_feasible"].items():
        n = summary["feasible_count"][g]
        if b is None:
            rows.append(f"{g:<5} {n:>8}  (no feasible set)")
            continue
        extras = ", ".join(f"{k}={v:.4g}" for k, v in b.items()
                           if k not in ("speed", "ssm_min", "ssm_fluid_min", "nesm_min",
                                        "force_angle_min", "joint_speed_max", "index",
                                        "nesm_fluid_min"))
        rows.append(f"{g:<5} {n:>8}  {b['speed']:>16.4f}  {b['ssm_min']:>11.3f}  "
                    f"{b['ssm_fluid_min']:>17.3f}  {b['nesm_min']:>12.3f}  "
                    f"{b.get('nesm_fluid_min', float('nan')):>18.3f}  {extras}")
    return "\n".join(rows)
