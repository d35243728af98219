"""Physics replay: does a planned static gait stand and walk under rigid-body dynamics in water?

A planned run (``crabgait simulate``'s arrays: ``t``, ``q``, ``body_pose``, ``contact``,
``feet_ground``) is replayed on the dynamic model of the same robot TOML
(:func:`crabgait_jax.model.mjcf.to_mjcf` with its ``[contact]`` and ``[servo]`` tables): the robot is
placed on its planned start pose with the feet on the floor, settles for ``settle_s`` holding the
first joint angles, then its position servos track the planned ``q(t)`` (interpolated linearly to
every physics step, the targets moving no faster than the joints' speed limits) to the end of
the run. Gravity is MuJoCo's; buoyancy and current drag
(:mod:`crabgait_jax.model.hydro`, on the simulated pose and velocity relative to the water) are
applied as external forces, recomputed every ``hold_steps`` physics steps and held in between
(10 ms by default: the gait's motions take seconds).

Two backends run the same loop: ``"mujoco"`` (MuJoCo C, ``mujoco.rollout`` over worlds on
threads, the loads computed between chunks) and ``"mjx"`` (MuJoCo MJX: one ``jit`` program, a
``lax.scan`` over chunks of ``vmap``-ed ``mjx.step``, the loads inside it). ``"auto"`` picks MJX
when JAX's default backend is a GPU and MuJoCo C otherwise.

Verdicts per world (each over its own run, the settling included for tipping):

- ``tipped``: |roll| or |pitch| beyond ``tip_angle`` (30°) or the hull touching the floor;
- ``slip_max`` [m]: the largest horizontal drift of a foot from where it stood at the start of
  each interval in which it is planned to stand;
- ``body_error_max`` [m], ``attitude_error_max`` [rad]: the largest distance of the simulated
  body origin from the plan, and the largest rotation angle between the attitudes;
- ``diverged``: the integration is not physics — a non-finite state or contact force, feet
  carrying more than ``DIVERGED_LOAD`` (50) times the robot's weight, or the body moving faster
  than ``DIVERGED_SPEED`` (20 m/s: four times the strongest current the loads accept; a robot
  swept away by the current drifts at most at the water's speed): never stable, never upset;
- ``target_lag_max`` [rad]: how far the servo targets fell behind the plan (they move no faster
  than the joints' speed limits, ``qd_max``); ``joint_error_max`` [rad]: how far the simulated
  joints were from the plan (the targets' lag, the servos' own lag and their deflection under load);
- ``outcome``: ``"diverged"``, else ``"tipped"``, else ``"slipped"`` (``slip_max`` beyond
  ``SLIP_LIMIT``, 5 cm), else ``"lagged"`` (it could not follow the plan: the body beyond
  ``LAG_DISTANCE``, 25 cm, or ``LAG_ANGLE``, 10°, off it, or a joint ``LAG_JOINT``, 5°, off its
  planned angle), else ``"stable"``; *upset* is tipped, slipped or lagged.

On terrain (a plan's ``ground``, :class:`crabgait_jax.model.terrain.Terrain`): the floor is the
plane turned onto the ground's (one compiled model per ground) or the height field of the plane
plus the map, sampled four times per cell and axis (:class:`ReplayModel` built with the map;
MuJoCo's cells are two planar triangles where the plan's are bilinear: on the refined grid they
agree within 7 mm on a random 0.4 m-cell map of 0.35 m relief, tested); ``slip_max`` is the drift
along the ground (3-D), the hull's clearance is its lowest corner above the ground under it, and
``tipped`` is a tilt from gravity beyond the plan's largest tilt plus ``tip_angle``. MJX replays
the level floor only.

Shapes: ``K`` plan samples, ``W`` worlds, ``N`` load updates (records) per world.
"""

from __future__ import annotations

import dataclasses
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from ..model.batching import pad_index
from ..model.dynamics import Dynamics
from ..model.hydro import body_wrenches
from ..model.loads import Current
from ..model.robot import NUM_JOINTS, NUM_LEGS, Robot
from ..model.servo import LAG_LIMIT, rate_limited
from ..engine.params import CURRENT_MAX
from ..model.spatial import matrix_rpy, quat_matrix, rpy_quat
from ..model.terrain import height, plane_gradient, unit_normal

