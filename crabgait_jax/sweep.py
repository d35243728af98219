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
import hashlib
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from . import _atomic
from .config import MISSING, ConfigError, Ctx, read_toml, resolve_config
from .params import PARAMS, check_value, read_values, resolve_name

__all__ = ["SweepConfig", "load_sweep_config", "parse_sweep_config", "run_sweep", "expand",
           "open_finished", "set_values", "evaluate_sets"]

BLOCK = 256  # parameter sets per vmapped sub-batch: the unit every set runs through
# sub-batches per device per kernel call, run by ``lax.map`` inside the call: the loop reuses its
# buffers from one sub-batch to the next (measured on 4096 sets: 2.4k page faults instead of
# 87.6k for one vmap) and is 1.2 x faster than one call per sub-batch (4c, 16 samples per phase,
# 2-core CPU; 4 sub-batches: 1.28 x, at twice the padding of the last call)
CALL_BLOCKS = 2
# kernel = "auto": the shared program (one compilation for every gait) up to this many sets per
# gait; the per-gait programs above it, where their faster run outweighs compiling each gait
SHARED_MAX_SETS = 65536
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
    kernel: str = "auto"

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
             "axes": [dataclasses.asdict(a) for a in self.axes], "kernel": self.kernel}
        return json.loads(json.dumps(d))

    @classmethod
    def from_canonical(cls, d: dict, file: str = "") -> "SweepConfig":
        """The config back from :meth:`canonical` (as stored in a sweep's ``sweep.json``)."""
        axes = tuple(Axis(a["name"], a["canonical"], a["factor"],
                          None if a["values"] is None else tuple(a["values"]), a.get("low"), a.get("high"))
                     for a in d["axes"])
        return cls(d["robot"], tuple(d["gaits"]), d["motion"], d["samples_per_phase"], d["chunk_size"],
                   dict(d["fixed"]), axes, d["sampling"], d["num_samples"], d["seed"], d["dtype"],
                   d["temperature"], {}, file,
                   d.get("kernel", "per_gait"))  # written before the key existed: per-gait programs

    @property
    def program(self) -> str:
        """The compiled program the sweep runs: ``"shared"`` (one for all its gaits, the schedule
        as data) or ``"per_gait"`` (one per gait, the schedule baked in); ``kernel = "auto"``
        takes the shared one up to :data:`SHARED_MAX_SETS` sets per gait, where compiling
        dominates the wait."""
        if self.kernel != "auto":
            return self.kernel
        return "shared" if self.per_gait <= SHARED_MAX_SETS else "per_gait"


_TOP = ("robot", "gaits", "motion", "samples_per_phase", "chunk_size", "fixed", "axes",
        "sampling", "num_samples", "seed", "dtype", "temperature", "gaits_file", "kernel")
KERNELS = ("auto", "shared", "per_gait")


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
    kernel = c.sub("kernel").string(raw.get("kernel", "auto"), KERNELS)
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
                       num_samples, seed, dtype, temperature, raw, file, kernel)


def expand(cfg: SweepConfig) -> dict[str, np.ndarray]:
    """The parameter sets of one gait: ``{axis name (config units): (M,)}`` in a fixed order
    (:func:`crabgait_jax.store.sets_for` of the whole range; the sweep itself never builds it)."""
    from .store import sets_for

    return sets_for(cfg, 0, cfg.per_gait)


