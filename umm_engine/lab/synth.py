"""Synthetic measurement files with hidden effects: the lab's ground truth.

The excitation of `excitation.py` is replayed through a `LabModel` carrying the hidden effects (slider
kinematic, as the rig's stepper), then sensor noise (Gaussian, a share of each channel's standard deviation)
and encoder quantisation (pendulums 2 pi / 2^17 rad, slider 10 um) are added. Nothing in the written file
names the effects. `ExtraMode` stands for physics outside the catalog: a lightly damped structural mode,
driven by a pendulum torque, that a sensor channel picks up.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.signal import cont2discrete, lfilter

from umm_engine.lab.catalog import ActiveEffect, CustomEffect, EffectSet, LabModel
from umm_engine.lab.excitation import Excitation, generate
from umm_engine.lab.measurement import Measurement, measurement_from_arrays
from umm_engine.lab.replay import replay
from umm_engine.model.params import Params, table1

OUTPUTS = ("p_mz", "alpha_m", "beta_m", "theta_p1", "theta_p2")
ENCODER_RAD = 2 * math.pi / 2**17  #: pendulum encoder resolution, rad
SLIDER_STEP_M = 1e-5  #: slider encoder resolution, m


@dataclass(frozen=True)
class ExtraMode:
    """A structural mode the catalog does not know: channel += gain * wn^2 / (s^2 + 2 zeta wn s + wn^2) * tau."""

    channel: str = "alpha_m"
    frequency_hz: float = 3.1  #: Hz
    damping_ratio: float = 0.02
    gain: float = 0.01  #: channel unit per N m (static)
    source: str = "tau_p1"

    def response(self, t: np.ndarray, u: np.ndarray) -> np.ndarray:
        wn = 2 * math.pi * self.frequency_hz
        Ts = float(t[1] - t[0])
        num, den = [self.gain * wn**2], [1.0, 2 * self.damping_ratio * wn, wn**2]
        b, a, _ = cont2discrete((num, den), Ts, method="zoh")
        return lfilter(np.ravel(b), a, u)


@dataclass(frozen=True)
class Noise:
    """Sensor noise and quantisation of a synthetic record."""

    relative_std: float = 0.01  #: Gaussian noise std as a share of each channel's std
    quantise: bool = True


def parse_effect(text: str, customs: Iterable[CustomEffect] = ()) -> ActiveEffect:
    """'NAME:param=value,param=value' (or just 'NAME' for its typical values) -> ActiveEffect.

    NAME is a catalog effect or one of the user effects `customs`.
    """
    users = EffectSet.of(customs)
    name, _, rest = text.partition(":")
    spec = users.lookup(name.strip())
    values: dict[str, float] = {}
    if not rest.strip():
        return users.activate(spec.name, spec.typical_values())
    for item in rest.split(","):
        key, eq, value = item.partition("=")
        if not eq:
            raise ValueError(f"effect {name!r}: {item!r} is not param=value; parameters: {list(spec.param_names)}")
        try:
            values[key.strip()] = float(value)
        except ValueError:
            raise ValueError(f"effect {name!r}: parameter {key.strip()!r} = {value!r} is not a number") from None
    return users.activate(spec.name, values)


def synthesize(
    effects: Sequence[ActiveEffect] = (),
    excitation: Excitation | None = None,
    seed: int = 0,
    noise: Noise | None = None,
    base: Params | None = None,
    extra_modes: Sequence[ExtraMode] = (),
    slider_mode: str = "kinematic",
) -> tuple[Measurement, dict[str, float]]:
    """A measurement of the model with `effects` (and `extra_modes`); also the per-channel noise std used.

    slider_mode "kinematic": the rig's stepper, p_s imposed. "force": the slider is driven by the force
    the nominal model needs to follow the same moves (eq 10's f_s input, recorded as `f_s`); p_s becomes
    a measured output, so effects on the slider (slider_coulomb_friction) show.
    """
    if slider_mode not in ("kinematic", "force"):
        raise ValueError(f"slider_mode = {slider_mode!r}: allowed 'kinematic', 'force'")
    excitation = excitation or Excitation()
    noise = noise or Noise()
    base = base or table1()
    inputs = generate(excitation, seed)
    t = inputs["t"]
    cols = {k: v for k, v in inputs.items() if k != "t"}
    cols.update({c: np.zeros_like(t) for c in OUTPUTS})
    blank = measurement_from_arrays(
        t, cols, slider_mode="kinematic", load_mass_kg=base.load_mass, p_mx=base.p_mx, p_my=base.p_my
    )
    truth = LabModel.for_measurement(blank, base, tuple(effects))
    x0 = np.zeros(12)
    x0[10] = inputs["p_s"][0]
    outputs = OUTPUTS
    if slider_mode == "force":
        drive = replay(blank, LabModel.for_measurement(blank, base), x0=x0).f_s
        cols["f_s"] = np.nan_to_num(drive)
        blank = measurement_from_arrays(
            t, cols, slider_mode="force", load_mass_kg=base.load_mass, p_mx=base.p_mx, p_my=base.p_my
        )
        outputs = (*OUTPUTS, "p_s")
    rep = replay(blank, truth, x0=x0)
    out = {c: np.array(rep.outputs[c], dtype=float) for c in outputs}
    for mode in extra_modes:
        out[mode.channel] = out[mode.channel] + mode.response(t, inputs[mode.source])
    rng = np.random.default_rng(seed + 7919)
    stds = {}
    for c in OUTPUTS:  # p_s (force mode) is an encoder: quantised below, no extra noise
        stds[c] = noise.relative_std * float(np.std(out[c]))
        out[c] = out[c] + rng.normal(0.0, stds[c], len(t)) if stds[c] > 0 else out[c]
    p_s = out.pop("p_s") if slider_mode == "force" else inputs["p_s"].copy()
    if noise.quantise:
        for c in ("theta_p1", "theta_p2"):
            out[c] = np.round(out[c] / ENCODER_RAD) * ENCODER_RAD
        p_s = np.round(p_s / SLIDER_STEP_M) * SLIDER_STEP_M
    data = {"tau_p1": inputs["tau_p1"], "tau_p2": inputs["tau_p2"], "p_s": p_s, **out}
    if slider_mode == "force":
        data["f_s"] = cols["f_s"]
    meas = measurement_from_arrays(
        t, data, slider_mode=slider_mode, load_mass_kg=base.load_mass, p_mx=base.p_mx, p_my=base.p_my
    )
    return meas, stds


def to_csv(meas: Measurement) -> str:
    """Measurement CSV text: t, inputs, outputs (10 significant digits)."""
    names = ["t", "tau_p1", "tau_p2", "p_s", *OUTPUTS] + (["f_s"] if "f_s" in meas.columns else [])
    rows = [",".join(names)]
    data = np.column_stack([meas.t] + [meas.columns[n] for n in names[1:]])
    rows += [",".join(f"{v:.10g}" for v in row) for row in data]
    return "\n".join(rows) + "\n"


def sidecar(meas: Measurement) -> dict[str, object]:
    """The .meta.json sidecar: slider mode, load, position; nothing about the hidden effects."""
    return {
        "slider_mode": meas.slider_mode,
        "load_mass_kg": meas.load_mass_kg,
        "p_mx": meas.p_mx or 0.0,
        "p_my": meas.p_my or 0.0,
    }
