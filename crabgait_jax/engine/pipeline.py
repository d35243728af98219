"""The evaluation pipeline of one parameter set: trajectory → IK → centre of mass → loads →
margins → cycle reductions. Pure functions of arrays; ``vmap`` them over parameter sets.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp

from ..model.batching import per_leg
from ..model.fastmath import sin_cos
from ..compile import policy
from ..compile.policy import keep
from ..gait.gaits import Schedule
from ..model.ik import closed_form_soa, ik_verdict, within_joint_limits
from ..model.kinematics import joint_thetas, leg_chain_jacobian_soa
from ..model.loads import Current, body_frame, loads_soa, net_load
from ..stability.contact import (contact_ratios_soa, friction_from_wrench, friction_torque_from_wrench,
                                 sliding_friction_soa, stiffness_forces_soa)
from ..stability.margins import (SOFT_MIN_TEMPERATURE, all_margins, all_margins_masked_soa, all_margins_soa, hard_min,
                      soft_min)
from ..model.robot import Robot
from ..model.servo import LAG_LIMIT, cycle_lag_max
from ..model.spatial import wrap_angle
from ..model.terrain import ATTITUDES, at_sets, ground_frame, support_gradient, surface, unit_normal
from ..gait.trajectory import (GaitParams, ScheduleTables, cycle_kinematics_soa, cycle_tables, mean_speed,
                               padded_periodic_rate, periodic_rate, schedule_tables, solve_trajectory_ik)

__all__ = ["sample_margins", "cycle_metrics", "cycle_metrics_batch", "feasible", "verdict_checks", "METRIC_NAMES",
           "MARGIN_NAMES", "ground_normals"]

MARGIN_NAMES = ("ssm", "ssm_fluid", "nesm", "force_angle", "longitudinal", "nesm_fluid")
METRIC_NAMES = (
    "speed", "ssm_min", "ssm_fluid_min", "nesm_min", "force_angle_min", "longitudinal_min",
    "ssm_soft", "ssm_fluid_soft", "nesm_soft", "force_angle_soft", "reachable",
    "within_limits", "joint_speed_max", "joint_speed_ratio", "ik_residual_max", "feasible",
    "nesm_fluid_min", "nesm_fluid_soft", "mu_required_max", "torque_ratio_max", "joint_lag_max",
)
# what ``feasible`` judges: "contact" the margins, the friction the feet need (the
# stiffness-weighted distribution against ``[contact].friction``), the joint torques against
# ``[servo].torque_limits`` and the joints' tracking error against 5°; "margins" the paper's
# margins and joint speed limits (for comparison)
VERDICTS = ("contact", "margins")


def sample_margins(robot: Robot, q, body_pose, feet_ground, contact, cur: Current, direction,
                   friction: bool = False, terrain=None, body_velocity=None):
    """Per-sample margins for ``q (..., 6, 4)``, ``body_pose (..., 6)``, ``feet_ground (..., 6, 3)``,
    ``contact (..., 6)`` (a NumPy ``(K, 6)`` schedule takes the static fast path), motion
    ``direction (..., 2)`` in G. Returns a dict of ``(...)`` arrays
    (``ssm``, ``ssm_fluid``, ``nesm``, ``force_angle``, ``longitudinal``, ``nesm_fluid``) and
    ``com_ground (..., 3)``; with ``friction``, also ``mu_required (...)`` and ``torque_ratio
    (...)`` — the friction the standing feet need and the largest |τ| / τ_max under the
    stiffness-weighted contact forces, as the sweep kernel judges them — ``mu_stiffness (...)``,
    the friction the stiffness forces' own tangential split needs, and ``mu_optimal (...)``, the
    least friction any balancing distribution needs
    (:func:`crabgait_jax.margins.required_friction`; ``inf`` for all where it tips).
    ``terrain`` (a :class:`crabgait_jax.model.terrain.Terrain` of scalars; ``None``: the level
    floor z = 0): the feet in contact on the ground under them, the friction cones about each
    foot's ground normal. ``body_velocity (..., 2)``: the body's horizontal velocity in G (as
    the kernel takes it along its cycle: :func:`crabgait_jax.trajectory.cycle_kinematics_soa`);
    the contact verdict's loads then take the drag on the water's velocity relative to the body
    (:func:`crabgait_jax.loads.net_load`), the margins' the robot at rest in the current; ``None``:
    both at rest.
    """
    loads = net_load(robot, q, body_pose, cur)
    legs = lambda x: jnp.moveaxis(x, -1, 0)  # noqa: E731  (..., 6) -> (6, ...)
    feet_g = _standing_on_ground(feet_ground, contact, terrain)
    out = dict(com_ground=loads.com, **all_margins(feet_g, contact, loads.com, loads, direction))
    if not friction:
        return out
    if body_velocity is not None:
        loads = net_load(robot, q, body_pose, cur, body_velocity)
    fg = [legs(feet_g[..., i]) for i in range(3)]
    ground = None if terrain is None else ground_normals(terrain, fg[0], fg[1])
    if ground is None:  # the feet in contact on z = 0: the level path
        out["mu_optimal"] = friction_from_wrench(feet_g, contact, loads.force, loads.moment, level=True)
    elif ground[1] is None:  # on a plane through G's origin: the level path in its frame
        t1, t2 = ground_frame(ground[0])
        frame = lambda v, lead: jnp.stack([sum(b[i][lead] * v[..., i] for i in range(3))  # noqa: E731
                                           for b in (t1, t2, ground[0])], -1)
        out["mu_optimal"] = friction_from_wrench(frame(feet_g, (Ellipsis, None)), contact, frame(loads.force, ...),
                                                 frame(loads.moment, ...), level=True)
    else:  # each foot's own normal
        out["mu_optimal"] = friction_from_wrench(feet_g, contact, loads.force, loads.moment,
                                                 normals=_per_foot(ground[1]))
    origins, J = _leg_jacobians(robot, q)
    R, p = body_frame(body_pose)
    last = lambda v: [v[..., i] for i in range(3)]  # noqa: E731
    out.update(_contact_ratios(robot, origins[4], J, legs(jnp.asarray(contact)),
                               [last(R[..., i, :]) for i in range(3)], last(p), last(loads.force),
                               last(loads.moment), fg, ground))
    return out


def sample_friction_torque(robot: Robot, q, body_pose, feet_ground, contact, cur: Current, terrain=None,
                           body_velocity=None):
    """Whether some distribution of contact forces balancing the loads holds every standing foot
    within ``[contact].friction`` and every joint within ``[servo].torque_limits`` together
    (:func:`crabgait_jax.margins.friction_torque_feasible`; the torques the contact forces'
    share): ``(...)`` bool, for samples as :func:`sample_margins` takes them (the loads of its
    contact verdict). What a force-controlled robot could reach where the stiffness forces fail."""
    loads = net_load(robot, q, body_pose, cur, body_velocity)
    feet_g = _standing_on_ground(feet_ground, contact, terrain)
    normals = None
    if terrain is not None:
        fx, fy = (jnp.moveaxis(feet_g[..., i], -1, 0) for i in range(2))
        n_support, n_feet = ground_normals(terrain, fx, fy)
        normals = _per_foot(n_feet if n_feet is not None else [jnp.broadcast_to(c, fx.shape) for c in n_support])
    _, J = _leg_jacobians(robot, q)
    jac = jnp.stack([jnp.stack([jnp.moveaxis(J[a][k], 0, -1) for k in range(4)], -1) for a in range(3)], -2)
    R, _ = body_frame(body_pose)
    return friction_torque_from_wrench(feet_g, contact, loads.force, loads.moment, jac, robot.torque_limits,
                                       robot.friction, normals, R) >= 0.0


def _standing_on_ground(feet_ground, contact, terrain):
    """The feet ``(..., 6, 3)`` with those in ``contact`` on the ground under them (z = 0 without
    ``terrain``)."""
    if terrain is None:
        return jnp.where(contact[..., None], feet_ground.at[..., 2].set(0.0), feet_ground)
    h = surface(terrain, feet_ground[..., 0], feet_ground[..., 1])[0]
    return jnp.where(contact[..., None], feet_ground.at[..., 2].set(h), feet_ground)


def _per_foot(v):
    """``[x, y, z]`` of ``(6, *batch)`` → ``(*batch, 6, 3)``."""
    return jnp.stack([jnp.moveaxis(c, 0, -1) for c in v], -1)


def _leg_jacobians(robot: Robot, q):
    """The leg chain at joint angles ``q (..., 6, 4)``: the joints' origins (``origins[4]`` the
    feet, in B) and the Jacobians ``J[a][k]`` (d foot_a / d q_k, in B), each ``(6, ...)``."""
    q_legs = jnp.moveaxis(jnp.asarray(q), (-2, -1), (0, 1))  # (6, 4, ...)
    off = joint_thetas(robot, jnp.zeros((6, 4), q_legs.dtype))
    theta = q_legs + off.reshape(off.shape + (1,) * (q_legs.ndim - 2))
    origins, _, J = leg_chain_jacobian_soa(robot, [theta[:, k] for k in range(4)])
    return origins, J


def ground_normals(terrain, fx, fy):
    """The ground normals in G under feet ``fx, fy (6, *batch)`` (``terrain``'s slope and
    direction broadcasting against them): the normal of the plane the feet stand on
    (:func:`crabgait_jax.model.terrain.support_gradient`), ``[x, y, z]`` of ``(*batch)``, and
    each foot's own, ``[x, y, z]`` of ``(6, *batch)`` — ``None`` on a plane, where they are the
    plane's."""
    n_support = unit_normal(*support_gradient(terrain, fx, fy, axis=0))
    if not terrain.has_map:
        return n_support, None
    _, gx, gy = surface(terrain, fx, fy)
    return n_support, unit_normal(gx, gy)