def config_hash(cfg: SweepConfig, robot_fp: str, schedules: list) -> str:
    """What the results depend on: the config, the robot, the schedules and the program that
    computes them (a per-gait sweep hashes as before the shared program existed, so its results
    stay resumable)."""
    conf = {k: v for k, v in cfg.canonical().items() if k != "kernel"}
    d = {"config": conf, "robot": robot_fp, "schedules": [dataclasses.asdict(s) for s in schedules]}
    if cfg.program == "shared":
        d["program"] = "shared"
    blob = json.dumps(d, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


# ------------------------------------------------------------------------------------------
# the kernel and its sharded, chunked driver
# ------------------------------------------------------------------------------------------

_KERNELS: dict = {}


def _schedules(cfg: SweepConfig) -> list:
    from .gaits import get_schedule

    return [get_schedule(g, cfg.motion, cfg.raw.get("gaits_file")) for g in cfg.gaits]


def shared_samples(cfg: SweepConfig) -> int:
    """Samples per cycle of the shared program: the longest of the sweep's gaits."""
    return max(s.num_phases for s in _schedules(cfg)) * cfg.samples_per_phase


def make_kernel(robot, schedule, cfg: SweepConfig, use_store: bool = True, metrics: tuple = RESULT_METRICS,
                compiler_options: dict | None = None):
    """``params → metrics`` for one gait; inputs ``{canonical name: (CALL_SETS,)}``, evaluated
    as ``lax.map`` over ``CALL_BLOCKS`` sub-batches of ``BLOCK`` sets, each by
    :func:`crabgait_jax.pipeline.cycle_metrics_batch`.

    ``cfg.program`` picks the compiled program: ``"per_gait"``, the gait's schedule baked in
    (margins per support pattern: the fastest to run, one compilation per gait), or
    ``"shared"``, one program for every gait of the sweep with the schedule as data
    (:class:`crabgait_jax.trajectory.ScheduleTables`, every gait's cycle padded to the longest,
    margins on all six feet with contact masks: one compilation, more arithmetic per set). Both
    give the same metrics (tested: float64 to 1e-13; float32 within rounding).

    The driver runs this one program on every device, each on its shard of the batch (placed by
    a ``NamedSharding``): the same per-device code on one device or many, so results are
    bit-identical whatever the device count. It runs as a ``jax.export`` artifact, kept between
    runs by :mod:`crabgait_jax.kernel_store` when the compile cache is on (``use_store=False``:
    traced here, for timing the trace). ``metrics``: the metrics it returns (the optimiser asks for
    the soft companions too). ``compiler_options``: a preset of :mod:`crabgait_jax.compile_options`
    (the sweep's keep XLA's defaults; the optimiser's kernel compiles with ``FEW_CALLS``, and a
    preset with XLA's loop emitters takes the IK search as a loop: ``search_loop`` of
    :func:`crabgait_jax.ik.closed_form_soa`).
    """
    import jax

    from .params import to_model
    from .compile_options import loop_emitters
    from .pipeline import cycle_metrics_batch

    shared = cfg.program == "shared"
    # the IK search as a loop where the preset compiles with XLA CPU's loop emitters (the
    # optimiser's FEW_CALLS): compiled faster at the same speed; the fusion emitters run it slower
    search_loop = loop_emitters(compiler_options)
    K = shared_samples(cfg) if shared else None
    tabs = _tables(schedule, cfg, K) if shared else None  # this gait's tables: the shared program's data
    metrics = tuple(metrics)
    key = (robot.fingerprint(), None if shared else schedule, K, cfg.samples_per_phase,
           cfg.temperature, cfg.dtype, use_store, metrics, repr(sorted((compiler_options or {}).items())))
    dtype = np.dtype(cfg.dtype)
    fn = _KERNELS.get(key)
    if fn is None:  # one compiled program per process for the same gait (or K) and settings
        from .trajectory import ScheduleTables

        def block(flat, tables):  # {name: (BLOCK,)} -> {metric: (BLOCK,)}
            gp, cur = to_model(flat, dtype)
            m = cycle_metrics_batch(robot, schedule if tables is None else ScheduleTables(**tables), gp,
                                    cur, cfg.samples_per_phase, cfg.temperature, search_loop)
            return {k: m[k] for k in metrics}

        def kernel(flat, tables=None):  # {name: (CALL_SETS,)}; the shared program's tables as a
            # dict (serializable) with a leading axis of CALL_BLOCKS: each sub-batch's own gait
            split = {k: v.reshape(-1, BLOCK) for k, v in flat.items()}
            if tables is None:
                out = jax.lax.map(lambda f: block(f, None), split)
            else:
                out = jax.lax.map(lambda a: block(*a), (split, tables))
            return {k: v.reshape(-1) for k, v in out.items()}

        from .kernel_store import exported_kernel

        example = ({k: jax.ShapeDtypeStruct((CALL_SETS,), dtype) for k in PARAMS},)
        desc = {"kind": "sweep_kernel", "robot": robot.fingerprint(),
                "samples_per_phase": cfg.samples_per_phase, "temperature": cfg.temperature,
                "dtype": cfg.dtype, "call_sets": CALL_SETS, "block": BLOCK, "metrics": metrics,
                "ik_search_loop": search_loop}
        if shared:
            example += (jax.tree.map(lambda v: jax.ShapeDtypeStruct((CALL_BLOCKS,) + v.shape, v.dtype), tabs),)
            desc.update(kind="sweep_kernel_shared", samples=K, tables="per_sub_batch")
        else:
            desc["schedule"] = dataclasses.asdict(schedule)
        fn = exported_kernel(kernel, example, desc, use_store=use_store, compiler_options=compiler_options)
        if use_store:
            _KERNELS[key] = fn
    return _WithTables(fn, tabs) if shared else fn


class _WithTables:
    """The shared program with one gait's tables bound (to every sub-batch of a call): called
    (and lowered) like a per-gait kernel, ``flat → metrics``; ``fn(flat, tables)`` is the program
    itself, ``tables`` leaves ``(CALL_BLOCKS, ...)``: a gait per sub-batch (the sweep mixes gaits
    in a call, :func:`_run_mixed`)."""

    def __init__(self, fn, tables):
        self.fn = fn
        self.stacked = {k: np.ascontiguousarray(np.broadcast_to(v, (CALL_BLOCKS,) + v.shape))
                        for k, v in tables.items()}
        self._on = {}

    def _tables_for(self, flat):
        """The stacked tables on the device of ``flat`` when it is committed to one, as the
        sweep's are (jit compiles a program per input placement; the sweep's cached one is then
        the one used), else as NumPy."""
        import jax

        x = next(iter(flat.values()))
        devs = x.devices() if isinstance(x, jax.Array) and getattr(x, "committed", False) else ()
        if len(devs) != 1:
            return self.stacked
        d = next(iter(devs))
        if d not in self._on:
            self._on[d] = jax.device_put(self.stacked, d)
        return self._on[d]

    def __call__(self, flat):
        return self.fn(flat, self._tables_for(flat))

    def lower(self, flat):
        return self.fn.lower(flat, self._tables_for(flat))


def _tables(schedule, cfg: SweepConfig, K: int):
    from .trajectory import schedule_tables

    return dataclasses.asdict(schedule_tables(schedule, cfg.samples_per_phase, K, np.dtype(cfg.dtype)))


def _prepare_shared(robot, schedules, cfg: SweepConfig):
    """Ready the shared program for the sweep's per-device call on its first device: made
    (:func:`make_kernel`) and lowered here, then compiled in a thread — warm, loaded from the
    compile cache: ≈ 0.8 s deserialising, which releases the GIL, so what this thread does next
    (the results store's opening) runs beside it. Returns a ``Future`` of the program
    (``make_kernel(...).fn``); the sweep's first call then finds it compiled in this process."""
    import jax
    from jax.sharding import SingleDeviceSharding

    from ._threads import in_thread

    kern = make_kernel(robot, schedules[0], cfg)
    on = SingleDeviceSharding(jax.local_devices()[0])  # the first shard's (_dispatch_sharded)
    flat = {k: jax.ShapeDtypeStruct((CALL_SETS,), np.dtype(cfg.dtype), sharding=on) for k in PARAMS}
    tabs = {k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=on) for k, v in kern.stacked.items()}
    lowered = kern.fn.lower(flat, tabs)  # (Python: here, not contending with the opening)

    def compiled():
        lowered.compile()
        return kern.fn

    return in_thread(compiled, name="crabgait-prepare")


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


