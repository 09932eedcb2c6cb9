"""Request and response models of the model lab's REST API (server/routes/lab.py): datasets, tasks, the ledger."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from server.schemas import Text
from umm_engine.lab.catalog import CATALOG

#: A catalog effect's name (GET /effects describes them); unknown names get a 422 listing the allowed ones.
EffectName = Literal[tuple(CATALOG)]  # type: ignore[valid-type]
_VERSION = Field(
    "base",
    min_length=1,
    max_length=64,
    description="model version to start from: 'base' (Table 1) or a ledger id such as 'v2'",
)


class GapOut(BaseModel):
    first_sample: int = Field(description="first bridged sample (0-based index)")
    length: int = Field(description="samples bridged by linear interpolation (at most 5)")
    column: str


class DatasetOut(BaseModel):
    """A stored measurement, as checked by the engine's reader."""

    id: str
    name: str = Field(description="label given at upload (default '<id>.csv')")
    created_at: str = Field(description="ISO 8601, UTC")
    sha256: str = Field(description="SHA-256 of the CSV bytes; the ledger keys evaluations by it")
    size_bytes: int
    n_samples: int
    duration_s: float = Field(description="last minus first time stamp, s")
    Ts: float = Field(description="sampling period (median step), s")
    t_start: float = Field(description="first time stamp, s")
    slider_mode: Literal["kinematic", "force"] = Field(description="kinematic: p_s imposed; force: f_s the input")
    load_mass_kg: float | None = Field(description="stated load on the slider, kg (null: the model's own)")
    p_mx: float | None = Field(description="in-plane platform position X, m")
    p_my: float | None = Field(description="in-plane platform position Y, m")
    notes: str
    channels: list[str] = Field(description="every column of the file")
    output_channels: list[str] = Field(description="channels the model predicts")
    input_channels: list[str] = Field(description="channels that drive the model")
    gaps: list[GapOut] = Field(description="short runs of missing values, bridged")
    robot: str | None = Field(None, description="made from a recorded run: the robot that ran it (null: uploaded)")
    run_id: str | None = Field(None, description="made from a recorded run: its id on that robot")
    controller: dict[str, Any] | None = Field(None, description="made from a recorded run: the controller it ran")
    run_status: str | None = Field(None, description="made from a recorded run: how it ended")
    run_started_at: str | None = Field(None, description="made from a recorded run: when it started, ISO 8601 UTC")
    run_finished_at: str | None = Field(None, description="made from a recorded run: when it ended, ISO 8601 UTC")


class CompareIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    model: Text = _VERSION
    horizon: int | None = Field(
        None,
        ge=1,
        le=1000,
        description="K-step-ahead prediction, samples (its cost grows "
        "with K x the record's length); null: free run from the initial state",
    )


class DiagnoseIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    model: Text = _VERSION
    candidates: list[EffectName] | None = Field(
        None, min_length=1, max_length=32, description="catalog effects to try (GET /effects); null: all"
    )


class DiscoverIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    model: Text = _VERSION


class FitIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    effects: list[EffectName] = Field(
        [], max_length=32, description="catalog effects to fit on top of the model (GET /effects)"
    )
    terms: list[Annotated[str, Field(min_length=1, max_length=240)]] = Field(
        [],
        max_length=16,
        description="terms outside the catalog, 'ROW: EXPRESSION' (e.g. 'p_mz: dp_s', as a discover task "
        "proposes them), fitted together as one discovered effect; give effects, terms or both",
    )
    model: Text = _VERSION


class TaskOut(BaseModel):
    """A background lab task; poll GET /tasks/{id} until status is done, failed or cancelled."""

    id: str
    kind: Literal["compare", "diagnose", "discover", "fit"]
    dataset_id: str
    params: dict[str, Any] = Field(description="the request, model resolved to its version id")
    status: Literal["queued", "running", "done", "failed", "cancelled"]
    progress: float | None = Field(description="0..1, estimated; null before it starts")
    message: str = Field(description="latest progress message")
    created_at: str = Field(description="ISO 8601, UTC")
    started_at: str | None
    finished_at: str | None
    error: str | None = Field(description="why it failed (failed tasks)")
    has_result: bool


class TaskDetailOut(TaskOut):
    result: dict[str, Any] | None = Field(
        None,
        description="compare: the report (as `umm compare --json`) plus `series` (measured, model, residual "
        "per channel, <= 2000 points); diagnose: as `umm diagnose --json` (verdict: missing_effect, partial, "
        "unexplained, message; cost: replays used); discover: as `umm discover --json`; fit: as `umm fit --json` "
        "with the new ledger version",
    )


class TaskAccepted(BaseModel):
    task_id: str
    kind: str
    status: str
    status_url: str = Field(description="poll this for progress and the result")


class LedgerOut(BaseModel):
    """As `umm ledger --json`: versions (creation order) with their errors per dataset; history on one dataset."""

    versions: list[dict[str, Any]] = Field(
        description="id, parent, created, base_model, effects [{name, params, uncertainty}], notes, robot (the robot "
        "whose run it was fitted on, null: none), evaluations "
        "[{dataset_id, sha256, nrmse, fit_percent {channel: %}, channel_nrmse, metrics, created}]"
    )
    history: list[dict[str, Any]] = Field(
        description="with ?dataset: per version evaluated on it, {version, parent, effects, nrmse, fit_percent}"
    )
    drift: dict[str, Any] | None = Field(
        None,
        description="with ?robot: {per, series [{effect, param, unit, points [{version, created, x, value, sd}], "
        "trend {slope, sd, z, significant, ...}}]}: each fitted parameter over the robot's versions "
        "(umm ledger --robot)",
    )


class EffectOut(BaseModel):
    name: str
    meaning: str
    kind: str
    signature: str = Field(description="the residual signature the effect leaves")
    visible_in: list[str] = Field(description="slider modes in which it can be seen")
    params: list[dict[str, Any]] = Field(description="name, unit, lower, upper, off, typical")
