"""The two-log view in headless Chromium (docs/viewer.md "Two runs side by side"; NOTES.md
"Browser tests"): the logs of ``bpda-gmm`` and ``nn`` on a shortened ``sim:clutter``
(written by ``bpda-slam run``) served by ``serve_pair``. The disagreement list is non-empty
and as long as the two result exports say; jumping through it (buttons, and a pick in the
list) moves the frame, and each entry's two inspectors show different chosen hypotheses (the
landmarks the detection ended in do not correspond, checked against the exports); two
identical logs show an empty list. Screenshots go to ``test-artifacts/compare-*.png``.

Run as a script (``python tests/test_viewer_compare_browser.py``) to regenerate
``docs/viewer-compare.png``.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers.compare_logs import PAIR_SPEC, expected_disagreements, run_logs
from helpers.viewer import CHROMIUM, aim_at_detection, chromium
from test_viewer_browser import ARTIFACTS, open_page, wait_frame

from bpda_slam.viewer.compare import SortBy, serve_pair
from bpda_slam.viewer.compare_diff import sort_disagreements

ROOT = Path(__file__).resolve().parents[1]
JUMPS = 5
"""Entries visited with the jump buttons (each draws a frame in software WebGL)."""

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason="browser tests need Debian's chromium at /usr/bin/chromium (apt-get install chromium)",
)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return run_logs(PAIR_SPEC, tmp_path_factory.mktemp("pair-browser"))


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with chromium() as b:
        yield b


def _final(page: Any, side: str) -> int | None:
    text = page.locator(f"#bpda-cmp-{side}").get_attribute("data-final")
    return None if text in (None, "") else int(text)


def _chosen_row(page: Any, side: str) -> str:
    """The hypothesis of the bold (chosen) row of one run's inspector table."""
    rows = page.locator(f"#bpda-{side}-assoc-table tbody tr[style*='font-weight:700']")
    assert rows.count() == 1, f"run {side.upper()}: no single chosen hypothesis"
    return rows.first.locator("td").first.inner_text().split()[0]


def _check_entry(page: Any, frame: int, index: int, pairs: dict, corr: dict) -> None:
    """The page shows detection ``(frame, index)`` of both runs; its two chosen hypotheses
    differ: the landmarks it ended in are the exports' and do not correspond."""
    want = re.compile(rf"Frame {frame} · detection #{index}\b")
    end = time.monotonic() + 60
    while not want.search(page.locator("#bpda-cmp-pair").inner_text()):
        assert time.monotonic() < end, f"the pair view does not show detection {frame}/{index}"
        time.sleep(0.2)
    wait_frame(page, frame)
    assert page.get_by_role("slider").first.get_attribute("aria-valuenow") == str(frame)
    for side in ("a", "b"):
        head = page.locator(f"#bpda-{side}-assoc").inner_text()
        assert want.search(head), head
        _chosen_row(page, side)
    fa, fb = _final(page, "a"), _final(page, "b")
    assert (fa, fb) == pairs[(frame, index)]
    assert (fa is None) != (fb is None) or (fa is not None and corr.get(fa) != fb)