def evaluate_sets(cfg: SweepConfig, gait_index: int, full: dict) -> dict:
    """The sweep kernel's metrics ``{metric: (n,)}`` of parameter sets ``full`` (SI, as from
    :func:`set_values`, any values): the same compiled program and padding rule as the sweep,
    on the default device. The inputs are committed to that device, as the sweep's shards are:
    jit compiles a program per input placement, so this finds the sweep's executable in the
    compile cache (``crabgait validate`` after a sweep: no kernel compile)."""
    import jax

    from ._batching import pad_index
    from ._devices import default_device
    from .robot import load_robot

    robot = load_robot(cfg.robot).astype(cfg.dtype)
    kernel = make_kernel(robot, _schedules(cfg)[gait_index], cfg)
    n = len(next(iter(full.values())))
    dev = default_device()
    out = []
    for lo in range(0, n, CALL_SETS):
        idx = pad_index(lo, CALL_SETS, n)
        res = kernel(jax.device_put({k: np.asarray(v)[idx].astype(cfg.dtype) for k, v in full.items()}, dev))
        out.append({k: np.asarray(v)[:min(CALL_SETS, n - lo)] for k, v in res.items()})
    return {k: np.concatenate([o[k] for o in out]) for k in RESULT_METRICS}


def _dispatch_sharded(kernel, *args: dict) -> list:
    """Apply ``kernel`` to every addressable shard of the sharded inputs (each argument a dict of
    arrays sharded alike along their first axis; the kernel gets each one's shard on the device):
    one asynchronous dispatch per device; returns the per-device outputs in batch order (not yet
    waited for)."""
    first = next(iter(args[0].values()))
    shards = sorted(first.addressable_shards, key=lambda sh: sh.index[0].start or 0)
    outs = []
    for sh in shards:
        parts = [{k: next(s for s in v.addressable_shards if s.device == sh.device).data
                  for k, v in a.items()} for a in args]
        outs.append(kernel(*parts))
    return outs


