"""Tune the cosine-trajectory parameters with optax: the config schema (:mod:`.config`), one gait's
problem on the sweep's kernel (:mod:`.problem`), and the multi-start loop with its hard-metric
polish (:mod:`.loop`). ``crabgait_jax.optimize`` re-exports the names users' scripts import.

May import: :mod:`crabgait_jax.engine` and below.
"""

from .config import GRADIENTS, MARGINS, OBJECTIVES, OPTIMIZERS, SCHEDULES, OptimizeConfig, json_safe, \
    load_optimize_config, parse_optimize_config
from .loop import POLISH_STARTS, best_run, optimize_gait, run_cycle_minima
from .problem import Problem, bounded, central_difference, fd_stencil, pad_calls, unbounded

__all__ = ["OptimizeConfig", "load_optimize_config", "parse_optimize_config", "optimize_gait", "best_run",
           "run_cycle_minima", "OBJECTIVES", "MARGINS", "OPTIMIZERS", "SCHEDULES", "GRADIENTS",
           "POLISH_STARTS", "Problem", "bounded", "unbounded", "pad_calls", "fd_stencil",
           "central_difference", "json_safe"]
