"""Table 1 parameters: loading from TOML, derived quantities and validation (umm_engine/model/params.py)."""

from __future__ import annotations

import math
import re
from importlib import resources

import numpy as np
import pytest

from umm_engine.model.params import ParameterError, Params, load_params, table1

#: Table 1 of the paper (MODEL.md), typed in again here, independent of params.toml.
TABLE1 = {
    "l_fl": 3.160,
    "l_fh": 1.000,
    "l_bl": 0.365,
    "l_bw": 0.130,
    "l_bh": 0.096,
    "m_m": 12.200,
    "I_m": (0.1021, 0.167, 0.1251),
    "m_p": (0.640, 0.640),
    "I_p": (7.012e-4, 7.012e-4),
    "r_p01": (-0.175, -0.100, 0.0),
    "r_p02": (0.175, -0.100, 0.0),
    "r_pc0": (0.0, -0.050, 0.0),
    "slider_mass": 0.778,
    "load_mass": 1.343,
    "I_s": (0.1258e-2, 0.3818e-2, 0.3979e-2),
    "r_s0": (0.0, 0.134, 0.0),
    "travel": 0.295,
    "K_z": 1250.0,
    "K_a": 145.0,
    "K_b": 710.0,
    "K_za": 100.0,
    "B_z": 4.0,
    "B_a": 0.1,
    "B_b": 0.01,
    "B_p": 0.014,
    "B_s": 12.9625,
    "mu_fs": 1.6968e-2,
    "g": 9.81,
}


@pytest.fixture(scope="module")
def params() -> Params:
    return table1()


@pytest.fixture(scope="module")
def toml_text() -> str:
    return resources.files("umm_engine.model").joinpath("params.toml").read_text()


def _set_in_toml(text: str, key: str, value: str) -> str:
    """The TOML text with the line `key = ...` given a new right-hand side (comment dropped)."""
    new, n = re.subn(rf"(?m)^{re.escape(key)}\s*=.*$", f"{key} = {value}", text)
    assert n == 1, f"key {key} not found exactly once in params.toml"
    return new


def _drop_from_toml(text: str, key: str) -> str:
    new, n = re.subn(rf"(?m)^{re.escape(key)}\s*=.*\n", "", text)
    assert n == 1
    return new


# ---------------------------------------------------------------- values


@pytest.mark.parametrize("name", sorted(TABLE1))
def test_table1_value_loaded_from_toml(params: Params, name: str) -> None:
    got = getattr(params, name)
    want = TABLE1[name]
    if isinstance(want, tuple):
        assert isinstance(got, tuple) and len(got) == len(want)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    else:
        assert got == pytest.approx(want, rel=0, abs=1e-15)


def test_in_plane_position_defaults_to_frame_centre(params: Params) -> None:
    # Scenario 4.1 runs at (p_mx, p_my) = (0, 0).
    assert (params.p_mx, params.p_my) == (0.0, 0.0)


def test_slider_mass_is_slider_plus_load(params: Params) -> None:
    assert params.m_s == pytest.approx(2.121, abs=1e-12)
    assert params.flat()["m_s"] == pytest.approx(2.121, abs=1e-12)


def test_slider_drag_is_viscous_plus_friction(params: Params) -> None:
    # eq 10/11: B_s + mu_fs m_s g = 12.9625 + 0.016968 * 2.121 * 9.81
    assert params.slider_drag == pytest.approx(12.9625 + 1.6968e-2 * 2.121 * 9.81, rel=1e-14)


def test_with_load_changes_only_the_load_and_scales_slider_inertia(params: Params) -> None:
    light = params.with_load(0.7)
    assert light.load_mass == 0.7
    assert light.m_s == pytest.approx(0.778 + 0.7, abs=1e-12)
    scale = (0.778 + 0.7) / 2.121
    np.testing.assert_allclose(light.I_s, np.array(TABLE1["I_s"]) * scale, rtol=1e-12)
    for name in TABLE1:
        if name not in ("load_mass", "I_s"):
            assert getattr(light, name) == getattr(params, name), name
    # the nominal set is unchanged (frozen dataclass, copy semantics)
    assert params.load_mass == 1.343
    # and the loaded set's parameter vector carries the new m_s
    from umm_engine.model._generated import PARAM_NAMES

    assert light.vector()[PARAM_NAMES.index("m_s")] == pytest.approx(1.478, abs=1e-12)


def test_undamped_turns_off_every_damping_and_friction_term(params: Params) -> None:
    u = params.undamped()
    for name in ("B_z", "B_a", "B_b", "B_p", "B_s", "mu_fs"):
        assert getattr(u, name) == 0.0
    assert u.slider_drag == 0.0
    for name in ("K_z", "K_a", "K_b", "K_za", "m_m", "m_p", "I_m", "g"):
        assert getattr(u, name) == getattr(params, name)


def test_vector_follows_generated_parameter_order(params: Params) -> None:
    from umm_engine.model._generated import PARAM_NAMES

    v = params.vector()
    assert v.shape == (len(PARAM_NAMES),)
    flat = params.flat()
    for i, name in enumerate(PARAM_NAMES):
        assert v[i] == flat[name], name
    assert v[PARAM_NAMES.index("I_m_y")] == 0.167
    assert v[PARAM_NAMES.index("r_p02_x")] == 0.175
    assert v[PARAM_NAMES.index("r_pc0_y")] == -0.050


