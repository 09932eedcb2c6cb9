"""The lab's judging helpers on signals whose answer is known: noise, a resonance, an encoder, a known gain."""

from __future__ import annotations

import math

import numpy as np
import pytest

from umm_engine.lab.catalog import LabModel
from umm_engine.lab.excitation import Excitation
from umm_engine.lab.replay import Replayer
from umm_engine.lab.synth import ENCODER_RAD, ExtraMode, Noise, synthesize
from umm_engine.lab.verdicts import (
    bic_gain,
    explained_percent,
    judge_candidate,
    locate_unexplained,
    noise_ratio,
    quantum,
    residual_at_noise_level,
)

EXC = Excitation(duration=20.0)


def test_noise_ratio_is_one_for_white_noise_and_large_for_a_resonance() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(2000) * 0.01
    white = rng.normal(0.0, 1.0, t.size)
    assert 0.8 < noise_ratio(white, 0.01) < 1.25
    ringing = white + 10.0 * np.sin(2 * math.pi * 3.0 * t)
    assert noise_ratio(ringing, 0.01) > 5.0
    with pytest.raises(ValueError, match="Ts = 0"):
        noise_ratio(white, 0.0)
    with pytest.raises(ValueError, match=r"residual: shape \(3,\)"):
        noise_ratio(white[:3], 0.01)


def test_quantum_finds_an_encoder_step_and_not_one_in_noise() -> None:
    rng = np.random.default_rng(2)
    y = np.cumsum(rng.normal(0.0, 1e-3, 3000))
    assert quantum(y) == 0.0
    q = quantum(np.round(y / ENCODER_RAD) * ENCODER_RAD)
    assert q == pytest.approx(ENCODER_RAD, rel=1e-6)


def test_truth_is_at_the_noise_level_and_a_missing_mode_is_located() -> None:
    mode = ExtraMode(channel="alpha_m", frequency_hz=3.1, damping_ratio=0.02, gain=0.01)
    meas, _ = synthesize([], EXC, seed=9, extra_modes=[mode])
    truth, _ = synthesize([], EXC, seed=9, extra_modes=[mode], noise=Noise(relative_std=0.0, quantise=False))
    exact = {c: truth.columns[c] for c in meas.output_channels}
    level = residual_at_noise_level(meas, exact)
    assert level.at_noise and not level.failing, level.channels
    assert locate_unexplained(meas, exact, level) is None
    model = Replayer(meas).run(LabModel.for_measurement(meas))  # the model has no such mode
    level = residual_at_noise_level(meas, model.outputs)
    assert level.failing == ["alpha_m"], level.channels
    where = locate_unexplained(meas, model.outputs, level)
    assert where["channel"] == "alpha_m" and abs(where["frequency_hz"] - 3.1) <= 0.2, where
    with pytest.raises(ValueError, match=r"noise_ratio = 0\.5"):
        residual_at_noise_level(meas, exact, 0.5)
    with pytest.raises(ValueError, match=r"channel\(s\) \['p_mz'\] missing"):
        residual_at_noise_level(meas, {c: v for c, v in exact.items() if c != "p_mz"})


def test_explained_percent_and_the_significance_rule() -> None:
    before = {"a": 0.2, "b": 0.1}
    half = {"a": 0.1, "b": 0.05}
    assert explained_percent(before, half) == pytest.approx(75.0)
    assert explained_percent(before, before) == pytest.approx(0.0)
    rng = np.random.default_rng(3)
    r0 = rng.normal(0.0, 1.0, 2000)
    same = judge_candidate(before, before, r0, r0.copy(), 1, 2)
    assert not same.significant and same.improvement_percent == pytest.approx(0.0)
    n_eff = 2000.0  # white: N_eff = N, so the gain is the penalty alone
    assert bic_gain(r0, r0, 1, 2) == pytest.approx(-math.log(n_eff), rel=0.05)
    better = judge_candidate(before, half, r0, 0.5 * r0, 1, 2)
    assert better.significant and better.improvement_percent == pytest.approx(50.0)
    with pytest.raises(ValueError, match="must match"):
        bic_gain(r0, r0[:10], 1, 2)
