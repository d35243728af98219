"""Tune the cosine-trajectory parameters with optax: constrained, batched multi-start optimisation.

Every tuned parameter lives in its bounds by a smooth reparametrisation
``x = lo + (hi − lo) · sigmoid(z)`` (no clipping, no dead gradients). The objective is minimised
with a quadratic penalty on the constraint violations (soft-min margins, joint-limit, joint-speed
and IK-residual violations), with the penalty weight growing geometrically over the run. All
starts run at once (``vmap``); one jitted step updates them with optax. The verdict re-checks every
start with the hard (non-smooth) metrics: the result is the best feasible start, or — when none is
feasible — the least-violating one, reported as infeasible.

Objectives: ``max_speed`` (subject to ``margin_min >= margin_floor``), ``max_margin`` (subject to
``speed >= required_speed``) and ``weighted`` (``w_speed · speed / speed_scale + w_margin ·
margin``, both floors as constraints).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import math
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._batching import pad_index
from ._devices import default_device, in_thread_on_device
from .compile_options import FEW_CALLS, ONE_CALL
from .compile_options import preset_jit as _jit
from .config import MISSING, Ctx, read_toml, resolve_config
from .params import canonical_name, check_value, read_values, resolve_name, to_model
from .pipeline import MARGIN_NAMES

__all__ = ["OptimizeConfig", "load_optimize_config", "parse_optimize_config", "optimize_gait", "best_run",
           "run_cycle_minima", "OBJECTIVES", "MARGINS", "GRADIENTS", "fd_stencil", "central_difference"]

OBJECTIVES = ("max_speed", "max_margin", "weighted")
MARGINS = ("ssm", "ssm_fluid", "nesm", "force_angle", "nesm_fluid")
OPTIMIZERS = ("adam", "adamw", "sgd")
SCHEDULES = ("constant", "cosine", "exponential")
POLISH_STARTS = 8  # feasible starts refined on the hard metrics after the gradient phase
# the smooth companions of the pipeline's metrics that the penalties use
_SMOOTH_METRICS = ("limit_violation_soft", "joint_speed_ratio_soft", "ik_residual_soft")
#: what every problem reads from the kernel besides its own margin: the objective's speed, the
#: hard verdict (static stability, ``ssm`` and ``ssm_fluid`` above 0, is every objective's floor)
#: and the reported joint speeds
_VERDICT_METRICS = ("speed", "reachable", "within_limits", "joint_speed_max", "joint_speed_ratio",
                    "ik_residual_max", "feasible", "ssm_min", "ssm_fluid_min")


@dataclasses.dataclass(frozen=True)
class OptimizeConfig:
    robot: str
    gaits: tuple
    motion: str
    objective: str
    margin: str
    margin_floor: float
    required_speed: float
    weights: tuple  # (speed, margin)
    speed_scale: float
    bounds: dict  # canonical -> (lo, hi) SI
    bound_names: dict  # canonical -> name as written
    fixed: dict
    starts: int
    steps: int
    optimizer: str
    learning_rate: float
    schedule: str
    penalty: float
    penalty_growth: float
    seed: int
    samples_per_phase: int
    dtype: str
    temperature: float
    raw: dict
    file: str
    gradient: str = "central_difference"
    fd_step: float = 1e-3
    kernel: str = "auto"

    def canonical(self) -> dict:
        return json_safe(dataclasses.asdict(self) | {"raw": None})

    @property
    def program(self) -> str:
        """The sweep kernel the central-difference step runs (:func:`crabgait_jax.sweep.make_kernel`):
        ``"per_gait"``, the gait's schedule baked in, or ``"shared"``, the schedule as data (one
        program for every gait). ``kernel = "auto"`` takes the per-gait one for a single gait —
        its steps run 1.9-2.6 x faster (12-16 ms against 22-31 ms a call of 512 points, 3c at 8
        samples per phase) for ≈ 3 s more compiling, once — and the shared one for several, which
        then compile once instead of once each."""
        if self.kernel != "auto":
            return self.kernel
        return "per_gait" if len(self.gaits) == 1 else "shared"


def json_safe(x):
    import json

    return json.loads(json.dumps(x, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))


def load_optimize_config(path) -> OptimizeConfig:
    p = resolve_config(path, "optimize")
    return parse_optimize_config(read_toml(p), p.name)


_TOP = ("robot", "gait", "gaits", "motion", "objective", "margin", "margin_floor", "required_speed",
        "weights", "speed_scale", "bounds", "fixed", "starts", "steps", "optimizer", "seed",
        "samples_per_phase", "dtype", "temperature", "penalty", "penalty_growth", "gradient", "fd_step",
        "kernel")
GRADIENTS = ("central_difference", "forward")


def parse_optimize_config(raw: dict, file: str = "<optimize>") -> OptimizeConfig:
    from .gaits import MOTIONS, get_schedule

    c = Ctx(file)
    c.table(raw, required=("bounds",), optional=_TOP)
    if ("gait" in raw) == ("gaits" in raw):
        c.sub("gaits").fail(MISSING, "give exactly one of gait = \"3c\" or gaits = [...]")
    gaits = [raw["gait"]] if "gait" in raw else raw["gaits"]
    if not isinstance(gaits, list) or not gaits:
        c.sub("gaits").fail(gaits, "expected a non-empty list of gait names")
    motion = c.sub("motion").string(raw.get("motion", "straight"), MOTIONS)
    for i, g in enumerate(gaits):
        gc = c.sub("gait") if "gait" in raw else c.sub("gaits").sub(i + 1)
        gc.string(g)
        try:
            get_schedule(g, motion)
        except Exception as e:  # noqa: BLE001 - re-raised as a field error
            gc.fail(g, str(e).split(": ", 1)[-1].split(" = ", 1)[-1])
    objective = c.sub("objective").string(raw.get("objective", "max_speed"), OBJECTIVES)
    margin = c.sub("margin").string(raw.get("margin", "ssm_fluid"), MARGINS)
    floor = c.sub("margin_floor").number(raw.get("margin_floor", 0.0))
    req = c.sub("required_speed").number(raw.get("required_speed", 0.0), nonneg=True)
    wraw = raw.get("weights", {"speed": 1.0, "margin": 1.0})
    wc = c.sub("weights")
    wc.table(wraw, optional=("speed", "margin"))
    weights = (wc.sub("speed").number(wraw.get("speed", 1.0), nonneg=True),
               wc.sub("margin").number(wraw.get("margin", 1.0), nonneg=True))
    speed_scale = c.sub("speed_scale").number(raw.get("speed_scale", 0.1), positive=True)
    bc = c.sub("bounds")
    braw = bc.table(raw["bounds"], optional=list(raw["bounds"]))
    if not braw:
        bc.fail(MISSING, "no parameter to tune: give at least one bounds entry")
    bounds, names = {}, {}
    for k, v in braw.items():
        canon, f = resolve_name(bc.sub(k), k, v, bounds, twice="bounded twice")
        lohi = bc.sub(k).vector(v, 2)
        if not lohi[0] < lohi[1]:
            bc.sub(k).fail(v, "bounds crossed or empty: expected [lower, upper] with lower < upper")
        check_value(bc.sub(k), canon, lohi[0] * f)
        check_value(bc.sub(k), canon, lohi[1] * f)
        bounds[canon] = (lohi[0] * f, lohi[1] * f)
        names[canon] = k
    fixed = read_values(c.sub("fixed"), raw.get("fixed", {}))
    for k, v in raw.get("fixed", {}).items():
        if canonical_name(k)[0] in bounds:
            c.sub("fixed").sub(k).fail(v, f"{canonical_name(k)[0]} is both fixed and tuned")
    starts = c.sub("starts").integer(raw.get("starts", 64), lo=1, hi=100000)
    steps = c.sub("steps").integer(raw.get("steps", 300), lo=1, hi=100000)
    oraw = raw.get("optimizer", {})
    oc = c.sub("optimizer")
    oc.table(oraw, optional=("name", "learning_rate", "schedule"))
    opt = oc.sub("name").string(oraw.get("name", "adam"), OPTIMIZERS)
    lr = oc.sub("learning_rate").number(oraw.get("learning_rate", 0.05), positive=True)
    sched = oc.sub("schedule").string(oraw.get("schedule", "cosine"), SCHEDULES)
    dtype = c.sub("dtype").string(raw.get("dtype", "float64"), ("float32", "float64"))
    gradient = c.sub("gradient").string(raw.get("gradient", "central_difference"), GRADIENTS)
    fd_step = c.sub("fd_step").number(raw.get("fd_step", 1e-3 if dtype == "float32" else 1e-5),
                                      positive=True)
    from .sweep import KERNELS

    kernel = c.sub("kernel").string(raw.get("kernel", "auto"), KERNELS)
    if fd_step > 0.1:
        c.sub("fd_step").fail(fd_step, "too large: the step is in the unbounded coordinate "
                                       "(sigmoid units); expected <= 0.1")
    return OptimizeConfig(
        robot=c.sub("robot").string(raw.get("robot", "cr200")), gaits=tuple(gaits), motion=motion,
        objective=objective, margin=margin, margin_floor=floor, required_speed=req, weights=weights,
        speed_scale=speed_scale, bounds=bounds, bound_names=names, fixed=fixed, starts=starts,
        steps=steps, optimizer=opt, learning_rate=lr, schedule=sched,
        penalty=c.sub("penalty").number(raw.get("penalty", 100.0), positive=True),
        penalty_growth=c.sub("penalty_growth").number(raw.get("penalty_growth", 100.0), lo=1.0),
        seed=c.sub("seed").integer(raw.get("seed", 0), lo=0),
        samples_per_phase=c.sub("samples_per_phase").integer(raw.get("samples_per_phase", 8), lo=1, hi=1024),
        dtype=dtype,
        temperature=c.sub("temperature").number(raw.get("temperature", 0.002), positive=True),
        raw=raw, file=file, gradient=gradient, fd_step=fd_step, kernel=kernel)


def _optimizer(cfg: OptimizeConfig):
    if cfg.schedule == "constant":
        lr = cfg.learning_rate
    elif cfg.schedule == "cosine":
        lr = optax.cosine_decay_schedule(cfg.learning_rate, cfg.steps, alpha=0.02)
    else:
        lr = optax.exponential_decay(cfg.learning_rate, cfg.steps, 0.02)
    if cfg.optimizer == "adam":
        return optax.adam(lr)
    if cfg.optimizer == "adamw":
        return optax.adamw(lr, weight_decay=0.0)
    if cfg.optimizer == "sgd":
        return optax.sgd(lr, momentum=0.9)
    raise ValueError(cfg.optimizer)


def bounded(z, lo, hi):
    """The smooth reparametrisation ``lo + (hi − lo) · sigmoid(z)``: never outside [lo, hi]."""
    return lo + (hi - lo) * jax.nn.sigmoid(z)


def unbounded(x, lo, hi):
    u = np.clip((np.asarray(x) - lo) / (hi - lo), 1e-6, 1 - 1e-6)
    return np.log(u) - np.log1p(-u)


class Problem:
    """The objective and constraints of one gait as pure functions of the unbounded ``z``."""

    def __init__(self, cfg: OptimizeConfig, robot, schedule):
        self.cfg, self.robot, self.schedule = cfg, robot, schedule
        self.names = tuple(cfg.bounds)
        self.lo = {k: v[0] for k, v in cfg.bounds.items()}
        self.hi = {k: v[1] for k, v in cfg.bounds.items()}
        self.dtype = np.dtype(cfg.dtype)
        self._kernel = self._prepare = None
        m = cfg.margin
        #: the metrics the problem reads (objective, penalties, verdict), and all the kernel
        #: computes: the other margins of the report come from the best start's run
        #: (:func:`optimize_gait`), which keeps them out of the program the optimiser compiles
        self.metric_names = _VERDICT_METRICS + tuple(dict.fromkeys(
            k for k in (f"{m}_min", f"{m}_soft") + _SMOOTH_METRICS if k not in _VERDICT_METRICS))

    def params(self, z: dict) -> dict:
        return {k: bounded(z[k], self.lo[k], self.hi[k]) for k in self.names}

    def flat_batch(self, z: dict) -> dict:
        """Every flat parameter in SI, ``{name: (n,)}``, at the points ``z`` (leaves ``(n,)``): the
        fixed values and defaults broadcast, the tuned ones from their bounds — what the sweep
        kernel takes."""
        from .params import PARAMS

        n = next(iter(z.values())).shape[0]
        flat = {**self.cfg.fixed, **self.params(z)}
        return {k: jnp.broadcast_to(jnp.asarray(flat.get(k, spec.default), self.dtype), (n,))
                for k, spec in PARAMS.items()}

    def kernel(self):
        """The compiled primal: the sweep's kernel (:func:`crabgait_jax.sweep.make_kernel`) of
        this gait, ``{name: (CALL_SETS,)}`` → every metric of :meth:`metrics` — the config's
        :attr:`OptimizeConfig.program`: the per-gait program (margins per support pattern) or
        the shared one (the schedule as data: margins on six feet with contact masks, one program
        for every gait) — every parameter an input (so other fixed values, bounds or tuned names
        reuse the compiled program; another margin is another program), kept traced and
        compiled between runs by the kernel store and the compilation cache; compiled with
        :data:`crabgait_jax.compile_options.FEW_CALLS` (a few hundred calls: LLVM ``-O1`` and
        XLA's loop emitters compile it in half the time at the same speed a call, measured).
        Robots without the closed-form IK take the per-gait program (``vmap(cycle_metrics)``)."""
        from .sweep import CALL_SETS, SweepConfig, make_kernel

        if self._kernel is None:
            c = self.cfg
            scfg = SweepConfig(c.robot, (self.schedule.gait,), c.motion, c.samples_per_phase, CALL_SETS,
                               {}, (), dtype=c.dtype, temperature=c.temperature,
                               kernel=c.program if self.robot.closed_form else "per_gait")
            self._kernel = make_kernel(self.robot, self.schedule, scfg, metrics=self.metric_names,
                                       compiler_options=FEW_CALLS)
        return self._kernel

    def metrics_batch(self, z: dict) -> dict:
        """The metrics of :meth:`metrics` at a batch of points (every leaf of ``z`` ``(n,)``) →
        ``{metric: (n,)}`` NumPy arrays, by :meth:`kernel` in calls of ``CALL_SETS`` points (the
        last padded with its last point). The same values as :meth:`metrics` (tested)."""
        n = next(iter(z.values())).shape[0]
        return {k: np.asarray(v)[:n] for k, v in self.metrics_padded(z).items()}

    def metrics_padded(self, z: dict) -> dict:
        """:meth:`metrics_batch` before dropping the padding: ``{metric: (m,)}``, ``m`` the next
        multiple of ``CALL_SETS``."""
        from .sweep import CALL_SETS

        if self._prepare is None:  # z -> every parameter: one program (per size of whole calls)
            self._prepare = _jit(self.flat_batch, FEW_CALLS)
        z = pad_calls(z, CALL_SETS)  # NumPy here, unless z is whole calls (a step's stencil)
        # committed to one device whatever the caller passes (NumPy, or a step's outputs): jit
        # compiles a program per input placement
        flat = self._prepare(jax.device_put(z, default_device()))
        m = next(iter(flat.values())).shape[0]
        kern = self.kernel()
        if m == CALL_SETS:
            return kern(flat)
        parts = [kern({k: v[lo:lo + CALL_SETS] for k, v in flat.items()}) for lo in range(0, m, CALL_SETS)]
        return {k: jnp.concatenate([p[k] for p in parts]) for k in parts[0]}

    def metrics(self, z: dict) -> dict:
        """The per-set pipeline's :attr:`metric_names` at one point ``z`` (scalar leaves)."""
        from .pipeline import cycle_metrics

        flat = {**self.cfg.fixed, **self.params(z)}
        gp, cur = to_model(flat, self.dtype)
        # contact flags as data: under jacfwd the per-pattern program compiles ~1.6 x slower
        m = cycle_metrics(self.robot, self.schedule, gp, cur, self.cfg.samples_per_phase,
                          self.cfg.temperature, static_support=False)
        return {k: m[k] for k in self.metric_names}

    def terms(self, m: dict, soft: bool = True, xp=jnp) -> tuple:
        """(objective to minimise, constraint violations ``(n,)`` scaled to ~1 at 0.1 m / 10 %).
        ``xp``: the array module (``numpy`` for host arrays: no device program)."""
        cfg = self.cfg
        suf = "_soft" if soft else "_min"
        margin = m[f"{cfg.margin}{suf}"]
        speed = m["speed"]
        viol = [
            xp.maximum(m["joint_speed_ratio_soft" if soft else "joint_speed_ratio"] - 1.0, 0.0) / 0.1,
            (m["limit_violation_soft"] if soft else 0.0 * speed) / 0.05,
            (m["ik_residual_soft"] if soft else m["ik_residual_max"] * 0.0) / 0.01,
        ]
        if cfg.objective in ("max_speed", "weighted"):
            viol.append(xp.maximum(cfg.margin_floor - margin, 0.0) / 0.1)
        if cfg.objective in ("max_margin", "weighted"):
            viol.append(xp.maximum(cfg.required_speed - speed, 0.0) / (0.1 * cfg.speed_scale))
        if cfg.objective == "max_speed":
            obj = -speed / cfg.speed_scale
        elif cfg.objective == "max_margin":
            obj = -margin / 0.1
        else:
            obj = -(cfg.weights[0] * speed / cfg.speed_scale + cfg.weights[1] * margin / 0.1)
        return obj, xp.stack(viol)

    def loss(self, z: dict, mu) -> tuple:
        m = self.metrics(z)
        obj, viol = self.terms(m)
        return obj + mu * jnp.sum(viol**2), (obj, viol, m["speed"], m[f"{self.cfg.margin}_soft"])

    def hard_objective(self, m: dict) -> np.ndarray:
        """The objective of :meth:`terms` on the hard metrics, as NumPy, over a batch ``(n,)``
        (computed by NumPy on the host)."""
        return np.asarray(self.terms({k: np.asarray(v) for k, v in m.items()}, soft=False, xp=np)[0], float)

    def verdict(self, m: dict) -> dict:
        """Hard re-check of one start: feasibility under the non-smooth metrics."""
        cfg = self.cfg
        margin = float(m[f"{cfg.margin}_min"])
        ok = bool(m["reachable"]) and bool(m["within_limits"]) and float(m["joint_speed_ratio"]) <= 1.0
        slack = {"joint_speed": 1.0 - float(m["joint_speed_ratio"]),
                 "ik_residual_m": float(m["ik_residual_max"])}
        if cfg.objective in ("max_speed", "weighted"):
            slack["margin"] = margin - cfg.margin_floor
            ok = ok and margin >= cfg.margin_floor
        if cfg.objective in ("max_margin", "weighted"):
            slack["speed"] = float(m["speed"]) - cfg.required_speed
            ok = ok and float(m["speed"]) >= cfg.required_speed
        # the physical floor of every objective: statically stable under the current
        ok = ok and float(m["ssm_min"]) > 0 and float(m["ssm_fluid_min"]) > 0
        violation = sum(max(-v, 0.0) for v in slack.values() if v is not None) + \
            (0.0 if bool(m["reachable"]) else 1.0)
        return {"feasible": ok, "slack": slack, "violation": violation}


class _Steps(NamedTuple):
    """The compiled functions of one problem: ``step(z, state, mu) → (z, state, loss, (objective,
    sum of squared violations, speed, soft margin, non-finite gradient entries))`` over all starts, ``metrics(z)``
    (the hard re-check of the starts), ``evaluate`` / ``batch`` (metrics of any ``batch`` points:
    the polish) and ``params(z)``."""

    step: Callable
    metrics: Callable
    evaluate: Callable
    batch: int
    params: Callable


def pad_calls(z: dict, size: int) -> dict:
    """``z`` (every leaf ``(n,)``) padded to the next multiple of ``size`` points with copies of
    its last (:func:`crabgait_jax._batching.pad_index`): as it is when whole, else NumPy (host)
    arrays, or ``jnp`` ones when ``z``'s leaves are tracers."""
    n = next(iter(z.values())).shape[0]
    m = -(-n // size) * size
    if m == n:
        return z
    idx = pad_index(0, m, n)
    if any(isinstance(v, jax.core.Tracer) for v in z.values()):
        return {k: v[idx] for k, v in z.items()}
    return {k: np.asarray(v)[idx] for k, v in z.items()}


def fd_stencil(z: dict, names: tuple, h: float, dtype) -> dict:
    """The points of a central-difference gradient: ``z`` (every leaf ``(n,)``) followed by
    ``z ± h e_k`` for each coordinate ``k`` of ``names`` in order → leaves ``((1 + 2 d) n,)``."""
    return {n: jnp.concatenate([z[n]] + [z[n] + jnp.asarray(sg * h * (n == k), dtype)
                                         for k in names for sg in (1.0, -1.0)]) for n in names}


def central_difference(values, names: tuple, h: float) -> dict:
    """``{k: (f(z + h e_k) − f(z − h e_k)) / 2h}`` from ``values ((1 + 2 d), n)``, the function at
    the points of :func:`fd_stencil` (row 0 the centre)."""
    return {k: (values[1 + 2 * i] - values[2 + 2 * i]) / (2.0 * h) for i, k in enumerate(names)}


def _make_fd_step(prob, opt, starts: int) -> _Steps:
    """The gradient by central differences of the primal (``gradient = "central_difference"``):
    every step evaluates the starts and their ``± fd_step`` neighbours along each tuned coordinate
    as one batch of ``(1 + 2 d) · starts`` points through :meth:`Problem.kernel` — the sweep's
    compiled kernel, which also serves the hard re-check and the polish — so a problem compiles
    one pipeline program, kept between runs, instead of a forward-mode step and a re-check.
    Measured (3c, 64 starts × 100 steps, 8 samples per phase, float32, this 2-core CPU, empty
    cache): trace + compile 10.7-13.6 s against 26.9 s for the forward-mode step and its re-check,
    14-18 ms a step against 41 ms; gradients within a median 7e-5 (95th percentile 1.7 %) of
    reverse-mode AD with every sign the same."""
    from .sweep import CALL_SETS

    names, h = prob.names, prob.cfg.fd_step
    rows = 1 + 2 * len(names)
    dt = prob.dtype

    def update(z, state, mu, m):
        m = {k: v[:rows * starts] for k, v in m.items()}  # the stencil's points, padding dropped
        obj, viol = prob.terms(m)  # (rows · starts,), (n_viol, rows · starts)
        loss = (obj + mu * jnp.sum(viol**2, 0)).reshape(rows, starts)
        g = central_difference(loss, names, h)
        bad = sum((~jnp.isfinite(g[k])).astype(jnp.int32) for k in names)
        g = {k: jnp.where(jnp.isfinite(v), v, 0.0) for k, v in g.items()}
        upd, state = jax.vmap(opt.update)(g, state, z)
        aux = (obj[:starts], jnp.sum(viol[:, :starts].T ** 2, -1), m["speed"][:starts],
               m[f"{prob.cfg.margin}_soft"][:starts], bad)
        return optax.apply_updates(z, upd), state, loss[0], aux

    # the stencil's points padded to whole kernel calls in the same program
    stencil = _jit(lambda z: pad_calls(fd_stencil(z, names, h, dt), CALL_SETS), FEW_CALLS)
    update = _jit(update, FEW_CALLS)

    def step(z, state, mu):
        return update(z, state, mu, prob.metrics_padded(stencil(z)))

    return _Steps(step, prob.metrics_batch, prob.metrics_batch, CALL_SETS, _jit(prob.params, FEW_CALLS))


def _make_step(prob, opt, loss1):
    def step(z, state, mu):
        def one(zi, si):
            # forward mode: a handful of tuned parameters, and far quicker to compile than reverse
            g, (val, (obj, viol, speed, margin)) = jax.jacfwd(lambda zz: _with_value(loss1(zz, mu)),
                                                              has_aux=True)(zi)
            bad = sum(jnp.sum(~jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(g))
            g = jax.tree_util.tree_map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), g)
            upd, si = opt.update(g, si, zi)
            return optax.apply_updates(zi, upd), si, val, (obj, jnp.sum(viol**2), speed, margin, bad)

        return jax.vmap(one)(z, state)

    return (_jit(step, FEW_CALLS), _jit(jax.vmap(prob.metrics), FEW_CALLS), _jit(jax.vmap(prob.params), FEW_CALLS))


# The compiled functions of the last problems solved in this process (one per gait of a config):
# a bounded cache, since every problem is its own program and a long script (experiment 09: 24
# problems) would otherwise keep every executable alive — measured 5.5 GB of RSS before this bound.
_STEPS: "collections.OrderedDict" = collections.OrderedDict()
_STEPS_KEPT = 6


def optimize_gait(cfg: OptimizeConfig, gait: str, log=None) -> dict:
    """Run the multi-start optimisation of one gait. Returns the best start (its values, verdict
    and every margin's cycle minimum), the history, and ``run``: the best start's run
    (:func:`best_run`; ``crabgait optimize`` writes it as ``best_<gait>.npz``)."""
    from .gaits import get_schedule
    from .robot import load_robot

    log = log or (lambda s: None)
    robot = load_robot(cfg.robot).astype(cfg.dtype)
    prob = Problem(cfg, robot, get_schedule(gait, cfg.motion))
    rng = np.random.default_rng(cfg.seed)
    # committed to the device from the start, as every step's outputs are: jit compiles a program
    # per input placement, and uncommitted first inputs would compile the pipeline twice
    dev = default_device()
    # host values put on the device, and the optimiser's state by one small program: no eager
    # operation compiles a program of its own (each costs ≈ 0.05-0.3 s cold, a cache read warm)
    z0 = jax.device_put({k: np.asarray(rng.uniform(-2.0, 2.0, cfg.starts), cfg.dtype)
                         for k in prob.names}, dev)
    opt = _optimizer(cfg)
    state = jax.device_put(_jit(jax.vmap(opt.init), ONE_CALL)(z0), dev)
    n = cfg.steps

    def mu_at(step):
        return cfg.penalty * cfg.penalty_growth ** (step / max(n - 1, 1))

    loss1 = lambda z, mu: prob.loss(z, mu)  # noqa: E731
    # (the device too: the forward-mode step is compiled ahead of time for its inputs' device)
    key = (json.dumps(cfg.canonical(), sort_keys=True), gait, str(dev))
    t_start = time.perf_counter()
    # the best start's run (below) compiles programs that depend on the gait and shapes only:
    # a thread readies them at the bounds' mid-points while the optimiser compiles and steps
    cached = key in _STEPS  # the same problem earlier in this process: its compiled functions
    warm = None if cached else in_thread_on_device(
        best_run, cfg, gait, {**cfg.fixed, **{k: 0.5 * (lo + hi) for k, (lo, hi) in cfg.bounds.items()}},
        name="crabgait-best-run")
    mus = [jax.device_put(np.asarray(mu_at(s), cfg.dtype), dev) for s in range(n)]
    mu0 = mus[0]
    if cached:
        _STEPS.move_to_end(key)
        fns = _STEPS[key]
    elif cfg.gradient == "central_difference":
        fns = _make_fd_step(prob, opt, cfg.starts)
        jax.block_until_ready(fns.step(z0, state, mu0))  # compiles the one pipeline program
        _STEPS[key] = fns
    else:
        step, metrics_fn, params_fn = _make_step(prob, opt, loss1)
        # compile the gradient step and the hard re-check side by side: XLA compiles on one core
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(2) as ex:
            fs = ex.submit(lambda: step.lower(z0, state, mu0).compile())
            fm = ex.submit(lambda: metrics_fn.lower(z0).compile())
            step, metrics_fn = fs.result(), fm.result()
        fns = _Steps(step, metrics_fn, metrics_fn, cfg.starts, params_fn)
        _STEPS[key] = fns
    while len(_STEPS) > _STEPS_KEPT:
        _STEPS.popitem(last=False)
    step, metrics_fn, params_fn = fns.step, fns.metrics, fns.params
    t_compile = time.perf_counter() - t_start
    log(f"  {gait}: compiled in {t_compile:.1f} s")

    t0 = time.perf_counter()
    names = ("loss", "objective", "violation", "speed", "margin", "nonfinite_grad")
    rows = []  # each step's history on the device: the steps queue up without waiting for the host
    z = z0
    for s in range(n):
        z, state, val, aux = step(z, state, mus[s])
        rows.append((val, *aux))
        if s % max(n // 10, 1) == 0 or s == n - 1:
            log(f"  {gait} step {s + 1}/{n}: best objective {np.min(np.asarray(aux[0])):.4f}, "
                f"min violation {np.min(np.asarray(aux[1])):.2e}")
    rows = jax.device_get(rows)
    hist = {k: np.stack([r[i] for r in rows]).astype(np.float64) for i, k in enumerate(names)}
    t_steps = time.perf_counter() - t0
    n_bad = int(hist["nonfinite_grad"].sum())
    if n_bad:
        log(f"  {gait}: warning: {n_bad} non-finite gradient entries were replaced by 0")
    final_m = {k: np.array(v) for k, v in metrics_fn(z).items()}
    params = {k: np.asarray(v) for k, v in params_fn(z).items()}
    verdicts = [prob.verdict({k: v[i] for k, v in final_m.items()}) for i in range(cfg.starts)]
    hard_obj = prob.hard_objective(final_m)
    feas = np.array([v["feasible"] for v in verdicts])
    t0 = time.perf_counter()
    if feas.any():
        # polish: a pattern search on the hard metrics from the best few feasible starts pushes
        # each onto the active constraints that the smooth penalties approach from inside
        order = np.flatnonzero(feas)[np.argsort(hard_obj[feas])][:POLISH_STARTS]
        z = {k: np.array(v) for k, v in z.items()}
        polished, n_polish = _polish(prob, fns.evaluate, [{k: v[i] for k, v in z.items()} for i in order],
                                     hard_obj[order], fns.batch)
        for i, (zb, mb, ob, vb) in zip(order, polished):
            if mb is not None and ob < hard_obj[i]:
                for k in z:
                    z[k][i] = zb[k]
                for k in final_m:
                    final_m[k][i] = mb[k]
                hard_obj[i] = ob
                verdicts[i] = vb
        params = {k: np.asarray(v) for k, v in params_fn(jax.device_put(z, dev)).items()}
        best = int(np.flatnonzero(feas)[np.argmin(hard_obj[feas])])
    else:
        best = int(np.argmin([v["violation"] for v in verdicts]))
        n_polish = 0
    t_polish = time.perf_counter() - t0
    m = {k: v[best] for k, v in final_m.items()}
    full = {**cfg.fixed, **{k: float(params[k][best]) for k in prob.names}}
    if warm is not None:
        try:  # a warm-up that failed (it cannot differ from the call below) raises there
            warm.result()
        except Exception:
            pass
    t0 = time.perf_counter()
    run = best_run(cfg, gait, full)
    cycle = run_cycle_minima(run, prob.schedule.num_phases * cfg.samples_per_phase)
    t_run = time.perf_counter() - t0
    wall = time.perf_counter() - t_start
    return {
        "gait": gait, "feasible": bool(feas[best]), "feasible_starts": int(feas.sum()),
        "params": {cfg.bound_names[k]: _to_config_units(cfg.bound_names[k], float(params[k][best]))
                   for k in prob.names},
        "params_si": full,
        "speed": float(m["speed"]),
        # the kernel's where it computes them (the verdict's), else the best start's run's
        "margins_hard_min": {k: float(m[f"{k}_min"]) if f"{k}_min" in m else cycle[k] for k in MARGIN_NAMES},
        "joint_speed_max": float(m["joint_speed_max"]), "joint_speed_ratio": float(m["joint_speed_ratio"]),
        "reachable": bool(m["reachable"]),
        "slack": verdicts[best]["slack"], "objective_hard": float(hard_obj[best]),
        "steps": n, "starts": cfg.starts, "wall_s": wall, "compile_s": t_compile,
        "steps_s": t_steps, "polish_s": t_polish, "best_run_s": t_run,
        "best_start": best, "history": hist, "nonfinite_gradients": n_bad, "polish_steps": n_polish,
        "all_params": params, "all_feasible": feas, "all_objective_hard": hard_obj, "run": run,
    }


def best_run(cfg: OptimizeConfig, gait: str, params_si: dict):
    """The run file of one parameter set ``params_si`` (flat SI values, the fixed ones included):
    one cycle of ``gait`` from its steady-state footprint (:func:`crabgait_jax.run.simulate_run`
    in the config's precision) → :class:`crabgait_jax.run.RunResult`. Its first ``K = phases ·
    samples_per_phase`` samples are the kernel's cycle (:func:`run_cycle_minima`), then the
    final sample with every foot down."""
    from .robot import load_robot
    from .run import Segment, simulate_run

    gp, cur = _to_model(np.dtype(cfg.dtype).name)(dict(params_si))
    return simulate_run(load_robot(cfg.robot), [Segment("walk", gp, gait, cfg.motion, 1)],
                        cfg.samples_per_phase, cur)


@functools.lru_cache(maxsize=None)
def _to_model(dtype: str):
    """:func:`crabgait_jax.params.to_model` in ``dtype`` as one small program (eager, it compiles
    five)."""
    return _jit(lambda flat: to_model(flat, np.dtype(dtype)), ONE_CALL)


def run_cycle_minima(run, samples: int) -> dict:
    """``{margin: min over the run's first samples}`` for every name of
    :data:`crabgait_jax.pipeline.MARGIN_NAMES`, ``samples`` the cycle's: a :func:`best_run`'s
    cycle minima are the kernel's ``<margin>_min`` of the same set (tested: float64 to 1e-12)."""
    return {k: float(np.min(run[k][:samples])) for k in MARGIN_NAMES}


def _directions(d: int) -> np.ndarray:
    """Pattern-search moves in ``d`` unbounded coordinates: ± every axis and ± every pair of axes
    together (diagonals follow a curved active constraint that single-axis moves cannot)."""
    dirs = []
    for i in range(d):
        for sgn in (1.0, -1.0):
            e = np.zeros(d)
            e[i] = sgn
            dirs.append(e)
    for i in range(d):
        for j in range(i + 1, d):
            for si in (1.0, -1.0):
                for sj in (1.0, -1.0):
                    e = np.zeros(d)
                    e[i], e[j] = si, sj
                    dirs.append(e)
    return np.array(dirs)


def _polish(prob, metrics_fn, z_starts: list, objs, batch: int, iterations: int = 40):
    """Derivative-free refinement on the hard (verdict) metrics of several starts at once: each
    tries ``z + h · e`` for the moves of :func:`_directions` and as many seeded random unit
    directions, and keeps its best feasible
    improvement, halving ``h`` when there is none. Candidates of all starts are packed into
    batches of ``batch`` sets (the compiled multi-start size). Returns per start
    ``(z, metrics or None, objective, verdict or None)`` and the number of batches evaluated."""
    names = list(z_starts[0])
    d = len(names)
    rng = np.random.default_rng(0)
    fixed = _directions(d)
    st = [{"z": dict(z0), "obj": float(o), "h": 0.5, "m": None, "v": None} for z0, o in zip(z_starts, objs)]
    used = 0
    for _ in range(iterations):
        active = [s for s in st if s["h"] >= 1e-4]
        if not active:
            break
        # the fixed moves plus as many random unit directions (seeded): kinks of the hard
        # max/min metrics can need a move that no axis or pair of axes makes
        rand = rng.normal(size=(len(fixed), d))
        dirs = np.concatenate([fixed, rand / np.linalg.norm(rand, axis=1, keepdims=True)])
        cands = [(s, {k: s["z"][k] + s["h"] * e[n] for n, k in enumerate(names)}) for s in active for e in dirs]
        best = {id(s): None for s in active}
        for b0 in range(0, len(cands), batch):
            chunk = cands[b0:b0 + batch]
            pad = [chunk[0][1]] * (batch - len(chunk))
            zb = {k: np.stack([c[k] for _, c in chunk] + [c[k] for c in pad]) for k in names}
            mb = {k: np.asarray(v) for k, v in metrics_fn(zb).items()}
            ob = prob.hard_objective(mb)
            used += 1
            for i, (s, c) in enumerate(chunk):
                cur = best[id(s)]
                if ob[i] < s["obj"] - 1e-9 and (cur is None or ob[i] < cur[0]):
                    mi = {k: v[i] for k, v in mb.items()}
                    vi = prob.verdict(mi)
                    if vi["feasible"]:
                        best[id(s)] = (float(ob[i]), c, mi, vi)
        for s in active:
            b = best[id(s)]
            if b is None:
                s["h"] /= 2
            else:
                s["obj"], s["z"], s["m"], s["v"] = b
    return [(s["z"], s["m"], s["obj"], s["v"]) for s in st], used


def _with_value(out):
    val, aux = out
    return val, (val, aux)


def _to_config_units(name: str, value: float) -> float:
    return math.degrees(value) if name.endswith("_deg") else value
