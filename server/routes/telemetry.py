"""WebSocket /telemetry?rate=HZ: the latest sample at up to 100 Hz per client; a slow client skips samples.

The first message names the signals and the rate; every frame after it is {seq, skipped, <signal>: value} with
a non-finite value as null. Not in the OpenAPI (WebSockets are not described there)."""

from __future__ import annotations

import asyncio
import math

from fastapi import APIRouter, Depends, WebSocket, WebSocketDisconnect

from server.errors import ServiceError
from server.routes.deps import require_read, service
from server.service import Service
from umm_engine.sim.run import SIGNALS

MAX_TELEMETRY_HZ = 100.0

router = APIRouter(dependencies=[Depends(require_read)], tags=["telemetry"])


@router.websocket("/telemetry")
async def telemetry(ws: WebSocket, rate: float = 20.0) -> None:
    try:
        svc: Service = service(ws)
    except ServiceError as exc:  # a fleet's one-robot path, or an unknown robot
        await ws.close(code=1008, reason=exc.message[:120])
        return
    if not (math.isfinite(rate) and 0.0 < rate <= MAX_TELEMETRY_HZ):
        await ws.close(code=1008, reason=f"rate = {rate!r} Hz: must be in (0, {MAX_TELEMETRY_HZ:g}]")
        return
    await ws.accept()
    await ws.send_json({"signals": list(SIGNALS), "rate_hz": rate})
    ring = svc.loop.ring
    period = 1.0 / rate
    last = -1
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
                frame.update({n: (float(v) if math.isfinite(v) else None) for n, v in zip(SIGNALS, row, strict=True)})
                await asyncio.wait_for(ws.send_json(frame), timeout=5.0)
            due = max(due + period, loop.time() - period)  # a fixed cadence; no burst after a stall
            await asyncio.sleep(max(0.0, due - loop.time()))
    except (TimeoutError, WebSocketDisconnect, RuntimeError):
        pass
    except ServiceError:
        await ws.close(code=1011)
