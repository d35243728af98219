"""Pictures: gait diagrams, joint traces, stick figures, GIFs, heatmaps, Pareto fronts
(:mod:`.plots`), drawn in worker processes that never import JAX (:mod:`.plot_worker`).

May import: :mod:`crabgait_jax.model` and below (plots take arrays, not configs).
"""
