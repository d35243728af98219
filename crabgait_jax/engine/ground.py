"""The ground a run or a sweep walks on, as configs and flags give it: the ``[terrain]`` table
(``slope_deg``, ``slope_direction_deg``, ``heightmap = "FILE.npy"``, ``cell``, ``origin``,
``attitude``) and ``--slope DEG,DIR_DEG``; validated here, one line naming field and value.

The model of the ground is :mod:`crabgait_jax.model.terrain`; this module only reads it."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from ..io.config import ConfigError, Ctx
from ..model.terrain import ATTITUDES, SLOPE_MAX, HeightMap, Terrain
from .params import check_value, resolve_name

__all__ = ["Ground", "FLAT", "read_terrain", "terrain_into_fixed", "parse_slope_flag", "read_heightmap",
           "TERRAIN_KEYS"]

TERRAIN_KEYS = ("slope", "slope_deg", "slope_direction", "slope_direction_deg", "heightmap", "cell", "origin",
                "attitude")
MAP_MAX = 4096  # cells per side: a map larger than this is not a seabed patch a cycle walks on


@dataclasses.dataclass(frozen=True)
class Ground:
    """The ground: a plane (``slope``, ``direction`` rad; the direction in G for runs, relative
    to the walking direction for sweeps), an optional fixed :class:`HeightMap`, and the body's
    ``attitude`` on it (``"level"`` or ``"follow"``)."""

    slope: float = 0.0
    direction: float = 0.0
    heightmap: HeightMap | None = None
    attitude: str = "level"

    @property
    def flat(self) -> bool:
        """Today's level floor at z = 0 (the programs that know nothing of terrain)."""
        return self.slope == 0.0 and self.heightmap is None

    def terrain(self, dtype=None, xp=None) -> Terrain | None:
        """The :class:`Terrain` (scalars; ``None`` when flat)."""
        if self.flat:
            return None
        import jax.numpy as jnp

        from ..model.terrain import terrain

        hm = self.heightmap
        return terrain(self.slope, self.direction, None if hm is None else hm.heights,
                       1.0 if hm is None else hm.cell, (0.0, 0.0) if hm is None else hm.origin,
                       dtype=dtype, xp=xp or jnp)

    def describe(self) -> dict:
        """What a result records of the ground."""
        d = {"slope_deg": math.degrees(self.slope), "slope_direction_deg": math.degrees(self.direction),
             "attitude": self.attitude}
        if self.heightmap is not None:
            d["heightmap"] = self.heightmap.describe()
        return d


FLAT = Ground()


def read_heightmap(ctx: Ctx, file, cell, origin, base: Path | None = None) -> HeightMap:
    """A height map ``.npy`` file (2-D, finite, at least 2 × 2 cells, no pickles) with its cell
    size (> 0) and origin (the position of ``heights[0, 0]``; default: the map centred on G's
    origin), validated at ``ctx``."""
    fc = ctx.sub("heightmap")
    name = fc.string(file)
    path = Path(name)
    if not path.is_absolute() and base is not None and not path.exists():
        path = base / path
    if not path.is_file():
        fc.fail(file, "no such file (a .npy array of heights in m, rows along y)")
    try:
        H = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        fc.fail(file, f"not a readable .npy array ({str(e).splitlines()[0] if str(e) else type(e).__name__})")
    if H.ndim != 2 or min(H.shape) < 2 or max(H.shape) > MAP_MAX:
        fc.fail(file, f"heights of shape {H.shape}: expected a 2-D array (ny, nx) of 2 to {MAP_MAX} cells a side")
    if H.dtype.kind not in "fiu":
        fc.fail(file, f"heights of dtype {H.dtype}: expected numbers")
    bad = np.argwhere(~np.isfinite(H))
    if bad.size:
        j, i = bad[0]
        fc.fail(file, f"heights[{j}, {i}] = {H[j, i]}: every height must be finite ({len(bad)} are not)")
    cell = ctx.sub("cell").number(cell, positive=True)
    ny, nx = H.shape
    if origin is None:
        origin = (-(nx - 1) * cell / 2, -(ny - 1) * cell / 2)
    else:
        origin = tuple(ctx.sub("origin").vector(origin, 2))
    return HeightMap(np.asarray(H, np.float64), float(cell), (float(origin[0]), float(origin[1])), str(path))


def read_terrain(ctx: Ctx, table, base: Path | None = None) -> Ground:
    """A ``[terrain]`` table at ``ctx`` → :class:`Ground` (``base``: the folder a relative
    height map path is also looked for in)."""
    tbl = ctx.table(table, optional=TERRAIN_KEYS)
    vals = {}
    for k in ("slope", "slope_deg", "slope_direction", "slope_direction_deg"):
        if k in tbl:
            c = ctx.sub(k)
            name, factor = resolve_name(c, k, tbl[k], vals)
            vals[name] = check_value(c, name, c.number(tbl[k]) * factor, tbl[k])
    hm = None
    if "heightmap" in tbl:
        if "cell" not in tbl:
            ctx.sub("cell").fail("(missing)", "a height map needs its cell size in m")
        hm = read_heightmap(ctx, tbl["heightmap"], tbl["cell"], tbl.get("origin"), base)
    elif "cell" in tbl or "origin" in tbl:
        k = "cell" if "cell" in tbl else "origin"
        ctx.sub(k).fail(tbl[k], "given without a heightmap")
    attitude = ctx.sub("attitude").string(tbl.get("attitude", "level"), ATTITUDES)
    return Ground(vals.get("slope", 0.0), vals.get("slope_direction", 0.0), hm, attitude)


def terrain_into_fixed(ctx: Ctx, table, fixed: dict, taken=(), base: Path | None = None) -> Ground:
    """A sweep's or the optimiser's ``[terrain]`` at ``ctx``: its slope and direction (relative to
    the walking direction) put into the config's ``fixed`` parameter values (refused where
    ``fixed`` or ``taken``, the tuned names, already hold them); returns the rest, the height map
    and the attitude, as a :class:`Ground` of slope 0."""
    g = read_terrain(ctx, table, base)
    for name, value in (("slope", g.slope), ("slope_direction", g.direction)):
        given = [k for k in table if k in (name, f"{name}_deg")]
        if given:
            if name in fixed or name in taken:
                ctx.sub(given[0]).fail(table[given[0]], f"{name} is given twice ([fixed]"
                                                        f"{' or [bounds]' if taken else ''} too)")
            fixed[name] = value
    return Ground(heightmap=g.heightmap, attitude=g.attitude)


def parse_slope_flag(text: str, attitude: str = "level") -> Ground:
    """``--slope DEG,DIR_DEG`` (the direction in G; ``DEG`` alone: rising toward +x) → :class:`Ground`."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) not in (1, 2):
        raise ConfigError(f"--slope {text}: expected DEG or DEG,DIR_DEG (e.g. 12,90)")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ConfigError(f"--slope {text}: expected numbers, DEG or DEG,DIR_DEG (e.g. 12,90)") from None
    if not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"--slope {text}: expected finite numbers")
    if not 0.0 <= vals[0] < math.degrees(SLOPE_MAX):
        raise ConfigError(f"--slope {text}: the slope {vals[0]:g} deg must be at least 0 and below "
                          f"{math.degrees(SLOPE_MAX):g} deg")
    return Ground(math.radians(vals[0]), math.radians(vals[1]) if len(vals) > 1 else 0.0, None, attitude)
