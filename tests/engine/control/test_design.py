"""Controller factory, presets, the readings study's claims and a closed-loop sanity check."""

from __future__ import annotations

import json
import math

import control
import numpy as np
import pytest

from umm_engine.control.design import analyze_controller, design, make_controller, travel_grid
from umm_engine.control.law import UnstableGainError
from umm_engine.control.lqr import augmented
from umm_engine.control.presets import CONTROLLER_NAMES, PAPER_READING, Reading, available, get_preset
from umm_engine.control.readings import format_readings_table, readings_table
from umm_engine.model.dynamics import Model
from umm_engine.model.linearize import linearize
from umm_engine.model.params import table1


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(table1())


# The spectral radii docs/CONTROLLERS.md quotes for the chosen readings (p_s_ref = -0.15 m, policy "paper";
# open loop at "plumb", ours at "least-tilt"), as printed by `python -m umm_engine.control.readings`.
DOCUMENTED = {
    ("open-loop", "paper-sim"): 0.99591,
    ("mpc-i", "paper-sim"): 0.99977,
    ("mpc-i", "paper-exp"): 0.99974,
    ("mpc-pi", "paper-sim"): 0.99160,
    ("mpc-pi", "paper-exp"): 0.99549,
    ("open-loop", "ours"): 0.99591,
    ("mpc-i", "ours"): 0.99711,
    ("mpc-pi", "ours"): 0.99412,
    ("lqr-i", "ours"): 0.99616,
}


@pytest.mark.parametrize(("name", "preset"), sorted(DOCUMENTED))
def test_documented_spectral_radii(model, name, preset):
    d = design(name, model, -0.15, preset=preset)
    assert d.spectral_radius == pytest.approx(DOCUMENTED[(name, preset)], abs=2e-5)
    assert d.stable


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_ours_stable_across_the_whole_travel(model, name):
    pre = get_preset(name, "ours")
    rho = [design(name, model, float(p), preset=pre).spectral_radius for p in travel_grid(model, 25)]
    assert max(rho) < 1.0, rho
    # And at the other physically consistent policy too (the open loop only has 'plumb').
    if name != "open-loop":
        rho_plumb = [
            design(name, model, float(p), preset=pre, policy="plumb").spectral_radius for p in travel_grid(model, 9)
        ]
        assert max(rho_plumb) < 1.0


@pytest.mark.parametrize(
    ("name", "preset"),
    [("mpc-i", "paper-sim"), ("mpc-i", "paper-exp"), ("mpc-pi", "paper-sim"), ("mpc-pi", "paper-exp")],
)
def test_chosen_paper_reading_stable_across_the_travel(model, name, preset):
    rho = [design(name, model, float(p), preset=preset).spectral_radius for p in travel_grid(model, 9)]
    assert max(rho) < 1.0


@pytest.mark.parametrize(
    ("name", "preset", "reading"),
    [
        # Table 3 as printed (P = Q), K_fbi on the integrator per eq 14's per-sample sum.
        ("mpc-i", "paper-exp", Reading(fbi_on="z", integrator="sum", terminal="Q")),
        # Table 2 MPC-I with P = Q, integrated: still unstable on the exact model.
        ("mpc-i", "paper-sim", Reading(fbi_on="z", integrator="time", terminal="Q")),
        # The slider PI summed per sample (K_i = 30 N/m per sample): the open loop itself goes unstable.
        ("open-loop", "paper-sim", Reading(pi_integral="sum")),
    ],
)
def test_unstable_readings_are_refused_unless_forced(model, name, preset, reading):
    with pytest.raises(UnstableGainError, match="spectral radius 1\\.0"):
        make_controller(
            name, model, -0.15, preset=preset, reading=reading, policy=None if name == "open-loop" else "paper"
        )
    c = make_controller(name, model, -0.15, preset=preset, reading=reading, force=True)
    assert not c.stable and c.spectral_radius > 1.0


