"""ZV/ZVD input shaping (umm_engine/control/shaping.py): impulse trains, residual vibration, the model's mode."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from scipy import signal
from scipy.optimize import brentq

from umm_engine.control.design import make_controller
from umm_engine.control.schedule import build_schedule
from umm_engine.control.shaping import (
    LIGHT_DAMPING,
    SHAPERS,
    Shaper,
    dominant_mode,
    insensitivity,
    make_shaper,
    residual_vibration,
    robustness,
    shaped_sample,
    shaper_at,
    shaper_schedule,
    slider_modes,
    slider_system,
    zv,
    zvd,
)
from umm_engine.control.trajectory import Shaped, plan_move
from umm_engine.live.jobs import Move
from umm_engine.live.offline import run_job
from umm_engine.model.dynamics import Model
from umm_engine.model.equilibrium import solve
from umm_engine.model.linearize import linearize, modes
from umm_engine.model.params import table1
from umm_engine.sim.plant import SimPlant
from umm_engine.sim.settings import SimSettings, SliderDrive
from umm_engine.sim.simulate import run_closed_loop

MODEL = Model(table1())
DESIGNS = [(1.4, 0.0), (1.4, 0.06), (5.0, 0.03), (0.3, 0.4)]


def _oscillator_V(shaper: Shaper, frequency_hz: float, zeta: float) -> float:
    """Residual vibration of x'' + 2 zeta w x' + w^2 x = w^2 u under the shaped unit step (scipy lsim, ZOH input).

    The residual amplitude sqrt(e^2 + ((e' + zeta w e) / w_d)^2) of e = x - 1 at the last impulse, over the
    unshaped step's at its start (Singer & Seering's normalisation): an independent numerical V.
    """
    w = 2 * math.pi * frequency_hz
    wd = w * math.sqrt(1 - zeta**2)
    t_end = shaper.times[-1]
    n = 4000
    dt = t_end / n
    T = np.arange(n + 1) * dt
    sys = signal.lti([[0, 1], [-(w**2), -2 * zeta * w]], [[0], [w**2]], [[1, 0], [0, 1]], [[0], [0]])

    def amplitude(e: float, de: float) -> float:
        return math.hypot(e, (de + zeta * w * e) / wd)

    shaped = np.zeros_like(T)
    for ti, ai in zip(shaper.times, shaper.amplitudes, strict=True):
        shaped[T >= ti - dt / 2] += ai
    _, _, x = signal.lsim(sys, shaped, T, interp=False)
    return amplitude(x[-1, 0] - 1.0, x[-1, 1]) / amplitude(-1.0, 0.0)  # the unshaped step starts at e = -1, e' = 0


@pytest.mark.parametrize("kind", SHAPERS)
@pytest.mark.parametrize(("f", "zeta"), DESIGNS)
def test_shaper_cancels_its_mode(kind: str, f: float, zeta: float) -> None:
    s = make_shaper(kind, f, zeta)
    assert s.times[0] == 0.0 and all(b > a for a, b in zip(s.times, s.times[1:], strict=False))
    assert sum(s.amplitudes) == pytest.approx(1.0, abs=1e-15) and min(s.amplitudes) > 0
    # impulses half a damped period apart (Singer & Seering)
    half = 0.5 / (f * math.sqrt(1 - zeta**2))
    assert np.diff(s.times) == pytest.approx([half] * (len(s.times) - 1), rel=1e-14)
    assert residual_vibration(s, f) < 1e-12
    assert s.duration == s.times[-1]


def test_undamped_shapers_are_the_textbook_ones() -> None:
    assert zv(2.0).amplitudes == pytest.approx((0.5, 0.5)) and zv(2.0).times == pytest.approx((0.0, 0.25))
    assert zvd(2.0).amplitudes == pytest.approx((0.25, 0.5, 0.25)) and zvd(2.0).times[-1] == pytest.approx(0.5)
    # closed forms for zeta = 0: V_zv = |cos(pi r / 2)|, V_zvd = cos^2(pi r / 2)
    r = np.linspace(0.3, 1.7, 29)
    assert robustness(zv(2.0), r) == pytest.approx(np.abs(np.cos(np.pi * r / 2)), abs=1e-12)
    assert robustness(zvd(2.0), r) == pytest.approx(np.cos(np.pi * r / 2) ** 2, abs=1e-12)


@pytest.mark.parametrize(("f", "zeta"), DESIGNS)
def test_zvd_has_zero_derivative_at_the_design_frequency(f: float, zeta: float) -> None:
    # V grows linearly off design for ZV (one zero) and quadratically for ZVD (a double zero: dV/domega = 0).
    for kind, ratio in (("zv", 2.0), ("zvd", 4.0)):
        s = make_shaper(kind, f, zeta)
        for h in (1e-3, -1e-3):
            v1 = residual_vibration(s, f * (1 + h))
            v2 = residual_vibration(s, f * (1 + 2 * h))
            assert v2 / v1 == pytest.approx(ratio, rel=1e-2), (kind, h)
    s = zvd(f, zeta)
    h = 1e-6
    slope = (residual_vibration(s, f * (1 + h)) - residual_vibration(s, f * (1 - h))) / (2 * h * f)
    assert abs(slope) < 1e-9


@pytest.mark.parametrize("kind", SHAPERS)
@pytest.mark.parametrize("zeta", [0.0, 0.06])
def test_residual_vibration_matches_a_simulated_oscillator(kind: str, zeta: float) -> None:
    s = make_shaper(kind, 1.4, zeta)
    for r in (0.6, 0.85, 0.97, 1.0, 1.05, 1.2, 1.5):
        simulated = _oscillator_V(s, 1.4 * r, zeta)
        assert residual_vibration(s, 1.4 * r) == pytest.approx(simulated, abs=2e-4), r


def _width_5pct(s: Shaper) -> tuple[float, float]:
    """The frequency ratios either side of 1 where V reaches 5 % (scipy's brentq on the flanks)."""
    v = lambda r: residual_vibration(s, r * s.frequency_hz) - 0.05  # noqa: E731
    return brentq(v, 0.5, 1.0), brentq(v, 1.0, 1.6)


@pytest.mark.parametrize("zeta", [0.0, 0.06])
def test_insensitivity_widths_zv_narrow_zvd_wide(zeta: float) -> None:
    widths = {}
    for kind in SHAPERS:
        s = make_shaper(kind, 1.4, zeta)
        lo, hi = _width_5pct(s)
        assert insensitivity(s) == pytest.approx((lo, hi), abs=1e-12)
        # the simulated oscillator agrees that V = 5 % there
        assert _oscillator_V(s, lo * 1.4, zeta) == pytest.approx(0.05, abs=5e-4)
        assert _oscillator_V(s, hi * 1.4, zeta) == pytest.approx(0.05, abs=5e-4)
        widths[kind] = hi - lo
        # inside the width V < 5 %, outside above
        assert np.all(robustness(s, np.linspace(lo + 1e-6, hi - 1e-6, 50)) < 0.05)
        assert np.all(robustness(s, np.array([lo - 0.01, hi + 0.01])) > 0.05)
    if zeta == 0.0:  # closed forms: ZV 1 +- 2 asin(0.05)/pi (width 0.064), ZVD 1 +- 2 asin(sqrt 0.05)/pi (0.287)
        assert widths["zv"] == pytest.approx(4 * math.asin(0.05) / math.pi, rel=1e-9)
        assert widths["zvd"] == pytest.approx(4 * math.asin(math.sqrt(0.05)) / math.pi, rel=1e-9)
    assert widths["zvd"] > 4 * widths["zv"]


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda: zv(0.0), "frequency_hz"),
        (lambda: zv(-1.0), "frequency_hz"),
        (lambda: zv(math.nan), "frequency_hz"),
        (lambda: zv(math.inf), "frequency_hz"),
        (lambda: zv(2e3), "frequency_hz"),
        (lambda: zv(True), "frequency_hz"),
        (lambda: zvd(1.0, -0.1), "zeta"),
        (lambda: zvd(1.0, 1.0), "zeta"),
        (lambda: zvd(1.0, math.nan), "zeta"),
        (lambda: make_shaper("zvdd", 1.0), "kind"),
        (lambda: Shaper("zv", 1.0, 0.0, (0.0, 0.4), (0.5, 0.5)), "times"),
        (lambda: Shaper("zv", 1.0, 0.0, (0.0, 0.5), (0.6, 0.4)), "amplitudes"),
        (lambda: Shaper("zvd", 1.0, 0.0, (0.0, 0.5), (0.5, 0.5)), "times"),
        (lambda: residual_vibration(zv(1.0), 0.0), "frequency_hz"),
        (lambda: residual_vibration(zv(1.0), 1.0, zeta=1.5), "zeta"),
        (lambda: robustness(zv(1.0), np.array([1.0, -1.0])), "ratios"),
        (lambda: robustness(zv(1.0), np.array([])), "ratios"),
        (lambda: insensitivity(zv(1.0), 0.7), "level"),
        (lambda: insensitivity(zvd(1.0, 0.95), 0.45), "level"),
        (lambda: shaped_sample(plan_move(0.0, 0.0, 0.1, 0.3, 2.0), zv(1.0), math.nan), "t"),
        (lambda: shaper_at(MODEL, 0.0, "zz"), "kind"),
        (lambda: dominant_mode(MODEL, 0.4), "p_s"),
        (lambda: dominant_mode(MODEL, math.nan), "p_s"),
        (lambda: dominant_mode(MODEL, 0.0, "upright"), "policy"),
        (lambda: dominant_mode(MODEL, 0.0, slider="belt"), "slider"),
        (lambda: shaper_schedule(MODEL, "zv", points=1), "points"),
        (lambda: shaper_schedule(MODEL, "zv2"), "kind"),
    ],
)
def test_bad_inputs_name_the_field(call, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        call()


def test_shaper_is_frozen_and_round_trips() -> None:
    s = zvd(1.4, 0.06)
    with pytest.raises(AttributeError):
        s.zeta = 0.1  # type: ignore[misc]
    assert Shaper(**s.as_dict() | {"times": tuple(s.times), "amplitudes": tuple(s.amplitudes)}) == s


def test_shaped_sample_is_a_smooth_convex_blend_of_the_move() -> None:
    traj = plan_move(0.5, -0.1, 0.2, 0.3, 2.0)
    for s in (zv(1.4, 0.06), zvd(1.4, 0.06)):
        assert shaped_sample(traj, s, 0.0) == (pytest.approx(-0.1), 0.0, 0.0)
        assert shaped_sample(traj, s, traj.t_end + s.duration) == (pytest.approx(0.2, abs=1e-15), 0.0, 0.0)
        h = 1e-5
        t = np.linspace(0.4, traj.t_end + s.duration + 0.1, 400)
        p, v, a = np.array([shaped_sample(traj, s, float(x)) for x in t]).T
        plus = np.array([shaped_sample(traj, s, float(x) + h) for x in t]).T
        minus = np.array([shaped_sample(traj, s, float(x) - h) for x in t]).T
        assert v == pytest.approx((plus[0] - minus[0]) / (2 * h), abs=1e-7)
        assert a == pytest.approx((plus[1] - minus[1]) / (2 * h), abs=1e-5)
        v_ref = np.array([traj.sample(float(x))[1] for x in t])
        assert np.max(np.abs(v)) < np.max(np.abs(v_ref))  # a convex blend of delayed copies is never faster
        assert np.all((p >= -0.1 - 1e-15) & (p <= 0.2 + 1e-15))


def test_shaped_sample_is_the_supervisors_shaped_move() -> None:
    traj = plan_move(0.3, 0.05, -0.2, 0.25, 2.0)
    s = zvd(1.43, 0.06)
    moving = Shaped(traj, s.times, s.amplitudes)  # what Supervisor(shaper=...) follows
    for t in np.linspace(0.0, moving.t_end + 0.2, 97):
        assert shaped_sample(traj, s, float(t)) == pytest.approx(moving.sample(float(t)), abs=1e-15)


def test_shaper_schedule_interpolates_the_dominant_mode_over_the_travel() -> None:
    sched = shaper_schedule(MODEL, "zv", slider="stepper")
    assert pickle.loads(pickle.dumps(sched)).at(0.1) == sched.at(0.1)
    for p in (-0.295, -0.13, 0.0, 0.21, 0.295):
        f, zeta = dominant_mode(MODEL, p, slider="stepper")
        got = sched.at(p)
        assert (
            got.kind == "zv"
            and got.frequency_hz == pytest.approx(f, rel=1e-4)
            and got.zeta == pytest.approx(zeta, rel=1e-3)
        )
        assert residual_vibration(got, f, zeta) < 1e-3  # the interpolation costs nothing measurable


@pytest.mark.parametrize("slider", ["force", "stepper"])
def test_shaped_job_dwells_with_much_less_p_mz(slider: str) -> None:
    # The job as umm serve runs it (Supervisor + SimPlant), open loop, 0.15 m and 0.35 m moves with 3 s dwells.
    schedule = build_schedule("open-loop", MODEL, "ours")
    moves = (Move(-0.15, 3.0), Move(0.2, 3.0))
    settings = SimSettings(slider=SliderDrive(mode=slider))
    residual = {}
    for kind in (None, "zv", "zvd"):
        shaper = None if kind is None else shaper_schedule(MODEL, kind, slider=slider)
        run = run_job(MODEL, MODEL, schedule, moves, settings, shaper=shaper)
        assert run.meta["job_status"] == "done"
        residual[kind] = [r["residual_p_mz_mm"] for r in run.meta["reports"]]
    for kind in ("zv", "zvd"):
        for shaped, plain in zip(residual[kind], residual[None], strict=True):
            assert shaped < plain / 10, residual


def _fd_kinematic(model: Model, p_s: float) -> np.ndarray:
    """Independent A of the stepper-driven model: central differences of rhs_kinematic at the plumb equilibrium."""
    eq = solve(model, p_s, "plumb")
    A = np.zeros((12, 12))
    for j in range(12):
        h = 1e-6
        xp, xm = eq.x_r.copy(), eq.x_r.copy()
        xp[j] += h
        xm[j] -= h
        A[:, j] = (model.rhs_kinematic(0, xp, eq.u_r, 0.0)[0] - model.rhs_kinematic(0, xm, eq.u_r, 0.0)[0]) / (2 * h)
    return A


@pytest.mark.parametrize("p_s", [-0.15, 0.25])
def test_dominant_mode_is_an_eigenvalue_of_the_linearisation(p_s: float) -> None:
    # force drive: a mode of eq 13's A, the one linearize.modes names p_mz first
    f, zeta = dominant_mode(MODEL, p_s)
    eq = solve(MODEL, p_s, "plumb")
    lin = linearize(MODEL, eq.x_r, eq.u_r)
    lam = np.linalg.eigvals(lin.A)
    target = -zeta * 2 * math.pi * f + 1j * 2 * math.pi * f * math.sqrt(1 - zeta**2)
    assert np.min(np.abs(lam - target)) < 1e-9 * abs(target)
    named = [m for m in modes(lin, MODEL) if m.states[0] == "p_mz" and m.damping_ratio < LIGHT_DAMPING]
    assert len(named) == 1 and named[0].frequency_hz == pytest.approx(f, rel=1e-12)
    # stepper drive: a non-zero eigenvalue of the finite-difference Jacobian of rhs_kinematic
    fs, zs = dominant_mode(MODEL, p_s, slider="stepper")
    lam_k = np.linalg.eigvals(_fd_kinematic(MODEL, p_s))
    target = -zs * 2 * math.pi * fs + 1j * 2 * math.pi * fs * math.sqrt(1 - zs**2)
    assert np.min(np.abs(lam_k - target)) < 1e-5 * abs(target)
    A, B, _ = slider_system(MODEL, p_s, slider="stepper")
    assert A.shape == (10, 10) and B.shape == (10, 3)
    nonzero = np.sort_complex(lam_k[np.abs(lam_k) > 1e-3])
    assert np.sort_complex(np.linalg.eigvals(A)) == pytest.approx(nonzero, rel=1e-5, abs=1e-5)


def test_the_slider_excites_p_mz_most_and_beta_not_at_all() -> None:
    for slider in ("force", "stepper"):
        found = slider_modes(MODEL, 0.0, slider=slider)
        assert [m.states[0] for m in found] == ["p_mz", "alpha_m", "beta_m"]
        assert found[0].excitation > 3 * found[1].excitation
        assert found[2].excitation < 1e-12  # x_s0 = 0: the slider's line passes through the beta axis
        # a fast slider step of d moves p_mz by about -m_s d / (total mass) (momentum in z): the mode carries most
        total = MODEL.params.m_m + sum(MODEL.params.m_p) + MODEL.params.m_s
        assert 0.5 < found[0].excitation / (MODEL.params.m_s / total) < 1.2


def test_excitation_is_the_residue_of_the_transfer_function() -> None:
    # force drive: residues of f_s -> p_mz from scipy's transfer function (an independent route to r_i)
    A, B, _ = slider_system(MODEL, -0.15)
    C = np.zeros((1, 12))
    C[0, 0] = 1.0
    num, den = signal.ss2tf(A, B, C, np.zeros((1, 1)))
    r, p, _ = signal.residue(num[0], den)
    mode = slider_modes(MODEL, -0.15)[0]
    i = int(np.argmin(np.abs(p - mode.eigenvalue)))
    assert abs(p[i] - mode.eigenvalue) < 1e-6
    assert mode.excitation == pytest.approx(2 * abs(r[i] * p[i]) * MODEL.params.m_s, rel=1e-5)


def _fft_peak_hz(y: np.ndarray, Ts: float) -> float:
    """Frequency of the spectral peak of y (Hann, 32x zero padding, parabolic interpolation), Hz."""
    n = len(y)
    Y = np.abs(np.fft.rfft((y - y.mean()) * np.hanning(n), 32 * n))
    k = int(np.argmax(Y[1:])) + 1
    a, b, c = np.log(Y[k - 1 : k + 2])
    return (k + 0.5 * (a - c) / (a - 2 * b + c)) / (32 * n * Ts)


@pytest.mark.parametrize(("p0", "p1"), [(0.0, -0.15), (0.1, 0.25)])
@pytest.mark.parametrize("slider", ["force", "stepper"])
def test_dominant_mode_matches_the_fft_of_an_open_loop_run(p0: float, p1: float, slider: str) -> None:
    ctrl = make_controller("open-loop", MODEL, p0)
    settings = SimSettings(duration=20.0, slider=SliderDrive(mode=slider))
    run = run_closed_loop(MODEL, MODEL, ctrl, ((0.0, p0), (0.5, p1)), (), settings)
    on = run.t > 3.0
    measured = _fft_peak_hz(run.x[on, 0], settings.Ts)
    mode = slider_modes(MODEL, p1, slider=slider)[0]
    assert measured == pytest.approx(mode.damped_frequency_hz, rel=0.005)
    other = slider_modes(MODEL, p1, slider="stepper" if slider == "force" else "force")[0]
    assert abs(measured / other.damped_frequency_hz - 1) > 0.02  # the drive matters: the other model is 3 % off


def _late_p_mz_rms(run, t0: float) -> float:
    on = run.t >= t0
    y = run.x[on, 0]
    return float(np.sqrt(np.mean((y - y.mean()) ** 2)))


def _step_moves(p0: float, p1: float, t_move: float, s: Shaper | None) -> tuple[tuple[float, float], ...]:
    """The step p0 -> p1 at t_move, shaped: a staircase of the cumulative impulse amplitudes."""
    if s is None:
        return ((0.0, p0), (t_move, p1))
    levels = np.cumsum(s.amplitudes)
    return ((0.0, p0), *((t_move + ti, p0 + (p1 - p0) * float(c)) for ti, c in zip(s.times, levels, strict=True)))


@pytest.mark.parametrize("slider", ["force", "stepper"])
def test_zv_shaped_step_leaves_much_less_residual_p_mz(slider: str) -> None:
    p0, p1 = 0.0, -0.15
    settings = SimSettings(duration=8.0, slider=SliderDrive(mode=slider))
    rms = {}
    for label, s in (
        ("none", None),
        ("zv", shaper_at(MODEL, p1, "zv", slider=slider)),
        ("zv-other-drive", shaper_at(MODEL, p1, "zv", slider="stepper" if slider == "force" else "force")),
        ("zvd", shaper_at(MODEL, p1, "zvd", slider=slider)),
    ):
        ctrl = make_controller("open-loop", MODEL, p0)
        run = run_closed_loop(MODEL, MODEL, ctrl, _step_moves(p0, p1, 0.5, s), (), settings)
        rms[label] = _late_p_mz_rms(run, 3.0)
        assert abs(run.x[-1, 10] - p1) < 1e-3
    assert rms["zv"] < rms["none"] / 10, rms
    assert rms["zvd"] < rms["none"] / 10, rms
    assert rms["zv"] < rms["zv-other-drive"] / 1.5, rms  # designed for this drive's mode: better


def test_zv_shaped_quintic_move_through_the_open_loop() -> None:
    # A rest-to-rest quintic through the slider PI, the reference re-targeted every sample (SimPlant loop).
    p0, p1 = 0.0, -0.15
    traj = plan_move(0.2, p0, p1, 0.3, 2.0)
    rms = {}
    for label, s in (("none", None), ("zv", shaper_at(MODEL, p1, "zv")), ("zvd", shaper_at(MODEL, p1, "zvd"))):
        ctrl = make_controller("open-loop", MODEL, p0)
        plant = SimPlant(MODEL, ctrl.law.x_r, SimSettings())
        x = []
        for k in range(700):
            t = k * 0.01
            ctrl.set_target(shaped_sample(traj, s, t)[0] if s else traj.sample(t)[0])
            plant.step(ctrl.step(plant.measure()))
            x.append(plant.x[0])
        y = np.array(x)[400:]  # from 4 s: the PI's own slow transient has died down
        rms[label] = float(np.sqrt(np.mean((y - y.mean()) ** 2)))
    assert rms["zv"] < rms["none"] / 5, rms
    assert rms["zvd"] < rms["none"] / 5, rms


@pytest.mark.parametrize("k_scale", [0.8, 1.2])
def test_frequency_error_in_the_loop_follows_the_robustness_curve(k_scale: float) -> None:
    # The shaper is designed on the nominal model; the plant's K_z is 20 % off (its p_mz mode ~10 % off).
    P = table1()
    plant = Model(P.replace(K_z=P.K_z * k_scale))
    f_true, zeta_true = dominant_mode(plant, -0.15)
    assert abs(f_true / dominant_mode(MODEL, -0.15)[0] - 1) > 0.08
    rms = {}
    for kind in (None, "zv", "zvd"):
        s = shaper_at(MODEL, -0.15, kind) if kind else None
        ctrl = make_controller("open-loop", MODEL, 0.0)
        run = run_closed_loop(plant, MODEL, ctrl, _step_moves(0.0, -0.15, 0.5, s), (), SimSettings(duration=8.0))
        rms[kind] = _late_p_mz_rms(run, 3.0)
    zv_s = shaper_at(MODEL, -0.15, "zv")
    # same-time ratio to the unshaped response: V exp(zeta omega t_N) (see residual_vibration)
    predicted = residual_vibration(zv_s, f_true, zeta_true) * math.exp(zeta_true * 2 * math.pi * f_true * zv_s.duration)
    assert rms["zv"] / rms[None] == pytest.approx(predicted, rel=0.3), (rms, predicted)
    assert rms["zvd"] < rms["zv"] / 2, rms  # ZVD is the robust one
