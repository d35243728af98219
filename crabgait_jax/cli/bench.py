"""``crabgait bench``: the side-by-side benchmark."""

from __future__ import annotations

from pathlib import Path
from .common import _common, _out_dir, _setup_jax


def cmd_bench(args) -> int:
    _out_dir(args.out)
    _setup_jax(False)
    from ..bench.runner import format_table, run_bench

    res = run_bench(args.quick, args.out, log=lambda s: print(s, flush=True))
    print(format_table(res))
    m = res["machine"]
    print(f"machine: {m['platform']}, {m['cpu_count']} CPUs, JAX backend {m['jax_backend']}")
    print(f"wrote {Path(args.out) / 'bench.json'} and scaling.png")
    return 0


def register(sub):
    b = sub.add_parser("bench", parents=[_common()], help="side-by-side benchmark: FK, IK, pipeline, compile, scaling, devices")
    b.add_argument("--quick", action="store_true", help="small sizes (about 2.5 minutes on a 2-core CPU)")
    b.add_argument("--out", default="results/bench", help="output folder (default results/bench)")
    b.set_defaults(func=cmd_bench)
