"""Remote tuning (control/tuning.py): which fields each controller kind takes, their checks, and that a change
reaches the design (explicit terminal weight, horizons, bounds, integral gains) and nothing else."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from umm_engine.control.design import design, operating_point
from umm_engine.control.mpc import REDUCED_INPUTS, REDUCED_STATES, mpc_gain
from umm_engine.control.presets import (
    CONTROLLER_NAMES,
    LQRIPreset,
    MPCCPreset,
    MPCIPreset,
    MPCPIPreset,
    OpenLoopPreset,
    available,
    get_preset,
)
from umm_engine.control.tuning import FIELDS, U_MAX_LIMIT, accepted_fields, apply_tuning, tuning_of
from umm_engine.model.dynamics import Model
from umm_engine.model.equilibrium import Policy
from umm_engine.model.params import table1

KINDS = {
    "mpc-i": MPCIPreset,
    "mpc-pi": MPCPIPreset,
    "open-loop": OpenLoopPreset,
    "lqr-i": LQRIPreset,
    "mpc-c": MPCCPreset,
}
EXPECTED_FIELDS = {
    "mpc-i": {"Q", "R", "P", "Np", "Nc", "K_fbi", "u_max"},
    "mpc-pi": {"Q", "R", "P", "Np", "Nc", "K_fbi", "K_pi", "u_max"},
    "open-loop": {"K_pi", "u_max"},
    "lqr-i": {"Q", "R", "Qz", "u_max"},
    "mpc-c": {"Q", "R", "P", "Np", "Nc", "K_fbi", "u_max", "theta_max_deg", "v_max"},
}
P_SR = 0.07


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(table1())


def _new_value(name: str, field: str, pre) -> object:
    """A valid value for `field` that differs from the preset's."""
    if field in ("Q", "R", "Qz", "K_fbi", "K_pi"):
        return [2.0 * v + 0.5 for v in getattr(pre, field)]
    if field == "P":
        return [3.0 * q + 1.0 for q in pre.Q]
    if field == "Np":
        return pre.Np + 3
    if field == "Nc":
        return pre.Nc - 2
    if field == "u_max":
        return [0.0, 0.0, 7.5] if name == "open-loop" else [2.0, 2.5, 15.0]
    if field == "theta_max_deg":
        return 45.0
    if field == "v_max":
        return 0.25
    raise AssertionError(field)


def _stored(field: str, value: object) -> object:
    return tuple(float(v) for v in value) if isinstance(value, list) else value


CASES = [(name, field) for name in CONTROLLER_NAMES for field in sorted(EXPECTED_FIELDS[name])]


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_accepted_fields_per_kind(name: str) -> None:
    pre = get_preset(name, "ours")
    assert isinstance(pre, KINDS[name])
    assert set(accepted_fields(pre)) == EXPECTED_FIELDS[name]
    assert set(accepted_fields(pre)) <= set(FIELDS)
    assert set(tuning_of(pre)) == EXPECTED_FIELDS[name]


@pytest.mark.parametrize(("name", "field"), CASES)
def test_each_field_changes_only_that_field(name: str, field: str) -> None:
    pre = get_preset(name, "ours")
    before = dataclasses.asdict(pre)
    value = _new_value(name, field, pre)
    tuned = apply_tuning(pre, {field: value})
    stored_as = "f_max" if (name == "open-loop" and field == "u_max") else field
    after = dataclasses.asdict(tuned)
    expected = _stored(field, value)
    if stored_as == "f_max":
        expected = float(value[2])
    assert after[stored_as] == expected and after[stored_as] != before[stored_as]
    assert tuned.name == "ours+tuned"
    changed = {k for k in before if before[k] != after[k]}
    assert changed == {stored_as, "name"}, changed
    assert tuning_of(tuned)[field] == (
        list(expected) if isinstance(expected, tuple) else ([0.0, 0.0, expected] if stored_as == "f_max" else expected)
    )
    # The original is untouched (and frozen).
    assert dataclasses.asdict(pre) == before == dataclasses.asdict(get_preset(name, "ours"))
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(pre, stored_as, expected)


