"""Pictures (matplotlib, headless): gait diagrams (Fig 3, 7), joint-2 traces (Fig 11), stick
figures (Fig 6, 8, 9), animations, margin traces, heatmaps and Pareto fronts.

Only this module and the CLI write files; every function takes arrays and returns paths.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ..io.optional import require

matplotlib = require("matplotlib", "plotting")  # the 'plots' extra
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

# (no JAX here: the leg names are imported where they are drawn, so that the plot workers of a
# sweep, which import this module, start without JAX)

__all__ = ["gait_diagram", "joint_traces", "stick_figure", "animate_run", "margin_traces", "contact_traces",
           "plot_run", "heatmap", "heatmaps", "pareto", "world_frames", "replay_plot",
           "calibration_plot"]

_COLORS = plt.get_cmap("tab10").colors


def _segments_of(mask):
    """Runs of True in a 1-D bool array as (start, stop) index pairs."""
    m = np.concatenate([[False], mask, [False]]).astype(int)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def gait_diagram(ax, t, contact, gait=None, gait_names=None, title="Gait diagram"):
    """Legs (rows, L1 top) × time with a bar wherever the leg swings, like the paper's Fig 3 / 7."""
    t = np.asarray(t)
    dt = np.median(np.diff(t)) if t.size > 1 else 1.0
    for leg in range(6):
        for a, b in _segments_of(~np.asarray(contact)[:, leg]):
            t1 = t[b] if b < t.size else t[-1] + dt
            ax.barh(leg, t1 - t[a], left=t[a], height=0.6, color=_COLORS[leg % 10])
    from ..model.robot import LEG_NAMES

    ax.set_yticks(range(6), [f"{i + 1} ({n})" for i, n in enumerate(LEG_NAMES)])
    ax.invert_yaxis()
    ax.set_xlabel("t [s]")
    ax.set_title(title)
    ax.set_xlim(t[0], t[-1])
    ax.grid(axis="x", alpha=0.3)
    if gait is not None and gait_names is not None:
        g = np.asarray(gait)
        changes = np.flatnonzero(np.diff(g) != 0) + 1
        starts = np.concatenate([[0], changes])
        for s in starts:
            if g[s] >= 0:
                ax.axvline(t[s], color="k", lw=0.8, ls="--")
                ax.text(t[s], -0.7, f" {gait_names[g[s]]}", fontsize=8, va="bottom")


def joint_traces(ax, t, q, joint=1, title=None):
    """Angle of ``joint`` (0-based; 1 = joint 2) of each leg in degrees over time (Fig 11)."""
    from ..model.robot import LEG_NAMES

    for leg in range(6):
        ax.plot(t, np.degrees(np.asarray(q)[:, leg, joint]), label=f"{leg + 1} ({LEG_NAMES[leg]})",
                color=_COLORS[leg % 10])
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"joint {joint + 1} [deg]")
    ax.set_title(title or f"Joint {joint + 1} of each leg")
    ax.legend(ncol=3, fontsize=7)
    ax.grid(alpha=0.3)