def test_bad_names_raise_value_errors_naming_the_field(model):
    with pytest.raises(ValueError, match=r"controller = 'mpc'.*open-loop.*mpc-i.*mpc-pi.*lqr-i"):
        make_controller("mpc", model, 0.0)
    with pytest.raises(ValueError, match=r"preset = 'paper'.*allowed \['paper-sim', 'paper-exp', 'ours'\]"):
        make_controller("mpc-i", model, 0.0, preset="paper")
    with pytest.raises(ValueError, match=r"preset = 'paper-sim' for controller 'lqr-i'.*\['ours'\]"):
        make_controller("lqr-i", model, 0.0, preset="paper-sim")
    with pytest.raises(ValueError, match=r"policy = 'tilted'.*least-tilt"):
        make_controller("mpc-i", model, 0.0, policy="tilted")
    with pytest.raises(ValueError, match=r"policy = 'least-tilt'.*plumb"):
        make_controller("open-loop", model, 0.0, policy="least-tilt")
    with pytest.raises(ValueError, match="p_s_ref"):
        make_controller("mpc-i", model, 0.5)
    with pytest.raises(ValueError, match=r"reading terminal = 'P=Q'"):
        Reading(terminal="P=Q")
    c = make_controller("mpc-i", model, 0.0)
    with pytest.raises(ValueError, match="p_s_ref"):
        c.set_target(float("nan"))
    assert available() == {
        "open-loop": ["paper-sim", "paper-exp", "ours"],
        "mpc-i": ["paper-sim", "paper-exp", "ours"],
        "mpc-pi": ["paper-sim", "paper-exp", "ours"],
        "lqr-i": ["ours"],
        "mpc-c": ["paper-sim", "ours"],
    }


def test_set_target_redesigns_and_keeps_the_integrators(model):
    c = make_controller("mpc-pi", model, 0.0)
    x = c.law.x_r.copy()
    x[6] += 0.05  # pendulum 1 off its reference
    x[10] -= 0.01
    for _ in range(5):
        c.step(x)
    z = c.z.copy()
    assert np.all(z[[0, 2]] != 0)
    law0 = c.law
    c.set_target(-0.15)
    assert c.p_s_ref == -0.15 and c.law is not law0
    assert c.law.r[2] == pytest.approx(-0.15)
    assert not np.allclose(c.law.Kx, law0.Kx)
    np.testing.assert_array_equal(c.z, z)
    assert c.equilibrium.p_s_ref == -0.15
    c.set_target(0.0)
    assert c.law is law0  # cached design
    c.reset()
    np.testing.assert_array_equal(c.z, 0.0)


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_step_respects_saturation(model, name):
    c = make_controller(name, model, -0.15)
    x = c.law.x_r.copy()
    x[[0, 2, 4, 6, 8]] += [0.02, 0.1, -0.1, 1.0, -1.0]  # far from the operating point
    x[10] = 0.2
    for _ in range(50):
        u = c.step(x)
        assert np.all(u >= c.law.u_min - 1e-12) and np.all(u <= c.law.u_max + 1e-12)
    assert np.any(np.abs(c.last_raw) > c.law.u_max)  # the raw command did exceed the bounds
    if name == "open-loop":
        np.testing.assert_array_equal(u[:2], 0.0)  # passive pendulums
        assert u[2] == pytest.approx(-10.0)  # p_s = 0.2 m is far beyond p_s_ref = -0.15 m
    else:
        np.testing.assert_allclose(c.law.u_max, [3.0, 3.0, 10.0])


def test_lqr_closed_loop_is_the_augmented_system_of_eq14(model):
    """AffineLaw's closed loop equals dlqr's on the augmented model (eq 14): same eigenvalues."""
    pre = get_preset("lqr-i", "ours")
    d = design("lqr-i", model, -0.1, preset=pre)
    lin = linearize(model, d.equilibrium.x_r, d.equilibrium.u_r).discretize(pre.Ts)
    A, B = augmented(lin)
    Qa = np.diag(pre.Q + pre.Qz)
    _, _, E = control.dlqr(A, B, Qa, np.diag(pre.R))
    lam = np.linalg.eigvals(d.law.closed_loop(lin.A, lin.B))
    np.testing.assert_allclose(np.sort_complex(lam), np.sort_complex(np.asarray(E)), atol=1e-8)
    assert d.spectral_radius == pytest.approx(float(np.max(np.abs(E))))