@pytest.mark.parametrize(("name", "preset"), [(n, p) for n, ps in available().items() for p in ps])
def test_current_tuning_round_trips(name: str, preset: str) -> None:
    pre = get_preset(name, preset)
    tuned = apply_tuning(pre, tuning_of(pre))
    assert tuned == dataclasses.replace(pre, name=f"{preset}+tuned")
    # Tuning a tuned preset does not stack suffixes.
    assert apply_tuning(tuned, {}).name == f"{preset}+tuned"


def test_changes_are_copied_not_referenced() -> None:
    pre = get_preset("mpc-i", "ours")
    Q = [2.0 * q for q in pre.Q]
    tuned = apply_tuning(pre, {"Q": Q})
    Q[0] = 123.0
    assert tuned.Q[0] == 2.0 * pre.Q[0]
    assert isinstance(tuned.Q, tuple)


NAN, INF = math.nan, math.inf
# (controller, changes, fragments the message must contain)
BAD = [
    ("mpc-i", {"Q": [1.0] * 11}, ["Q", "got 11 values", "need 12"]),
    ("mpc-pi", {"Q": [1.0] * 12}, ["Q", "got 12 values", "need 10"]),
    ("mpc-i", {"R": [1.0, 1.0]}, ["R", "got 2 values", "need 3"]),
    ("mpc-pi", {"R": [1.0, 1.0, 1.0]}, ["R", "got 3 values", "need 2"]),
    ("lqr-i", {"Qz": [1.0] * 4}, ["Qz", "got 4 values", "need 3"]),
    ("mpc-pi", {"K_pi": [1.0]}, ["K_pi", "got 1 values", "need 2"]),
    ("mpc-i", {"P": [1.0] * 10}, ["P", "got 10 values", "need 12"]),
    ("mpc-i", {"Q": [1.0] * 5 + [NAN] + [1.0] * 6}, ["Q[5] = nan", "finite"]),
    ("lqr-i", {"Qz": [1.0, INF, 1.0]}, ["Qz[1] = inf", "finite"]),
    ("mpc-pi", {"P": [1.0] * 9 + [-INF]}, ["P[9] = -inf"]),
    ("mpc-i", {"K_fbi": [1.0, -1.0, 1.0]}, ["K_fbi[1] = -1.0", ">= 0"]),
    ("mpc-pi", {"K_pi": [-5.0, 1.0]}, ["K_pi[0] = -5.0", ">= 0"]),
    ("lqr-i", {"Q": [1.0] * 11 + [-0.1]}, ["Q[11] = -0.1", ">= 0"]),
    ("mpc-i", {"P": [-1.0] + [1.0] * 11}, ["P[0] = -1.0", ">= 0"]),
    ("mpc-i", {"R": [1.0, 0.0, 1.0]}, ["R[1] = 0.0", "> 0"]),
    ("mpc-pi", {"R": [0, 1.0]}, ["R[0] = 0", "> 0"]),
    ("lqr-i", {"R": [1.0, 1.0, 0.0]}, ["R[2] = 0.0", "> 0"]),
    ("mpc-i", {"Nc": 6}, ["Nc = 6", "Np = 5"]),
    ("mpc-pi", {"Np": 3}, ["Nc = 5", "Np = 3"]),
    ("mpc-i", {"Np": 4, "Nc": 5}, ["Nc = 5", "Np = 4"]),
    ("mpc-i", {"Np": 0}, ["Np = 0", "1..50"]),
    ("mpc-i", {"Np": 51}, ["Np = 51", "1..50"]),
    ("mpc-pi", {"Nc": 5.0}, ["Nc = 5.0", "integer"]),
    ("mpc-i", {"Np": True}, ["Np = True", "integer"]),
    ("mpc-i", {"u_max": [3.5, 3.0, 10.0]}, ["u_max[0] = 3.5", "at most 3.0"]),
    ("mpc-pi", {"u_max": [3.0, 3.01, 10.0]}, ["u_max[1] = 3.01", "at most 3.0"]),
    ("lqr-i", {"u_max": [3.0, 3.0, 25.0]}, ["u_max[2] = 25.0", "at most 20.0"]),
    ("open-loop", {"u_max": [0.0, 0.0, 21.0]}, ["u_max[2] = 21.0", "at most 20.0"]),
    ("open-loop", {"u_max": [0.0, 0.0, 0.0]}, ["u_max[2] = 0.0", "> 0"]),
    ("mpc-i", {"u_max": [0.0, 3.0, 10.0]}, ["u_max[0] = 0.0", "> 0"]),
    ("mpc-i", {"Q": "big"}, ["Q = 'big'", "list"]),
    ("mpc-i", {"K_fbi": 3.0}, ["K_fbi = 3.0", "list"]),
    ("mpc-pi", {"K_fbi": [1.0, True, 1.0]}, ["K_fbi[1] = True", "finite number"]),
    ("lqr-i", {"Qz": [1.0, "2", 3.0]}, ["Qz[1] = '2'", "finite number"]),
]