__all__ = ["Plan", "plan_from_run", "ground_of", "heightmap_of", "ReplayModel", "replay", "BACKENDS", "auto_backend",
           "TIP_ANGLE", "SLIP_LIMIT", "OUTCOMES", "UPSETS", "outcome"]

BACKENDS = ("auto", "mujoco", "mjx")
TIP_ANGLE = math.radians(30.0)  # rad: roll or pitch beyond this is an upset
SLIP_LIMIT = 0.05  # m: a standing foot drifting further does not hold (validate's verdict)
LAG_DISTANCE = 0.25  # m: the body this far off its planned path could not follow the plan
LAG_ANGLE = math.radians(10.0)  # rad: nor its attitude this far off the planned one
LAG_JOINT = LAG_LIMIT  # rad (5°): nor a joint this far off its planned angle
DIVERGED_LOAD = 50.0  # the feet carrying more than this many times the robot's weight: not physics
DIVERGED_SPEED = 4.0 * CURRENT_MAX  # m/s (20): nor the body this fast (swept away, it drifts with the water)
OUTCOMES = ("stable", "slipped", "tipped", "lagged", "diverged")
UPSETS = ("slipped", "tipped", "lagged")
HULL_CONTACT = 2e-3  # m: the hull's lowest corner this close to the floor counts as touching
HOLD_STEPS = 5  # physics steps between load updates (10 ms at the 2 ms step)


@dataclasses.dataclass(frozen=True)
class Plan:
    """One world's planned motion: ``t (K,)`` s from 0, ``q (K, 6, 4)``, ``body_pose (K, 6)``,
    ``contact (K, 6)`` bool, ``feet_ground (K, 6, 3)``; the current it meets."""

    t: np.ndarray
    q: np.ndarray
    body_pose: np.ndarray
    contact: np.ndarray
    feet_ground: np.ndarray
    current_speed: float = 0.0
    current_direction: float = 0.0
    ground: object = None  # a crabgait_jax.model.terrain.Terrain of NumPy scalars (its direction in G); None: flat

    @property
    def duration(self) -> float:
        return float(self.t[-1])


def plan_from_run(arrays: dict, current: tuple | None = None, ground=None) -> Plan:
    """A :class:`Plan` from a run's arrays (:func:`crabgait_jax.engine.run.load_run_npz` or
    ``RunResult.arrays``). ``current`` = (speed m/s, direction rad) overrides the run's own
    (from its ``meta``; still water if it has none); ``ground`` (a
    :class:`crabgait_jax.model.terrain.Terrain`, direction in G) the run's own ground (from its
    ``meta``: its ``terrain``; the level floor if it has none)."""
    config = ((arrays.get("meta") or {}).get("config") or {}) if isinstance(arrays.get("meta"), dict) else {}
    if current is None:
        cur = config.get("current")
        current = (cur["speed"], cur["direction_rad"]) if cur else (0.0, 0.0)
    if ground is None and config.get("terrain"):
        ground = ground_of(config["terrain"])
    elif ground is not None:
        ground = jax.tree.map(lambda v: np.asarray(v, np.float64), ground)
    t = np.asarray(arrays["t"], np.float64)
    return Plan(t - t[0], np.asarray(arrays["q"], np.float64),
                np.asarray(arrays["body_pose"], np.float64), np.asarray(arrays["contact"], bool),
                np.asarray(arrays["feet_ground"], np.float64), float(current[0]), float(current[1]), ground)


HFIELD_REFINE = 4  # height-field samples per map cell and axis (see _floor_grid)


def _floor_grid(hm, gx, gy) -> np.ndarray:
    """The replay's height field of map ``hm`` plus the plane of gradient ``gx, gy``: the plan's
    bilinear ground sampled ``HFIELD_REFINE`` times per cell and axis. MuJoCo's height field is two
    planar triangles per cell; on the map's own grid they differ from the bilinear cells by up to a
    quarter of a cell's twist (measured 10 cm on a random 0.4 m-cell map of 0.35 m relief), on the
    refined grid by a sixteenth of that."""
    from ..model.terrain import terrain

    ny, nx = hm.heights.shape
    fx = hm.origin[0] + np.arange((nx - 1) * HFIELD_REFINE + 1) * (hm.cell / HFIELD_REFINE)
    fy = hm.origin[1] + np.arange((ny - 1) * HFIELD_REFINE + 1) * (hm.cell / HFIELD_REFINE)
    X, Y = np.meshgrid(fx, fy)
    t = terrain(0.0, 0.0, hm.heights, hm.cell, hm.origin, xp=np)
    return height(t, X, Y, np) + gx * X + gy * Y


