"""Speed against fluid stability margin, one Pareto front per gait: stride x period grid in a
0.5 m/s head-on current at body height 0.65 m."""

from _common import out_dir

from crabgait_jax.sweep import format_best_table, parse_sweep_config, run_sweep

out = out_dir(__file__, x64=False)
cfg = parse_sweep_config({
    "robot": "cr200", "gaits": ["5d", "5c", "4d", "4c", "3d", "3c"], "motion": "straight",
    "samples_per_phase": 8, "chunk_size": 4096,
    "fixed": {"lift": 0.2, "body_height": 0.65, "current_speed": 0.5, "current_direction_deg": 180.0},
    "axes": {"stride": {"start": 0.05, "stop": 0.8, "num": 24}, "period": {"start": 0.6, "stop": 3.0, "num": 25}},
}, "07_pareto")
summary = run_sweep(cfg, out, overwrite=True)
print(format_best_table(summary))
print(f"wrote {out / 'pareto.png'}")