def motion_direction(params: GaitParams, body_yaw):
    """Direction of motion in G ``(..., 2)``: the stride, or the heading when the stride is zero."""
    s, c = sin_cos(body_yaw)
    sx, sy = params.stride[..., 0], params.stride[..., 1]
    d = jnp.stack([c * sx - s * sy, s * sx + c * sy], -1)
    n = jnp.sqrt(jnp.sum(d * d, -1, keepdims=True))
    head = jnp.stack([c, s], -1)
    return jnp.where(n > 1e-9, d / jnp.maximum(n, 1e-9), head)


@partial(jax.jit, static_argnames=("schedule", "samples_per_phase", "temperature", "ik", "static_support",
                                   "verdict", "attitude"))
def cycle_metrics(robot: Robot, schedule: Schedule, params: GaitParams, cur: Current,
                  samples_per_phase: int = 16, temperature: float = SOFT_MIN_TEMPERATURE,
                  ik: str = "auto", static_support: bool = True, verdict: str = "contact", terrain=None,
                  attitude: str = "level") -> dict:
    """Scalar verdicts of one steady-state cycle (one parameter set; ``vmap`` for batches, or
    :func:`cycle_metrics_batch`): :func:`cycle_metrics_batch` on a batch of one.

    ``*_min`` hard cycle minima, ``*_soft`` soft minima (temperature ``temperature``),
    ``reachable`` IK reachable at every sample, ``within_limits``, ``joint_speed_max`` rad/s,
    ``joint_speed_ratio`` max |q̇| / limit, ``joint_lag_max`` rad the largest predicted joint
    tracking error over two cycles — the servo targets' lag behind the plan (they move no faster
    than ``qd_max``: :func:`crabgait_jax.model.servo.cycle_lag_max`) and the servos' own lag
    ``robot.servo_lag_time · |q̇|`` — ``mu_required_max`` the largest friction coefficient
    the standing feet need and ``torque_ratio_max`` the largest |τ| / τ_max of the 24 joints,
    both under the stiffness-weighted contact forces
    (:func:`crabgait_jax.margins.stiffness_forces_soa`; ``inf`` friction where they cannot
    balance the load), ``feasible`` = reachable ∧ within the joint limits ∧ ``ssm_min > 0`` ∧
    ``ssm_fluid_min > 0`` ∧, with ``verdict="contact"`` (the default), the actuators as the
    replay has them — ``joint_lag_max ≤ LAG_LIMIT`` (5°), ``mu_required_max ≤ robot.friction``,
    ``torque_ratio_max ≤ 1`` — or, with ``"margins"`` (the paper's), ``joint_speed_ratio ≤ 1``.

    ``ik``: ``"auto"`` (the closed form where the robot admits it), ``"closed_form"`` or
    ``"numerical"`` (see :func:`crabgait_jax.ik.solve_ik`). ``static_support``: evaluate the
    margins per support pattern of the schedule (fewer operations, larger program) or with the
    contact flags as data (:class:`ScheduleTables`: the same values; a smaller program, which
    compiles faster under forward-mode differentiation). ``terrain`` (a
    :class:`crabgait_jax.model.terrain.Terrain` of scalars, its direction in G; ``None``: the level
    floor) and ``attitude``: as :func:`cycle_metrics_batch` takes them.
    """
    one = lambda t: jax.tree.map(lambda v: jnp.asarray(v)[None], t)  # noqa: E731
    tabs = schedule if static_support else schedule_tables(schedule, samples_per_phase,
                                                           dtype=params.period.dtype)
    if terrain is not None:
        terrain = at_sets(terrain, (1,))
    out = cycle_metrics_batch(robot, tabs, one(params), one(cur), samples_per_phase, temperature, ik, verdict,
                              terrain, attitude)
    return {k: v[0] for k, v in out.items()}


