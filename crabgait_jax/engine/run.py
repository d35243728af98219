"""Runs: lists of segments with transitions through the shared control variables (Fig 5, 7).

Every gait shares the state ``(φ, χ, ψ, body position, P_last)``: the held posture, the walking
pose and the foot positions reached last. A segment starts where the previous one ended, so any
gait may follow any other at a cycle boundary and body pose, feet and joint angles are continuous.
When a segment asks for another posture, body height or rotation centre than the state holds, a
posture phase of one period T (all feet down, eq 6 blend, eq 16) is inserted first.

The first walking segment starts in its steady state; a run that starts with a posture segment
starts from the nominal stance. Sample times are uniform within each segment (``samples_per_phase``
per phase) and the run ends with one sample at its final time.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..gait.gaits import Schedule, get_schedule, gait_names
from ..compile.options import ONE_CALL
from ..compile.kernel_store import stored_jit
from ..model.loads import Current
from ..engine.pipeline import motion_direction, sample_friction_torque, sample_margins
from ..gait.posture import body_pose_vector, cosine_blend, feet_in_body
from ..model.robot import Robot
from ..model.terrain import height, support_gradient, tilt
from ..gait.trajectory import (GaitParams, cycle_kinematics, cycle_tables, nominal_footprint,
                         solve_trajectory_ik)

__all__ = ["Segment", "RunResult", "simulate_run", "unreachable_report", "save_run_npz", "load_run_npz",
           "NPZ_FIELDS"]

NPZ_FIELDS = ("t", "gait", "segment", "phase", "contact", "feet_body", "feet_ground", "body_pose", "q",
              "reachable", "ik_residual", "com_ground", "ssm", "ssm_fluid", "nesm", "force_angle",
              "longitudinal", "nesm_fluid")
# written by this version, not required of a run .npz (earlier runs do not have them)
OPTIONAL_FIELDS = ("mu_required", "torque_ratio", "mu_optimal", "mu_stiffness", "friction_torque_ok", "body_velocity")


@dataclasses.dataclass(frozen=True)
class Segment:
    """One segment of a run. ``kind``: ``"walk"`` (``cycles`` cycles of ``gait``/``motion``) or
    ``"posture"`` (one period T from the current posture to ``params.posture`` about
    ``params.centre``, all feet down). ``params`` holds scalar :class:`GaitParams`."""

    kind: str
    params: GaitParams
    gait: str = ""
    motion: str = "straight"
    cycles: int = 1


@dataclasses.dataclass
class RunResult:
    """Samples of a run as NumPy arrays (K samples); see :func:`simulate_run`."""

    arrays: dict
    gait_names: list
    segments: list

    def __getitem__(self, k):
        return self.arrays[k]


def _walk_cycle(robot, schedule: Schedule, params, n, walk_xy, walk_yaw, feet, steady, terrain=None,
                attitude="level"):
    # ``steady`` (a bool as data): from the steady-state footprint, not ``feet`` — the run's
    # first cycle and the others are then one program (each compiles in ≈ 2 s)
    return cycle_kinematics(robot, schedule, params, n, walk_xy, walk_yaw, feet, steady, terrain, attitude)


def _posture_phase(n, period, walk_xy, walk_yaw, h0, h1, p0, p1, c0, c1, feet):
    """One posture phase: every component blends with eq 6 (n = 1) from state 0 to 1 over T."""
    u = jnp.arange(n, dtype=period.dtype) / n
    w = cosine_blend(u)
    h = h0 + w * (h1 - h0)
    post = p0[None] + w[:, None] * (p1 - p0)[None]
    cen = c0[None] + w[:, None] * (c1 - c0)[None]
    xy = jnp.broadcast_to(walk_xy, (n, 2))
    yaw = jnp.broadcast_to(walk_yaw, (n,))
    fg = jnp.broadcast_to(feet, (n, 6, 3))
    return dict(feet_ground=fg, feet_body=feet_in_body(fg, xy, yaw, h, post, cen),
                body_pose=body_pose_vector(xy, yaw, h, post, cen), t=u * period)


# called once or a few times per run on one run's samples: compiled for a quick compile
_walk_cycle = stored_jit(_walk_cycle, static_argnames=("schedule", "n", "attitude"), compiler_options=ONE_CALL)
_posture_phase = stored_jit(_posture_phase, static_argnames=("n",), compiler_options=ONE_CALL)


def simulate_run(robot: Robot, segments: list[Segment], samples_per_phase: int = 16,
                 cur: Current | None = None, ik: str = "auto", gaits_path=None, terrain=None,
                 attitude: str = "level") -> RunResult:
    """Simulate a run. Returns :class:`RunResult` with arrays ``t (K,)``, ``gait (K,)`` (index into
    ``gait_names``, −1 for posture phases), ``segment (K,)``, ``phase (K,)`` (−1 posture),
    ``contact (K, 6)``, ``feet_body``/``feet_ground (K, 6, 3)``, ``body_pose (K, 6)``,
    ``q (K, 6, 4)``, ``reachable``/``ik_residual (K, 6)``, ``com_ground (K, 3)`` and the margins
    ``ssm``, ``ssm_fluid``, ``nesm``, ``force_angle``, ``longitudinal``, ``nesm_fluid (K,)``, and
    the contact verdict's ``mu_required (K,)`` (the friction the standing feet need) and
    ``torque_ratio (K,)`` (the largest |τ| / τ_max) under the stiffness-weighted contact forces,
    ``mu_optimal (K,)``, the least friction any balancing distribution needs (``inf``: it
    tips; :func:`crabgait_jax.engine.pipeline.sample_margins`), and ``friction_torque_ok (K,)``,
    whether some balancing distribution holds within the friction and the torque limits together
    (:func:`crabgait_jax.engine.pipeline.sample_friction_torque`).

    ``terrain`` (a :class:`crabgait_jax.model.terrain.Terrain` of scalars, its direction in G;
    ``None``: the level floor z = 0) and ``attitude`` (``"level"`` or ``"follow"``): the ground
    the run walks on (:func:`crabgait_jax.trajectory.cycle_kinematics_soa`); posture phases hold
    the body height above the ground under the walking frame and, with ``"follow"``, the tilt of
    the ground under the feet.
    """
    if not segments:
        raise ValueError("a run needs at least one segment")
    names = gait_names(gaits_path)
    dtype = segments[0].params.period.dtype
    cur = cur or Current(np.zeros((), dtype), np.zeros((), dtype))
    # strongly typed in the run's dtype: a weak-typed scalar (``jnp.asarray(1.0)``) would send the
    # programs below to a plain ``jax.jit`` at full optimisation (34 s to compile the margins, 10 s here)
    cur = Current(np.asarray(cur.speed, dtype), np.asarray(cur.direction, dtype))
    b = _RunBuilder(robot, segments[0], samples_per_phase, gaits_path, terrain, attitude)
    for si, seg in enumerate(segments):
        prm = seg.params
        if seg.kind == "posture":
            b.posture_to(si, prm)
            continue
        if seg.kind != "walk":
            raise ValueError(f"segments[{si + 1}].kind = {seg.kind!r}: expected 'walk' or 'posture'")
        b.walk(si, seg, names.index(seg.gait))
    b.end(len(segments) - 1)
    arr = {k: np.concatenate([c[k] for c in b.chunks]) for k in b.chunks[0]}
    res = _in_calls(lambda fb, q0: _trajectory_ik(robot, fb, ik, q0), [arr["feet_body"]],
                    carry=(robot.q_nominal.astype(dtype), lambda r: r.q[-1]))
    arr["q"] = np.asarray(res.q)
    arr["reachable"] = np.asarray(res.reachable)
    arr["ik_residual"] = np.asarray(res.residual)
    arr["body_velocity"] = body_velocity(arr["t"], arr["body_pose"])
    m = _in_calls(lambda q, pose, feet, on, d, v: _margins(robot, q, pose, feet, on, cur, d, v, b.terrain),
                  [arr["q"], arr["body_pose"], arr["feet_ground"], arr["contact"], np.concatenate(b.dirs),
                   arr["body_velocity"]])
    arr.update({k: np.asarray(v) for k, v in m.items()})
    arr["friction_torque_ok"] = _friction_torque_ok(robot, arr, cur, b.terrain)
    return RunResult(arr, names, segments)


class _RunBuilder:
    """The samples of a run, segment after segment, and the state the segments share (walking
    frame, body height, posture, rotation centre, the feet on the ground): host arrays and NumPy
    arithmetic between the stored programs (an eager jnp operation compiles a small program of
    its own in every process, ≈ 15 ms each)."""

    def __init__(self, robot: Robot, first: Segment, n: int, gaits_path, terrain=None, attitude="level"):
        self.robot, self.n, self.gaits_path = robot, n, gaits_path
        self.dtype = first.params.period.dtype
        self.terrain, self.attitude = terrain, attitude
        # the host's copy, for the posture phases' NumPy arithmetic
        self.ground = None if terrain is None else jax.tree.map(np.asarray, terrain)
        zeros = lambda *shape: np.zeros(shape, self.dtype)  # noqa: E731
        p0 = first.params
        self.state = dict(xy=zeros(2), yaw=zeros(), h=p0.body_height,
                          posture=p0.posture if first.kind == "walk" else zeros(6), centre=p0.centre)
        if first.kind == "walk":
            kin0 = _walk_cycle(robot, get_schedule(first.gait, first.motion, gaits_path), p0, n,
                               self.state["xy"], self.state["yaw"], zeros(6, 3), np.True_, terrain, attitude)
            feet0 = np.array(kin0["feet_ground"])[0]
        else:
            feet0 = np.array(nominal_footprint(robot).astype(self.dtype))
        feet0[:, 2] = 0.0 if self.ground is None else height(self.ground, feet0[:, 0], feet0[:, 1], np)
        self.state["feet"] = feet0
        self.chunks, self.dirs, self.t0 = [], [], 0.0

    def _on_ground(self, xy, yaw, posture0, posture1):
        """The ground under a posture phase at walking pose ``xy``, ``yaw`` with the feet at the
        state's: its height under the walking frame (0 on the level floor) and the postures
        ``posture0``, ``posture1`` with the tilt of the feet's ground added (``"follow"``); the
        values as given on the level floor (no eager device operation: each compiles a program)."""
        if self.ground is None:
            return None, posture0, posture1
        g = self.ground
        xy = np.asarray(xy, np.float64)
        h = height(g, xy[0], xy[1], np).astype(self.dtype)
        if self.attitude != "follow":
            return h, posture0, posture1
        feet = np.asarray(self.state["feet"], np.float64)
        gx, gy = support_gradient(g, feet[:, 0], feet[:, 1], axis=0, xp=np)
        roll, pitch = tilt(gx, gy, float(yaw) + float(np.asarray(posture1)[2]), np)
        add = np.array([roll, pitch, 0, 0, 0, 0])
        return h, (np.asarray(posture0) + add).astype(self.dtype), (np.asarray(posture1) + add).astype(self.dtype)

    @staticmethod
    def _above(h, g):
        """A body height ``h`` above the ground's height ``g`` (``None``: the level floor, ``h``)."""
        return h if g is None else np.asarray(h) + g

    def emit(self, kin, gait_idx, seg_idx, phase, contact, direction):
        k = kin["t"].shape[0]
        self.chunks.append(dict(t=np.asarray(kin["t"]) + self.t0, gait=np.full(k, gait_idx),
                                segment=np.full(k, seg_idx), phase=phase, contact=contact,
                                feet_ground=np.asarray(kin["feet_ground"]),
                                feet_body=np.asarray(kin["feet_body"]),
                                body_pose=np.asarray(kin["body_pose"])))
        self.dirs.append(np.broadcast_to(np.asarray(direction), (k, 2)))

    def posture_to(self, seg_idx, prm):
        """A one-period posture phase from the state's posture, height and centre to ``prm``'s."""
        st, n = self.state, self.n
        g, p0, p1 = self._on_ground(st["xy"], st["yaw"], st["posture"], prm.posture)
        kin = _posture_phase(n, prm.period, st["xy"], st["yaw"], self._above(st["h"], g),
                             self._above(prm.body_height, g), p0, p1, st["centre"], prm.centre, st["feet"])
        heading = np.array([np.cos(float(st["yaw"])), np.sin(float(st["yaw"]))])
        self.emit(kin, -1, seg_idx, np.full(n, -1), np.ones((n, 6), bool), heading)
        self.t0 += float(prm.period)
        st.update(h=prm.body_height, posture=prm.posture, centre=prm.centre)

    def walk(self, seg_idx, seg: Segment, gait_idx: int):
        """A walking segment's cycles, after a posture phase where its height, posture or centre
        differ from the state's (the transition through the shared control variables)."""
        st, prm, n = self.state, seg.params, self.n
        changed = any(not np.allclose(np.asarray(st[k]), np.asarray(v), atol=1e-12)
                      for k, v in (("h", prm.body_height), ("posture", prm.posture),
                                   ("centre", prm.centre)))
        if changed:
            self.posture_to(seg_idx, prm)
        sched = get_schedule(seg.gait, seg.motion, self.gaits_path)
        tabs = cycle_tables(sched, n)
        for _ in range(seg.cycles):
            kin = _walk_cycle(self.robot, sched, prm, n, st["xy"], st["yaw"], st["feet"], np.False_, self.terrain,
                              self.attitude)
            direction = np.asarray(_direction(prm, np.asarray(kin["body_pose"])[:, 5]
                                              - np.asarray(prm.posture)[2]))
            self.emit(kin, gait_idx, seg_idx, tabs.phase.copy(), tabs.contact.copy(), direction)
            self.t0 += float(prm.period) * sched.num_phases
            st.update(xy=kin["walk_xy"], yaw=kin["walk_yaw"], feet=kin["feet"])

    def end(self, seg_idx):
        """The final sample: every foot down, the state reached."""
        st = self.state
        g, p0, p1 = self._on_ground(st["xy"], st["yaw"], st["posture"], st["posture"])
        h = self._above(st["h"], g)
        end = _posture_phase(1, np.ones((), self.dtype), st["xy"], st["yaw"], h, h, p0, p1, st["centre"],
                             st["centre"], st["feet"])
        self.emit(end, self.chunks[-1]["gait"][-1], seg_idx, np.full(1, self.chunks[-1]["phase"][-1]),
                  np.ones((1, 6), bool), self.dirs[-1][-1])


