"""REST and WebSocket routes under /api/v1: status, state, jobs, controller, tuning, runs, lease, telemetry."""

from __future__ import annotations

import asyncio
import math

from fastapi import APIRouter, Depends, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection

from server.schemas import ControllerIn, DisturbanceIn, JobIn, LeaseIn, RenewIn, TuningIn, error_responses
from server.security import LEASE_HEADER, require_token, require_write
from server.service import LOOP_WAIT_S, Service, ServiceError
from umm_engine.sim.run import SIGNALS

MAX_TELEMETRY_HZ = 100.0


def _svc(request: Request) -> Service:
    return request.app.state.service


async def require_read(conn: HTTPConnection) -> None:
    """Reads are open unless the service was started with --guard-reads (HTTP and WebSocket alike)."""
    if conn.app.state.config.guard_reads:
        conn.app.state.security.require_token(conn)


def _lease(request: Request) -> str | None:
    """The lease id the request came with; the loop checks it again when it applies the change."""
    return request.headers.get(LEASE_HEADER) or None


#: What state changes may answer besides success (and reads: 401 with --guard-reads, 404 for unknown ids).
WRITE_ERRORS = error_responses(401, 409, 422, 429, 503)


def make_router() -> APIRouter:
    r = APIRouter(dependencies=[Depends(require_read)], responses=error_responses(400, 401, 404, 422, 503))
    write = [Depends(require_write)]

    @r.get("/status", summary="Backend, controller, job, loop health, lease holder")
    async def status(request: Request) -> dict:
        out = _svc(request).status()
        lease = request.app.state.security.current()
        out["lease"] = None if lease is None else {"holder": lease.holder, "expires_at": lease.expires_at}
        out["console_url"] = getattr(request.app.state, "console_url", None)
        return out

    @r.get("/state", summary="Latest sample, keyed by the run CSV's signal names")
    async def state(request: Request) -> dict:
        return _svc(request).state()

    @r.get("/signals", summary="Signal names and their order in telemetry and run CSVs")
    async def signals() -> dict:
        return {"signals": list(SIGNALS)}

    # ------------------------------------------------------------------------------------- jobs
    @r.post("/jobs", status_code=201, dependencies=write, summary="Queue a pick-and-place job", responses=WRITE_ERRORS)
    async def post_job(request: Request, job: JobIn) -> dict:
        moves = [m.model_dump() for m in job.moves]
        return await run_in_threadpool(_svc(request).submit_job, moves, job.name, _lease(request))

    @r.get("/jobs", summary="Jobs, newest first")
    async def get_jobs(
        request: Request, limit: int = Query(100, ge=1, le=1000), offset: int = Query(0, ge=0, le=10**9)
    ) -> list[dict]:
        svc = _svc(request)

        def listing() -> list[dict]:
            jobs = svc.store.jobs(limit, offset)
            return [svc.job(j["id"]) if j["status"] in ("queued", "running") else j for j in jobs]

        return await run_in_threadpool(listing)

    @r.get("/jobs/{job_id}", summary="One job with its per-move metrics")
    async def get_job(request: Request, job_id: str) -> dict:
        return await run_in_threadpool(_svc(request).job, job_id)

    @r.delete("/jobs/{job_id}", dependencies=write, summary="Cancel a queued or running job", responses=WRITE_ERRORS)
    async def delete_job(request: Request, job_id: str) -> dict:
        return await run_in_threadpool(_svc(request).cancel_job, job_id)

    # ------------------------------------------------------------------------------------- control
    @r.get("/controller", summary="The running controller and its stability over the travel")
    async def get_controller(request: Request) -> dict:
        return _svc(request).controller()

    @r.put(
        "/controller",
        dependencies=write,
        summary="Switch controller/preset (checked, bumpless)",
        responses=WRITE_ERRORS,
    )
    async def put_controller(request: Request, body: ControllerIn) -> dict:
        return await run_in_threadpool(
            _svc(request).set_controller, body.name, body.preset, body.policy, _lease(request)
        )

    @r.get("/tuning", summary="The running controller's tunable values")
    async def get_tuning(request: Request) -> dict:
        return _svc(request).tuning()

    @r.patch(
        "/tuning",
        dependencies=write,
        responses=WRITE_ERRORS,
        summary="Retune: checked over the travel (stability and input headroom), 409 if refused",
    )
    async def patch_tuning(request: Request, body: TuningIn, dry_run: bool = Query(False)) -> dict:
        changes = body.model_dump(exclude_unset=True)
        return await run_in_threadpool(_svc(request).tune, changes, dry_run, _lease(request))

    @r.post(
        "/disturbance", dependencies=write, summary="Pendulum torque pulse (simulator only)", responses=WRITE_ERRORS
    )
    async def disturbance(request: Request, body: DisturbanceIn) -> dict:
        return await run_in_threadpool(
            _svc(request).disturb, body.pendulum, body.torque, body.duration_s, _lease(request)
        )

    @r.post(
        "/stop",
        dependencies=write,
        responses=WRITE_ERRORS,
        summary="Safe stop: cancel jobs, hold the slider, pendulums to equilibrium",
    )
    async def stop(request: Request) -> dict:
        # Not in the thread pool: pending retunes may fill it, and a stop must never wait behind them.
        svc = _svc(request)
        cmd = svc.stop_command()
        deadline = asyncio.get_running_loop().time() + LOOP_WAIT_S
        while not cmd.done.is_set() and asyncio.get_running_loop().time() < deadline:
            await asyncio.sleep(0.002)
        return svc.stopped(cmd)

    @r.post(
        "/alarm/ack",
        dependencies=write,
        responses=WRITE_ERRORS,
        summary="Acknowledge the alarm once its cause is gone (409 while it is present); then jobs run again",
    )
    async def ack_alarm(request: Request) -> dict:
        return await run_in_threadpool(_svc(request).ack_alarm, _lease(request))

    @r.get("/health", summary="200 while the loop runs unalarmed, else 503 naming why (for probes)")
    async def health(request: Request) -> dict:
        return _svc(request).health()

    # ------------------------------------------------------------------------------------- runs
    @r.get("/runs", summary="Recorded runs (one per job), newest first")
    async def get_runs(
        request: Request, limit: int = Query(100, ge=1, le=1000), offset: int = Query(0, ge=0, le=10**9)
    ) -> list[dict]:
        return await run_in_threadpool(_svc(request).store.runs, limit, offset)

    @r.get("/runs/{run_id}", summary="One run with its metrics")
    async def get_run(request: Request, run_id: str) -> dict:
        return await run_in_threadpool(_svc(request).run, run_id)

    @r.get(
        "/runs/{run_id}/data.csv",
        summary="The run's samples (the engine's run CSV format)",
        response_class=FileResponse,
    )
    async def get_run_csv(request: Request, run_id: str) -> FileResponse:
        svc = _svc(request)
        svc.run(run_id)
        return FileResponse(svc.store.run_path(run_id), media_type="text/csv", filename=f"{run_id}.csv")

    # ------------------------------------------------------------------------------------- lease
    @r.get("/lease", summary="Who holds the control lease (null: nobody)")
    async def get_lease(request: Request) -> dict:
        lease = request.app.state.security.current()
        return {"lease": None if lease is None else {"holder": lease.holder, "expires_at": lease.expires_at}}

    @r.post(
        "/lease",
        status_code=201,
        dependencies=[Depends(require_token)],
        summary="Take the control lease",
        responses=WRITE_ERRORS,
    )
    async def post_lease(request: Request, body: LeaseIn) -> dict:
        return request.app.state.security.acquire(body.holder, body.ttl_s).as_dict()

    @r.post(
        "/lease/{lease_id}/renew",
        dependencies=[Depends(require_token)],
        summary="Extend the lease",
        responses=WRITE_ERRORS,
    )
    async def renew_lease(request: Request, lease_id: str, body: RenewIn) -> dict:
        return request.app.state.security.renew(lease_id, body.ttl_s).as_dict()

    @r.delete(
        "/lease/{lease_id}", dependencies=[Depends(require_token)], summary="Release the lease", responses=WRITE_ERRORS
    )
    async def release_lease(request: Request, lease_id: str) -> dict:
        request.app.state.security.release(lease_id)
        return {"released": lease_id}

    return r