def _logsumexp(xs, axes):
    """``log Σ exp`` over ``axes`` of every array in ``xs`` together (``jax.nn.logsumexp`` of
    their concatenation, without concatenating)."""
    hi = jax.lax.stop_gradient(jnp.max(jnp.stack([jnp.max(x, axes) for x in xs]), 0))
    hi = jnp.where(jnp.isfinite(hi), hi, 0.0)
    e = [jnp.sum(jnp.exp(x - jnp.expand_dims(hi, axes)), axes) for x in xs]
    return hi + jnp.log(sum(e[1:], e[0]))


def soft_max_excess(x, temperature, axes=None, mask=None):
    """Smooth maximum of non-negative excesses: ``τ (log Σ exp(x/τ) − log n)`` over the ``n``
    values of ``x`` — an array (over all its axes), or a list of arrays reduced together over
    ``axes`` — which is 0 when nothing is exceeded and within ``τ log n`` below the hard maximum
    otherwise. ``mask`` (broadcasting against every array): only its True entries count."""
    xs = list(x) if isinstance(x, (list, tuple)) else [x]
    axes = tuple(range(xs[0].ndim)) if axes is None else tuple(axes)
    if mask is None:
        n = sum(math.prod(v.shape[a] for a in axes) for v in xs)
        return temperature * (_logsumexp([v / temperature for v in xs], axes) - jnp.log(n))
    n = sum(jnp.sum(jnp.broadcast_to(mask, v.shape), axes) for v in xs)
    xs = [jnp.where(mask, v / temperature, -jnp.inf) for v in xs]
    return temperature * (_logsumexp(xs, axes) - jnp.log(n.astype(xs[0].dtype)))