RUN_CALL = 128  # samples per call of a run's per-sample programs (the IK, the margins)


def _in_calls(fn, arrays, size: int = RUN_CALL, carry=None):
    """``fn(*arrays)`` for arrays of ``K`` samples along their first axis, in calls of ``size``
    (the last padded with copies of the last sample, its padding dropped): one compiled program for
    runs of any length, memory bounded by ``size``. ``carry = (first, next_of)``: ``fn`` also takes
    a state, ``first`` for the first call and ``next_of(out)`` of the previous call's output cut
    to its real samples (the IK's warm start) for each next. Returns ``fn``'s output pytree,
    ``K`` along each leaf's first axis, as NumPy."""
    from ..model.batching import pad_index

    K = len(arrays[0])
    outs, state = [], None if carry is None else carry[0]
    for lo in range(0, K, size):
        idx = pad_index(lo, size, K)
        out = fn(*(a[idx] for a in arrays), *(() if carry is None else (state,)))
        out = jax.tree.map(lambda v: np.asarray(v)[:min(size, K - lo)], out)
        if carry is not None:
            state = carry[1](out)
        outs.append(out)
    return jax.tree.map(lambda *v: np.concatenate(v), *outs)


# one compiled program each instead of dozens of op-by-op dispatches (each compiled on its first
# use in every process: ≈ 2 s of a run's wall time)
def _margins(robot, q, pose, feet, contact, cur, direction, velocity, terrain=None):
    return sample_margins(robot, q, pose, feet, contact, _per_sample(cur, q.shape[0]), direction, friction=True,
                          terrain=terrain, body_velocity=velocity)


