"""Gaits as data: the twelve gait x motion schedules of the digest, validation, the CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest

from crabgait_jax.io.config import ConfigError
from crabgait_jax.gaits import _validate_gait, get_schedule, load_gaits
from crabgait_jax.io.config import Ctx

DIGEST = {
    ("5d", "straight"): ([[1], [5], [3], [4], [2], [6]], [1, 2, 3, 7, 4, 5, 6, 7]),
    ("5c", "straight"): ([[1], [5], [3], [4], [2], [6]], [1, 2, 3, 4, 5, 6]),
    ("4d", "straight"): ([[1, 5], [2, 6], [3, 4]], [1, 4, 2, 4, 3, 4]),
    ("4c", "straight"): ([[1, 5], [2, 6], [3, 4]], [1, 2, 3]),
    ("3d", "straight"): ([[1, 3, 5], [2, 4, 6]], [1, 3, 2, 3]),
    ("3c", "straight"): ([[1, 3, 5], [2, 4, 6]], [1, 2]),
    ("5d", "rotation"): ([[1], [5], [3], [4], [2], [6]], [1, 2, 3, 4, 5, 6, 7]),
    ("5c", "rotation"): ([[1], [5], [3], [4], [2], [6]], [1, 2, 3, 4, 5, 6]),
    ("4d", "rotation"): ([[1, 5], [2, 6], [3, 4]], [1, 2, 3, 4]),
    ("4c", "rotation"): ([[1, 5], [2, 6], [3, 4]], [1, 2, 3]),
    ("3d", "rotation"): ([[1, 3, 5], [2, 4, 6]], [1, 2, 3]),
    ("3c", "rotation"): ([[1, 3, 5], [2, 4, 6]], [1, 2]),
}


@pytest.mark.parametrize("gait,motion", sorted(DIGEST))
def test_schedules_match_digest(gait, motion):
    L, S = DIGEST[(gait, motion)]
    s = get_schedule(gait, motion)
    assert [list(r) for r in s.L_pair] == L
    assert list(s.S) == S
    assert s.continuous == gait.endswith("c")
    np.testing.assert_allclose(s.body_fraction.sum(), 1.0)
    # each leg swings exactly once per cycle
    np.testing.assert_array_equal(s.swing.sum(0), np.ones(6))
    # body phases have no swinging legs; support counts match the gait's name
    n_support = 6 - s.swing.sum(1)
    body = np.array([v == len(L) + 1 for v in S])
    assert np.all(n_support[body] == 6)
    assert np.all(n_support[~body] == int(gait[0]))


def test_cycle_times():
    assert get_schedule("5d").to_json(2.0)["cycle_time"] == 16.0
    assert get_schedule("3c").to_json(2.0)["cycle_time"] == 4.0
    assert get_schedule("4c").to_json(2.0)["cycle_time"] == 6.0


BAD = [
    ({"type": "continuous", "L_pair": [[1, 2], [3, 4], [5]], "S": {"straight": [1, 2, 3]}},
     "legs [6] are in no row"),
    ({"type": "continuous", "L_pair": [[1, 2], [2, 3], [4, 5, 6]], "S": {"straight": [1, 2, 3]}},
     "leg 2 appears in more than one row"),
    ({"type": "continuous", "L_pair": [[1, 3, 5], [2, 4, 6]], "S": {"straight": [1, 5]}},
     "value 5 out of range"),
    ({"type": "discontinuous", "L_pair": [[1, 3, 5], [2, 4, 6]], "S": {"straight": [1, 2]}},
     "needs body phases"),
    ({"type": "continuous", "L_pair": [[1, 3, 5], [2, 4, 6]], "S": {"straight": [1, 3, 2]}},
     "has no body phase"),
    ({"type": "continuous", "L_pair": [[1, 3, 5], [2, 4, 6]], "S": {"straight": [1, 1]}},
     "row 1 used 2 times"),
    ({"type": "continuous", "L_pair": [], "S": {"straight": [1]}}, "non-empty"),
    ({"type": "continuous", "L_pair": [[1, 3, 5], [2, 4, 6]], "S": {"straight": []}}, "non-empty"),
    ({"type": "sideways", "L_pair": [[1, 3, 5], [2, 4, 6]], "S": {"straight": [1, 2]}}, "expected one of"),
    ({"type": "continuous", "L_pair": [[1, 3, 7], [2, 4, 6]], "S": {"straight": [1, 2]}}, "<= 6"),
    ({"type": "continuous", "L_pair": [[1, 3, 5], [2, 4, 6]], "S": {"sideways": [1, 2]}}, "unknown key"),
]


@pytest.mark.parametrize("tbl,msg", BAD)
def test_bad_gaits(tbl, msg):
    with pytest.raises(ConfigError) as e:
        _validate_gait(Ctx("gaits.toml", "2x"), "2x", tbl)
    assert msg in str(e.value)
    assert str(e.value).startswith("gaits.toml: 2x")


def test_user_gait_by_adding_a_table(tmp_path):
    p = tmp_path / "gaits.toml"
    p.write_text("[wave2]\ntype = \"discontinuous\"\nL_pair = [[1, 4], [2, 5], [3, 6]]\n"
                 "S.straight = [1, 2, 3, 4]\n")
    g = load_gaits(p)
    assert list(g["wave2"]["straight"].S) == [1, 2, 3, 4]


def test_schedule_cli_json():
    p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "schedule", "5d", "--json"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    js = json.loads(p.stdout)  # exactly one JSON object
    assert js["gait"] == "5d" and js["motion"] == "straight"
    assert js["L_pair"] == [[1], [5], [3], [4], [2], [6]]
    assert js["S"] == [1, 2, 3, 7, 4, 5, 6, 7]
    assert js["phases"][0] == {"swing": [1], "body": False, "body_fraction": 0.0}
    assert js["phases"][3]["swing"] == [] and js["phases"][3]["body"] is True
    assert js["phase_time"] == 2.0 and js["cycle_time"] == 16.0
    p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "schedule", "3c", "--motion",
                        "rotation", "--json", "--period", "1.5"], capture_output=True, text=True)
    js = json.loads(p.stdout)
    assert js["S"] == [1, 2] and js["cycle_time"] == 3.0


def test_schedule_cli_unknown_gait():
    p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "schedule", "7z"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "'7z'" in p.stderr and "unknown gait" in p.stderr
