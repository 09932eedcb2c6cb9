"""The model lab's task functions: engine work run inside the lab's worker process, never in the server's.

Each takes (args, progress) and returns JSON-ready data (or bytes of JSON); what they return mirrors the CLI's
`--json` (umm_cli/lab.py). `server.lab.LabService` queues them through `server.tasks` (run by `server.worker`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

import numpy as np

from server.files import json_bytes
from server.worker import Progress

#: Points per channel in a compare result's series (every k-th sample).
SERIES_POINTS = 2000
#: Sidecar fields an upload may set (query parameters of POST /datasets).
META_FIELDS = ("slider_mode", "load_mass_kg", "p_mx", "p_my", "notes")


def run_slider_mode(meas) -> str:
    """How a recorded run's slider was driven, from its own columns: the stepper's velocity command v_s_cmd is
    recorded when the stepper imposed p_s ("kinematic"), NaN with a force-driven slider ("force",
    umm_engine.sim.run.Run.v_s_cmd)."""
    v_s_cmd = meas.columns.get("v_s_cmd")
    recorded = v_s_cmd is not None and v_s_cmd.dtype.kind == "f" and bool(np.isfinite(v_s_cmd).any())
    return "kinematic" if recorded else "force"


def complete_lines(body: bytes) -> bytes:
    """A run CSV without a torn last line (a run interrupted by a kill keeps every complete sample)."""
    return body if body.endswith(b"\n") else body[: body.rfind(b"\n") + 1]


def load_run(path: str):
    """A recorded run CSV (complete lines) as a lab measurement, read by the engine's reader, its slider mode
    from its columns (`run_slider_mode`)."""
    from umm_engine.lab.measurement import load_measurement

    meas = load_measurement(path)
    mode = run_slider_mode(meas)
    return meas if mode == meas.slider_mode else load_measurement(path, slider_mode=mode)


def run_validate(args: dict, progress: Progress) -> dict:
    """Read a CSV (+ sidecar) with the engine's reader; summary, or {"refused": field, "message": ...}.
    With args["run"], the CSV is a recorded run: its slider mode comes from its columns (`load_run`)."""
    from umm_engine.lab.catalog import LabModel
    from umm_engine.lab.measurement import load_measurement

    try:
        meas = load_run(args["path"]) if args.get("run") else load_measurement(args["path"])
    except ValueError as exc:
        text = str(exc)
        field = next((k for k in META_FIELDS if re.search(rf"\b{k} = ", text)), "body")
        return {"refused": field if "upload.meta.json" in text else "body", "message": text}
    try:
        LabModel.for_measurement(meas)  # the stated load and position must give a valid model
    except ValueError as exc:
        field = next((k for k in META_FIELDS if str(exc).startswith(k)), "query")
        return {"refused": field, "message": str(exc) if field != "query" else f"the stated load or position: {exc}"}
    return {
        "n_samples": meas.n,
        "duration_s": meas.duration,
        "Ts": meas.Ts,
        "t_start": float(meas.t[0]),
        "slider_mode": meas.slider_mode,
        "load_mass_kg": meas.load_mass_kg,
        "p_mx": meas.p_mx,
        "p_my": meas.p_my,
        "notes": meas.notes,
        "channels": list(meas.columns),
        "output_channels": list(meas.output_channels),
        "input_channels": list(meas.input_channels),
        "gaps": [{"first_sample": g0, "length": n, "column": c} for g0, n, c in meas.gaps],
    }


def _measurement_and_model(args: dict, progress: Progress):
    from umm_engine.lab.catalog import LabModel
    from umm_engine.lab.measurement import load_measurement
    from umm_engine.lab.versions import record_effect

    progress(0.0, f"loading dataset {args['dataset_id']} and model {args['model']}")
    meas = load_measurement(args["path"])
    effects = [record_effect(e) for e in args["effects"]]  # the version's records: catalog or discovered
    return meas, LabModel.for_measurement(meas, effects=effects)


def _series(meas, outputs: Mapping) -> dict:
    """Measured, model and residual per output channel, every k-th sample (<= SERIES_POINTS), 6 digits."""

    from umm_engine.lab.measurement import UNITS

    k = max(1, math.ceil(meas.n / SERIES_POINTS))

    def digits(y):
        peak = float(np.nanmax(np.abs(y))) if np.any(np.isfinite(y)) else 0.0
        return np.round(y, 6 - math.floor(math.log10(peak))) if peak > 0 and math.isfinite(peak) else y

    channels = {}
    for c in meas.output_channels:
        y, y_hat = meas.columns[c][::k], np.asarray(outputs[c])[::k]
        channels[c] = {"unit": UNITS[c], "measured": digits(y), "model": digits(y_hat), "residual": digits(y - y_hat)}
    return {"decimation": k, "t": np.round(meas.t[::k], 6), "channels": channels}


def run_compare(args: dict, progress: Progress) -> bytes:
    from umm_engine.lab.compare import measurement_report
    from umm_engine.lab.replay import replay

    meas, model = _measurement_and_model(args, progress)
    what = f"{args['horizon']}-step prediction" if args["horizon"] else "free run"
    progress(0.1, f"replaying the measured inputs through model {args['model']} ({what})")
    rep = replay(meas, model, horizon=args["horizon"])
    progress(0.6, "residual analysis")
    report = measurement_report(meas, rep.outputs)
    progress(0.95, "writing the report")
    return json_bytes(
        {
            "dataset": args["dataset_id"],
            "model": args["model"],
            "horizon": args["horizon"],
            **report.as_dict(),
            "series": _series(meas, rep.outputs),
        }
    )


def run_diagnose(args: dict, progress: Progress) -> bytes:
    from umm_engine.lab.diagnose import diagnose

    meas, model = _measurement_and_model(args, progress)
    progress(0.02, "replaying the base model")

    def step(text: str) -> None:
        m = re.match(r"\[(\d+)/(\d+)\]", text)
        progress(0.05 + 0.9 * (int(m[1]) - 1) / int(m[2]) if m else None, text)

    result = diagnose(meas, model, candidates=args["candidates"], progress=step, map_fn=map)
    progress(0.97, "judging the candidates")
    return json_bytes({"dataset": args["dataset_id"], "model": args["model"], **result.as_dict()})


def run_discover(args: dict, progress: Progress) -> bytes:
    from umm_engine.lab.discover import discover

    meas, model = _measurement_and_model(args, progress)
    progress(0.02, "estimating the residual generalised forces")
    result = discover(meas, model, progress=lambda text: progress(None, text))
    progress(0.97, "writing the result")
    return json_bytes({"dataset": args["dataset_id"], "model": args["model"], **result.as_dict()})


def run_fit(args: dict, progress: Progress) -> dict:
    """Fit as `umm fit` does; the payload goes back to the server, which records the version in the ledger."""
    import time

    from umm_engine.lab.compare import measurement_report
    from umm_engine.lab.fitting import fit_effects
    from umm_engine.lab.replay import Replayer, replay
    from umm_engine.lab.terms import Term
    from umm_engine.lab.versions import record_dict, term_effect_for

    meas, model = _measurement_and_model(args, progress)
    targets: list = list(args["fit"])
    terms = [Term(t["row"], t["expression"], t["coefficient"]) for t in args.get("terms", [])]
    if terms:
        targets.append(term_effect_for(terms, [e.name for e in model.effects] + targets))
    n_free = 1 + sum(len(e["params"]) for e in args["effects"]) + len(targets)
    state = {"n": 0, "sent": 0.0}

    class _Counting(Replayer):
        """The fit's replayer, counting replays to report progress (at most 5 messages a second)."""

        def run(self, *a, **kw):
            state["n"] += 1
            if time.monotonic() - state["sent"] > 0.2:
                state["sent"] = time.monotonic()
                progress(min(0.85, 0.05 + 0.8 * state["n"] / (40 * n_free)), f"fitting: {state['n']} replays")
            return super().run(*a, **kw)

    result = fit_effects(meas, model, targets, replayer=_Counting(meas), progress=lambda t: progress(0.86, t))
    records = [record_dict(e, result.uncertainty.get(e.name, {})) for e in result.model.effects]
    progress(0.9, "evaluating the fitted and the starting model")
    after = measurement_report(meas, replay(meas, result.model).outputs)
    before = measurement_report(meas, replay(meas, model).outputs)
    return {
        "records": records,
        "effects": [r["name"] for r in records],
        "params": {r["name"]: r["params"] for r in records},
        "uncertainty": {r["name"]: r["uncertainty"] for r in records},
        "terms": {r["name"]: r["terms"] for r in records if "terms" in r},
        "after": after.metrics(),
        "before": before.metrics(),
        "nrmse_before": before.mean_nrmse,
        "nrmse_after": after.mean_nrmse,
        "fit_percent": after.fit_percent,
    }