def body_velocity(t, body_pose):
    """The body's horizontal velocity ``(K, 2)`` in G at a run's samples ``t (K,)``, ``body_pose
    (K, 6)``: central differences of its position (one-sided at the run's ends; zero for a run
    of one sample), as the kernel takes them along its cycle."""
    t, xy = np.asarray(t, np.float64), np.asarray(body_pose)[:, :2]
    if len(t) < 2:
        return np.zeros_like(xy)
    return np.gradient(xy.astype(np.float64), t, axis=0).astype(xy.dtype)


def _per_sample(cur, K):
    """The run's current ``cur`` (scalars) as ``(K,)`` arrays."""
    return Current(jnp.broadcast_to(cur.speed, (K,)), jnp.broadcast_to(cur.direction, (K,)))


def _friction_torque_ok(robot, arr, cur, terrain):
    """``friction_torque_ok (K,)`` of a run's samples: True where the stiffness forces meet both
    limits themselves (``mu_stiffness ≤ μ``, ``torque_ratio ≤ 1``), else whether some other
    distribution does (:func:`crabgait_jax.engine.pipeline.sample_friction_torque`, on those
    samples only)."""
    ok = (arr["mu_stiffness"] <= float(robot.friction)) & (arr["torque_ratio"] <= 1.0)
    rest = np.flatnonzero(~ok)
    if rest.size:
        keys = ("q", "body_pose", "feet_ground", "contact", "body_velocity")
        ok[rest] = _in_calls(lambda q, pose, feet, on, v: _together(robot, q, pose, feet, on, cur, v, terrain),
                             [arr[k][rest] for k in keys])
    return ok


