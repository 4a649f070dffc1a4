"""End to end in a real browser: headless Chromium loads the demo page from a live server,
uploads a rendered frame and its KITTI calib file, and gets the drawing and the timings.

Needs Debian's ``chromium`` and ``chromium-driver`` (.ci/run installs them) and a model (the
default one, or ``MONOPAIR_TEST_MODEL``); skips saying which is missing. Screenshots go to
``test-artifacts/``.
"""

from __future__ import annotations

import json
import os
import re
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from models.runtime import DEFAULT_MODEL

REPO = Path(__file__).resolve().parents[1]
ARTIFACTS = REPO / "test-artifacts"
CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--window-size=1400,1400",
)
RESULT_TIMEOUT_S = 120  # two detections and a drawing on a shared 2-core machine

webdriver = pytest.importorskip("selenium.webdriver", reason="selenium not installed")
if not CHROMIUM.is_file() or not CHROMEDRIVER.is_file():
    pytest.skip(
        f"headless browser test needs {CHROMIUM} and {CHROMEDRIVER} "
        "(apt-get install -y chromium chromium-driver)",
        allow_module_level=True,
    )

from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402


@pytest.fixture(scope="module")
def model_path() -> Path:
    path = Path(os.environ.get("MONOPAIR_TEST_MODEL", DEFAULT_MODEL))
    if not path.is_file():
        pytest.skip(f"model {path} not found (set MONOPAIR_TEST_MODEL to an ONNX export)")
    return path


