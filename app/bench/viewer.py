"""``bpda-slam bench-viewer LOG``: the viewer's start-up, scrub and re-run times.

Three measurements of one run log, in one run, on this machine:

- **first frame**: a fresh ``bpda-slam view LOG`` process is started and a headless Chromium
  that was launched just before (a new browser each time: no compiled shaders, no cache)
  opens the URL as soon as the server answers; the time is from starting the process to the
  frame readout showing a frame. The browser opens the URL as soon as it answers, as a user
  clicking the printed URL at once would. A long log's first frame is one of its first
  frames (the viewer reads the rest after drawing it); **whole log** is the time until the
  readout shows the log's last frame, which the viewer jumps to once the whole log is in.
- **scrub**: the server-side time to apply a scrub to random frames
  (:func:`bpda_slam.viewer.protocol_client.scrub_timings`, a headless protocol client).
- **re-run**: a protocol client flips the tempering toggle ``rerun_delay`` seconds after its
  session has drawn; the time until the re-run has finished and its metrics table is shown.

Chromium is driven by Playwright (a development dependency, ``pip install -e '.[dev]'``) with
the flags of NOTES.md; software WebGL (SwiftShader) is what a machine without a GPU has, and
the slowest case.
"""

from __future__ import annotations

import contextlib
import json
import random
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome")
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
)
VIEWPORT = {"width": 1280, "height": 800}
READOUT = "#bpda-readout:has-text('frame')"
LAST_FRAME_JS = (
    "t => { const e = document.querySelector('#bpda-readout');"
    " return e !== null && e.innerText.startsWith(t); }"
)


class BenchViewerError(RuntimeError):
    """The benchmark cannot run here (no Chromium, no Playwright, a log that does not open)."""


def find_chromium(path: str | None = None) -> str:
    """The Chromium executable: ``path``, or the first of :data:`CHROMIUM_CANDIDATES`."""
    for p in [path] if path else [*CHROMIUM_CANDIDATES, shutil.which("chromium") or ""]:
        if p and Path(p).exists():
            return str(p)
    raise BenchViewerError(
        "no Chromium found (apt-get install chromium, or --chromium PATH)"
        if not path
        else f"{path}: no such Chromium executable"
    )


def _playwright() -> Any:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        raise BenchViewerError(
            "bench-viewer drives Chromium with Playwright: pip install -e '.[dev]'"
        ) from exc
    return sync_playwright


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _view_command() -> list[str]:
    exe = Path(sys.executable).with_name("bpda-slam")
    if exe.exists():
        return [str(exe), "view"]
    return [sys.executable, "-m", "bpda_slam.app.cli", "view"]


def first_frame_times(
    log: Path, reps: int, chromium: str, timeout: float = 120.0, last_frame: int | None = None
) -> list[tuple[float, float | None]]:
    """``(first frame, whole log)`` seconds from starting ``bpda-slam view LOG`` to the first
    frame shown and to the readout showing frame ``last_frame``, ``reps`` times (module
    docstring); the second is ``None`` without ``last_frame``."""
    out: list[tuple[float, float | None]] = []
    with _playwright()() as p:
        for _ in range(reps):
            browser = p.chromium.launch(executable_path=chromium, args=list(CHROMIUM_FLAGS))
            try:
                time.sleep(1.0)  # the browser's own start-up is not the viewer's
                port = _free_port()
                url = f"http://127.0.0.1:{port}"
                t0 = time.perf_counter()
                proc = subprocess.Popen(
                    [*_view_command(), str(log), "--port", str(port)],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.PIPE,
                    text=True,
                )
                try:
                    while True:
                        if proc.poll() is not None:
                            raise BenchViewerError(
                                f"bpda-slam view {log} exited: {(proc.stderr.read() or '')[-400:]}"  # type: ignore[union-attr]
                            )
                        with contextlib.suppress(OSError):
                            urllib.request.urlopen(url, timeout=0.2).close()
                            break
                        if time.perf_counter() - t0 > timeout:
                            raise BenchViewerError(f"{url} did not answer within {timeout} s")
                        time.sleep(0.02)
                    page = browser.new_page(viewport=VIEWPORT)
                    page.goto(url)
                    page.wait_for_selector(READOUT, timeout=timeout * 1e3)
                    first = time.perf_counter() - t0
                    whole = None
                    if last_frame is not None:
                        page.wait_for_function(
                            LAST_FRAME_JS, arg=f"frame {last_frame} /", timeout=timeout * 1e3
                        )
                        whole = time.perf_counter() - t0
                    out.append((first, whole))
                finally:
                    proc.send_signal(signal.SIGTERM)
                    try:
                        proc.wait(20)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait(5)
            finally:
                browser.close()
    return out