def heightmap_of(ground):
    """The :class:`crabgait_jax.model.terrain.HeightMap` of a plan's ground (``None`` without one):
    what its :class:`ReplayModel` is built on."""
    from ..model.terrain import HeightMap

    if ground is None or ground.heights is None:
        return None
    return HeightMap(np.asarray(ground.heights, np.float64), ground.cell, ground.origin)


def ground_of(desc: dict):
    """The :class:`crabgait_jax.model.terrain.Terrain` (NumPy) a run's ``meta`` records
    (:meth:`crabgait_jax.engine.ground.Ground.describe`; its height map read again from its file;
    ``None`` for the level floor)."""
    from ..engine.ground import Ground, read_heightmap
    from ..io.config import Ctx

    hm = desc.get("heightmap")
    if hm is not None:
        hm = read_heightmap(Ctx("run meta").sub("terrain"), hm["file"], hm["cell"], hm["origin"])
    return Ground(math.radians(desc.get("slope_deg", 0.0)), math.radians(desc.get("slope_direction_deg", 0.0)),
                  hm).terrain(np.float64, np)


SERVO_STEP_MAX = 0.5  # the largest servo_step ratio the replay takes (1: the edge of stability)


def servo_step(m, robot: Robot) -> np.ndarray:
    """How close each of the 24 position servos of MuJoCo model ``m`` is to the edge of a stable
    step, ``(24,)``: 1 at the edge. A joint of inertia ``I`` (its diagonal of the joint-space
    inertia at the nominal angles: its rotor's armature and the links it moves) under a servo of
    gains ``kp``, ``kv`` integrated with step ``dt`` (semi-implicit Euler, the damper explicit) is
    stable when ``c dt < 2`` and ``ω² dt² < 4 − 2 c dt`` (``ω² = kp / I``, ``c = kv / I``): the
    larger of ``c dt / 2`` and ``ω² dt² / (4 − 2 c dt)``."""
    import mujoco

    d = mujoco.MjData(m)
    d.qpos[3] = 1.0
    d.qpos[7:31] = np.asarray(robot.q_nominal, np.float64).reshape(-1)
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    inertia = np.diag(M)[6:30]
    dt = m.opt.timestep
    w2 = m.actuator_gainprm[:, 0] / inertia * dt * dt
    c = -m.actuator_biasprm[:, 2] / inertia * dt
    room = 4.0 - 2.0 * c
    return np.maximum(c / 2.0, np.where(room > 0, w2 / np.where(room > 0, room, 1.0), c / 2.0))


def auto_backend() -> str:
    return "mjx" if jax.default_backend() == "gpu" else "mujoco"