def _together(robot, q, pose, feet, contact, cur, velocity, terrain=None):
    return sample_friction_torque(robot, q, pose, feet, contact, _per_sample(cur, q.shape[0]), terrain, velocity)


_together = stored_jit(_together, compiler_options=ONE_CALL)
_direction = stored_jit(motion_direction, compiler_options=ONE_CALL)
_trajectory_ik = stored_jit(solve_trajectory_ik, static_argnames=("method",), compiler_options=ONE_CALL)
_margins = stored_jit(_margins, compiler_options=ONE_CALL)


def unreachable_report(robot: Robot, result: RunResult, limit: int = 3) -> list[str]:
    """Human lines naming leg and time for every unreachable sample group (first ``limit``);
    ``result`` a :class:`RunResult` or a run's arrays (:func:`load_run_npz`)."""
    reach = result["reachable"]
    bad = np.argwhere(~reach)
    lines = []
    for leg in range(6):
        ks = bad[bad[:, 1] == leg, 0]
        if ks.size:
            k = ks[0]
            lines.append(f"leg {leg + 1} ({robot.leg_names[leg]}) unreachable at t = "
                         f"{result['t'][k]:.3f} s (and {ks.size - 1} more samples); IK residual "
                         f"{result['ik_residual'][k, leg]:.3g} m, target in B "
                         f"{np.round(result['feet_body'][k, leg], 3).tolist()}")
    return lines[:limit] if limit else lines


