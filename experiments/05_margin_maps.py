"""Stride x body-height margin maps for every gait (the main job's sweep, in a 0.5 m/s head-on
current): heatmaps of ssm, ssm_fluid, nesm and force angle with infeasible cells masked."""

from _common import out_dir

from crabgait_jax.sweep import format_best_table, load_sweep_config, run_sweep

out = out_dir(__file__, x64=False)
cfg = load_sweep_config("default")
summary = run_sweep(cfg, out, overwrite=True)
print(f"{summary['N']} parameter sets, compile {sum(summary['compile_s'].values()):.1f} s, "
      f"run {summary['run_s']:.1f} s")
print(format_best_table(summary))
print(f"heatmaps in {out / 'heatmaps'}")
