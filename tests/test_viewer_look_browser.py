"""How the viewer looks at first sight, measured in headless Chromium (NOTES.md "Browser
tests"; docs/viewer.md "Camera"): the landmark ellipsoids of ``sim:office`` at the default
camera are at least 8 pixels across on the screen, the slider's end label is clear of the
thumb, the error plot's top y-axis label is not cut, the camera follows the robot until the
user drags it, and the M and F keys.

The landmarks are measured on the rendered canvas: two screenshots that differ only in the
landmark layer give the pixels the ellipsoids cover, and each confirmed landmark's centre is
projected with the camera the browser reports (position, orientation, field of view, canvas
size); its size is the run of covered pixels through that centre, across and down.
Screenshots and the measured sizes go to ``test-artifacts/``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers.viewer import CHROMIUM, chromium, write_log
from test_viewer_browser import ARTIFACTS, session_of

OFFICE = "sim:office"
"""The default world, whole: the acceptance is about its first view."""
MIN_PIXELS = 8.0
DOCS_VIEWPORT = {"width": 1600, "height": 1000}

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason="browser tests need Debian's chromium at /usr/bin/chromium (apt-get install chromium)",
)


@pytest.fixture(scope="module")
def office_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_log(OFFICE, tmp_path_factory.mktemp("look") / "office.mcap")


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with chromium() as b:
        yield b


@pytest.fixture(scope="module")
def office(office_log: Path) -> Iterator[Any]:
    from bpda_slam.viewer.app import serve_log

    handle = serve_log(office_log, port=0, block=False, announce=False, prewarm=False)
    yield handle
    handle.stop()


def _open(browser: Any, handle: Any) -> tuple[Any, Any]:
    before = set(handle.app.sessions)
    page = browser.new_page(viewport=DOCS_VIEWPORT)
    page.goto(handle.url)
    page.wait_for_selector("canvas", timeout=60_000)
    page.wait_for_selector("#bpda-readout:has-text('frame')", timeout=60_000)
    close = page.locator(".mantine-Notification-closeButton")
    if close.count():
        close.first.click()
    s = session_of(handle, before)
    assert s.ready.wait(60), "the session did not finish building"
    assert s.worker.idle(30)
    return page, s


def canvas_rgb(page: Any) -> np.ndarray:
    from PIL import Image

    png = page.locator("canvas").first.screenshot()
    return np.asarray(Image.open(BytesIO(png)).convert("RGB"), dtype=np.int16)


def settled_canvas(page: Any, timeout: float = 40.0) -> np.ndarray:
    """The canvas once two screenshots a second apart agree (software WebGL lags)."""
    prev = canvas_rgb(page)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        time.sleep(1.0)
        cur = canvas_rgb(page)
        if cur.shape == prev.shape and np.abs(cur - prev).max() <= 2:
            return cur
        prev = cur
    return prev


def project_with_client_camera(s: Any, points: np.ndarray) -> np.ndarray:
    """Pixel coordinates ``(N, 2)`` and depth of ``points`` with the camera the browser
    reported: viser's ``wxyz`` is R_world_camera in OpenCV axes (x right, y down, z ahead)."""
    cam = s.client.camera
    w, x, y, z = (float(v) for v in cam.wxyz)
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    pc = (np.asarray(points, dtype=float) - np.asarray(cam.position)) @ R  # R^T (p - t)
    f = 0.5 * cam.image_height / np.tan(0.5 * cam.fov)
    u = f * pc[:, 0] / pc[:, 2] + 0.5 * cam.image_width
    v = f * pc[:, 1] / pc[:, 2] + 0.5 * cam.image_height
    return np.stack([u, v, pc[:, 2]], axis=1)


def _run(mask: np.ndarray, r: int, c: int, axis: int) -> int:
    """Length of the run of True through ``(r, c)`` along ``axis`` (1: across, 0: down)."""
    line = mask[r, :] if axis == 1 else mask[:, c]
    i = c if axis == 1 else r
    lo = i
    while lo > 0 and line[lo - 1]:
        lo -= 1
    hi = i
    while hi < len(line) - 1 and line[hi + 1]:
        hi += 1
    return hi - lo + 1


