"""How far is the model from a measurement, and where: `compare_signals` and its `CompareReport`.

`compare_signals(t, measured, predicted, inputs, ...)` is pure computation on arrays (the replay of the measured
inputs through the model happens elsewhere). The residual is e = y - y_hat (measured minus model), per output
channel, in the channel's SI unit (m or rad); N samples, sampling rate fs = 1 / median(diff t). Per channel:

- the fit (`umm_engine.lab.nrmse`): nrmse, fit %, RMS error sqrt(mean e^2), peak error max |e|, the residual
  mean (a bias); `mean_nrmse` is the headline over the channels with an nrmse (what `umm diagnose` reports),
  `skipped_channels` the ones without (constant measurement);
- the residual spectrum against the model's modes (`umm_engine.lab.spectra`);
- whiteness and cross-correlation with the inputs (`umm_engine.lab.whiteness`);
- the fingerprints of Coulomb friction and nonlinear stiffness (`umm_engine.lab.fingerprints`);

and over all channels the windows where the model fails most (`umm_engine.lab.failure_windows`). Each module's
docstring defines its figures; `CompareSettings` holds every threshold and length they use. Where a velocity
is needed and not given (`velocities[channel]` or `velocities["d" + channel]`; dp_s for the windows and the
correlations), it is the Savitzky-Golay derivative: quadratic over `derivative_window_s` = 0.11 s, 11 samples
at 100 Hz, which passes the machine's modes and smooths sensor noise and quantisation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from umm_engine.jsonable import jsonable
from umm_engine.lab.dsp import savgol_derivative
from umm_engine.lab.failure_windows import Window, failure_windows, torque_threshold
from umm_engine.lab.fingerprints import Amplitude, VelocitySign, amplitude, velocity_sign
from umm_engine.lab.nrmse import mean_nrmse, nrmse
from umm_engine.lab.spectra import Spectrum, residual_spectrum
from umm_engine.lab.whiteness import Whiteness, whiteness

if TYPE_CHECKING:
    from umm_engine.lab.measurement import Measurement

#: SI unit of each known channel, for texts and plots.
CHANNEL_UNITS = {
    "p_mz": "m",
    "alpha_m": "rad",
    "beta_m": "rad",
    "theta_p1": "rad",
    "theta_p2": "rad",
    "p_s": "m",
    "dp_s": "m/s",
    "tau_p1": "N m",
    "tau_p2": "N m",
    "f_s": "N",
}
_TORQUES = ("tau_p1", "tau_p2")


@dataclass(frozen=True)
class CompareSettings:
    """The thresholds and analysis lengths used (documented in the module docstring)."""

    window_s: float = 1.0  #: s, length of a failure window
    n_windows: int = 3  #: how many failure windows
    max_lag: int = 25  #: L, lags of the auto/cross-correlation, samples
    slider_speed_threshold: float = 0.01  #: m/s, |dp_s| above it: "slider moving"
    torque_threshold: float | None = None  #: N m, |tau_pk| above it: an impulse; None: automatic
    impulse_lookback_s: float = 1.0  #: s, an impulse this long before a window still counts
    derivative_window_s: float = 0.11  #: s, Savitzky-Golay window of the smoothing derivative
    welch_segment_s: float = 10.0  #: s, Welch segment length
    sign_deadband: float = 0.05  #: fraction of RMS(v) below which a velocity has no sign
    amplitude_bins: int = 5  #: quantile bins of |y|
    mode_tolerance_percent: float = 10.0  #: a spectral peak this close to a mode "matches" it

    def __post_init__(self) -> None:
        for name in ("window_s", "derivative_window_s", "welch_segment_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} = {getattr(self, name)!r}: must be > 0 s")
        for name in ("n_windows", "max_lag", "amplitude_bins"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name} = {getattr(self, name)!r}: must be a whole number >= 1")
        for name in ("slider_speed_threshold", "impulse_lookback_s", "sign_deadband", "mode_tolerance_percent"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} = {getattr(self, name)!r}: must be >= 0")
        if self.torque_threshold is not None and not self.torque_threshold > 0:
            raise ValueError(f"torque_threshold = {self.torque_threshold!r}: must be > 0 N m (or None: automatic)")


@dataclass(frozen=True, eq=False)
class ChannelReport:
    """Everything about one output channel (SI unit of the channel: m or rad)."""

    name: str
    fit_percent: float  #: %, 100 (1 - nrmse); NaN for a constant measurement
    nrmse: float  #: ||y - y_hat|| / ||y - mean(y)||
    rms: float  #: unit
    peak: float  #: unit, max |e|
    mean: float  #: unit, mean residual (a bias)
    spectrum: Spectrum
    whiteness: Whiteness
    velocity_sign: VelocitySign
    amplitude: Amplitude

    @property
    def unit(self) -> str:
        return CHANNEL_UNITS.get(self.name, "")

    def as_dict(self, arrays: bool = False) -> dict[str, object]:
        return {
            "fit_percent": self.fit_percent,
            "nrmse": self.nrmse,
            "rms": self.rms,
            "peak": self.peak,
            "mean": self.mean,
            "unit": self.unit,
            "spectrum": self.spectrum.as_dict(arrays),
            "whiteness": self.whiteness.as_dict(arrays),
            "velocity_sign": asdict(self.velocity_sign),
            "amplitude": asdict(self.amplitude),
        }


@dataclass(frozen=True, eq=False)
class CompareReport:
    """Per-channel fit and residual analysis, plus the windows where the model fails."""

    channels: dict[str, ChannelReport]
    mean_nrmse: float  #: the headline: mean over the channels with an nrmse (`umm_engine.lab.nrmse`)
    windows: tuple[Window, ...]
    modes_hz: tuple[float, ...]  #: Hz, the model modes matched against
    sample_rate_hz: float  #: Hz
    n_samples: int
    duration_s: float  #: s, N / fs
    settings: CompareSettings = field(default_factory=CompareSettings)
    torque_thresholds: dict[str, float] = field(default_factory=dict)  #: N m, the ones used
    skipped_channels: tuple[str, ...] = ()  #: channels without an nrmse (constant measurement), not in the mean

    @property
    def mean_fit_percent(self) -> float:
        return 100.0 * (1.0 - self.mean_nrmse)

    @property
    def fit_percent(self) -> dict[str, float]:
        return {k: c.fit_percent for k, c in self.channels.items()}

    @property
    def nrmse(self) -> dict[str, float]:
        return {k: c.nrmse for k, c in self.channels.items()}

    def metrics(self) -> dict[str, object]:
        """The error figures a ledger records: {"nrmse": mean, "skipped_channels": [...],
        "channels": {ch: {fit_percent, nrmse, rms, peak}}}."""
        return jsonable(
            {
                "nrmse": self.mean_nrmse,
                "skipped_channels": self.skipped_channels,
                "channels": {
                    k: {"fit_percent": c.fit_percent, "nrmse": c.nrmse, "rms": c.rms, "peak": c.peak}
                    for k, c in self.channels.items()
                },
            }
        )

    def as_dict(self, arrays: bool = False) -> dict[str, object]:
        """JSON-serialisable (plain floats, lists; None for undefined). `arrays`: include spectra, correlations."""
        return jsonable(
            {
                "mean_nrmse": self.mean_nrmse,
                "mean_fit_percent": self.mean_fit_percent,
                "skipped_channels": self.skipped_channels,
                "fit_percent": self.fit_percent,
                "nrmse": self.nrmse,
                "channels": {k: c.as_dict(arrays) for k, c in self.channels.items()},
                "windows": [asdict(w) for w in self.windows],
                "modes_hz": list(self.modes_hz),
                "sample_rate_hz": self.sample_rate_hz,
                "n_samples": self.n_samples,
                "duration_s": self.duration_s,
                "settings": asdict(self.settings),
                "torque_thresholds": self.torque_thresholds,
            }
        )

    def summary(self) -> str:
        """A short text: fit table, worst windows, spectral peaks and fingerprints."""
        lines = [
            f"Model vs measurement: {self.duration_s:.1f} s at {self.sample_rate_hz:.0f} Hz, "
            f"mean NRMSE {self.mean_nrmse:.4f} (fit {self.mean_fit_percent:.1f} %)",
        ]
        if self.skipped_channels:
            lines.append(f"  not in the mean (constant measurement, no NRMSE): {', '.join(self.skipped_channels)}")
        lines.append(f"  {'channel':<10} {'fit %':>7} {'NRMSE':>8} {'RMS':>10} {'peak':>10}  residual")
        for name, c in self.channels.items():
            lines.append(
                f"  {name:<10} {c.fit_percent:7.2f} {c.nrmse:8.4f} {c.rms:10.3g} {c.peak:10.3g}  {c.whiteness.verdict}"
            )
        if self.windows:
            lines.append(f"Worst {self.settings.window_s:g} s windows (share of the normalised residual energy):")
            for w in self.windows:
                what = w.activity
                if w.impulse is not None and w.impulse_time_s is not None:
                    what += f" ({w.impulse} at {w.impulse_time_s:.2f} s)"
                lines.append(f"  {w.start_s:6.2f}-{w.end_s:.2f} s {100 * w.share:5.1f} %  mostly {w.channel:<9} {what}")
        peaks = []
        for name, c in self.channels.items():
            s = c.spectrum
            if not math.isfinite(s.peak_hz):
                continue
            text = f"{name} {s.peak_hz:.2f} Hz"
            if s.nearest_mode_hz is not None and s.mode_distance_percent is not None:
                text += f" (mode {s.nearest_mode_hz:.2f} Hz, {s.mode_distance_percent:.0f} % off)"
            peaks.append(text)
        lines.append("Residual spectrum peaks: " + ("; ".join(peaks) if peaks else "none (no residual)"))
        prints = []
        for name, c in self.channels.items():
            if c.velocity_sign.significant:
                prints.append(
                    f"{name} follows sgn({c.velocity_sign.velocity}) by {c.velocity_sign.coefficient:.3g} "
                    f"{c.unit} (Coulomb friction?)"
                )
            if c.amplitude.significant:
                prints.append(f"{name} has a cubic term {c.amplitude.cubic:.3g} y^3 (nonlinear stiffness?)")
        lines.append("Fingerprints: " + ("; ".join(prints) if prints else "none"))
        return "\n".join(lines)


def compare_signals(
    t: np.ndarray,
    measured: Mapping[str, np.ndarray],
    predicted: Mapping[str, np.ndarray],
    inputs: Mapping[str, np.ndarray],
    velocities: Mapping[str, np.ndarray] | None = None,
    modes_hz: Sequence[float] = (),
    window_s: float = 1.0,
    n_windows: int = 3,
    settings: CompareSettings | None = None,
) -> CompareReport:
    """Compare measured with predicted outputs on the channels both have (in `measured`'s order).

    t: (N,) s, uniform. measured/predicted: channel -> (N,) in m or rad. inputs: the (commanded)
    inputs, tau_p1, tau_p2 in N m, p_s in m (kinematic mode) or f_s in N, any of them optional.
    velocities: optional channel (or "d" + channel, "dp_s") -> (N,) in unit/s. modes_hz: model modes, Hz.
    window_s, n_windows: the failure windows (they override `settings`' values).
    """
    cfg = settings if settings is not None else CompareSettings()
    if settings is None or (window_s, n_windows) != (1.0, 3):
        cfg = replace(cfg, window_s=float(window_s), n_windows=int(n_windows))
    t = np.asarray(t, dtype=float)
    n = t.size
    dt = _sample_period(t)
    fs = 1.0 / dt
    names = [k for k in measured if k in predicted]
    if not names:
        raise ValueError(f"no channel in both measured {list(measured)} and predicted {list(predicted)}")
    y = {k: _signal(measured[k], n, f"measured[{k!r}]", t) for k in names}
    yh = {k: _signal(predicted[k], n, f"predicted[{k!r}]", t) for k in names}
    u = {k: _signal(v, n, f"inputs[{k!r}]", t) for k, v in inputs.items()}
    vel = {k: _signal(v, n, f"velocities[{k!r}]", t) for k, v in (velocities or {}).items()}
    e = {k: y[k] - yh[k] for k in names}

    corr_inputs = _correlation_inputs(u, vel, measured, dt, cfg)
    modes = tuple(float(m) for m in modes_hz if math.isfinite(float(m)) and float(m) > 0)
    channels: dict[str, ChannelReport] = {}
    for k in names:
        nr = nrmse(y[k], yh[k])
        v, v_name = _velocity(k, y[k], vel, dt, cfg)
        channels[k] = ChannelReport(
            name=k,
            fit_percent=100.0 * (1.0 - nr),
            nrmse=nr,
            rms=float(np.sqrt(np.mean(e[k] ** 2))),
            peak=float(np.max(np.abs(e[k]))),
            mean=float(np.mean(e[k])),
            spectrum=residual_spectrum(e[k], fs, modes, cfg.welch_segment_s, cfg.mode_tolerance_percent),
            whiteness=whiteness(e[k], corr_inputs, dt, cfg.max_lag),
            velocity_sign=velocity_sign(e[k], v, v_name, fs, cfg.sign_deadband),
            amplitude=amplitude(e[k], y[k], fs, cfg.amplitude_bins),
        )
    head = mean_nrmse({k: c.nrmse for k, c in channels.items()})
    thresholds = {k: torque_threshold(u[k], cfg.torque_threshold) for k in _TORQUES if k in u}
    windows = failure_windows(
        t,
        y,
        e,
        u,
        corr_inputs.get("dp_s"),
        thresholds,
        cfg.window_s,
        cfg.n_windows,
        cfg.slider_speed_threshold,
        cfg.impulse_lookback_s,
    )
    return CompareReport(channels, head.value, tuple(windows), modes, fs, n, n * dt, cfg, thresholds, head.skipped)


# ----------------------------------------------------------------------------------------------- helpers


def measurement_report(meas: Measurement, outputs: dict[str, np.ndarray]) -> CompareReport:
    """`compare_signals` of a measurement against model outputs, with the nominal model's modes (Hz) to match.

    What `umm compare` prints; here so that it does not import the fitting machinery (scipy.optimize).
    """
    from umm_engine.lab.catalog import LabModel
    from umm_engine.model.dynamics import Model
    from umm_engine.model.linearize import linearize, modes

    inputs = {k: meas.columns[k] for k in ("tau_p1", "tau_p2", "p_s", "f_s") if k in meas.columns}
    try:
        model = Model(LabModel.for_measurement(meas).params())
        x_r = np.zeros(12)
        hz = [m.frequency_hz for m in modes(linearize(model, x_r, np.zeros(3)), model) if m.frequency_hz > 0.2]
    except ValueError:
        hz = []
    return compare_signals(meas.t, {c: meas.columns[c] for c in meas.output_channels}, outputs, inputs, modes_hz=hz)


def _sample_period(t: np.ndarray) -> float:
    if t.ndim != 1 or t.size < 8:
        raise ValueError(f"t: need a 1-D time vector of at least 8 samples, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"t: not finite at sample {int(np.argmin(np.isfinite(t)))}")
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0)) + 1
        raise ValueError(f"t: not strictly increasing at sample {i} (t = {t[i]!r} s)")
    dt = float(np.median(d))
    bad = np.abs(d - dt) > 0.01 * dt
    if np.any(bad):
        i = int(np.argmax(bad)) + 1
        raise ValueError(f"t: irregular sampling at sample {i} (step {d[i - 1]!r} s, median {dt!r} s)")
    return dt


def _signal(x: np.ndarray, n: int, label: str, t: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape != (n,):
        raise ValueError(f"{label}: shape {x.shape}, expected ({n},) like t")
    if not np.all(np.isfinite(x)):
        i = int(np.argmin(np.isfinite(x)))
        raise ValueError(f"{label}: not finite at sample {i} (t = {t[i]:.4g} s)")
    return x


def _derivative(x: np.ndarray, dt: float, cfg: CompareSettings) -> np.ndarray:
    """Savitzky-Golay derivative (quadratic, window derivative_window_s), unit/s."""
    w = round(cfg.derivative_window_s / dt)
    w = max(3, w if w % 2 else w + 1)
    if w > x.size:
        w = x.size if x.size % 2 else x.size - 1
    return savgol_derivative(x, w, min(2, w - 1), dt)  # scipy.signal.savgol_filter(deriv=1, mode="interp")


def _velocity(
    name: str, y: np.ndarray, vel: Mapping[str, np.ndarray], dt: float, cfg: CompareSettings
) -> tuple[np.ndarray, str]:
    for key in (name, "d" + name):
        if key in vel:
            return vel[key], key
    return _derivative(y, dt, cfg), f"d/dt {name}"


def _correlation_inputs(
    u: Mapping[str, np.ndarray],
    vel: Mapping[str, np.ndarray],
    measured: Mapping[str, np.ndarray],
    dt: float,
    cfg: CompareSettings,
) -> dict[str, np.ndarray]:
    """The inputs to correlate residuals with: p_s replaced by dp_s; constant inputs dropped."""
    out: dict[str, np.ndarray] = {}
    for k, v in u.items():
        if k == "p_s":
            continue
        out[k] = v
    if "dp_s" not in out:
        if "dp_s" in vel:
            out["dp_s"] = vel["dp_s"]
        elif "p_s" in u:
            out["dp_s"] = _derivative(u["p_s"], dt, cfg)
        elif "p_s" in measured:
            out["dp_s"] = _derivative(np.asarray(measured["p_s"], dtype=float), dt, cfg)
    return {k: v for k, v in out.items() if np.ptp(v) > 0}
