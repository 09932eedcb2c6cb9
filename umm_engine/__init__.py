"""UMM Operator's engine: the exact model of Qi, Khajepour & Melek (2019), its controllers, the closed-loop
simulator and the model lab — pure computation (no HTTP, threads or global state).

The public API, python-control style, one import away::

    import umm_engine as umm

    model = umm.Model(umm.table1())
    eq = umm.solve_equilibrium(model, 0.1, umm.Policy.LEAST_TILT)
    ctrl = umm.make_controller("mpc-i", model, 0.1)
    run = umm.run_closed_loop(model, model, ctrl, [(0.0, 0.1), (1.0, 0.2)])

Names load on first use (PEP 562), so ``import umm_engine.model.params`` stays cheap. The layers below are
packages of their own (`model`, `model.effects`, `control`, `sim`, `lab`, `live`; docs/ARCHITECTURE.md).
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> (module, attribute)
_API: dict[str, tuple[str, str]] = {
    # physics (umm_engine.model)
    "Params": ("umm_engine.model.params", "Params"),
    "ParameterError": ("umm_engine.model.params", "ParameterError"),
    "table1": ("umm_engine.model.params", "table1"),
    "load_params": ("umm_engine.model.params", "load_params"),
    "Model": ("umm_engine.model.dynamics", "Model"),
    "STATE_NAMES": ("umm_engine.model.dynamics", "STATE_NAMES"),
    "INPUT_NAMES": ("umm_engine.model.dynamics", "INPUT_NAMES"),
    "OUTPUT_NAMES": ("umm_engine.model.dynamics", "OUTPUT_NAMES"),
    "Policy": ("umm_engine.model.equilibrium", "Policy"),
    "Equilibrium": ("umm_engine.model.equilibrium", "Equilibrium"),
    "EquilibriumError": ("umm_engine.model.equilibrium", "EquilibriumError"),
    "solve_equilibrium": ("umm_engine.model.equilibrium", "solve"),
    "LinearModel": ("umm_engine.model.linearize", "LinearModel"),
    "linearize": ("umm_engine.model.linearize", "linearize"),
    "stiffness_at": ("umm_engine.model.stiffness", "stiffness_at"),
    # control (umm_engine.control)
    "AffineLaw": ("umm_engine.control.law", "AffineLaw"),
    "LinearController": ("umm_engine.control.law", "LinearController"),
    "make_controller": ("umm_engine.control.design", "make_controller"),
    "analyze_controller": ("umm_engine.control.design", "analyze_controller"),
    "CONTROLLER_NAMES": ("umm_engine.control.presets", "CONTROLLER_NAMES"),
    "PRESET_NAMES": ("umm_engine.control.presets", "PRESET_NAMES"),
    "get_preset": ("umm_engine.control.presets", "get_preset"),
    "GainSchedule": ("umm_engine.control.schedule", "GainSchedule"),
    "build_schedule": ("umm_engine.control.schedule", "build_schedule"),
    "operating_points": ("umm_engine.control.schedule", "operating_points"),
    "plan_move": ("umm_engine.control.trajectory", "plan_move"),
    # simulation (umm_engine.sim)
    "Scenario": ("umm_engine.sim.scenarios", "Scenario"),
    "scenario": ("umm_engine.sim.scenarios", "build"),
    "scenario_names": ("umm_engine.sim.scenarios", "names"),
    "SimSettings": ("umm_engine.sim.settings", "SimSettings"),
    "SliderDrive": ("umm_engine.sim.settings", "SliderDrive"),
    "Pulse": ("umm_engine.sim.settings", "Pulse"),
    "run_closed_loop": ("umm_engine.sim.simulate", "run_closed_loop"),
    "SimulationDiverged": ("umm_engine.sim.settings", "SimulationDiverged"),
    "Run": ("umm_engine.sim.run", "Run"),
    "compute_metrics": ("umm_engine.sim.metrics", "compute_metrics"),
    # the model lab (umm_engine.lab)
    "Measurement": ("umm_engine.lab.measurement", "Measurement"),
    "load_measurement": ("umm_engine.lab.measurement", "load_measurement"),
    "CATALOG": ("umm_engine.lab.catalog", "CATALOG"),
    "ActiveEffect": ("umm_engine.lab.catalog", "ActiveEffect"),
    "LabModel": ("umm_engine.lab.catalog", "LabModel"),
    "custom_effect": ("umm_engine.lab.catalog", "custom_effect"),
    "replay": ("umm_engine.lab.replay", "replay"),
    "compare_signals": ("umm_engine.lab.compare", "compare_signals"),
    "fit_effects": ("umm_engine.lab.fitting", "fit_effects"),
    "diagnose": ("umm_engine.lab.diagnose", "diagnose"),
    "Term": ("umm_engine.lab.terms", "Term"),
    "parse_term": ("umm_engine.lab.terms", "parse_term"),
    "terms_effect": ("umm_engine.lab.terms", "terms_effect"),
    "effect_terms": ("umm_engine.lab.terms", "effect_terms"),
    "discover": ("umm_engine.lab.discover", "discover"),
    "DiscoverSettings": ("umm_engine.lab.discover", "DiscoverSettings"),
    "Ledger": ("umm_engine.lab.ledger", "Ledger"),
    "Excitation": ("umm_engine.lab.excitation", "Excitation"),
    "synthesize": ("umm_engine.lab.synth", "synthesize"),
    # live (umm_engine.live)
    "Supervisor": ("umm_engine.live.supervisor", "Supervisor"),
    "Move": ("umm_engine.live.jobs", "Move"),
    "KalmanEstimator": ("umm_engine.live.kalman", "KalmanEstimator"),
}

__all__ = sorted(_API)


def __getattr__(name: str) -> Any:
    try:
        module, attr = _API[name]
    except KeyError:
        raise AttributeError(f"module 'umm_engine' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value  # the next access is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
