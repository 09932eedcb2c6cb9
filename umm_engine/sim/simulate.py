"""Closed-loop simulation: the nonlinear plant (RK4, fixed step <= 1 ms) under a sampled controller (ZOH, Ts).

Two paths give the same run: a compiled loop for affine-law controllers on a compiled plant (the speed
path: thousands of runs for tuning, robustness and fitting) and a generic loop that calls any
controller's `step()` and any effect in Python (the reference path; tests hold the two together).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from umm_engine.control.law import AffineLaw
from umm_engine.control.law_kernels import affine_law, integrate, stack_laws
from umm_engine.control.trajectory import shape_steps
from umm_engine.model import kernels as _k
from umm_engine.model.dynamics import Model
from umm_engine.sim.run import Run
from umm_engine.sim.settings import (
    DEFAULT_NOISE_STD,
    TRAVEL_MARGIN,
    Pulse,
    SimSettings,
    SimulationDiverged,
    SliderDrive,
    stepper_coefficients,
)

_OK, _NONFINITE, _OFF_TRAVEL = 0, 1, 2


def disturbance_table(pulses: tuple[Pulse, ...], n: int, Ts: float) -> np.ndarray:
    """Pendulum torque disturbances per sample (n, 2), held over each sample (ZOH)."""
    d = np.zeros((n, 2))
    t = np.arange(n) * Ts
    for p in pulses:
        on = (t >= p.t_start - 1e-9) & (t < p.t_start + p.duration - 1e-9)
        d[on, p.pendulum - 1] += p.torque
    return d


def _noise(settings: SimSettings, n: int) -> np.ndarray:
    if settings.noise_scale == 0.0:
        return np.zeros((n, 12))
    rng = np.random.default_rng(settings.seed)
    return rng.standard_normal((n, 12)) * (np.asarray(DEFAULT_NOISE_STD) * settings.noise_scale)


@numba.njit(cache=True, nogil=True)
def _fast_loop(
    x0,
    p_ref,
    grid,
    x_r,
    u_r,
    r,
    Kx,
    Kz,
    Ke,
    u_min,
    u_max,
    anti_windup,
    dist,
    noise,
    mode,
    tau_v,
    a_max,
    v_max,
    drive_a,
    drive_b,
    p,
    k,
    K_ext,
    dt,
    n_sub,
    p_s_limit,
    out_x,
    out_u,
    out_cmd,
    out_v,
    out_ref,
):
    """The closed loop of `_generic_loop`, compiled: the one affine-law kernel (`law_kernels`) over the schedule
    of the run's targets, at the step reference p_ref (n,); returns (samples completed, status)."""
    n = p_ref.shape[0]
    x = x0.copy()
    z = np.zeros(3)
    b = np.zeros(3)
    q_ext = np.zeros(6)
    meas = np.empty(12)
    raw = np.empty(3)
    u = np.empty(3)
    xr = np.empty(12)
    rr = np.empty(3)
    kz = np.empty((3, 3))
    for s in range(n):
        for i in range(12):
            out_x[s, i] = x[i]
            meas[i] = x[i] + noise[s, i]
        affine_law(meas, p_ref[s], 0.0, 0.0, b, z, grid, x_r, u_r, r, Kx, Kz, Ke, u_min, u_max, raw, u, xr, rr, kz)
        for i in range(3):
            out_cmd[s, i] = raw[i]
        integrate(z, meas, rr, raw, u, kz, anti_windup)
        u[0] += dist[s, 0]
        u[1] += dist[s, 1]
        v_s_cmd = np.nan
        if mode == 1:
            v_s_cmd = drive_a * meas[11] + drive_b * u[2]
            v_s_cmd = min(max(v_s_cmd, -v_max), v_max)
        f = _k.rk4(x, u, q_ext, K_ext, mode, 0.0 if mode == 0 else v_s_cmd, tau_v, a_max, p, k, dt, n_sub)
        out_u[s, 0] = u[0]
        out_u[s, 1] = u[1]
        out_u[s, 2] = f
        out_v[s] = v_s_cmd
        out_ref[s, 0] = rr[2]
        out_ref[s, 1] = rr[0]
        out_ref[s, 2] = rr[1]
        for i in range(12):
            if not np.isfinite(x[i]):
                return s + 1, _NONFINITE
        if abs(x[10]) > p_s_limit:
            return s + 1, _OFF_TRAVEL
    return n, _OK