def _gather(outs: list) -> dict:
    """Wait for :func:`_dispatch_sharded`'s outputs and reassemble them (this process's part)."""
    return {k: np.concatenate([np.asarray(o[k]) for o in outs]) for k in outs[0]}


def _results_of(outs: list, nproc: int) -> dict:
    """:func:`_gather`, then every process's part (a collective call in a multi-host run):
    ``{metric: (sets of the call,)}`` as NumPy."""
    res = _gather(outs)
    if nproc > 1:
        from jax.experimental import multihost_utils

        res = multihost_utils.process_allgather(res, tiled=True)
    return {k: np.asarray(v) for k, v in res.items()}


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
    ``plot_workers``: the processes that draw the maps (:mod:`crabgait_jax._plot_worker`) — a
    ``PlotWorkers`` the caller started (and closes), a count to start here (0: draw in this
    process), or ``None``: :func:`default_plot_workers` of them.
    """
    from ._plot_worker import PlotWorkers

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
    from .provenance import usable_cores

    return 2 if usable_cores() >= 2 else 1


def _run_sweep(cfg, out_dir, overwrite, progress, log, stop_after_chunks, workers) -> dict:
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from .provenance import provenance, to_json
    from .robot import load_robot
    from .store import STORE_NAME, ResultsStore, sets_for

    log = log or (lambda s: None)
    out = Path(out_dir)
    robot = load_robot(cfg.robot).astype(cfg.dtype)
    schedules = _schedules(cfg)
    h = config_hash(cfg, robot.fingerprint(), schedules)
    nproc, pid = jax.process_count(), jax.process_index()
    is_main = pid == 0
    prov = provenance(cfg.canonical())
    store = ResultsStore(out / STORE_NAME, cfg, h, RESULT_METRICS, _metric_dtypes(cfg))
    prepared = None  # the shared program being readied (_prepare_shared)
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        meta_path = out / "sweep.json"
        fresh = False
        if meta_path.exists():
            try:
                old = json.loads(meta_path.read_text()).get("hash")
            except (OSError, ValueError):
                old = None
            if old != h:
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
            prepared = _prepare_shared(robot, schedules, cfg)
        shutil.rmtree(out / "chunks", ignore_errors=True)  # the layout before results.zarr
        for p in out.glob(".*.tmp"):  # torn temporaries of a killed run
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        store.clean_temporaries()
        store.open({"config": to_json(cfg.canonical()), "file": cfg.file, **{
            k: to_json(v) if not isinstance(v, str) else v for k, v in prov.items() if k != "config"}},
            fresh=fresh)
        _atomic.write_text(meta_path, to_json({"hash": h, "config": cfg.canonical(), "file": cfg.file}))
    plan = store.plan
    n_chunks = len(plan.ranges)
    chunks = [(gi, ci) for gi in range(len(cfg.gaits)) for ci in range(n_chunks)]
    # process 0 decides which chunks remain and every process follows its list: the collective
    # calls then match whatever each process's file system shows
    todo = np.zeros(len(chunks), np.int32)
    if is_main:
        todo[:] = [store.read_chunk(gi, ci) is None for gi, ci in chunks]
    if nproc > 1:
        from jax.experimental import multihost_utils

        todo = np.asarray(multihost_utils.broadcast_one_to_all(todo))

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
    wall = time.perf_counter() - t_all
    summary = {
        "N": int(cfg.total), "per_gait": int(cfg.per_gait), "chunks": len(chunks),
        "chunk_size": cfg.chunk_size, "devices": ndev, "processes": nproc, "computed_chunks": computed,
        "compile_s": compile_s, "run_s": run_s, "wall_s": wall, "hash": h,
        "store": str(out / STORE_NAME), **prov,
    }
    if not is_main:
        return summary
    per_gait = {}
    feas_count, best = {}, {}
    small = cfg.total <= NPZ_MAX_SETS
    best_keys = ("feasible", "speed", "ssm_min", "ssm_fluid_min", "nesm_min", "force_angle_min",
                 "joint_speed_max", "nesm_fluid_min")
    for gi, g in enumerate(cfg.gaits):
        m = store.read_gait(gi, None if small else best_keys)  # bounded memory for big sweeps
        feas_count[g] = int(np.sum(m["feasible"]))
        best[g] = _best_of(cfg, gi, m)
        if cfg.total <= NPZ_MAX_SETS:
            per_gait[g] = m
    summary["feasible_count"], summary["best_feasible"] = feas_count, best
    arrays = None
    if cfg.total <= NPZ_MAX_SETS:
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
    from ._optional import MissingExtra

    try:
        write_plots(cfg, store, out, workers, per_gait or None)
        summary["plots"] = "written"
    except MissingExtra as e:  # the results stand without their pictures
        summary["plots"] = f"plots skipped: {e}"
    if arrays is not None:
        arrays["meta"] = np.array(to_json(summary))
        _atomic.savez(out / "results.npz", **arrays)
    store.finish({"summary": to_json({k: v for k, v in summary.items() if k not in prov})})
    _atomic.write_text(out / "summary.json", to_json(summary))
    return summary


def _run_per_gait(cfg, robot, schedules, store, plan, jobs, C, sharding, nproc, pid, is_main, bar, pause):
    """The per-gait programs' sweep of the chunks ``jobs`` (``[(gait index, chunk index)]``, in
    order): each chunk in calls of ``C`` sets (its last call padded with its last set) through
    its gait's program, written when its calls are back. Returns what :func:`_run_mixed` does."""
    import jax

    from ._batching import pad_index
    from .store import sets_for

    kernels, block_times, run_s, computed = {}, {}, 0.0, 0
    for gi, ci in jobs:
        g = cfg.gaits[gi]
        lo, hi = plan.ranges[ci]
        if gi not in kernels:
            kernels[gi] = make_kernel(robot, schedules[gi], cfg)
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

    from ._batching import pad_index
    from .store import sets_for

    if not jobs:
        return {}, 0.0, 0
    K = shared_samples(cfg)
    t0 = time.perf_counter()
    fn = prepared.result() if prepared is not None else make_kernel(robot, schedules[jobs[0][0]], cfg).fn
    tables = {}
    n_blocks = C // BLOCK  # sub-batches per call, all devices
    per, per_blocks = C // nproc, n_blocks // nproc

    def blocks():  # (chunk state, sub-batch index, {name: (BLOCK,)}, gait index)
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
                tables[gi] = _tables(schedules[gi], cfg, K)
            for b in range(nb):
                yield job, b, {k: v[b * BLOCK:(b + 1) * BLOCK] for k, v in full.items()}, gi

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
        res = _results_of(outs, nproc)
        for i, (job, b, _, _) in enumerate(call):
            for k in RESULT_METRICS:
                job["out"][k][b] = res[k][i * BLOCK:(i + 1) * BLOCK]
            job["left"] -= 1
            if job["left"] == 0:
                got = {k: np.concatenate(v)[:job["n"]] for k, v in job["out"].items()}
                if is_main:
                    store.write_chunk(job["gi"], job["ci"], got, job["sets"])
                computed += 1
                if pause:
                    time.sleep(pause)
                bar.update(job["n"], cfg.gaits[job["gi"]])

    first_s, calls, pending, call = None, 0, [], []
    for item in blocks():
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


