"""End-to-end tests of the viewer in headless Chromium (Debian ``chromium`` driven by
Playwright; NOTES.md "Browser tests").

Open a small run log, wait for the canvas, scrub with the slider, click a detection in the 3D
scene and read the inspector's table, flip the tempering toggle and see the re-run finish,
and scrub two pages on one server independently. Screenshots go to
``test-artifacts/viewer-*.png`` and the measured times to ``test-artifacts/viewer-timings.json``.

Run as a script (``python tests/test_viewer_browser.py``) to regenerate the screenshots of
docs/viewer.md (``docs/viewer-first-view.png`` and ``docs/viewer.png``, also the README's).
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers.viewer import CHROMIUM, aim_at_detection, chromium, write_log

from bpda_slam.app.bench.viewer import VIEWPORT

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"
SPEC = "sim:aliased?frames=60&spacing=0.5"
"""Small on purpose: software WebGL (SwiftShader) is slow."""

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason="browser tests need Debian's chromium at /usr/bin/chromium (apt-get install chromium)",
)

TIMINGS: dict[str, float] = {}


def _record_timing(key: str, seconds: float) -> None:
    TIMINGS[key] = round(seconds, 3)
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "viewer-timings.json").write_text(json.dumps(TIMINGS, indent=2) + "\n")


@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_log(SPEC, tmp_path_factory.mktemp("browser") / "small.mcap")


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with chromium() as b:
        yield b


@pytest.fixture(scope="module")
def server(small_log: Path) -> Iterator[Any]:
    from bpda_slam.viewer.app import serve_log

    handle = serve_log(small_log, port=0, block=False, announce=False, prewarm=True)
    yield handle
    handle.stop()


def open_page(browser: Any, url: str) -> Any:
    """A page showing the viewer, its first frame drawn and the WebGL notice closed."""
    page = browser.new_page(viewport=VIEWPORT)
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.bpda_errors = errors  # type: ignore[attr-defined]
    page.goto(url)
    page.wait_for_selector("canvas", timeout=60_000)
    page.wait_for_selector("#bpda-readout:has-text('frame')", timeout=60_000)
    close = page.locator(".mantine-Notification-closeButton")
    if close.count():
        close.first.click()
    return page


def shown_frame(page: Any) -> int:
    text = page.locator("#bpda-readout b").first.inner_text()
    return int(re.search(r"frame (\d+)", text).group(1))  # type: ignore[union-attr]


def wait_frame(page: Any, frame: int, timeout: float = 30.0) -> None:
    page.wait_for_selector(f"#bpda-readout b:text-is('frame {frame}')", timeout=timeout * 1e3)


def scrub_to(page: Any, frame: int) -> None:
    """Move the frame slider with the keyboard (Home, then arrow keys)."""
    thumb = page.get_by_role("slider").first
    thumb.focus()
    thumb.press("Home")
    wait_frame(page, 0)
    for _ in range(frame):
        thumb.press("ArrowRight")
    wait_frame(page, frame)


def canvas_ink(page: Any) -> float:
    """Fraction of canvas pixels that are not background (white or near it)."""
    from io import BytesIO

    from PIL import Image

    png = page.locator("canvas").first.screenshot()
    img = np.asarray(Image.open(BytesIO(png)).convert("RGB"), dtype=float)
    return float(np.mean(img.min(axis=2) < 200))


def session_of(handle: Any, before: set[int]) -> Any:
    """The session of the client that connected after ``before`` (their ids)."""
    end = time.monotonic() + 30
    while time.monotonic() < end:
        new = [s for cid, s in handle.app.sessions.items() if cid not in before]
        if new:
            assert new[0].worker.idle(30)
            return new[0]
        time.sleep(0.05)
    raise TimeoutError("no new session")


def click_detection(page: Any, session: Any, frame: int, k: int) -> None:
    """Aim the browser's camera at detection ``k`` of ``frame`` and click it on the canvas."""
    z = np.asarray(session.variant.model.frame_view(frame).associations[k].position_world)
    cam = session.client.camera
    cam.position = tuple(z + np.array([0.0, -1.6, 2.4]))
    cam.look_at = tuple(z)
    time.sleep(2.0)  # let the software renderer draw the new view
    box = page.locator("canvas").first.bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)


# ----------------------------------------------------------------------------- tests