class ReplayModel:
    """The dynamic model of a robot, built once: ``mj`` (``mujoco.MjModel``), the body ids the
    25 load wrenches go to, and the jitted load function (joints at qpos 7..30, checked)."""

    def __init__(self, robot: Robot, dyn: Dynamics, heightmap=None):
        import mujoco

        from ..model.mjcf import joint_names, set_floor_heights, to_mjcf

        self.robot = robot.astype(jnp.float64) if jax.config.jax_enable_x64 else robot
        self.dyn = dyn
        self.heightmap = heightmap  # a crabgait_jax.model.terrain.HeightMap: the floor is its height field
        floor = None if heightmap is None else _floor_grid(heightmap, 0.0, 0.0)
        self.mj = mujoco.MjModel.from_xml_string(to_mjcf(robot, dyn, heightmap, None, floor))
        if heightmap is not None:
            set_floor_heights(self.mj, floor)
        self._worlds = {}
        m = self.mj
        names = ["body"] + [f"leg{i}_link{k}" for i in range(1, NUM_LEGS + 1)
                            for k in range(1, NUM_JOINTS + 1)]
        self.body_ids = np.array([m.body(n).id for n in names])
        qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in joint_names()])
        assert m.nu == NUM_LEGS * NUM_JOINTS and np.all(qadr == np.arange(7, 31))
        self.nbody = m.nbody
        self.dt = float(m.opt.timestep)
        self.servo_step = servo_step(m, robot)
        worst = int(np.argmax(self.servo_step))
        if self.servo_step[worst] > SERVO_STEP_MAX:
            from ..io.config import ConfigError

            leg, k = divmod(worst, NUM_JOINTS)
            raise ConfigError(
                f"{robot.file}: servo.kp, servo.armature, servo.timestep = {dyn.kp[k]:g}, {dyn.armature[k]:g}, "
                f"{dyn.timestep:g}: joint {k + 1}'s servo (leg {leg + 1}) is at {self.servo_step[worst]:.3g} of the "
                f"edge of a stable step (the replay takes up to {SERVO_STEP_MAX}): it cannot be integrated; lower "
                "kp or kv, add armature or shorten the timestep")
        self._mjx = None
        self._mjx_run = None
        self.xfrc_jit = jax.jit(self.xfrc)  # one compile per world count

    # the loads: xfrc_applied (W, nbody, 6) from qpos (W, 31), qvel (W, 30), current (W,)
    def xfrc(self, qpos, qvel, speed, direction):
        robot = self.robot
        dt = qpos.dtype
        R = quat_matrix(qpos[:, 3:7])
        p = qpos[:, :3]
        q = qpos[:, 7:31].reshape(-1, NUM_LEGS, NUM_JOINTS)
        v = qvel[:, :3]
        w = jnp.einsum("wij,wj->wi", R, qvel[:, 3:6])  # MuJoCo: free-joint angular velocity in B
        qd = qvel[:, 6:30].reshape(-1, NUM_LEGS, NUM_JOINTS)
        wr = body_wrenches(robot.astype(dt), R, p, q, v, w, qd, Current(speed, direction))
        out = jnp.zeros((qpos.shape[0], self.nbody, 6), dt)
        return out.at[:, self.body_ids, :3].set(wr.force).at[:, self.body_ids, 3:].set(wr.torque)

    def world_model(self, ground):
        """The MuJoCo model of one world on ``ground`` (a :class:`crabgait_jax.model.terrain.Terrain`,
        direction in G; ``None``: the level floor): the floor plane turned about G's origin onto the
        ground's plane, or the height field set to the plane plus the map (kept per ground)."""
        import mujoco

        from ..model.mjcf import set_floor_heights, to_mjcf

        if (ground is not None and ground.heights is not None) != (self.heightmap is not None):
            raise ValueError("a height map's ground replays on the ReplayModel built with that map "
                             "(ReplayModel(robot, dyn, heightmap)), a plane's on one without")
        if ground is None:
            return self.mj
        key = (float(ground.slope), float(ground.direction))
        if key not in self._worlds:
            gx, gy = plane_gradient(ground, np)
            heights = None if self.heightmap is None else _floor_grid(self.heightmap, gx, gy)
            # compiled anew (MuJoCo fixes the world body's geoms at compile time)
            m = mujoco.MjModel.from_xml_string(to_mjcf(self.robot, self.dyn, self.heightmap,
                                                       None if self.heightmap else unit_normal(gx, gy, np), heights))
            if heights is not None:
                set_floor_heights(m, heights)
            self._worlds[key] = m
        return self._worlds[key]

    def initial_qpos(self, plan: Plan) -> np.ndarray:
        """The planned start: body pose and joint angles of the first sample, ``(31,)``."""
        pose = plan.body_pose[0]
        return np.concatenate([pose[:3], rpy_quat(pose[3:]), plan.q[0].reshape(-1)])

    def mjx_model(self):
        if self._mjx is None:
            from ..model.mjcf import _import_mjx

            self._mjx = _import_mjx().put_model(self.mj)
        return self._mjx


def _ctrl_table(model: ReplayModel, plans: list[Plan], settle_s: float, n_steps: int):
    """Servo targets ``(W, n_steps, 24)`` at every physics step: the first sample's angles while
    settling, then the plan interpolated linearly, held at its last sample after its end — each
    moving no faster than its joint's speed limit (``qd_max``: a plan that needs more arrives
    late) — and how far each world's targets fall behind the plan, ``(W,)`` rad."""
    tau = np.arange(n_steps) * model.dt - settle_s
    want = np.stack([_plan_angles(pl, np.clip(tau, 0.0, pl.duration)) for pl in plans])
    return rate_limited(want, np.asarray(model.robot.qd_max, np.float64).reshape(-1) * model.dt)


