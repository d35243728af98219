"""``crabgait bench``: side-by-side throughput in one run, as ratios and medians — the in-process
rows (:mod:`.kernels`), the rows in fresh interpreters (:mod:`.processes`), the run and its table
(:mod:`.runner`), and the independent NumPy implementation every row is compared with
(:mod:`.numpy_ref`).

May import: anything below :mod:`crabgait_jax.cli`.
"""

from .kernels import ik_targets
from .runner import format_table, run_bench

__all__ = ["run_bench", "format_table", "ik_targets"]
