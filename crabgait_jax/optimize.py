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
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .config import MISSING, Ctx, read_toml, resolve_config
from .params import canonical_name, check_value, read_values, resolve_name, to_model

__all__ = ["OptimizeConfig", "load_optimize_config", "parse_optimize_config", "optimize_gait",
           "OBJECTIVES", "MARGINS"]

OBJECTIVES = ("max_speed", "max_margin", "weighted")
MARGINS = ("ssm", "ssm_fluid", "nesm", "force_angle", "nesm_fluid")
OPTIMIZERS = ("adam", "adamw", "sgd")
SCHEDULES = ("constant", "cosine", "exponential")
POLISH_STARTS = 8  # feasible starts refined on the hard metrics after the gradient phase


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

    def canonical(self) -> dict:
        return json_safe(dataclasses.asdict(self) | {"raw": None})


def json_safe(x):
    import json

    return json.loads(json.dumps(x, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))


def load_optimize_config(path) -> OptimizeConfig:
    p = resolve_config(path, "optimize")
    return parse_optimize_config(read_toml(p), p.name)


_TOP = ("robot", "gait", "gaits", "motion", "objective", "margin", "margin_floor", "required_speed",
        "weights", "speed_scale", "bounds", "fixed", "starts", "steps", "optimizer", "seed",
        "samples_per_phase", "dtype", "temperature", "penalty", "penalty_growth")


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
    return OptimizeConfig(
        robot=c.sub("robot").string(raw.get("robot", "cr200")), gaits=tuple(gaits), motion=motion,
        objective=objective, margin=margin, margin_floor=floor, required_speed=req, weights=weights,
        speed_scale=speed_scale, bounds=bounds, bound_names=names, fixed=fixed, starts=starts,
        steps=steps, optimizer=opt, learning_rate=lr, schedule=sched,
        penalty=c.sub("penalty").number(raw.get("penalty", 100.0), positive=True),
        penalty_growth=c.sub("penalty_growth").number(raw.get("penalty_growth", 100.0), lo=1.0),
        seed=c.sub("seed").integer(raw.get("seed", 0), lo=0),
        samples_per_phase=c.sub("samples_per_phase").integer(raw.get("samples_per_phase", 8), lo=1, hi=1024),
        dtype=c.sub("dtype").string(raw.get("dtype", "float64"), ("float32", "float64")),
        temperature=c.sub("temperature").number(raw.get("temperature", 0.002), positive=True),
        raw=raw, file=file)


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

    def params(self, z: dict) -> dict:
        return {k: bounded(z[k], self.lo[k], self.hi[k]) for k in self.names}

    def metrics(self, z: dict) -> dict:
        from .pipeline import cycle_metrics

        flat = {**self.cfg.fixed, **self.params(z)}
        gp, cur = to_model(flat, self.dtype)
        # contact flags as data: under jacfwd the per-pattern program compiles ~1.6 x slower
        return cycle_metrics(self.robot, self.schedule, gp, cur, self.cfg.samples_per_phase,
                             self.cfg.temperature, static_support=False)

    def terms(self, m: dict, soft: bool = True) -> tuple:
        """(objective to minimise, constraint violations ``(n,)`` scaled to ~1 at 0.1 m / 10 %)."""
        cfg = self.cfg
        suf = "_soft" if soft else "_min"
        margin = m[f"{cfg.margin}{suf}"]
        speed = m["speed"]
        viol = [
            jnp.maximum(m["joint_speed_ratio_soft" if soft else "joint_speed_ratio"] - 1.0, 0.0) / 0.1,
            (m["limit_violation_soft"] if soft else 0.0 * speed) / 0.05,
            (m["ik_residual_soft"] if soft else m["ik_residual_max"] * 0.0) / 0.01,
        ]
        if cfg.objective in ("max_speed", "weighted"):
            viol.append(jnp.maximum(cfg.margin_floor - margin, 0.0) / 0.1)
        if cfg.objective in ("max_margin", "weighted"):
            viol.append(jnp.maximum(cfg.required_speed - speed, 0.0) / (0.1 * cfg.speed_scale))
        if cfg.objective == "max_speed":
            obj = -speed / cfg.speed_scale
        elif cfg.objective == "max_margin":
            obj = -margin / 0.1
        else:
            obj = -(cfg.weights[0] * speed / cfg.speed_scale + cfg.weights[1] * margin / 0.1)
        return obj, jnp.stack(viol)

    def loss(self, z: dict, mu) -> tuple:
        m = self.metrics(z)
        obj, viol = self.terms(m)
        return obj + mu * jnp.sum(viol**2), (obj, viol, m["speed"], m[f"{self.cfg.margin}_soft"])

    def hard_objective(self, m: dict) -> np.ndarray:
        """The objective of :meth:`terms` on the hard metrics, as NumPy, over a batch ``(n,)``."""
        return np.asarray(self.terms(m, soft=False)[0], float)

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