def world_frames(robot, q, body_pose):
    """Leg frame origins in G ``(K, 6, 5, 3)`` and the hull corners ``(K, 8, 3)``."""
    import jax.numpy as jnp

    from ..model.kinematics import leg_frames
    from ..model.spatial import rpy_matrix

    q = jnp.asarray(q)
    pose = jnp.asarray(body_pose, q.dtype)
    F = np.asarray(leg_frames(robot, q))[..., :3, 3]  # (K, 6, 5, 3) in B
    R = np.asarray(rpy_matrix(pose[:, 3], pose[:, 4], pose[:, 5]))
    p = np.asarray(pose[:, :3])
    legs = np.einsum("kij,klnj->klni", R, F) + p[:, None, None, :]
    L, W, H = np.asarray(robot.body_size) / 2
    corners = np.array([[sx * L, sy * W, sz * H] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    hull = np.einsum("kij,nj->kni", R, corners) + p[:, None, :]
    return legs, hull


_HULL_EDGES = [(0, 1), (0, 2), (1, 3), (2, 3), (4, 5), (4, 6), (5, 7), (6, 7), (0, 4), (1, 5), (2, 6), (3, 7)]


def stick_figure(ax, legs_k, hull_k, contact_k=None, view="top", com=None, support=True):
    """One sample of the robot: top (x-y) or side (x-z) view, support polygon in the top view."""
    i, j = (0, 1) if view == "top" else (0, 2)
    for a, b in _HULL_EDGES:
        ax.plot(hull_k[[a, b], i], hull_k[[a, b], j], color="0.3", lw=1)
    for leg in range(6):
        ax.plot(legs_k[leg, :, i], legs_k[leg, :, j], "-o", ms=2, color=_COLORS[leg % 10], lw=2)
    if view == "top" and contact_k is not None and support:
        feet = legs_k[:, -1, :2][np.asarray(contact_k)]
        if len(feet) >= 3:
            c = feet.mean(0)
            order = np.argsort(np.arctan2(feet[:, 1] - c[1], feet[:, 0] - c[0]))
            poly = feet[order]
            ax.fill(poly[:, 0], poly[:, 1], alpha=0.12, color="tab:green")
    if com is not None:
        ax.plot(com[i], com[j], "kx", ms=8)
    if view == "side":
        ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]" if view == "top" else "z [m]")


def margin_traces(ax, t, arrays):
    for name in ("ssm", "ssm_fluid", "nesm", "nesm_fluid", "longitudinal"):
        if name in arrays:
            ax.plot(t, arrays[name], label=name)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("margin [m]")
    ax.set_title("Stability margins")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)


def contact_traces(axes, t, arrays, friction, title="Contact verdict"):
    """The contact verdict of a run over time on two axes: the friction the standing feet need
    (the verdict's, and the least any distribution needs) against ``friction`` (μ), and the largest
    joint torque ratio against 1; samples where no distribution meets both limits together
    (``friction_torque_ok`` False) shaded. ``inf`` (the feet cannot hold it) drawn at the top."""
    top, bottom = axes
    finite = lambda v: np.where(np.isfinite(v), v, np.nan)  # noqa: E731
    mus = [finite(np.asarray(arrays[k], float)) for k in ("mu_required", "mu_optimal") if k in arrays]
    ceiling = max([1.5 * float(friction)] + [1.1 * float(np.nanmax(m)) for m in mus if np.any(np.isfinite(m))])
    for k, label, style in (("mu_required", "verdict (stiffness normals, sliding limit)", dict(lw=3, alpha=0.6)),
                            ("mu_optimal", "least any distribution needs", dict(lw=1.5, ls=":"))):
        if k in arrays:
            v = np.asarray(arrays[k], float)
            top.plot(t, np.where(np.isfinite(v), v, ceiling), label=label, **style)
    top.axhline(float(friction), color="k", lw=0.8, ls="--", label=f"friction {float(friction):.2f}")
    top.set_ylim(0.0, ceiling * 1.05)
    top.set_ylabel("friction needed")
    top.set_title(title)
    bottom.plot(t, np.asarray(arrays["torque_ratio"], float), color=_COLORS[2], label="largest |τ| / τ_max")
    bottom.axhline(1.0, color="k", lw=0.8, ls="--")
    bottom.set_ylabel("torque ratio")
    bottom.set_xlabel("t [s]")
    spans = _segments_of(~np.asarray(arrays["friction_torque_ok"], bool)) if "friction_torque_ok" in arrays else []
    for n, (a, b) in enumerate(spans):
        for ax in axes:
            ax.axvspan(t[a], t[min(b, len(t) - 1)], color="0.85", zorder=0,
                       label="no distribution meets both" if (n == 0 and ax is top) else None)
    for ax in axes:
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)