@pytest.fixture(scope="module")
def frame(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A rendered KITTI-layout frame (PNG) and its calib file."""
    from monopair.cli import main

    root = tmp_path_factory.mktemp("browser_frames")
    assert main(["synth", str(root), "--frames", "1", "--seed", "4", "--workers", "1"]) == 0
    image = next((root / "training" / "image_2").glob("*.png"))
    return image, root / "training" / "calib" / f"{image.stem}.txt"


@pytest.fixture(scope="module")
def server(model_path: Path) -> Iterator[str]:
    """uvicorn serving ``service.app.create_app`` on a free loopback port; yields its URL."""
    import uvicorn

    from service import ServiceSettings, create_app

    settings = ServiceSettings(model_path=model_path, workers=1, intra_op_threads=1, warmup_runs=1)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    url = f"http://127.0.0.1:{sock.getsockname()[1]}"
    uv = uvicorn.Server(uvicorn.Config(create_app(settings), log_level="warning"))
    thread = threading.Thread(target=uv.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 90
        while True:
            assert time.monotonic() < deadline, "the service never became ready"
            try:
                if httpx.get(url + "/readyz", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        yield url
    finally:
        uv.should_exit = True
        thread.join(30)
        sock.close()


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[webdriver.Chrome]:
    """Headless Chromium driven through the distribution's chromedriver (nothing downloaded)."""
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium_profile')}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    service = webdriver.ChromeService(executable_path=str(CHROMEDRIVER))
    driver = webdriver.Chrome(options=options, service=service)
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()


def screenshot(driver: webdriver.Chrome, name: str) -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    driver.save_screenshot(str(path))
    return path


def status_text(driver: webdriver.Chrome) -> tuple[str, bool]:
    element = driver.find_element(By.ID, "status")
    return element.text, "error" in (element.get_attribute("class") or "")


def wait_for_drawing(driver: webdriver.Chrome) -> None:
    """Until the drawing has loaded, or the page reports an error (which fails the test)."""
    loaded = (
        "const img = document.getElementById('drawing');"
        "return img.style.display === 'block' && img.complete && img.naturalWidth > 0;"
    )

    def done(d: webdriver.Chrome) -> bool:
        text, is_error = status_text(d)
        if is_error:
            raise AssertionError(f"the page reports an error: {text}")
        return bool(d.execute_script(loaded))

    WebDriverWait(driver, RESULT_TIMEOUT_S, poll_frequency=0.2).until(done)


def drawing_pixel(driver: webdriver.Chrome, x: int, y: int) -> list[int]:
    """RGB of the drawing's pixel (x, y), read back through a canvas."""
    script = """
        const img = document.getElementById('drawing');
        const canvas = document.createElement('canvas');
        canvas.width = img.naturalWidth; canvas.height = img.naturalHeight;
        const ctx = canvas.getContext('2d');
        ctx.drawImage(img, 0, 0);
        return Array.from(ctx.getImageData(arguments[0], arguments[1], 1, 1).data).slice(0, 3);
    """
    return [int(v) for v in driver.execute_script(script, x, y)]


def count_colored(driver: webdriver.Chrome, width: int, height: int, colors: list) -> int:
    """Pixels of the drawing's image panel (x < width, y < height) within 30 of a colour."""
    script = """
        const [width, height, colors] = arguments;
        const img = document.getElementById('drawing');
        const canvas = document.createElement('canvas');
        canvas.width = img.naturalWidth; canvas.height = img.naturalHeight;
        const ctx = canvas.getContext('2d');
        ctx.drawImage(img, 0, 0);
        const data = ctx.getImageData(0, 0, width, height).data;
        let count = 0;
        for (let k = 0; k < data.length; k += 4) {
            for (const [r, g, b] of colors) {
                if (Math.max(Math.abs(data[k] - r), Math.abs(data[k + 1] - g),
                             Math.abs(data[k + 2] - b)) <= 30) { count++; break; }
            }
        }
        return count;
    """
    return int(driver.execute_script(script, width, height, colors))


def page_errors(driver: webdriver.Chrome) -> list[str]:
    """Severe browser console entries (a missing favicon is not the page's fault)."""
    return [
        e["message"]
        for e in driver.get_log("browser")
        if e["level"] == "SEVERE" and "favicon.ico" not in e["message"]
    ]


def test_upload_a_frame_and_see_the_drawing_and_the_timings(
    browser: webdriver.Chrome, server: str, frame: tuple[Path, Path]
) -> None:
    import cv2
    import numpy as np

    from viz.draw import BEV_BACKGROUND, CLASS_COLORS, render_layout

    image_path, calib_path = frame
    original = cv2.cvtColor(cv2.imread(str(image_path)), cv2.COLOR_BGR2RGB).astype(int)
    height, width = original.shape[:2]
    colors = [list(c) for c in CLASS_COLORS.values()]
    browser.get(server + "/")
    assert "monopair" in browser.title
    try:
        browser.find_element(By.ID, "image").send_keys(str(image_path))
        browser.find_element(By.ID, "calib").send_keys(str(calib_path))
        score = browser.find_element(By.ID, "score")
        score.clear()
        score.send_keys("0")  # every model then answers its top-K boxes, trained or not
        browser.find_element(By.CSS_SELECTOR, "button[type=submit]").click()
        wait_for_drawing(browser)
    finally:
        shot = screenshot(browser, "browser_demo")
    assert shot.stat().st_size > 10_000

    # the drawing: the image beside the bird's-eye view, at the size viz.draw lays out
    drawing = browser.find_element(By.ID, "drawing")
    assert drawing.is_displayed()
    natural = browser.execute_script(
        "const i = arguments[0]; return [i.naturalWidth, i.naturalHeight];", drawing
    )
    layout = render_layout((width, height))
    assert tuple(natural) == layout.size
    bev_w = layout.bev.size[0]
    corner = drawing_pixel(browser, width + bev_w - 3, 3)  # BEV top-right: background only
    assert all(abs(a - b) <= 2 for a, b in zip(corner, BEV_BACKGROUND, strict=True)), corner
    # boxes were drawn on the image: far more class-coloured pixels than the frame has
    in_frame = sum(int((np.abs(original - np.array(c)).max(axis=-1) <= 30).sum()) for c in colors)
    assert count_colored(browser, width, height, colors) > in_frame + 1000

    # the stage timings table, with the pipeline's stages and positive numbers
    rows = browser.find_elements(By.CSS_SELECTOR, "#timings tr")
    cells = [[td.text for td in r.find_elements(By.TAG_NAME, "td")] for r in rows]
    timings = {c[0]: float(c[1]) for c in cells if len(c) == 2}
    assert {"preprocess", "inference", "head_decode", "pair_solve", "total"} <= set(timings)
    assert timings["total"] > 0 and timings["inference"] > 0
    assert timings["total"] >= timings["inference"]

    # the JSON answer agrees with the status line
    body = json.loads(browser.find_element(By.ID, "json").text)
    text, is_error = status_text(browser)
    assert not is_error
    match = re.match(r"(\d+) detections, (\d+) pairs", text)
    assert match, text
    assert int(match.group(1)) == len(body["detections"])
    assert int(match.group(2)) == len(body["pairs"])
    assert page_errors(browser) == []


def test_missing_intrinsics_are_reported_on_the_page(
    browser: webdriver.Chrome, server: str, frame: tuple[Path, Path]
) -> None:
    browser.get(server + "/")
    browser.find_element(By.ID, "image").send_keys(str(frame[0]))
    browser.find_element(By.CSS_SELECTOR, "button[type=submit]").click()
    WebDriverWait(browser, 10).until(lambda d: status_text(d)[1])
    text, _ = status_text(browser)
    assert "calib" in text
    assert not browser.find_element(By.ID, "drawing").is_displayed()
    screenshot(browser, "browser_missing_calib")


def test_sample_button_detects_and_draws_the_latency_bar(
    browser: webdriver.Chrome, server: str
) -> None:
    """One click: the shipped sample and its camera are sent, the drawing and the per-stage
    latency bar come back."""
    browser.get(server + "/")
    browser.find_element(By.ID, "sample").click()
    try:
        wait_for_drawing(browser)
    finally:
        screenshot(browser, "browser_sample")
    widths = browser.execute_script(
        "return [...document.querySelectorAll('#latency-bar .stage')]"
        ".map(d => d.getBoundingClientRect().width);"
    )
    assert len(widths) >= 4 and sum(widths) > 100
    legend = browser.find_element(By.ID, "latency-legend").text
    assert "inference" in legend and "pair_solve" in legend
    assert page_errors(browser) == []


def test_stream_mode_answers_frames_charts_latency_and_counts_drops(
    browser: webdriver.Chrome,
    server: str,
    frame: tuple[Path, Path],
    tmp_path: Path,
) -> None:
    """Several images over WS /v1/stream faster than the service answers: annotated frames
    come back, the latency chart is drawn, and every frame is either answered or dropped."""
    import shutil

    image_path, calib_path = frame
    copies = []
    for k in range(3):
        copies.append(tmp_path / f"frame{k}.png")
        shutil.copyfile(image_path, copies[-1])
    total = 40
    browser.get(server + "/")
    browser.find_element(By.ID, "calib").send_keys(str(calib_path))
    browser.find_element(By.ID, "stream-files").send_keys("\n".join(str(p) for p in copies))
    for field, value in (("stream-fps", "30"), ("stream-count", str(total)), ("score", "0")):
        element = browser.find_element(By.ID, field)
        element.clear()
        element.send_keys(value)
    browser.find_element(By.ID, "stream-start").click()
    try:
        WebDriverWait(browser, RESULT_TIMEOUT_S, poll_frequency=0.3).until(
            lambda d: (
                d.find_element(By.ID, "stream-state").text in ("done", "stopped")
                or d.find_element(By.ID, "stream-state").text.startswith("closed")
            )
        )
    finally:
        screenshot(browser, "browser_stream")
    assert browser.find_element(By.ID, "stream-state").text == "done"

    def counter(name: str) -> int:
        return int(browser.find_element(By.ID, f"stream-{name}").text.split()[-1])

    answered, dropped = counter("answered"), counter("dropped")
    assert counter("sent") == total and answered + dropped == total
    assert answered > 0 and dropped > 0, (answered, dropped)
    points = browser.execute_script(
        "return Number(document.getElementById('stream-chart').dataset.points);"
    )
    assert points == min(answered, 60)
    drawn = browser.execute_script(
        "const c = document.getElementById('stream-frame');"
        "const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
        "let n = 0; for (let k = 0; k < d.length; k += 4) if (d[k] + d[k+1] + d[k+2] > 0) n++;"
        "return [c.width, n];"
    )
    assert drawn[0] == 1242 and drawn[1] > 100_000  # the frame itself, boxes drawn on it
    assert page_errors(browser) == []
