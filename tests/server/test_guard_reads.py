"""`umm serve --guard-reads`: with it, nothing is read without the token — the live state, the runs, the model lab
and the telemetry stream alike (a real server on a loopback port; a stranger is a client without the header)."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import httpx
import pytest
import websockets
from procs import LiveServer
from websockets.exceptions import ConnectionClosed, InvalidStatus

pytestmark = pytest.mark.xdist_group("guard_reads")

READS = (
    "/status",
    "/state",
    "/health",
    "/signals",
    "/controller",
    "/tuning",
    "/jobs",
    "/runs",
    "/lease",
    "/datasets",
    "/tasks",
    "/ledger",
    "/effects",
)


@pytest.fixture(scope="module")
def guarded(tmp_path_factory: pytest.TempPathFactory):
    srv = LiveServer(Path(tmp_path_factory.mktemp("guarded")), "--guard-reads")
    srv.start()
    yield srv
    srv.terminate()


@pytest.mark.parametrize("path", READS)
def test_a_read_without_the_token_is_refused_and_with_it_answered(guarded: LiveServer, path: str) -> None:
    stranger = httpx.get(f"{guarded.api}{path}", timeout=60)
    assert stranger.status_code == 401, (path, stranger.text)
    assert stranger.json()["detail"]["field"] == "Authorization" and "secret" not in stranger.text
    wrong = httpx.get(f"{guarded.api}{path}", headers={"Authorization": "Bearer not-the-token"}, timeout=60)
    assert wrong.status_code == 401, path
    assert httpx.get(f"{guarded.api}{path}", headers=guarded.headers, timeout=60).status_code == 200, path


def test_the_telemetry_stream_needs_the_token_too(guarded: LiveServer) -> None:
    url = guarded.api.replace("http://", "ws://") + "/telemetry?rate=10"

    async def frames(headers: dict[str, str] | None) -> dict:
        async with websockets.connect(url, additional_headers=headers, close_timeout=1, open_timeout=30) as ws:
            return json.loads(await asyncio.wait_for(ws.recv(), 30))

    with pytest.raises((InvalidStatus, ConnectionClosed)):
        asyncio.run(frames(None))
    assert "signals" in asyncio.run(frames(guarded.headers))
