"""What every command shares: exit codes, flag parsing with one-line errors, output paths, the
JAX set-up (platform, x64, host devices, compile cache) and the version text."""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from pathlib import Path
from ..io.config import ConfigError


EXIT_DONE, EXIT_NOT_A_SUCCESS, EXIT_BAD_INPUT = 0, 1, 2


EXIT_CODES = """exit codes:
  0  done
  1  a result that is not a success (an infeasible optimum, an unreachable run)
  2  bad input (a file, field, flag or value; one line on stderr names it), or a missing
     optional dependency"""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own errors: one line, exit 2
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _floats(text: str, n: int | None, flag: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        raise ConfigError(f"{flag} = {text!r}: expected {n or 'some'} comma-separated numbers") from None
    if n is not None and len(vals) != n:
        raise ConfigError(f"{flag} = {text!r}: expected {n} comma-separated numbers, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"{flag} = {text!r}: numbers must be finite")
    return vals


def _out_dir(path, flag: str = "--out", create: bool = True) -> Path:
    """Make (or reuse) the output folder ``path`` (``create=False``: only check that it could
    be); every way that can fail is one line naming the flag and the value."""
    p = Path(path)
    _no_file_above(p, flag, path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{flag} = {str(path)!r}: is a file, expected a folder")
    if not create:
        return p
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"{flag} = {str(path)!r}: cannot create the folder ({e.strerror or e})") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} = {str(path)!r}: the folder is not writable")
    return p


def _no_file_above(p: Path, flag: str, shown) -> None:
    for parent in p.parents:
        if parent.exists() and not parent.is_dir():
            raise ConfigError(f"{flag} = {str(shown)!r}: lies below the file {parent}, expected a folder there")


def _out_file(path, flag: str = "--out") -> Path:
    """Check that ``path`` can be written as a file (its folder made); one line otherwise."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{flag} = {str(path)!r}: is a directory, expected a file name")
    if p.name in ("", ".", ".."):
        raise ConfigError(f"{flag} = {str(path)!r}: expected a file name")
    _no_file_above(p, flag, path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"{flag} = {str(path)!r}: cannot create its folder ({e.strerror or e})") from None
    if not os.access(p.parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise ConfigError(f"{flag} = {str(path)!r}: not writable")
    return p


def _positive(x: float, flag: str, strict=True) -> float:
    if not math.isfinite(x) or (x <= 0 if strict else x < 0):
        raise ConfigError(f"{flag} = {x!r}: expected a {'positive' if strict else 'non-negative'} finite number")
    return x


def _current_flag(text):
    """``--current SPEED,DIR_DEG`` → (speed m/s, direction rad), or None when not given."""
    if text is None:
        return None
    from ..engine.params import CURRENT_MAX

    sp, dr = _floats(text, 2, "--current")
    _positive(sp, "--current speed", strict=False)
    if sp > CURRENT_MAX:
        raise ConfigError(f"--current speed = {sp!r}: expected at most {CURRENT_MAX} m/s (the load model's "
                          "range: quadratic drag on rigid legs, twice the strongest tidal streams)")
    return sp, math.radians(dr)


_PLATFORMS = ("cpu", "cuda", "gpu", "rocm", "tpu", "metal")


_STATE = {"cache": True, "cache_dir": None}


def _platform() -> str:
    """The JAX platform(s) the CLI runs on: ``JAX_PLATFORMS``, else ``CRABGAIT_PLATFORM``, else
    cpu (a comma-separated list is JAX's order of preference)."""
    env = "JAX_PLATFORMS" if os.environ.get("JAX_PLATFORMS") else "CRABGAIT_PLATFORM"
    value = os.environ.get(env) or "cpu"
    names = [v.strip() for v in value.split(",")]
    if not all(names) or any(n not in _PLATFORMS for n in names):
        raise ConfigError(f"{env} = {value!r}: expected one of {list(_PLATFORMS)} "
                          "(or a comma-separated list of them)")
    return ",".join(names)


def _setup_jax(x64: bool, cpu_devices: int | None = None):
    """Apply the platform choice, precision, CPU device count and the compile cache — all before
    JAX starts a backend (the package imports JAX, but a backend starts only on first use, so a
    configuration update still takes effect here; an environment variable set now would not)."""
    import jax

    plat = _platform()
    if jax.config.jax_platforms != plat:
        jax.config.update("jax_platforms", plat)
    jax.config.update("jax_enable_x64", bool(x64))
    if cpu_devices:
        jax.config.update("jax_num_cpu_devices", int(cpu_devices))
    if _STATE["cache"]:
        from ..compile.cache import enable

        _STATE["cache_dir"] = enable()
    try:
        jax.devices()
    except (RuntimeError, AssertionError, ValueError) as e:  # JAX ends an unusable choice either way
        why = (str(e).splitlines() or ["not installed or no device"])[0]
        raise ConfigError(f"platform {plat!r} (JAX_PLATFORMS / CRABGAIT_PLATFORM): no such JAX "
                          f"backend here ({why})") from None
    return jax


def _host_devices(value: str, chunk_size: int) -> int | None:
    """``--host-devices``: the number of JAX CPU devices to split this machine into, or ``None``
    to leave JAX's own choice (``XLA_FLAGS`` already forcing a count; under ``auto``, another
    platform or a multi-host run)."""
    from ..engine.kernel import CALL_SETS

    n = None
    if value != "auto":
        try:
            n = int(value)
        except ValueError:
            n = 0
        if n < 1:
            raise ConfigError(f"--host-devices = {value!r}: expected a positive integer or 'auto'")
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return None
    if n is not None:
        return n
    if _platform() != "cpu" or os.environ.get("CRABGAIT_COORDINATOR"):
        return None
    from ..io.provenance import usable_cores

    cores = usable_cores()
    # one device per core, but no more devices than a chunk has blocks of CALL_SETS sets
    return max(1, min(cores, chunk_size // CALL_SETS))


def _version_text() -> str:
    from ..compile.cache import cache_dir, describe
    from ..io.provenance import git_revision, versions

    v = versions()
    lines = [f"crabgait_jax {v.get('crabgait_jax')} (git {git_revision()})"]
    lines += [f"  {k} {val}" for k, val in v.items() if k != "crabgait_jax"]
    try:
        plat = _platform()
    except ConfigError as e:
        plat = f"invalid: {e}"
    lines.append(f"platform: {plat}")
    lines.append(describe(cache_dir() if _STATE["cache"] else None))
    return "\n".join(lines)


class _Version(argparse._VersionAction):
    """argparse's version action, its text made when asked (it runs git and reads the cache)."""

    def __call__(self, parser, namespace, values, option_string=None):
        if getattr(namespace, "no_cache", False):
            _STATE["cache"] = False
        parser._print_message(_version_text() + "\n", sys.stdout)
        parser.exit()


_LIST_FLAGS = ("--current", "--stride", "--hold-posture", "--posture", "--centre")


def _join_negative_lists(argv: list[str]) -> list[str]:
    """``--current -1,0`` → ``--current=-1,0``: argparse takes a value that starts with ``-``
    and holds a comma for a flag; a comma-separated list of numbers never is one."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a in _LIST_FLAGS and i + 1 < len(argv) and re.match(r"^-\.?\d", argv[i + 1]):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def _common() -> argparse.ArgumentParser:
    """Options every subcommand takes (after its name as well as before it)."""
    c = argparse.ArgumentParser(add_help=False)
    c.add_argument("--no-cache", dest="sub_no_cache", action="store_true",
                   help="do not use the persistent compilation cache (also CRABGAIT_CACHE_DIR=off)")
    return c


def config_with_slope(path, kind: str, slope_text, parse):
    """A sweep or optimiser config (``kind``: ``"sweeps"``, ``"optimize"``) read with ``parse(raw,
    name, folder)``, its ``[terrain]`` plane replaced by ``--slope DEG,DIR_DEG`` where given (the
    direction from the walking direction, as those configs' ``slope_direction``)."""
    from ..engine.ground import parse_slope_flag
    from ..io.config import read_toml, resolve_config

    p = resolve_config(path, kind)
    raw = read_toml(p)
    if slope_text is not None:
        g = parse_slope_flag(slope_text)
        keep = {k: v for k, v in (raw.get("terrain") or {}).items()
                if k.removesuffix("_deg") not in ("slope", "slope_direction")}
        raw["terrain"] = {**keep, "slope": g.slope, "slope_direction": g.direction}
    return parse(raw, p.name, p.parent)