def run_closed_loop(
    plant: Model,
    nominal: Model,
    controller,
    moves: tuple[tuple[float, float], ...],
    pulses: tuple[Pulse, ...] = (),
    settings: SimSettings | None = None,
    x0: np.ndarray | None = None,
    fast: bool | None = None,
    shaper: object | None = None,
) -> Run:
    """Simulate `controller` (a `controllers.ScheduledController`) on `plant` through the slider `moves`.

    `nominal` is the model the controller believes (it sets the stepper's force-to-velocity
    conversion). `fast=None` picks the compiled loop whenever the plant allows it. `shaper` (`times`,
    `amplitudes`, e.g. `control.shaping.zv`) turns each step into its shaped staircase (`shape_steps`).
    """
    settings = settings or SimSettings()
    n = settings.n_samples
    if not moves or moves[0][0] != 0.0:
        raise ValueError(f"moves = {moves!r}: the first move must be at t = 0")
    steps = tuple(moves)
    if shaper is not None:
        moves = shape_steps(
            tuple((float(a), float(b)) for a, b in moves), tuple(shaper.times), tuple(shaper.amplitudes)
        )
    t = np.arange(n) * settings.Ts
    law_index = np.zeros(n, dtype=np.int64)
    p_ref = np.zeros(n)
    laws: list[AffineLaw] = []
    for i, (t_move, target) in enumerate(moves):
        controller.set_target(target)
        laws.append(controller.law)
        law_index[t >= t_move - 1e-9] = i
        p_ref[t >= t_move - 1e-9] = controller.law.r[2]
    # the schedule of the run's targets: the step reference sits on its grid points, where it is each design
    by_target = {float(w.r[2]): w for w in laws}
    grid = np.array(sorted(by_target))
    controller.set_target(moves[0][1])
    controller.reset()
    x0 = laws[0].x_r.copy() if x0 is None else np.asarray(x0, dtype=float).copy()
    dist = disturbance_table(pulses, n, settings.Ts)
    noise = _noise(settings, n)
    drive_a, drive_b = stepper_coefficients(nominal, settings.Ts)
    mode = 0 if settings.slider.mode == "force" else 1
    # the compiled loop has no input/sensor effects and no QP (mpc-c solves it each sample on the Python path)
    constrained = bool(getattr(controller, "constrained", False))
    coverable = plant.compiled and not plant.effects.per_sample and not constrained
    use_fast = coverable if fast is None else fast
    if use_fast and not coverable:
        why = "the controller solves a QP each sample" if constrained else "the plant has effects outside the kernels"
        raise ValueError(f"fast=True: {why}")
    out_x = np.zeros((n, 12))
    out_u = np.zeros((n, 3))
    out_cmd = np.zeros((n, 3))
    out_v = np.full(n, np.nan)
    out_ref = np.zeros((n, 3))
    p_s_limit = plant.params.travel + TRAVEL_MARGIN
    if use_fast:
        done, status = _fast_loop(
            x0,
            p_ref,
            grid,
            *stack_laws([by_target[g] for g in grid]),
            settings.anti_windup,
            dist,
            noise,
            mode,
            settings.slider.tau_v,
            settings.slider.a_max,
            settings.slider.v_max,
            drive_a,
            drive_b,
            plant.p,
            plant.k,
            plant.K_ext,
            settings.dt,
            settings.substeps,
            p_s_limit,
            out_x,
            out_u,
            out_cmd,
            out_v,
            out_ref,
        )
    else:
        done, status = _generic_loop(
            plant,
            controller,
            moves,
            law_index,
            x0,
            dist,
            noise,
            mode,
            settings,
            drive_a,
            drive_b,
            p_s_limit,
            out_x,
            out_u,
            out_cmd,
            out_v,
            out_ref,
        )
    if status == _NONFINITE:
        raise SimulationDiverged(f"the plant state became non-finite at t = {t[done - 1]:.2f} s")
    if status == _OFF_TRAVEL:
        raise SimulationDiverged(f"the slider left its travel (|p_s| > {p_s_limit:.3f} m) at t = {t[done - 1]:.2f} s")
    p_e = _k.end_effector_path(out_x, plant.p, np.empty((n, 3)))  # = plant.end_effector(x) per sample
    u_min, u_max = laws[0].u_min.copy(), laws[0].u_max.copy()
    return Run(
        t=t,
        x=out_x,
        u=out_u,
        ref=out_ref,
        p_e=p_e,
        u_cmd=out_cmd,
        tau_d=dist,
        v_s_cmd=out_v,
        u_min=u_min,
        u_max=u_max,
        moves=[(float(a), float(b)) for a, b in steps],
        meta={
            "shaper": None if shaper is None else getattr(shaper, "kind", "custom"),
            "Ts": settings.Ts,
            "dt": settings.dt,
            "slider": settings.slider.mode,
            "noise_scale": settings.noise_scale,
            "compiled": bool(use_fast),
            "params": plant.params,
        },
    )


