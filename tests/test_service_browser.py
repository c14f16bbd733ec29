"""The service's index page in headless Chromium (Debian ``chromium`` driven by Playwright;
NOTES.md "Browser tests") against a real ``bpda-slam serve``: start a run from the form, watch
its progress bar move, see its metrics, open its log in the viewer (a second tab on the viewer
port showing that run), and see a bad request's error on the page. Screenshots go to
``test-artifacts/service-*.png``."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from helpers.service import ServiceProcess

from bpda_slam.app.bench.viewer import CHROMIUM_FLAGS

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = Path("/usr/bin/chromium")
FLAGS = list(CHROMIUM_FLAGS)  # NOTES.md, shared with the viewer's tests and bench-viewer
# long enough (a few seconds even on a quiet machine) for the 1 s poll to see it mid-way
RUN_SPEC = "sim:aliased?frames=600&spacing=0.5"
"""Small on purpose: software WebGL (SwiftShader) is slow."""

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason="browser tests need Debian's chromium at /usr/bin/chromium (apt-get install chromium)",
)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    from bpda_slam.app.run import build_config, run

    logs = tmp_path_factory.mktemp("service-browser") / "logs"
    logs.mkdir()
    run("sim:aliased?frames=30&spacing=0.5", build_config(), log=logs / "small.mcap")
    proc = ServiceProcess(logs, max_runs=1, open_latest=False)
    with proc:
        yield proc
    # stopped: nothing the page made the server do left a traceback or warning behind
    assert not proc.problems(), "server stderr:\n" + proc.output(80)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright  # a dev dependency: fail loudly if absent

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS)
        yield b
        b.close()


def test_index_page_starts_a_run_and_opens_it_in_the_viewer(
    browser: Any, server: ServiceProcess
) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    context = browser.new_context(viewport={"width": 1400, "height": 900})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(server.url + "/")
    page.wait_for_selector('[id="log-small.mcap"]', timeout=30_000)
    page.wait_for_selector("#run-strategy option[value='bpda-gmm']", state="attached")
    page.wait_for_selector("#health:has-text('logs: 1')", timeout=15_000)

    # a bad request shows what is wrong
    page.fill("#run-dataset", "sim:nowhere")
    page.click("#run-start")
    page.wait_for_selector("#run-message:has-text('unknown dataset')", timeout=15_000)

    # start a run and watch its progress
    page.fill("#run-dataset", RUN_SPEC)
    page.select_option("#run-strategy", "bpda-gmm")
    page.fill("#run-overrides", "frontend.alpha=2")
    page.click("#run-start")
    page.wait_for_selector("#run-message:has-text('started run')", timeout=15_000)
    row = page.locator("#runs tbody tr").first
    run_id = row.get_attribute("id").removeprefix("run-")
    seen: list[tuple[str, float, float]] = []
    end = time.monotonic() + 180
    while time.monotonic() < end:
        r = page.locator(f'[id="run-{run_id}"]')
        state = r.get_attribute("data-state")
        bar = r.locator("progress")
        seen.append((state, float(bar.get_attribute("value")), float(bar.get_attribute("max"))))
        if state in ("done", "failed", "cancelled"):
            break
        time.sleep(0.25)
    assert seen[-1][0] == "done", seen[-1]
    assert any(s == "running" and 0 < v < m for s, v, m in seen), f"no progress shown: {seen}"
    assert seen[-1][1] == seen[-1][2] == 600
    status = httpx.get(f"{server.url}/api/runs/{run_id}").json()
    assert status["overrides"] == {"frontend.alpha": 2}
    cells = page.locator(f'[id="run-{run_id}"] td.num').all_inner_texts()
    assert len(cells) == 3 and all(c not in ("", "–") for c in cells), cells
    log_name = status["log"]
    page.wait_for_selector(f'[id="log-{log_name}"]', timeout=15_000)  # listed once done
    page.wait_for_selector("#health:has-text('logs: 2')", timeout=15_000)
    page.screenshot(path=str(ARTIFACTS / "service-index.png"), full_page=True)

    # open it in the viewer: a second tab on the viewer port shows this run
    with context.expect_page(timeout=120_000) as new_tab:
        page.locator(f'[id="run-{run_id}"] button.open').click()
    viewer = new_tab.value
    viewer.wait_for_url(f"**:{server.viewer_port}/**", timeout=120_000)
    viewer.wait_for_selector("canvas", timeout=90_000)
    viewer.wait_for_selector("#bpda-status:has-text('600 frames, finished')", timeout=90_000)
    text = viewer.inner_text("#bpda-status")
    assert "bpda-gmm on sim:aliased" in text and "frames=600" in text, text
    assert httpx.get(f"{server.url}/api/viewer").json()["log"] == log_name
    page.wait_for_selector("#viewer-link:not([hidden])")
    assert f":{server.viewer_port}/" in (page.get_attribute("#viewer-link", "href") or "")
    viewer.screenshot(path=str(ARTIFACTS / "service-viewer.png"))
    assert not errors, errors
    context.close()
