"""Driving the console in a real browser: Debian's headless Chromium (/usr/bin/chromium, never a downloaded
browser) through Playwright, the console's controls, screenshots and pixel checks.

Software GL (SwiftShader) on a small CI machine renders the 3D view at ~10 frames/s, which slows every
Playwright action in the page (two such pages slow it to a crawl); tests about the controls therefore shrink
the 3D canvas to 2 px (CSS, `HIDE_3D`; the console itself is unchanged) and restore it for their screenshots
(`shoot`). Screenshots go to a per-run artifacts dir, and to test-artifacts/ in the repository when
UMM_ARTIFACTS is set (CI keeps them).
"""

from __future__ import annotations

import io
import os
import re
import shutil
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from procs import LiveServer, free_port

CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
]
REPO = Path(__file__).resolve().parents[2]
#: Playwright's wait for anything in the page (screenshots included). A bound on waiting, not on speed: it costs
#: nothing when the page is quick, and on a slow day a screenshot with software GL exceeded 30 s (issue 17).
WAIT_MS = 60_000
#: With UMM_CONSOLE_SHOT (making the README's screenshot) a larger window.
VIEWPORT = {"width": 1600, "height": 1000} if os.environ.get("UMM_CONSOLE_SHOT") else {"width": 1280, "height": 800}
#: For the browser test modules: `pytestmark = NEEDS_CHROMIUM`.
NEEDS_CHROMIUM = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason=f"{CHROMIUM} not installed (Debian package chromium; .ci/run installs it)"
)


def sync_api():
    """playwright.sync_api (the tests skip without it; the non-browser tests here do not need it)."""
    return pytest.importorskip("playwright.sync_api")


def expect(*args, **kwargs):
    return sync_api().expect(*args, **kwargs)


# --------------------------------------------------------------------------------------------- servers, pages
def start_console(data_dir: Path, *extra: str) -> LiveServer:
    """A started `umm serve --console-port <free> [extra]` with `.console_url`."""
    srv = LiveServer(data_dir, "--console-port", str(free_port()), *extra)
    srv.start()
    try:
        srv.console_url = httpx.get(f"{srv.api}/status").json()["console_url"]
        assert srv.console_url and srv.console_url.startswith("http://127.0.0.1:"), srv.console_url
    except BaseException:
        srv.terminate()
        raise
    return srv


def save_png(png: bytes, name: str, artifacts: Path) -> Path:
    path = artifacts / name
    path.write_bytes(png)
    if os.environ.get("UMM_ARTIFACTS"):
        keep = REPO / "test-artifacts"
        keep.mkdir(exist_ok=True)
        shutil.copy(path, keep / name)
    return path


#: The client's "software WebGL rendering detected" notice, kept off the screenshots.
NOTICE_OFF = "#webgl-software-rendering { display: none !important; }"
HIDE_3D = """(hide) => {
    let s = document.getElementById('umm-hide-3d');
    if (!s) {
        s = document.createElement('style');
        s.id = 'umm-hide-3d';
        s.textContent = 'canvas:not(.uplot canvas) { width: 2px !important; height: 2px !important; }';
        document.head.appendChild(s);
    }
    s.disabled = !hide;
}"""


def open_page(browser, url: str, render: bool = True):
    """A fresh browser context (no shared storage) on the console, once its per-browser controls are there."""
    ctx = browser.new_context(viewport=VIEWPORT)
    page = ctx.new_page()
    page.set_default_timeout(WAIT_MS)
    page.goto(url)
    page.add_style_tag(content=NOTICE_OFF)
    page.get_by_role("button", name="Take control", exact=True).wait_for()
    if not render:
        page.evaluate(HIDE_3D, True)
    return ctx, page


def shoot(page, name: str, artifacts: Path) -> bytes:
    """A screenshot with the 3D view shown (if the test hid it), saved as an artifact."""
    hidden = page.evaluate("() => { const s = document.getElementById('umm-hide-3d'); return !!s && !s.disabled; }")
    if hidden:
        page.evaluate(HIDE_3D, False)
        time.sleep(1.5)
    png = page.screenshot()
    save_png(png, name, artifacts)
    if hidden:
        page.evaluate(HIDE_3D, True)
    return png


def no_lease(console: LiveServer) -> None:
    """Wait (bounded) until no one holds the control lease (a closed browser releases it)."""
    for _ in range(100):
        if httpx.get(f"{console.api}/lease").json()["lease"] is None:
            return
        time.sleep(0.05)
    raise AssertionError(f"the lease is still held: {httpx.get(f'{console.api}/lease').json()}")


# --------------------------------------------------------------------------------------------- controls
def field(page, label: str):
    """The input next to a viser label (its text inputs carry no id for the label's `for`)."""
    lab = page.locator("label").filter(has_text=re.compile(rf"^{re.escape(label)}$"))
    return lab.locator("xpath=ancestor::div[.//input][1]//input").first


def button(page, name: str):
    return page.get_by_role("button", name=name, exact=True)


def choose(page, label: str, option: str) -> None:
    """Pick `option` in the viser dropdown `label` (a Mantine Select: open it, click the option)."""
    field(page, label).click()
    page.get_by_role("option", name=option, exact=True).click()
    expect(field(page, label)).to_have_value(option)


def take_control(page, console: LiveServer, name: str) -> None:
    field(page, "token").fill(console.token)
    field(page, "your name").fill(name)
    button(page, "Take control").click()
    expect(button(page, "Go")).to_be_enabled()


def release(page) -> None:
    page.get_by_role("tab", name="Operate").click()
    button(page, "Release control").click()
    expect(button(page, "Go")).to_be_disabled()


# --------------------------------------------------------------------------------------------- pixels, REST
def _pixels(png: bytes) -> np.ndarray:
    import matplotlib.image

    return (matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3] * 255).astype(np.uint8)


def assert_not_blank(png: bytes, what: str, min_colours: int, min_std: float) -> None:
    rgb = _pixels(png)
    colours = len(np.unique(rgb.reshape(-1, 3), axis=0))
    std = float(rgb.std())
    assert colours >= min_colours and std >= min_std, f"{what} looks blank: {colours} colours, std {std:.1f}"


def canvas_centre(page) -> dict:
    """The middle half of the largest canvas (the 3D view), clear of the docked panels and notices."""
    box = page.evaluate("""() => {
        let best = null;
        for (const c of document.querySelectorAll('canvas')) {
            const r = c.getBoundingClientRect();
            if (!best || r.width * r.height > best.width * best.height) best = r;
        }
        return best && {x: best.x, y: best.y, width: best.width, height: best.height};
    }""")
    assert box and box["width"] > 300 and box["height"] > 300, f"no 3D canvas: {box}"
    return {
        "x": box["x"] + box["width"] / 4,
        "y": box["y"] + box["height"] / 4,
        "width": box["width"] / 2,
        "height": box["height"] / 2,
    }


def rest_state(console: LiveServer) -> dict:
    return httpx.get(f"{console.api}/state").json()
