"""Performance metrics of a closed-loop run (Sec. 4: settling, vibration, tracking, end-effector accuracy).

`compute_metrics(run)` returns a JSON-serialisable dict (plain floats, ints, strings, lists, None for
"undefined"); `metrics_summary(metrics)` a short text. Definitions (t_k are the run's sample times):

Segments. `run.moves` is a list of (t_0, target); move j's segment holds the samples with
t_0 <= t_k < t_0 of the next move (or up to the last sample). Disturbances inside a segment (the
paper's pendulum pulses) belong to it.

Slider settling (per move). Move size Delta = target - p_s(t_0) (p_s at the segment's first sample).
Error e_k = p_s,k - target, band b = band |Delta|. With k* the last segment sample where |e| > b, the
settling time is T_s = t_c - t_0, t_c the band crossing interpolated linearly between t_k* and
t_k*+1; T_s = 0 if |e| <= b on every sample; None (not settled) if the segment ends less than `hold`
seconds after t_c (or out of band), and None for a zero-size move (a hold: no band to settle into).

Each move also carries `settling_time`: {p_s, p_mz, alpha_m, beta_m} -> s or None, a flat view of the
slider's and the vibration's settling times.

Vibration (per move, for s in p_mz, alpha_m, beta_m). The rest value is s_f = s at the segment's last
sample (the equilibrium the segment ends in: for alpha_m the equilibrium tilt, which `run.ref` does not
carry). Deviation d_k = s_k - s_f; peak P = max |d| over the segment, RMS = sqrt(int d^2 dt / T_seg)
(trapezoidal rule), band b = max(band P, atol) and the settling time as for the slider (time after t_0
after which |d| <= b, interpolated; 0 for a signal that never leaves the band, in particular P <= atol,
so round-off (e.g. beta_m ~ 1e-16 rad of a symmetric run) does not get a settling time; None if the
in-band stretch before the segment's end is shorter than `hold`). atol defaults to 1e-9 (m or rad).

Tracking (whole run, eq 14 errors). IAE_i = int |r_i - y_i| dt over [t_0, t_N-1] for p_s, theta_p1,
theta_p2, in m s and rad s. The reference is held over [t_k, t_k+1) as the controller holds it
(r = run.ref) and the output y is linear between samples, so e is linear on each interval and |e| is
integrated exactly, zero crossings included (a reference step counts from its own sample on).

End effector (eq 3c). Nominal target p_e* = o + [0, 0, p_s_ref]: where the end effector would be with
the platform at rest and untilted (p_mz = alpha = beta = 0) and the slider on its reference; o =
(p_mx + x_s0, p_my + y_s0, z_s0) from `params`, else from `run.meta["params"]` if it is a Params, else
from the first sample, o = p_e(0) - [0, 0, p_s(0)] (assumes the run starts untilted; the output says
which). Per move: `final_error` |p_e - p_e*| at the segment's last sample (and its x, y, z components);
`max_error` max |p_e - p_e*| once the slider has settled (from t_0 + T_s; from t_0 for a zero-size move;
None if the slider does not settle); `max_platform_error` max |p_e - o - [0, 0, p_s]| over the segment:
the error the platform's out-of-plane motion alone causes (vibration plus static tilt), slider error
excluded. Whole run: the same at the last sample and over all samples.

Control effort (per input). The actuator input is run.u minus the pendulum disturbance run.tau_d (the
saturated controller output; for a stepper-driven slider f_s is the drive's reaction force). u is held
over [t_k, t_k+1) (zero-order hold), so int u^2 dt = sum u_k^2 (t_k+1 - t_k) exactly (last interval Ts);
RMS = sqrt(int u^2 dt / T_run), T_run = N Ts; peak = max |u_k|. Units N^2 m^2 s (torques), N^2 s (force);
RMS and peak N m, N.

Saturation (per input). Time with u_cmd < u_min or u_cmd > u_max (strictly beyond), each sample
counting its hold interval, s. NaN commands (an unused channel) never count. `saturation_share`: that time
over T_run per input, and "any": the share of T_run with at least one input beyond its bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from umm_engine.model.dynamics import INPUT_NAMES
from umm_engine.model.params import Params
from umm_engine.sim.run import Run

_VIBRATION = (("p_mz", 0), ("alpha_m", 2), ("beta_m", 4))
_TRACKING = (("p_s", 10), ("theta_p1", 6), ("theta_p2", 8))  # ref columns 0, 1, 2
_EPS_T = 1e-9  # s, tolerance when assigning samples to moves (as the simulator does)


@dataclass(frozen=True)
class Segment:
    """One move's samples: indices [start, stop) of the run, its start time t_0 (s) and slider target (m)."""

    index: int
    t0: float
    target: float
    start: int
    stop: int


