"""The model-lab REST routes against a real server (`live_server`: `umm serve` on a loopback port, real worker
processes, real files), with httpx as the client: uploads checked by the engine's reader, diagnose and fit as
background tasks with progress, the ledger, persistence across kill -9, and clear 4xx refusals.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from pathlib import Path

import httpx
import pytest

pytestmark = pytest.mark.xdist_group("lab_api")  # one worker: the module shares one synthetic record

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data"
NOMINAL = SHARED / "rig-sample-nominal.csv"
FINAL = ("done", "failed", "cancelled")
CSV = {"Content-Type": "text/csv"}


def _client(server) -> httpx.Client:
    return httpx.Client(base_url=f"{server.url}/api/v1", headers=server.headers, timeout=60.0)


def _meta_params(path: Path) -> dict[str, object]:
    return json.loads(path.with_name(path.stem + ".meta.json").read_text())


#: How long a lab task may take before the test calls it stuck: a bound on waiting, not on speed (a diagnose that
#: takes ~10 s here exceeded 60 s on a loaded machine with a CPU hog: issue 17).
TASK_WAIT_S = 300.0


def _wait(client: httpx.Client, task_id: str, timeout_s: float = TASK_WAIT_S, seen: list | None = None) -> dict:
    """Poll a task until it finishes (bounded by count and time); `seen` collects (progress, message) while running."""
    deadline = time.monotonic() + timeout_s
    for _ in range(int(timeout_s / 0.05)):
        r = client.get(f"/tasks/{task_id}")
        assert r.status_code == 200, r.text
        task = r.json()
        if seen is not None and task["status"] == "running":
            seen.append((task["progress"], task["message"]))
        if task["status"] in FINAL or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert task["status"] in FINAL, f"task {task_id} still {task['status']} after {timeout_s} s: {task}"
    return task


def _wait_running(client: httpx.Client, task_id: str, timeout_s: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        task = client.get(f"/tasks/{task_id}").json()
        if task["status"] != "queued":
            return task
        time.sleep(0.05)
    pytest.fail(f"task {task_id} never started")


def _edit(text: str, column: str, change) -> str:
    """The CSV with `change(value, row index)` applied to one column."""
    rows = list(csv.reader(io.StringIO(text)))
    j = rows[0].index(column)
    for i, row in enumerate(rows[1:]):
        row[j] = change(row[j], i)
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerows(rows)
    return out.getvalue()


@pytest.fixture(scope="module")
def hidden_friction() -> tuple[str, dict]:
    """A short synthetic record (10 s) whose pendulum joints carry 0.01 N m of Coulomb friction the model lacks."""
    from umm_engine.lab.catalog import ActiveEffect
    from umm_engine.lab.excitation import Excitation
    from umm_engine.lab.synth import sidecar, synthesize, to_csv

    meas, _ = synthesize(
        [ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01})], Excitation(duration=10.0), seed=11
    )
    return to_csv(meas), {k: v for k, v in sidecar(meas).items() if v is not None}


def _upload(client: httpx.Client, body: str | bytes, **params) -> httpx.Response:
    return client.post("/datasets", content=body, headers=CSV, params=params)


def test_upload_list_refusals_and_bad_input(live_server) -> None:
    with _client(live_server) as c:
        text = NOMINAL.read_text()
        r = _upload(c, text, name="rig-sample-nominal.csv", **_meta_params(NOMINAL))
        assert r.status_code == 201, r.text
        ds = r.json()
        assert (ds["n_samples"], ds["slider_mode"], ds["load_mass_kg"]) == (2000, "kinematic", 1.343)
        assert ds["output_channels"] == ["p_mz", "alpha_m", "beta_m", "theta_p1", "theta_p2"]
        assert math.isclose(ds["Ts"], 0.01) and ds["gaps"] == []
        assert [d["id"] for d in c.get("/datasets").json()] == [ds["id"]]
        assert c.get(f"/datasets/{ds['id']}").json() == ds
        assert c.get(f"/datasets/{ds['id']}/data.csv").content == NOMINAL.read_bytes()

        stored = sorted(p.name for p in (Path(live_server.data_dir) / "datasets").iterdir())
        refusals = {
            "missing column": (text.replace("p_mz", "z_platform", 1), "'p_mz'"),
            "non-numeric cell": (
                _edit(text, "beta_m", lambda v, i: "0.1x" if i == 7 else v),
                "sample 7 (file line 9), column 'beta_m': '0.1x' is not a number",
            ),
            "degrees": (_edit(text, "alpha_m", lambda v, i: repr(math.degrees(float(v)))), "column 'alpha_m'"),
        }
        for what, (body, named) in refusals.items():
            r = _upload(c, body, name="broken.csv")
            assert r.status_code == 422, (what, r.text)
            assert r.json()["detail"]["field"] == "body" and named in r.json()["detail"]["message"], (what, r.text)
            assert "broken.csv" in r.json()["detail"]["message"]
        assert "looks like degrees" in r.json()["detail"]["message"]
        r = _upload(c, text, p_mx=2.0)
        assert r.status_code == 422 and r.json()["detail"]["field"] == "p_mx", r.text
        r = _upload(c, text, slider_mode="sideways")
        assert r.status_code == 422 and "slider_mode" in r.text
        r = c.post("/datasets", content=b"0" * (50 * 2**20 + 1), headers=CSV)
        assert r.status_code == 413 and r.json()["detail"]["field"] == "body"
        r = httpx.post(f"{live_server.url}/api/v1/datasets", content=text, headers=CSV)
        assert r.status_code == 401 and r.json()["detail"]["field"] == "Authorization"
        assert [d["id"] for d in c.get("/datasets").json()] == [ds["id"]]
        assert sorted(p.name for p in (Path(live_server.data_dir) / "datasets").iterdir()) == stored

        # Unknown ids: 404 naming the id; bad bodies: 422 naming the field (nothing queued).
        for method, url in (
            ("GET", "/datasets/nope"),
            ("GET", "/datasets/nope/data.csv"),
            ("GET", "/tasks/nope"),
            ("DELETE", "/tasks/nope"),
            ("POST", "/datasets/nope/compare"),
            ("GET", "/ledger?dataset=nope"),
        ):
            r = c.request(method, url)
            assert r.status_code == 404 and "nope" in r.json()["detail"]["message"], (url, r.text)
        one = f"/datasets/{ds['id']}"
        r = c.post(f"{one}/fit", json={"effects": ["pendulum_friction"]})
        assert r.status_code == 422 and r.json()["detail"]["field"].startswith("effects"), r.text
        assert "pendulum_coulomb_friction" in r.json()["detail"]["message"]  # lists the allowed names
        r = c.post(f"{one}/fit", json={"effects": ["slider_coulomb_friction"]})
        assert r.status_code == 422 and "force" in r.json()["detail"]["message"]
        r = c.post(f"{one}/compare", json={"model": "v7"})
        assert r.status_code == 422 and r.json()["detail"]["field"] == "model" and "base" in r.text
        r = c.post(f"{one}/compare", json={"horizon": 2000})  # the record has 2000 samples
        assert r.status_code == 422 and r.json()["detail"]["field"] == "horizon"
        for url, body, field in (
            (f"{one}/fit", {}, "effects"),
            (f"{one}/compare", {"horizon": "soon"}, "horizon"),
            (f"{one}/diagnose", {"candidates": []}, "candidates"),
            (f"{one}/compare", {"modle": "base"}, "modle"),
        ):
            r = c.post(url, json=body)
            assert r.status_code == 422 and field in r.text, (url, body, r.text)
        assert c.get("/tasks").json() == []
        assert [v["id"] for v in c.get("/ledger").json()["versions"]] == ["base"]
        assert "pendulum_coulomb_friction" in [e["name"] for e in c.get("/effects").json()]


def test_diagnose_fit_ledger_and_restart(live_server, hidden_friction) -> None:
    text, meta = hidden_friction
    with _client(live_server) as c:
        ds = _upload(c, text, name="hidden.csv", **meta).json()
        r = c.post(f"/datasets/{ds['id']}/diagnose", json={"model": "base"})
        assert r.status_code == 202, r.text
        seen: list = []
        diag = _wait(c, r.json()["task_id"], seen=seen)
        assert diag["status"] == "done", diag
        assert diag["result"]["verdict"]["missing_effect"] == "pendulum_coulomb_friction", diag["result"]["verdict"]
        best = diag["result"]["candidates"][0]
        assert best["significant"] and abs(best["params"]["torque"] - 0.01) < 0.0025
        fractions = sorted({p for p, _ in seen if p is not None})
        assert len(fractions) >= 3 and 0 < fractions[-1] < 1, seen  # progress moved while we polled
        assert any("fitting" in m for _, m in seen), seen

        r = c.post(f"/datasets/{ds['id']}/fit", json={"effects": ["pendulum_coulomb_friction"]})
        fit = _wait(c, r.json()["task_id"])
        assert fit["status"] == "done", fit
        res = fit["result"]
        assert (res["version"], res["parent"], res["effects"]) == ("v1", "base", ["pendulum_coulomb_friction"])
        assert res["nrmse_after"] < 0.2 * res["nrmse_before"]
        assert abs(res["params"]["pendulum_coulomb_friction"]["torque"] - 0.01) < 0.001

        ledger = c.get("/ledger", params={"dataset": ds["id"]}).json()
        assert [v["id"] for v in ledger["versions"]] == ["base", "v1"]
        assert ledger["versions"][1]["evaluations"][0]["dataset_id"] == ds["id"]
        errors = [h["nrmse"] for h in ledger["history"]]
        assert [h["version"] for h in ledger["history"]] == ["base", "v1"] and errors[1] < 0.2 * errors[0]

        cmp = _wait(c, c.post(f"/datasets/{ds['id']}/compare", json={"model": "v1"}).json()["task_id"])
        assert cmp["status"] == "done" and cmp["result"]["model"] == "v1"
        series = cmp["result"]["series"]
        assert len(series["t"]) == len(series["channels"]["theta_p1"]["residual"]) <= 2000
        assert cmp["result"]["mean_fit_percent"] > 95

        # A task running at a kill -9 is reported interrupted; everything finished survives.
        running = c.post(f"/datasets/{ds['id']}/diagnose", json={"model": "v1"}).json()["task_id"]
        assert _wait_running(c, running)["status"] == "running"
        before = {"datasets": c.get("/datasets").json(), "ledger": c.get("/ledger").json()}
        live_server.restart()
    with _client(live_server) as c:
        assert c.get("/datasets").json() == before["datasets"]
        assert c.get("/ledger").json() == before["ledger"]
        tasks = {t["id"]: t for t in c.get("/tasks").json()}
        assert [tasks[t["id"]]["status"] for t in (diag, fit, cmp)] == ["done"] * 3
        assert c.get(f"/tasks/{fit['id']}").json()["result"] == res
        assert tasks[running]["status"] == "failed" and "interrupted by a server restart" in tasks[running]["error"]
        again = _wait(c, c.post(f"/datasets/{ds['id']}/compare", json={"model": "v1"}).json()["task_id"])
        assert again["status"] == "done" and again["result"]["fit_percent"] == cmp["result"]["fit_percent"]


def test_cancel_queue_limit_and_delete(live_server, hidden_friction) -> None:
    text, meta = hidden_friction
    with _client(live_server) as c:
        ds = _upload(c, text, **meta).json()
        first = c.post(f"/datasets/{ds['id']}/diagnose").json()["task_id"]
        queued = [c.post(f"/datasets/{ds['id']}/compare").json()["task_id"] for _ in range(8)]
        assert all(c.get(f"/tasks/{t}").json()["status"] == "queued" for t in queued[1:])
        r = c.post(f"/datasets/{ds['id']}/compare")
        assert r.status_code == 429 and "at most 8" in r.json()["detail"]["message"]
        r = c.delete(f"/datasets/{ds['id']}")
        assert r.status_code == 409 and first in r.json()["detail"]["message"]

        for t in reversed(queued):
            assert c.delete(f"/tasks/{t}").json()["status"] == "cancelled"
        _wait_running(c, first)
        r = c.delete(f"/tasks/{first}")
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        assert c.delete(f"/tasks/{first}").status_code == 409  # finished: nothing to cancel
        assert [t["status"] for t in c.get("/tasks").json()] == ["cancelled"] * 9

        r = c.post(f"/datasets/{ds['id']}/compare", json={"horizon": 1000})
        assert r.status_code == 422 and "allowed 1 .. 999" in r.json()["detail"]["message"]
        r = c.post(f"/datasets/{ds['id']}/compare", json={"horizon": 5})
        done = _wait(c, r.json()["task_id"])  # a fresh worker takes over from the stopped one
        assert done["status"] == "done" and (done["result"]["model"], done["result"]["horizon"]) == ("base", 5)
        assert c.delete(f"/datasets/{ds['id']}").status_code == 200
        assert c.get("/datasets").json() == [] and c.get(f"/datasets/{ds['id']}").status_code == 404


def test_a_ledger_kept_under_its_old_name_is_taken_over_with_its_history(tmp_path: Path) -> None:
    """DATA_DIR/ledger.sqlite (before 0.2) becomes DATA_DIR/umm-ledger.sqlite, the CLI's name: nothing is lost."""
    from server.lab import LabService
    from umm_engine.lab.ledger import LEDGER_FILENAME, Ledger

    old = Ledger(tmp_path / "ledger.sqlite")
    v = old.add_version(None, [{"name": "pendulum_coulomb_friction", "params": {"torque": 0.01}}], notes="kept")
    lab = LabService(tmp_path)
    try:
        versions = {x["id"]: x for x in lab.ledger()["versions"]}
        assert versions[v.id]["notes"] == "kept"
        assert (tmp_path / LEDGER_FILENAME).exists() and not (tmp_path / "ledger.sqlite").exists()
    finally:
        lab.close()


