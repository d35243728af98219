"""Gaits as data: leg-pair vectors ``L_pair`` and schedule vectors ``S`` (eq 4-5, 7-9, 11).

A :class:`Schedule` is a hashable, static description of one gait × motion (it is passed to
``jit`` as a static argument); its array views (swing masks, body-motion fractions) are NumPy
constants baked into the compiled trajectory.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..io.config import MISSING, ConfigError, Ctx, config_dir, read_toml
from ..model.robot import NUM_LEGS

__all__ = ["Schedule", "load_gaits", "get_schedule", "gait_names", "MOTIONS"]

MOTIONS = ("straight", "rotation")
GAIT_TYPES = ("continuous", "discontinuous")


@dataclasses.dataclass(frozen=True)
class Schedule:
    """One gait × motion. Legs are 1-based in ``L_pair``; ``S`` values are 1-based rows.

    ``swing (P, 6)`` bool: legs in the air during each phase (0-based legs).
    ``body_fraction (P,)``: share of the cycle's body motion done in each phase (sums to 1).
    """

    gait: str
    motion: str
    continuous: bool
    L_pair: tuple
    S: tuple

    @property
    def num_phases(self) -> int:
        return len(self.S)

    @property
    def body_phase(self) -> int:
        return len(self.L_pair) + 1

    @property
    def swing(self) -> np.ndarray:
        m = np.zeros((self.num_phases, NUM_LEGS), bool)
        for p, s in enumerate(self.S):
            if s != self.body_phase:
                for leg in self.L_pair[s - 1]:
                    m[p, leg - 1] = True
        return m

    @property
    def body_fraction(self) -> np.ndarray:
        if self.continuous:
            return np.full(self.num_phases, 1.0 / self.num_phases)
        is_body = np.array([s == self.body_phase for s in self.S], float)
        return is_body / is_body.sum()

    @property
    def swing_phase(self) -> np.ndarray:
        """``(6,)`` the phase index in which each leg swings."""
        return np.argmax(self.swing, axis=0)

    def phases(self) -> list[dict]:
        frac = self.body_fraction
        out = []
        for p, s in enumerate(self.S):
            swing = [] if s == self.body_phase else list(self.L_pair[s - 1])
            out.append({"swing": swing, "body": bool(frac[p] > 0), "body_fraction": float(frac[p])})
        return out

    def to_json(self, phase_time: float = 2.0) -> dict:
        return {
            "gait": self.gait,
            "motion": self.motion,
            "type": "continuous" if self.continuous else "discontinuous",
            "L_pair": [list(r) for r in self.L_pair],
            "S": list(self.S),
            "phases": self.phases(),
            "phase_time": float(phase_time),
            "cycle_time": float(phase_time * self.num_phases),
        }


def _validate_gait(ctx: Ctx, name: str, tbl: dict) -> dict[str, Schedule]:
    ctx.table(tbl, required=("type", "L_pair", "S"))
    typ = ctx.sub("type").string(tbl["type"], GAIT_TYPES)
    lc = ctx.sub("L_pair")
    L = tbl["L_pair"]
    if not isinstance(L, list) or not L:
        lc.fail(L, "expected a non-empty list of rows of leg numbers")
    seen: dict[int, int] = {}
    rows = []
    for r, row in enumerate(L):
        rc = lc.sub(r + 1)
        if not isinstance(row, list) or not row:
            rc.fail(row, "expected a non-empty list of leg numbers 1..6")
        for leg in row:
            rc.integer(leg, lo=1, hi=NUM_LEGS)
            if leg in seen:
                rc.fail(row, f"leg {leg} appears in more than one row (also row {seen[leg]})")
            seen[leg] = r + 1
        rows.append(tuple(int(x) for x in row))
    missing = sorted(set(range(1, NUM_LEGS + 1)) - set(seen))
    if missing:
        lc.fail(L, f"legs {missing} are in no row: every leg must be in exactly one row")
    sc = ctx.sub("S")
    S = tbl["S"]
    sc.table(S, optional=MOTIONS)
    if not S:
        sc.fail(MISSING, "no schedule given (expected S.straight and/or S.rotation)")
    out = {}
    body = len(rows) + 1
    for motion, vec in S.items():
        mc = sc.sub(motion)
        if not isinstance(vec, list) or not vec:
            mc.fail(vec, "expected a non-empty list of phase values")
        for v in vec:
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= body:
                mc.fail(vec, f"value {v!r} out of range: expected rows 1..{len(rows)} or {body} (body)")
        has_body = body in vec
        if typ == "discontinuous" and not has_body:
            mc.fail(vec, f"a discontinuous gait needs body phases (value {body})")
        if typ == "continuous" and has_body:
            mc.fail(vec, f"a continuous gait has no body phase (value {body})")
        for r in range(1, len(rows) + 1):
            n = vec.count(r)
            if n != 1:
                mc.fail(vec, f"row {r} used {n} times: every row of L_pair swings exactly once a cycle")
        out[motion] = Schedule(name, motion, typ == "continuous", tuple(rows), tuple(int(v) for v in vec))
    return out


@lru_cache(maxsize=16)
def _load(path: str) -> dict:
    raw = read_toml(path)
    file = Path(path).name
    out = {}
    for name, tbl in raw.items():
        out[name] = _validate_gait(Ctx(file, name), name, tbl)
    if not out:
        raise ConfigError(f"{file}: no gaits defined")
    return out


def load_gaits(path: str | Path | None = None) -> dict[str, dict[str, Schedule]]:
    """All gaits of a gaits TOML (default ``configs/gaits.toml``): ``{gait: {motion: Schedule}}``."""
    return _load(str(path or config_dir() / "gaits.toml"))


def gait_names(path=None) -> list[str]:
    return list(load_gaits(path))


def get_schedule(gait: str, motion: str = "straight", path=None) -> Schedule:
    gaits = load_gaits(path)
    if gait not in gaits:
        raise ConfigError(f"gait = {gait!r}: unknown gait (known: {list(gaits)})")
    if motion not in MOTIONS:
        raise ConfigError(f"motion = {motion!r}: expected one of {list(MOTIONS)}")
    if motion not in gaits[gait]:
        raise ConfigError(f"gait {gait!r}: no S.{motion} schedule defined")
    return gaits[gait][motion]