def verdict_checks(m: dict, verdict: str, friction, xp=jnp) -> dict:
    """What ``feasible`` requires of cycle metrics ``m`` (arrays of any shape; ``xp`` their array
    module), check by check: ``reachable``, ``within_limits``, ``ssm`` and ``ssm_fluid`` (their
    cycle minima above 0), and under ``verdict="contact"`` the actuators as the replay has them
    — ``joint_lag`` (the joints' predicted tracking error within ``LAG_LIMIT``), ``friction``
    (``mu_required_max ≤ friction``), ``torque`` (``torque_ratio_max ≤ 1``) — or under
    ``"margins"`` the paper's ``joint_speed`` (``joint_speed_ratio ≤ 1``)."""
    out = {"reachable": xp.asarray(m["reachable"], bool), "within_limits": xp.asarray(m["within_limits"], bool),
           "ssm": m["ssm_min"] > 0, "ssm_fluid": m["ssm_fluid_min"] > 0}
    if verdict == "contact":
        out.update(joint_lag=m["joint_lag_max"] <= LAG_LIMIT, friction=m["mu_required_max"] <= friction,
                   torque=m["torque_ratio_max"] <= 1.0)
    else:
        out["joint_speed"] = m["joint_speed_ratio"] <= 1.0
    return out


def feasible(m: dict, verdict: str, friction, xp=jnp):
    """``feasible`` of cycle metrics ``m``: every check of :func:`verdict_checks`."""
    checks = list(verdict_checks(m, verdict, friction, xp).values())
    ok = checks[0]
    for c in checks[1:]:
        ok = ok & c
    return ok


