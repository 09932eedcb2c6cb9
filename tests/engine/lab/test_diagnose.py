"""The model lab end to end on data with hidden effects: diagnose names them, fit recovers them.

Every record is made by `synth` (the diagnosis is not told what is in it) or comes from the independent
implementation in shared/data. Magnitudes are chosen to matter on the rig (each changes some channel's
fit by several per cent) and are stated in MAGNITUDES.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from umm_engine.lab.catalog import ActiveEffect, LabModel
from umm_engine.lab.diagnose import DiagnoseSettings, diagnose
from umm_engine.lab.excitation import Excitation
from umm_engine.lab.fitting import fit_effects
from umm_engine.lab.measurement import load_measurement
from umm_engine.lab.replay import replay
from umm_engine.lab.synth import ExtraMode, Noise, synthesize

SHARED = Path(__file__).resolve().parents[4] / "shared" / "data"
EXC = Excitation(duration=20.0)

#: Hidden effects at magnitudes that matter (kinematic slider: slider_coulomb_friction is not visible).
MAGNITUDES = {
    "pendulum_coulomb_friction": {"torque": 0.01},
    "cubic_stiffness_z": {"k3": 2e7},
    "cubic_stiffness_alpha": {"k3": 1.5e5},
    "cross_stiffness_z_beta": {"k": 60.0},
    "quadratic_damping_z": {"c": 300.0},
    "input_delay": {"delay": 0.02},
    "actuator_lag": {"tau": 0.03},
    "torque_gain_error": {"gain": 0.8},
    "payload_mass_error": {"delta_mass": 0.4},
    "stiffness_scale": {"scale_z": 1.1, "scale_alpha": 0.92, "scale_beta": 1.06},
    "sensor_bias": {"alpha_m": 0.002, "theta_p1": 0.005},
}


def _noise_floor(effects, seed: int, slider_mode: str = "kinematic") -> float:
    """Mean NRMSE of the measurement against its own noise-free truth."""
    noisy, _ = synthesize(effects, EXC, seed=seed, slider_mode=slider_mode)
    clean, _ = synthesize(
        effects, EXC, seed=seed, noise=Noise(relative_std=0.0, quantise=False), slider_mode=slider_mode
    )
    vals = []
    for c in noisy.output_channels:
        y = noisy.columns[c]
        vals.append(np.linalg.norm(y - clean.columns[c]) / np.linalg.norm(y - y.mean()))
    return float(np.mean(vals))


def _close(fitted: dict[str, float], truth: dict[str, float], spec_off: dict[str, float]) -> None:
    scale = max(abs(v - spec_off[k]) for k, v in truth.items())
    for name, off in spec_off.items():
        true = truth.get(name, off)
        err = abs(fitted[name] - true)
        if true != off:
            assert err <= 0.25 * abs(true - off), (name, fitted[name], true)
        else:
            assert err <= 0.25 * scale, (name, fitted[name], true)


@pytest.mark.parametrize("effect", sorted(MAGNITUDES))
def test_hidden_effect_is_named_fitted_and_closes_the_gap(effect: str) -> None:
    truth = ActiveEffect(effect, MAGNITUDES[effect])
    meas, _ = synthesize([truth], EXC, seed=11)
    result = diagnose(meas)
    assert result.missing_effect == effect, [(c.effect, round(c.improvement_percent, 1)) for c in result.candidates]
    best = result.candidates[0]
    _close(best.params, MAGNITUDES[effect], truth.spec.off_values())
    fitted = fit_effects(meas, LabModel.for_measurement(meas), [effect])
    assert fitted.nrmse_after <= 1.5 * _noise_floor([truth], 11), (fitted.nrmse_after, _noise_floor([truth], 11))


def test_slider_friction_is_found_with_a_force_driven_slider() -> None:
    # Only visible when f_s is the input (a kinematic, imposed slider hides it): 1 N against ~3 N of drive force.
    truth = ActiveEffect("slider_coulomb_friction", {"force": 1.0})
    meas, _ = synthesize([truth], EXC, seed=12, slider_mode="force")
    assert meas.slider_mode == "force" and "p_s" in meas.output_channels
    result = diagnose(meas)
    assert result.missing_effect == "slider_coulomb_friction", result.message
    assert abs(result.candidates[0].params["force"] - 1.0) <= 0.25
    fitted = fit_effects(meas, LabModel.for_measurement(meas), ["slider_coulomb_friction"])
    assert fitted.nrmse_after <= 1.5 * _noise_floor([truth], 12, "force")


@pytest.mark.parametrize("seed", range(5))
def test_no_effect_no_false_alarm(seed: int) -> None:
    meas, _ = synthesize([], EXC, seed=100 + seed)
    result = diagnose(meas)
    assert result.missing_effect is None, [(c.effect, c.improvement_percent, c.bic_gain) for c in result.candidates]
    assert result.unexplained is None, result.message
    assert "within the noise" in result.message


def test_two_effects_found_one_after_the_other() -> None:
    effects = [
        ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01}),
        ActiveEffect("cubic_stiffness_z", {"k3": 2e7}),
    ]
    meas, _ = synthesize(effects, EXC, seed=5)
    first = diagnose(meas)
    assert first.missing_effect in {"pendulum_coulomb_friction", "cubic_stiffness_z"}
    step1 = fit_effects(meas, LabModel.for_measurement(meas), [first.missing_effect]).model
    second = diagnose(meas, step1)
    found = {first.missing_effect, second.missing_effect}
    assert found == {"pendulum_coulomb_friction", "cubic_stiffness_z"}, (first.message, second.message)
    both = fit_effects(meas, step1, [second.missing_effect]).model
    assert diagnose(meas, both).missing_effect is None


def test_effect_outside_the_catalog_is_reported_unexplained() -> None:
    mode = ExtraMode(channel="alpha_m", frequency_hz=3.1, damping_ratio=0.02, gain=0.01)  # alpha_m fit 99 -> 96.5 %
    meas, _ = synthesize([], EXC, seed=9, extra_modes=[mode])
    result = diagnose(meas)
    assert result.missing_effect is None, result.message
    assert result.unexplained is not None and result.unexplained["channel"] == "alpha_m", result.message
    assert abs(result.unexplained["frequency_hz"] - 3.1) <= 0.31


@pytest.mark.skipif(not SHARED.exists(), reason="shared/data not beside the repository")
def test_shared_nominal_file_is_explained_to_within_noise() -> None:
    meas = load_measurement(SHARED / "rig-sample-nominal.csv")
    fit = replay(meas).fit_percent(meas)
    assert min(fit.values()) > 98.5, fit
    result = diagnose(meas)
    assert result.missing_effect is None and result.unexplained is None, result.message


@pytest.mark.skipif(not SHARED.exists(), reason="shared/data not beside the repository")
def test_shared_sample_b_hidden_friction_is_found() -> None:
    meas = load_measurement(SHARED / "rig-sample-b.csv")
    result = diagnose(meas)
    assert result.missing_effect == "pendulum_coulomb_friction", result.message
    assert abs(result.candidates[0].params["torque"] - 0.01) < 0.0025


def test_user_effect_is_fitted_by_name_when_passed_in() -> None:
    """A user effect is fitted like a catalog one; its name resolves only against the effects passed in."""
    from umm_engine.lab.catalog import EffectError, ParamSpec, custom_effect

    @custom_effect(params=[ParamSpec("k", "N m s^3/rad^3", 0.0, 10.0, 0.0, 0.1)])
    def joint_cubic_damping(t, x, u, p):
        f = np.zeros(6)
        f[3], f[4] = p["k"] * x[7] ** 3, p["k"] * x[9] ** 3
        return f

    meas, _ = synthesize([joint_cubic_damping.activate(k=0.5)], Excitation(duration=5.0), seed=3)
    base = LabModel.for_measurement(meas)
    with pytest.raises(EffectError, match="'joint_cubic_damping': unknown"):
        fit_effects(meas, base, ["joint_cubic_damping"])
    fit = fit_effects(meas, base, ["joint_cubic_damping"], customs=[joint_cubic_damping], max_nfev=10)
    assert abs(fit.params["joint_cubic_damping"]["k"] - 0.5) < 0.05, fit.params
    assert fit.nrmse_after < 0.1 * fit.nrmse_before
    assert fit.model.effect("joint_cubic_damping").custom is joint_cubic_damping
    with pytest.raises(EffectError, match=r"\['joint_cubic_damping'\] are not catalog effects"):
        diagnose(meas, base, candidates=["joint_cubic_damping"])


#: The issue's case: a resonance of the platform in z that the model lacks (p_mz fit 99 -> ~95 %).
PMZ_MODE = ExtraMode(channel="p_mz", frequency_hz=4.4, damping_ratio=0.02, gain=0.002)


def _assert_partial_verdict(result, channel: str) -> None:
    """No missing effect; the unexplained error named on `channel`; a partial candidate described honestly."""
    assert result.missing_effect is None, result.message
    assert result.unexplained is not None and result.unexplained["channel"] == channel, result.message
    verdict = result.as_dict()["verdict"]
    assert set(verdict) >= {"missing_effect", "partial", "unexplained", "message"}
    if result.partial is not None:
        best = next(c for c in result.candidates if c.effect == result.partial["effect"])
        assert best.fitted and best.significant
        assert 0.0 < result.partial["explained_percent"] < 100.0
        assert result.partial["explained_percent"] == pytest.approx(best.explained_percent)
        assert result.partial["effect"] in result.message and "unexplained" in result.message


@pytest.mark.skipif(not (SHARED / "rig-sample-c.csv").exists(), reason="shared/data/rig-sample-c.csv absent")
def test_shared_sample_c_term_outside_the_catalog_is_partial_and_unexplained_on_p_mz() -> None:
    # Hidden: -4.0 * dp_s on the p_mz row (a cable-carrier drag), not a catalog effect.
    meas = load_measurement(SHARED / "rig-sample-c.csv")
    result = diagnose(meas)
    _assert_partial_verdict(result, "p_mz")
    assert result.partial is not None, result.message  # some catalog effect absorbs part of it


def test_resonance_in_p_mz_outside_the_catalog_is_unexplained_near_its_frequency() -> None:
    meas, _ = synthesize([], EXC, seed=21, extra_modes=[PMZ_MODE])
    result = diagnose(meas)
    _assert_partial_verdict(result, "p_mz")
    assert abs(result.unexplained["frequency_hz"] - PMZ_MODE.frequency_hz) <= 0.1 * PMZ_MODE.frequency_hz


def test_resonance_in_p_mz_is_unexplained_on_top_of_a_fitted_model() -> None:
    # The catalog effect in the record is fitted first (`umm diagnose --model VERSION`); what remains is the mode.
    friction = ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01})
    meas, _ = synthesize([friction], EXC, seed=22, extra_modes=[PMZ_MODE])
    nominal = LabModel.for_measurement(meas)
    assert diagnose(meas, nominal).missing_effect is None  # the mode keeps friction from being the whole answer
    fitted = fit_effects(meas, nominal, ["pendulum_coulomb_friction"]).model
    assert abs(fitted.value("pendulum_coulomb_friction", "torque") - 0.01) < 0.0025
    result = diagnose(meas, fitted)
    _assert_partial_verdict(result, "p_mz")
    assert abs(result.unexplained["frequency_hz"] - PMZ_MODE.frequency_hz) <= 0.1 * PMZ_MODE.frequency_hz


def test_a_clean_record_costs_one_replay_and_a_sensitivity_pass() -> None:
    # Nothing to fit: the screening finds no candidate worth an output-error fit (counted, not timed).
    meas, _ = synthesize([], EXC, seed=101)
    result = diagnose(meas)
    assert result.cost == {"replays": 1, "sensitivity_passes": 1}, result.cost
    assert all(not c.fitted for c in result.candidates)
    assert result.partial is None and result.missing_effect is None


def test_diagnose_settings_are_bounded() -> None:
    for field, value in (("noise_ratio", 0.5), ("max_refine", 0), ("max_nfev", 0), ("holdout_fraction", 0.9)):
        with pytest.raises(ValueError, match=f"{field} = "):
            DiagnoseSettings(**{field: value})