def save_run_npz(path, robot: Robot, result: RunResult, config: dict):
    """Write a run as the ``crabgait simulate`` ``.npz`` (plain arrays, JSON ``meta``; no pickle),
    atomically."""
    from pathlib import Path

    from ..io import atomic as _atomic
    from ..io.provenance import provenance, to_json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {k: result.arrays[k] for k in NPZ_FIELDS + OPTIONAL_FIELDS if k in result.arrays}
    payload["gait_names"] = np.array(result.gait_names)
    payload["leg_names"] = np.array(robot.leg_names)
    payload["meta"] = np.array(to_json(provenance(config)))
    _atomic.savez(path, **payload)


def load_run_npz(path) -> dict:
    """Read a ``crabgait simulate`` run file back as a dict of arrays (``meta`` as a dict).

    Never loads pickles. Anything that is not such a file — missing, a directory, not a zip,
    truncated, holding object arrays, a sweep's ``results.npz``, missing run arrays or with
    arrays of the wrong shape — is one :class:`~crabgait_jax.io.config.ConfigError` line naming the
    file and what is wrong.
    """
    import json
    import zipfile
    from pathlib import Path

    from ..io.config import ConfigError

    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path}: no such file")
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, expected a run .npz written by crabgait simulate")
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise ConfigError(f"{path}: cannot be read ({e.strerror or e})") from None
    if head != b"PK\x03\x04":  # every .npz is a zip archive
        raise ConfigError(f"{path}: not a readable .npz (not a zip archive); expected a run written "
                          "by crabgait simulate")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except ConfigError:
        raise
    except ValueError as e:
        if "pickle" in str(e):
            raise ConfigError(f"{path}: holds object arrays (pickles), which are never loaded") from None
        raise ConfigError(f"{path}: not a run .npz ({str(e).splitlines()[0]})") from None
    except (zipfile.BadZipFile, EOFError, OSError) as e:
        raise ConfigError(f"{path}: not a readable .npz (truncated or not a zip archive: "
                          f"{str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    if "heatmap" in arrays or ("feasible" in arrays and "t" not in arrays):
        raise ConfigError(f"{path}: is a sweep's results.npz, not a run written by crabgait simulate "
                          "(a sweep's plots are in its heatmaps/ and pareto.png)")
    missing = [k for k in (*NPZ_FIELDS, "gait_names") if k not in arrays]
    if missing:
        raise ConfigError(f"{path}: not a run written by crabgait simulate (missing arrays {missing})")
    K = arrays["t"].shape[0] if arrays["t"].ndim == 1 else -1
    shapes = {"t": (K,), "contact": (K, 6), "feet_ground": (K, 6, 3), "body_pose": (K, 6),
              "q": (K, 6, 4), "ssm": (K,)}
    for k, shp in shapes.items():
        if K < 1 or arrays[k].shape != shp:
            raise ConfigError(f"{path}: array {k!r} has shape {arrays[k].shape}, expected {shp} "
                              "for a run of K samples")
    for k in ("t", "feet_ground", "body_pose", "q"):
        if arrays[k].dtype.kind not in "fiu":
            raise ConfigError(f"{path}: array {k!r} has dtype {arrays[k].dtype}, expected numbers")
    try:
        arrays["meta"] = json.loads(str(arrays.get("meta", "{}")))
    except json.JSONDecodeError:
        raise ConfigError(f"{path}: its 'meta' entry is not JSON") from None
    return arrays