def test_open_log_first_frame_and_scrub(browser: Any, small_log: Path) -> None:
    from bpda_slam.viewer.app import serve_log

    t0 = time.perf_counter()
    handle = serve_log(small_log, port=0, block=False, announce=False, prewarm=False)
    try:
        page = open_page(browser, handle.url)
        first = time.perf_counter() - t0
        _record_timing("first_frame_s", first)
        assert shown_frame(page) == 59  # a finished log opens on its last frame
        assert first < 20  # acceptance target 5 s, measured in docs/viewer.md
        page.wait_for_function("() => document.querySelector('canvas') !== null", timeout=10_000)
        # A blank canvas has no ink; this small world's first view (the robot's
        # neighbourhood, the ground truth drawn pale) covers about 0.7% of the canvas.
        end = time.monotonic() + 15  # a software-rendered canvas may lag the panel
        while (ink := canvas_ink(page)) <= 0.002 and time.monotonic() < end:
            time.sleep(0.3)
        assert ink > 0.002, f"the scene is not drawn (ink {ink:.4f})"
        page.screenshot(path=str(ARTIFACTS / "viewer-open.png"))
        scrub_to(page, 7)
        assert page.get_by_role("slider").first.get_attribute("aria-valuenow") == "7"
        # drag the thumb to the middle of the track
        thumb = page.get_by_role("slider").first
        tb = thumb.bounding_box()
        track = page.locator(".mantine-Slider-track").first.bounding_box()
        page.mouse.move(tb["x"] + tb["width"] / 2, tb["y"] + tb["height"] / 2)
        page.mouse.down()
        page.mouse.move(track["x"] + 0.5 * track["width"], tb["y"] + tb["height"] / 2, steps=8)
        page.mouse.up()
        page.wait_for_function(
            "() => !document.querySelector('#bpda-readout b').innerText.includes('frame 7')",
            timeout=20_000,
        )
        assert 20 <= shown_frame(page) <= 40
        page.screenshot(path=str(ARTIFACTS / "viewer-scrub.png"))
        assert not [e for e in page.bpda_errors if "batched" in e.lower()]
    finally:
        handle.stop()


