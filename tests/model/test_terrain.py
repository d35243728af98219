"""The ground model: plane and height-map heights against hand values, gradients against finite
differences and check_grads, the feet's plane, the body's tilt, and the config's refusals."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from crabgait_jax.engine.ground import parse_slope_flag, read_terrain
from crabgait_jax.io.config import ConfigError, Ctx
from crabgait_jax.model.terrain import (fit_gradient, ground_frame, height, support_gradient, surface, terrain,
                                        tilt, unit_normal)


def test_plane_heights_by_hand():
    """z = tan(slope) (x cos dir + y sin dir): 30° rising to +y, 45° rising to -x."""
    t = terrain(math.radians(30.0), math.pi / 2, xp=np)
    assert float(height(t, np.array(2.0), np.array(3.0), np)) == pytest.approx(3.0 / math.sqrt(3.0), abs=1e-12)
    t = terrain(math.radians(45.0), math.pi, xp=np)
    h, gx, gy = surface(t, np.array(1.5), np.array(-7.0), np)
    assert (float(h), float(gx), float(gy)) == pytest.approx((-1.5, -1.0, 0.0), abs=1e-12)
    assert float(height(terrain(0.0, 1.0, xp=np), np.array(5.0), np.array(5.0), np)) == 0.0  # flat: exactly 0


def _map(seed=0, ny=5, nx=7):
    return np.random.default_rng(seed).uniform(-0.2, 0.3, (ny, nx))


def test_height_map_nodes_cells_and_edges():
    """Bilinear: the nodes' own heights, a cell's centre the mean of its corners, the edge value
    beyond the map; the plane adds to it."""
    H = _map()
    t = terrain(0.0, 0.0, H, 0.5, (-1.5, -1.0), xp=np)
    j, i = np.meshgrid(np.arange(5), np.arange(7), indexing="ij")
    x, y = -1.5 + 0.5 * i, -1.0 + 0.5 * j
    np.testing.assert_allclose(height(t, x, y, np), H, atol=1e-12)
    np.testing.assert_allclose(height(t, np.array(-1.25), np.array(-0.75), np), H[:2, :2].mean(), atol=1e-12)
    assert float(height(t, np.array(-9.0), np.array(-9.0), np)) == pytest.approx(H[0, 0])
    tp = terrain(math.radians(10.0), 0.3, H, 0.5, (-1.5, -1.0), xp=np)
    plane = math.tan(math.radians(10.0)) * (x * math.cos(0.3) + y * math.sin(0.3))
    np.testing.assert_allclose(height(tp, x, y, np), H + plane, atol=1e-12)


def test_gradients_against_finite_differences_and_check_grads():
    t = terrain(math.radians(12.0), 1.1, _map(1), 0.5, (-1.5, -1.0), dtype=jnp.float64)
    rng = np.random.default_rng(2)
    x, y = rng.uniform(-1.4, 1.4, 50), rng.uniform(-0.9, 0.9, 50)
    _, gx, gy = surface(t, jnp.asarray(x), jnp.asarray(y))
    e = 1e-6
    hx = (height(t, jnp.asarray(x + e), jnp.asarray(y)) - height(t, jnp.asarray(x - e), jnp.asarray(y))) / (2 * e)
    hy = (height(t, jnp.asarray(x), jnp.asarray(y + e)) - height(t, jnp.asarray(x), jnp.asarray(y - e))) / (2 * e)
    np.testing.assert_allclose(gx, hx, atol=1e-6)
    np.testing.assert_allclose(gy, hy, atol=1e-6)
    check_grads(lambda s, x, y: surface(terrain(s, 0.4, dtype=jnp.float64), x, y)[0],
                (jnp.asarray(0.3), jnp.asarray(0.7), jnp.asarray(-0.2)), order=2, modes=("fwd", "rev"))
    check_grads(lambda x, y: height(t, x, y), (jnp.asarray(0.13), jnp.asarray(0.21)), order=1,
                modes=("fwd", "rev"))


def test_feet_plane_tilt_and_frame():
    """The least-squares plane through points of a plane is that plane; the tilt puts the body's
    z axis on the ground normal at any heading; the ground frame is orthonormal and right-handed."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        gx, gy = rng.uniform(-1.0, 1.0, 2)
        x, y = rng.uniform(-1.5, 1.5, (2, 6))
        fx, fy = fit_gradient(x, y, 0.3 + gx * x + gy * y, 0, np)
        assert (float(fx), float(fy)) == pytest.approx((gx, gy), abs=1e-12)
        yaw = rng.uniform(-np.pi, np.pi)
        roll, pitch = tilt(gx, gy, yaw, np)
        c, s = np.cos([roll, pitch, yaw]), np.sin([roll, pitch, yaw])
        Rx = np.array([[1, 0, 0], [0, c[0], -s[0]], [0, s[0], c[0]]])
        Ry = np.array([[c[1], 0, s[1]], [0, 1, 0], [-s[1], 0, c[1]]])
        Rz = np.array([[c[2], -s[2], 0], [s[2], c[2], 0], [0, 0, 1]])
        R = Rz @ Ry @ Rx  # the body attitude, R = Rz(yaw) Ry(pitch) Rx(roll)
        n = np.array(unit_normal(gx, gy, np))
        np.testing.assert_allclose(R[:, 2], n, atol=1e-12)
        t1, t2 = ground_frame(list(n), np)
        B = np.array([t1, t2, n], float)
        np.testing.assert_allclose(B @ B.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(B) == pytest.approx(1.0)
    t = terrain(0.2, 0.5, xp=np)
    sx, sy = support_gradient(t, rng.uniform(-1, 1, (6, 4)), rng.uniform(-1, 1, (6, 4)), 0, np)
    assert sx.shape == (4,) and np.allclose(sx, math.tan(0.2) * math.cos(0.5))


def test_terrain_config_refusals(tmp_path):
    """One line naming field and value: slope at 60° or beyond, non-finite, a map with NaN, of
    the wrong shape, a cell size ≤ 0; the flag's DEG,DIR_DEG."""
    c = Ctx("run.toml").sub("terrain")
    with pytest.raises(ConfigError, match=r"terrain.slope_deg = 60: slope must be < 1.0472 rad \(60 deg\)"):
        read_terrain(c, {"slope_deg": 60})
    with pytest.raises(ConfigError, match="finite"):
        read_terrain(c, {"slope_deg": float("nan")})
    H = _map()
    H[2, 3] = np.nan
    np.save(tmp_path / "nan.npy", H)
    with pytest.raises(ConfigError, match=r"heights\[2, 3\] = nan"):
        read_terrain(c, {"heightmap": str(tmp_path / "nan.npy"), "cell": 0.5})
    np.save(tmp_path / "line.npy", np.zeros(7))
    with pytest.raises(ConfigError, match=r"shape \(7,\)"):
        read_terrain(c, {"heightmap": str(tmp_path / "line.npy"), "cell": 0.5})
    np.save(tmp_path / "ok.npy", _map())
    with pytest.raises(ConfigError, match="terrain.cell = 0: expected a positive number"):
        read_terrain(c, {"heightmap": "ok.npy", "cell": 0}, tmp_path)
    with pytest.raises(ConfigError, match="no such file"):
        read_terrain(c, {"heightmap": "missing.npy", "cell": 0.5}, tmp_path)
    g = read_terrain(c, {"heightmap": "ok.npy", "cell": 0.5, "attitude": "follow", "slope_deg": 5}, tmp_path)
    assert g.heightmap.extent() == (-1.5, 1.5, -1.0, 1.0) and g.attitude == "follow" and not g.flat
    for bad, msg in (("65,0", "below 60 deg"), ("12,x", "expected numbers"), ("inf", "finite"), ("1,2,3", "DEG")):
        with pytest.raises(ConfigError, match=msg):
            parse_slope_flag(bad)
    assert parse_slope_flag("12,90").direction == pytest.approx(math.pi / 2)