def _f(v: float | None) -> float | None:
    """Plain float, or None for undefined / non-finite values (JSON has no NaN)."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _sample_period(run: Run) -> float:
    ts = run.meta.get("Ts") if isinstance(run.meta, dict) else None
    if isinstance(ts, (int, float)) and ts > 0:
        return float(ts)
    if len(run.t) > 1:
        return float(np.median(np.diff(run.t)))
    return 0.0


def _hold_intervals(run: Run) -> np.ndarray:
    """Duration each sample's input is held, s: t_k+1 - t_k, the last one Ts."""
    dt = np.empty(len(run.t))
    dt[:-1] = np.diff(run.t)
    dt[-1] = _sample_period(run)
    return dt


def _trapz(y: np.ndarray, t: np.ndarray) -> float:
    if len(t) < 2:
        return 0.0
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def _iae(r: np.ndarray, y: np.ndarray, t: np.ndarray) -> float:
    """int |r - y| dt with r held over each interval and y linear: exact for a linear e per interval."""
    ea = r[:-1] - y[:-1]
    eb = r[:-1] - y[1:]
    h = np.diff(t)
    same = ea * eb >= 0.0
    aa, ab = np.abs(ea), np.abs(eb)
    with np.errstate(invalid="ignore", divide="ignore"):
        crossing = np.where(aa + ab > 0.0, (ea * ea + eb * eb) / (2.0 * (aa + ab)), 0.0)
    return float(np.sum(np.where(same, 0.5 * (aa + ab), crossing) * h))


def segments(run: Run) -> list[Segment]:
    """The run split at its moves (see the module docstring)."""
    t = np.asarray(run.t, dtype=float)
    out: list[Segment] = []
    moves = sorted(run.moves, key=lambda m: m[0])
    for j, (t0, target) in enumerate(moves):
        t_next = moves[j + 1][0] if j + 1 < len(moves) else math.inf
        idx = np.flatnonzero((t >= t0 - _EPS_T) & (t < t_next - _EPS_T))
        if idx.size:
            out.append(Segment(j, float(t0), float(target), int(idx[0]), int(idx[-1]) + 1))
    return out


def settling_time(t: np.ndarray, dev: np.ndarray, bound: float, t0: float, hold: float = 0.1) -> float | None:
    """Time after t0 (s) after which |dev| <= bound for good, linearly interpolated at the last crossing.

    0 if |dev| <= bound on every sample; None if |dev| > bound at the last sample or the in-band stretch
    before the last sample is shorter than `hold` (s).
    """
    a = np.abs(np.asarray(dev, dtype=float))
    out = np.flatnonzero(a > bound)
    if out.size == 0:
        return 0.0
    k = int(out[-1])
    if k == len(a) - 1:
        return None
    frac = (a[k] - bound) / (a[k] - a[k + 1])
    tc = float(t[k] + frac * (t[k + 1] - t[k]))
    if t[-1] - tc < hold:
        return None
    return max(0.0, tc - t0)


def _ee_offset(run: Run, params: Params | None) -> tuple[np.ndarray, str]:
    """o = p_e* - [0, 0, p_s_ref] (m) and where it came from."""
    if params is None and isinstance(run.meta, dict) and isinstance(run.meta.get("params"), Params):
        params = run.meta["params"]
    if params is not None:
        return np.array([params.p_mx + params.r_s0[0], params.p_my + params.r_s0[1], params.r_s0[2]]), "params"
    o = np.asarray(run.p_e[0], dtype=float).copy()
    o[2] -= float(run.x[0, 10])
    return o, "initial-sample"


def _vibration(
    t: np.ndarray, s: np.ndarray, t0: float, band: float, hold: float, atol: float
) -> dict[str, float | None]:
    final = float(s[-1])
    d = s - final
    peak = float(np.max(np.abs(d)))
    span = float(t[-1] - t[0])
    rms = math.sqrt(_trapz(d * d, t) / span) if span > 0 else 0.0
    ts = settling_time(t, d, max(band * peak, atol), t0, hold)
    return {"settling_time": _f(ts), "peak": peak, "rms": rms, "final": final}


