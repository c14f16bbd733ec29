"""Two run logs side by side from the service (``POST /api/viewer/pair``, docs/viewer.md
"Two runs side by side") against a real ``bpda-slam serve`` process: a pair of the same
inputs opens in the viewer process, a pair of different inputs is refused with a 409 naming
both logs (and the pair shown before stays), unknown or malformed requests are 4xx, and
concurrent requests for different pairs all answer with the pair they started, leaving one
viewer process that shows one of them; the server's stderr stays clean."""

from __future__ import annotations

import shutil
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from helpers.compare_logs import PAIR_SPEC, run_logs
from helpers.service import ServiceProcess, port_open

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
CONCURRENT = 6


@pytest.fixture(scope="module")
def logs_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """gmm.mcap and nn.mcap (same inputs), other.mcap (the world with another seed)."""
    root = tmp_path_factory.mktemp("pair-service")
    pair = run_logs(PAIR_SPEC, root / "pair")
    other = run_logs(PAIR_SPEC + "&seed=2", root / "other", ("nn",))["nn"]
    d = root / "logs"
    d.mkdir()
    shutil.copyfile(pair["bpda-gmm"], d / "gmm.mcap")
    shutil.copyfile(pair["nn"], d / "nn.mcap")
    shutil.copyfile(other, d / "other.mcap")
    return d


@pytest.fixture(scope="module")
def server(logs_dir: Path) -> Iterator[ServiceProcess]:
    proc = ServiceProcess(logs_dir, max_runs=1, open_latest=False)
    with proc:
        yield proc
    assert not port_open(proc.viewer_port), "the viewer outlived the server"
    assert not proc.problems(), "server stderr:\n" + proc.output(80)


@pytest.fixture(scope="module")
def client(server: ServiceProcess) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=180.0) as c:
        yield c


def viewer_serves(port: int) -> bool:
    """The viewer answers HTTP on ``port`` (a bare TCP connect would make its websocket
    server log a failed handshake)."""
    try:
        return httpx.get(f"http://127.0.0.1:{port}/", timeout=10.0).status_code == 200
    except httpx.HTTPError:
        return False


def viewer_processes(port: int) -> list[int]:
    """Pids of viewer children serving on ``port`` (their command line names it)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"bpda_slam.app.service.viewer" in argv and str(port).encode() in argv:
            pids.append(int(proc.name))
    return pids


def test_a_pair_opens_and_different_inputs_are_refused(
    client: httpx.Client, server: ServiceProcess, logs_dir: Path
) -> None:
    resp = client.post("/api/viewer/pair", json={"a": "gmm.mcap", "b": "nn.mcap"})
    assert resp.status_code == 200, resp.text
    body = resp.json()
    assert body["running"] and (body["log"], body["compare"]) == ("gmm.mcap", "nn.mcap")
    assert body["url"] == f"http://127.0.0.1:{server.viewer_port}/"
    assert viewer_serves(server.viewer_port)
    # different inputs: refused with the reason, naming both logs but not the directory
    resp = client.post("/api/viewer/pair", json={"a": "gmm.mcap", "b": "other.mcap"})
    assert resp.status_code == 409, resp.text
    detail = resp.json()["detail"]
    assert "'gmm.mcap'" in detail and "'other.mcap'" in detail, detail
    assert "not runs of the same inputs" in detail and str(logs_dir) not in detail
    v = client.get("/api/viewer").json()  # the pair shown before stays
    assert v["running"] and (v["log"], v["compare"]) == ("gmm.mcap", "nn.mcap")
    # unknown log, malformed body, a single log replaces the pair
    assert client.post("/api/viewer/pair", json={"a": "gmm.mcap", "b": "x.mcap"}).status_code == 404
    assert client.post("/api/viewer/pair", json={"a": "gmm.mcap"}).status_code == 422
    assert client.post(
        "/api/viewer/pair", json={"a": "../gmm.mcap", "b": "nn.mcap"}
    ).status_code in (
        400,
        404,
        422,
    )
    one = client.post("/api/logs/nn.mcap/open").json()
    assert (one["log"], one["compare"]) == ("nn.mcap", None)


def test_concurrent_pair_requests(client: httpx.Client, server: ServiceProcess) -> None:
    pairs = [("gmm.mcap", "nn.mcap"), ("nn.mcap", "gmm.mcap"), ("gmm.mcap", "other.mcap")]
    barrier = threading.Barrier(CONCURRENT)
    answers: list[tuple[tuple[str, str], int, dict[str, Any]]] = []
    lock = threading.Lock()

    def ask(k: int) -> None:
        pair = pairs[k % len(pairs)]
        with httpx.Client(base_url=server.url, timeout=300.0) as c:
            barrier.wait()
            resp = c.post("/api/viewer/pair", json={"a": pair[0], "b": pair[1]})
        with lock:
            answers.append((pair, resp.status_code, resp.json()))

    threads = [threading.Thread(target=ask, args=(k,)) for k in range(CONCURRENT)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600)
    assert len(answers) == CONCURRENT
    shown = set()
    for pair, code, body in answers:
        if "other.mcap" in pair:
            assert code == 409 and "not runs of the same inputs" in body["detail"]
            continue
        assert code == 200, body
        # each answer is the viewer that request started (or found showing its pair)
        assert body["running"] and (body["log"], body["compare"]) == pair
        shown.add(pair)
    assert shown == {pairs[0], pairs[1]}
    v = client.get("/api/viewer").json()
    assert v["running"] and (v["log"], v["compare"]) in shown
    assert viewer_serves(server.viewer_port)
    assert len(viewer_processes(server.viewer_port)) == 1


CHROMIUM = Path("/usr/bin/chromium")


@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium")
def test_index_page_opens_a_pair(server: ServiceProcess) -> None:
    """Pick two logs on the index page: different inputs say why; the same inputs open the
    viewer's two-log view in a second tab."""
    from playwright.sync_api import sync_playwright

    from bpda_slam.app.bench.viewer import CHROMIUM_FLAGS

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=list(CHROMIUM_FLAGS))
        context = browser.new_context(viewport={"width": 1400, "height": 900})
        page = context.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(server.url + "/")
        page.wait_for_selector("#pair-b option[value='other.mcap']", state="attached")
        page.select_option("#pair-a", "gmm.mcap")
        page.select_option("#pair-b", "other.mcap")
        page.click("#pair-open")
        page.wait_for_selector(
            "#pair-message:has-text('not runs of the same inputs')", timeout=120_000
        )
        assert "cannot compare gmm.mcap and other.mcap" in page.inner_text("#pair-message")
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "compare-index-refused.png"), full_page=True)
        page.select_option("#pair-b", "nn.mcap")
        with context.expect_page(timeout=120_000) as new_tab:
            page.click("#pair-open")
        viewer = new_tab.value
        viewer.wait_for_url(f"**:{server.viewer_port}/**", timeout=120_000)
        viewer.wait_for_selector("#bpda-cmp-count", timeout=120_000)
        assert "associated differently" in viewer.inner_text("#bpda-cmp-count")
        head = viewer.inner_text("#bpda-cmp-head")
        assert "gmm.mcap" in head and "nn.mcap" in head
        page.wait_for_selector("#pair-message:has-text('viewer shows gmm.mcap with nn.mcap')")
        viewer.screenshot(path=str(ARTIFACTS / "compare-index-viewer.png"))
        assert not errors, errors
        context.close()
        browser.close()