def _cycle_verdicts_soa(robot: Robot, schedule, params: GaitParams, m: dict, q, reachable,
                        residual, samples_per_phase: int, temperature: float, verdict: str) -> dict:
    """Cycle reductions of a batch of ``B`` parameter sets, legs first and the samples minor:
    margins and contact ratios ``m`` of ``(B, K)``, ``q`` 4 joint arrays ``(6, B, K)``, ``reachable`` and ``residual
    (6, B, K)`` → the metrics of :func:`cycle_metrics`, ``(B,)`` each.

    ``schedule`` a :class:`ScheduleTables` (a cycle padded with copies of its samples): the hard
    reductions are those of the cycle as they are (copies change no minimum, maximum or "all"),
    the joint speeds wrap at the cycle's own end, and the soft companions — sums over samples,
    which copies would change — count the cycle's own samples only (``valid``)."""
    col = lambda c: per_leg(c, q[0])  # noqa: E731  per-leg constants (6,) -> (6, 1, 1)
    red = (0, 2)  # legs and samples
    dt = (params.period / samples_per_phase)[None, :, None]
    padded = isinstance(schedule, ScheduleTables)
    if padded:
        qd = [padded_periodic_rate(qk, dt, schedule) for qk in q]
    else:
        qd = [periodic_rate(qk, dt, -1) for qk in q]  # joint speeds, as joint_speeds_periodic
    rate = [jnp.abs(v) / col(robot.qd_max[:, k]) for k, v in enumerate(qd)]
    ratio = jnp.max(jnp.stack([jnp.max(r, red) for r in rate]), 0)
    within = jnp.all(within_joint_limits(robot, q, legs_first=True), red)
    reachable = jnp.all(reachable, red)
    out = dict(
        speed=mean_speed(schedule, params),
        ssm_min=hard_min(m["ssm"]), ssm_fluid_min=hard_min(m["ssm_fluid"]),
        nesm_min=hard_min(m["nesm"]), force_angle_min=hard_min(m["force_angle"]),
        longitudinal_min=hard_min(m["longitudinal"]),
        nesm_fluid_min=hard_min(m["nesm_fluid"]),
        reachable=reachable, within_limits=within,
        joint_speed_max=jnp.max(jnp.stack([jnp.max(jnp.abs(v), red) for v in qd]), 0),
        joint_speed_ratio=ratio, ik_residual_max=jnp.max(residual, red),
    )
    out["mu_required_max"] = jnp.max(m["mu_required"], -1)
    out["torque_ratio_max"] = jnp.max(m["torque_ratio"], -1)
    # the joints' predicted tracking error: the servo targets' lag behind the plan (rate-limited to
    # qd_max) and the servos' own lag at the speed they move, joints x legs -> (4, 6, B)
    if padded:
        ks = jnp.arange(q[0].shape[-1])
        nxt = jnp.where(ks == schedule.last, 0, ks + 1)
        ahead = lambda x: jnp.take(x, nxt, axis=-1)  # noqa: E731  the next sample of the cycle
    else:
        ahead = lambda x: jnp.roll(x, -1, -1)  # noqa: E731
    steps = jnp.moveaxis(wrap_angle(jnp.stack([ahead(qk) - qk for qk in q])), -1, 0)  # (K, 4, 6, B)
    trail = [ahead(jnp.minimum(jnp.abs(v), col(robot.qd_max[:, k])) * robot.servo_lag_time[k])
             for k, v in enumerate(qd)]
    step_max = jnp.transpose(robot.qd_max)[:, :, None] * (params.period / samples_per_phase)[None, None, :]
    lag = cycle_lag_max(steps, step_max, schedule.valid if padded else None,
                        offset=jnp.moveaxis(jnp.stack(trail), -1, 0))
    out["joint_lag_max"] = jnp.max(lag, (0, 1))
    out["joint_lag_soft"] = 0.002 * _logsumexp([lag / 0.002], (0, 1))
    out["feasible"] = feasible(out, verdict, robot.friction)
    valid = schedule.valid if padded else None  # the cycle's own samples (None: all of them)

    def own(x, fill):  # x on the cycle's own samples, ``fill`` (dropped by the sums) on the padding
        return x if valid is None else jnp.where(valid, x, fill)

    for name in ("ssm", "ssm_fluid", "nesm", "nesm_fluid", "force_angle"):
        out[f"{name}_soft"] = soft_min(own(m[name], jnp.inf), temperature)
    # smooth companions for gradient-based tuning (soft maxima over the cycle)
    over = [jnp.maximum(qk - col(robot.q_max[:, k]), 0.0) + jnp.maximum(col(robot.q_min[:, k]) - qk, 0.0)
            for k, qk in enumerate(q)]
    out["limit_violation_soft"] = soft_max_excess(over, 0.01, red, valid)
    out["joint_speed_ratio_soft"] = 0.005 * _logsumexp([own(r / 0.005, -jnp.inf) for r in rate], red)
    out["ik_residual_soft"] = soft_max_excess([jnp.maximum(residual - 1e-4, 0.0)], 0.01, red, valid)
    # smooth maxima of the contact ratios (the friction capped at 10: where the feet cannot
    # balance the load it is inf, and the margins' penalties say so)
    for name in ("mu_required", "torque_ratio"):
        x = jnp.minimum(m[name], 10.0)
        out[f"{name}_soft"] = 0.01 * _logsumexp([own(x / 0.01, -jnp.inf)], (1,))
    return out


