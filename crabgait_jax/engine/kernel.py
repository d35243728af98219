"""The sweep kernel: one compiled ``params → metrics`` program per gait (or one shared by every
gait, the schedule as data), evaluated in fixed-size calls of ``CALL_SETS`` sets, and its dispatch
over every device (``NamedSharding``), one host or several.

The compile policy of :mod:`crabgait_jax.compile` is applied here: the preset, and the fusion
policy the model's batch forms read while this traces them."""

from __future__ import annotations

import dataclasses
import numpy as np
from .params import PARAMS


BLOCK = 256  # parameter sets per vmapped sub-batch: the unit every set runs through
# sub-batches per device per kernel call, run by ``lax.map`` inside the call: the loop reuses its
# buffers from one sub-batch to the next (measured on 4096 sets: 2.4k page faults instead of
# 87.6k for one vmap) and is 1.2 x faster than one call per sub-batch (4c, 16 samples per phase,
# 2-core CPU; 4 sub-batches: 1.28 x, at twice the padding of the last call)
CALL_BLOCKS = 2
CALL_SETS = BLOCK * CALL_BLOCKS  # parameter sets per device per kernel call


RESULT_METRICS = ("speed", "ssm_min", "ssm_fluid_min", "nesm_min", "force_angle_min",
                  "longitudinal_min", "reachable", "within_limits", "joint_speed_max",
                  "joint_speed_ratio", "ik_residual_max", "feasible", "nesm_fluid_min", "mu_required_max",
                  "torque_ratio_max", "joint_lag_max")
_BOOL_METRICS = ("reachable", "within_limits", "feasible")
# every result metric's unit and meaning (the store's CF attributes, the plots' labels)
METRIC_INFO = {
    "speed": ("m/s", "mean walking speed over the cycle"),
    "ssm_min": ("m", "static stability margin (McGhee-Frank), cycle minimum"),
    "ssm_fluid_min": ("m", "fluid static stability margin (gravity, buoyancy and drag), cycle minimum"),
    "nesm_min": ("m", "normalised energy stability margin of the weight (dry), cycle minimum"),
    "force_angle_min": ("rad", "force-angle stability margin, cycle minimum"),
    "longitudinal_min": ("m", "longitudinal stability margin along the motion, cycle minimum"),
    "reachable": ("1", "the IK reaches every sample of the cycle"),
    "within_limits": ("1", "every joint within its limits at every sample"),
    "joint_speed_max": ("rad/s", "largest joint speed over the cycle"),
    "joint_speed_ratio": ("1", "largest joint speed relative to its limit"),
    "ik_residual_max": ("m", "largest IK position residual over the cycle"),
    "feasible": ("1", "feasible: reachable, within the joint limits, ssm_min and ssm_fluid_min > 0, and "
                      "(verdict = 'contact') joint_lag_max <= 5 deg, mu_required_max <= friction and "
                      "torque_ratio_max <= 1, or (verdict = 'margins') joint_speed_ratio <= 1"),
    "nesm_fluid_min": ("m", "energy stability margin under water (gravity, buoyancy, drag), cycle minimum"),
    "mu_required_max": ("1", "largest friction coefficient the standing feet need (stiffness-weighted "
                             "contact forces; inf: they cannot hold the load), cycle maximum"),
    "torque_ratio_max": ("1", "largest joint torque relative to its limit under the same contact forces, "
                              "cycle maximum"),
    "joint_lag_max": ("rad", "largest predicted joint tracking error over two cycles: the servo targets' lag "
                             "behind the plan (they move no faster than the joint speed limits) and the "
                             "servos' own lag, (kv + damping) q' / kp"),
}
PROGRAMS = ("auto", "shared", "per_gait")  # the ``kernel`` key of sweep and optimiser configs
TERRAINS = ("flat", "plane")  # KernelSpec.terrain