_BOOL_METRICS = ("reachable", "within_limits", "feasible")


def _best_of(cfg: SweepConfig, gi: int, m: dict) -> dict | None:
    """The fastest feasible set of gait ``gi``'s metrics ``m`` (flat ``(M,)``; ties: the larger
    ssm_fluid_min, then the later set); ``index`` counts over all gaits, as in results.npz."""
    from .store import sets_for

    sel = np.flatnonzero(np.asarray(m["feasible"], bool))
    if sel.size == 0:
        return None
    key = np.lexsort((np.asarray(m["ssm_fluid_min"])[sel], np.asarray(m["speed"])[sel]))
    j = int(sel[key[-1]])
    entry = {a.name: float(sets_for(cfg, j, j + 1)[a.name][0]) for a in cfg.axes}
    entry.update({k: float(m[k][j]) for k in ("speed", "ssm_min", "ssm_fluid_min", "nesm_min",
                                              "force_angle_min", "joint_speed_max", "nesm_fluid_min")})
    entry["index"] = gi * cfg.per_gait + j
    return entry


_FRONT_IN_MAPS = 4.5  # the Pareto front's drawing in heatmaps (measured on the default sweep)


def write_plots(cfg: SweepConfig, store, out: Path, workers=None, metrics: dict | None = None):
    """Heatmaps of every margin over each pair of grid axes per gait (the best over the other
    axes, infeasible cells grey) and the Pareto fronts, read from the results store one gait at
    a time (``metrics``: ``{gait: {metric: (M,)}}`` already read from it, as the sweep has them
    for results.npz). ``workers``: a :class:`crabgait_jax._plot_worker.PlotWorkers` to draw them
    on (the maps split between its processes, the front with the first share), else drawn here."""
    hm = out / "heatmaps"
    jobs = []
    hm.mkdir(exist_ok=True)
    grid_axes = [a for a in cfg.axes if a.values is not None and len(a.values) > 1] \
        if cfg.sampling == "grid" else []
    margins = ("ssm_fluid_min", "ssm_min", "nesm_min", "nesm_fluid_min", "force_angle_min")
    groups = {}
    for gi, g in enumerate(cfg.gaits):
        m = metrics[g] if metrics is not None else store.read_gait(gi, ("feasible", "speed") + margins)
        feas_flat = np.asarray(m["feasible"], bool)
        groups[g] = (np.asarray(m["speed"])[feas_flat], np.asarray(m["ssm_fluid_min"])[feas_flat])
        if not grid_axes:
            continue
        shape = tuple(len(a.values) for a in cfg.axes)
        feas = feas_flat.reshape(shape)
        for i in range(len(grid_axes)):
            for j in range(i + 1, len(grid_axes)):
                ax_i = cfg.axes.index(grid_axes[i])
                ax_j = cfg.axes.index(grid_axes[j])
                other = tuple(k for k in range(len(shape)) if k not in (ax_i, ax_j))
                for mname in margins:
                    v = np.asarray(m[mname]).reshape(shape)
                    vm = np.where(feas, v, -np.inf)
                    best = np.max(vm, axis=other) if other else vm
                    ok = np.isfinite(best)
                    z = np.where(ok, best, np.max(v, axis=other) if other else v)
                    z = np.moveaxis(z, 0, 1) if ax_i < ax_j else z  # rows: axis j, cols: axis i
                    okz = np.moveaxis(ok, 0, 1) if ax_i < ax_j else ok
                    unit = "rad" if mname == "force_angle_min" else "m"
                    jobs.append(dict(
                        path=hm / f"{g}_{mname}_{grid_axes[i].name}_vs_{grid_axes[j].name}.png",
                        x=np.asarray(grid_axes[i].values), y=np.asarray(grid_axes[j].values), z=z,
                        xlabel=grid_axes[i].name, ylabel=grid_axes[j].name,
                        title=f"{g}: {mname}" + (" (best over other axes)" if other else "")
                        + ", infeasible grey", mask=okz, zlabel=f"{mname} [{unit}]", cmap="RdYlGn"))
    front = ("pareto", (out / "pareto.png", groups), {"title": "Feasible sets: speed vs fluid stability margin"})
    if workers is not None and workers.procs:
        # contiguous shares, one per worker (each renders a grid's shared frame once); the front
        # goes to the first, which draws that many maps fewer (the default sweep's front: 0.17 s,
        # its maps ≈ 0.038 s each)
        n_w, n = len(workers.procs), len(jobs)
        cuts = np.clip(np.arange(n_w + 1) * (n + _FRONT_IN_MAPS) / n_w - _FRONT_IN_MAPS, 0, n)
        cuts = cuts.round().astype(int)
        shares = [jobs[a:b] for a, b in zip(cuts[:-1], cuts[1:]) if b > a]
        workers.run([("heatmaps", (sh,), {}) for sh in shares] + [front])
        return
    from .plots import heatmaps, pareto

    heatmaps(jobs)
    pareto(*front[1], **front[2])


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