def cycle_metrics_batch(robot: Robot, schedule: Schedule, params: GaitParams, cur: Current,
                        samples_per_phase: int = 16,
                        temperature: float = SOFT_MIN_TEMPERATURE, ik: str = "auto",
                        verdict: str = "contact", terrain=None, attitude: str = "level") -> dict:
    """:func:`cycle_metrics` of a batch of parameter sets (every leaf of ``params`` and ``cur``
    with one leading batch axis ``B``) → a dict of ``(B,)`` arrays: the same metrics, computed
    batch-minor (what the sweep kernel runs).

    Every stage runs in structure-of-arrays form, legs and coordinates first and the samples as
    the minor axis, so XLA CPU emits it as wide element-wise loops without transposes: the cosine
    trajectories (:func:`crabgait_jax.trajectory.cycle_kinematics_soa`, ``(6, B, K)`` per
    coordinate), the IK (``ik``: the closed form of :func:`crabgait_jax.ik.closed_form_soa`, or
    the numerical solver warm-started along each cycle), the leg chain (evaluated once for the IK
    residual check and the loads) and the loads on ``(6, B·K)`` rows, the margins per support
    pattern on ``(..., B, K)`` arrays (:func:`crabgait_jax.margins.all_margins_soa`; for
    :class:`ScheduleTables`, with the contact flags as data) and the cycle reductions over the
    leg and sample axes (:func:`_cycle_verdicts_soa`). In float32 the sines, cosines, ``atan2``
    and ``arccos`` are :mod:`crabgait_jax.model.fastmath`'s vectorisable forms. Traced with the
    fusion policy's barriers on (:mod:`crabgait_jax.compile.policy`: the values each stage shares
    are kept in memory, not recomputed per consumer), inside whatever else the caller's policy
    sets (the IK search's loop form: :func:`crabgait_jax.engine.kernel.make_kernel`).

    ``terrain``: the ground (a :class:`crabgait_jax.model.terrain.Terrain` with slope and
    direction ``(B,)``, the direction in G; ``None``: the level floor z = 0, today's program) —
    the feet stand on it, the body height and the swing lift are measured from it
    (:func:`crabgait_jax.trajectory.cycle_kinematics_soa`, with ``attitude`` ``"level"`` or
    ``"follow"``), and the contact forces, the friction they need and the joint torques are
    taken about its normals (:func:`ground_normals`; the sliding limit in the plane the feet
    stand on). The margins take the 3-D feet as they are.
    """
    padded = isinstance(schedule, ScheduleTables)
    if ik == "auto":
        ik = "closed_form" if robot.closed_form else "numerical"
    if ik == "closed_form" and not robot.closed_form:
        raise ValueError(f"robot {robot.name!r}: closed-form IK needs rule 'foot_angle' and "
                         "DH alpha = [±pi/2, 0, 0, 0]; use ik='numerical'")
    if ik not in ("closed_form", "numerical"):
        raise ValueError(f"ik = {ik!r}: expected 'numerical', 'closed_form' or 'auto'")
    if verdict not in VERDICTS:
        raise ValueError(f"verdict = {verdict!r}: expected one of {VERDICTS}")
    if attitude not in ATTITUDES:
        raise ValueError(f"attitude = {attitude!r}: expected one of {ATTITUDES}")
    n = samples_per_phase
    B = params.period.shape[0]
    K = schedule.beta.shape[-1] if padded else schedule.num_phases * n
    with policy.applied(params.period, materialise=True):
        return _cycle_metrics_soa(robot, schedule, params, cur, n, temperature, B, K, padded, ik, verdict,
                                  terrain, attitude)


