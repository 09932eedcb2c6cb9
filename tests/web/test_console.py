"""The console in a real browser: Debian's headless Chromium (/usr/bin/chromium, never a downloaded browser)
driven by Playwright, against a real `umm serve --console-port P` (tests/conftest.py's LiveServer).

It loads and renders the 3D canvas and the plots (pixel checks on screenshots); without the token every
control is disabled and nothing gets through; with it, a pick-and-place from the console moves the slider
(checked over REST) and the lease is the one REST sees; tuning shows the spectral radius before apply and
an unstable set cannot be applied; an uploaded dataset gets a diagnosis and "add effect" refits.
Screenshots go to a per-run artifacts dir, and to test-artifacts/ in the repository when UMM_ARTIFACTS is
set (CI keeps them). With UMM_CONSOLE_SHOT=PATH the mid-move screenshot is also written there (the
README's docs/img/console.png is made so).

Software GL (SwiftShader) on a small CI machine renders the 3D view at ~10 frames/s, which slows every
Playwright action in the page (two such pages slow it to a crawl); tests about the controls therefore shrink
the 3D canvas to 2 px (CSS; the console itself is unchanged) and restore it for their screenshots. The
rendering test and the mid-move screenshot use it full size.
"""

from __future__ import annotations

import io
import os
import re
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import LiveServer, free_port

sync_api = pytest.importorskip("playwright.sync_api")

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--no-first-run"]
REPO = Path(__file__).resolve().parents[2]
WAIT_MS = 30_000
#: With UMM_CONSOLE_SHOT (making the README's screenshot) a larger window.
VIEWPORT = {"width": 1600, "height": 1000} if os.environ.get("UMM_CONSOLE_SHOT") else {"width": 1280, "height": 800}

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"{CHROMIUM} not installed (Debian package "
                                "chromium; .ci/run installs it)")


# --------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory):
    srv = LiveServer(tmp_path_factory.mktemp("console") / "data", "--console-port", str(free_port()))
    srv.start()
    srv.console_url = httpx.get(f"{srv.api}/status").json()["console_url"]
    assert srv.console_url and srv.console_url.startswith("http://127.0.0.1:")
    try:
        yield srv
    finally:
        srv.terminate()


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("artifacts")


def _save(png: bytes, name: str, artifacts: Path) -> Path:
    path = artifacts / name
    path.write_bytes(png)
    if os.environ.get("UMM_ARTIFACTS"):
        keep = REPO / "test-artifacts"
        keep.mkdir(exist_ok=True)
        shutil.copy(path, keep / name)
    return path


#: The client's "software WebGL rendering detected" notice, kept off the screenshots.
NOTICE_OFF = "#webgl-software-rendering { display: none !important; }"
_HIDE_3D = """(hide) => {
    let s = document.getElementById('umm-hide-3d');
    if (!s) {
        s = document.createElement('style');
        s.id = 'umm-hide-3d';
        s.textContent = 'canvas:not(.uplot canvas) { width: 2px !important; height: 2px !important; }';
        document.head.appendChild(s);
    }
    s.disabled = !hide;
}"""


def _open(browser, url: str, render: bool = True):
    """A fresh browser context (no shared storage) on the console, once its per-browser controls are there."""
    ctx = browser.new_context(viewport=VIEWPORT)
    page = ctx.new_page()
    page.set_default_timeout(WAIT_MS)
    page.goto(url)
    page.add_style_tag(content=NOTICE_OFF)
    page.get_by_role("button", name="Take control", exact=True).wait_for()
    if not render:
        page.evaluate(_HIDE_3D, True)
    return ctx, page


def shoot(page, name: str, artifacts: Path) -> bytes:
    """A screenshot with the 3D view shown (if the test hid it), saved as an artifact."""
    hidden = page.evaluate("() => { const s = document.getElementById('umm-hide-3d'); return !!s && !s.disabled; }")
    if hidden:
        page.evaluate(_HIDE_3D, False)
        time.sleep(1.5)
    png = page.screenshot()
    _save(png, name, artifacts)
    if hidden:
        page.evaluate(_HIDE_3D, True)
    return png


def _no_lease(console: LiveServer) -> None:
    """Wait (bounded) until no one holds the control lease (a closed browser releases it)."""
    for _ in range(100):
        if httpx.get(f"{console.api}/lease").json()["lease"] is None:
            return
        time.sleep(0.05)
    raise AssertionError(f"the lease is still held: {httpx.get(f'{console.api}/lease').json()}")