def test_analyze_controller_report(model):
    a = analyze_controller("mpc-i", model, -0.15, preset="paper-sim", travel_points=3)
    json.dumps(a)
    assert a["stable"] is True and a["spectral_radius"] < 1.0
    assert a["policy"] == "paper" and a["reading"] == PAPER_READING.label()
    assert a["mpc"]["terminal"] == "lyapunov-T" and a["mpc"]["terminal_psd"] is False
    assert len(a["travel"]) == 3 and a["travel_max_spectral_radius"] < 1.0
    assert math.degrees(a["equilibrium"]["theta_r"]) == pytest.approx(-30.45, abs=0.01)
    b = analyze_controller("mpc-i", model, -0.15, preset="paper-sim", reading=Reading(terminal="Q"))
    assert b["stable"] is False and b["spectral_radius"] > 1.0


def test_readings_table_runs_and_marks_the_chosen_readings(model):
    rows = readings_table(model, points=3)
    text = format_readings_table(rows)
    assert text.count("**yes**") == 12  # 7 paper presets (2 open-loop, 2 mpc-i, 2 mpc-pi, 1 mpc-c) + 5 ours
    for r in rows:
        if r["chosen"]:
            assert r["stable_here"] and r["stable_travel"], r


def _simulate(model, ctrl, T, p_target, pulse=(3.0, 0.1, 0.5), dt=1e-3):
    """Fixed-step RK4 at dt with the controller sampled every Ts (test helper; the real simulator is simulate.py).

    The slider target steps from the controller's p_s_ref to p_target at t = 0; a torque pulse
    (start s, width s, amplitude N m) hits pendulum 1.
    """
    Ts = ctrl.law.Ts
    n_sub = round(Ts / dt)
    x = np.zeros(12)
    ctrl.set_target(p_target)
    X = np.empty((round(T / Ts), 12))
    t0, w, a = pulse
    for k in range(X.shape[0]):
        t = k * Ts
        u = ctrl.step(x)
        X[k] = x

        def f(tt, xx, u=u):
            q = np.zeros(6)
            q[3] = a if t0 <= tt < t0 + w else 0.0
            return model.rhs(tt, xx, u, q)

        for s in range(n_sub):
            ts = t + s * dt
            k1 = f(ts, x)
            k2 = f(ts + dt / 2, x + dt / 2 * k1)
            k3 = f(ts + dt / 2, x + dt / 2 * k2)
            k4 = f(ts + dt, x + dt * k3)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return np.arange(X.shape[0]) * Ts, X


def test_ours_damp_the_platform_faster_than_open_loop(model):
    """Sec. 4.1's qualitative result with our presets: slider step 0 -> -0.15 m, pulse on pendulum 1 at 3 s."""
    out = {}
    for name in ("open-loop", "mpc-i", "mpc-pi"):
        c = make_controller(name, model, 0.0)
        t, X = _simulate(model, c, 6.0, -0.15)
        dev = X - c.law.x_r
        after = t >= 3.5  # after the pulse
        out[name] = {
            "platform": [float(np.sqrt(np.mean(dev[after, i] ** 2))) for i in (0, 2, 4)],
            "p_s_end": float(dev[-1, 10]),
        }
    for name in ("mpc-i", "mpc-pi"):
        for i, rms in enumerate(out[name]["platform"]):
            assert rms < 0.5 * out["open-loop"]["platform"][i], (name, i, out)
        assert abs(out[name]["p_s_end"]) < 1e-3
    assert abs(out["open-loop"]["p_s_end"]) < 1e-3
