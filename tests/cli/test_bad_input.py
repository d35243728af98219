"""Every expected failure class of the CLI is one line on stderr naming the file, field or flag
and the value, exit code 2, with nothing half-written left behind (the table in the README,
"What bad input gets you"). In-process through ``cli.main`` (each case fails before any kernel
compiles), plus subprocess checks that no traceback escapes."""

import errno
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from crabgait_jax import cli
from crabgait_jax.io.config import config_dir


@pytest.fixture(autouse=True)
def _keep_x64():
    yield
    jax.config.update("jax_enable_x64", True)


def _main(capsys, *argv):
    try:
        rc = cli.main(list(argv))
    except SystemExit as e:  # argparse's own exits
        rc = e.code
    out, err = capsys.readouterr()
    return rc, out, err


def _one_line(err):
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture()
def files(tmp_path):
    f = {}
    f["latin1"] = tmp_path / "latin1.toml"
    f["latin1"].write_bytes("name = \"caf\xe9\"\n".encode("latin-1"))
    f["dir_toml"] = tmp_path / "folder.toml"
    f["dir_toml"].mkdir()
    f["bad_toml"] = tmp_path / "bad.toml"
    f["bad_toml"].write_text("gaits = [\n")
    f["a_file"] = tmp_path / "a_file"
    f["a_file"].write_text("x")
    f["out_dir"] = tmp_path / "existing_dir"
    f["out_dir"].mkdir()
    return f


@pytest.mark.parametrize("cmd", ["sweep", "optimize"])
@pytest.mark.parametrize("which,needle", [
    ("latin1", "not UTF-8 text"), ("dir_toml", "is a directory"), ("bad_toml", "not valid TOML"),
    ("missing", "no such file"),
])
def test_config_files_that_cannot_be_read(capsys, tmp_path, files, cmd, which, needle):
    path = files.get(which, tmp_path / "missing.toml")
    rc, _, err = _main(capsys, cmd, str(path), "--out", str(tmp_path / "o"))
    line = _one_line(err)
    assert rc == 2 and needle in line and path.name in line, line
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("which,needle", [("latin1", "not UTF-8"), ("dir_toml", "is a directory")])
def test_robot_and_run_configs_that_cannot_be_read(capsys, tmp_path, files, which, needle):
    for argv in (["export-mjcf", "--robot", str(files[which]), "--out", str(tmp_path / "x.xml")],
                 ["simulate", "--config", str(files[which]), "--out", str(tmp_path / "r.npz")]):
        rc, _, err = _main(capsys, *argv)
        assert rc == 2 and needle in _one_line(err), err


@pytest.mark.parametrize("argv,needle", [
    (["export-mjcf", "--out", "{out_dir}"], "is a directory, expected a file name"),
    (["export-mjcf", "--out", "{a_file}/x.xml"], "lies below the file"),
    (["simulate", "--gait", "3c", "--out", "{out_dir}"], "is a directory, expected a file name"),
    (["simulate", "--gait", "3c", "--out", "{a_file}/r.npz"], "lies below the file"),
    (["sweep", "smoke", "--out", "{a_file}"], "is a file, expected a folder"),
    (["sweep", "smoke", "--out", "{a_file}/deeper"], "lies below the file"),
    (["optimize", "smoke", "--out", "{a_file}/o"], "lies below the file"),
    (["demo", "--out", "{a_file}"], "is a file, expected a folder"),
    (["bench", "--quick", "--out", "{a_file}/b"], "lies below the file"),
    (["sweep", "smoke", "--out", "/proc/crabgait-no/such"], "cannot create the folder"),
    (["plot", "{run}", "--out", "{a_file}"], "is a file, expected a folder"),
])
def test_outputs_that_cannot_be_written(capsys, tmp_path, files, argv, needle):
    run = tmp_path / "run.npz"
    np.savez(run, t=np.zeros(3))  # never reached: the plot case fails on its input first
    fmt = {**{k: str(v) for k, v in files.items()}, "run": str(run)}
    argv = [a.format(**fmt) for a in argv]
    rc, _, err = _main(capsys, *argv)
    line = _one_line(err)
    assert rc == 2 and "--out" in line, line
    if argv[0] != "plot":
        assert needle in line, line
    assert not (files["a_file"].parent / "deeper").exists()


def test_disk_full_while_writing_is_one_line_and_leaves_nothing(capsys, tmp_path, monkeypatch):
    from crabgait_jax.io import atomic as _atomic

    class Full:  # a file on a full disk: part of the data lands, then the write fails
        def __init__(self, path, mode):
            self.f, self.path = open(path, mode), path

        def write(self, data):
            self.f.write(data[:7])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.path))

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    monkeypatch.setattr(_atomic, "open", Full, raising=False)
    out = tmp_path / "cr200.xml"
    rc, _, err = _main(capsys, "export-mjcf", "--out", str(out))
    line = _one_line(err)
    assert rc == 2 and "No space left on device" in line, line
    assert list(tmp_path.iterdir()) == []  # neither the file nor its temporary