def _plan_angles(plan: Plan, t) -> np.ndarray:
    """The plan's 24 joint angles interpolated linearly at times ``t (n,)`` (within its run):
    ``(n, 24)``, legs major — what the servos are asked to follow."""
    qf = plan.q.reshape(len(plan.t), -1)
    return np.stack([np.interp(t, plan.t, qf[:, j]) for j in range(qf.shape[1])], -1)


def initial_states(m, qpos0, ctrl0) -> np.ndarray:
    """MuJoCo full-physics states ``(W, size)`` of model ``m`` at rest at ``qpos0 (W, nq)`` with
    servo targets ``ctrl0 (W, nu)`` (after ``mj_forward``): the rollouts' start."""
    import mujoco

    spec = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d = mujoco.MjData(m)
    state = np.empty((qpos0.shape[0], mujoco.mj_stateSize(m, spec)))
    for w in range(qpos0.shape[0]):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos0[w]
        d.ctrl[:] = ctrl0[w]
        mujoco.mj_forward(m, d)
        mujoco.mj_getState(m, d, state[w], spec)
    return state


def _mujoco_loop(model: ReplayModel, qpos0, ctrl, speed, direction, hold, n_chunks, log, grounds):
    import mujoco
    from mujoco import rollout

    m = model.mj
    W = qpos0.shape[0]
    cspec = int(mujoco.mjtState.mjSTATE_CTRL) | int(mujoco.mjtState.mjSTATE_XFRC_APPLIED)
    nthread = max(1, min(W, os.cpu_count() or 1))
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    state = initial_states(m, qpos0, ctrl[:, 0])
    # offsets of qpos, qvel in the state vector (fields in bit order)
    o_qpos = mujoco.mj_stateSize(m, int(mujoco.mjtState.mjSTATE_TIME))
    o_qvel = o_qpos + m.nq
    xfrc_fn = model.xfrc_jit
    recs_qpos = np.empty((n_chunks + 1, W, m.nq))
    recs_touch = np.zeros((n_chunks + 1, W, NUM_LEGS))
    recs_qpos[0] = state[:, o_qpos:o_qpos + m.nq]
    ctl = np.empty((W, hold, m.nu + 6 * m.nbody))
    models = [model.world_model(g) for g in grounds]
    # MuJoCo's warnings (an unstable step: "Nan, Inf or huge value in QACC", after which it resets
    # the world) are not printed but counted: a reset shows as the world's clock going back
    warned = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(warned.append)
    t0 = state[:, 0].copy()
    try:
        return _rollout_chunks(m, rollout, nthread, models, datas, state, ctrl, ctl, cspec, hold, n_chunks,
                               xfrc_fn, speed, direction, o_qpos, o_qvel, recs_qpos, recs_touch, t0, log)
    finally:
        mujoco.set_mju_user_warning(previous)


