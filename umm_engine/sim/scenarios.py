"""The paper's simulation scenarios (Sec. 4.1, 4.3) and a pick-and-place sequence, as data."""

from __future__ import annotations

from dataclasses import dataclass, field

from umm_engine.model.dynamics import Model
from umm_engine.model.effects.plant import PlantEffects
from umm_engine.model.params import Params, table1
from umm_engine.sim.settings import Pulse


@dataclass(frozen=True)
class Scenario:
    """What happens in a run: the true plant, what the controller believes, the moves and the disturbances."""

    name: str
    description: str
    plant: Params  #: the plant's true parameters
    nominal: Params  #: the parameters the controller is designed with
    moves: tuple[tuple[float, float], ...]  #: (time s, slider target m); the first is at t = 0
    pulses: tuple[Pulse, ...] = ()
    duration: float = 10.0  #: s
    couplings: tuple[tuple[float, ...], ...] = field(default=())  #: extra 3x3 stiffness on (p_mz, alpha, beta)
    #: a pick-and-place job instead of step references: (p_s_target m, dwell_s, max_speed m/s) per move, run as
    #: `umm serve` runs jobs (`live.offline.run_job`); pulse times then count from the job's start
    job: tuple[tuple[float, float, float], ...] = ()

    @property
    def targets(self) -> tuple[float, ...]:
        return tuple(p for _, p in self.moves)

    def plant_model(self) -> Model:
        """The true plant: its parameters plus the off-centre cable couplings as an extra constant stiffness."""
        return Model(self.plant, PlantEffects(stiffness=self.couplings))

    def nominal_model(self) -> Model:
        """The model the controller is designed with."""
        return Model(self.nominal)


#: Input pulse disturbances of Sec. 4.1: one on each pendulum, after the slider has arrived.
PAPER_PULSES = (Pulse(4.0, 0.05, 0.5, 1), Pulse(6.0, 0.05, -0.5, 2))
PAPER_MOVE = ((0.0, 0.0), (0.5, -0.15))
LOAD2_KG = 0.7
POS1 = (-0.1, 0.05)
POS2 = (-0.1, -0.05)


def at_position(base: Params, position: tuple[float, float]) -> tuple[Params, tuple[tuple[float, ...], ...]]:
    """`base` (centre stiffness) at in-plane position (p_mx, p_my) m: its K_z, K_a, K_b from the cable geometry and
    the couplings as an extra constant 3x3 stiffness on (p_mz, alpha_m, beta_m) (Sec. 4.3, Appendix B)."""
    from umm_engine.model.stiffness import params_at, stiffness_at

    plant = params_at(base, *position)
    return plant, tuple(tuple(row) for row in stiffness_at(base, *position).coupling)


def _robustness(
    name: str, description: str, load: float | None, position: tuple[float, float] | None, base: Params
) -> Scenario:
    plant = base if load is None else base.with_load(load)
    couplings: tuple[tuple[float, ...], ...] = ()
    if position is not None:
        plant, couplings = at_position(plant, position)
    return Scenario(name, description, plant, base, PAPER_MOVE, PAPER_PULSES, 10.0, couplings)


def build(name: str, base: Params | None = None) -> Scenario:
    """The scenario called `name` (see `names()`), built on `base` parameters (default Table 1)."""
    base = base or table1()
    table = {
        "paper-4.1": lambda: Scenario(
            "paper-4.1",
            "Sec. 4.1: slider step 0 -> -0.15 m at 0.5 s, pendulum pulses at 4 s and 6 s",
            base,
            base,
            PAPER_MOVE,
            PAPER_PULSES,
            10.0,
        ),
        "paper-4.3-load2": lambda: _robustness(
            "paper-4.3-load2",
            f"Sec. 4.3: load {LOAD2_KG} kg on the slider, unknown to the controller",
            LOAD2_KG,
            None,
            base,
        ),
        "paper-4.3-pos1": lambda: _robustness(
            "paper-4.3-pos1",
            f"Sec. 4.3: platform at (p_mx, p_my) = {POS1} m, stiffness from the cable geometry",
            None,
            POS1,
            base,
        ),
        "paper-4.3-pos2": lambda: _robustness(
            "paper-4.3-pos2",
            f"Sec. 4.3: platform at (p_mx, p_my) = {POS2} m, stiffness from the cable geometry",
            None,
            POS2,
            base,
        ),
        "paper-4.3-load2-pos1": lambda: _robustness(
            "paper-4.3-load2-pos1", f"Sec. 4.3: load {LOAD2_KG} kg and position {POS1} m", LOAD2_KG, POS1, base
        ),
        "paper-4.3-load2-pos2": lambda: _robustness(
            "paper-4.3-load2-pos2", f"Sec. 4.3: load {LOAD2_KG} kg and position {POS2} m", LOAD2_KG, POS2, base
        ),
        "pick-place": lambda: Scenario(
            "pick-place",
            "pick-and-place job as umm serve runs it: 0 -> -0.15 -> 0 -> +0.12 -> 0 -> -0.08 m at 0.3 m/s, "
            "1.5 s dwell each, pendulum pulses at 2 s and 8 s",
            base,
            base,
            ((0.0, 0.0),),
            (Pulse(2.0, 0.05, 0.3, 1), Pulse(8.0, 0.05, -0.3, 2)),
            60.0,
            job=tuple((p, 1.5, 0.3) for p in (-0.15, 0.0, 0.12, 0.0, -0.08)),
        ),
    }
    if name not in table:
        raise ValueError(f"scenario = {name!r}: allowed {sorted(table)}")
    return table[name]()


def names() -> list[str]:
    """Scenario names, in the order they are listed."""
    return [
        "paper-4.1",
        "paper-4.3-load2",
        "paper-4.3-pos1",
        "paper-4.3-pos2",
        "paper-4.3-load2-pos1",
        "paper-4.3-load2-pos2",
        "pick-place",
    ]