def scrub_times(log: Path, n: int = 200, seed: int = 0) -> list[float]:
    """Server-side milliseconds of ``n`` scrubs to random frames of ``log``."""
    from bpda_slam.viewer.app import serve_log
    from bpda_slam.viewer.protocol_client import scrub_timings

    handle = serve_log(log, port=0, block=False, announce=False, prewarm=False)
    try:
        wait = getattr(handle.model, "wait_loaded", None)
        if callable(wait) and not wait(600):
            raise BenchViewerError(f"{log}: the viewer did not finish reading the log")
        frames = handle.model.num_frames()
        rng = random.Random(seed)
        return scrub_timings(handle, [rng.randrange(frames) for _ in range(n)])
    finally:
        handle.stop()


def rerun_seconds(log: Path, delay: float = 3.0, timeout: float = 600.0) -> float:
    """Seconds from flipping the tempering toggle (``delay`` s after the session drew its
    first frame) to the re-run finished and its metrics table shown."""
    from bpda_slam.viewer.app import serve_log
    from bpda_slam.viewer.protocol_client import ProtocolClient

    handle = serve_log(log, port=0, block=False, announce=False, prewarm=True)
    try:
        with ProtocolClient(handle.port) as c:
            s = handle.app.wait_for_clients(1)[-1]
            if not s.ready.wait(60) or not s.worker.idle(60):
                raise BenchViewerError("the viewer session did not finish building")
            time.sleep(delay)
            base = s.variant
            temper = c.element("Tempering")
            t0 = time.perf_counter()
            c.set_value(temper, not bool(base.toggles.tempering))
            c.wait_for(lambda: s.variant is not base, timeout=30)
            rerun = s.variant
            c.wait_for(lambda: rerun.status in ("finished", "failed"), timeout=timeout)
            if rerun.status != "finished":
                raise BenchViewerError(f"the re-run failed: {rerun.error}")
            c.html_containing("previous<br>", timeout=60)
            return time.perf_counter() - t0
    finally:
        handle.stop()


def _pct(values: list[float], q: float) -> float:
    v = sorted(values)
    if not v:
        return float("nan")
    k = (len(v) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (k - lo)


def run_viewer_bench(
    log: Path,
    reps: int = 5,
    scrubs: int = 200,
    rerun_reps: int = 1,
    chromium: str | None = None,
) -> dict[str, Any]:
    """All three measurements (module docstring) as one JSON-serialisable result."""
    from bpda_slam.datasets.runlog import RunLogError, summarize_log

    log = Path(log)
    try:
        frames = summarize_log(log).get("frames")
    except (RunLogError, OSError, ValueError) as exc:
        raise BenchViewerError(str(exc)) from exc
    result: dict[str, Any] = {
        "log": str(log),
        "frames": frames,
        "when": time.strftime("%FT%TZ", time.gmtime()),
    }
    if reps > 0:
        last = frames - 1 if isinstance(frames, int) and frames > 0 else None
        times = first_frame_times(log, reps, find_chromium(chromium), last_frame=last)
        result["first_frame_s"] = [round(f, 3) for f, _ in times]
        if last is not None:
            result["whole_log_s"] = [round(w, 3) for _, w in times if w is not None]
    if scrubs > 0:
        ms = scrub_times(log, scrubs)
        result["scrub_ms"] = {
            "n": len(ms),
            "p50": round(_pct(ms, 0.5), 2),
            "p95": round(_pct(ms, 0.95), 2),
            "max": round(max(ms), 2),
        }
    if rerun_reps > 0:
        result["rerun_s"] = [round(rerun_seconds(log), 2) for _ in range(rerun_reps)]
    return result


def format_result(result: dict[str, Any]) -> str:
    """The result as a few lines of text."""
    lines = [f"viewer benchmark of {result['log']} ({result.get('frames')} frames)"]
    if "first_frame_s" in result:
        f = result["first_frame_s"]
        lines.append(
            f"  first frame after `bpda-slam view` (fresh process, fresh headless Chromium): "
            f"median {_pct(f, 0.5):.2f} s, max {max(f):.2f} s  ({', '.join(f'{x:.2f}' for x in f)})"
        )
    if result.get("whole_log_s"):
        w = result["whole_log_s"]
        lines.append(
            f"  whole log in, its last frame shown: "
            f"median {_pct(w, 0.5):.2f} s, max {max(w):.2f} s  ({', '.join(f'{x:.2f}' for x in w)})"
        )
    if "scrub_ms" in result:
        s = result["scrub_ms"]
        lines.append(
            f"  scrub to a random frame, server side: p50 {s['p50']} ms, p95 {s['p95']} ms, "
            f"max {s['max']} ms ({s['n']} scrubs)"
        )
    if "rerun_s" in result:
        lines.append(
            "  re-run after the tempering toggle, to the metrics table: "
            + ", ".join(f"{x:.1f} s" for x in result["rerun_s"])
        )
    return "\n".join(lines)


def write_result(result: dict[str, Any], path: Path) -> None:
    path.write_text(json.dumps(result, indent=2) + "\n")
