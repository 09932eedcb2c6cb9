"""Model-lab figures are written as valid PNGs (umm_cli/lab_plots.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from umm_cli.lab_plots import plot_compare, plot_diagnosis, plot_ledger
from umm_engine.lab.compare import compare_signals
from umm_engine.lab.ledger import Ledger

PNG = b"\x89PNG\r\n\x1a\n"
T = np.arange(2000) / 100.0


def _is_png(path: Path, min_bytes: int = 10_000) -> bool:
    data = path.read_bytes()
    return data[:8] == PNG and len(data) >= min_bytes and data[12:16] == b"IHDR"


def _signals() -> tuple[dict, dict, dict]:
    rng = np.random.default_rng(0)
    measured = {"p_mz": 2e-3 * np.sin(2 * np.pi * 1.3 * T), "theta_p1": 0.05 * np.sin(2 * np.pi * 0.9 * T)}
    predicted = {
        "p_mz": measured["p_mz"] * 0.95 + rng.normal(0, 2e-5, T.size),
        "theta_p1": measured["theta_p1"] + 1e-3 * np.sin(2 * np.pi * 2.1 * T),
    }
    tau = np.where((T > 3) & (T < 3.05), 0.05, 0.0)
    inputs = {"tau_p1": tau, "tau_p2": np.zeros(T.size), "p_s": 0.1 * np.clip(T - 10, 0, 1)}
    return measured, predicted, inputs


def test_plot_compare_writes_a_png(tmp_path: Path) -> None:
    measured, predicted, inputs = _signals()
    rep = compare_signals(T, measured, predicted, inputs, modes_hz=[0.9, 1.3, 2.0, 6.0])
    out = plot_compare(T, measured, predicted, rep, tmp_path / "deep" / "compare.png", title="synthetic")
    assert out == tmp_path / "deep" / "compare.png"
    assert _is_png(out, 40_000)
    with pytest.raises(ValueError, match="no channel"):
        plot_compare(T, {"beta_m": measured["p_mz"]}, predicted, rep, tmp_path / "x.png")


def test_plot_ledger_writes_a_png_from_history_entries_and_dicts(tmp_path: Path) -> None:
    data = tmp_path / "d.csv"
    data.write_text("t\n0\n")
    led = Ledger(tmp_path / "l.sqlite")

    def m(a: float, b: float) -> dict:
        return {"channels": {"theta_p1": {"nrmse": a}, "p_mz": {"nrmse": b}}}

    led.evaluate("base", data, m(0.6, 0.2))
    v1 = led.add_version(
        "base",
        ["pendulum_coulomb_friction"],
        params={"pendulum_coulomb_friction": {"torque": 0.01}},
        evaluations={data: m(0.05, 0.15)},
    )
    led.add_version(v1.id, ["pendulum_coulomb_friction", "cubic_stiffness_z"], evaluations={data: m(0.02, 0.02)})
    hist = led.history(data)
    assert _is_png(plot_ledger(hist, tmp_path / "ledger.png", noise_floor=0.015))
    assert _is_png(plot_ledger([h.as_dict() for h in hist], tmp_path / "ledger2.png"))
    assert _is_png(plot_ledger([], tmp_path / "empty.png"), 3_000)


def test_plot_diagnosis_writes_a_png(tmp_path: Path) -> None:
    cands = [
        {"effect": "cubic_stiffness_z", "nrmse": 0.2, "improvement_percent": 5.0, "significant": False},
        {"effect": "pendulum_coulomb_friction", "nrmse": 0.02, "improvement_percent": 93.1, "significant": True},
        {"effect": "input_delay", "nrmse": 0.3, "improvement_percent": -2.0, "significant": False},
    ]
    assert _is_png(plot_diagnosis(cands, tmp_path / "diag.png", baseline_nrmse=0.29))
    assert _is_png(plot_diagnosis([], tmp_path / "none.png"), 3_000)