def _make_step(prob, opt, loss1):
    @jax.jit
    def step(z, state, mu):
        def one(zi, si):
            # forward mode: a handful of tuned parameters, and far quicker to compile than reverse
            g, (val, aux) = jax.jacfwd(lambda zz: _with_value(loss1(zz, mu)), has_aux=True)(zi)
            bad = sum(jnp.sum(~jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(g))
            g = jax.tree_util.tree_map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), g)
            upd, si = opt.update(g, si, zi)
            return optax.apply_updates(zi, upd), si, val, aux + (bad,)

        return jax.vmap(one)(z, state)

    return step, jax.jit(jax.vmap(prob.metrics)), jax.jit(jax.vmap(prob.params))


# The compiled functions of the last problems solved in this process (one per gait of a config):
# a bounded cache, since every problem is its own program and a long script (experiment 09: 24
# problems) would otherwise keep every executable alive — measured 5.5 GB of RSS before this bound.
_STEPS: "collections.OrderedDict" = collections.OrderedDict()
_STEPS_KEPT = 6


def optimize_gait(cfg: OptimizeConfig, gait: str, log=None) -> dict:
    """Run the multi-start optimisation of one gait. Returns the best start and the history."""
    from .gaits import get_schedule
    from .robot import load_robot

    log = log or (lambda s: None)
    robot = load_robot(cfg.robot).astype(cfg.dtype)
    prob = Problem(cfg, robot, get_schedule(gait, cfg.motion))
    rng = np.random.default_rng(cfg.seed)
    z0 = {k: jnp.asarray(rng.uniform(-2.0, 2.0, cfg.starts), cfg.dtype) for k in prob.names}
    opt = _optimizer(cfg)
    state = jax.vmap(opt.init)(z0)
    n = cfg.steps

    def mu_at(step):
        return cfg.penalty * cfg.penalty_growth ** (step / max(n - 1, 1))

    loss1 = lambda z, mu: prob.loss(z, mu)  # noqa: E731
    key = (json.dumps(cfg.canonical(), sort_keys=True), gait)
    t_start = time.perf_counter()
    mu0 = jnp.asarray(mu_at(0), cfg.dtype)
    if key in _STEPS:  # the same problem in this process: reuse the compiled functions
        _STEPS.move_to_end(key)
        step, metrics_fn, params_fn = _STEPS[key]
    else:
        step, metrics_fn, params_fn = _make_step(prob, opt, loss1)
        # compile the gradient step and the hard re-check side by side: XLA compiles on one core
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(2) as ex:
            fs = ex.submit(lambda: step.lower(z0, state, mu0).compile())
            fm = ex.submit(lambda: metrics_fn.lower(z0).compile())
            step, metrics_fn = fs.result(), fm.result()
        _STEPS[key] = (step, metrics_fn, params_fn)
        while len(_STEPS) > _STEPS_KEPT:
            _STEPS.popitem(last=False)
    t_compile = time.perf_counter() - t_start
    log(f"  {gait}: compiled in {t_compile:.1f} s")

    t0 = time.perf_counter()
    hist = {k: np.zeros((n, cfg.starts)) for k in ("loss", "objective", "violation", "speed", "margin",
                                                     "nonfinite_grad")}
    z = z0
    for s in range(n):
        z, state, val, (obj, viol, speed, margin, bad) = step(z, state, jnp.asarray(mu_at(s), cfg.dtype))
        hist["loss"][s] = np.asarray(val)
        hist["objective"][s] = np.asarray(obj)
        hist["violation"][s] = np.asarray(jnp.sum(viol**2, -1))
        hist["speed"][s] = np.asarray(speed)
        hist["margin"][s] = np.asarray(margin)
        hist["nonfinite_grad"][s] = np.asarray(bad)
        if s % max(n // 10, 1) == 0 or s == n - 1:
            log(f"  {gait} step {s + 1}/{n}: best objective {np.min(hist['objective'][s]):.4f}, "
                f"min violation {np.min(hist['violation'][s]):.2e}")
    t_steps = time.perf_counter() - t0
    n_bad = int(hist["nonfinite_grad"].sum())
    if n_bad:
        log(f"  {gait}: warning: {n_bad} non-finite gradient entries were replaced by 0")
    final_m = metrics_fn(z)
    final_m = {k: np.array(v) for k, v in final_m.items()}
    params = {k: np.asarray(v) for k, v in params_fn(z).items()}
    verdicts = [prob.verdict({k: v[i] for k, v in final_m.items()}) for i in range(cfg.starts)]
    hard_obj = prob.hard_objective(final_m)
    feas = np.array([v["feasible"] for v in verdicts])
    t0 = time.perf_counter()
    if feas.any():
        # polish: a pattern search on the hard metrics from the best few feasible starts pushes
        # each onto the active constraints that the smooth penalties approach from inside
        order = np.flatnonzero(feas)[np.argsort(hard_obj[feas])][:POLISH_STARTS]
        polished, n_polish = _polish(prob, metrics_fn, [{k: np.asarray(v[i]) for k, v in z.items()}
                                                        for i in order], hard_obj[order], cfg.starts)
        for i, (zb, mb, ob, vb) in zip(order, polished):
            if mb is not None and ob < hard_obj[i]:
                z = {k: jnp.asarray(z[k]).at[i].set(zb[k]) for k in z}
                for k in final_m:
                    final_m[k][i] = mb[k]
                hard_obj[i] = ob
                verdicts[i] = vb
        params = {k: np.asarray(v) for k, v in params_fn(z).items()}
        best = int(np.flatnonzero(feas)[np.argmin(hard_obj[feas])])
    else:
        best = int(np.argmin([v["violation"] for v in verdicts]))
        n_polish = 0
    t_polish = time.perf_counter() - t0
    wall = time.perf_counter() - t_start
    m = {k: v[best] for k, v in final_m.items()}
    full = {**cfg.fixed, **{k: float(params[k][best]) for k in prob.names}}
    return {
        "gait": gait, "feasible": bool(feas[best]), "feasible_starts": int(feas.sum()),
        "params": {cfg.bound_names[k]: _to_config_units(cfg.bound_names[k], float(params[k][best]))
                   for k in prob.names},
        "params_si": full,
        "speed": float(m["speed"]),
        "margins_hard_min": {k: float(m[f"{k}_min"]) for k in ("ssm", "ssm_fluid", "nesm", "force_angle",
                                                                "longitudinal", "nesm_fluid")},
        "joint_speed_max": float(m["joint_speed_max"]), "joint_speed_ratio": float(m["joint_speed_ratio"]),
        "reachable": bool(m["reachable"]),
        "slack": verdicts[best]["slack"], "objective_hard": float(hard_obj[best]),
        "steps": n, "starts": cfg.starts, "wall_s": wall, "compile_s": t_compile,
        "steps_s": t_steps, "polish_s": t_polish,
        "best_start": best, "history": hist, "nonfinite_gradients": n_bad, "polish_steps": n_polish,
        "all_params": params, "all_feasible": feas, "all_objective_hard": hard_obj,
    }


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
            zb = {k: jnp.asarray(np.stack([c[k] for _, c in chunk] + [c[k] for c in pad])) for k in names}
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