@pytest.fixture
def page(browser, console, request, artifacts):
    _no_lease(console)
    before = httpx.get(f"{console.api}/status").json()["loop"]
    ctx, page = _open(browser, console.console_url, render=getattr(request, "param", False))
    try:
        yield page
    finally:
        ctx.close()
        _no_lease(console)
        after = httpx.get(f"{console.api}/status").json()["loop"]  # loop health beside a software-GL browser
        with (artifacts / "loop-misses.txt").open("a") as f:
            f.write(f"{request.node.name}: {after['deadline_misses'] - before['deadline_misses']} deadline misses "
                    f"in {after['ticks'] - before['ticks']} ticks\n")
        if os.environ.get("UMM_ARTIFACTS"):
            (REPO / "test-artifacts").mkdir(exist_ok=True)
            shutil.copy(artifacts / "loop-misses.txt", REPO / "test-artifacts" / "loop-misses.txt")


def field(page, label: str):
    """The input next to a viser label (its text inputs carry no id for the label's `for`)."""
    lab = page.locator("label").filter(has_text=re.compile(rf"^{re.escape(label)}$"))
    return lab.locator("xpath=ancestor::div[.//input][1]//input").first


def button(page, name: str):
    return page.get_by_role("button", name=name, exact=True)


def take_control(page, console: LiveServer, name: str) -> None:
    field(page, "token").fill(console.token)
    field(page, "your name").fill(name)
    button(page, "Take control").click()
    sync_api.expect(button(page, "Go")).to_be_enabled()


def release(page) -> None:
    page.get_by_role("tab", name="Operate").click()
    button(page, "Release control").click()
    sync_api.expect(button(page, "Go")).to_be_disabled()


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
    return {"x": box["x"] + box["width"] / 4, "y": box["y"] + box["height"] / 4, "width": box["width"] / 2,
            "height": box["height"] / 2}


def _state(console: LiveServer) -> dict:
    return httpx.get(f"{console.api}/state").json()


