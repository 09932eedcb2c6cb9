"""How far is the model from a measurement, and where: fit, failure windows, residual analysis.

`compare_signals(t, measured, predicted, inputs, ...)` is pure computation on arrays (the replay of
the measured inputs through the model happens elsewhere) and returns a `CompareReport`. The residual
is e = y - y_hat (measured minus model), per output channel, in the channel's SI unit (m or rad).

Definitions (N samples, sampling rate fs = 1 / median(diff t)):

Fit. nrmse = ||y - y_hat|| / ||y - mean(y)|| and fit % = 100 (1 - nrmse), exactly MATLAB's `compare`
(NRMSE goodness of fit); RMS error sqrt(mean e^2), peak error max |e|, and the residual mean (a bias).
A channel whose measurement is constant has no defined nrmse (NaN, None in JSON) and is left out of
the means. `mean_nrmse` is the mean nrmse over the compared channels (what `umm diagnose` reports).

Where it fails. Each channel's squared residual is normalised by the channel's ||y - mean(y)||^2, so
the normalised energies of all channels add up to sum_c nrmse_c^2 and channels in m and rad compare.
The `n_windows` non-overlapping windows of length `window_s` with the largest summed normalised energy
are picked greedily (largest first); each carries its share of the whole record's normalised energy,
its intensity (mean energy in the window / mean energy over the record), the channel dominating it and
what the machine was doing then, classified from the inputs:

- "slider moving": max |dp_s| in the window > `slider_speed_threshold` (default 0.01 m/s; the rig's
  moves reach 0.3 m/s, its stepper's quantisation noise on a smoothed derivative stays below 1 mm/s);
  dp_s from `velocities` / `inputs` ("dp_s"), else the smoothed derivative of p_s (inputs, else measured);
- "after a pendulum impulse": max |tau_p1| or |tau_p2| over [start - `impulse_lookback_s`, end] >
  `torque_threshold` (default: max(0.01 N m, 3.5 sigma), sigma the robust standard deviation
  1.4826 MAD of that torque, so an impulse stands out of a multisine excitation; lookback 1.0 s);
- "at rest" when neither applies (both can apply: "slider moving, after a pendulum impulse").

Residual spectrum. Welch PSD (scipy.signal.welch, Hann window, segments of `welch_segment_s` = 10 s,
50 % overlap, mean removed per segment) in unit^2/Hz; the peak is the largest bin above 0 Hz, refined by
a parabola through log PSD at the three bins around it; `peak_share` is the fraction of the residual
power within +-2 bins of it. The nearest model mode is the closest of `modes_hz` (positive, finite
entries only; the free slider's 0 Hz pole is no vibration mode): distance in Hz and in % of the mode.

Whiteness (as MATLAB's `resid`). The residual, mean removed, has the normalised autocorrelation
rho(k) = sum_t e(t) e(t-k) / sum_t e(t)^2 for k = 0..L (L = `max_lag`, 25); the 99 % bound for a
white sequence is +-2.58 / sqrt(N); `fraction_outside` is the share of lags 1..L outside it. Verdict
"not white" when more lags fall outside than chance explains (more than the 99th percentile of
Binomial(L, 0.01), i.e. 2 of 25) or when one lag exceeds the family-wise (Bonferroni) 99 % bound
z(1 - 0.005 / L) / sqrt(N); a white residual is called "not white" about 2 % of the time.

Cross-correlation with each input u (tau_p1, tau_p2, dp_s in place of p_s, f_s if it varies; any other
varying input given): r(k) = sum_t e(t) u(t-k) / sqrt(sum e^2 sum u^2), both mean-removed, k = -L..L;
a positive lag means the residual follows the input k samples later. `bound` is the same
+-2.58 / sqrt(N) as `resid` draws; the verdict uses the standard deviation corrected for the
autocorrelation of both sequences (Bartlett: var r(k) = (1/N) sum_j rho_e(j) rho_u(j), which is 1/N
for a white residual whatever the input) and the family-wise bound over the 2L + 1 lags, so a coloured
residual and a slow input (slider moves) do not raise false alarms. The channel's verdict is e.g.
"white" or "not white; correlated with input tau_p1 at lag 3 (0.030 s)".

Fingerprints. They read a missing force directly only where the residual is close to the force's
own effect: on K-step-ahead residuals (`umm compare --horizon K`, K ~ 5 at 100 Hz); on a free run the
force is filtered by the plant's dynamics (on rig-sample-b, 0.01 N m pendulum Coulomb friction gives
z ~ -8 on both pendulums with K = 5, nothing significant free-running or on the nominal file).
Both are partial regressions (Frisch-Waugh-Lovell) whose significance uses the same
Bartlett correction with lags up to 2 s, so 100 Hz residuals that are autocorrelated are not
over-trusted; significant means |z| > 2.58.

- Velocity sign (Coulomb friction): the velocity of the channel (`velocities[channel]` or
  `velocities["d" + channel]`, else the Savitzky-Golay derivative of y: quadratic over
  `derivative_window_s` = 0.11 s, 11 samples at 100 Hz, which passes the machine's modes and smooths
  sensor noise and quantisation). Samples with |v| below `sign_deadband` (0.05) times the RMS of v count
  as neither sign. Mean residual with v > 0 and with v < 0, half their difference (the amplitude c of a
  residual c sgn(v)), and the coefficient of sgn(v) in e ~ a + b v + c sgn(v): Coulomb beyond viscous.
- Amplitude (nonlinear stiffness): e ~ a + b y + c y^3 with y about zero (as the catalog's cubic terms
  are); `cubic` is c in unit / unit^3 and its z beyond the linear term; and the mean of e sgn(y) in
  `amplitude_bins` (5) quantile bins of |y| (grows like |y|^3 for a cubic residual, like |y| for a
  linear stiffness error).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy import signal, stats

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
_Z99 = 2.58  # two-sided 99 % normal quantile, as `resid` uses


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
class Spectrum:
    """Welch PSD of one channel's residual and its peak against the model's modes."""

    freqs: np.ndarray  #: Hz
    psd: np.ndarray  #: unit^2 / Hz
    peak_hz: float  #: Hz, interpolated (NaN for a residual without power)
    peak_share: float  #: fraction of the residual power within +-2 bins of the peak
    resolution_hz: float  #: Hz, bin width
    nearest_mode_hz: float | None  #: Hz, None without modes
    mode_distance_hz: float | None  #: |peak - mode|, Hz
    mode_distance_percent: float | None  #: 100 |peak - mode| / mode
    matches_mode: bool  #: distance within `mode_tolerance_percent`

    def as_dict(self, arrays: bool = False) -> dict[str, object]:
        out: dict[str, object] = {
            "peak_hz": self.peak_hz,
            "peak_share": self.peak_share,
            "resolution_hz": self.resolution_hz,
            "nearest_mode_hz": self.nearest_mode_hz,
            "mode_distance_hz": self.mode_distance_hz,
            "mode_distance_percent": self.mode_distance_percent,
            "matches_mode": self.matches_mode,
        }
        if arrays:
            out["freqs"] = self.freqs.tolist()
            out["psd"] = self.psd.tolist()
        return out


@dataclass(frozen=True, eq=False)
class CrossCorrelation:
    """Normalised cross-correlation of a residual with one input, lags -L..L (samples)."""

    input: str
    lags: np.ndarray  #: samples, -L..L
    values: np.ndarray  #: normalised, in [-1, 1]
    bound: float  #: 2.58 / sqrt(N), the band `resid` draws
    corrected_sd: float  #: Bartlett standard deviation of r(k) under "uncorrelated"
    threshold: float  #: family-wise 99 % threshold on |r|, corrected_sd times z(1 - 0.005 / (2L + 1))
    peak_lag: int  #: samples, lag of max |r|
    peak_value: float  #: r at peak_lag
    fraction_outside: float  #: share of lags with |r| > bound
    significant: bool  #: max |r| > threshold

    def as_dict(self, arrays: bool = False) -> dict[str, object]:
        out: dict[str, object] = {
            "input": self.input,
            "bound": self.bound,
            "corrected_sd": self.corrected_sd,
            "threshold": self.threshold,
            "peak_lag": self.peak_lag,
            "peak_value": self.peak_value,
            "fraction_outside": self.fraction_outside,
            "significant": self.significant,
        }
        if arrays:
            out["lags"] = self.lags.tolist()
            out["values"] = self.values.tolist()
        return out


@dataclass(frozen=True, eq=False)
class Whiteness:
    """Residual autocorrelation (lags 0..L) and cross-correlation with each input."""

    lags: np.ndarray  #: samples, 0..L
    autocorr: np.ndarray  #: normalised, autocorr[0] = 1
    bound: float  #: 2.58 / sqrt(N)
    fraction_outside: float  #: share of lags 1..L outside the bound
    white: bool
    cross: dict[str, CrossCorrelation]
    verdict: str  #: "white", "not white", "...; correlated with input X at lag k (s)"

    def as_dict(self, arrays: bool = False) -> dict[str, object]:
        out: dict[str, object] = {
            "bound": self.bound,
            "fraction_outside": self.fraction_outside,
            "white": self.white,
            "verdict": self.verdict,
            "cross": {k: c.as_dict(arrays) for k, c in self.cross.items()},
        }
        if arrays:
            out["lags"] = self.lags.tolist()
            out["autocorr"] = self.autocorr.tolist()
        return out


@dataclass(frozen=True)
class VelocitySign:
    """Residual against the sign of the channel's velocity: the fingerprint of Coulomb friction."""

    velocity: str  #: where the velocity came from: a key of `velocities`, or "d/dt <channel>"
    mean_positive: float  #: unit, mean residual with v > deadband (NaN if none)
    mean_negative: float  #: unit, mean residual with v < -deadband (NaN if none)
    amplitude: float  #: unit, (mean_positive - mean_negative) / 2
    coefficient: float  #: unit, c of sgn(v) in e ~ a + b v + c sgn(v)
    z: float  #: c's significance, autocorrelation-corrected
    significant: bool  #: |z| > 2.58
    n_positive: int
    n_negative: int


