"""What a finished sweep reports: the best feasible set per gait, the table the CLI prints, and
the maps it draws (heatmaps, Pareto front)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..engine.kernel import METRIC_INFO
from ..engine.params import axis_label
from ..model.servo import LAG_LIMIT

if TYPE_CHECKING:
    from .config import SweepConfig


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
    entry.update({k: float(m[k][j]) for k in _BEST_METRICS if k in m})
    entry["index"] = gi * cfg.per_gait + j
    return entry


# what the best table reports of each gait's best set
_BEST_METRICS = ("speed", "ssm_min", "ssm_fluid_min", "nesm_min", "force_angle_min", "joint_speed_max",
                 "nesm_fluid_min", "mu_required_max", "torque_ratio_max", "joint_lag_max")
# the contact verdict's maps: lower is better, the least over the other axes among the reachable
# sets, the contour at the limit (the robot's friction; 1 for the torques; 5° for the lag)
_CONTACT_MAPS = ("mu_required_max", "torque_ratio_max", "joint_lag_max")


def margins_feasible(m: dict) -> np.ndarray:
    """The paper's verdict of stored metrics ``m`` (``verdict = "margins"``: reachable, within the
    joint and speed limits, ``ssm_min`` and ``ssm_fluid_min`` above 0), in NumPy."""
    from ..engine.pipeline import feasible

    return np.asarray(feasible({k: np.asarray(v) for k, v in m.items()}, "margins", None, xp=np))


_FRONT_IN_MAPS = 4.5  # the Pareto front's drawing in heatmaps (measured on the default sweep)


def write_plots(cfg: SweepConfig, store, out: Path, workers=None, metrics: dict | None = None,
                friction: float | None = None):
    """Heatmaps of every margin over each pair of grid axes per gait (the best over the other
    axes, infeasible cells grey), of the friction the feet need, the torque ratio and the servo
    lag (the least over the other axes, unreachable cells grey, the contour at ``friction``, at 1
    and at 5°) and the
    Pareto fronts, read from the results store one gait at
    a time (``metrics``: ``{gait: {metric: (M,)}}`` already read from it, as the sweep has them
    for results.npz). ``workers``: a :class:`crabgait_jax.viz.plot_worker.PlotWorkers` to draw them
    on (the maps split between its processes, the front with the first share), else drawn here."""
    if friction is None:  # the robot's own
        from ..model.dynamics import load_dynamics

        friction = load_dynamics(cfg.robot).friction
    hm = out / "heatmaps"
    jobs = []
    hm.mkdir(exist_ok=True)
    grid_axes = [a for a in cfg.axes if a.values is not None and len(a.values) > 1] \
        if cfg.sampling == "grid" else []
    margins = ("ssm_fluid_min", "ssm_min", "nesm_min", "nesm_fluid_min", "force_angle_min")
    groups = {}
    for gi, g in enumerate(cfg.gaits):
        m = metrics[g] if metrics is not None else store.read_gait(
            gi, ("feasible", "speed", "reachable") + margins + _CONTACT_MAPS)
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
                def job(mname, best, ok, title, **kw):  # one map: rows axis j, columns axis i
                    z = np.moveaxis(best, 0, 1) if ax_i < ax_j else best
                    okz = np.moveaxis(ok, 0, 1) if ax_i < ax_j else ok
                    jobs.append(dict(
                        path=hm / f"{g}_{mname}_{grid_axes[i].name}_vs_{grid_axes[j].name}.png",
                        x=np.asarray(grid_axes[i].values), y=np.asarray(grid_axes[j].values), z=z,
                        xlabel=axis_label(grid_axes[i].name), ylabel=axis_label(grid_axes[j].name),
                        title=title, mask=okz, zlabel=f"{mname} [{METRIC_INFO[mname][0]}]", **kw))

                for mname in margins:
                    v = np.asarray(m[mname]).reshape(shape)
                    vm = np.where(feas, v, -np.inf)
                    best = np.max(vm, axis=other) if other else vm
                    ok = np.isfinite(best)
                    job(mname, np.where(ok, best, np.max(v, axis=other) if other else v), ok,
                        f"{g}: {mname}" + (" (best over other axes)" if other else "") + ", infeasible grey",
                        cmap="RdYlGn")
                reach = np.asarray(m["reachable"], bool).reshape(shape)
                for mname, level in zip(_CONTACT_MAPS, (friction, 1.0, LAG_LIMIT)):
                    if mname not in m:
                        continue
                    v = np.where(reach, np.asarray(m[mname], np.float64).reshape(shape), np.inf)
                    best = np.min(v, axis=other) if other else v
                    ok = np.isfinite(best)
                    job(mname, np.where(ok, best, np.nan), ok,
                        f"{g}: {mname}" + (" (least over other axes)" if other else "")
                        + f", limit {level:.3g} red, unreachable or tipping grey",
                        cmap="RdYlGn_r", level=level, clim=(0.0, 2.0 * level))  # the limit mid-scale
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
    from ..viz.plots import heatmaps, pareto

    heatmaps(jobs)
    pareto(*front[1], **front[2])


def format_best_table(summary: dict) -> str:
    rows = ["gait  feasible  best speed [m/s]  ssm_min [m]  ssm_fluid_min [m]  nesm_min [m]  "
            "nesm_fluid_min [m]  mu_required  torque_ratio  lag [deg]  parameters"]
    for g, b in summary["best_feasible"].items():
        n = summary["feasible_count"][g]
        if b is None:
            rows.append(f"{g:<5} {n:>8}  (no feasible set)")
            continue
        extras = ", ".join(f"{k}={v:.4g}" for k, v in b.items()
                           if k not in _BEST_METRICS + ("index",))
        rows.append(f"{g:<5} {n:>8}  {b['speed']:>16.4f}  {b['ssm_min']:>11.3f}  "
                    f"{b['ssm_fluid_min']:>17.3f}  {b['nesm_min']:>12.3f}  "
                    f"{b.get('nesm_fluid_min', float('nan')):>18.3f}  "
                    f"{b.get('mu_required_max', float('nan')):>11.3f}  {b.get('torque_ratio_max', float('nan')):>12.3f}  "
                    f"{math.degrees(b.get('joint_lag_max', float('nan'))):>9.2f}  "
                    f"{extras}")
    return "\n".join(rows)