def _move_metrics(
    run: Run, seg: Segment, band: float, hold: float, atol: float, offset: np.ndarray
) -> dict[str, object]:
    sl = slice(seg.start, seg.stop)
    t = np.asarray(run.t[sl], dtype=float)
    x = np.asarray(run.x[sl], dtype=float)
    p_s = x[:, 10]
    size = seg.target - float(p_s[0])
    err = p_s - seg.target
    if size != 0.0:
        ts_slider = settling_time(t, err, band * abs(size), seg.t0, hold)
        overshoot = max(0.0, float(np.max(np.sign(size) * err))) / abs(size)
    else:
        ts_slider, overshoot = None, None
    vib = {name: _vibration(t, x[:, i], seg.t0, band, hold, atol) for name, i in _VIBRATION}

    p_e = np.asarray(run.p_e[sl], dtype=float)
    target = offset[None, :] + np.column_stack([np.zeros_like(t), np.zeros_like(t), run.ref[sl, 0]])
    rigid = offset[None, :] + np.column_stack([np.zeros_like(t), np.zeros_like(t), p_s])
    e_target = np.linalg.norm(p_e - target, axis=1)
    e_platform = np.linalg.norm(p_e - rigid, axis=1)
    if size == 0.0:
        max_error: float | None = float(np.max(e_target))
    elif ts_slider is None:
        max_error = None
    else:
        after = t >= seg.t0 + ts_slider - _EPS_T
        max_error = float(np.max(e_target[after])) if np.any(after) else None
    return {
        "index": seg.index,
        "t_start": seg.t0,
        "t_end": float(t[-1]),
        "target": seg.target,
        "size": size,
        "slider": {"settling_time": _f(ts_slider), "overshoot": _f(overshoot), "final_error": float(err[-1])},
        "vibration": vib,
        "settling_time": {"p_s": _f(ts_slider), **{n: v["settling_time"] for n, v in vib.items()}},
        "end_effector": {
            "final_error": float(e_target[-1]),
            "final_error_xyz": (p_e[-1] - target[-1]).tolist(),
            "max_error": _f(max_error),
            "max_platform_error": float(np.max(e_platform)),
        },
    }


def _truncate(run: Run, until: float) -> Run:
    """The run's samples with t <= until and the moves that start by then."""
    n = int(np.count_nonzero(np.asarray(run.t) <= until + _EPS_T))
    return Run(
        t=run.t[:n],
        x=run.x[:n],
        u=run.u[:n],
        ref=run.ref[:n],
        p_e=run.p_e[:n],
        u_cmd=run.u_cmd[:n],
        tau_d=run.tau_d[:n],
        v_s_cmd=run.v_s_cmd[:n],
        u_min=run.u_min,
        u_max=run.u_max,
        moves=[m for m in run.moves if m[0] <= until + _EPS_T],
        meta=run.meta,
    )


def compute_metrics(
    run: Run,
    band: float = 0.02,
    params: Params | None = None,
    hold: float = 0.1,
    until: float | None = None,
    atol: float = 1e-9,
) -> dict[str, object]:
    """Metrics of `run` (definitions and units in the module docstring).

    band: settling band as a fraction (0.02 = 2 %) of the move size (slider) or of the segment's peak
    excursion (vibration). params: the plant's parameters for the end-effector target (optional).
    hold: minimum in-band time (s) before a segment's end for a signal to count as settled.
    until: analyse only the samples with t <= until (s), e.g. to leave out later disturbance pulses;
    every metric, whole-run ones included, then refers to the truncated run.
    atol: absolute floor of the vibration band, m for p_mz and rad for alpha_m, beta_m.
    """
    if not 0.0 < band < 1.0:
        raise ValueError(f"band = {band!r}: must be in (0, 1)")
    if not hold >= 0.0:
        raise ValueError(f"hold = {hold!r} s: must be >= 0")
    if not atol >= 0.0:
        raise ValueError(f"atol = {atol!r}: must be >= 0")
    if until is not None:
        if not (isinstance(until, (int, float)) and math.isfinite(until)):
            raise ValueError(f"until = {until!r} s: must be a finite number")
        run = _truncate(run, float(until))
    t = np.asarray(run.t, dtype=float)
    if t.ndim != 1 or len(t) < 2:
        raise ValueError(f"run.t: {len(t)} samples, need at least 2")
    x = np.asarray(run.x, dtype=float)
    offset, source = _ee_offset(run, params)

    iae = {name: _iae(np.asarray(run.ref[:, j], dtype=float), x[:, i], t) for j, (name, i) in enumerate(_TRACKING)}

    dt = _hold_intervals(run)
    total = float(np.sum(dt))
    u_act = np.asarray(run.u, dtype=float).copy()
    u_act[:, :2] -= np.asarray(run.tau_d, dtype=float)
    effort = {}
    saturation = {}
    share: dict[str, float] = {}
    u_cmd = np.asarray(run.u_cmd, dtype=float)
    any_beyond = np.zeros(len(t), dtype=bool)
    for i, name in enumerate(INPUT_NAMES):
        integral = float(np.sum(u_act[:, i] ** 2 * dt))
        effort[name] = {
            "integral_u2": integral,
            "rms": math.sqrt(integral / total) if total > 0 else 0.0,
            "peak": float(np.max(np.abs(u_act[:, i]))),
        }
        with np.errstate(invalid="ignore"):
            beyond = (u_cmd[:, i] < run.u_min[i]) | (u_cmd[:, i] > run.u_max[i])
        saturation[name] = float(np.sum(dt[beyond]))
        share[name] = saturation[name] / total if total > 0 else 0.0
        any_beyond |= beyond
    share["any"] = float(np.sum(dt[any_beyond])) / total if total > 0 else 0.0

    p_e = np.asarray(run.p_e, dtype=float)
    target_end = offset + np.array([0.0, 0.0, run.ref[-1, 0]])
    rigid = offset[None, :] + np.column_stack([np.zeros_like(t), np.zeros_like(t), x[:, 10]])
    moves = [_move_metrics(run, seg, band, hold, atol, offset) for seg in segments(run)]
    return {
        "band": float(band),
        "hold": float(hold),
        "until": _f(until),
        "atol": float(atol),
        "duration": total,
        "samples": len(t),
        "moves": moves,
        "iae": iae,
        "effort": effort,
        "saturation_time": saturation,
        "saturation_share": share,
        "end_effector": {
            "target_source": source,
            "offset": offset.tolist(),
            "final_error": float(np.linalg.norm(p_e[-1] - target_end)),
            "final_error_xyz": (p_e[-1] - target_end).tolist(),
            "max_platform_error": float(np.max(np.linalg.norm(p_e - rigid, axis=1))),
        },
    }