@dataclass(frozen=True)
class Amplitude:
    """Residual against the channel's amplitude: the fingerprint of nonlinear stiffness."""

    linear: float  #: b in e ~ a + b y + c y^3, unit / unit (= 1)
    cubic: float  #: c, 1 / unit^2
    z: float  #: c's significance beyond the linear term, autocorrelation-corrected
    significant: bool  #: |z| > 2.58
    bin_amplitude: tuple[float, ...]  #: mean |y| per quantile bin, unit
    bin_residual: tuple[float, ...]  #: mean e sgn(y) per bin, unit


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


@dataclass(frozen=True)
class Window:
    """One of the time windows where the residual is largest."""

    start_s: float  #: s
    end_s: float  #: s (start + window length)
    share: float  #: fraction of the record's normalised residual energy in the window
    intensity: float  #: mean normalised energy in the window / mean over the record
    channel: str  #: the channel with the largest share in the window
    channel_shares: dict[str, float]  #: each channel's fraction of the window's energy
    activity: str  #: "slider moving", "after a pendulum impulse", both (", "), or "at rest"
    max_slider_speed: float  #: m/s, max |dp_s| in the window (NaN if unknown)
    impulse: str | None  #: the torque whose impulse counted ("tau_p1"/"tau_p2"), None if none
    impulse_time_s: float | None  #: s, onset of that impulse (first sample above the threshold)


