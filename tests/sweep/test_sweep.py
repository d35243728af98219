"""The sweep engine: chunking, sharding, kill -9 and resume, config errors, outputs."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from helpers import xla_flags

from crabgait_jax.io.config import ConfigError
from crabgait_jax.sweep import parse_sweep_config, run_sweep

METRICS = ("speed", "ssm_min", "ssm_fluid_min", "nesm_min", "force_angle_min", "reachable",
           "joint_speed_max", "feasible")


def _cfg(**over):
    raw = {"robot": "cr200", "gaits": ["5d", "3c"], "motion": "straight", "samples_per_phase": 4,
           "chunk_size": 7, "fixed": {"period": 2.0, "lift": 0.2, "current_speed": 0.3},
           "axes": {"stride": {"start": 0.1, "stop": 0.9, "num": 5}, "body_height": {"values": [0.45, 0.6, 0.7]}}}
    raw.update(over)
    return raw


def _toml(raw):
    lines = []
    for k, v in raw.items():
        if not isinstance(v, dict):
            lines.append(f"{k} = {json.dumps(v)}")
    for k, v in raw.items():
        if isinstance(v, dict) and k != "axes":
            lines.append(f"[{k}]")
            lines += [f"{a} = {json.dumps(b)}" for a, b in v.items()]
    for a, spec in raw.get("axes", {}).items():
        lines.append(f"[axes.{a}]")
        lines += [f"{x} = {json.dumps(y)}" for x, y in spec.items()]
    return "\n".join(lines) + "\n"


def _results(d):
    with np.load(d / "results.npz") as z:
        return {k: z[k] for k in z.files if k != "meta"}


def _same(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.heavy
@pytest.mark.slow
def test_chunk_sizes_give_identical_results(tmp_path):
    a = run_sweep(parse_sweep_config(_cfg(chunk_size=7)), tmp_path / "a", progress=False)
    b = run_sweep(parse_sweep_config(_cfg(chunk_size=64)), tmp_path / "b", progress=False)
    assert a["N"] == b["N"] == 30
    assert a["chunks"] == 2 * 3 and b["chunks"] == 2
    _same(_results(tmp_path / "a"), _results(tmp_path / "b"))
    r = _results(tmp_path / "a")
    for k in METRICS:
        assert r[k].shape == (30,)
    assert list(r["gait_names"]) == ["5d", "3c"]
    np.testing.assert_allclose(r["stride"][:15], np.repeat(np.linspace(0.1, 0.9, 5), 3))
    # physical sanity: 3c is 4x faster than 5d at the same stride and period
    np.testing.assert_allclose(r["speed"][15:], 4 * r["speed"][:15], rtol=1e-6)
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    for k in ("config", "versions", "git_revision", "N", "compile_s", "run_s", "best_feasible"):
        assert k in s
    assert (tmp_path / "a" / "pareto.png").stat().st_size > 1000
    heat = sorted(p.name for p in (tmp_path / "a" / "heatmaps").glob("*.png"))
    assert "3c_ssm_fluid_min_stride_vs_body_height.png" in heat and len(heat) == 16  # 5 margins + 3 contact maps, x 2 gaits
    assert "3c_mu_required_max_stride_vs_body_height.png" in heat
    # the shared program fills its calls with the sub-batches of both gaits (chunk_size 7: 5d's
    # and 3c's in the same calls); each gait's sets through the program alone give the same bits
    _assert_each_gait_alone(parse_sweep_config(_cfg(chunk_size=7)), r)


def _assert_each_gait_alone(cfg, r):
    """Each gait's metrics in results ``r`` of the shared-program sweep ``cfg`` are the bits of
    its sets through the program alone (:func:`evaluate_sets`)."""
    from crabgait_jax.store import sets_for
    from crabgait_jax.sweep import evaluate_sets
    from crabgait_jax.sweep.driver import _flat_values

    assert cfg.program == "shared"
    n = cfg.per_gait
    full = _flat_values(cfg, sets_for(cfg, 0, n), n)
    for gi in range(len(cfg.gaits)):
        alone = evaluate_sets(cfg, gi, full)
        for k in METRICS:
            assert np.asarray(alone[k]).tobytes() == r[k][n * gi:n * (gi + 1)].tobytes(), (gi, k)


@pytest.mark.slow
@pytest.mark.heavy
def test_mixed_calls_across_the_whole_domain_give_each_gait_its_own_bits(tmp_path):
    """Random sets over every swept range, strides past the workspace included: the shared
    program's calls hold sub-batches of two gaits of different cycle lengths and chunks that span
    calls (700 sets a gait in chunks of 300: sub-batches 2 + 2 + 1 a gait, three calls of up to
    four), and each gait's metrics are the bits of its sets through the program alone and of
    another chunking."""
    axes = {"stride": {"start": 0.02, "stop": 1.2}, "body_height": {"start": 0.3, "stop": 0.9},
            "period": {"start": 0.5, "stop": 4.0}, "current_speed": {"start": 0.0, "stop": 1.5},
            "current_direction_deg": {"start": -180.0, "stop": 180.0}, "pitch_deg": {"start": -10, "stop": 10}}
    raw = _cfg(gaits=["4d", "3c"], sampling="random", num_samples=700, seed=11, axes=axes,
               fixed={"lift": 0.2})
    a = run_sweep(parse_sweep_config({**raw, "chunk_size": 300}), tmp_path / "a", progress=False,
                  plot_workers=0)
    run_sweep(parse_sweep_config({**raw, "chunk_size": 1000}), tmp_path / "b", progress=False, plot_workers=0)
    assert a["chunks"] == 6
    ra = _results(tmp_path / "a")
    _same(ra, _results(tmp_path / "b"))
    _assert_each_gait_alone(parse_sweep_config({**raw, "chunk_size": 300}), ra)
    for k in ("reachable", "feasible"):  # the domain reaches both verdicts
        assert 0 < ra[k].sum() < ra[k].size, k


@pytest.mark.slow
@pytest.mark.heavy
def test_plot_workers_draw_the_files_this_process_would(tmp_path):
    """A sweep's maps drawn by its plot worker processes (the default) are byte for byte the files
    drawn here, also when the workers died before they were used (everything is then drawn here),
    and the workers never import JAX."""
    from helpers import tiny_sweep

    from crabgait_jax.viz.plot_worker import PlotWorkers
    from crabgait_jax.sweep import open_finished, write_plots

    from crabgait_jax.sweep import load_sweep_config

    cfg_path = tmp_path / "s.toml"
    cfg_path.write_text(tiny_sweep())
    run_sweep(load_sweep_config(cfg_path), tmp_path / "w", progress=False, plot_workers=2)
    cfg, store, _ = open_finished(tmp_path / "w")
    (tmp_path / "here" / "heatmaps").mkdir(parents=True)
    write_plots(cfg, store, tmp_path / "here")
    with PlotWorkers(2) as dead:
        for p in dead.procs:
            p.kill()
            p.wait()
        (tmp_path / "dead" / "heatmaps").mkdir(parents=True)
        write_plots(cfg, store, tmp_path / "dead", dead)
    files = sorted(p.relative_to(tmp_path / "here") for p in (tmp_path / "here").rglob("*.png"))
    assert len(files) == 5 + 3 + 1  # the margins, the contact verdict's three maps, the front
    for f in files:
        want = (tmp_path / "here" / f).read_bytes()
        assert (tmp_path / "w" / f).read_bytes() == want and (tmp_path / "dead" / f).read_bytes() == want, f
    code = ("import sys\nfrom crabgait_jax.viz.plot_worker import serve\nimport crabgait_jax.viz.plots\n"
            "print('jax' in sys.modules)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0 and p.stdout.strip() == "False", p.stderr[-2000:]


def test_blitted_heatmaps_are_the_pixels_of_full_draws(tmp_path):
    """The sweep's heatmaps restore each grid's frame, ticks and labels and draw only what
    changes: the same pixels as a full draw of every map (two grids and axis-name pairs, masked
    cells, an all-masked map, zero contours, negative and positive colour limits)."""
    from PIL import Image

    from crabgait_jax.viz.plots import heatmaps

    rng = np.random.default_rng(0)
    x, y = np.linspace(0.1, 0.8, 7), np.linspace(0.4, 0.75, 5)
    jobs = []
    for i, (xl, yl, xs, ys) in enumerate([("stride", "body_height", x, y), ("stride", "period", x, y),
                                          ("period", "lift", y[:4], x[:3])]):
        for k in range(3):
            z = rng.normal(0.05 * k, 0.1, (len(ys), len(xs)))
            mask = z > -0.1 if k != 2 or i != 1 else np.zeros(z.shape, bool)
            jobs.append(dict(x=xs, y=ys, z=z, mask=mask, xlabel=xl, ylabel=yl, title=f"map {i}.{k}",
                             zlabel=f"m{k} [m]", cmap="RdYlGn" if k else "viridis"))
    for blit in (True, False):
        (tmp_path / str(blit)).mkdir()
        heatmaps([dict(j, path=tmp_path / str(blit) / f"{n}.png") for n, j in enumerate(jobs)], blit=blit)
    for n in range(len(jobs)):
        a, b = (np.asarray(Image.open(tmp_path / str(blit) / f"{n}.png").convert("RGBA"))
                for blit in (True, False))
        assert a.shape == b.shape == (495, 660, 4) and np.array_equal(a, b), n


@pytest.mark.slow
@pytest.mark.heavy
def test_shared_and_per_gait_programs_give_the_same_sweep(tmp_path):
    """kernel = "shared" (one compiled program for every gait, the default for small sweeps) and
    kernel = "per_gait" (a program per gait) write the same results — float32, measured bit for
    bit; asserted: identical verdicts, values to float32 rounding — under their own config hashes
    (the per-gait hash is the one sweeps had before the shared program)."""
    from crabgait_jax.sweep import SHARED_MAX_SETS, config_hash
    from crabgait_jax.sweep.config import _schedules

    shared = parse_sweep_config(_cfg(chunk_size=64, gaits=["3d", "3c"]))  # 3c padded to 3d's cycle
    per = parse_sweep_config(_cfg(chunk_size=64, gaits=["3d", "3c"], kernel="per_gait"))
    assert shared.program == "shared" and per.program == "per_gait"
    a = run_sweep(shared, tmp_path / "a", progress=False)
    b = run_sweep(per, tmp_path / "b", progress=False)
    assert a["hash"] != b["hash"] and len(a["compile_s"]) == len(b["compile_s"]) == 2
    ra, rb = _results(tmp_path / "a"), _results(tmp_path / "b")
    assert sorted(ra) == sorted(rb)
    for k in ra:
        if ra[k].dtype.kind in "fc":
            np.testing.assert_allclose(ra[k], rb[k], rtol=2e-6, atol=1e-6, err_msg=k)
        else:
            np.testing.assert_array_equal(ra[k], rb[k], err_msg=k)
    assert 0 < ra["feasible"].sum() < ra["feasible"].size
    # a folder of per-gait results resumed by a config that now picks the shared program: told how
    with pytest.raises(ConfigError, match='add kernel = "per_gait" to the config to resume it'):
        run_sweep(shared, tmp_path / "b", progress=False)
    big = parse_sweep_config({**_cfg(), "sampling": "random", "num_samples": SHARED_MAX_SETS + 1,
                              "axes": {"stride": {"start": 0.1, "stop": 0.9}}})
    assert big.program == "per_gait"
    # the per-gait hash does not depend on the program (it was the one this config had before the
    # shared program existed, until the contact verdict — its verdict key and its two metrics —
    # changed what every sweep computes: folders from before are recomputed, never resumed)
    assert config_hash(per, "robot", _schedules(per)) == "fb123651d020ff25b514"


@pytest.mark.slow
def test_resume_skips_finished_chunks_and_refuses_other_config(tmp_path):
    cfg = parse_sweep_config(_cfg())
    part = run_sweep(cfg, tmp_path / "s", progress=False, stop_after_chunks=2)
    assert part["stopped"]
    assert len(list((tmp_path / "s" / "checkpoint").glob("*.json"))) == 2
    full = run_sweep(cfg, tmp_path / "s", progress=False)
    assert full["computed_chunks"] == 4
    with pytest.raises(ConfigError, match="another config"):
        run_sweep(parse_sweep_config(_cfg(samples_per_phase=5)), tmp_path / "s", progress=False)
    # another config of the same program (a fixed value): refused, then recomputed with overwrite
    other = parse_sweep_config(_cfg(fixed={"period": 2.0, "lift": 0.15, "current_speed": 0.3}))
    with pytest.raises(ConfigError, match="another config"):
        run_sweep(other, tmp_path / "s", progress=False)
    again = run_sweep(other, tmp_path / "s", overwrite=True, progress=False)
    assert again["computed_chunks"] == again["chunks"]
    # the same config computed by other code (the package's source digest in sweep.json): never
    # resumed — refused, and recomputed with overwrite
    meta = tmp_path / "s" / "sweep.json"
    m = json.loads(meta.read_text())
    meta.write_text(json.dumps({**m, "source": "0" * 20}))
    with pytest.raises(ConfigError, match="other code"):
        run_sweep(other, tmp_path / "s", progress=False)
    redone = run_sweep(other, tmp_path / "s", overwrite=True, progress=False)
    assert redone["computed_chunks"] == redone["chunks"]
    assert json.loads(meta.read_text())["source"] == m["source"]
    resumed = run_sweep(other, tmp_path / "s", progress=False)  # the same code: resumed, nothing to compute
    assert resumed["computed_chunks"] == 0


def _env(tmp_path, **extra):
    env = dict(os.environ)
    env["XLA_FLAGS"] = xla_flags()  # the suite's, without a device count
    env.update(extra)
    return env


def _sweep_cmd(cfg_path, out):
    return [sys.executable, "-m", "crabgait_jax.cli", "sweep", str(cfg_path), "--out", str(out), "--quiet"]


@pytest.mark.slow
def test_kill_9_and_resume_is_bit_identical(tmp_path):
    raw = _cfg(gaits=["3c"], chunk_size=3, axes={"stride": {"start": 0.1, "stop": 0.7, "num": 6},
                                                 "body_height": {"values": [0.5, 0.6, 0.7]}})
    cfg = tmp_path / "k.toml"
    cfg.write_text(_toml(raw))
    ref = tmp_path / "ref"
    p = subprocess.run(_sweep_cmd(cfg, ref), env=_env(tmp_path), capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    out = tmp_path / "killed"
    proc = subprocess.Popen(_sweep_cmd(cfg, out), env=_env(tmp_path, CRABGAIT_CHUNK_PAUSE="0.5"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    chunks = out / "checkpoint"
    t0 = time.time()
    while time.time() - t0 < 120:
        if chunks.exists() and len(list(chunks.glob("*.json"))) >= 1:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_done = len(list(chunks.glob("*.json")))
    assert 1 <= n_done < 6, n_done
    assert not (out / "results.npz").exists()
    p = subprocess.run(_sweep_cmd(cfg, out), env=_env(tmp_path), capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert f"({n_done} resumed)" in p.stdout or f"{6 - n_done} of 6 chunks computed" in p.stdout, p.stdout
    _same(_results(ref), _results(out))


@pytest.mark.slow
@pytest.mark.heavy
def test_two_forced_host_devices_identical(tmp_path):
    raw = _cfg(gaits=["4c"], chunk_size=8)
    cfg = tmp_path / "d.toml"
    cfg.write_text(_toml(raw))
    one = subprocess.run(_sweep_cmd(cfg, tmp_path / "one"), env=_env(tmp_path), capture_output=True, text=True)
    assert one.returncode == 0, one.stderr
    two = subprocess.run(_sweep_cmd(cfg, tmp_path / "two"),
                         env=_env(tmp_path, XLA_FLAGS=xla_flags("--xla_force_host_platform_device_count=2")),
                         capture_output=True, text=True)
    assert two.returncode == 0, two.stderr
    assert "on 2 device(s)" in two.stdout and "on 1 device(s)" in one.stdout
    _same(_results(tmp_path / "one"), _results(tmp_path / "two"))
    # --host-devices splits the CPU the same way (and XLA_FLAGS, when set, wins)
    three = subprocess.run(_sweep_cmd(cfg, tmp_path / "three") + ["--host-devices", "2"],
                           env=_env(tmp_path), capture_output=True, text=True)
    assert three.returncode == 0, three.stderr
    assert "on 2 device(s)" in three.stdout, three.stdout
    _same(_results(tmp_path / "one"), _results(tmp_path / "three"))


@pytest.mark.parametrize("value", ["0", "two", "-1"])
def test_host_devices_bad_value(tmp_path, value):
    cfg = tmp_path / "d.toml"
    cfg.write_text(_toml(_cfg(gaits=["4c"])))
    p = subprocess.run(_sweep_cmd(cfg, tmp_path / "o") + ["--host-devices", value], env=_env(tmp_path),
                       capture_output=True, text=True)
    assert p.returncode == 2 and f"--host-devices = {value!r}" in p.stderr, (p.returncode, p.stderr)


BAD = [
    (dict(axes={"strid": {"start": 0.1, "stop": 0.5, "num": 3}}), "axes.strid", "unknown axis"),
    (dict(axes={"stride": {"start": 0.3, "stop": 0.3, "num": 3}}), "axes.stride", "empty range"),
    (dict(axes={"stride": {"start": 0.1, "stop": 0.3, "num": 0}}), "axes.stride.num = 0", "positive integer"),
    (dict(axes={"stride": {"values": []}}), "axes.stride.values", "empty"),
    (dict(gaits=["5d", "9z"]), "gaits[2] = '9z'", "unknown gait"),
    (dict(chunk_size=0), "chunk_size = 0", ">= 1"),
    (dict(fixed={"period": float("nan")}), "fixed.period = nan", "finite"),
    (dict(fixed={"period": -2.0}), "fixed.period = -2.0", "period must be > 0"),
    (dict(fixed={"colour": 1.0}), "fixed.colour", "unknown parameter"),
    (dict(motion="sideways"), "motion = 'sideways'", "expected one of"),
    (dict(sampling="random"), "num_samples", "needs num_samples"),
    (dict(axes={"stride": {"start": 0.1, "stop": 0.5, "num": 3}}, fixed={"stride": 0.2}), "axes.stride", "given twice"),
    (dict(kernel="fast"), "kernel = 'fast'", "expected one of"),
]


@pytest.mark.parametrize("over,field,msg", BAD)
def test_bad_sweep_configs(over, field, msg):
    with pytest.raises(ConfigError) as e:
        parse_sweep_config(_cfg(**over), "sw.toml")
    s = str(e.value)
    assert s.startswith("sw.toml: ") and field in s and msg in s, s


def test_bad_sweep_config_cli_exit_2(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(_toml(_cfg(chunk_size=-1)))
    p = subprocess.run(_sweep_cmd(cfg, tmp_path / "o"), capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "bad.toml: chunk_size = -1" in p.stderr


def test_random_sampling_is_seeded():
    from crabgait_jax.sweep import expand

    raw = _cfg(sampling="random", num_samples=50, seed=3,
               axes={"stride": {"start": 0.1, "stop": 0.5}, "pitch_deg": {"start": -5, "stop": 5}})
    a, b = expand(parse_sweep_config(raw)), expand(parse_sweep_config(raw))
    np.testing.assert_array_equal(a["stride"], b["stride"])
    assert a["pitch_deg"].min() >= -5 and a["pitch_deg"].max() <= 5
    c = expand(parse_sweep_config({**raw, "seed": 4}))
    assert not np.array_equal(a["stride"], c["stride"])
    # chunk by chunk: the sets of any index range are those of the whole table
    from crabgait_jax.store import sets_for

    cfg = parse_sweep_config(raw)
    for lo, hi in ((0, 7), (7, 50), (13, 14)):
        part = sets_for(cfg, lo, hi)
        for k in a:
            np.testing.assert_array_equal(part[k], a[k][lo:hi])
    assert abs(np.mean(expand(parse_sweep_config({**raw, "num_samples": 20000}))["stride"]) - 0.3) < 0.005


# ------------------------------------------------------------------------------------------
# the results store: labelled, the checkpoint, integrity
# ------------------------------------------------------------------------------------------

def test_store_is_a_labelled_dataset(tmp_path):
    import xarray as xr

    run_sweep(parse_sweep_config(_cfg(chunk_size=7)), tmp_path / "g", progress=False)
    ds = xr.open_zarr(tmp_path / "g" / "results.zarr")
    assert dict(ds.sizes) == {"gait": 2, "stride": 5, "body_height": 3}
    assert list(ds.gait.values) == ["5d", "3c"]
    np.testing.assert_allclose(ds.stride.values, np.linspace(0.1, 0.9, 5))
    r = _results(tmp_path / "g")
    for k in METRICS:
        np.testing.assert_array_equal(ds[k].values.reshape(-1), r[k], err_msg=k)
    assert ds.attrs["config_hash"] == json.loads((tmp_path / "g" / "sweep.json").read_text())["hash"]
    for k in ("config", "versions", "git_revision"):
        assert k in ds.attrs
    # a slice by label, as a user would take it
    sl = ds.ssm_fluid_min.sel(gait="3c", body_height=0.6)
    assert sl.dims == ("stride",) and np.all(np.isfinite(sl.values))
    raw = _cfg(sampling="random", num_samples=9, seed=1, chunk_size=4,
               axes={"stride": {"start": 0.1, "stop": 0.5}, "pitch_deg": {"start": -5, "stop": 5}})
    run_sweep(parse_sweep_config(raw), tmp_path / "r", progress=False)
    dr = xr.open_zarr(tmp_path / "r" / "results.zarr")
    assert dict(dr.sizes) == {"gait": 2, "sample": 9}
    assert "stride" in dr.coords and dr.stride.dims == ("sample",)
    np.testing.assert_array_equal(dr.stride.values, _results(tmp_path / "r")["stride"][:9])
    # CF attributes, so that xarray labels its plots: every variable and coordinate
    for d in (ds, dr):
        for k in METRICS:
            assert d[k].attrs["long_name"] and d[k].attrs["units"], k
        assert d.ssm_fluid_min.attrs["units"] == "m" and d.speed.attrs["units"] == "m/s"
        assert d.force_angle_min.attrs["units"] == "rad" and d.feasible.attrs["units"] == "1"
        assert d.stride.attrs == {"units": "m", "long_name": "stride length per cycle"}
        assert d.gait.attrs["long_name"].startswith("gait")
    assert dr.pitch_deg.attrs["units"] == "deg" and "pitch" in dr.pitch_deg.attrs["long_name"]
    assert ds.body_height.attrs["units"] == "m"


def _flip_one_byte(path):
    b = bytearray(path.read_bytes())
    b[len(b) // 2] ^= 0x40
    path.write_bytes(bytes(b))


def test_damaged_or_foreign_chunks_are_recomputed_never_used(tmp_path):
    import zarr

    cfg = parse_sweep_config(_cfg(chunk_size=7))  # 3 chunks per gait
    ref = tmp_path / "ref"
    run_sweep(cfg, ref, progress=False)
    out = tmp_path / "s"
    run_sweep(cfg, out, progress=False)
    store = out / "results.zarr"
    # a truncated zarr chunk, a bit-flipped one, a well-formed chunk with wrong values, a
    # marker of another config, and torn temporaries
    files = sorted(p for p in (store / "ssm_min" / "c").rglob("*") if p.is_file())
    files[0].write_bytes(files[0].read_bytes()[:5])
    _flip_one_byte(sorted(p for p in (store / "speed" / "c").rglob("*") if p.is_file())[1])
    g = zarr.open_group(str(store), mode="r+")
    g["nesm_min"][1, 0:2, :] = 7.0
    m = sorted((out / "checkpoint").glob("3c_*.json"))[-1]
    meta = json.loads(m.read_text())
    m.write_text(json.dumps({**meta, "hash": "0" * 20}))
    (out / "checkpoint" / ".x.json.1.tmp").write_text("torn")
    (out / ".summary.json.1.tmp").write_text("torn")
    (tmp_path / "s" / ".results.zarr.1.tmp").mkdir()
    again = run_sweep(cfg, out, progress=False)
    assert again["computed_chunks"] == 4, again["computed_chunks"]  # (5d, 0), (5d, 1), (3c, 0), (3c, 2)
    _same(_results(ref), _results(out))
    assert not list(out.rglob("*.tmp"))


@pytest.mark.slow
@pytest.mark.heavy
def test_old_results_never_pass_for_a_new_config(tmp_path):
    """With sweep.json deleted and the stride range changed, nothing old is reused (four sweeps:
    in the heavy runs; CI keeps the resume test, which refuses another config's store)."""
    out = tmp_path / "s"
    run_sweep(parse_sweep_config(_cfg(chunk_size=7)), out, progress=False)
    (out / "sweep.json").unlink()
    new = _cfg(chunk_size=7, axes={"stride": {"start": 0.2, "stop": 0.6, "num": 5},
                                   "body_height": {"values": [0.5, 0.6, 0.7]}})
    s = run_sweep(parse_sweep_config(new), out, progress=False)
    assert s["computed_chunks"] == s["chunks"] == 6
    fresh = tmp_path / "fresh"
    run_sweep(parse_sweep_config(new), fresh, progress=False)
    _same(_results(fresh), _results(out))
    # the same with the store's own metadata edited to claim the new config's hash
    import zarr

    run_sweep(parse_sweep_config(_cfg(chunk_size=7)), tmp_path / "t", progress=False)
    (tmp_path / "t" / "sweep.json").unlink()
    h_new = json.loads((fresh / "sweep.json").read_text())["hash"]
    g = zarr.open_group(str(tmp_path / "t" / "results.zarr"), mode="r+")
    g.attrs["config_hash"] = h_new
    s = run_sweep(parse_sweep_config(new), tmp_path / "t", progress=False)
    assert s["computed_chunks"] == 6  # the markers still name the old config
    _same(_results(fresh), _results(tmp_path / "t"))


def test_results_npz_skipped_above_its_limit(tmp_path, monkeypatch):
    import xarray as xr

    from crabgait_jax.sweep import driver as sw

    monkeypatch.setattr(sw, "NPZ_MAX_SETS", 10)
    lines = []
    s = run_sweep(parse_sweep_config(_cfg(chunk_size=7)), tmp_path / "big", progress=False,
                  log=lines.append)
    assert not (tmp_path / "big" / "results.npz").exists()
    assert s["results_npz"].startswith("skipped") and any("results.npz skipped" in ln for ln in lines)
    ds = xr.open_zarr(tmp_path / "big" / "results.zarr")
    assert ds.feasible.values.sum() == sum(s["feasible_count"].values())
    assert (tmp_path / "big" / "pareto.png").exists()


def test_pareto_front_is_the_non_dominated_set():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from crabgait_jax.viz.plots import pareto_front

    @settings(max_examples=60, deadline=None, derandomize=True)
    @given(st.lists(st.tuples(st.integers(0, 9), st.integers(0, 9)), min_size=1, max_size=40))
    def check(pts):
        s, m = np.array(pts, float).T
        idx = pareto_front(s, m)
        # brute force: a point is on the front when no other is at least as fast and strictly
        # better in margin, or strictly faster with at least its margin, and it is the first of
        # its equals in speed order
        for i in range(len(s)):
            dominated = np.any((s >= s[i]) & (m > m[i])) or np.any((s > s[i]) & (m >= m[i]))
            if dominated:
                assert i not in idx
        assert np.all(np.diff(s[idx]) >= 0)
        front = {(s[i], m[i]) for i in idx}
        nd = {(s[i], m[i]) for i in range(len(s))
              if not (np.any((s >= s[i]) & (m > m[i])) or np.any((s > s[i]) & (m >= m[i])))}
        assert front == nd

    check()


def test_chunk_plan_covers_any_grid_in_aligned_blocks():
    """Any grid shape and chunk size: the chunks cover every set exactly once, in order, each at
    most chunk_size sets, each one rectangular region inside one zarr chunk (block)."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from crabgait_jax.store import ChunkPlan

    @settings(max_examples=200, deadline=None, derandomize=True)
    @given(st.lists(st.integers(1, 9), min_size=1, max_size=4), st.integers(1, 300))
    def check(shape, chunk):
        p = ChunkPlan(tuple(shape), chunk)
        assert p.M == int(np.prod(shape))
        pos = 0
        for lo, hi in p.ranges:
            assert lo == pos and 0 < hi - lo <= chunk
            reg = p.region(lo, hi)
            size = [s.stop - s.start for s in reg]
            assert int(np.prod(size)) == hi - lo
            for s, b in zip(reg, p.block):  # within one block, starting on its boundary
                assert s.stop - s.start <= b and s.start % b == 0
            idx = np.ravel_multi_index(np.meshgrid(*[np.arange(s.start, s.stop) for s in reg],
                                                   indexing="ij"), tuple(shape)).reshape(-1)
            np.testing.assert_array_equal(idx, np.arange(lo, hi))
            pos = hi
        assert pos == p.M

    check()


def test_random_sets_stay_within_their_bounds_for_any_seed():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from crabgait_jax.store import sets_for

    @settings(max_examples=40, deadline=None, derandomize=True)
    @given(st.integers(0, 2**63 - 1), st.integers(0, 10**9), st.floats(-10, 10), st.floats(1e-6, 10))
    def check(seed, lo, a, width):
        raw = _cfg(sampling="random", num_samples=10**9 + 64, seed=seed,
                   axes={"pitch_deg": {"start": a, "stop": a + width},
                         "body_height": {"values": [0.5, 0.6, 0.7]}})
        cfg = parse_sweep_config(raw)
        s = sets_for(cfg, lo, lo + 64)
        assert np.all((s["pitch_deg"] >= a) & (s["pitch_deg"] < a + width))
        assert set(np.unique(s["body_height"])) <= {0.5, 0.6, 0.7}

    check()