def _fmt_time(v: object) -> str:
    return "not settled" if v is None else f"{v:.2f} s"


def metrics_summary(metrics: dict[str, object]) -> str:
    """A few lines of text for a `compute_metrics` result."""
    m = metrics
    lines = [f"run {m['duration']:.2f} s, {m['samples']} samples, settling band {100 * m['band']:.0f} %"]
    for mv in m["moves"]:
        sl, vib, ee = mv["slider"], mv["vibration"], mv["end_effector"]
        head = f"move {mv['index']} at {mv['t_start']:.2f} s -> p_s {mv['target']:+.3f} m"
        if mv["size"] != 0.0:
            os_ = "" if sl["overshoot"] is None else f", overshoot {100 * sl['overshoot']:.1f} %"
            head += f" (size {mv['size']:+.3f} m): slider settles {_fmt_time(sl['settling_time'])}{os_}"
        else:
            head += " (hold)"
        lines.append(head)
        lines.append(
            "  vibration settles: "
            + ", ".join(f"{n} {_fmt_time(vib[n]['settling_time'])}" for n in ("p_mz", "alpha_m", "beta_m"))
        )
        lines.append(
            f"  peak / RMS: p_mz {1e3 * vib['p_mz']['peak']:.3f} / {1e3 * vib['p_mz']['rms']:.3f} mm, "
            f"alpha_m {1e3 * vib['alpha_m']['peak']:.3f} / {1e3 * vib['alpha_m']['rms']:.3f} mrad, "
            f"beta_m {1e3 * vib['beta_m']['peak']:.3f} / {1e3 * vib['beta_m']['rms']:.3f} mrad"
        )
        mx = "n/a" if ee["max_error"] is None else f"{1e3 * ee['max_error']:.3f} mm"
        lines.append(
            f"  end effector: final error {1e3 * ee['final_error']:.3f} mm, max after arrival {mx}, "
            f"max from the platform {1e3 * ee['max_platform_error']:.3f} mm"
        )
    iae = m["iae"]
    lines.append(
        f"IAE: p_s {iae['p_s']:.4g} m s, theta_p1 {iae['theta_p1']:.4g} rad s, theta_p2 {iae['theta_p2']:.4g} rad s"
    )
    eff = m["effort"]
    lines.append(
        "effort RMS: " + ", ".join(f"{n} {eff[n]['rms']:.4g} {'N' if n == 'f_s' else 'N m'}" for n in INPUT_NAMES)
    )
    sat = m["saturation_time"]
    lines.append("time in saturation: " + ", ".join(f"{n} {sat[n]:.2f} s" for n in INPUT_NAMES))
    ee = m["end_effector"]
    lines.append(
        f"end effector at the end: error {1e3 * ee['final_error']:.3f} mm "
        f"(x, y, z = {', '.join(f'{1e3 * v:+.3f}' for v in ee['final_error_xyz'])} mm), "
        f"target from {ee['target_source']}"
    )
    return "\n".join(lines)
