"""Gait trajectories (eq 6-11): cosine profiles, straight / omni-directional / rotation cycles.

Reading of the paper (see DIGEST.md): every phase lasts T; one cycle moves every foot and the body
by one stride (and turns the body by ``turn`` about its own z axis), so the mean speed is
``|stride| / (len(S) · T)``. Feet on the ground are fixed in G; a swinging foot follows eq 6 from its
last position ``P_last`` to its target (``n = 1`` for x, y; ``n = 2`` for z, peaking at the lift
height at T/2); the body follows eq 6 with ``n = 1`` in x, y, yaw and ``n = 0`` in z. Discontinuous
gaits move the body only in their body phases, continuous gaits in every phase.

Foot excursions are centred on the nominal stance: in the steady-state cycle each foot is seen
from the body at its nominal position half-way through its stance. Targets for rotation follow
eq 10 (feet rotated about the body centre by the body's turn).

The sample grid of a cycle is static: ``samples_per_phase`` samples at ``u = j / n`` of each phase,
so all cosine profiles are constants and the trajectory is a cheap, differentiable function of the
continuous :class:`GaitParams`.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import numpy as np

from ..model.fastmath import sin_cos
from ..compile.policy import keep
from ..gait.gaits import Schedule
from ..model.ik import solve_ik
from ..model.kinematics import foot_positions
from ..gait.posture import posture_transform
from ..model.robot import Robot
from ..model.spatial import wrap_angle
from ..model.terrain import ATTITUDES, at_sets, height, support_gradient, surface, tilt

__all__ = [
    "GaitParams", "gait_params", "Trajectory", "CycleTables", "cycle_tables", "ScheduleTables",
    "schedule_tables",
    "nominal_footprint", "gait_trajectory", "cycle_kinematics", "cycle_kinematics_soa",
    "joint_speeds_periodic", "periodic_rate", "padded_periodic_rate",
    "mean_speed", "solve_trajectory_ik",
]


@dataclasses.dataclass(frozen=True)
class GaitParams:
    """Continuous gait parameters (a pytree; every leaf may carry leading batch dims).

    ``stride (..., 2)`` m per cycle in the heading frame (x forward, y left); ``turn (...)`` rad
    per cycle; ``period (...)`` T, s per phase; ``lift (...)`` m; ``body_height (...)`` m of the
    walking frame above ground; ``posture (..., 6)`` held offset roll, pitch, yaw (rad), x, y,
    z (m) about the rotation frame R; ``centre (..., 3)`` origin of R in B (m).
    """

    stride: jax.Array
    turn: jax.Array
    period: jax.Array
    lift: jax.Array
    body_height: jax.Array
    posture: jax.Array
    centre: jax.Array


jax.tree_util.register_dataclass(
    GaitParams, data_fields=["stride", "turn", "period", "lift", "body_height", "posture", "centre"],
    meta_fields=[])


def gait_params(stride=(0.3, 0.0), turn=0.0, period=2.0, lift=0.2, body_height=0.6,
                posture=(0.0,) * 6, centre=(0.0, 0.0, 0.0), dtype=None) -> GaitParams:
    """Build :class:`GaitParams` from Python or array values (defaults: the paper's T = 2 s)."""
    dt = dtype or jnp.result_type(float)
    # Python and NumPy values converted on the host and put on the device (an eager conversion,
    # and jnp.asarray of a NumPy array, compile a small program each)
    def f(x):
        if any(isinstance(v, jax.Array) for v in jax.tree.leaves(x)):  # JAX values, tracers
            return jnp.asarray(x, dt)
        return jax.device_put(np.asarray(x, dt))

    return GaitParams(f(stride), f(turn), f(period), f(lift), f(body_height), f(posture), f(centre))


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Samples of a gait. K samples; batch dims lead every field.

    ``t (..., K)`` s; ``phase (K,)`` 0-based index into S (−1: posture phase);
    ``contact (K, 6)`` bool; ``feet_ground (..., K, 6, 3)`` G; ``feet_body (..., K, 6, 3)`` B;
    ``body_pose (..., K, 6)`` x, y, z, roll, pitch, yaw in G; ``q (..., K, 6, 4)``;
    ``reachable (..., K, 6)``; ``residual (..., K, 6)`` IK error in m.
    """

    t: jax.Array
    phase: jax.Array
    contact: jax.Array
    feet_ground: jax.Array
    feet_body: jax.Array
    body_pose: jax.Array
    q: jax.Array
    reachable: jax.Array
    residual: jax.Array


jax.tree_util.register_dataclass(
    Trajectory, data_fields=[f.name for f in dataclasses.fields(Trajectory)], meta_fields=[])


@dataclasses.dataclass(frozen=True)
class CycleTables:
    """Static NumPy tables of one cycle sampled at ``n`` samples per phase (K = P · n).

    ``u (K,)`` phase progress t/T; ``phase (K,)``; ``beta (K,)`` body progress (0 → 1 over the
    cycle); ``sigma (K, 6)`` swing progress of each foot (0 before, eq 6 during, 1 after);
    ``lift (K, 6)`` eq 6 z shape with n = 2 while swinging; ``contact (K, 6)``; ``beta_mid (6,)`` body
    progress at the middle of each foot's stance (may be negative: the previous cycle).
    """

    u: np.ndarray
    phase: np.ndarray
    beta: np.ndarray
    sigma: np.ndarray
    lift: np.ndarray
    contact: np.ndarray
    beta_mid: np.ndarray


@lru_cache(maxsize=256)
def cycle_tables(schedule: Schedule, n: int) -> CycleTables:
    P = schedule.num_phases
    swing, frac = schedule.swing, schedule.body_fraction
    u = np.tile(np.arange(n) / n, P)
    phase = np.repeat(np.arange(P), n)
    h1 = 0.5 * (1 - np.cos(np.pi * u))
    h2 = 0.5 * (1 - np.cos(2 * np.pi * u))
    start = np.concatenate([[0.0], np.cumsum(frac)[:-1]])
    beta = start[phase] + frac[phase] * h1
    sp = schedule.swing_phase  # (6,)
    sigma = np.where(phase[:, None] < sp, 0.0, np.where(phase[:, None] > sp, 1.0, h1[:, None]))
    in_swing = swing[phase]
    lift = np.where(in_swing, h2[:, None], 0.0)
    b_start = start[sp]
    b_end = start[sp] + frac[sp]
    beta_mid = (b_start + b_end - 1.0) / 2.0
    return CycleTables(u, phase, beta, sigma, lift, ~in_swing, beta_mid)


@dataclasses.dataclass(frozen=True)
class ScheduleTables:
    """A gait's cycle tables as *data* (a pytree of arrays), padded to a common sample count
    ``K`` so that gaits of different lengths run through one compiled program
    (:func:`crabgait_jax.engine.pipeline.cycle_metrics_batch` takes it in place of a :class:`Schedule`).

    The cycle's ``k_gait = len(S) · n`` samples are repeated cyclically up to ``K``
    (sample ``k`` holds sample ``k mod k_gait``): every per-sample value of a padded sample is a
    copy of a real one, so hard minima, maxima and "all" verdicts over the ``K`` samples equal
    those over the cycle; only what couples neighbouring samples (the periodic joint speeds) needs
    ``valid`` and ``last``.

    ``beta (K,)``, ``sigma (K, 6)``, ``lift (K, 6)``, ``contact (K, 6)`` as in
    :class:`CycleTables`; ``beta_mid (6,)``; ``valid (K,)`` bool, the cycle's own samples;
    ``last ()`` int32, the index of the cycle's last sample (``k_gait − 1``); ``num_phases ()``
    float, ``len(S)``.
    """

    beta: jax.Array
    sigma: jax.Array
    lift: jax.Array
    contact: jax.Array
    beta_mid: jax.Array
    valid: jax.Array
    last: jax.Array
    num_phases: jax.Array


jax.tree_util.register_dataclass(
    ScheduleTables, data_fields=[f.name for f in dataclasses.fields(ScheduleTables)], meta_fields=[])


def schedule_tables(schedule: Schedule, n: int, num_samples: int | None = None,
                    dtype=np.float64) -> ScheduleTables:
    """The :class:`ScheduleTables` (NumPy leaves) of ``schedule`` at ``n`` samples per phase,
    padded cyclically to ``num_samples`` (default: the cycle's own ``len(S) · n``)."""
    tabs = cycle_tables(schedule, n)
    k_gait = schedule.num_phases * n
    K = k_gait if num_samples is None else int(num_samples)
    if K < k_gait:
        raise ValueError(f"num_samples = {K}: fewer than the {k_gait} samples of gait {schedule.gait!r}")
    idx = np.arange(K) % k_gait
    f = lambda a: np.asarray(a, dtype)  # noqa: E731
    return ScheduleTables(beta=f(tabs.beta[idx]), sigma=f(tabs.sigma[idx]), lift=f(tabs.lift[idx]),
                          contact=tabs.contact[idx], beta_mid=f(tabs.beta_mid),
                          valid=np.arange(K) < k_gait, last=np.int32(k_gait - 1),
                          num_phases=f(schedule.num_phases))


def _tables(schedule, n: int):
    """The per-sample tables of a static :class:`Schedule` (NumPy constants) or of a
    :class:`ScheduleTables` (as given: data)."""
    return schedule if isinstance(schedule, ScheduleTables) else cycle_tables(schedule, n)


def nominal_footprint(robot: Robot):
    """Nominal feet in the walking frame ``(6, 3)``: x, y of the nominal stance, z = 0 (ground)."""
    f = foot_positions(robot, robot.q_nominal)
    return f.at[:, 2].set(0.0)


def _displace(beta, stride, turn, x):
    """D(β): the body's motion after a fraction β of the cycle, applied to points ``x (..., 3)``."""
    a = beta * turn
    s, c = sin_cos(a)
    xr = c * x[..., 0] - s * x[..., 1] + beta * stride[..., 0]
    yr = s * x[..., 0] + c * x[..., 1] + beta * stride[..., 1]
    return jnp.stack([xr, yr, x[..., 2]], -1)


def _to_ground(walk_xy, walk_yaw, x):
    s, c = sin_cos(walk_yaw)
    return jnp.stack([walk_xy[..., 0] + c * x[..., 0] - s * x[..., 1],
                      walk_xy[..., 1] + s * x[..., 0] + c * x[..., 1], x[..., 2]], -1)


def steady_state_start(robot: Robot, schedule: Schedule, params: GaitParams, n: int = 1):
    """Feet in G ``(6, 3)`` at the start of a steady-state cycle (walking frame at the origin)."""
    tabs = cycle_tables(schedule, n)
    nom = nominal_footprint(robot).astype(params.period.dtype)
    beta_mid = jnp.asarray(tabs.beta_mid, params.period.dtype)
    return _displace(beta_mid, params.stride, params.turn, nom)


def cycle_kinematics(robot: Robot, schedule: Schedule, params: GaitParams, n: int,
                     walk_xy=None, walk_yaw=None, feet_start=None, from_steady=None, terrain=None,
                     attitude: str = "level"):
    """One cycle of feet and body, before IK (single parameter set; ``vmap`` for batches):
    :func:`cycle_kinematics_soa` on a batch of one, laid out per sample.

    Starts from the walking pose (``walk_xy (2,)``, ``walk_yaw ()``, default the origin) with the
    feet at ``feet_start (6, 3)`` in G (default: the steady state; ``from_steady``, a traced bool:
    the steady state where true, so that both starts are one compiled program). Returns ``dict`` with
    ``feet_ground (K, 6, 3)``, ``feet_body (K, 6, 3)``, ``body_pose (K, 6)``, ``body_velocity (K, 2)``
    (the body's horizontal velocity in G along a steady cycle), ``t (K,)`` (from 0)
    and the end state ``walk_xy``, ``walk_yaw``, ``feet`` (the feet after the cycle, ``P_last``).
    ``terrain``, ``attitude``: the ground and the body's attitude on it (see
    :func:`cycle_kinematics_soa`; ``terrain`` a :class:`crabgait_jax.model.terrain.Terrain` of
    scalars).
    """
    dt = params.period.dtype
    tabs = cycle_tables(schedule, n)
    one = lambda v: None if v is None else jnp.asarray(v)[None]  # noqa: E731
    kin = cycle_kinematics_soa(robot, schedule, jax.tree.map(one, params), n, one(walk_xy),
                               one(walk_yaw), one(feet_start), one(from_steady),
                               None if terrain is None else at_sets(terrain, (1,)), attitude)
    per_sample = lambda c: jnp.swapaxes(jnp.stack([v[:, 0] for v in c], -1), 0, 1)  # noqa: E731
    p = [v[0] for v in kin["p"]]  # (K,) each
    posture = params.posture
    roll, pitch = (jnp.broadcast_to(posture[0], p[0].shape), jnp.broadcast_to(posture[1], p[0].shape)) \
        if "roll_pitch" not in kin else (kin["roll_pitch"][0][0], kin["roll_pitch"][1][0])
    pose = jnp.stack(p + [roll, pitch, kin["yaw"][0] + posture[2]], -1)
    # the walking frame one cycle on (body progress 1)
    ex, ey, eyaw = _walking_frame(jax.tree.map(one, params), jnp.ones((1, 1), dt), one(walk_xy), one(walk_yaw))
    return dict(feet_ground=per_sample(kin["feet_ground"]), feet_body=per_sample(kin["feet_body"]),
                body_pose=pose, body_velocity=jnp.stack([v[0] for v in kin["velocity"]], -1),
                t=jnp.asarray(tabs.u + tabs.phase, dt) * params.period,
                walk_xy=jnp.stack([ex[0, 0], ey[0, 0]]), walk_yaw=eyaw[0, 0], feet=kin["feet"][0])


def _feet_start(start, post, walk_xy, walk_yaw, feet_start, from_steady):
    """The feet at the cycle's start and end ``(B, 6, 3)`` in G: the steady state's ``start``
    and ``post`` (walking frame at the origin) moved to the walking pose ``walk_xy (B, 2)``,
    ``walk_yaw (B,)`` (``None``: the origin); the start ``feet_start`` where given (and
    ``from_steady (B,)`` is false)."""
    if walk_xy is not None or walk_yaw is not None:
        dt = start.dtype
        B = start.shape[0]
        walk_xy = jnp.zeros((B, 2), dt) if walk_xy is None else walk_xy
        walk_yaw = jnp.zeros((B,), dt) if walk_yaw is None else walk_yaw
        start = _to_ground(walk_xy[:, None], walk_yaw[:, None], start)
        post = _to_ground(walk_xy[:, None], walk_yaw[:, None], post)
    if feet_start is not None:
        start = feet_start if from_steady is None else jnp.where(from_steady[:, None, None], start, feet_start)
    return start, post


def _walking_frame(params: GaitParams, beta, walk_xy, walk_yaw):
    """The walking frame along the cycle: position ``wx, wy`` and heading ``wyaw`` ``(B, K)``
    at body progress ``beta (1, K)`` from the walking pose (``None``: the origin)."""
    wx, wy = beta * params.stride[:, 0, None], beta * params.stride[:, 1, None]  # (B, K)
    wyaw = beta * params.turn[:, None]
    if walk_xy is None and walk_yaw is None:
        return wx, wy, wyaw
    dt = beta.dtype
    B = params.period.shape[0]
    walk_xy = jnp.zeros((B, 2), dt) if walk_xy is None else walk_xy
    walk_yaw = jnp.zeros((B,), dt) if walk_yaw is None else walk_yaw
    s, c = sin_cos(walk_yaw[:, None])
    return (walk_xy[:, 0, None] + c * wx - s * wy, walk_xy[:, 1, None] + s * wx + c * wy,
            walk_yaw[:, None] + wyaw)


def cycle_kinematics_soa(robot: Robot, schedule, params: GaitParams, n: int,
                         walk_xy=None, walk_yaw=None, feet_start=None, from_steady=None, terrain=None,
                         attitude: str = "level"):
    """One cycle of feet and body, before IK, for a batch of parameter sets (every leaf with one
    leading axis ``B``; ``schedule`` a static :class:`Schedule`, or :class:`ScheduleTables` as
    data), laid out legs- and coordinates-first with the samples as the minor axis: what the
    batch-minor kernel consumes without transposes. (:func:`cycle_kinematics`: one set.)

    Starts from the walking pose ``walk_xy (B, 2)``, ``walk_yaw (B,)`` (default the origin) with
    the feet at ``feet_start (B, 6, 3)`` in G (default: the steady state; where ``from_steady
    (B,)`` is true, the steady state too).

    ``terrain`` (a :class:`crabgait_jax.model.terrain.Terrain` whose slope and direction are
    ``(B,)``, or ``None``: the level floor z = 0): standing feet on the ground under them, the
    swing lift measured from the ground under the swinging foot, the body height from the
    ground under the walking frame's origin; ``attitude`` ``"level"`` (the paper's: the posture
    as given) or ``"follow"`` (the body parallel to the plane of the ground under the six feet:
    :func:`crabgait_jax.model.terrain.tilt` added to the posture's roll and pitch, per sample,
    through the same posture transform; ``roll_pitch`` then in the result, ``(B, K)`` each).

    Returns ``dict`` with ``feet_body`` and ``feet_ground``: lists ``[x, y, z]`` of ``(6, B, K)``;
    ``R``: the body attitude's entries ``R[i][j] (B, K)``; ``p``: ``[x, y, z]`` of the body
    position ``(B, K)`` in G; ``velocity``: ``[vx, vy]`` of its horizontal velocity ``(B, K)`` in
    G (:func:`_body_velocity`); ``yaw (B, K)``: the walking frame's heading; ``feet (B, 6, 3)``: the
    feet after the cycle. The attitude entries pass :func:`crabgait_jax.compile.policy.keep`.
    """
    dt = params.period.dtype
    tabs = _tables(schedule, n)
    nom = nominal_footprint(robot).astype(dt)
    beta_mid = jnp.asarray(tabs.beta_mid, dt)
    stride, turn = params.stride[:, None, :], params.turn[:, None]  # (B, 1, 2), (B, 1)
    nom = jnp.broadcast_to(nom, (params.period.shape[0],) + nom.shape)
    start = _displace(beta_mid[None], stride, turn, nom)  # (B, 6, 3): feet at the cycle start
    post = _displace(jnp.ones((), dt), stride, turn, start)  # ... and after it
    start, post = _feet_start(start, post, walk_xy, walk_yaw, feet_start, from_steady)
    if attitude not in ATTITUDES:
        raise ValueError(f"attitude = {attitude!r}: expected one of {ATTITUDES}")
    B = params.period.shape[0]
    if terrain is not None:  # the feet after the cycle stand on the ground
        post = post.at[:, :, 2].set(height(at_sets(terrain, (B, 1)), post[:, :, 0], post[:, :, 1]))
    sigma = jnp.asarray(tabs.sigma.T, dt)[:, None, :]  # (6, 1, K)
    # per set and leg (6, B), kept: XLA would otherwise recompute their cosines at every sample
    a0, da = keep(([start[:, :, i].T for i in range(2)],
                   [(post - start)[:, :, i].T for i in range(2)]))
    # eq 6, n = 1 in x, y: (6, B, K)
    fg = [a0[i][:, :, None] + sigma * da[i][:, :, None] for i in range(2)]
    lift = params.lift[None, :, None] * jnp.asarray(tabs.lift.T, dt)[:, None, :]  # n = 2 in z
    ground = None if terrain is None else surface(at_sets(terrain, (1, B, 1)), fg[0], fg[1])[0]
    fg.append(lift if ground is None else ground + lift)  # (6, B, K)
    beta = jnp.asarray(tabs.beta, dt)[None]  # (1, K)
    wx, wy, wyaw = _walking_frame(params, beta, walk_xy, walk_yaw)
    c, s = keep(list(sin_cos(wyaw)[::-1]))
    extra = {}
    follow = attitude == "follow" and terrain is not None
    Rp, pp = _posture_along(params, terrain, fg, wyaw, follow, extra)
    col = (lambda v: v) if follow else (lambda v: v[:, None])  # noqa: E731  per sample, or (B,) -> (B, 1)
    R = [[c * col(Rp[:, 0, j]) - s * col(Rp[:, 1, j]) for j in range(3)],
         [s * col(Rp[:, 0, j]) + c * col(Rp[:, 1, j]) for j in range(3)],
         [jnp.broadcast_to(col(Rp[:, 2, j]), wyaw.shape) for j in range(3)]]  # Rz(ψw) · R_posture
    pz = jnp.broadcast_to(params.body_height[:, None] + pp[:, 2] if follow else col(params.body_height + pp[:, 2]),
                          wyaw.shape)
    if terrain is not None:  # the body height above the ground under the walking frame's origin
        pz = pz + height(at_sets(terrain, (B, 1)), wx, wy)
    p = [wx + c * col(pp[:, 0]) - s * col(pp[:, 1]), wy + s * col(pp[:, 0]) + c * col(pp[:, 1]), pz]
    R, p = keep([R, p])
    pp_xy = [pp[:, i] if follow else pp[:, i, None] for i in range(2)]  # (B, K) or (B, 1)
    extra["velocity"] = _body_velocity(params, tabs, n, walk_xy, walk_yaw, pp_xy, follow)
    d = [fg[i] - p[i][None] for i in range(3)]
    fb = [d[0] * R[0][i][None] + d[1] * R[1][i][None] + d[2] * R[2][i][None]
          for i in range(3)]  # Rᵀ (f − p)
    return dict(feet_body=fb, feet_ground=fg, R=R, p=p, yaw=wyaw, feet=post, **extra)


def _posture_along(params: GaitParams, terrain, fg, wyaw, follow: bool, extra: dict):
    """The posture transform's rotation ``Rp`` and offset ``pp`` along the cycle: ``(B, 3, 3)`` and
    ``(B, 3)``, constant, or with ``follow`` per sample, ``(B, 3, 3, K)`` and ``(B, 3, K)`` — the
    posture's roll and pitch plus the tilt of the ground under the feet ``fg`` (``[x, y]`` of
    ``(6, B, K)``), those then in ``extra["roll_pitch"]``."""
    if not follow:
        return keep(posture_transform(params.posture, params.centre))
    B = params.period.shape[0]
    gx, gy = support_gradient(at_sets(terrain, (1, B, 1)), fg[0], fg[1], axis=0)
    roll_t, pitch_t = tilt(gx, gy, wyaw + params.posture[:, 2, None])
    posture = jnp.broadcast_to(params.posture[:, None, :], wyaw.shape + (6,))
    posture = posture.at[..., 0].add(roll_t).at[..., 1].add(pitch_t)
    Rp, pp = keep(posture_transform(posture, params.centre[:, None, :]))  # (B, K, 3, 3), (B, K, 3)
    extra["roll_pitch"] = (posture[..., 0], posture[..., 1])
    return jnp.moveaxis(Rp, 1, -1), jnp.moveaxis(pp, 1, -1)


def _body_velocity(params: GaitParams, tabs, n: int, walk_xy, walk_yaw, pp_xy, follow: bool):
    """The body's horizontal velocity ``[vx, vy]`` of ``(B, K)`` in G along a steady cycle: the
    central differences of its position, ``(p_{k+1} − p_{k−1}) / 2Δt``, as of a run's samples
    (:func:`crabgait_jax.engine.run.simulate_run`), the first sample's predecessor the last one
    of the cycle before (body progress − 1) and the last one's successor the first of the next
    (+ 1). ``tabs`` :class:`CycleTables` or :class:`ScheduleTables` (the padding's samples get
    their copies' velocities); ``pp_xy`` the posture's offset of the body in the walking frame,
    ``(B, 1)`` or, with ``follow``, per sample ``(B, K)``."""
    beta = tabs.beta
    if isinstance(tabs, ScheduleTables):
        k_gait = tabs.last + 1
        j = jnp.arange(beta.shape[-1]) % k_gait  # each sample's own (the padding's: its copy's)
        xp = jnp
    else:
        k_gait = beta.shape[-1]
        j = np.arange(k_gait)
        xp = np
    nxt, prv = (j + 1) % k_gait, (j - 1) % k_gait
    dt = params.period.dtype
    beta_next = xp.asarray(xp.take(beta, nxt) + (j == k_gait - 1), dt)[None]  # (1, K)
    beta_prev = xp.asarray(xp.take(beta, prv) - (j == 0), dt)[None]

    def xy(b, idx):  # the body's position at body progress b (1, K), the posture of samples idx
        wx, wy, wyaw = _walking_frame(params, b, walk_xy, walk_yaw)
        s, c = sin_cos(wyaw)
        px, py = (jnp.take(v, idx, axis=-1) for v in pp_xy) if follow else pp_xy
        return wx + c * px - s * py, wy + s * px + c * py

    ahead, back = xy(beta_next, nxt), xy(beta_prev, prv)
    h = 2.0 * params.period[:, None] / n
    return [(a - b) / h for a, b in zip(ahead, back)]


def solve_trajectory_ik(robot: Robot, feet_body, method: str = "auto", q_init=None):
    """IK at every sample ``feet_body (K, 6, 3)``; the numerical solver is warm-started along time."""
    if method == "auto":
        method = "closed_form" if robot.closed_form else "numerical"
    if method == "closed_form":
        return solve_ik(robot, feet_body, method="closed_form")
    q0 = robot.q_nominal.astype(feet_body.dtype) if q_init is None else q_init

    def step(q_prev, target):
        r = solve_ik(robot, target, q_init=q_prev, method="numerical")
        return r.q, r

    _, res = jax.lax.scan(step, q0, feet_body)
    return res


@partial(jax.jit, static_argnames=("schedule", "samples_per_phase", "ik", "attitude"))
def gait_trajectory(robot: Robot, schedule: Schedule, params: GaitParams,
                    samples_per_phase: int = 16, ik: str = "auto", terrain=None,
                    attitude: str = "level") -> Trajectory:
    """One steady-state cycle of a gait for one parameter set (``jax.vmap`` it over ``params``).

    ``schedule`` (static) is the gait × motion; ``params`` a :class:`GaitParams` of scalars;
    ``terrain`` (a :class:`crabgait_jax.model.terrain.Terrain` of scalars, direction in G) and
    ``attitude``: the ground (:func:`cycle_kinematics_soa`).
    Returns a :class:`Trajectory` with K = ``len(S) · samples_per_phase`` samples.
    """
    tabs = cycle_tables(schedule, samples_per_phase)
    kin = cycle_kinematics(robot, schedule, params, samples_per_phase, terrain=terrain, attitude=attitude)
    res = solve_trajectory_ik(robot, kin["feet_body"], ik)
    return Trajectory(t=kin["t"], phase=jnp.asarray(tabs.phase), contact=jnp.asarray(tabs.contact),
                      feet_ground=kin["feet_ground"], feet_body=kin["feet_body"],
                      body_pose=kin["body_pose"], q=res.q, reachable=res.reachable,
                      residual=res.residual)


def joint_speeds_periodic(q, period, samples_per_phase: int):
    """Joint speeds of a periodic cycle by central differences ``(..., K, 6, 4)`` in rad/s.

    The steady-state cycle is periodic in the body frame, so sample K wraps to sample 0.
    """
    dt = jnp.asarray(period / samples_per_phase)[..., None, None, None]
    return periodic_rate(q, dt, -3)


def periodic_rate(angles, dt, axis: int):
    """Central differences of ``angles`` along the sample ``axis`` of a periodic cycle (the last
    sample wraps to the first; differences wrapped to [−π, π]) over ``2 dt``; ``dt`` broadcasts
    against ``angles`` (any layout: :func:`joint_speeds_periodic` and the batch-minor kernel)."""
    return wrap_angle(jnp.roll(angles, -1, axis) - jnp.roll(angles, 1, axis)) / (2.0 * dt)


def padded_periodic_rate(angles, dt, tables: ScheduleTables):
    """:func:`periodic_rate` along the last axis of a cycle padded as :class:`ScheduleTables`
    describes: the first sample's predecessor is the cycle's last (``tables.last``), not the
    padded end; padded samples get rate 0 (their copies of real samples would see wrong
    neighbours). The cycle's own samples get the values :func:`periodic_rate` gives the unpadded
    cycle."""
    k = jnp.arange(angles.shape[-1])
    prev = jnp.where(k == 0, jnp.take(angles, tables.last, axis=-1)[..., None],
                     jnp.roll(angles, 1, -1))
    rate = wrap_angle(jnp.roll(angles, -1, -1) - prev) / (2.0 * dt)
    return jnp.where(tables.valid, rate, 0.0)


def mean_speed(schedule, params: GaitParams):
    """``|stride| / (len(S) · T)`` in m/s ``(...)`` (``schedule``: a :class:`Schedule` or
    :class:`ScheduleTables`)."""
    P = schedule.num_phases
    if isinstance(schedule, ScheduleTables):
        P = jnp.asarray(P, params.period.dtype)
    return jnp.linalg.norm(params.stride, axis=-1) / (P * params.period)