def _numerical_ik_soa(robot: Robot, x, y, z, B: int, K: int):
    """The numerical IK of :func:`crabgait_jax.trajectory.solve_trajectory_ik` (warm-started along
    each cycle) on targets ``[x, y, z]`` of ``(6, B·K)``: 4 joint arrays ``(6, B·K)``."""
    feet = jnp.stack([c.reshape(6, B, K) for c in (x, y, z)], -1)  # (6, B, K, 3)
    # without the batch's fusion barriers: the solver is a compiled function, and its cached trace
    # would keep the run-time 1.0 of the first batch it met
    with policy.applied(materialise=False):
        q = jax.vmap(lambda fb: solve_trajectory_ik(robot, fb, "numerical").q)(jnp.moveaxis(feet, 0, 2))
    q = jnp.moveaxis(q, 2, 0).reshape(6, B * K, 4)  # (B, K, 6, 4) -> (6, B·K, 4)
    return [q[..., k] for k in range(4)], True


def _cycle_metrics_soa(robot, schedule, params, cur, n, temperature, B, K, padded, ik, verdict, terrain=None,
                       attitude="level"):
    N = B * K
    if terrain is not None:
        terrain = at_sets(terrain, (B,))
    kin = cycle_kinematics_soa(robot, schedule, params, n, terrain=terrain, attitude=attitude)
    # IK targets: one contiguous (6, N) row per coordinate, samples (set-major) as the minor axis
    x, y, z = keep([c.reshape(6, N) for c in kin["feet_body"]])
    if ik == "closed_form":
        q, geom_ok = closed_form_soa(robot, x, y, z)
    else:
        q, geom_ok = _numerical_ik_soa(robot, x, y, z, B, K)
    qn = robot.q_nominal.astype(x.dtype)
    q = keep([jnp.where(jnp.isfinite(qk), qk, qn[:, k, None]) for k, qk in enumerate(q)])
    off = joint_thetas(robot, jnp.zeros_like(qn))
    origins, coms, J = leg_chain_jacobian_soa(robot, [qk + off[:, k, None] for k, qk in enumerate(q)])
    foot = origins[4]
    residual, reachable = ik_verdict(robot, q, [foot[0] - x, foot[1] - y, foot[2] - z], geom_ok,
                                     legs_first=True)
    R_rows = [[e.reshape(N) for e in row] for row in kin["R"]]
    p_rows = [c.reshape(N) for c in kin["p"]]
    speed, flow = keep([jnp.repeat(cur.speed, K), jnp.repeat(cur.direction, K)])
    ld = loads_soa(robot, origins, coms, R_rows, p_rows, speed, flow)
    # the contact verdict's loads: the drag on the water's velocity relative to the walking body
    # (the margins keep the paper's robot at rest in the current)
    walking = loads_soa(robot, origins, coms, R_rows, p_rows, speed, flow, [v.reshape(N) for v in kin["velocity"]])
    sets = lambda v: [c.reshape(B, K) for c in v]  # noqa: E731
    d = motion_direction(params, kin["yaw"][:, 0])  # (B, 2)
    direction = [jnp.broadcast_to(d[:, i, None], (B, K)) for i in range(2)]
    feet_g = jnp.stack(kin["feet_ground"], 1)  # (6, 3, B, K); on the ground in contact by construction
    margins = all_margins_masked_soa if padded else all_margins_soa
    contact = schedule.contact if padded else cycle_tables(schedule, n).contact  # (K, 6)
    m = margins(feet_g, contact, sets(ld.com), sets(ld.force), sets(ld.moment), direction,
                [sets(row) for row in ld.tensor])
    legs = lambda v: v.reshape(6, B, K)  # noqa: E731  (6, N) -> (6, B, K): no data movement
    m.update(_contact_ratios(robot, [legs(c) for c in foot], [[legs(e) for e in row] for row in J],
                             jnp.transpose(jnp.asarray(contact))[:, None, :],  # (6, 1, K)
                             [sets(row) for row in R_rows], sets(p_rows), sets(walking.force),
                             sets(walking.moment),
                             [feet_g[:, i] for i in range(3)],
                             None if terrain is None else ground_normals(at_sets(terrain, (1, B, 1)),
                                                                         feet_g[:, 0], feet_g[:, 1])))
    return _cycle_verdicts_soa(robot, schedule, params, m, [legs(qk) for qk in q], legs(reachable),
                               legs(residual), n, temperature, verdict)