def test_discover_then_fit_the_terms_and_the_version_carries_them(live_server) -> None:
    """A drag outside the catalog (-4 N s/m * dp_s on p_mz): the discover task proposes it, a fit of the proposed
    terms records a version that keeps their expressions, and compare with that version loads it in the worker."""
    from umm_engine.lab.excitation import Excitation
    from umm_engine.lab.synth import sidecar, synthesize, to_csv
    from umm_engine.lab.terms import Term, terms_effect

    hidden = terms_effect([Term("p_mz", "dp_s", -4.0)], name="carrier_drag").activate(c0=-4.0)
    meas, _ = synthesize([hidden], Excitation(duration=12.0), seed=21)
    with _client(live_server) as c:
        ds = _upload(c, to_csv(meas), name="drag.csv", **{k: v for k, v in sidecar(meas).items() if v is not None})
        ds = ds.json()
        r = c.post(f"/datasets/{ds['id']}/discover", json={"model": "base"})
        assert r.status_code == 202 and r.json()["kind"] == "discover", r.text
        found = _wait(c, r.json()["task_id"])
        assert found["status"] == "done", found
        terms = found["result"]["terms"]
        assert [(t["row"], t["expression"]) for t in terms] == [("p_mz", "dp_s")], found["result"]["message"]
        assert abs(terms[0]["coefficient"] + 4.0) < 1.0 and terms[0]["units"] == "N s/m"
        assert found["result"]["nrmse_after"] < 0.5 * found["result"]["nrmse_before"]

        for body, field in (
            ({"terms": ["p_mz: __import__('os')"]}, "terms"),
            ({"terms": ["gravity: dp_s"]}, "terms"),
            ({"terms": ["p_s: abs(dp_s)*dp_s"]}, "terms"),  # the slider is imposed in this kinematic record
            ({"effects": [], "terms": []}, "effects"),
        ):
            r = c.post(f"/datasets/{ds['id']}/fit", json=body)
            assert r.status_code == 422 and r.json()["detail"]["field"] == field, (body, r.text)
        n_versions = len(c.get("/ledger").json()["versions"])  # the refusals recorded nothing

        r = c.post(f"/datasets/{ds['id']}/fit", json={"terms": [f"{t['row']}: {t['expression']}" for t in terms]})
        fit = _wait(c, r.json()["task_id"])
        assert fit["status"] == "done", fit
        res = fit["result"]
        assert res["terms"] == {"discovered": [{"row": "p_mz", "expression": "dp_s"}]}
        assert abs(res["params"]["discovered"]["c0"] + 4.0) < 0.4 and res["nrmse_after"] < 0.5 * res["nrmse_before"]
        versions = c.get("/ledger").json()["versions"]
        assert len(versions) == n_versions + 1
        assert versions[-1]["effects"][0]["terms"] == [{"row": "p_mz", "expression": "dp_s"}]

        cmp = _wait(c, c.post(f"/datasets/{ds['id']}/compare", json={"model": res["version"]}).json()["task_id"])
        assert cmp["status"] == "done", cmp
        assert abs(cmp["result"]["mean_nrmse"] - res["nrmse_after"]) < 1e-9
