"""Replay measured inputs through the model (free run or K-step-ahead prediction), fast enough to fit with.

The model lab re-simulates a 30 s, 100 Hz record hundreds of times while fitting, so the replay is one
numba kernel (`umm_engine.lab._replay_kernels`: `run_free`, `run_horizon`, `run_observer`) calling the engine's
public kernels:

- classical RK4 at ``Ts / n_sub`` (1 ms at 100 Hz: 10 substeps per sample);
- the pendulum torques (and f_s in force mode) held over each sample (ZOH, as the rig applies its
  commands), after the model's input transforms (delay, lag, gain: `LabModel.transform_inputs`);
- the compiled force-type catalog effects (`catalog.effect_forces`) added inside every RK4 stage;
- the slider either **kinematic** (the rig's stepper: the measured p_s is imposed) or **force** (f_s is the
  input of eq 10). Kinematic: a cubic spline through the measured p_s samples (scipy's CubicSpline,
  not-a-knot ends, as `umm_engine.lab.dsp.cubic_spline`) gives p_s, dp_s and ddp_s at every stage time;
  the stage state takes p_s and dp_s from it and `_kernels.accelerations` runs in SLIDER_KINEMATIC mode
  with ddp_s imposed (the slider DOF is not integrated freely); the drive force that mode returns is
  reported as `Replay.f_s` (mean over each sample).
  A p_s sensor bias (sensor_bias effect) is removed from the measured p_s before it is imposed.

Initial state (``x0="fit"``, the default: a local polynomial fit refined by output error over the first
0.5 s; ``x0="poly"``: the fit alone) and K-step-ahead prediction (``horizon=K``: the prediction at sample j
runs K samples from the state estimated, causally, at sample j - K by a fixed-gain observer, or by a
centred Savitzky-Golay fit with ``estimator="savgol"``): `umm_engine.lab.initial_state` describes both.

User effects run inside the same compiled kernels when numba compiles them (one cfunc of a fixed signature
passed as an argument: umm_engine.model.effects.compiled; the kernels are not recompiled per effect);
otherwise, or with `compiled=False`, on a slower Python path that mirrors the kernel step for step (the
tests hold the two together). `Replay.why` says why a replay was not compiled.

Here: `Replay` (the result; its error figures are `umm_engine.lab.nrmse`'s), `Replayer` (one measurement
prepared once, replayed for many models) and `replay`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from umm_engine.lab._replay_kernels import (
    free_python,
    horizon_python,
    observer_python,
    run_free,
    run_horizon,
    run_observer,
)
from umm_engine.lab.catalog import CHANNEL_STATE_INDEX, LabModel, effect_forces
from umm_engine.lab.dsp import cubic_spline
from umm_engine.lab.initial_state import (
    DEGREE,
    OBSERVER_KAPPA,
    Q_CHANNELS,
    SAVGOL_DEGREE,
    SAVGOL_WINDOW,
    WINDOW,
    X0_FIT_SAMPLES,
    estimate_states,
    noise_levels,
    observer_gain,
    refine_initial_state,
    x0_prior_width,
)
from umm_engine.lab.measurement import Measurement
from umm_engine.lab.nrmse import MeanNrmse, fit_percent, mean_nrmse, nrmse
from umm_engine.model import kernels as _k
from umm_engine.model.dynamics import linear_coefficients
from umm_engine.model.effects.compiled import NO_USER_FORCE

#: Default RK4 substeps per sample (1 ms at 100 Hz).
N_SUB = 10


@dataclass(frozen=True, eq=False)
class Replay:
    """The model's replay of one measurement (arrays read-only)."""

    t: np.ndarray  #: (N,) s, the measurement's time
    x: np.ndarray  #: (N, 12) model state at each sample (true state: no sensor bias)
    outputs: dict[str, np.ndarray]  #: model outputs per measured channel, sensor bias applied
    #: (N,) slider force. Kinematic: the drive force of the imposed motion, mean over [t_k, t_k+1) (the last
    #: sample repeats the one before; NaN with a horizon). Force: the acting f_s input.
    f_s: np.ndarray
    u: np.ndarray  #: (N, 3) acting inputs [tau_p1, tau_p2, f_s] after the input transforms (f_s NaN if kinematic)
    x0: np.ndarray  #: (12,) initial state used
    horizon: int | None
    slider_mode: str
    compiled: bool
    model: LabModel = field(repr=False)
    why: str = ""  #: why the Python path ran ("" when compiled)

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(self.outputs)

    def residuals(self, meas: Measurement) -> dict[str, np.ndarray]:
        """measured - model per channel."""
        return {c: meas.columns[c] - y for c, y in self.outputs.items()}

    def fit_percent(self, meas: Measurement) -> dict[str, float]:
        """MATLAB `compare` fit % per channel (NaN for a constant measured channel)."""
        return {c: fit_percent(meas.columns[c], y) for c, y in self.outputs.items()}

    def mean_nrmse(self, meas: Measurement) -> MeanNrmse:
        """The headline error on `meas` and the channels it skips, as `CompareReport.mean_nrmse` defines it."""
        return mean_nrmse({c: nrmse(meas.columns[c], y) for c, y in self.outputs.items()})

    def nrmse(self, meas: Measurement) -> float:
        """The headline's value: mean nrmse over the channels that have one (`umm_engine.lab.nrmse`)."""
        return self.mean_nrmse(meas).value