def test_click_detection_shows_its_association(browser: Any, server: Any) -> None:
    before = set(server.app.sessions)
    page = open_page(browser, server.url)
    session = session_of(server, before)
    model = session.variant.model
    frame = model.ambiguous_frames()[len(model.ambiguous_frames()) // 2]
    scrub_to(page, frame)
    recs = model.frame_view(frame).associations
    k = next(i for i, r in enumerate(recs) if r.ambiguous)
    click_detection(page, session, frame, k)
    table = page.wait_for_selector("#bpda-assoc-table", timeout=30_000)
    text = table.inner_text()
    for column in ("hypothesis", "D²", "CRP prior", "posterior", "tempered"):
        assert column in text
    rows = table.query_selector_all("tbody tr")
    assert len(rows) == len(recs[k].candidates)
    head = page.locator("#bpda-assoc").inner_text()
    assert f"Frame {frame} · detection #{recs[k].index}" in head
    assert "tempered: yes" in head and ("right" in head or "wrong" in head)
    assert session.selection == (frame, recs[k].index)
    page.screenshot(path=str(ARTIFACTS / "viewer-inspector.png"))
    page.close()


def test_tempering_toggle_reruns_and_shows_the_difference(browser: Any, server: Any) -> None:
    before = set(server.app.sessions)
    page = open_page(browser, server.url)
    session = session_of(server, before)
    page.get_by_role("tab", name="Re-run").click()
    box = page.get_by_label("Tempering")
    assert box.is_checked()
    t0 = time.perf_counter()
    box.click()
    page.wait_for_selector("#bpda-rerun:has-text('finished')", timeout=120_000)
    took = time.perf_counter() - t0
    _record_timing("rerun_small_s", took)
    metrics = page.locator("#bpda-metrics").inner_text()
    assert "previous" in metrics and "tempering off" in metrics and "ATE RMSE" in metrics
    assert session.ghost is not None and session.variant.status == "finished"
    assert took < 60
    page.wait_for_selector("#bpda-status:has-text('re-run')")
    page.screenshot(path=str(ARTIFACTS / "viewer-rerun.png"))
    page.get_by_role("tab", name="Plots").click()
    page.wait_for_selector("text=Entropy of the decisions", timeout=30_000)
    time.sleep(1.0)
    page.screenshot(path=str(ARTIFACTS / "viewer-plots.png"))
    page.close()


def test_two_pages_scrub_independently(browser: Any, server: Any) -> None:
    before = set(server.app.sessions)
    a = open_page(browser, server.url)
    sa = session_of(server, before)
    b = open_page(browser, server.url)
    sb = session_of(server, before | {sa.client.client_id})
    scrub_to(a, 11)
    scrub_to(b, 4)
    assert shown_frame(a) == 11 and shown_frame(b) == 4
    assert sa.worker.drawn == 11 and sb.worker.drawn == 4
    a.screenshot(path=str(ARTIFACTS / "viewer-two-pages-a.png"))
    b.screenshot(path=str(ARTIFACTS / "viewer-two-pages-b.png"))
    a.close()
    b.close()


# ----------------------------------------------------------------------------- docs


def _docs_page(b: Any, handle: Any) -> tuple[Any, Any]:
    """A 1600x1000 page on ``handle``'s viewer, everything built and drawn."""
    page = b.new_page(viewport={"width": 1600, "height": 1000})
    before = set(handle.app.sessions)
    page.goto(handle.url)
    page.wait_for_selector("#bpda-readout:has-text('frame')", timeout=60_000)
    close = page.locator(".mantine-Notification-closeButton")
    if close.count():
        close.first.click()
    s = session_of(handle, before)
    assert s.ready.wait(60)
    return page, s


def make_docs_screenshots(docs: Path = ROOT / "docs") -> list[Path]:
    """Regenerate the screenshots of docs/viewer.md: ``viewer-first-view.png``, the first
    view of ``sim:office`` at the default camera, and ``viewer.png`` (also the README's),
    an ambiguous decision inspected on a noisier office."""
    import tempfile

    from bpda_slam.viewer.app import serve_log

    first, inspected = docs / "viewer-first-view.png", docs / "viewer.png"
    with tempfile.TemporaryDirectory() as tmp, chromium() as b:
        log = write_log("sim:office", Path(tmp) / "office.mcap")
        handle = serve_log(log, port=0, block=False, announce=False, prewarm=False)
        try:
            page, _ = _docs_page(b, handle)
            time.sleep(10.0)  # the software renderer draws the frame and the ground truth
            page.screenshot(path=str(first))
            page.close()
        finally:
            handle.stop()
        log = write_log("sim:office?frames=400&detection_noise=1.5", Path(tmp) / "noisy.mcap")
        handle = serve_log(log, port=0, block=False, announce=False, prewarm=False)
        try:
            page, s = _docs_page(b, handle)
            handle.model.wait_indexed(60)
            best = handle.model.index.ambiguous_sorted("entropy")
            rec = next((r for r in best if len(r.candidates) >= 3), best[0])
            s.worker.post(lambda: s._select((rec.frame, rec.index)))
            assert s.worker.idle(30)
            z = np.asarray(rec.position_world)
            pose = handle.model.frame_view(rec.frame).T_world_body[:3, 3]
            aim_at_detection(s.client, z, pose)
            time.sleep(8.0)
            page.screenshot(path=str(inspected))
        finally:
            handle.stop()
    return [first, inspected]


if __name__ == "__main__":
    print(*make_docs_screenshots(), sep="\n")


def test_bench_viewer_measures_a_log(small_log: Path, tmp_path: Path) -> None:
    """``bpda-slam bench-viewer``: a fresh ``bpda-slam view`` process to the first frame in a
    fresh browser, scrubs and a re-run, written as JSON."""
    import subprocess
    import sys

    out = tmp_path / "viewer-bench.json"
    cmd = [sys.executable, "-m", "bpda_slam.app.cli", "bench-viewer", str(small_log)]
    res = subprocess.run(
        [*cmd, "--reps", "1", "--scrubs", "20", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )  # its own process: Playwright's sync API does not nest with this module's browser
    assert res.returncode == 0, res.stdout + res.stderr
    result = json.loads(out.read_text())
    assert result["frames"] == 60
    assert len(result["first_frame_s"]) == 1 and 0 < result["first_frame_s"][0] < 60
    assert len(result["whole_log_s"]) == 1
    assert result["first_frame_s"][0] <= result["whole_log_s"][0] < 60
    assert result["scrub_ms"]["n"] == 20 and 0 < result["scrub_ms"]["p95"] < 1000
    assert len(result["rerun_s"]) == 1 and 0 < result["rerun_s"][0] < 120
    assert "first frame after `bpda-slam view`" in res.stdout
    assert "whole log in, its last frame shown" in res.stdout
    _record_timing("bench_first_frame_s", result["first_frame_s"][0])