def add_telemetry(r: APIRouter) -> None:
    """WebSocket /telemetry?rate=HZ: the latest sample at up to 100 Hz per client; a slow client skips samples."""

    @r.websocket("/telemetry")
    async def telemetry(ws: WebSocket, rate: float = 20.0) -> None:
        svc: Service = ws.app.state.service
        if not (math.isfinite(rate) and 0.0 < rate <= MAX_TELEMETRY_HZ):
            await ws.close(code=1008, reason=f"rate = {rate!r} Hz: must be in (0, {MAX_TELEMETRY_HZ:g}]")
            return
        await ws.accept()
        await ws.send_json({"signals": list(SIGNALS), "rate_hz": rate})
        ring = svc.loop.ring
        period = 1.0 / rate
        last = -1
        sent = 0
        loop = asyncio.get_running_loop()
        due = loop.time()
        try:
            while True:
                got = ring.latest()
                if got is not None and got[0] != last:
                    seq, row = got
                    skipped = 0 if last < 0 else seq - last - 1
                    last = seq
                    frame = {"seq": seq, "skipped": skipped}
                    frame.update(
                        {n: (float(v) if math.isfinite(v) else None) for n, v in zip(SIGNALS, row, strict=True)}
                    )
                    await asyncio.wait_for(ws.send_json(frame), timeout=5.0)
                    sent += 1
                due = max(due + period, loop.time() - period)  # a fixed cadence; no burst after a stall
                await asyncio.sleep(max(0.0, due - loop.time()))
        except (TimeoutError, WebSocketDisconnect, RuntimeError):
            pass
        except ServiceError:
            await ws.close(code=1011)
