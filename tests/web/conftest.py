"""The browser tests' fixtures: one console server per module, one Chromium per module, a fresh page per test
(the helpers are in console_driver.py)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import httpx
import pytest
from console_driver import CHROMIUM, FLAGS, REPO, no_lease, open_page, start_console, sync_api


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory):
    srv = start_console(tmp_path_factory.mktemp("console") / "data")
    try:
        yield srv
    finally:
        srv.terminate()


@pytest.fixture(scope="module")
def browser():
    with sync_api().sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("artifacts")


@pytest.fixture
def page(browser, console, request, artifacts):
    no_lease(console)
    before = httpx.get(f"{console.api}/status").json()["loop"]
    ctx, page = open_page(browser, console.console_url, render=getattr(request, "param", False))
    try:
        yield page
    finally:
        ctx.close()
        no_lease(console)
        after = httpx.get(f"{console.api}/status").json()["loop"]  # loop health beside a software-GL browser
        with (artifacts / "loop-misses.txt").open("a") as f:
            f.write(
                f"{request.node.name}: {after['deadline_misses'] - before['deadline_misses']} deadline misses "
                f"in {after['ticks'] - before['ticks']} ticks\n"
            )
        if os.environ.get("UMM_ARTIFACTS"):
            (REPO / "test-artifacts").mkdir(exist_ok=True)
            shutil.copy(artifacts / "loop-misses.txt", REPO / "test-artifacts" / "loop-misses.txt")