def _rollout_chunks(m, rollout, nthread, models, datas, state, ctrl, ctl, cspec, hold, n_chunks, xfrc_fn,
                    speed, direction, o_qpos, o_qvel, recs_qpos, recs_touch, t0, log):
    """The chunks of :func:`_mujoco_loop`: records, and per world whether MuJoCo reset it."""
    W = state.shape[0]
    reset = np.zeros(W, bool)
    with rollout.Rollout(nthread=nthread) as ro:
        for c in range(n_chunks):
            x = np.asarray(xfrc_fn(jnp.asarray(state[:, o_qpos:o_qpos + m.nq]),
                                   jnp.asarray(state[:, o_qvel:o_qvel + m.nv]), speed, direction))
            ctl[:, :, :m.nu] = ctrl[:, c * hold:(c + 1) * hold]
            ctl[:, :, m.nu:] = x.reshape(W, 1, -1)
            st, sens = ro.rollout(models, datas, state, ctl, control_spec=cspec, nstep=hold)
            state = st[:, -1]
            reset |= np.abs(state[:, 0] - t0 - (c + 1) * hold * m.opt.timestep) > 0.5 * m.opt.timestep
            recs_qpos[c + 1] = state[:, o_qpos:o_qpos + m.nq]
            recs_touch[c + 1] = sens.mean(1)
            if log and (c + 1) % max(1, n_chunks // 10) == 0:
                log(c + 1, n_chunks)
    recs_qpos[:, reset] = np.nan  # judged as diverged
    return recs_qpos, recs_touch


def _mjx_program(model: ReplayModel):
    """The MJX replay as one jitted program (built once per model; compiled once per shape):
    ``(qpos0 (W, 31), ctrl (n_chunks, hold, W, 24), speed (W,), direction (W,))`` → records
    ``qpos (n_chunks, W, 31)`` and ``touch (n_chunks, W, 6)`` (mean over each chunk), and the
    initial ``qpos`` after ``mjx.forward``."""
    if model._mjx_run is not None:
        return model._mjx_run
    from ..model.mjcf import _import_mjx

    mjx_mod = _import_mjx()
    mx = model.mjx_model()
    d0 = mjx_mod.make_data(mx)
    dtype = d0.qpos.dtype

    def init(qp, c0):
        return mjx_mod.forward(mx, d0.replace(qpos=qp.astype(dtype), ctrl=c0.astype(dtype)))

    def run(qpos0, ctrl_c, sp, dr):
        data = jax.vmap(init)(qpos0.astype(dtype), ctrl_c[0, 0])
        first = data.qpos

        def chunk(data, ctrl_h):
            x = model.xfrc(data.qpos, data.qvel, sp.astype(dtype), dr.astype(dtype)).astype(dtype)
            data = data.replace(xfrc_applied=x)

            def step(data, u):
                data = jax.vmap(mjx_mod.step, in_axes=(None, 0))(mx, data.replace(ctrl=u.astype(dtype)))
                return data, data.sensordata

            data, sens = jax.lax.scan(step, data, ctrl_h)
            return data, (data.qpos, jnp.mean(sens, 0))

        _, recs = jax.lax.scan(chunk, data, ctrl_c)
        return first, recs

    model._mjx_run = jax.jit(run)
    return model._mjx_run


MJX_CPU_WORLDS = 16  # worlds per MJX call on CPU (see _mjx_loop)


def _mjx_loop(model: ReplayModel, qpos0, ctrl, speed, direction, hold, n_chunks, log, grounds):
    """All worlds through one compiled MJX program. On a GPU in one call; on CPU in groups of
    :data:`MJX_CPU_WORLDS` (the last padded by repeating a world, so every call has one shape):
    XLA CPU (jaxlib 0.10.2) stalled — every thread idle, the result never ready — running this
    program on 64 and on 256 worlds at once (measured twice each; 1, 16 and 32 worlds run), and
    per world-step a group of 16 costs what a group of 32 does (≈ 0.2 ms, measured)."""
    W, nu = qpos0.shape[0], model.mj.nu
    if any(g is not None for g in grounds):
        raise ValueError("the MJX replay runs on the level floor only; replay terrain with backend='mujoco'")
    run = _mjx_program(model)
    group = W if jax.default_backend() != "cpu" else min(W, MJX_CPU_WORLDS)
    outs = []
    for lo in range(0, W, group):
        idx = pad_index(lo, group, W)
        ctrl_c = np.transpose(ctrl[idx, :n_chunks * hold].reshape(group, n_chunks, hold, nu), (1, 2, 0, 3))
        with jax.numpy_rank_promotion("allow"):  # MJX's own code broadcasts implicitly
            q0, (qp, touch) = run(jnp.asarray(qpos0[idx]), jnp.asarray(ctrl_c),
                                  jnp.asarray(speed[idx]), jnp.asarray(direction[idx]))
        n = min(group, W - lo)
        outs.append([np.concatenate([np.asarray(a, np.float64)[None], np.asarray(b, np.float64)])[:, :n]
                     for a, b in ((q0, qp), (np.zeros_like(touch[0]), touch))])
        if log:
            log(lo + n, W)
    return tuple(np.concatenate([o[i] for o in outs], 1) for i in range(2))


@jax.jit
def _feet_in_body(robot: Robot, qpos):
    """The feet in B ``(..., 6, 3)`` of records ``qpos (..., 31)`` (non-finite joints as 0): one
    compiled program for every world's records (op by op, the FK of one world took ≈ 50 ms)."""
    from ..model.kinematics import foot_positions

    q = qpos[..., 7:31].reshape(qpos.shape[:-1] + (NUM_LEGS, NUM_JOINTS))
    return foot_positions(robot, jnp.where(jnp.isfinite(q), q, 0.0).astype(robot.dh_a.dtype))


def _verdicts(model: ReplayModel, plan: Plan, qpos, touch, settle_s, hold, tip_angle, feet_b=None):
    """Per-world outputs from its records ``qpos (N+1, 31)``, ``touch (N+1, 6)`` (``feet_b (N+1,
    6, 3)``: the feet in B of the records, from :func:`_feet_in_body`; computed here if not
    given)."""
    robot = model.robot
    if feet_b is None:
        feet_b = _feet_in_body(robot, jnp.asarray(qpos))
    h = model.dt * hold
    tau = np.arange(qpos.shape[0]) * h - settle_s  # record times on the plan's clock
    live = tau <= plan.duration + 1e-9
    qpos, touch, tau = qpos[live], touch[live], tau[live]
    finite = bool(np.isfinite(qpos).all() and np.isfinite(touch).all())
    weight = float(robot.total_mass) * float(robot.gravity)
    qpos = np.where(np.isfinite(qpos), qpos, 0.0)  # (judged as diverged below)
    qpos[:, 3:7] = np.where(np.linalg.norm(qpos[:, 3:7], axis=-1, keepdims=True) > 0, qpos[:, 3:7], [1, 0, 0, 0])
    touch = np.where(np.isfinite(touch), touch, 0.0)
    R = quat_matrix(qpos[:, 3:7], np)
    rpy = matrix_rpy(R, np)
    p = qpos[:, :3]
    feet_b = np.asarray(feet_b, np.float64)[live]
    feet = np.einsum("nij,nkj->nki", R, feet_b) + p[:, None, :]
    half = np.asarray(robot.body_size, np.float64) / 2
    ground = plan.ground
    if ground is None:
        hull_low = p[:, 2] - np.abs(R[:, 2, :]) @ half
        tipped_t = (np.abs(rpy[:, 0]) > tip_angle) | (np.abs(rpy[:, 1]) > tip_angle) | (hull_low < HULL_CONTACT)
    else:  # the hull's corners above the ground under them; tipped: tilted from gravity beyond the plan's tilt
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T * half  # (8, 3)
        corners = np.einsum("nij,cj->nci", R, signs) + p[:, None, :]
        hull_low = np.min(corners[..., 2] - height(ground, corners[..., 0], corners[..., 1], np), -1)
        planned = quat_matrix(rpy_quat(plan.body_pose[:, 3:]), np)
        tilt_plan = float(np.arccos(np.clip(planned[:, 2, 2], -1.0, 1.0)).max())
        tilt_sim = np.arccos(np.clip(R[:, 2, 2], -1.0, 1.0))
        tipped_t = (tilt_sim > tilt_plan + tip_angle) | (hull_low < HULL_CONTACT)
    # the plan's samples: nearest record
    k_rec = np.clip(np.rint((plan.t + settle_s) / h).astype(int), 0, len(tau) - 1)
    # slip: per leg, over every interval the plan has it standing (on the record clock)
    run = tau >= 0
    k_of = np.clip(np.searchsorted(plan.t, tau, side="right") - 1, 0, len(plan.t) - 1)
    stand = plan.contact[k_of] & run[:, None]
    slip = np.zeros(NUM_LEGS)
    dims = 2 if ground is None else 3
    for leg in range(NUM_LEGS):
        s = stand[:, leg]
        starts = np.flatnonzero(s & ~np.r_[False, s[:-1]])
        ends = np.flatnonzero(s & ~np.r_[s[1:], False])
        for a, b in zip(starts, ends):  # horizontal drift on the level floor, along the ground on terrain
            d = np.linalg.norm(feet[a:b + 1, leg, :dims] - feet[a, leg, :dims], axis=-1)
            slip[leg] = max(slip[leg], float(d.max()))
    # errors at the plan's samples
    Rp = quat_matrix(rpy_quat(plan.body_pose[:, 3:]), np)
    Rs = R[k_rec]
    rel = np.einsum("kji,kjl->kil", Rp, Rs)
    ang = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0))
    body_pose = np.concatenate([p[k_rec], rpy[k_rec]], -1)
    body_pose[:, 5] = plan.body_pose[:, 5] + _wrap(body_pose[:, 5] - plan.body_pose[:, 5])
    body_err = float(np.linalg.norm(p[k_rec] - plan.body_pose[:, :3], axis=-1).max())
    # the joints' tracking error: the simulated angles against the plan at every record of the run
    on = tau >= 0
    joint_err = float(np.abs(qpos[on, 7:31] - _plan_angles(plan, tau[on])).max(initial=0.0))
    speed = np.linalg.norm(np.diff(p, axis=0), axis=-1) / h if len(p) > 1 else np.zeros(1)  # between records
    diverged = ((not finite) or float(np.sum(touch, 1).max()) > DIVERGED_LOAD * weight
                or float(speed.max()) > DIVERGED_SPEED)
    return {
        "diverged": np.bool_(diverged),
        "t": plan.t, "body_pose": body_pose, "body_pose_plan": plan.body_pose,
        "feet_ground": feet[k_rec], "feet_ground_plan": plan.feet_ground,
        "contact_plan": plan.contact, "contact_force": touch[k_rec],
        "tipped": np.bool_(tipped_t.any()), "slip_max": np.float64(slip.max()),
        "slip_per_leg": slip,
        "body_error_max": np.float64(body_err),
        "attitude_error_max": np.float64(ang.max()),
        "joint_error_max": np.float64(joint_err),
        "roll_pitch_max": np.float64(np.abs(rpy[:, :2]).max()),
        "hull_clearance_min": np.float64(hull_low.min()),
        "record_t": tau, "record_body_pose": np.concatenate([p, rpy], -1),
        "record_contact_force": touch,
    }