def animate_run(robot, arrays, path, fps=8, max_frames=60):
    """An animated GIF of the run: top and side views side by side."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    K = len(arrays["t"])
    idx = np.unique(np.linspace(0, K - 1, min(K, max_frames)).astype(int))
    legs, hull = world_frames(robot, arrays["q"][idx], arrays["body_pose"][idx])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 4), dpi=72)
    lo = np.min(legs[..., :2], axis=(0, 1, 2)) - 0.3
    hi = np.max(legs[..., :2], axis=(0, 1, 2)) + 0.3
    zmax = max(float(np.max(hull[..., 2])), float(np.max(legs[..., 2]))) + 0.2

    def draw(f):
        a1.cla()
        a2.cla()
        k = idx[f]
        com = arrays["com_ground"][k] if "com_ground" in arrays else None
        stick_figure(a1, legs[f], hull[f], arrays["contact"][k], "top", com)
        stick_figure(a2, legs[f], hull[f], None, "side", com)
        a1.set_xlim(lo[0], hi[0])
        a1.set_ylim(lo[1], hi[1])
        a2.set_xlim(lo[0], hi[0])
        a2.set_ylim(-0.1, zmax)
        a1.set_title(f"top, t = {arrays['t'][k]:.2f} s")
        a2.set_title("side")

    anim = FuncAnimation(fig, draw, frames=len(idx))
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path


def plot_run(robot, arrays, gait_names, out_dir, animate=True) -> list[Path]:
    """Every picture of a run into ``out_dir``; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    t = arrays["t"]
    fig, ax = plt.subplots(figsize=(10, 3.5))
    gait_diagram(ax, t, arrays["contact"], arrays.get("gait"), gait_names)
    fig.tight_layout()
    paths.append(out / "gait_diagram.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(10, 4))
    joint_traces(ax, t, arrays["q"], 1, "Joint 2 of each leg (Fig 11)")
    fig.tight_layout()
    paths.append(out / "joint2.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    if "ssm" in arrays:
        fig, ax = plt.subplots(figsize=(10, 3.5))
        margin_traces(ax, t, arrays)
        fig.tight_layout()
        paths.append(out / "margins.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)

    if "mu_required" in arrays and "torque_ratio" in arrays:
        fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
        contact_traces(axes, t, arrays, robot.friction)
        fig.tight_layout()
        paths.append(out / "contact.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)

    K = len(t)
    picks = np.unique(np.linspace(0, K - 1, 4).astype(int))
    legs, hull = world_frames(robot, arrays["q"][picks], arrays["body_pose"][picks])
    fig, axes = plt.subplots(2, len(picks), figsize=(4 * len(picks), 7))
    axes = np.atleast_2d(axes)
    for c, k in enumerate(picks):
        com = arrays["com_ground"][k] if "com_ground" in arrays else None
        stick_figure(axes[0, c], legs[c], hull[c], arrays["contact"][k], "top", com)
        axes[0, c].set_title(f"top, t = {t[k]:.2f} s")
        stick_figure(axes[1, c], legs[c], hull[c], None, "side", com)
        axes[1, c].set_title("side")
    fig.tight_layout()
    paths.append(out / "stick_figures.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    if animate:
        paths.append(Path(animate_run(robot, arrays, out / "run.gif")))
    return paths


def heatmap(path, x, y, z, xlabel, ylabel, title, mask=None, cmap="viridis", zlabel=""):
    """A heatmap of ``z (ny, nx)`` over grid vectors ``x (nx,)`` and ``y (ny,)``; ``mask`` cells grey."""
    return heatmaps([dict(path=path, x=x, y=y, z=z, xlabel=xlabel, ylabel=ylabel, title=title,
                          mask=mask, cmap=cmap, zlabel=zlabel)])[0]


_HEATMAP_DPI = 110


def _tick_marks(ax) -> list:
    """The tick-mark lines of ``ax`` (not their labels)."""
    return [t.tick1line for axis in (ax.xaxis, ax.yaxis)
            for t in axis.get_major_ticks() + axis.get_minor_ticks()]


def heatmaps(jobs: list, blit: bool = True) -> list:
    """Many heatmaps (each a dict of :func:`heatmap`'s arguments) drawn on one reused figure with
    a fixed layout. Maps on the grid of the previous one (a sweep's maps per axis pair: the same
    grid and axis names) keep its mesh, colour bar and ticks and change only the data, colours,
    contour, title and colour-bar label.

    ``blit`` (default): what every map of a grid shares — the axes' frame, ticks, tick labels and
    axis labels, about two thirds of the drawing — is rendered once and restored for each map;
    then the mesh, the tick marks, the zero contour, the spines, the title and the colour bar are
    drawn over it in a full draw's order and the pixels written as PNG. ``blit=False`` draws each
    map in full (``savefig``): the same pixels (tested), slower."""
    fig = plt.figure(figsize=(6, 4.5), dpi=_HEATMAP_DPI)
    ax = fig.add_axes((0.12, 0.11, 0.66, 0.8))
    cax = fig.add_axes((0.82, 0.11, 0.035, 0.8))
    paths, cmaps, writes = [], {}, []
    mesh, grid, contour, cbar, background = None, None, None, None, None
    # PNG encoding releases the GIL: each map's pixels are encoded while the next is drawn
    pool = ThreadPoolExecutor(1) if blit else None
    for j in jobs:
        x, y, z, mask = np.asarray(j["x"]), np.asarray(j["y"]), np.asarray(j["z"]), j.get("mask")
        zz = np.ma.array(z, mask=None if mask is None else ~np.asarray(mask, bool))
        name = j.get("cmap", "viridis")
        if name not in cmaps:  # one colour map object per name: setting the same one is no change
            cmaps[name] = plt.get_cmap(name).with_extremes(bad="0.8")
        cm = cmaps[name]
        key = (x.tobytes(), y.tobytes(), z.shape, j["xlabel"], j["ylabel"])
        if key != grid:  # a new grid: a fresh mesh, colour bar and background
            ax.clear()
            cax.clear()
            mesh = ax.pcolormesh(x, y, zz, shading="nearest", cmap=cm)
            if j.get("clim") is not None:
                mesh.set_clim(*j["clim"])
            cbar = fig.colorbar(mesh, cax=cax)
            ax.set_xlabel(j["xlabel"])
            ax.set_ylabel(j["ylabel"])
            grid, contour, background = key, None, None
        else:
            mesh.set_array(zz)
            if mesh.get_cmap() is not cm:
                mesh.set_cmap(cm)
            if j.get("clim") is not None:  # a fixed scale (a limit in its middle)
                mesh.set_clim(*j["clim"])
            elif np.ma.count(zz):
                mesh.set_clim(np.ma.min(zz), np.ma.max(zz))
            else:  # every cell masked
                mesh.set_clim(0, 1)
        cbar.set_label(j.get("zlabel", ""))
        if contour is not None:
            contour.remove()
            contour = None
        try:
            if np.ma.count(zz) > 3 and len(x) > 1 and len(y) > 1:
                contour = ax.contour(x, y, z, levels=[j.get("level", 0.0)], colors="r", linewidths=1)
        except (ValueError, TypeError):
            pass
        ax.set_title(j["title"], fontsize=10)
        if not blit:
            fig.savefig(j["path"], dpi=_HEATMAP_DPI, pil_kwargs={"compress_level": 1})
            paths.append(j["path"])
            continue
        if background is None:  # everything but what each map draws, once per grid
            background = _background(fig, ax, cax, mesh, contour)
        img = _blitted(fig, ax, cax, mesh, contour, background)
        writes.append(pool.submit(img.save, j["path"], format="png", compress_level=1,
                                  dpi=(_HEATMAP_DPI, _HEATMAP_DPI)))
        paths.append(j["path"])
    plt.close(fig)
    if pool is not None:
        pool.shutdown()
        for f in writes:  # a failed write raises here
            f.result()
    return paths


def _over(ax, mesh, contour) -> list:
    """What each map draws over the shared background: the mesh, the zero contour, the frame."""
    return [mesh] + ([contour] if contour is not None else []) + list(ax.spines.values())


def _background(fig, ax, cax, mesh, contour):
    """``(pixels, tick marks)`` of everything but what each map draws, rendered once per grid: the
    frame hidden, the ticks' labels and axis labels drawn; the tick marks the full draw places."""
    canvas = fig.canvas
    hidden = _over(ax, mesh, contour) + [ax.title, cax] + _tick_marks(ax)
    for a in hidden:
        a.set_visible(False)
    canvas.draw()
    pixels = canvas.copy_from_bbox(fig.bbox)
    for a in hidden + _tick_marks(ax):  # (and marks the draw made from a hidden one)
        a.set_visible(True)
    marks = [(axis.get_zorder(), t.tick1line) for axis in (ax.xaxis, ax.yaxis)
             for t in axis._update_ticks()]  # the ticks the full draw draws, placed
    return pixels, marks


def _blitted(fig, ax, cax, mesh, contour, background):
    """The map's image: the background restored, then in the order a full draw takes the mesh,
    the tick marks (whose inner ends it covers), the contour and the frame, the title and the
    colour bar."""
    from PIL import Image

    canvas = fig.canvas
    pixels, marks = background
    canvas.restore_region(pixels)
    renderer = canvas.get_renderer()
    for _, a in sorted([(a.get_zorder(), a) for a in _over(ax, mesh, contour)] + marks, key=lambda p: p[0]):
        a.draw(renderer)
    ax.title.draw(renderer)
    cax.draw(renderer)
    w, h = canvas.get_width_height()
    return Image.frombuffer("RGBA", (w, h), canvas.buffer_rgba(), "raw", "RGBA", 0, 1).copy()


def pareto_front(speed, margin):
    """Indices of the non-dominated points (max speed, max margin), sorted by speed."""
    speed, margin = np.asarray(speed), np.asarray(margin)
    if speed.size == 0:
        return np.zeros(0, int)
    order = np.lexsort((-margin, -speed))  # fastest first; of equal speeds, the best margin first
    m = margin[order]
    before = np.concatenate([[-np.inf], np.maximum.accumulate(m)[:-1]])
    keep = order[m > before]  # better than every faster point
    return keep[np.argsort(speed[keep], kind="stable")].astype(int)


_SCATTER_MAX = 50_000  # points drawn per group (the front is computed on all of them)


def pareto(path, groups, xlabel="mean speed [m/s]", ylabel="ssm_fluid_min [m]", title="Speed vs margin"):
    """``groups``: {label: (speed, margin)} of feasible points; one front per label."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for c, (label, (s, m)) in enumerate(groups.items()):
        s, m = np.asarray(s), np.asarray(m)
        if s.size == 0:
            continue
        shown = np.random.default_rng(c).choice(s.size, _SCATTER_MAX, replace=False) \
            if s.size > _SCATTER_MAX else slice(None)
        ax.scatter(s[shown], m[shown], s=4, alpha=0.15, color=_COLORS[c % 10])
        idx = pareto_front(s, m)
        ax.plot(s[idx], m[idx], "-o", ms=3, color=_COLORS[c % 10], label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def convergence(path, hist: dict, gaits: list):
    """Objective and constraint violation per step for every start, one column per gait."""
    fig, axes = plt.subplots(2, len(gaits), figsize=(4 * len(gaits), 6), squeeze=False)
    for c, g in enumerate(gaits):
        obj, viol = hist[f"{g}_objective"], hist[f"{g}_violation"]
        axes[0, c].plot(obj, color="tab:blue", alpha=0.15, lw=0.8)
        axes[0, c].plot(np.min(np.where(viol < 1e-6, obj, np.inf), axis=1), color="k", lw=1.5,
                        label="best (near-)feasible")
        axes[0, c].set_title(f"{g}: objective")
        axes[0, c].legend(fontsize=7)
        axes[1, c].semilogy(np.maximum(viol, 1e-12), color="tab:red", alpha=0.15, lw=0.8)
        axes[1, c].set_title(f"{g}: constraint violation")
        axes[1, c].set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _label_axes(ax, xlabel, ylabel, title, legend_size=8, ncol=1):
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=legend_size, ncol=ncol)
    ax.grid(alpha=0.3)


def replay_plot(path, rep: dict, title: str = "Replay: planned vs simulated") -> Path:
    """Body path in the ground plane, attitude and height over time (planned dashed, simulated
    solid), and every foot's normal force with their sum, from a replay's outputs."""
    t, tr = np.asarray(rep["t"]), np.asarray(rep["record_t"])
    plan, sim = np.asarray(rep["body_pose_plan"]), np.asarray(rep["record_body_pose"])
    live = tr >= 0
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    ax = axes[0, 0]
    ax.plot(plan[:, 0], plan[:, 1], "k--", label="planned")
    ax.plot(sim[live, 0], sim[live, 1], color=_COLORS[0], label="simulated")
    ax.axis("equal")
    _label_axes(ax, "x [m]", "y [m]", "Body path in G")
    ax = axes[0, 1]
    for i, name in enumerate(("roll", "pitch", "yaw")):
        ax.plot(t, np.degrees(plan[:, 3 + i]), "--", color=_COLORS[i])
        ax.plot(tr[live], np.degrees(sim[live, 3 + i]), color=_COLORS[i], label=name)
    _label_axes(ax, "t [s]", "angle [deg]", "Attitude (dashed: planned)")
    ax = axes[1, 0]
    ax.plot(t, plan[:, 2], "k--", label="planned")
    ax.plot(tr[live], sim[live, 2], color=_COLORS[0], label="simulated")
    _label_axes(ax, "t [s]", "z [m]", "Body height")
    ax = axes[1, 1]
    from ..model.robot import LEG_NAMES

    f = np.asarray(rep["record_contact_force"])
    for leg in range(6):
        ax.plot(tr[live], f[live, leg], color=_COLORS[leg], lw=1, label=f"{leg + 1} ({LEG_NAMES[leg]})")
    ax.plot(tr[live], f[live].sum(1), "k", lw=1.5, label="sum")
    _label_axes(ax, "t [s]", "normal force [N]", "Foot forces", legend_size=7, ncol=4)
    verdict = (f"tipped {bool(rep['tipped'])}, slip_max {float(rep['slip_max']) * 100:.1f} cm, "
               f"body error {float(rep['body_error_max']) * 100:.1f} cm")
    fig.suptitle(f"{title}\n{verdict}")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def calibration_plot(path, margins: dict, upset, static_feasible, title="Static verdict against physics"):
    """Each validated set's dynamic outcome (upset 1 / stable 0, jittered) against each static
    margin in ``margins`` ({name: (n,)}), marked by its static verdict, with the upset rate in
    margin bins."""
    upset = np.asarray(upset, bool)
    feas = np.asarray(static_feasible, bool)
    names = list(margins)
    fig, axes = plt.subplots(1, len(names), figsize=(6 * len(names), 4.5), squeeze=False)
    rng = np.random.default_rng(0)
    jitter = rng.uniform(-0.06, 0.06, upset.shape)
    for ax, name in zip(axes[0], names):
        m = np.asarray(margins[name], np.float64)
        ok = np.isfinite(m)
        for sel, label, mk in ((feas, "static: feasible", "o"), (~feas, "static: infeasible", "x")):
            s = sel & ok
            ax.scatter(m[s], upset[s] + jitter[s], marker=mk, s=18, alpha=0.7, label=label)
        if ok.sum() >= 4:
            edges = np.quantile(m[ok], np.linspace(0, 1, min(8, ok.sum() // 2) + 1))
            edges = np.unique(edges)
            mids, rate = [], []
            for a, b in zip(edges[:-1], edges[1:]):
                s = ok & (m >= a) & (m <= b)
                if s.any():
                    mids.append(0.5 * (a + b))
                    rate.append(upset[s].mean())
            ax.plot(mids, rate, "k.-", label="upset rate per bin")
        ax.axvline(0.0, color="grey", lw=0.8, ls="--")
        ax.set_yticks([0, 0.5, 1])
        _label_axes(ax, f"{name} [m]", "dynamic outcome (1 = upset)", name)
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