class Replayer:
    """Everything about one measurement that does not depend on the model, prepared once; `run` is cheap."""

    def __init__(self, meas: Measurement, n_sub: int = N_SUB, window: int = WINDOW, degree: int = DEGREE):
        if n_sub < 1:
            raise ValueError(f"n_sub = {n_sub!r}: must be >= 1")
        self.meas = meas
        self.n_sub = int(n_sub)
        self.window = int(window)
        self.degree = int(degree)
        self.mode = 1 if meas.slider_mode == "kinematic" else 0
        self.Ts = meas.Ts
        self.h = self.Ts / self.n_sub
        c = meas.columns
        n = meas.n
        self.u_meas = np.column_stack([c["tau_p1"], c["tau_p2"], c["f_s"] if self.mode == 0 else np.zeros(n)]).astype(
            float
        )
        self.q_meas = np.column_stack([c[name] for name in Q_CHANNELS]).astype(float)
        if self.mode == 1:
            self.spl_raw = cubic_spline(meas.t, c["p_s"])  # (N-1, 4): c0 + c1 s + c2 s^2 + c3 s^3
        else:
            self.spl_raw = np.zeros((1, 4))
        self._est: dict[object, np.ndarray] = {}
        self._noise: np.ndarray | None = None

    def states(self, causal: bool = True) -> np.ndarray:
        """State estimates from the raw measured coordinates (no bias removed), cached."""
        if causal not in self._est:
            self._est[causal] = estimate_states(self.meas.t, self.q_meas, self.window, self.degree, causal)
        return self._est[causal]

    def _estimated(
        self, model: LabModel, spl: np.ndarray, rows: slice | None = None, smoothing: bool = False
    ) -> np.ndarray:
        """Polynomial state estimates with the model's sensor biases removed and the slider from the spline.

        smoothing=False: causal degree-`degree` fits over `window` samples (x0); True: centred
        Savitzky-Golay (SAVGOL_WINDOW, SAVGOL_DEGREE), the "savgol" estimator of K-step prediction.
        """
        if smoothing:
            if "savgol" not in self._est:
                self._est["savgol"] = estimate_states(self.meas.t, self.q_meas, SAVGOL_WINDOW, SAVGOL_DEGREE, False)
            est = self._est["savgol"]
        else:
            est = self.states(True)
        X = est.copy() if rows is None else est[rows].copy()
        for name, b in model.bias().items():
            X[:, 2 * Q_CHANNELS.index(name)] -= b
        if self.mode == 1:
            m = X.shape[0]
            seg = np.minimum(np.arange(m), spl.shape[0] - 1)
            tau = np.where(np.arange(m) > spl.shape[0] - 1, self.Ts, 0.0)
            c0, c1, c2, c3 = spl[seg, 0], spl[seg, 1], spl[seg, 2], spl[seg, 3]
            X[:, 10] = c0 + tau * (c1 + tau * (c2 + tau * c3))
            X[:, 11] = c1 + tau * (2 * c2 + 3 * c3 * tau)
        return X

    def _spline(self, model: LabModel) -> np.ndarray:
        b = model.bias().get("p_s", 0.0)
        if self.mode == 0 or b == 0.0:
            return self.spl_raw
        spl = self.spl_raw.copy()
        spl[:, 0] -= b
        return spl

    def _prepare(self, model: LabModel, compiled: bool = False) -> tuple:
        """(u, spl, fp, p, k, K_ext, user, up): the kernels' arguments (user: the compiled user effects)."""
        p_obj = model.params()
        u = np.ascontiguousarray(model.transform_inputs(self.meas.t, self.u_meas))
        plant = model.effects_model
        user = plant.compiled_user.func if compiled else NO_USER_FORCE
        return (
            u,
            self._spline(model),
            model.force_vector(),
            p_obj.vector(),
            linear_coefficients(p_obj),
            model.K_ext(),
            user,
            plant.user_vector(),
        )

    def _simulate(
        self, model: LabModel, compiled: bool, x0: np.ndarray, prep: tuple, n: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """Free run of the first n samples (all by default): (x (n, 12), f_s (n,), samples done)."""
        u, spl, fp, p, k, K_ext, user, up = prep
        n = u.shape[0] if n is None else int(n)
        u = u[:n]
        spl_n = spl[: max(n - 1, 1)] if self.mode == 1 else spl
        out_x = np.zeros((n, 12))
        out_f = np.full(n, np.nan)
        if compiled:
            t = self.meas.t[:n]
            done = run_free(x0, t, u, self.mode, spl_n, fp, p, k, K_ext, self.h, self.n_sub, user, up, out_x, out_f)
        else:
            args = (self.mode, spl_n, fp, p, k, K_ext, self.h, self.n_sub)
            done = free_python(model, x0, self.meas.t[:n], u, *args, out_x, out_f)
        return out_x, out_f, done

    def initial_state(self, model: LabModel, method: str = "fit", compiled: bool | None = None) -> np.ndarray:
        """x0 estimated from the data: "poly" (local polynomial fit) or "fit" (that, refined; module docstring)."""
        spl = self._spline(model)
        x0 = self._estimated(model, spl, slice(0, 1))[0]
        if method == "poly":
            return x0
        if method != "fit":
            raise ValueError(f"initial state method = {method!r}: allowed 'fit', 'poly' or an array of 12 numbers")
        use_compiled = model.compiled if compiled is None else bool(compiled)
        self._check_compiled(model, use_compiled)
        return self._refine_x0(model, x0, use_compiled, self._prepare(model, use_compiled))

    def noise_levels(self) -> np.ndarray:
        """Sensor noise std per coordinate (6,) of the measured coordinates (`state_estimation.noise_levels`)."""
        if self._noise is None:
            self._noise = noise_levels(self.q_meas)
        return self._noise

    def _refine_x0(self, model: LabModel, x0: np.ndarray, compiled: bool, prep: tuple) -> np.ndarray:
        """Initial state by output error over the first X0_FIT_SAMPLES samples, boxed around the poly estimate.

        Residuals are weighted by the sensor noise (`state_estimation.refine_initial_state`).
        """
        meas = self.meas
        L = min(X0_FIT_SAMPLES, meas.n)
        chans = meas.output_channels
        idx = [CHANNEL_STATE_INDEX[c] for c in chans]
        bias = model.bias()
        noise = self.noise_levels()
        Y = np.column_stack([meas.columns[c][:L] - bias.get(c, 0.0) for c in chans])
        sig = np.array([noise[Q_CHANNELS.index(c)] for c in chans])
        free = np.array([i for i in range(12) if not (self.mode == 1 and i >= 10)])
        width = x0_prior_width(self.q_meas[: min(self.window, meas.n)], noise, self.degree, self.Ts)

        def residual(x: np.ndarray) -> np.ndarray | None:
            out_x, _, done = self._simulate(model, compiled, x, prep, L)
            if done < L:
                return None
            return ((out_x[:, idx] - Y) / sig).ravel()

        return refine_initial_state(x0, free, width, residual)

    def observer_gain(self, model: LabModel, prep: tuple, x_lin: np.ndarray, kappa: float | None = None) -> np.ndarray:
        """Steady-state Kalman gain L (12, n_outputs) of the model linearised at x_lin (`state_estimation`)."""
        kappa = OBSERVER_KAPPA if kappa is None else float(kappa)
        fp, p, k, K_ext = prep[2:6]
        chans = self.meas.output_channels
        out_idx = [CHANNEL_STATE_INDEX[c] for c in chans]
        free = [i for i in range(12) if not (self.mode == 1 and i >= 10)]
        wm, wv, ddq, feff = np.empty((6, 6)), np.empty((5, 6)), np.empty(6), np.empty(6)
        u0 = np.zeros(3)

        def f(x: np.ndarray) -> np.ndarray:
            x = np.ascontiguousarray(x)
            dx = np.empty(12)
            q_ext = -effect_forces(x, fp, feff)
            _k.derivative(x, u0, q_ext, K_ext, self.mode, 0.0, p, k, wm, wv, ddq, dx)
            return dx

        noise = self.noise_levels()
        sig_y = np.array([noise[Q_CHANNELS.index(c)] for c in chans])
        return observer_gain(f, x_lin, free, out_idx, noise, sig_y, self.Ts, kappa)

    def observed_states(
        self, model: LabModel, x0: np.ndarray | str = "fit", compiled: bool | None = None, prep: tuple | None = None
    ) -> np.ndarray:
        """Causal state estimates (N, 12): the fixed-gain observer's posterior at every sample."""
        use_compiled = model.compiled if compiled is None else bool(compiled)
        self._check_compiled(model, use_compiled)
        prep = prep or self._prepare(model, use_compiled)
        u, spl, fp, p, k, K_ext, user, up = prep
        x_init = self._initial(model, x0, use_compiled, prep)
        x_lin = x_init.copy()
        x_lin[1::2] = 0.0
        L = self.observer_gain(model, prep, x_lin)
        chans = self.meas.output_channels
        bias = model.bias()
        Y = np.ascontiguousarray(np.column_stack([self.meas.columns[c] - bias.get(c, 0.0) for c in chans]))
        out_idx = np.array([CHANNEL_STATE_INDEX[c] for c in chans], dtype=np.int64)
        X = np.zeros((self.meas.n, 12))
        if use_compiled:
            t = self.meas.t
            args = (self.mode, spl, fp, p, k, K_ext, self.h, self.n_sub, user, up, X)
            done = run_observer(x_init, t, u, Y, out_idx, L, *args)
        else:
            args = (self.mode, spl, fp, p, k, K_ext, self.h, self.n_sub)
            done = observer_python(model, x_init, self.meas.t, u, Y, out_idx, L, *args, X)
        if done < self.meas.n:
            raise FloatingPointError(f"observer diverged at t = {self.meas.t[done]:.3f} s")
        return X

    def _initial(self, model: LabModel, x0: np.ndarray | str, compiled: bool, prep: tuple) -> np.ndarray:
        if isinstance(x0, str):
            x_init = self._estimated(model, prep[1], slice(0, 1))[0]
            if x0 == "fit":
                return self._refine_x0(model, x_init, compiled, prep)
            if x0 != "poly":
                raise ValueError(f"x0 = {x0!r}: allowed 'fit', 'poly' or an array of 12 numbers")
            return x_init
        x_init = np.array(x0, dtype=float).ravel()
        if x_init.shape != (12,) or not np.all(np.isfinite(x_init)):
            raise ValueError(f"x0: shape {x_init.shape}, must be 12 finite numbers")
        return x_init

    def run(
        self,
        model: LabModel,
        horizon: int | None = None,
        x0: np.ndarray | str = "fit",
        compiled: bool | None = None,
        estimator: str = "observer",
    ) -> Replay:
        """Replay the measured inputs through `model` (see `replay`)."""
        meas = self.meas
        n = meas.n
        use_compiled = model.compiled if compiled is None else bool(compiled)
        self._check_compiled(model, use_compiled)
        prep = self._prepare(model, use_compiled)
        u, spl, fp, p, k, K_ext, user, up = prep
        x_init = self._initial(model, x0, use_compiled, prep)
        if horizon is None:
            out_x, out_f, done = self._simulate(model, use_compiled, x_init, prep)
            if done < n:
                raise FloatingPointError(f"replay diverged: non-finite state at t = {meas.t[done]:.3f} s")
        else:
            K = int(horizon)
            if K < 1:
                raise ValueError(f"horizon = {horizon!r}: must be a positive number of samples")
            if estimator == "observer":
                X0 = self.observed_states(model, x_init, use_compiled, prep)
                X0[0] = x_init  # samples j <= K are predicted from the initial state, as in the free run
            elif estimator == "savgol":
                X0 = self._estimated(model, spl, smoothing=True)
                X0[0] = x_init
            else:
                raise ValueError(f"estimator = {estimator!r}: allowed 'observer', 'savgol'")
            out_x = np.zeros((n, 12))
            out_f = np.full(n, np.nan)
            if use_compiled:
                args = (self.mode, spl, fp, p, k, K_ext, self.h, self.n_sub, user, up, out_x)
                run_horizon(X0, K, meas.t, u, *args)
            else:
                args = (self.mode, spl, fp, p, k, K_ext, self.h, self.n_sub)
                horizon_python(model, X0, K, meas.t, u, *args, out_x)
            if not np.all(np.isfinite(out_x)):
                raise FloatingPointError("replay diverged: non-finite predicted state")
        if self.mode == 0:
            out_f = u[:, 2].copy()
            u_acting = u
        else:
            u_acting = u.copy()
            u_acting[:, 2] = np.nan
        outputs = {c: out_x[:, CHANNEL_STATE_INDEX[c]].copy() for c in meas.output_channels}
        outputs = model.transform_outputs(outputs)
        for arr in (out_x, out_f, u_acting, x_init, *outputs.values()):
            arr.setflags(write=False)
        return Replay(
            t=meas.t,
            x=out_x,
            outputs=outputs,
            f_s=out_f,
            u=u_acting,
            x0=x_init,
            horizon=horizon,
            slider_mode=meas.slider_mode,
            compiled=use_compiled,
            model=model,
            why="" if use_compiled else (model.effects_model.compiled_user.why or "compiled=False was asked"),
        )

    @staticmethod
    def _check_compiled(model: LabModel, compiled: bool) -> None:
        if compiled and not model.compiled:
            why = model.effects_model.compiled_user.why
            raise ValueError(f"compiled=True: {why}; use compiled=False or None (the Python path)")


def replay(
    meas: Measurement,
    model: LabModel | None = None,
    horizon: int | None = None,
    x0: np.ndarray | str = "fit",
    compiled: bool | None = None,
    n_sub: int = N_SUB,
) -> Replay:
    """Replay `meas`'s inputs through `model` (default: `LabModel.for_measurement(meas)`, Table 1).

    horizon=None: free run from x0. horizon=K: K-step-ahead prediction from causally estimated states.
    x0: "fit" (default: polynomial estimate refined by output error on the first 0.5 s), "poly" (the
    polynomial estimate alone) or 12 numbers. In kinematic mode the slider entries of x0 are replaced by
    the imposed trajectory. compiled=None: the numba kernel unless a user effect does not compile (then
    the Python path; `Replay.why` says why); True: the kernel or ValueError; False: the Python path.
    """
    model = model or LabModel.for_measurement(meas)
    return Replayer(meas, n_sub=n_sub).run(model, horizon=horizon, x0=x0, compiled=compiled)
