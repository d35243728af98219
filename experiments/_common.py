"""Shared set-up for the numbered experiments: float64, CPU, an output folder per script."""

import os
import sys
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def out_dir(script: str, x64: bool = True) -> Path:
    jax.config.update("jax_enable_x64", x64)
    d = ROOT / "results" / "experiments" / Path(script).stem
    d.mkdir(parents=True, exist_ok=True)
    print(f"[{Path(script).stem}] writing to {d}", file=sys.stderr)
    return d