def _run_like(path, **arrays):
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("kind,needle", [
    ("text", "not a readable .npz"), ("truncated", "not a readable .npz"),
    ("no_run_arrays", "missing arrays"), ("sweep", "is a sweep's results.npz"),
    ("directory", "is a directory"), ("pickled", "never loaded"), ("missing", "no such file"),
    ("wrong_shape", "has shape"),
])
def test_plot_of_anything_but_a_run(capsys, tmp_path, kind, needle):
    p = tmp_path / f"{kind}.npz"
    if kind == "text":
        p.write_text("not a zip\n")
    elif kind == "truncated":
        _run_like(tmp_path / "full.npz", t=np.arange(1000.0), q=np.zeros((1000, 6, 4)))
        p.write_bytes((tmp_path / "full.npz").read_bytes()[:700])
    elif kind == "no_run_arrays":
        _run_like(p, x=np.zeros(3))
    elif kind == "sweep":
        _run_like(p, feasible=np.zeros(4, bool), stride=np.zeros(4), gait_names=np.array(["3c"]))
    elif kind == "directory":
        p.mkdir()
    elif kind == "pickled":
        np.savez(p, t=np.array([{"a": 1}], dtype=object))
    elif kind == "wrong_shape":
        from crabgait_jax.engine.run import NPZ_FIELDS

        _run_like(p, gait_names=np.array(["3c"]), **{k: np.zeros((5, 2)) for k in NPZ_FIELDS})
    rc, _, err = _main(capsys, "plot", str(p), "--out", str(tmp_path / "plots"))
    line = _one_line(err)
    assert rc == 2 and needle in line and p.name in line, line
    assert not (tmp_path / "plots").exists()  # no empty plots folder left behind


@pytest.mark.parametrize("argv", [
    ["simulate", "--gait", "3c", "--current", "-1,0"],
    ["simulate", "--gait", "3c", "--current=-1,0"],
])
def test_negative_numbers_in_comma_flags(capsys, tmp_path, argv):
    rc, _, err = _main(capsys, *argv, "--out", str(tmp_path / "r.npz"))
    # parsed as a value (not taken for a flag): refused for what it says, a negative speed
    assert rc == 2 and "--current speed = -1.0: expected a non-negative" in _one_line(err), err


def test_join_negative_lists():
    j = cli._join_negative_lists
    assert j(["simulate", "--stride", "-0.3,0", "--centre", "-.1,0,0", "--gait", "3c"]) == [
        "simulate", "--stride=-0.3,0", "--centre=-.1,0,0", "--gait", "3c"]
    assert j(["--current", "--out"]) == ["--current", "--out"]  # a flag stays a flag


@pytest.mark.parametrize("spec,needle", [
    ("start = 0.5\nstop = 0.1\nnum = 4", "stop must be above start"),
    ("start = 0.5\nstop = 0.5\nnum = 4", "stop must be above start"),
])
@pytest.mark.parametrize("sampling", ["grid", "random"])
def test_descending_range_refused_by_grid_and_random_alike(capsys, tmp_path, spec, needle, sampling):
    head = (config_dir() / "sweeps" / "smoke.toml").read_text().split("[axes.stride]")[0]
    if sampling == "random":
        head = head.replace('motion = "straight"', 'motion = "straight"\nsampling = "random"\nnum_samples = 8')
        spec = "\n".join(ln for ln in spec.splitlines() if not ln.startswith("num"))
    cfg = tmp_path / "s.toml"
    cfg.write_text(head + "[axes.stride]\n" + spec + "\n")
    rc, _, err = _main(capsys, "sweep", str(cfg), "--out", str(tmp_path / "o"))
    line = _one_line(err)
    assert rc == 2 and "axes.stride" in line and needle in line, line


def test_every_option_has_a_help_line():
    parser = cli.build_parser()
    subs = [a for a in parser._actions if isinstance(a, __import__("argparse")._SubParsersAction)][0]
    missing = []
    for name, sp in [("crabgait", parser), *subs.choices.items()]:
        for a in sp._actions:
            if a.help in (None, "") and not isinstance(a, type(subs)):
                missing.append(f"{name} {'/'.join(a.option_strings) or a.dest}")
    assert not missing, missing
    assert "exit codes:" in parser.format_help()


def test_version_is_argparse_version_action(capsys):
    import argparse

    parser = cli.build_parser()
    act = next(a for a in parser._actions if "--version" in a.option_strings)
    assert isinstance(act, argparse._VersionAction)
    rc, out, _ = _main(capsys, "--version")
    import crabgait_jax

    assert rc == 0 and out.startswith(f"crabgait_jax {crabgait_jax.__version__} ")


def test_no_traceback_escapes_in_a_fresh_process(tmp_path):
    (tmp_path / "latin1.toml").write_bytes(b"x = \"\xe9\"\n")
    for argv in (["sweep", str(tmp_path / "latin1.toml"), "--out", str(tmp_path / "o")],
                 ["plot", str(tmp_path / "latin1.toml")]):
        p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", *argv], capture_output=True,
                           text=True)
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1, p.stderr