def test_two_strategies_disagree_and_the_list_jumps(browser: Any, logs: dict[str, Path]) -> None:
    a, b = logs["bpda-gmm"], logs["nn"]
    expected, corr, pairs = expected_disagreements(a.with_suffix(".json"), b.with_suffix(".json"))
    handle = serve_pair(a, b, port=0, block=False, announce=False)
    try:
        page = open_page(browser, handle.url)
        count = page.locator("#bpda-cmp-count").inner_text()
        n = int(re.match(r"(\d+) of", count).group(1))  # type: ignore[union-attr]
        assert n == expected > 0, count
        items = handle.app.comparison.items
        # the jump buttons walk the list in frame order, moving the timeline
        for d in items[:JUMPS]:
            page.get_by_role("button", name="next ▶").click()
            _check_entry(page, d.frame, d.index, pairs, corr)
        page.screenshot(path=str(ARTIFACTS / "compare-jump.png"))
        page.get_by_role("button", name="◀ previous").click()
        d = items[JUMPS - 2]
        _check_entry(page, d.frame, d.index, pairs, corr)
        # sorted by weight difference, the first entry is the largest difference
        # sorted by weight difference: next goes to the entry after the picked one in the
        # new order (the session's worker applies the sort before the jump)
        page.get_by_role("button", name=SortBy.WEIGHT.value).click()
        top = sort_disagreements(items, SortBy.WEIGHT)
        page.get_by_role("button", name="next ▶").click()
        k = [x.key for x in top].index(items[JUMPS - 2].key)
        d = top[min(k + 1, len(top) - 1)]
        _check_entry(page, d.frame, d.index, pairs, corr)
        # a pick in the list jumps to its entry
        page.get_by_label(re.compile(r"Disagreements \(")).first.click()
        option = page.get_by_role("option").nth(3)  # (none), then the entries
        label = option.inner_text()
        option.click()
        m = re.search(r"f (\d+) det (\d+)", label)
        assert m is not None, label
        _check_entry(page, int(m.group(1)), int(m.group(2)), pairs, corr)
        assert (int(m.group(1)), int(m.group(2))) == top[2].key
        page.screenshot(path=str(ARTIFACTS / "compare-pick.png"))
        sessions = list(handle.app.sessions.values())
        assert sessions and not [e for s in sessions for e in s.errors]
        page.close()
    finally:
        handle.stop()


def test_identical_logs_show_an_empty_list(browser: Any, logs: dict[str, Path]) -> None:
    a = logs["nn"]
    handle = serve_pair(a, a, port=0, block=False, announce=False)
    try:
        page = open_page(browser, handle.url)
        assert page.locator("#bpda-cmp-count").inner_text().startswith("0 of ")
        page.get_by_label(re.compile(r"Disagreements \(0\)")).first.click()
        assert page.get_by_role("option").all_inner_texts() == ["(none)"]
        page.keyboard.press("Escape")
        page.get_by_role("button", name="next ▶").click()
        page.wait_for_selector(
            "#bpda-cmp-pair:has-text('the runs agree on every detection')", timeout=30_000
        )
        page.screenshot(path=str(ARTIFACTS / "compare-identical.png"))
        page.close()
    finally:
        handle.stop()


# ----------------------------------------------------------------------------- docs


def make_docs_screenshot(out: Path = ROOT / "docs" / "viewer-compare.png") -> Path:
    """docs/viewer.md's screenshot of the two-log view: bpda-gmm against nn on sim:clutter,
    the entry with the largest weight difference inspected."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        logs = run_logs("sim:clutter?frames=300", Path(tmp))
        handle = serve_pair(logs["bpda-gmm"], logs["nn"], port=0, block=False, announce=False)
        try:
            with chromium() as b:
                page = open_page(b, handle.url)
                page.set_viewport_size({"width": 1600, "height": 1000})
                page.get_by_role("button", name=SortBy.WEIGHT.value).click()
                page.get_by_role("button", name="next ▶").click()
                d = sort_disagreements(handle.app.comparison.items, SortBy.WEIGHT)[0]
                page.wait_for_selector(
                    f"#bpda-cmp-pair:has-text('Frame {d.frame} · detection #{d.index}')",
                    timeout=60_000,
                )
                s = next(iter(handle.app.sessions.values()))
                assert s.worker.idle(30)
                view = handle.model.frame_view(d.frame)
                rec = next(r for r in view.associations if r.index == d.index)
                aim_at_detection(s.client, np.asarray(rec.position_world), view.T_world_body[:3, 3])
                time.sleep(8.0)
                page.screenshot(path=str(out))
        finally:
            handle.stop()
    return out


if __name__ == "__main__":
    print(make_docs_screenshot())