@dataclass(frozen=True, eq=False)
class CompareReport:
    """Per-channel fit and residual analysis, plus the windows where the model fails."""

    channels: dict[str, ChannelReport]
    mean_nrmse: float  #: mean over channels with a defined nrmse
    windows: tuple[Window, ...]
    modes_hz: tuple[float, ...]  #: Hz, the model modes matched against
    sample_rate_hz: float  #: Hz
    n_samples: int
    duration_s: float  #: s, N / fs
    settings: CompareSettings = field(default_factory=CompareSettings)
    torque_thresholds: dict[str, float] = field(default_factory=dict)  #: N m, the ones used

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
        """The error figures a ledger records: {"nrmse": mean, "channels": {ch: {fit_percent, nrmse, rms, peak}}}."""
        return _clean(
            {
                "nrmse": self.mean_nrmse,
                "channels": {
                    k: {"fit_percent": c.fit_percent, "nrmse": c.nrmse, "rms": c.rms, "peak": c.peak}
                    for k, c in self.channels.items()
                },
            }
        )

    def as_dict(self, arrays: bool = False) -> dict[str, object]:
        """JSON-serialisable (plain floats, lists; None for undefined). `arrays`: include spectra, correlations."""
        return _clean(
            {
                "mean_nrmse": self.mean_nrmse,
                "mean_fit_percent": self.mean_fit_percent,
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
            f"  {'channel':<10} {'fit %':>7} {'NRMSE':>8} {'RMS':>10} {'peak':>10}  residual",
        ]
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
        den = float(np.linalg.norm(y[k] - y[k].mean()))
        num = float(np.linalg.norm(e[k]))
        nrmse = num / den if den > 0 else math.nan
        v, v_name = _velocity(k, y[k], vel, dt, cfg)
        channels[k] = ChannelReport(
            name=k,
            fit_percent=100.0 * (1.0 - nrmse),
            nrmse=nrmse,
            rms=float(np.sqrt(np.mean(e[k] ** 2))),
            peak=float(np.max(np.abs(e[k]))),
            mean=float(np.mean(e[k])),
            spectrum=_spectrum(e[k], fs, modes, cfg),
            whiteness=_whiteness(e[k], corr_inputs, dt, cfg),
            velocity_sign=_velocity_sign(e[k], v, v_name, fs, cfg),
            amplitude=_amplitude(e[k], y[k], fs, cfg),
        )
    finite = [c.nrmse for c in channels.values() if math.isfinite(c.nrmse)]
    mean_nrmse = float(np.mean(finite)) if finite else math.nan
    thresholds = {k: _torque_threshold(u[k], cfg) for k in _TORQUES if k in u}
    windows = _windows(t, y, e, u, corr_inputs.get("dp_s"), thresholds, cfg)
    return CompareReport(channels, mean_nrmse, tuple(windows), modes, fs, n, n * dt, cfg, thresholds)


# ----------------------------------------------------------------------------------------------- helpers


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
    return signal.savgol_filter(x, w, polyorder=min(2, w - 1), deriv=1, delta=dt, mode="interp")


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


def _acf(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Normalised autocorrelation of a mean-removed x for lags 0..max_lag (biased estimator)."""
    x = x - x.mean()
    n = x.size
    m = min(max_lag, n - 1)
    nfft = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x, nfft)
    r = np.fft.irfft(f * np.conj(f), nfft)[: m + 1]
    return r / r[0] if r[0] > 0 else np.zeros(m + 1)


def _bartlett(a: np.ndarray, b: np.ndarray, max_lag: int) -> float:
    """1 + 2 sum_{j=1..K} rho_a(j) rho_b(j) (Bartlett-tapered), at least 1: variance inflation of corr(a, b)."""
    ra, rb = _acf(a, max_lag), _acf(b, max_lag)
    k = min(ra.size, rb.size)
    taper = 1.0 - np.arange(k) / k
    return max(1.0, 1.0 + 2.0 * float(np.sum((ra[1:k] * rb[1:k]) * taper[1:])))


def _xcorr(e: np.ndarray, u: np.ndarray, max_lag: int) -> tuple[np.ndarray, np.ndarray]:
    """r(k) = sum_t e(t) u(t-k) / sqrt(sum e^2 sum u^2), mean removed, k = -L..L."""
    e = e - e.mean()
    u = u - u.mean()
    n = e.size
    m = min(max_lag, n - 1)
    lags = np.arange(-m, m + 1)
    den = math.sqrt(float(e @ e) * float(u @ u))
    vals = np.array([float(e[k:] @ u[: n - k]) if k >= 0 else float(e[: n + k] @ u[-k:]) for k in lags])
    return lags, (vals / den if den > 0 else np.zeros_like(vals))


def _whiteness(e: np.ndarray, inputs: Mapping[str, np.ndarray], dt: float, cfg: CompareSettings) -> Whiteness:
    n = e.size
    big_l = min(cfg.max_lag, n - 2)
    bound = _Z99 / math.sqrt(n)
    rho = _acf(e, big_l)
    outside = int(np.sum(np.abs(rho[1:]) > bound))
    fw_auto = float(stats.norm.ppf(1 - 0.005 / big_l)) / math.sqrt(n)
    allowed = int(stats.binom.ppf(0.99, big_l, 0.01))
    flat = bool(np.all(e == e[0]))
    white = flat or (outside <= allowed and float(np.max(np.abs(rho[1:]))) <= fw_auto)
    k_bart = min(n // 4, max(big_l, round(2.0 / dt)))
    z_fw = float(stats.norm.ppf(1 - 0.005 / (2 * big_l + 1)))
    cross: dict[str, CrossCorrelation] = {}
    for name, u in inputs.items():
        lags, r = _xcorr(e, u, big_l)
        sd = math.sqrt(_bartlett(e, u, k_bart) / n)
        i = int(np.argmax(np.abs(r)))
        cross[name] = CrossCorrelation(
            input=name,
            lags=lags,
            values=r,
            bound=bound,
            corrected_sd=sd,
            threshold=z_fw * sd,
            peak_lag=int(lags[i]),
            peak_value=float(r[i]),
            fraction_outside=float(np.mean(np.abs(r) > bound)),
            significant=bool(not flat and abs(r[i]) > z_fw * sd),
        )
    parts = ["white" if white else "not white"]
    parts += [
        f"correlated with input {c.input} at lag {c.peak_lag} ({c.peak_lag * dt:.3f} s)"
        for c in sorted(cross.values(), key=lambda c: -abs(c.peak_value) / c.threshold)
        if c.significant
    ]
    return Whiteness(np.arange(rho.size), rho, bound, outside / big_l, white, cross, "; ".join(parts))


def _spectrum(e: np.ndarray, fs: float, modes: Sequence[float], cfg: CompareSettings) -> Spectrum:
    nper = min(e.size, max(8, round(cfg.welch_segment_s * fs)))
    f, p = signal.welch(e, fs=fs, nperseg=nper, detrend="constant", scaling="density")
    df = float(f[1] - f[0])
    i = 1 + int(np.argmax(p[1:])) if p.size > 1 else 0
    peak = float(f[i])
    if 1 <= i - 1 and i + 1 < p.size and np.all(p[i - 1 : i + 2] > 0):
        a, b, c = np.log(p[i - 1 : i + 2])
        den = a - 2 * b + c
        if den < 0:
            peak += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) * df
    total = float(np.sum(p[1:]))
    share = float(np.sum(p[max(1, i - 2) : i + 3]) / total) if total > 0 else 0.0
    if total <= 0:  # a residual without power (a perfect model) has no peak
        return Spectrum(f, p, math.nan, 0.0, df, None, None, None, False)
    if modes:
        m = min(modes, key=lambda fm: abs(fm - peak))
        dist = abs(m - peak)
        pct = 100.0 * dist / m
        return Spectrum(f, p, peak, share, df, m, dist, pct, pct <= cfg.mode_tolerance_percent)
    return Spectrum(f, p, peak, share, df, None, None, None, False)


def _partial(e: np.ndarray, base: np.ndarray, extra: np.ndarray, k_bart: int) -> tuple[float, float]:
    """Coefficient of `extra` in e ~ base + extra and its autocorrelation-corrected z (Frisch-Waugh-Lovell)."""
    er = e - base @ np.linalg.lstsq(base, e, rcond=None)[0]
    xr = extra - base @ np.linalg.lstsq(base, extra, rcond=None)[0]
    xx = float(xr @ xr)
    ee = float(er @ er)
    if xx <= 1e-12 * max(1.0, float(extra @ extra)) or ee == 0.0:
        return 0.0, 0.0
    coef = float(xr @ er) / xx
    rho = float(xr @ er) / math.sqrt(xx * ee)
    sd = math.sqrt(_bartlett(er, xr, k_bart) / e.size)
    return coef, rho / sd


def _velocity_sign(e: np.ndarray, v: np.ndarray, v_name: str, fs: float, cfg: CompareSettings) -> VelocitySign:
    dead = cfg.sign_deadband * float(np.sqrt(np.mean(v**2)))
    pos, neg = v > dead, v < -dead
    mp = float(np.mean(e[pos])) if pos.any() else math.nan
    mn = float(np.mean(e[neg])) if neg.any() else math.nan
    s = pos.astype(float) - neg.astype(float)
    k_bart = min(e.size // 4, round(2.0 * fs))
    coef, z = _partial(e, np.column_stack([np.ones_like(v), v]), s, k_bart)
    return VelocitySign(v_name, mp, mn, 0.5 * (mp - mn), coef, z, bool(abs(z) > _Z99), int(pos.sum()), int(neg.sum()))


def _amplitude(e: np.ndarray, y: np.ndarray, fs: float, cfg: CompareSettings) -> Amplitude:
    scale = float(np.sqrt(np.mean(y**2))) or 1.0
    z_ = y / scale
    k_bart = min(e.size // 4, round(2.0 * fs))
    c3, z = _partial(e, np.column_stack([np.ones_like(y), z_]), z_**3, k_bart)
    X = np.column_stack([np.ones_like(y), z_, z_**3])
    coef, *_ = np.linalg.lstsq(X, e, rcond=None)
    a = np.abs(y)
    edges = np.quantile(a, np.linspace(0, 1, cfg.amplitude_bins + 1))
    idx = np.clip(np.searchsorted(edges, a, side="right") - 1, 0, cfg.amplitude_bins - 1)
    es = e * np.sign(y)
    bin_a = tuple(float(a[idx == b].mean()) if np.any(idx == b) else math.nan for b in range(cfg.amplitude_bins))
    bin_e = tuple(float(es[idx == b].mean()) if np.any(idx == b) else math.nan for b in range(cfg.amplitude_bins))
    return Amplitude(float(coef[1] / scale), c3 / scale**3, z, bool(abs(z) > _Z99), bin_a, bin_e)


def _torque_threshold(tau: np.ndarray, cfg: CompareSettings) -> float:
    if cfg.torque_threshold is not None:
        return float(cfg.torque_threshold)
    sigma = 1.4826 * float(np.median(np.abs(tau - np.median(tau))))
    return max(0.01, 3.5 * sigma)


def _windows(
    t: np.ndarray,
    y: Mapping[str, np.ndarray],
    e: Mapping[str, np.ndarray],
    u: Mapping[str, np.ndarray],
    dp_s: np.ndarray | None,
    thresholds: Mapping[str, float],
    cfg: CompareSettings,
) -> list[Window]:
    n = t.size
    dt = float(t[1] - t[0])
    w = max(1, min(n, round(cfg.window_s / dt)))
    energy: dict[str, np.ndarray] = {}
    for k in e:
        den = float(np.sum((y[k] - y[k].mean()) ** 2))
        if den > 0:
            energy[k] = e[k] ** 2 / den
    if not energy:
        return []
    total_by = np.vstack(list(energy.values()))
    score = total_by.sum(axis=0)
    total = float(score.sum())
    if total <= 0:
        return []
    cums = np.concatenate([[0.0], np.cumsum(score)])
    win = cums[w:] - cums[:-w]  # energy of the window starting at each sample
    free = np.ones(win.size, dtype=bool)
    lookback = round(cfg.impulse_lookback_s / dt)
    out: list[Window] = []
    for _ in range(cfg.n_windows):
        if not free.any():
            break
        i = int(np.argmax(np.where(free, win, -np.inf)))
        free[max(0, i - w + 1) : i + w] = False
        sl = slice(i, i + w)
        per = {k: float(v[sl].sum()) for k, v in energy.items()}
        tot = sum(per.values())
        shares = {k: (x / tot if tot > 0 else 0.0) for k, x in per.items()}
        activities = []
        speed = float(np.max(np.abs(dp_s[sl]))) if dp_s is not None else math.nan
        if dp_s is not None and speed > cfg.slider_speed_threshold:
            activities.append("slider moving")
        imp, imp_t, best = None, None, 0.0
        lo = max(0, i - lookback)
        for k, thr in thresholds.items():
            seg = np.abs(u[k][lo : i + w])
            j = int(np.argmax(seg))
            if seg[j] > thr and seg[j] / thr > best:
                while j > 0 and seg[j - 1] > thr:  # the impulse's onset
                    j -= 1
                imp, imp_t, best = k, float(t[lo + j]), float(np.max(seg) / thr)
        if imp is not None:
            activities.append("after a pendulum impulse")
        out.append(
            Window(
                float(t[i]),
                float(t[i] + w * dt),
                tot / total,
                (tot / w) / (total / n),
                max(shares, key=shares.__getitem__),
                shares,
                ", ".join(activities) or "at rest",
                speed,
                imp,
                imp_t,
            )
        )
    return out


def _clean(x: object) -> object:
    """Plain JSON types: numpy scalars to float/int/bool, NaN and inf to None, tuples to lists."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return [_clean(v) for v in x.tolist()]
    if isinstance(x, bool | np.bool_):
        return bool(x)
    if isinstance(x, int | np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(float(x)) else None
    return x