def outcome(v: dict, slip_limit: float = SLIP_LIMIT) -> str:
    """One replay's outcome (see the module docstring) from its verdicts ``v``."""
    if v["diverged"]:
        return "diverged"
    if v["tipped"]:
        return "tipped"
    if v["slip_max"] > slip_limit:
        return "slipped"
    if (v["body_error_max"] > LAG_DISTANCE or v["attitude_error_max"] > LAG_ANGLE
            or v.get("joint_error_max", 0.0) > LAG_JOINT):
        return "lagged"
    return "stable"


def _wrap(x):
    return (x + np.pi) % (2 * np.pi) - np.pi


def replay(model: ReplayModel, plans: list[Plan], backend: str = "auto", settle_s: float = 1.0,
           hold_steps: int = HOLD_STEPS, tip_angle: float = TIP_ANGLE, log=None) -> list[dict]:
    """Replay ``plans`` (one world each, all in one batch) on ``backend``; a dict of outputs per
    world (see the module docstring; ``t``, ``body_pose``, ``body_pose_plan``, ``feet_ground``,
    ``contact_force``, ``tipped``, ``slip_max``, ``body_error_max``, ``attitude_error_max`` …).

    Worlds of different durations run together; each is judged over its own run."""
    if backend not in BACKENDS:
        raise ValueError(f"backend = {backend!r}: expected one of {list(BACKENDS)}")
    if backend == "auto":
        backend = auto_backend()
    if not plans:
        raise ValueError("replay needs at least one plan")
    hold = int(hold_steps)
    h = model.dt * hold
    n_chunks = int(math.ceil((settle_s + max(p.duration for p in plans)) / h)) + 1
    ctrl, lag = _ctrl_table(model, plans, settle_s, n_chunks * hold)
    qpos0 = np.stack([model.initial_qpos(p) for p in plans])
    speed = np.array([p.current_speed for p in plans])
    direction = np.array([p.current_direction for p in plans])
    loop = _mujoco_loop if backend == "mujoco" else _mjx_loop
    qpos, touch = loop(model, qpos0, ctrl, speed, direction, hold, n_chunks, log, [p.ground for p in plans])
    out = []
    feet_b = np.asarray(_feet_in_body(model.robot, jnp.asarray(qpos)))  # (N+1, W, 6, 3)
    for w, pl in enumerate(plans):
        v = _verdicts(model, pl, qpos[:, w], touch[:, w], settle_s, hold, tip_angle, feet_b[:, w])
        v["target_lag_max"] = np.float64(lag[w])
        v["outcome"] = outcome(v)
        v["backend"] = backend
        out.append(v)
    return out