@pytest.mark.parametrize(("name", "changes", "fragments"), BAD, ids=[f"{b[0]}-{i}" for i, b in enumerate(BAD)])
def test_bad_values_are_refused_naming_field_and_value(name: str, changes: dict, fragments: list[str]) -> None:
    pre = get_preset(name, "ours")
    before = dataclasses.asdict(pre)
    with pytest.raises(ValueError) as info:
        apply_tuning(pre, changes)
    for frag in fragments:
        assert frag in str(info.value), (frag, str(info.value))
    assert dataclasses.asdict(pre) == before


NOT_ACCEPTED = [
    ("open-loop", "Q", [1.0] * 12),
    ("open-loop", "K_fbi", [1.0, 1.0, 1.0]),
    ("lqr-i", "K_fbi", [1, 1, 1]),
    ("lqr-i", "Np", 5),
    ("lqr-i", "P", None),
    ("mpc-i", "Qz", [1.0, 1.0, 1.0]),
    ("mpc-i", "K_pi", [1, 1]),
    ("mpc-pi", "Qz", [1.0, 1.0, 1.0]),
    ("mpc-i", "dT", 0.01),
    ("mpc-i", "name", "mine"),
    ("open-loop", "f_max", 5.0),
]


@pytest.mark.parametrize(("name", "field", "value"), NOT_ACCEPTED)
def test_fields_the_kind_does_not_take_are_refused(name: str, field: str, value: object) -> None:
    pre = get_preset(name, "ours")
    with pytest.raises(ValueError) as info:
        apply_tuning(pre, {field: value})
    msg = str(info.value)
    assert msg.startswith(f"{field}:") and "not tunable" in msg
    for allowed in accepted_fields(pre):
        assert repr(allowed) in msg


def test_u_max_up_to_the_rig_limit_is_accepted() -> None:
    tuned = apply_tuning(get_preset("mpc-i", "ours"), {"u_max": list(U_MAX_LIMIT)})
    assert tuned.u_max == U_MAX_LIMIT
    assert apply_tuning(get_preset("open-loop", "ours"), {"u_max": [0.0, 0.0, U_MAX_LIMIT[2]]}).f_max == U_MAX_LIMIT[2]


def _mpc_model(model: Model, name: str, pre):
    """The Delta_T prediction model the design of `name` uses at P_SR (the 10-state one for mpc-pi)."""
    _, lin = operating_point(model, P_SR, Policy(pre.policy))
    if name == "mpc-pi":
        lin = lin.reduced(REDUCED_STATES, REDUCED_INPUTS)
    return lin.discretize(pre.dT)