@dataclasses.dataclass(frozen=True)
class KernelSpec:
    """What a sweep kernel is compiled for, besides the robot and the gait: samples per phase, the
    soft minimum's temperature, the dtype, and the program — ``shared_samples`` ``None`` for the
    per-gait program (the schedule baked in), else the samples per cycle of the shared program
    (the schedule as data, every gait padded to this many) — and what ``feasible`` judges
    (``verdict``: :data:`crabgait_jax.engine.pipeline.VERDICTS`) — and on what ground:
    ``terrain`` ``"flat"`` (the level floor z = 0: the program knows nothing of terrain, the
    ``slope`` inputs unread) or ``"plane"`` (each set's ``slope`` and ``slope_direction``, the
    latter relative to its walking direction, on the fixed ``heightmap`` where one is given),
    and the body's ``attitude`` on it (:data:`crabgait_jax.model.terrain.ATTITUDES`)."""

    samples_per_phase: int
    temperature: float
    dtype: str
    shared_samples: int | None = None
    verdict: str = "contact"
    terrain: str = "flat"
    heightmap: object = None  # a crabgait_jax.model.terrain.HeightMap (compared by content)
    attitude: str = "level"


_KERNELS: dict = {}


def make_kernel(robot, schedule, spec: KernelSpec, use_store: bool = True, metrics: tuple = RESULT_METRICS,
                compiler_options: dict | None = None):
    """``params → metrics`` for one gait; inputs ``{canonical name: (CALL_SETS,)}``, evaluated
    as ``lax.map`` over ``CALL_BLOCKS`` sub-batches of ``BLOCK`` sets, each by
    :func:`crabgait_jax.engine.pipeline.cycle_metrics_batch`.

    ``spec.shared_samples`` picks the compiled program: ``None``, the per-gait one, the gait's schedule baked in
    (margins per support pattern: the fastest to run, one compilation per gait), or
    a number, one program for every gait of the sweep with the schedule as data
    (:class:`crabgait_jax.trajectory.ScheduleTables`, every gait's cycle padded to the longest,
    margins on all six feet with contact masks: one compilation, more arithmetic per set). Both
    give the same metrics (tested: float64 to 1e-13; float32 within rounding).

    The driver runs this one program on every device, each on its shard of the batch (placed by
    a ``NamedSharding``): the same per-device code on one device or many, so results are
    bit-identical whatever the device count. It runs as a ``jax.export`` artifact, kept between
    runs by :mod:`crabgait_jax.compile.kernel_store` when the compile cache is on (``use_store=False``:
    traced here, for timing the trace). ``metrics``: the metrics it returns (the optimiser asks for
    the soft companions too). ``compiler_options``: a preset of :mod:`crabgait_jax.compile.options`
    (the sweep's keep XLA's defaults; the optimiser's kernel compiles with ``FEW_CALLS``, and a
    preset with XLA's loop emitters is traced with the compile policy's ``ik_search_loop``:
    :mod:`crabgait_jax.compile.policy`).
    """
    import jax

    from ..compile.options import loop_emitters

    shared = spec.shared_samples is not None
    # the IK search as a loop where the preset compiles with XLA CPU's loop emitters (the
    # optimiser's FEW_CALLS): compiled faster at the same speed; the fusion emitters run it slower
    search_loop = loop_emitters(compiler_options)
    K = spec.shared_samples
    tabs = _tables(schedule, spec.samples_per_phase, spec.dtype, K) if shared else None  # this gait's tables: the shared program's data
    metrics = tuple(metrics)
    if spec.terrain not in TERRAINS:
        raise ValueError(f"terrain = {spec.terrain!r}: expected one of {TERRAINS}")
    on_ground = spec.terrain != "flat"
    ground = (spec.terrain, None if spec.heightmap is None else spec.heightmap.digest, spec.attitude)
    key = (robot.fingerprint(), None if shared else schedule, K, spec.samples_per_phase,
           spec.temperature, spec.dtype, spec.verdict, use_store, metrics,
           repr(sorted((compiler_options or {}).items())), ground if on_ground else None)
    dtype = np.dtype(spec.dtype)
    fn = _KERNELS.get(key)
    if fn is None:  # one compiled program per process for the same gait (or K) and settings
        from ..compile.kernel_store import exported_kernel

        example = ({k: jax.ShapeDtypeStruct((CALL_SETS,), dtype) for k in PARAMS},)
        desc = {"kind": "sweep_kernel", "robot": robot.fingerprint(),
                "samples_per_phase": spec.samples_per_phase, "temperature": spec.temperature,
                "dtype": spec.dtype, "verdict": spec.verdict, "call_sets": CALL_SETS, "block": BLOCK,
                "metrics": metrics,
                "ik_search_loop": search_loop}
        if on_ground:
            desc["ground"] = list(ground)
        if shared:
            example += (jax.tree.map(lambda v: jax.ShapeDtypeStruct((CALL_BLOCKS,) + v.shape, v.dtype), tabs),)
            desc.update(kind="sweep_kernel_shared", samples=K, tables="per_sub_batch")
        else:
            desc["schedule"] = dataclasses.asdict(schedule)
        fn = exported_kernel(_program(robot, schedule, spec, metrics, search_loop), example, desc,
                             use_store=use_store, compiler_options=compiler_options)
        if use_store:
            _KERNELS[key] = fn
    return _WithTables(fn, tabs) if shared else fn


