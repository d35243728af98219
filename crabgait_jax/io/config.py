"""TOML → plain Python values, with one-line errors that name file, field path, value, expectation.

Every loader in crabgait_jax (robot, gaits, runs, sweeps, optimisation) validates through the
small checkers here so that a malformed file is always refused the same way::

    cr200.toml: legs[3].joint_limits[2] = [1.2, 0.4]: lower limit above upper

Indices in field paths are 1-based (leg 1..6, joint 1..4), as in every file a user reads.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Iterable, Sequence

__all__ = [
    "ConfigError",
    "MISSING",
    "Ctx",
    "config_dir",
    "resolve_config",
    "read_toml",
]


class ConfigError(ValueError):
    """A malformed configuration or argument. ``str(err)`` is the single line shown to users."""


def config_dir() -> Path:
    """The folder of shipped configs: the repo's ``configs/`` or the wheel's ``_configs/``."""
    here = Path(__file__).resolve().parents[1]  # the package folder
    for cand in (here / "_configs", here.parent / "configs"):
        if cand.is_dir():
            return cand
    raise ConfigError(f"{here}: no configs/ folder found next to the package")


def resolve_config(name_or_path: str | Path, kind: str) -> Path:
    """A config given by path, or by short name under ``configs/<kind>/`` (``"cr200"``)."""
    p = Path(name_or_path)
    if p.exists() and not p.is_dir():
        return p
    cand = config_dir() / kind / f"{name_or_path}.toml"
    if p.suffix != ".toml" and cand.is_file():
        return cand
    if p.is_dir():
        raise ConfigError(f"{p}: is a directory, expected a {kind} TOML file")
    known = sorted(q.stem for q in (config_dir() / kind).glob("*.toml"))
    raise ConfigError(f"{name_or_path}: no such file, and not a shipped {kind} config (known: {known})")


def read_toml(path: str | Path) -> dict:
    """Parse a TOML file; every way reading it can fail is one :class:`ConfigError` line."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, expected a TOML file") from None
    except PermissionError:
        raise ConfigError(f"{path}: permission denied") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte {e.start}); TOML files are UTF-8") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path.name}: not valid TOML: {e}") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot be read ({e.strerror or e})") from None


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_fmt(x)}" for k, x in v.items()) + "}"
    return str(v)


class Ctx:
    """Validation context: a file name plus a field path; every check raises a one-line error."""

    def __init__(self, file: str, path: str = ""):
        self.file = file
        self.path = path

    def sub(self, key: str | int) -> "Ctx":
        if isinstance(key, int):
            return Ctx(self.file, f"{self.path}[{key}]")
        return Ctx(self.file, f"{self.path}.{key}" if self.path else key)

    def fail(self, value: Any, msg: str) -> None:
        where = f"{self.file}: {self.path}" if self.path else self.file
        if value is MISSING:
            raise ConfigError(f"{where}: {msg}")
        raise ConfigError(f"{where} = {_fmt(value)}: {msg}")

    # -- structure -------------------------------------------------------------------------
    def table(self, v: Any, required: Iterable[str] = (), optional: Iterable[str] = ()) -> dict:
        if not isinstance(v, dict):
            self.fail(v, "expected a table")
        required, optional = list(required), list(optional)
        allowed = set(required) | set(optional)
        for k in v:
            if k not in allowed:
                self.sub(k).fail(v[k], f"unknown key (expected one of {sorted(allowed)})")
        for k in required:
            if k not in v:
                self.sub(k).fail(MISSING, "missing required field")
        return v

    # -- scalars ---------------------------------------------------------------------------
    def number(self, v: Any, *, positive=False, nonneg=False, lo=None, hi=None,
               why: str | None = None) -> float:
        """A finite number, optionally positive / non-negative / within ``[lo, hi]``; ``why``
        (the reason for the range) is added to the message when the range is broken."""
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(v, "expected a number")
        x = float(v)
        if not math.isfinite(x):
            self.fail(v, "expected a finite number")
        if positive and not x > 0:
            self.fail(v, "expected a positive number")
        if nonneg and x < 0:
            self.fail(v, "expected a non-negative number")
        tail = f" ({why})" if why else ""
        if lo is not None and x < lo:
            self.fail(v, f"expected at least {lo!r}{tail}")
        if hi is not None and x > hi:
            self.fail(v, f"expected at most {hi!r}{tail}")
        return x

    def integer(self, v: Any, *, lo=None, hi=None) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(v, "expected an integer")
        if lo is not None and v < lo:
            self.fail(v, f"expected an integer >= {lo}")
        if hi is not None and v > hi:
            self.fail(v, f"expected an integer <= {hi}")
        return int(v)

    def string(self, v: Any, choices: Sequence[str] | None = None) -> str:
        if not isinstance(v, str):
            self.fail(v, "expected a string")
        if choices is not None and v not in choices:
            self.fail(v, f"expected one of {list(choices)}")
        return v

    # -- arrays ----------------------------------------------------------------------------
    def vector(self, v: Any, n: int | None = None, **num_kw) -> list[float]:
        if not isinstance(v, list):
            self.fail(v, f"expected a list of {n if n is not None else ''} numbers".replace("  ", " "))
        if n is not None and len(v) != n:
            self.fail(v, f"expected {n} numbers, got {len(v)}")
        return [self.sub(i + 1).number(x, **num_kw) for i, x in enumerate(v)]

    def matrix(self, v: Any, rows: int, cols: int, **num_kw) -> list[list[float]]:
        if not isinstance(v, list):
            self.fail(v, f"expected a list of {rows} rows of {cols} numbers")
        if len(v) != rows:
            self.fail(v, f"expected {rows} rows, got {len(v)}")
        return [self.sub(i + 1).vector(r, cols, **num_kw) for i, r in enumerate(v)]


MISSING = object()