@pytest.mark.parametrize("name", ["mpc-i", "mpc-pi"])
def test_explicit_terminal_weight_reaches_the_mpc_design(model: Model, name: str) -> None:
    pre = get_preset(name, "ours")
    P = [3.0 * q + 1.0 for q in pre.Q]
    tuned = apply_tuning(pre, {"P": P})
    d = design(name, model, P_SR, preset=tuned)
    assert d.mpc.terminal == "explicit"
    np.testing.assert_array_equal(d.mpc.P, np.diag(P))
    assert d.mpc.terminal_psd and d.mpc.P_min_eig == pytest.approx(min(P))
    # The gain is the eq-23 optimum with that P on the prediction model, computed here from scratch.
    lin_dT = _mpc_model(model, name, pre)
    K, _ = mpc_gain(lin_dT.A, lin_dT.B, np.diag(pre.Q), np.diag(pre.R), np.diag(P), pre.Np, pre.Nc)
    np.testing.assert_allclose(d.mpc.K, K, rtol=1e-9, atol=1e-12)
    Kx = d.law.Kx if name == "mpc-i" else d.law.Kx[:2, :10]
    np.testing.assert_allclose(Kx, K, rtol=1e-9, atol=1e-12)
    default = design(name, model, P_SR, preset=pre)
    assert default.mpc.terminal == pre.reading.terminal == "riccati"
    assert np.max(np.abs(default.mpc.K - d.mpc.K)) > 1e-3 * np.max(np.abs(default.mpc.K))
    # P = null goes back to the reading's rule.
    back = design(name, model, P_SR, preset=apply_tuning(tuned, {"P": None}))
    assert back.mpc.terminal == "riccati"
    np.testing.assert_array_equal(back.mpc.K, default.mpc.K)


@pytest.mark.parametrize("name", ["mpc-i", "mpc-pi"])
def test_horizons_reach_the_mpc_design(model: Model, name: str) -> None:
    pre = get_preset(name, "ours")
    P = [q + 1.0 for q in pre.Q]  # an explicit P, so the horizon is the only difference to mpc_gain's inputs
    tuned = apply_tuning(pre, {"Np": 8, "Nc": 3, "P": P})
    assert (tuned.Np, tuned.Nc) == (8, 3)
    d = design(name, model, P_SR, preset=tuned)
    lin_dT = _mpc_model(model, name, pre)
    K, _ = mpc_gain(lin_dT.A, lin_dT.B, np.diag(pre.Q), np.diag(pre.R), np.diag(P), 8, 3)
    np.testing.assert_allclose(d.mpc.K, K, rtol=1e-9, atol=1e-12)
    K5, _ = mpc_gain(lin_dT.A, lin_dT.B, np.diag(pre.Q), np.diag(pre.R), np.diag(P), 5, 5)
    assert np.max(np.abs(K5 - K)) > 1e-3 * np.max(np.abs(K))


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_bounds_reach_the_law(model: Model, name: str) -> None:
    pre = get_preset(name, "ours")
    um = [0.0, 0.0, 6.0] if name == "open-loop" else [1.5, 2.5, 12.0]
    d = design(name, model, P_SR, preset=apply_tuning(pre, {"u_max": um}))
    np.testing.assert_array_equal(d.law.u_max, um)
    np.testing.assert_array_equal(d.law.u_min, [-v for v in um])
    ref = design(name, model, P_SR, preset=pre)
    np.testing.assert_array_equal(d.law.Kx, ref.law.Kx)  # bounds act as saturation only


def test_integral_gains_reach_the_law(model: Model) -> None:
    # "ours" reads K_fbi and K_i as gains on the time integral: per-sample gain K Ts on z (eq 14).
    pre = get_preset("mpc-i", "ours")
    d = design("mpc-i", model, P_SR, preset=apply_tuning(pre, {"K_fbi": [2.0, 3.0, 150.0]}))
    np.testing.assert_allclose(d.law.Kz, np.diag([2.0, 3.0, 150.0]) * pre.Ts, rtol=1e-15)
    pi = get_preset("mpc-pi", "ours")
    d = design("mpc-pi", model, P_SR, preset=apply_tuning(pi, {"K_pi": [25.0, 70.0], "K_fbi": [0.5, 0.5, 0.0]}))
    np.testing.assert_allclose(d.law.Kz, np.diag([0.5 * pi.Ts, 0.5 * pi.Ts, 25.0 * pi.Ts]), rtol=1e-15)
    assert d.law.Ke[2, 2] == 70.0
    ol = get_preset("open-loop", "ours")
    d = design("open-loop", model, P_SR, preset=apply_tuning(ol, {"K_pi": [10.0, 45.0]}))
    assert d.law.Kz[2, 2] == pytest.approx(10.0 * ol.Ts) and d.law.Ke[2, 2] == 45.0
