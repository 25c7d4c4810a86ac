"""Vehicle parameter files: the shipped sets load, and bad files are ConfigErrors naming file and key."""

from __future__ import annotations

import re

import numpy as np
import pytest

from ecu_fdi.contract.errors import ConfigError
from plant_sim.params import N_PARAMS, P_M, P_SFREE, P_XC, P_YC, VEHICLES_DIR, load_vehicle, v_reg_min


def test_shipped_vehicles_load_with_reading_values():
    a = load_vehicle("default")
    assert (a.m, a.Ixx, a.Iyy, a.Izz) == (1400.0, 900.0, 2000.0, 2420.0)  # set A (docs/calibration.md#set-a-and-set-b)
    assert a.Ks == (35000.0, 35000.0, 30000.0, 30000.0) and a.Bs == (2500.0, 2500.0, 2000.0, 2000.0)
    assert (a.mu, a.Kt, a.R, a.Iw) == ((80.0,) * 4, (200000.0,) * 4, 0.285, 1.0)
    b = load_vehicle("bmw320i")
    assert b.m == pytest.approx(966.0, abs=0.5) and b.Kt == pytest.approx((158294.0,) * 4, abs=1.0)  # set B
    assert b.c + b.d == pytest.approx((1.387 + 1.364) / 2, abs=1e-3)  # mean track
    # loading by path gives the same object
    assert load_vehicle(VEHICLES_DIR / "default.toml") == a


def test_parameter_array_layout():
    p = load_vehicle("default")
    arr = p.to_array()
    assert arr.shape == (N_PARAMS,) and arr.dtype == np.float64 and not arr.flags.writeable
    assert arr[P_M] == p.m
    np.testing.assert_array_equal(arr[P_XC : P_XC + 4], [p.a, p.a, -p.b, -p.b])
    np.testing.assert_array_equal(arr[P_YC : P_YC + 4], [p.c, -p.d, p.c, -p.d])
    np.testing.assert_array_equal(arr[P_SFREE : P_SFREE + 4], p.s_free())


def write_variant(tmp_path, old, new):
    """The shipped default with one line replaced, as a new file."""
    text = (VEHICLES_DIR / "default.toml").read_text()
    assert re.search(old, text, flags=re.M), old
    path = tmp_path / "variant.toml"
    path.write_text(re.sub(old, new, text, count=1, flags=re.M))
    return path


@pytest.mark.parametrize(
    ("old", "new", "key", "what"),
    [
        (r"^Iw = 1\.0.*$", "Iw = 1.0\nIww = 2.0", "Iww", "unknown key"),
        (r"^m = 1400\.0.*$", 'm = "heavy"', "m", "expected a number"),
        (r"^m = 1400\.0.*$", "m = -1400.0", "m", "expected a finite value > 0"),
        (r"^mu = 80\.0.*$", "mu = 0", "mu", "expected a finite value > 0"),
        (r"^Ks = .*$", "Ks = [35000.0, 35000.0, 30000.0]", "Ks", "expected an array of 4 values"),
        (r"^Bs = .*$", "Bs = [2500.0, -2500.0, 2000.0, 2000.0]", "Bs", "expected 4 finite values > 0"),
        (r"^h = 0\.75.*$", "h = 0.2", "h", "expected a CoM height above the wheel radius"),
        (r"^v_reg = .*$", "v_reg = 1.0", "v_reg", "RK4 stable"),
        (r"^Iw = 1\.0.*$", "", "Iw", "missing key"),
    ],
)
def test_bad_file_is_config_error_naming_file_and_key(tmp_path, old, new, key, what):
    path = write_variant(tmp_path, old, new)
    with pytest.raises(ConfigError) as exc:
        load_vehicle(path)
    msg = str(exc.value)
    assert str(path) in msg
    assert re.search(rf"\b{re.escape(key)}\b", msg), msg
    assert what in msg


def test_v_reg_floor_matches_the_shipped_choice():
    # the shipped floors sit above the RK4 bound, with a margin of no more than a few tens of percent
    for name in ("default", "bmw320i"):
        p = load_vehicle(name)
        assert 1.0 < p.v_reg / v_reg_min(p) < 1.5


def test_unknown_vehicle_name_lists_the_shipped_ones():
    with pytest.raises(ConfigError, match=r"no such vehicle 'nosuchcar'.*bmw320i, default"):
        load_vehicle("nosuchcar")


def test_syntax_error_names_the_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("m = = 3\n")
    with pytest.raises(ConfigError, match=re.escape(str(path))):
        load_vehicle(path)
