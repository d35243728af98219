"""The sweep config: its schema (``configs/sweeps/*.toml``), the parameter axes, and the hash of
what a sweep's results depend on."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
import numpy as np
from ..io.config import MISSING, ConfigError, Ctx, read_toml, resolve_config
from ..engine.ground import FLAT, Ground, read_heightmap, terrain_into_fixed
from ..engine.params import TERRAIN_PARAMS, check_value, read_values, resolve_name
from ..engine.kernel import PROGRAMS, KernelSpec
from ..engine.pipeline import VERDICTS


# kernel = "auto": the shared program (one compilation for every gait) up to this many sets per
# gait; the per-gait programs above it, where their faster run outweighs compiling each gait
SHARED_MAX_SETS = 65536


@dataclasses.dataclass(frozen=True)
class Axis:
    name: str  # as written in the config (may end in _deg)
    canonical: str
    factor: float  # config unit -> SI
    values: tuple | None  # grid values in config units (None for random uniform)
    low: float | None = None
    high: float | None = None


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    robot: str
    gaits: tuple
    motion: str
    samples_per_phase: int
    chunk_size: int
    fixed: dict  # canonical name -> SI value
    axes: tuple  # of Axis
    sampling: str = "grid"
    num_samples: int = 0
    seed: int = 0
    dtype: str = "float32"
    temperature: float = 0.01
    raw: dict = dataclasses.field(default_factory=dict)
    file: str = ""
    kernel: str = "auto"
    verdict: str = "contact"
    ground: Ground = FLAT  # the height map and the body's attitude (the slope is a flat parameter)

    @property
    def per_gait(self) -> int:
        if self.sampling == "random":
            return self.num_samples
        return int(np.prod([len(a.values) for a in self.axes])) if self.axes else 1

    @property
    def total(self) -> int:
        return self.per_gait * len(self.gaits)

    def canonical(self) -> dict:
        d = {"robot": self.robot, "gaits": list(self.gaits), "motion": self.motion,
             "samples_per_phase": self.samples_per_phase, "chunk_size": self.chunk_size,
             "fixed": self.fixed, "sampling": self.sampling, "num_samples": self.num_samples,
             "seed": self.seed, "dtype": self.dtype, "temperature": self.temperature,
             "axes": [dataclasses.asdict(a) for a in self.axes], "kernel": self.kernel,
             "verdict": self.verdict}
        if self.ground != FLAT:  # (a level floor's config hashes as before terrain existed)
            d["terrain"] = {"attitude": self.ground.attitude,
                            "heightmap": None if self.ground.heightmap is None else self.ground.heightmap.describe()}
        return json.loads(json.dumps(d))

    @classmethod
    def from_canonical(cls, d: dict, file: str = "") -> "SweepConfig":
        """The config back from :meth:`canonical` (as stored in a sweep's ``sweep.json``)."""
        axes = tuple(Axis(a["name"], a["canonical"], a["factor"],
                          None if a["values"] is None else tuple(a["values"]), a.get("low"), a.get("high"))
                     for a in d["axes"])
        return cls(d["robot"], tuple(d["gaits"]), d["motion"], d["samples_per_phase"], d["chunk_size"],
                   dict(d["fixed"]), axes, d["sampling"], d["num_samples"], d["seed"], d["dtype"],
                   d["temperature"], {}, file,
                   d.get("kernel", "per_gait"),  # written before the key existed: per-gait programs
                   d.get("verdict", "margins"),  # before it existed: the margins alone
                   _ground_back(d.get("terrain"), file))

    @property
    def program(self) -> str:
        """The compiled program the sweep runs: ``"shared"`` (one for all its gaits, the schedule
        as data) or ``"per_gait"`` (one per gait, the schedule baked in); ``kernel = "auto"``
        takes the shared one up to :data:`SHARED_MAX_SETS` sets per gait, where compiling
        dominates the wait."""
        if self.kernel != "auto":
            return self.kernel
        return "shared" if self.per_gait <= SHARED_MAX_SETS else "per_gait"

    @property
    def on_terrain(self) -> bool:
        """Whether the sweep walks on anything but the level floor: a slope fixed or swept, or a
        height map."""
        return (self.ground.heightmap is not None or self.fixed.get("slope", 0.0) != 0.0
                or any(a.canonical in TERRAIN_PARAMS for a in self.axes))

    def kernel_spec(self) -> KernelSpec:
        """What the sweep's kernels are compiled for (:func:`crabgait_jax.engine.kernel.make_kernel`)."""
        return KernelSpec(self.samples_per_phase, self.temperature, self.dtype,
                          shared_samples(self) if self.program == "shared" else None, self.verdict,
                          "plane" if self.on_terrain else "flat", self.ground.heightmap, self.ground.attitude)


_TOP = ("robot", "gaits", "motion", "samples_per_phase", "chunk_size", "fixed", "axes",
        "sampling", "num_samples", "seed", "dtype", "temperature", "gaits_file", "kernel", "verdict", "terrain")


KERNELS = PROGRAMS


def load_sweep_config(path: str | Path) -> SweepConfig:
    p = resolve_config(path, "sweeps")
    return parse_sweep_config(read_toml(p), p.name, p.parent)


def _ground_back(d, file: str) -> Ground:
    """A sweep's :class:`Ground` from its canonical form (``sweep.json``): the height map read
    again from its file and checked against the digest it was run with."""
    if not d:
        return FLAT
    hm = d.get("heightmap")
    if hm is None:
        return Ground(attitude=d.get("attitude", "level"))
    got = read_heightmap(Ctx(file).sub("terrain"), hm["file"], hm["cell"], hm["origin"])
    if got.digest != hm["sha256_16"]:
        raise ConfigError(f"{file}: terrain.heightmap = {hm['file']!r}: the file has changed since the sweep "
                          f"ran (digest {got.digest}, the sweep's {hm['sha256_16']})")
    return Ground(heightmap=got, attitude=d.get("attitude", "level"))


def parse_sweep_config(raw: dict, file: str = "<sweep>", base: Path | None = None) -> SweepConfig:
    from ..gait.gaits import MOTIONS, get_schedule

    c = Ctx(file)
    c.table(raw, required=("gaits",), optional=_TOP)
    robot = c.sub("robot").string(raw.get("robot", "cr200"))
    gl = raw["gaits"]
    if not isinstance(gl, list) or not gl:
        c.sub("gaits").fail(gl, "expected a non-empty list of gait names")
    motion = c.sub("motion").string(raw.get("motion", "straight"), MOTIONS)
    gaits_file = raw.get("gaits_file")
    for i, g in enumerate(gl):
        c.sub("gaits").sub(i + 1).string(g)
        try:
            get_schedule(g, motion, gaits_file)
        except ConfigError as e:
            c.sub("gaits").sub(i + 1).fail(g, str(e).split(": ", 1)[-1].split(" = ", 1)[-1])
    if len(set(gl)) != len(gl):
        c.sub("gaits").fail(gl, "duplicate gait names")
    spp = c.sub("samples_per_phase").integer(raw.get("samples_per_phase", 16), lo=1, hi=4096)
    chunk = c.sub("chunk_size").integer(raw.get("chunk_size", 4096), lo=1, hi=10_000_000)
    sampling = c.sub("sampling").string(raw.get("sampling", "grid"), ("grid", "random"))
    dtype = c.sub("dtype").string(raw.get("dtype", "float32"), ("float32", "float64"))
    temperature = c.sub("temperature").number(raw.get("temperature", 0.01), positive=True)
    seed = c.sub("seed").integer(raw.get("seed", 0), lo=0)
    kernel = c.sub("kernel").string(raw.get("kernel", "auto"), KERNELS)
    verdict = c.sub("verdict").string(raw.get("verdict", "contact"), VERDICTS)
    num_samples = 0
    if sampling == "random":
        if "num_samples" not in raw:
            c.sub("num_samples").fail(MISSING, "missing: random sampling needs num_samples")
        num_samples = c.sub("num_samples").integer(raw["num_samples"], lo=1)
    fixed = read_values(c.sub("fixed"), raw.get("fixed", {}))
    # its slope is the flat parameters' (relative to the walking direction)
    ground = terrain_into_fixed(c.sub("terrain"), raw["terrain"], fixed, base=base) if "terrain" in raw else FLAT
    axes = []
    ac = c.sub("axes")
    araw = ac.table(raw.get("axes", {}), optional=list(raw.get("axes", {})))
    seen = set(fixed)
    for name, spec in araw.items():
        axis = _axis(ac.sub(name), name, spec, sampling, seen)
        seen.add(axis.canonical)
        axes.append(axis)
    if sampling == "random" and not axes:
        ac.fail(MISSING, "random sampling needs at least one axis")
    return SweepConfig(robot, tuple(gl), motion, spp, chunk, fixed, tuple(axes), sampling,
                       num_samples, seed, dtype, temperature, raw, file, kernel, verdict, ground)


def _axis(sc: Ctx, name: str, spec, sampling: str, seen: set) -> Axis:
    """One ``[axes.NAME]`` table validated at ``sc``: listed ``values``, a random range
    (``start``, ``stop``) or a grid (``start``, ``stop``, ``num``); ``seen``: the names already
    fixed or swept."""
    canon, factor = resolve_name(sc, name, spec, seen, "axis",
                                 "is given twice (in [fixed] or as another axis)")
    if not isinstance(spec, dict):
        sc.fail(spec, "expected a table with start/stop/num or values")
    if "values" in spec:
        sc.table(spec, required=("values",))
        vals = sc.sub("values").vector(spec["values"])
        if not vals:
            sc.sub("values").fail(spec["values"], "empty list of values")
        for i, v in enumerate(vals):
            check_value(sc.sub("values").sub(i + 1), canon, v * factor, v)
        return Axis(name, canon, factor, tuple(vals))
    if sampling == "random":
        sc.table(spec, required=("start", "stop"))
        lo = sc.sub("start").number(spec["start"])
        hi = sc.sub("stop").number(spec["stop"])
        if not hi > lo:
            sc.fail(spec, "empty range: stop must be above start")
        check_value(sc.sub("start"), canon, lo * factor, lo)
        check_value(sc.sub("stop"), canon, hi * factor, hi)
        return Axis(name, canon, factor, None, lo, hi)
    sc.table(spec, required=("start", "stop", "num"))
    lo = sc.sub("start").number(spec["start"])
    hi = sc.sub("stop").number(spec["stop"])
    num = spec["num"]
    if isinstance(num, bool) or not isinstance(num, int) or num <= 0:
        sc.sub("num").fail(num, "expected a positive integer")
    # one rule for grids and random sampling: start < stop (a descending grid is written
    # as values = [...]); start = stop only for a single point
    if num > 1 and not hi > lo:
        sc.fail(spec, "empty range: stop must be above start (num > 1; list descending "
                      "values with values = [...])")
    if num == 1 and hi < lo:
        sc.fail(spec, "stop below start")
    check_value(sc.sub("start"), canon, lo * factor, lo)
    check_value(sc.sub("stop"), canon, hi * factor, hi)
    return Axis(name, canon, factor, tuple(np.linspace(lo, hi, num).tolist()))


def expand(cfg: SweepConfig) -> dict[str, np.ndarray]:
    """The parameter sets of one gait: ``{axis name (config units): (M,)}`` in a fixed order
    (:func:`crabgait_jax.store.sets_for` of the whole range; the sweep itself never builds it)."""
    from .store import sets_for

    return sets_for(cfg, 0, cfg.per_gait)


def config_hash(cfg: SweepConfig, robot_fp: str, schedules: list) -> str:
    """What the results depend on: the config, the robot, the schedules and the program that
    computes them (a per-gait sweep hashes as before the shared program existed, so its results
    stay resumable)."""
    conf = {k: v for k, v in cfg.canonical().items() if k != "kernel"}
    d = {"config": conf, "robot": robot_fp, "schedules": [dataclasses.asdict(s) for s in schedules]}
    if cfg.program == "shared":
        d["program"] = "shared"
    blob = json.dumps(d, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _schedules(cfg: SweepConfig) -> list:
    from ..gait.gaits import get_schedule

    return [get_schedule(g, cfg.motion, cfg.raw.get("gaits_file")) for g in cfg.gaits]


def shared_samples(cfg: SweepConfig) -> int:
    """Samples per cycle of the shared program: the longest of the sweep's gaits."""
    return max(s.num_phases for s in _schedules(cfg)) * cfg.samples_per_phase