@pytest.mark.parametrize("cmd", [["simulate", "--gait", "3c"], ["replay", "run.npz"]])
def test_currents_beyond_the_load_model_refused(capsys, tmp_path, cmd):
    """``--current 100,90`` is refused before anything runs, as is a sweep axis beyond 5 m/s."""
    rc, _, err = _main(capsys, *cmd, "--current", "100,90", "--out", str(tmp_path / "r"))
    assert rc == 2 and "--current speed = 100.0: expected at most 5.0 m/s" in _one_line(err), err


def test_sweep_current_beyond_the_load_model_refused():
    from crabgait_jax.io.config import ConfigError
    from crabgait_jax.sweep import parse_sweep_config

    with pytest.raises(ConfigError, match=r"current_speed must be <= 5.0 m/s"):
        parse_sweep_config({"gaits": ["3c"], "fixed": {"current_speed": 12.0}})


def test_bad_ground_is_one_line(capsys, tmp_path):
    """The ground: a slope at or beyond 60° (flag and config), a height map with NaN or of the
    wrong shape, a cell size of 0, a sweep whose feet would leave its map, a slope per segment."""
    out = str(tmp_path / "r.npz")
    rc, _, err = _main(capsys, "simulate", "--gait", "3c", "--slope", "65,0", "--out", out)
    assert rc == 2 and "--slope 65,0: the slope 65 deg must be at least 0 and below 60 deg" in _one_line(err)
    H = np.zeros((5, 6))
    H[1, 2] = np.nan
    np.save(tmp_path / "nan.npy", H)
    np.save(tmp_path / "small.npy", np.zeros((5, 6)))
    run = tmp_path / "run.toml"
    cases = [('[terrain]\nheightmap = "nan.npy"\ncell = 0.5\n', "terrain.heightmap = 'nan.npy': heights[1, 2] = nan"),
             ('[terrain]\nheightmap = "small.npy"\ncell = 0\n', "terrain.cell = 0: expected a positive number"),
             ('[terrain]\nslope_deg = 75\n', "terrain.slope_deg = 75: slope must be < 1.0472 rad (60 deg)")]
    for text, needle in cases:
        run.write_text(text + '[[segments]]\ngait = "3c"\n')
        rc, _, err = _main(capsys, "simulate", "--config", str(run), "--out", out)
        assert rc == 2 and needle in _one_line(err), err
    run.write_text('[[segments]]\ngait = "3c"\nslope_deg = 10\n')
    rc, _, err = _main(capsys, "simulate", "--config", str(run), "--out", out)
    assert rc == 2 and "segments[1].slope_deg = 10: the ground is the run's" in _one_line(err)
    assert not os.path.exists(out)
    from crabgait_jax.io.config import ConfigError
    from crabgait_jax.sweep import parse_sweep_config
    from crabgait_jax.sweep.driver import check_on_map

    cfg = parse_sweep_config({"gaits": ["3c"], "terrain": {"heightmap": "small.npy", "cell": 0.2},
                              "axes": {"stride": {"values": [0.2, 0.4]}}}, "sweep.toml", tmp_path)
    with pytest.raises(ConfigError, match=r"sweep.toml: terrain.heightmap = .*small.npy' covers x -0.5 to 0.5 m, y "
                                          r"-0.4 to 0.4 m: the sweep's feet reach 2.386 m .* outside the map"):
        check_on_map(cfg, __import__("crabgait_jax").load_robot("cr200"))


def test_slope_flag_of_sweeps_and_the_optimiser(tmp_path):
    """``--slope DEG,DIR_DEG`` of ``sweep`` and ``optimize``: the plane as the configs' fixed slope
    (the plane program), the config's own plane replaced; a slope also in ``[fixed]`` refused."""
    import math

    from crabgait_jax.cli.common import config_with_slope
    from crabgait_jax.io.config import ConfigError
    from crabgait_jax.optimize.config import parse_optimize_config
    from crabgait_jax.sweep.config import parse_sweep_config

    c = config_with_slope("smoke", "sweeps", "12,90", parse_sweep_config)
    assert c.fixed["slope"] == pytest.approx(math.radians(12)) and c.kernel_spec().terrain == "plane"
    assert config_with_slope("smoke", "sweeps", None, parse_sweep_config).kernel_spec().terrain == "flat"
    o = config_with_slope("smoke", "optimize", "8", lambda r, n, _: parse_optimize_config(r, n))
    assert o.on_terrain and o.fixed["slope_direction"] == 0.0
    f = tmp_path / "s.toml"
    f.write_text('gaits = ["3c"]\n[terrain]\nslope_deg = 5\n[fixed]\nslope_deg = 3\n')
    with pytest.raises(ConfigError, match=r"s.toml: terrain.slope = .*slope is given twice"):
        config_with_slope(str(f), "sweeps", "10,0", parse_sweep_config)