def _program(robot, schedule, spec: KernelSpec, metrics: tuple, search_loop: bool):
    """The traced function of :func:`make_kernel`: ``kernel(flat, tables=None)``, inputs
    ``{name: (CALL_SETS,)}`` (the shared program's ``tables`` a dict with a leading axis of
    ``CALL_BLOCKS``: each sub-batch's own gait) → ``{metric: (CALL_SETS,)}``, as ``lax.map`` over
    the sub-batches of :func:`crabgait_jax.engine.pipeline.cycle_metrics_batch`."""
    import jax

    from ..compile import policy
    from ..engine.params import terrain_of, to_model
    from ..engine.pipeline import cycle_metrics_batch
    from ..gait.trajectory import ScheduleTables

    dtype = np.dtype(spec.dtype)
    on_ground = spec.terrain != "flat"

    def block(flat, tables):  # {name: (BLOCK,)} -> {metric: (BLOCK,)}
        gp, cur = to_model(flat, dtype)
        ground = terrain_of(flat, gp.stride, spec.heightmap, dtype) if on_ground else None
        with policy.applied(ik_search_loop=search_loop):
            m = cycle_metrics_batch(robot, schedule if tables is None else ScheduleTables(**tables), gp,
                                    cur, spec.samples_per_phase, spec.temperature, verdict=spec.verdict,
                                    terrain=ground, attitude=spec.attitude)
        return {k: m[k] for k in metrics}

    def kernel(flat, tables=None):
        split = {k: v.reshape(-1, BLOCK) for k, v in flat.items()}
        if tables is None:
            out = jax.lax.map(lambda f: block(f, None), split)
        else:
            out = jax.lax.map(lambda a: block(*a), (split, tables))
        return {k: v.reshape(-1) for k, v in out.items()}

    return kernel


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


def _tables(schedule, samples_per_phase: int, dtype: str, K: int) -> dict:
    """One gait's schedule tables padded to ``K`` samples, as the shared program's data."""
    from ..gait.trajectory import schedule_tables

    return dataclasses.asdict(schedule_tables(schedule, samples_per_phase, K, np.dtype(dtype)))


def _prepare_shared(robot, schedules, spec: KernelSpec):
    """Ready the shared program for the sweep's per-device call on its first device: made
    (:func:`make_kernel`) and lowered here, then compiled in a thread — warm, loaded from the
    compile cache: ≈ 0.8 s deserialising, which releases the GIL, so what this thread does next
    (the results store's opening) runs beside it. Returns a ``Future`` of the program
    (``make_kernel(...).fn``); the sweep's first call then finds it compiled in this process."""
    import jax
    from jax.sharding import SingleDeviceSharding

    from ..compile.threads import in_thread

    kern = make_kernel(robot, schedules[0], spec)
    on = SingleDeviceSharding(jax.local_devices()[0])  # the first shard's (_dispatch_sharded)
    flat = {k: jax.ShapeDtypeStruct((CALL_SETS,), np.dtype(spec.dtype), sharding=on) for k in PARAMS}
    tabs = {k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=on) for k, v in kern.stacked.items()}
    lowered = kern.fn.lower(flat, tabs)  # (Python: here, not contending with the opening)

    def compiled():
        lowered.compile()
        return kern.fn

    return in_thread(compiled, name="crabgait-prepare")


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
