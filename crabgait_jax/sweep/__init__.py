"""Parameter sweeps: the config schema (:mod:`.config`), the chunked, sharded, resumable driver
(:mod:`.driver`), the labelled results store (:mod:`.store`), and what a finished sweep reports
(:mod:`.summary`). ``crabgait_jax.sweep`` re-exports the names users' scripts import.

May import: :mod:`crabgait_jax.engine`, :mod:`crabgait_jax.viz` and below.
"""

from ..engine.kernel import BLOCK, CALL_SETS, RESULT_METRICS, make_kernel
from .config import KERNELS, SHARED_MAX_SETS, Axis, SweepConfig, config_hash, expand, load_sweep_config, \
    parse_sweep_config, shared_samples
from .driver import NPZ_MAX_SETS, default_plot_workers, evaluate_sets, open_finished, run_sweep, set_values
from .summary import format_best_table, write_plots

__all__ = ["SweepConfig", "Axis", "load_sweep_config", "parse_sweep_config", "run_sweep", "expand",
           "open_finished", "set_values", "evaluate_sets", "format_best_table", "write_plots",
           "config_hash", "shared_samples", "default_plot_workers", "make_kernel", "BLOCK", "CALL_SETS",
           "RESULT_METRICS", "KERNELS", "SHARED_MAX_SETS", "NPZ_MAX_SETS"]
