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
import functools
import json
import math
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..compile.devices import default_device, in_thread_on_device
from ..compile.options import FEW_CALLS, ONE_CALL
from ..compile.options import preset_jit as _jit
from ..engine.params import to_model
from ..engine.pipeline import MARGIN_NAMES
from .config import OptimizeConfig
from .problem import Problem, central_difference, fd_stencil, pad_calls

POLISH_STARTS = 8  # feasible starts refined on the hard metrics after the gradient phase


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
    from ..engine.kernel import CALL_SETS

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


def _compiled_steps(cfg: OptimizeConfig, prob, opt, key, z0, state, mu0) -> _Steps:
    """The compiled step, re-check and polish functions of a problem: this process's, kept per
    problem and device (the last :data:`_STEPS_KEPT`), or compiled now for the inputs' device."""
    if key in _STEPS:
        _STEPS.move_to_end(key)
        return _STEPS[key]
    if cfg.gradient == "central_difference":
        fns = _make_fd_step(prob, opt, cfg.starts)
        jax.block_until_ready(fns.step(z0, state, mu0))  # compiles the one pipeline program
    else:
        step, metrics_fn, params_fn = _make_step(prob, opt, lambda z, mu: prob.loss(z, mu))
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
    return fns


def _run_steps(step, z, state, mus: list, gait: str, log):
    """The optimiser's steps from ``z``: the final points and each step's history (on the device
    until the end: the steps queue up without waiting for the host)."""
    names = ("loss", "objective", "violation", "speed", "margin", "nonfinite_grad")
    rows, n = [], len(mus)
    for s in range(n):
        z, state, val, aux = step(z, state, mus[s])
        rows.append((val, *aux))
        if s % max(n // 10, 1) == 0 or s == n - 1:
            log(f"  {gait} step {s + 1}/{n}: best objective {np.min(np.asarray(aux[0])):.4f}, "
                f"min violation {np.min(np.asarray(aux[1])):.2e}")
    rows = jax.device_get(rows)
    return z, {k: np.stack([r[i] for r in rows]).astype(np.float64) for i, k in enumerate(names)}


def _polish_feasible(prob, fns: _Steps, z, final_m: dict, hard_obj, verdicts: list, feas) -> int:
    """A pattern search on the hard metrics from the best few feasible starts, which pushes each
    onto the active constraints that the smooth penalties approach from inside; ``z`` (NumPy),
    ``final_m``, ``hard_obj`` and ``verdicts`` updated in place where it improved. Returns the
    polish's evaluations."""
    order = np.flatnonzero(feas)[np.argsort(hard_obj[feas])][:POLISH_STARTS]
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
    return n_polish


def _verdicts(prob, fns: _Steps, z, dev):
    """Every start re-checked on the hard metrics, the best feasible ones polished: ``(metrics,
    params, verdicts, hard objectives, feasible, the best start, polish evaluations)`` — the best
    start the feasible one of least hard objective, else the least-violating one."""
    final_m = {k: np.array(v) for k, v in fns.metrics(z).items()}
    params = {k: np.asarray(v) for k, v in fns.params(z).items()}
    verdicts = [prob.verdict({k: v[i] for k, v in final_m.items()}) for i in range(prob.cfg.starts)]
    hard_obj = prob.hard_objective(final_m)
    feas = np.array([v["feasible"] for v in verdicts])
    if not feas.any():
        return final_m, params, verdicts, hard_obj, feas, int(np.argmin([v["violation"] for v in verdicts])), 0
    z = {k: np.array(v) for k, v in z.items()}
    n_polish = _polish_feasible(prob, fns, z, final_m, hard_obj, verdicts, feas)
    params = {k: np.asarray(v) for k, v in fns.params(jax.device_put(z, dev)).items()}
    return final_m, params, verdicts, hard_obj, feas, int(np.flatnonzero(feas)[np.argmin(hard_obj[feas])]), n_polish


def optimize_gait(cfg: OptimizeConfig, gait: str, log=None) -> dict:
    """Run the multi-start optimisation of one gait. Returns the best start (its values, verdict
    and every margin's cycle minimum), the history, and ``run``: the best start's run
    (:func:`best_run`; ``crabgait optimize`` writes it as ``best_<gait>.npz``)."""
    from ..gait.gaits import get_schedule
    from ..model.robot import load_robot, require_verdict_fields

    log = log or (lambda s: None)
    robot = load_robot(cfg.robot).astype(cfg.dtype)
    require_verdict_fields(robot, cfg.verdict)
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

    # (the device too: the forward-mode step is compiled ahead of time for its inputs' device)
    key = (json.dumps(cfg.canonical(), sort_keys=True), gait, str(dev))
    t_start = time.perf_counter()
    # the best start's run (below) compiles programs that depend on the gait and shapes only:
    # a thread readies them at the bounds' mid-points while the optimiser compiles and steps
    warm = None if key in _STEPS else in_thread_on_device(
        best_run, cfg, gait, {**cfg.fixed, **{k: 0.5 * (lo + hi) for k, (lo, hi) in cfg.bounds.items()}},
        name="crabgait-best-run")
    mus = [jax.device_put(np.asarray(mu_at(s), cfg.dtype), dev) for s in range(n)]
    mu0 = mus[0]
    fns = _compiled_steps(cfg, prob, opt, key, z0, state, mu0)
    t_compile = time.perf_counter() - t_start
    log(f"  {gait}: compiled in {t_compile:.1f} s")

    t0 = time.perf_counter()
    z, hist = _run_steps(fns.step, z0, state, mus, gait, log)
    t_steps = time.perf_counter() - t0
    n_bad = int(hist["nonfinite_grad"].sum())
    if n_bad:
        log(f"  {gait}: warning: {n_bad} non-finite gradient entries were replaced by 0")
    t0 = time.perf_counter()
    final_m, params, verdicts, hard_obj, feas, best, n_polish = _verdicts(prob, fns, z, dev)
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
        # the contact verdict's ratios (verdict = "contact"; empty under "margins")
        "contact": {k: float(m[k]) for k in ("mu_required_max", "torque_ratio_max", "joint_lag_max") if k in m},
        "reachable": bool(m["reachable"]),
        "slack": verdicts[best]["slack"], "objective_hard": float(hard_obj[best]),
        "steps": n, "starts": cfg.starts, "wall_s": wall, "compile_s": t_compile,
        "steps_s": t_steps, "polish_s": t_polish, "best_run_s": t_run,
        "best_start": best, "history": hist, "nonfinite_gradients": n_bad, "polish_steps": n_polish,
        "all_params": params, "all_feasible": feas, "all_objective_hard": hard_obj, "run": run,
    }


