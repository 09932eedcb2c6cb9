"""Request and response models of the REST API (pydantic): units in the descriptions, NaN and inf refused."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from umm_engine.control.presets import CONTROLLER_NAMES, PRESET_NAMES
from umm_engine.live.supervisor import MAX_DWELL_S, MAX_SPEED, MIN_SPEED
from umm_engine.model.params import table1

#: The slider travel of the rig's parameters (Table 1), m; the service checks moves against its plant again.
TRAVEL = table1().travel

#: strict: a number is a JSON number ("0.1" and true are refused, not coerced); unknown fields refused
_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


def _no_surrogates(v: str) -> str:
    """A lone UTF-16 surrogate (JSON "\\ud800") is not text: it cannot be stored or echoed as UTF-8."""
    for i, c in enumerate(v):
        if "\ud800" <= c <= "\udfff":
            raise ValueError(f"a lone UTF-16 surrogate (U+{ord(c):04X}) at character {i}: not valid text")
    return v


#: Text as the API takes it: any Unicode string without lone surrogates.
Text = Annotated[str, AfterValidator(_no_surrogates)]
ControllerName = Literal[CONTROLLER_NAMES]  # type: ignore[valid-type]
PresetName = Literal[PRESET_NAMES]  # type: ignore[valid-type]
PolicyName = Literal["paper", "least-tilt", "plumb"]


class MoveIn(BaseModel):
    """One pick-and-place move."""

    model_config = _STRICT
    target_ps: float = Field(description=f"slider target, m (within the travel +-{TRAVEL} m)", ge=-TRAVEL, le=TRAVEL)
    dwell_s: float = Field(0.0, description="wait after arrival, s", ge=0.0, le=MAX_DWELL_S)
    max_speed: float = Field(MAX_SPEED, description="reference speed limit, m/s", ge=MIN_SPEED, le=MAX_SPEED)


class JobIn(BaseModel):
    """A pick-and-place job: moves run in order, each settling before its dwell."""

    model_config = _STRICT
    moves: list[MoveIn] = Field(min_length=1, max_length=100)
    name: Text | None = Field(None, max_length=200, description="free-text label")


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
    pendulum: int = Field(description="which pendulum (1 or 2)", ge=1, le=2)
    torque: float = Field(description="N m", ge=-3.0, le=3.0)
    duration_s: float = Field(0.1, description="s", gt=0.0, le=5.0)


class LeaseIn(BaseModel):
    model_config = _STRICT
    holder: Text = Field(description="who holds it (shown to everyone)", min_length=1, max_length=100)
    ttl_s: float = Field(60.0, description="lifetime, s; renew before it ends", ge=1.0, le=3600.0)


class RenewIn(BaseModel):
    model_config = _STRICT
    ttl_s: float = Field(60.0, description="new lifetime from now, s", ge=1.0, le=3600.0)


class ErrorDetail(BaseModel):
    """Every refusal's body: the field at fault and what was wrong and what is allowed."""

    field: str | None = Field(description="the request field, query parameter or header at fault")
    message: str = Field(description="what was wrong and what is allowed")
    errors: list[dict[str, Any]] | None = Field(None, description="every validation error (422 from the schema)")


class ErrorOut(BaseModel):
    detail: ErrorDetail


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses` entries: each code answers an `ErrorOut` (FastAPI's own 422 schema is replaced)."""
    return {c: {"model": ErrorOut} for c in codes}
