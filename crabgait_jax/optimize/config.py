"""The optimiser's config: its schema (``configs/optimize/*.toml``), objectives, margins,
optimisers and schedules."""

from __future__ import annotations

import dataclasses
import json
from ..io.config import MISSING, Ctx, read_toml, resolve_config
from ..engine.params import canonical_name, check_value, read_values, resolve_name


OBJECTIVES = ("max_speed", "max_margin", "weighted")


MARGINS = ("ssm", "ssm_fluid", "nesm", "force_angle", "nesm_fluid")


OPTIMIZERS = ("adam", "adamw", "sgd")


SCHEDULES = ("constant", "cosine", "exponential")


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
    gradient: str = "central_difference"
    fd_step: float = 1e-3
    kernel: str = "auto"
    verdict: str = "contact"
    attitude: str = "level"  # the body on a slope ([terrain].attitude)

    @property
    def on_terrain(self) -> bool:
        """A slope fixed or tuned: the kernel's plane program (the slope direction relative to the
        walking direction)."""
        return self.fixed.get("slope", 0.0) != 0.0 or any(k in self.bounds for k in ("slope", "slope_direction"))

    def canonical(self) -> dict:
        return json_safe(dataclasses.asdict(self) | {"raw": None})

    @property
    def program(self) -> str:
        """The sweep kernel the central-difference step runs (:func:`crabgait_jax.sweep.make_kernel`):
        ``"per_gait"``, the gait's schedule baked in, or ``"shared"``, the schedule as data (one
        program for every gait). ``kernel = "auto"`` takes the per-gait one for a single gait —
        its steps run 1.9-2.6 x faster (12-16 ms against 22-31 ms a call of 512 points, 3c at 8
        samples per phase) for ≈ 3 s more compiling, once — and the shared one for several, which
        then compile once instead of once each."""
        if self.kernel != "auto":
            return self.kernel
        return "per_gait" if len(self.gaits) == 1 else "shared"


def json_safe(x):

    return json.loads(json.dumps(x, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))


def load_optimize_config(path) -> OptimizeConfig:
    p = resolve_config(path, "optimize")
    return parse_optimize_config(read_toml(p), p.name)


_TOP = ("robot", "gait", "gaits", "motion", "objective", "margin", "margin_floor", "required_speed",
        "weights", "speed_scale", "bounds", "fixed", "starts", "steps", "optimizer", "seed",
        "samples_per_phase", "dtype", "temperature", "penalty", "penalty_growth", "gradient", "fd_step",
        "kernel", "verdict", "terrain")


GRADIENTS = ("central_difference", "forward")


def _gaits(c, raw: dict):
    """``gait = "3c"`` or ``gaits = [...]`` and ``motion``, each gait checked to exist for it."""
    from ..gait.gaits import MOTIONS, get_schedule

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
    return gaits, motion


def _bounds(bc, raw_bounds):
    """The ``[bounds]`` table: ``{canonical name: (lower, upper)}`` in SI units and the names as
    the config gave them; each bound within its parameter's range, lower < upper."""
    braw = bc.table(raw_bounds, optional=list(raw_bounds))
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
    return bounds, names


def parse_optimize_config(raw: dict, file: str = "<optimize>") -> OptimizeConfig:
    c = Ctx(file)
    c.table(raw, required=("bounds",), optional=_TOP)
    gaits, motion = _gaits(c, raw)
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
    bounds, names = _bounds(c.sub("bounds"), raw["bounds"])
    fixed = read_values(c.sub("fixed"), raw.get("fixed", {}))
    for k, v in raw.get("fixed", {}).items():
        if canonical_name(k)[0] in bounds:
            c.sub("fixed").sub(k).fail(v, f"{canonical_name(k)[0]} is both fixed and tuned")
    attitude = "level"
    if "terrain" in raw:  # its slope is a fixed parameter, relative to the walking direction
        from ..engine.ground import terrain_into_fixed

        g = terrain_into_fixed(c.sub("terrain"), raw["terrain"], fixed, bounds)
        if g.heightmap is not None:
            c.sub("terrain").sub("heightmap").fail(raw["terrain"]["heightmap"], "the optimiser walks on planes; a "
                                                                               "height map is for sweeps and runs")
        attitude = g.attitude
    starts = c.sub("starts").integer(raw.get("starts", 64), lo=1, hi=100000)
    steps = c.sub("steps").integer(raw.get("steps", 300), lo=1, hi=100000)
    oraw = raw.get("optimizer", {})
    oc = c.sub("optimizer")
    oc.table(oraw, optional=("name", "learning_rate", "schedule"))
    opt, lr, sched = (oc.sub("name").string(oraw.get("name", "adam"), OPTIMIZERS),
                      oc.sub("learning_rate").number(oraw.get("learning_rate", 0.05), positive=True),
                      oc.sub("schedule").string(oraw.get("schedule", "cosine"), SCHEDULES))
    dtype = c.sub("dtype").string(raw.get("dtype", "float64"), ("float32", "float64"))
    gradient = c.sub("gradient").string(raw.get("gradient", "central_difference"), GRADIENTS)
    fd_step = c.sub("fd_step").number(raw.get("fd_step", 1e-3 if dtype == "float32" else 1e-5),
                                      positive=True)
    from ..engine.kernel import PROGRAMS as KERNELS

    kernel = c.sub("kernel").string(raw.get("kernel", "auto"), KERNELS)
    from ..engine.pipeline import VERDICTS

    verdict = c.sub("verdict").string(raw.get("verdict", "contact"), VERDICTS)
    if fd_step > 0.1:
        c.sub("fd_step").fail(fd_step, "too large: the step is in the unbounded coordinate "
                                       "(sigmoid units); expected <= 0.1")
    return OptimizeConfig(
        robot=c.sub("robot").string(raw.get("robot", "cr200")), gaits=tuple(gaits), motion=motion,
        objective=objective, margin=margin, margin_floor=floor, required_speed=req, weights=weights,
        speed_scale=speed_scale, bounds=bounds, bound_names=names, fixed=fixed, starts=starts,
        steps=steps, optimizer=opt, learning_rate=lr, schedule=sched,
        penalty=c.sub("penalty").number(raw.get("penalty", 100.0), positive=True),
        penalty_growth=c.sub("penalty_growth").number(raw.get("penalty_growth", 100.0), lo=1.0),
        seed=c.sub("seed").integer(raw.get("seed", 0), lo=0),
        samples_per_phase=c.sub("samples_per_phase").integer(raw.get("samples_per_phase", 8), lo=1, hi=1024),
        dtype=dtype,
        temperature=c.sub("temperature").number(raw.get("temperature", 0.002), positive=True),
        raw=raw, file=file, gradient=gradient, fd_step=fd_step, kernel=kernel, verdict=verdict, attitude=attitude)