def _contact_ratios(robot: Robot, foot, J, on, R, p, F, M, feet_g, ground=None) -> dict:
    """The contact verdict's ratios ``(*batch)``: ``mu_required``, the friction the standing
    feet need — the normal forces the legs' stiffness gives them
    (:func:`crabgait_jax.margins.stiffness_forces_soa`, in B about the body's origin), the
    tangential ones at the sliding limit (:func:`crabgait_jax.margins.sliding_friction_soa`, in
    G's ground plane; ``inf`` where the forces cannot balance the load or a foot pulls) — and
    ``torque_ratio``, the largest |τ| / τ_max under the stiffness forces; ``mu_stiffness``, the
    friction the stiffness forces' own tangential split needs. On a height map (each foot its own
    normal) the sliding limit is taken in the feet's plane and widened by the largest tilt of a
    standing foot's ground from that plane, ``tan(atan μ + δ)``: the split's forces, each within
    ``atan μ`` of the plane's normal, are within ``atan μ + δ`` of their own foot's (measured on a
    map of 8 cm bumps: 0.170 where the least any distribution needs is 0.103; without the widening
    0.053, below it).

    ``foot`` ``[x, y, z]`` and the Jacobians ``J[a][k]`` in B from the leg chain, the standing
    feet ``on`` and the feet in G ``feet_g [x, y, z]``, each ``(6, *batch)``; the body attitude ``R``
    (3 × 3 rows) and position ``p``, the net load's force ``F`` and moment ``M`` about G's origin
    (in G), lists of ``(*batch)``; ``ground`` the normals of :func:`ground_normals` (``None``: the
    level floor, normals +z)."""
    def to_b(v):  # Rᵀ v
        return [R[0][a] * v[0] + R[1][a] * v[1] + R[2][a] * v[2] for a in range(3)]

    m_body = [M[0] - (p[1] * F[2] - p[2] * F[1]), M[1] - (p[2] * F[0] - p[0] * F[2]),
              M[2] - (p[0] * F[1] - p[1] * F[0])]  # about the body's origin
    wrench = [-v for v in to_b(F) + to_b(m_body)]  # what the feet supply, in B
    if ground is None:
        normal = [R[2][a] for a in range(3)]  # G's z in B
    elif ground[1] is None:
        normal = to_b(ground[0])  # the plane's normal in B
    else:  # each foot's own, in B
        normal = [sum(R[i][a][None] * ground[1][i] for i in range(3)) for a in range(3)]
    f, used, ok = stiffness_forces_soa(foot, J, robot.servo_kp, on, wrench, normal)
    mu_k, torque, fn = contact_ratios_soa(f, used, ok, J, normal, robot.torque_limits)
    if ground is None:
        slide = sliding_friction_soa(feet_g[0], feet_g[1], fn, [-F[0], -F[1]], -M[2])
    else:  # in the plane the feet stand on: its tangents t1, t2 and normal n
        n = ground[0]
        t1, t2 = ground_frame(n)
        dot = lambda u, v: u[0] * v[0] + u[1] * v[1] + u[2] * v[2]  # noqa: E731
        on_plane = lambda t: sum(t[i][None] * feet_g[i] for i in range(3))  # noqa: E731
        slide = sliding_friction_soa(on_plane(t1), on_plane(t2), fn, [-dot(t1, F), -dot(t2, F)], -dot(n, M))
        if ground[1] is not None:  # each foot's cone turned by its ground's tilt δ from the plane's:
            # a force within atan(μ) of the plane's normal is within atan(μ) + δ of the foot's
            cos_d = jnp.clip(sum(ground[1][i] * n[i][None] for i in range(3)), -1.0, 1.0)
            tilt = jnp.max(jnp.where(on, jnp.arccos(cos_d), 0.0), 0)
            slide = jnp.tan(jnp.minimum(jnp.arctan(slide) + tilt, 0.5 * jnp.pi - 1e-6))
    mu = jnp.where(jnp.isfinite(mu_k), slide, jnp.inf)
    return {"mu_required": mu, "torque_ratio": torque, "mu_stiffness": mu_k}
