"""One gait's optimisation problem: the tuned parameters in their bounds (a smooth
reparametrisation), the sweep's kernel as the primal, the penalised objective, and the
central-difference stencil of its gradient."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
from ..model.batching import pad_index
from ..compile.devices import default_device
from ..compile.options import FEW_CALLS
from ..compile.options import preset_jit as _jit
from ..engine.params import terrain_of, to_model
from ..model.servo import LAG_LIMIT

if TYPE_CHECKING:
    from .config import OptimizeConfig


# the smooth companions of the pipeline's metrics that the penalties use
_SMOOTH_METRICS = ("limit_violation_soft", "joint_speed_ratio_soft", "ik_residual_soft")


#: what every problem reads from the kernel besides its own margin: the objective's speed, the
#: hard verdict (static stability, ``ssm`` and ``ssm_fluid`` above 0, is every objective's floor)
#: and the reported joint speeds
_VERDICT_METRICS = ("speed", "reachable", "within_limits", "joint_speed_max", "joint_speed_ratio",
                    "ik_residual_max", "feasible", "ssm_min", "ssm_fluid_min")
#: and under the contact verdict (``verdict = "contact"``): the friction and torque ratios and the
#: joints' predicted tracking error (in place of the joint speed ratio), hard for the verdict and
#: smooth for the penalties
_CONTACT_METRICS = ("mu_required_max", "torque_ratio_max", "joint_lag_max", "mu_required_soft",
                    "torque_ratio_soft", "joint_lag_soft")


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
        contact = _CONTACT_METRICS if cfg.verdict == "contact" else ()
        self.metric_names = _VERDICT_METRICS + tuple(dict.fromkeys(
            k for k in (f"{m}_min", f"{m}_soft") + _SMOOTH_METRICS + contact if k not in _VERDICT_METRICS))
        self.friction = float(robot.friction)

    def params(self, z: dict) -> dict:
        return {k: bounded(z[k], self.lo[k], self.hi[k]) for k in self.names}

    def flat_batch(self, z: dict) -> dict:
        """Every flat parameter in SI, ``{name: (n,)}``, at the points ``z`` (leaves ``(n,)``): the
        fixed values and defaults broadcast, the tuned ones from their bounds — what the sweep
        kernel takes."""
        from ..engine.params import PARAMS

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
        :data:`crabgait_jax.compile.options.FEW_CALLS` (a few hundred calls: LLVM ``-O1`` and
        XLA's loop emitters compile it in half the time at the same speed a call, measured).
        Robots without the closed-form IK take the per-gait program (the numerical IK as the
        pipeline's IK stage)."""
        from ..engine.kernel import KernelSpec, make_kernel

        if self._kernel is None:
            c = self.cfg
            shared = c.program == "shared" and self.robot.closed_form
            spec = KernelSpec(c.samples_per_phase, c.temperature, c.dtype,
                              self.schedule.num_phases * c.samples_per_phase if shared else None, c.verdict,
                              "plane" if c.on_terrain else "flat", None, c.attitude)
            self._kernel = make_kernel(self.robot, self.schedule, spec, metrics=self.metric_names,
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
        from ..engine.kernel import CALL_SETS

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
        from ..engine.pipeline import cycle_metrics

        flat = {**self.cfg.fixed, **self.params(z)}
        gp, cur = to_model(flat, self.dtype)
        ground = terrain_of(flat, gp.stride, dtype=self.dtype) if self.cfg.on_terrain else None
        # contact flags as data: under jacfwd the per-pattern program compiles ~1.6 x slower
        m = cycle_metrics(self.robot, self.schedule, gp, cur, self.cfg.samples_per_phase,
                          self.cfg.temperature, static_support=False, verdict=self.cfg.verdict, terrain=ground,
                          attitude=self.cfg.attitude)
        return {k: m[k] for k in self.metric_names}

    def terms(self, m: dict, soft: bool = True, xp=jnp) -> tuple:
        """(objective to minimise, constraint violations ``(n,)`` scaled to ~1 at 0.1 m / 10 %).
        ``xp``: the array module (``numpy`` for host arrays: no device program)."""
        cfg = self.cfg
        suf = "_soft" if soft else "_min"
        suf2 = "_soft" if soft else "_max"
        margin = m[f"{cfg.margin}{suf}"]
        speed = m["speed"]
        if cfg.verdict == "contact":  # the joints' predicted tracking error within LAG_LIMIT
            speed_viol = xp.maximum(m["joint_lag_soft" if soft else "joint_lag_max"] - LAG_LIMIT, 0.0) / (0.1 * LAG_LIMIT)
        else:  # no planned joint speed beyond its limit
            speed_viol = xp.maximum(m["joint_speed_ratio_soft" if soft else "joint_speed_ratio"] - 1.0, 0.0) / 0.1
        viol = [
            speed_viol,
            (m["limit_violation_soft"] if soft else 0.0 * speed) / 0.05,
            (m["ik_residual_soft"] if soft else m["ik_residual_max"] * 0.0) / 0.01,
        ]
        if cfg.verdict == "contact":  # the feet hold (10 % of the friction) and the joints do
            viol.append(xp.maximum(m[f"mu_required{suf2}"] - self.friction, 0.0) / (0.1 * self.friction))
            viol.append(xp.maximum(m[f"torque_ratio{suf2}"] - 1.0, 0.0) / 0.1)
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
        ok = bool(m["reachable"]) and bool(m["within_limits"])
        if cfg.verdict == "contact":  # the joints' tracking error in place of the planned joint speeds
            slack = {"joint_lag_rad": LAG_LIMIT - float(m["joint_lag_max"])}
        else:
            slack = {"joint_speed": 1.0 - float(m["joint_speed_ratio"])}
        ok = ok and next(iter(slack.values())) >= 0
        slack["ik_residual_m"] = float(m["ik_residual_max"])
        if cfg.objective in ("max_speed", "weighted"):
            slack["margin"] = margin - cfg.margin_floor
            ok = ok and margin >= cfg.margin_floor
        if cfg.objective in ("max_margin", "weighted"):
            slack["speed"] = float(m["speed"]) - cfg.required_speed
            ok = ok and float(m["speed"]) >= cfg.required_speed
        # the physical floor of every objective: statically stable under the current
        ok = ok and float(m["ssm_min"]) > 0 and float(m["ssm_fluid_min"]) > 0
        if cfg.verdict == "contact":  # and the feet and joints hold
            slack["friction"] = self.friction - min(float(m["mu_required_max"]), 10.0)  # inf: it tips
            slack["torque"] = 1.0 - float(m["torque_ratio_max"])
            ok = ok and slack["friction"] >= 0 and slack["torque"] >= 0
        violation = sum(max(-v, 0.0) for v in slack.values() if v is not None) + \
            (0.0 if bool(m["reachable"]) else 1.0)
        return {"feasible": ok, "slack": slack, "violation": violation}


def pad_calls(z: dict, size: int) -> dict:
    """``z`` (every leaf ``(n,)``) padded to the next multiple of ``size`` points with copies of
    its last (:func:`crabgait_jax.model.batching.pad_index`): as it is when whole, else NumPy (host)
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
