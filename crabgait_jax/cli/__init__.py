"""``crabgait``: the command-line front end — the only module that parses flags and prints.

Bad input of any kind ends with one line on stderr naming the field and the value, exit code 2.
"""

from __future__ import annotations

import argparse
import os
import sys

from ..io.config import ConfigError
from . import bench, optimize, physics, robot, runs, sweep
from .common import EXIT_BAD_INPUT, EXIT_CODES, _Parser, _STATE, _Version, _join_negative_lists


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="crabgait", description="Static gaits of the subsea hexapod Crabster (CR200): "
                "kinematics, gaits, stability margins, sweeps, tuning, benchmarks.",
                epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action=_Version,
                   help="print package and dependency versions, the platform and the compile cache")
    p.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent compilation cache (also CRABGAIT_CACHE_DIR=off)")
    sub = p.add_subparsers(dest="cmd", parser_class=_Parser, metavar="COMMAND")

    for register in _GROUPS:
        register(sub)
    return p


_GROUPS = (robot.register, runs.register, sweep.register, optimize.register, bench.register,
           physics.register)  # one module per command group, in the order of the help


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_negative_lists(list(sys.argv[1:] if argv is None else argv)))
    _STATE["cache"] = not (args.no_cache or getattr(args, "sub_no_cache", False))
    if not getattr(args, "cmd", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"crabgait {args.cmd}: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:  # what the checks up front cannot see coming: a full disk, a lost mount
        what = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"crabgait {args.cmd}: {what}{e.strerror or e} (nothing half-written is kept)",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"crabgait {args.cmd}: interrupted", file=sys.stderr)
        return 130


def entry():
    """The ``crabgait`` program (and ``python -m crabgait_jax.cli``): :func:`main`, then the
    process ends without Python's teardown — tearing JAX's backend, LLVM's compiled code and the
    loaded modules down costs ≈ 0.35 s after the last file is written (measured on the default
    sweep), which a command-line user waits through for nothing. Every file a command writes is
    complete before ``main`` returns (atomic writes, joined threads, ended plot workers); the
    output streams are flushed here. The normal exit (atexit handlers, module teardown) is kept
    where something relies on it: while a thread other than a daemon is still running (a compile
    that an error cut short, whose compile-cache entry is written non-atomically: the normal exit
    waits for it), under a tracer, profiler or coverage, in a multi-host run (JAX shuts the
    coordination service down at exit), or with ``CRABGAIT_CLEAN_EXIT=1``."""
    import threading

    code = main()
    busy = [t for t in threading.enumerate()
            if t is not threading.main_thread() and t.is_alive() and not t.daemon]
    clean = (busy or os.environ.get("CRABGAIT_CLEAN_EXIT", "") not in ("", "0")
             or os.environ.get("CRABGAIT_COORDINATOR")
             or sys.gettrace() is not None or sys.getprofile() is not None or "coverage" in sys.modules)
    if clean:
        sys.exit(code)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (``| head``): nothing more can be said
            pass
    os._exit(code)


if __name__ == "__main__":
    entry()