def _generic_loop(
    plant: Model,
    controller,
    moves,
    law_index,
    x0,
    dist,
    noise,
    mode,
    settings,
    drive_a,
    drive_b,
    p_s_limit,
    out_x,
    out_u,
    out_cmd,
    out_v,
    out_ref,
) -> tuple[int, int]:
    """Reference path: `controller.step()` each sample, the plant (with any effects) by RK4.

    The plant's input effects act on the command [tau_p1 + disturbance, tau_p2 + disturbance, f_s or the
    stepper's v_s_cmd], starting settled at the first one (the run starts at rest under it); the run records
    the command, so a replay of it with the same effects reproduces it.
    """
    x = x0.copy()
    current = 0
    dt, n_sub, drive = settings.dt, settings.substeps, settings.slider
    stream = None if plant.effects.inputs.identity else plant.input_stream(settings.Ts)
    for s in range(len(law_index)):
        if law_index[s] != current:
            current = int(law_index[s])
            controller.set_target(moves[current][1])
        out_x[s] = x
        meas = plant.measure(s * settings.Ts, x) + noise[s]
        u = np.array(controller.step(meas), dtype=float)
        out_cmd[s] = getattr(controller, "last_raw", u)
        u[:2] += dist[s]
        v_s_cmd = math.nan
        if mode == 1:
            v_s_cmd = min(max(drive_a * meas[11] + drive_b * u[2], -drive.v_max), drive.v_max)
        acting, v_acting = u, v_s_cmd
        if stream is not None:
            acting = stream.step(np.array([u[0], u[1], u[2] if mode == 0 else v_s_cmd]))
            v_acting = acting[2] if mode == 1 else v_s_cmd
        f_sum = 0.0
        for i in range(n_sub):
            x, f = rk4_python(plant, (s * n_sub + i) * dt, x, acting, dt, mode, v_acting, drive)
            f_sum += f
        # the commanded input; in stepper mode f_s is the drive force that acted
        out_u[s] = (u[0], u[1], u[2] if mode == 0 and stream is not None else f_sum / n_sub)
        out_v[s] = v_s_cmd
        law = controller.law
        out_ref[s] = (law.r[2], law.r[0], law.r[1])
        if not np.all(np.isfinite(x)):
            return s + 1, _NONFINITE
        if abs(x[10]) > p_s_limit:
            return s + 1, _OFF_TRAVEL
    return len(law_index), _OK


def rk4_python(
    plant: Model, t: float, x: np.ndarray, u: np.ndarray, dt: float, mode: int, v_s_cmd: float, drive: SliderDrive
) -> tuple[np.ndarray, float]:
    """One RK4 step of dt of the plant (Python path, any effects) under the acting input u (and v_s_cmd, stepper).

    Returns the new state and the slider force (the input f_s when force-driven, the stepper's reaction else).
    """

    def f(tt: float, xx: np.ndarray) -> tuple[np.ndarray, float]:
        if mode == 0:
            return plant.rhs(tt, xx, u), float(u[2])
        acc = _k.stepper_acceleration(xx[11], v_s_cmd, drive.tau_v, drive.a_max)
        return plant.rhs_kinematic(tt, xx, u, acc)

    k1, f1 = f(t, x)
    k2, f2 = f(t + dt / 2, x + dt / 2 * k1)
    k3, f3 = f(t + dt / 2, x + dt / 2 * k2)
    k4, f4 = f(t + dt, x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), (f1 + 2 * f2 + 2 * f3 + f4) / 6