def best_run(cfg: OptimizeConfig, gait: str, params_si: dict):
    """The run file of one parameter set ``params_si`` (flat SI values, the fixed ones included):
    one cycle of ``gait`` from its steady-state footprint (:func:`crabgait_jax.engine.run.simulate_run`
    in the config's precision) → :class:`crabgait_jax.engine.run.RunResult`. Its first ``K = phases ·
    samples_per_phase`` samples are the kernel's cycle (:func:`run_cycle_minima`), then the
    final sample with every foot down."""
    from ..model.robot import load_robot
    from ..engine.run import Segment, simulate_run

    from ..engine.params import terrain_of

    gp, cur = _to_model(np.dtype(cfg.dtype).name)(dict(params_si))
    ground = None
    if cfg.on_terrain:  # the slope direction relative to the walking direction, as the kernel's
        ground = terrain_of({k: np.asarray(v) for k, v in params_si.items()}, np.asarray(gp.stride),
                            dtype=np.dtype(cfg.dtype))
    return simulate_run(load_robot(cfg.robot), [Segment("walk", gp, gait, cfg.motion, 1)],
                        cfg.samples_per_phase, cur, terrain=ground, attitude=cfg.attitude)


@functools.lru_cache(maxsize=None)
def _to_model(dtype: str):
    """:func:`crabgait_jax.engine.params.to_model` in ``dtype`` as one small program (eager, it compiles
    five)."""
    return _jit(lambda flat: to_model(flat, np.dtype(dtype)), ONE_CALL)


def run_cycle_minima(run, samples: int) -> dict:
    """``{margin: min over the run's first samples}`` for every name of
    :data:`crabgait_jax.engine.pipeline.MARGIN_NAMES`, ``samples`` the cycle's: a :func:`best_run`'s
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