def _set_layers(s: Any, **flags: bool) -> None:
    from bpda_slam.viewer.scene import LayerFlags

    def job() -> None:
        s.layers.set_flags(LayerFlags(**flags))
        s.worker.invalidate()

    s.worker.post(job)
    assert s.worker.idle(30)


def measure_landmarks(page: Any, s: Any) -> dict[str, Any]:
    """On-screen diameters (pixels) of the confirmed landmarks in view, from the canvas."""
    from bpda_slam.core.types import LandmarkStatus

    only = dict(
        ground_truth=False,
        trajectory=False,
        tentative=False,
        detections=False,
        ghost=False,
        closures=False,
    )
    _set_layers(s, landmarks=True, **only)
    with_lms = settled_canvas(page)
    _set_layers(s, landmarks=False, **only)
    without = settled_canvas(page)
    _set_layers(s, **{k: True for k in (*only, "landmarks")})
    cam = s.client.camera
    assert with_lms.shape[:2] == (cam.image_height, cam.image_width)
    mask = np.abs(with_lms - without).max(axis=2) > 6
    view = s.last_view
    states = [st for st in view.landmarks.values() if st.status is LandmarkStatus.CONFIRMED]
    uvz = project_with_client_camera(s, np.array([st.mean for st in states]))
    h, w = mask.shape
    sizes, missing = [], 0
    for u, v, z in uvz:
        if z <= 0 or not (15 <= u < w - 15 and 15 <= v < h - 15):
            continue  # behind the camera or at the edge of the image
        r, c = round(v), round(u)
        hit = mask[r - 1 : r + 2, c - 1 : c + 2]
        if not hit.any():
            missing += 1
            continue
        dr, dc = np.argwhere(hit)[0] - 1
        sizes.append(min(_run(mask, r + dr, c + dc, 1), _run(mask, r + dr, c + dc, 0)))
    return {
        "in_view": len(sizes) + missing,
        "measured": len(sizes),
        "not_found_at_centre": missing,
        "min_px": int(min(sizes)) if sizes else None,
        "median_px": float(np.median(sizes)) if sizes else None,
        "covered_fraction": float(mask.mean()),
        "frame": int(view.shown),
    }


# ----------------------------------------------------------------------------- tests


def test_first_view_of_office_shows_landmarks_at_least_8_px(browser: Any, office: Any) -> None:
    page, s = _open(browser, office)
    assert s.last_view.shown == office.model.num_frames() - 1  # a log opens on its last frame
    settled_canvas(page)
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "viewer-first-view-office.png"))
    m = measure_landmarks(page, s)
    (ARTIFACTS / "viewer-landmark-pixels.json").write_text(json.dumps(m, indent=2) + "\n")
    print("landmark sizes on screen:", m)
    assert m["in_view"] >= 10, m  # the view shows a neighbourhood with landmarks in it
    assert m["not_found_at_centre"] == 0, m  # every one in view is drawn where it should be
    assert m["min_px"] >= MIN_PIXELS, m
    page.close()


def test_slider_end_label_is_clear_of_the_thumb(browser: Any, office: Any) -> None:
    page, _ = _open(browser, office)
    last = office.model.num_frames() - 1
    assert page.get_by_role("slider").first.get_attribute("aria-valuenow") == str(last)
    boxes = page.evaluate(
        """() => {
          const b = e => { const r = e.getBoundingClientRect();
                           return [r.left, r.top, r.right, r.bottom, e.innerText]; };
          return {thumb: b(document.querySelector('.mantine-Slider-thumb')),
                  labels: [...document.querySelectorAll('.mantine-Slider-markLabel')].map(b)};
        }"""
    )
    t = boxes["thumb"]
    end = next(lab for lab in boxes["labels"] if lab[4] == str(last))
    overlap_x = min(t[2], end[2]) - max(t[0], end[0])
    overlap_y = min(t[3], end[3]) - max(t[1], end[1])
    assert not (overlap_x > 0 and overlap_y > 0), f"thumb {t} covers the end label {end}"
    page.close()