@pytest.fixture(scope="module")
def hidden_friction_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 10 s synthetic record whose pendulum joints carry 0.01 N m of Coulomb friction the model lacks."""
    from umm_engine.catalog import ActiveEffect
    from umm_engine.excitation import Excitation
    from umm_engine.synth import synthesize, to_csv

    meas, _ = synthesize([ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01})], Excitation(duration=10.0),
                         seed=11)
    path = tmp_path_factory.mktemp("lab") / "rig.csv"
    path.write_text(to_csv(meas))
    return path


# --------------------------------------------------------------------------------------------- tests
@pytest.mark.parametrize("page", [True], indirect=True, ids=["rendering"])
def test_console_renders_the_rig_and_the_plots(page, console: LiveServer, artifacts: Path) -> None:
    page.wait_for_function("document.querySelectorAll('.uplot').length >= 5")
    sync_api.expect(page.get_by_text("Control lease:")).to_be_visible()
    sync_api.expect(page.get_by_text(re.compile(r"free \(take it"))).to_be_visible()
    time.sleep(2.0)  # a few plot frames and rendered 3D frames
    _save(page.screenshot(), "console-viewer.png", artifacts)
    view = page.screenshot(clip=canvas_centre(page))
    _save(view, "console-3d-centre.png", artifacts)
    assert_not_blank(view, "the 3D canvas", min_colours=64, min_std=8.0)
    plot = page.locator(".uplot canvas").first.screenshot()
    _save(plot, "console-plot.png", artifacts)
    assert_not_blank(plot, "the first live plot", min_colours=8, min_std=4.0)
    front = httpx.get(f"{console.url}/").text  # the service's front page links the console
    assert console.console_url in front


def test_without_the_token_every_control_is_disabled(page, console: LiveServer, artifacts: Path,
                                                     hidden_friction_csv: Path) -> None:
    for name in ("Go", "Stop", "Pulse", "Switch controller", "Check stability", "Apply"):
        sync_api.expect(button(page, name)).to_be_disabled()
    for label in ("targets p_s (m)", "dwell (s)", "K_pi"):
        sync_api.expect(field(page, label)).to_be_disabled()
    sync_api.expect(button(page, "Take control")).to_be_enabled()
    field(page, "token").fill("not-the-token")
    button(page, "Take control").click()
    sync_api.expect(page.get_by_text(re.compile("wrong token"))).to_be_visible()
    sync_api.expect(button(page, "Go")).to_be_disabled()
    assert httpx.get(f"{console.api}/lease").json()["lease"] is None
    page.get_by_role("tab", name="Lab").click()
    sync_api.expect(button(page, "Upload measurement CSV")).to_be_disabled()
    page.locator("input[type=file]").set_input_files(str(hidden_friction_csv))  # around the disabled button
    sync_api.expect(page.get_by_text(re.compile("Upload refused: locked"))).to_be_visible()
    assert httpx.get(f"{console.api}/datasets").json() == []
    shoot(page, "console-locked.png", artifacts)


def _viser_frames(raw: bytes) -> list[dict]:
    """The messages of one viser frame (sizes, zstd-compressed msgpack, binary buffers)."""
    import msgspec
    import zstandard

    size, comp = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
    return msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(raw[16:16 + comp],
                                                                           max_output_size=size))["messages"]


def test_a_scripted_viewer_cannot_press_disabled_buttons(console: LiveServer) -> None:
    """Viser leaves `disabled` to the browser: a client that sends the click of a disabled button anyway
    (here a bare WebSocket client speaking viser's protocol) is refused by the console's own lease check."""
    import asyncio

    import msgspec
    import viser
    import websockets

    _no_lease(console)
    jobs_before = len(httpx.get(f"{console.api}/jobs").json())
    camera = msgspec.msgpack.encode({"type": "ViewerCameraMessage", "wxyz": [1.0, 0, 0, 0], "position": [1.0, 0.5, 1.5],
                                     "fov": 0.9, "near": 0.01, "far": 100.0, "image_height": 800, "image_width": 1280,
                                     "look_at": [0.0, 0, 0], "up_direction": [0.0, 1, 0]})

    async def scenario() -> list[str]:
        url = console.console_url.replace("http://", "ws://")
        async with websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                                      proxy=None) as ws:
            await ws.send(camera)
            buttons: dict[str, str] = {}
            deadline = time.monotonic() + 20.0
            # the Lab tab's button comes last: by then the Operate panel's clicks are wired
            while "Add effect and refit" not in buttons and time.monotonic() < deadline:
                for m in _viser_frames(await asyncio.wait_for(ws.recv(), 10.0)):
                    if m.get("type") == "GuiButtonMessage":
                        buttons[m["props"]["label"]] = m["uuid"]
                        assert m["props"]["disabled"] or m["props"]["label"] == "Take control", m["props"]
            said: list[str] = []
            for label, what in (("Go", "pick-and-place"), ("Pulse", "disturbance"), ("Stop", "stop")):
                # one at a time: viser sends only the latest content of a markdown
                await ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": buttons[label],
                                                      "updates": {"value": True}}))
                end = time.monotonic() + 5.0
                while time.monotonic() < end and not any(t.startswith(f"**{what} refused") for t in said):
                    try:
                        msgs = _viser_frames(await asyncio.wait_for(ws.recv(), 1.0))
                    except TimeoutError:
                        continue
                    said += [str(m["updates"]["_markdown"]) for m in msgs if m.get("type") == "GuiUpdateMessage"
                             and "refused" in str(m.get("updates", {}).get("_markdown", ""))]
            return said

    with ThreadPoolExecutor(1) as pool:  # Playwright's sync API runs its own event loop in this thread
        said = pool.submit(lambda: asyncio.run(scenario())).result(timeout=60)
    assert [t.split(" refused")[0] for t in said if "refused:** locked" in t] == ["**pick-and-place", "**disturbance",
                                                                                   "**stop"], said
    assert len(httpx.get(f"{console.api}/jobs").json()) == jobs_before
    assert httpx.get(f"{console.api}/state").json()["tau_d1"] == 0.0  # no disturbance pulse either


def test_pick_and_place_from_the_console_moves_the_slider(page, browser, console: LiveServer,
                                                          artifacts: Path) -> None:
    httpx.post(f"{console.api}/stop", headers=console.headers)  # no lease held yet: the token suffices
    take_control(page, console, "alice")
    viewer_ctx, viewer = _open(browser, console.console_url, render=False)  # a second browser: a viewer
    try:
        sync_api.expect(viewer.get_by_text(re.compile(r"held by alice"))).to_be_visible()
        sync_api.expect(button(viewer, "Go")).to_be_disabled()
        sync_api.expect(button(viewer, "Take control")).to_be_enabled()
    finally:
        viewer_ctx.close()  # (two software-rendered pages would slow this machine to a crawl)
    lease = httpx.get(f"{console.api}/lease").json()["lease"]
    assert lease["holder"] == "alice"
    refused = httpx.post(f"{console.api}/jobs", json={"moves": [{"target_ps": 0.0}]}, headers=console.headers)
    assert refused.status_code == 409 and "alice" in refused.json()["detail"]["message"]  # one lease for all

    field(page, "targets p_s (m)").fill("0.25, -0.2")
    button(page, "Go").click()
    sync_api.expect(page.get_by_text(re.compile(r"Job job-\d+ queued: 2 move"))).to_be_visible()
    page.evaluate(_HIDE_3D, False)  # show the 3D view for the mid-move screenshot
    shot, seen, reached = None, [], False
    deadline = time.monotonic() + 40.0
    while time.monotonic() < deadline:
        p_s = _state(console)["p_s"]
        seen.append(p_s)
        reached = reached or p_s > 0.245
        if reached and shot is None and p_s < 0.1:
            shot = page.screenshot()  # on the way from +0.25 to -0.2
        if reached and abs(p_s + 0.2) < 0.005:
            break
        time.sleep(0.05)
    assert reached and abs(seen[-1] + 0.2) < 0.005, f"the slider did not go to 0.25, then -0.2: {seen[::10]}"
    jobs = httpx.get(f"{console.api}/jobs").json()
    assert jobs[0]["name"] == "console (alice)"
    assert [m["target_ps"] for m in jobs[0]["moves"]] == [0.25, -0.2]
    assert shot is not None
    _save(shot, "console-mid-move.png", artifacts)
    if os.environ.get("UMM_CONSOLE_SHOT"):
        Path(os.environ["UMM_CONSOLE_SHOT"]).write_bytes(shot)
    page.evaluate(_HIDE_3D, True)
    release(page)
    sync_api.expect(page.get_by_text(re.compile(r"free \(take it"))).to_be_visible()
    assert httpx.get(f"{console.api}/lease").json()["lease"] is None


def test_tuning_shows_the_spectral_radius_before_apply(page, console: LiveServer, artifacts: Path) -> None:
    take_control(page, console, "tuner")
    field(page, "K_pi").fill("40, 20000")
    button(page, "Check stability").click()
    sync_api.expect(page.get_by_text(re.compile(r"unstable at \d+ of 49")).first).to_be_visible()
    sync_api.expect(page.get_by_text(re.compile(r"rho = 1\.2\d+")).first).to_be_visible()  # the modes shown
    sync_api.expect(button(page, "Apply")).to_be_disabled()
    field(page, "K_pi").fill("30, 50")
    button(page, "Check stability").click()
    sync_api.expect(page.get_by_text(re.compile(r"max closed-loop spectral radius 0\.9\d+"))).to_be_visible()
    sync_api.expect(button(page, "Apply")).to_be_enabled()
    shoot(page, "console-tuning-checked.png", artifacts)
    button(page, "Apply").click()
    sync_api.expect(page.get_by_text(re.compile(r"Applied K_pi"))).to_be_visible()
    assert httpx.get(f"{console.api}/tuning").json()["values"]["K_pi"] == [30.0, 50.0]
    release(page)


def test_uploading_a_dataset_shows_a_diagnosis_and_add_effect_refits(page, console: LiveServer, artifacts: Path,
                                                                     hidden_friction_csv: Path) -> None:
    take_control(page, console, "modeller")
    page.get_by_role("tab", name="Lab").click()
    page.locator("input[type=file]").set_input_files(str(hidden_friction_csv))
    sync_api.expect(page.get_by_text(re.compile("missing effect: pendulum_coulomb_friction")).first).to_be_visible(
        timeout=120_000)
    sync_api.expect(page.get_by_text(re.compile(r"theta_p1 \(deg\): fit"))).to_be_visible()  # measured vs model
    shoot(page, "console-lab-diagnosis.png", artifacts)
    button(page, "Add effect and refit").click()
    sync_api.expect(page.get_by_text("Diagnosis (model v1)")).to_be_visible(timeout=120_000)
    ds = httpx.get(f"{console.api}/datasets").json()[-1]["id"]
    history = httpx.get(f"{console.api}/ledger", params={"dataset": ds}).json()["history"]
    assert [h["version"] for h in history] == ["base", "v1"]
    assert history[1]["nrmse"] < 0.1 * history[0]["nrmse"]  # the error bar fell
    sync_api.expect(page.get_by_text(re.compile(r"base.*->.*v1"))).to_be_visible()
    shoot(page, "console-lab-refit.png", artifacts)
    release(page)
