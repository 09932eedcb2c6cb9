"""Request and response models of the REST API (pydantic): units in the descriptions, NaN and inf refused."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from umm_engine.params import table1
from umm_engine.presets import CONTROLLER_NAMES, PRESET_NAMES

#: The slider travel of the rig's parameters (Table 1), m; the service checks moves against its plant again.
TRAVEL = table1().travel

_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
ControllerName = Literal[CONTROLLER_NAMES]  # type: ignore[valid-type]
PresetName = Literal[PRESET_NAMES]  # type: ignore[valid-type]
PolicyName = Literal["paper", "least-tilt", "plumb"]


class MoveIn(BaseModel):
    """One pick-and-place move."""

    model_config = _STRICT
    target_ps: float = Field(description=f"slider target, m (within the travel +-{TRAVEL} m)", ge=-TRAVEL, le=TRAVEL)
    dwell_s: float = Field(0.0, description="wait after arrival, s", ge=0.0, le=3600.0)
    max_speed: float = Field(0.3, description="reference speed limit, m/s", gt=0.0, le=0.3)


class JobIn(BaseModel):
    """A pick-and-place job: moves run in order, each settling before its dwell."""

    model_config = _STRICT
    moves: list[MoveIn] = Field(min_length=1, max_length=100)
    name: str | None = Field(None, max_length=200, description="free-text label")


class ControllerIn(BaseModel):
    model_config = _STRICT
    name: ControllerName = Field(description="controller")
    preset: PresetName = Field("ours", description="gain preset")
    policy: PolicyName | None = Field(None, description="equilibrium policy (default: the preset's)")


Vector = list[float]


class TuningIn(BaseModel):
    """Any subset of the tunable fields; the others keep their values."""

    model_config = _STRICT
    Q: Vector | None = Field(None, description="state-weight diagonal (12; 10 for mpc-pi), >= 0")
    R: Vector | None = Field(None, description="input-weight diagonal (3; 2 for mpc-pi), > 0")
    P: Vector | None = Field(None, description="terminal-weight diagonal (as Q), >= 0")
    Np: int | None = Field(None, description="prediction horizon, steps of Delta_T", ge=1, le=50)
    Nc: int | None = Field(None, description="control horizon, steps (<= Np)", ge=1, le=50)
    K_fbi: Vector | None = Field(None, description="integral-compensator gains (3), >= 0")
    K_pi: Vector | None = Field(None, description="slider PI [K_i N/(m s), K_p N/m], >= 0")
    u_max: Vector | None = Field(None, description="input bounds [N m, N m, N], > 0")
    Qz: Vector | None = Field(None, description="lqr-i integrator-weight diagonal (3), >= 0")


class DisturbanceIn(BaseModel):
    """A rectangular pendulum torque pulse, from the next sample (simulator only)."""

    model_config = _STRICT
    pendulum: Literal[1, 2] = Field(description="which pendulum")
    torque: float = Field(description="N m", ge=-3.0, le=3.0)
    duration_s: float = Field(0.1, description="s", gt=0.0, le=5.0)


class LeaseIn(BaseModel):
    model_config = _STRICT
    holder: str = Field(description="who holds it (shown to everyone)", min_length=1, max_length=100)
    ttl_s: float = Field(60.0, description="lifetime, s; renew before it ends", ge=1.0, le=3600.0)


class RenewIn(BaseModel):
    model_config = _STRICT
    ttl_s: float = Field(60.0, description="new lifetime from now, s", ge=1.0, le=3600.0)