def test_error_plot_top_label_is_not_cut(browser: Any, office: Any) -> None:
    """uPlot draws its axis labels on its canvas: the top y label needs rows above the
    chart's top edge, so nothing of it may touch the canvas's top rows."""
    from PIL import Image

    page, _ = _open(browser, office)
    page.get_by_role("tab", name="Plots").click()
    page.wait_for_selector("text=Position error of the online estimate", timeout=30_000)
    time.sleep(3.0)
    chart = page.locator(".uplot").first
    canvas = chart.locator("canvas").first
    over = chart.locator(".u-over").first.bounding_box()
    cb = canvas.bounding_box()
    img = np.asarray(Image.open(BytesIO(canvas.screenshot())).convert("L"), dtype=float)
    scale = img.shape[1] / cb["width"]
    axis = img[:, : int((over["x"] - cb["x"]) * scale)]  # the y axis' labels, left of the chart
    assert axis.shape[1] > 10
    assert (axis < 200).any(), "no y-axis labels found"
    top = axis[: int(2 * scale)]
    assert not (top < 200).any(), "the top y-axis label touches the canvas's top edge (cut)"
    page.close()


def _wait(predicate: Any, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while not predicate() and time.monotonic() < end:
        time.sleep(0.1)
    return bool(predicate())


def _drag(page: Any, button: str, dx: float, dy: float) -> None:
    box = page.locator("canvas").first.bounding_box()
    cx, cy = box["x"] + 0.5 * box["width"], box["y"] + 0.5 * box["height"]
    page.mouse.move(cx, cy)
    page.mouse.down(button=button)
    page.mouse.move(cx + dx, cy + dy, steps=10)
    page.mouse.up(button=button)


def test_the_camera_follows_until_dragged_away_and_the_keys(browser: Any, office: Any) -> None:
    """In a real browser: the viewer's own moves (and viser's arrow keys, which rotate the
    camera as they scrub the slider) keep following; an orbit keeps following; a pan stops
    it, and then scrubbing leaves the camera alone; M and F."""
    from bpda_slam.viewer.camera import CameraMode

    page, s = _open(browser, office)

    def on_robot() -> bool:
        robot = s.variant.model.frame_view(s.last_view.shown).T_world_body[:3, 3]
        look = np.asarray(s.client.camera.look_at)
        return bool(np.linalg.norm((look - robot)[:2]) < 0.05 * s._radius)

    thumb = page.get_by_role("slider").first
    thumb.focus()
    for _ in range(8):
        thumb.press("ArrowLeft")
    assert _wait(lambda: s.last_view.shown == office.model.num_frames() - 9, 30)
    time.sleep(2.0)
    assert s.worker.idle(30)
    assert s.director.mode is CameraMode.FOLLOW, "the viewer's own moves taken for the user's"
    assert on_robot()
    page.keyboard.press("m")  # the whole map
    assert _wait(lambda: s.director.mode is CameraMode.MAP)
    page.keyboard.press("f")
    assert _wait(lambda: s.director.mode is CameraMode.FOLLOW)
    _drag(page, "left", 150, 40)  # orbit around the robot
    time.sleep(2.0)
    assert s.director.mode is CameraMode.FOLLOW
    thumb.focus()
    thumb.press("ArrowLeft")
    assert _wait(lambda: s.last_view.shown == office.model.num_frames() - 10, 30)
    assert s.worker.idle(30)
    assert _wait(on_robot) and s.director.mode is CameraMode.FOLLOW
    _drag(page, "right", 200, 60)  # pan away
    assert _wait(lambda: s.director.mode is CameraMode.USER)
    time.sleep(1.0)
    commanded = s.director.last
    thumb.focus()
    thumb.press("ArrowLeft")
    assert _wait(lambda: s.last_view.shown == office.model.num_frames() - 11, 30)
    time.sleep(1.0)
    assert s.worker.idle(30)
    assert s.director.last is commanded  # the viewer left the user's camera alone
    assert s.director.mode is CameraMode.USER
    assert not s.errors
    page.close()