def test_custom_toml_path_loads(tmp_path, toml_text: str) -> None:
    text = _set_in_toml(toml_text, "m_m", "13.5")
    text = _set_in_toml(text, "r_s0", "[0.01, 0.2, -0.02]")
    text = _set_in_toml(text, "p_mx", "-0.1")
    path = tmp_path / "rig.toml"
    path.write_text(text)
    custom = load_params(path)
    assert custom.m_m == 13.5
    assert custom.r_s0 == (0.01, 0.2, -0.02)
    assert custom.p_mx == -0.1
    assert custom.K_b == 710.0  # everything else as in Table 1
    assert load_params(str(path)) == custom  # str path too


def test_toml_integers_are_accepted_as_floats(tmp_path, toml_text: str) -> None:
    path = tmp_path / "int.toml"
    path.write_text(_set_in_toml(toml_text, "K_z", "1300"))
    loaded = load_params(path)
    assert loaded.K_z == 1300.0 and isinstance(loaded.K_z, float)


# ---------------------------------------------------------------- invalid values


def _assert_names(err: pytest.ExceptionInfo, field: str, value_text: str) -> None:
    msg = str(err.value)
    assert field in msg, msg
    assert value_text in msg, msg


@pytest.mark.parametrize(
    ("field", "value", "value_text"),
    [
        ("m_m", 0.0, "0.0"),
        ("m_m", -12.2, "-12.2"),
        ("slider_mass", 0.0, "0.0"),
        ("m_p", (0.64, -0.64), "-0.64"),
        ("I_m", (0.1021, 0.0, 0.1251), "0.0"),
        ("I_p", (7.012e-4, -1e-4), "-0.0001"),
        ("I_s", (-1e-3, 0.3818e-2, 0.3979e-2), "-0.001"),
        ("travel", 0.0, "0.0"),
        ("travel", -0.295, "-0.295"),
        ("g", 0.0, "0.0"),
        ("load_mass", -0.1, "-0.1"),
        ("K_b", -1.0, "-1.0"),
        ("B_s", -12.0, "-12.0"),
        ("mu_fs", -0.01, "-0.01"),
        ("K_z", math.nan, "nan"),
        ("r_s0", (0.0, math.nan, 0.0), "nan"),
        ("K_a", math.inf, "inf"),
        ("m_m", "12.2", "12.2"),
    ],
)
def test_invalid_value_raises_naming_field_and_value(
    params: Params, field: str, value: object, value_text: str
) -> None:
    with pytest.raises(ParameterError) as err:
        params.replace(**{field: value})
    _assert_names(err, field, value_text)


def test_parameter_error_is_a_value_error() -> None:
    assert issubclass(ParameterError, ValueError)


@pytest.mark.parametrize(
    ("key", "toml_value", "value_text"),
    [
        ("m_m", "0.0", "0.0"),
        ("m_m", "-3.0", "-3.0"),
        ("I_p", "[7.012e-4, 0.0]", "0.0"),
        ("travel", "-0.2", "-0.2"),
        ("travel", "0.0", "0.0"),
        ("K_z", "nan", "nan"),
        ("m_m", '"heavy"', "heavy"),
        ("m_m", "true", "True"),
        ("I_m", '[0.1, "a", 0.1]', "a"),
    ],
)
def test_invalid_value_in_toml_raises(tmp_path, toml_text: str, key: str, toml_value: str, value_text: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(_set_in_toml(toml_text, key, toml_value))
    with pytest.raises(ParameterError) as err:
        load_params(path)
    _assert_names(err, key, value_text)


@pytest.mark.parametrize(
    ("key", "toml_value"),
    [
        ("I_m", "[0.1021, 0.167]"),
        ("r_p01", "[-0.175, -0.100, 0.0, 1.0]"),
        ("m_p", "[0.64]"),
        ("I_p", "[7e-4, 7e-4, 7e-4]"),
        ("r_pc0", "[]"),
        ("I_s", "0.002"),
    ],
)
def test_wrong_list_length_in_toml_raises(tmp_path, toml_text: str, key: str, toml_value: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(_set_in_toml(toml_text, key, toml_value))
    with pytest.raises(ParameterError) as err:
        load_params(path)
    msg = str(err.value)
    assert key in msg and ("3 numbers" in msg or "2 numbers" in msg), msg


@pytest.mark.parametrize(("field", "value"), [("I_m", (0.1, 0.2)), ("m_p", (0.64,))])
def test_wrong_list_length_in_constructor_raises(params: Params, field: str, value: tuple) -> None:
    try:
        bad = params.replace(**{field: value})
    except ParameterError as err:
        assert field in str(err)
        return
    bad.vector()  # what a Model would do with it
    raise AssertionError(f"{field} = {value!r} accepted")


def test_unknown_key_raises(tmp_path, toml_text: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(toml_text.replace("K_b = 710.0", "K_b = 710.0\nK_bb = 3.0"))
    with pytest.raises(ParameterError) as err:
        load_params(path)
    assert "K_bb" in str(err.value) and "unknown" in str(err.value)


@pytest.mark.parametrize("key", ["K_za", "r_pc0", "load_mass", "p_my"])
def test_missing_key_raises(tmp_path, toml_text: str, key: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(_drop_from_toml(toml_text, key))
    with pytest.raises(ParameterError) as err:
        load_params(path)
    assert key in str(err.value) and "missing" in str(err.value)


def test_value_outside_a_section_raises(tmp_path, toml_text: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("m_extra = 1.0\n" + toml_text)
    with pytest.raises(ParameterError, match="section"):
        load_params(path)


def test_params_are_frozen(params: Params) -> None:
    with pytest.raises(AttributeError):
        params.m_m = 1.0  # type: ignore[misc]
