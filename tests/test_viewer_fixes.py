"""The inspecting user's state survives what the viewer does (docs/viewer.md): a re-run keeps
the frame and the detection being inspected, "(none)" in a list clears the selection, and a
difference that is round-off is "no change" in the metrics table. Against a real server
through ``ProtocolClient`` where the session is involved."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from helpers.viewer import ready_session, write_log

from bpda_slam.viewer.app import ViewerHandle, metrics_table_html, serve_log
from bpda_slam.viewer.estimator_runs import Toggles, Variant
from bpda_slam.viewer.inspector import EMPTY_ASSOCIATION
from bpda_slam.viewer.protocol_client import ProtocolClient

SPEC = "sim:aliased?frames=60&spacing=0.5"


@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_log(SPEC, tmp_path_factory.mktemp("fixes") / "small.mcap")


@pytest.fixture()
def viewer(small_log: Path) -> Iterator[ViewerHandle]:
    handle = serve_log(small_log, port=0, block=False, announce=False, prewarm=True)
    yield handle
    handle.stop()


def _ambiguous_in_the_middle(s: Any) -> Any:
    """An ambiguous decision well before the last frame (so a jump to it would show)."""
    model = s.variant.model
    frames = [f for f in model.ambiguous_frames() if 5 <= f <= model.total_frames - 10]
    assert frames, "the test world has no ambiguous decision in the middle"
    f = frames[len(frames) // 2]
    return next(r for r in model.frame_view(f).associations if r.ambiguous)


def test_a_rerun_keeps_the_frame_and_the_detection_inspected(viewer: ViewerHandle) -> None:
    with ProtocolClient(viewer.port) as c:
        s = ready_session(viewer)
        base = s.variant
        rec = _ambiguous_in_the_middle(s)
        c.set_value(c.element("Frame"), rec.frame)
        c.html_containing(f"<b>frame {rec.frame}</b>")
        assert s.worker.idle(10)
        k = next(i for i, r in enumerate(s.last_view.associations) if r.index == rec.index)
        c.click_node("/detections/markers", k)
        c.html_containing(f"Frame {rec.frame} · detection #{rec.index}")
        c.set_value(c.element("Tempering"), False)
        c.wait_for(lambda: s.variant is not base, timeout=10)
        rerun = s.variant
        c.wait_for(lambda: rerun.status == "finished", timeout=120)
        c.wait_for(lambda: s.worker.drawn is not None and s.last_view.computed, timeout=20)
        assert s.worker.idle(10)
        assert s._frame() == rec.frame and s.last_view.shown == rec.frame
        assert s.selection == (rec.frame, rec.index)
        html = c.html_containing(f"Frame {rec.frame} · detection #{rec.index}")
        assert 'id="bpda-assoc-table"' in html
        assert int(s.slider.value) == rec.frame
        assert not s.errors


def test_none_in_the_detection_list_clears_the_selection(viewer: ViewerHandle) -> None:
    with ProtocolClient(viewer.port) as c:
        s = ready_session(viewer)
        rec = _ambiguous_in_the_middle(s)
        c.set_value(c.element("Frame"), rec.frame)
        c.html_containing(f"<b>frame {rec.frame}</b>")
        assert s.worker.idle(10)
        det = c.element("Detection")
        opts = c.wait_for(
            lambda: len(c.gui[det]["props"]["options"]) > 1 and c.gui[det]["props"]["options"]
        )
        pick = next(o for o in opts if o.startswith(f"#{rec.index} "))
        c.set_value(det, pick)
        c.html_containing(f"Frame {rec.frame} · detection #{rec.index}")
        assert s.worker.idle(10)
        assert any(n.startswith("/selection/line_") for n in [n.name for n in s.layers._sel_nodes])
        c.set_value(det, "(none)")
        c.wait_for(lambda: s.selection is None)
        assert s.worker.idle(10)
        assert s.assoc_html.content == EMPTY_ASSOCIATION
        assert not [n.name for n in s.layers._sel_nodes]
        c.wait_for(lambda: c.gui[s.assoc_html._impl.uuid]["props"]["content"] == EMPTY_ASSOCIATION)
        # the same from the list of ambiguous decisions
        amb = c.element(f"Ambiguous ({len(s.variant.model.index.ambiguous)})")
        options = c.wait_for(lambda: c.gui[amb]["props"].get("options"))
        c.set_value(amb, options[1])
        c.wait_for(lambda: s.selection is not None)
        assert s.worker.idle(10)
        c.set_value(amb, "(none)")
        c.wait_for(lambda: s.selection is None)
        assert s.worker.idle(10)
        assert s.assoc_html.content == EMPTY_ASSOCIATION


def _variant(metrics: dict[str, Any], config: dict[str, Any] | None = None) -> Variant:
    return Variant("v", config or {}, SimpleNamespace(metrics=metrics), "finished")  # type: ignore[arg-type]


def _row(table: str, label: str) -> str:
    start = table.index(f"<td>{label}</td>")
    return table[start : table.index("</tr>", start)]


def test_a_round_off_difference_is_no_change() -> None:
    """ATE 0.0812 against 0.0812 - 4.68e-12 is no change (grey), not green; a real
    difference keeps its colour; an exact zero of a metric that is zero too."""
    prev = {"ate_rmse": 0.0812, "landmark_f1": 0.9, "duplicate_landmarks": 0, "ari": 0.8}
    cur = {"ate_rmse": 0.0812 - 4.68e-12, "landmark_f1": 0.95, "duplicate_landmarks": 0}
    cur["ari"] = 0.8 * (1 + 5e-10)
    table = metrics_table_html(
        _variant(cur, {"tempering": {"enabled": False}}), _variant(prev), Toggles.from_config({})
    )
    ate = _row(table, "ATE RMSE (m)")
    assert "no change" in ate and "#1e8449" not in ate and "e-12" not in ate
    assert "no change" in _row(table, "duplicates")
    assert "no change" in _row(table, "ARI")  # relative 5e-10
    f1 = _row(table, "landmark F1")
    assert "#1e8449" in f1 and "+0.05" in f1 and "no change" not in f1
    worse = metrics_table_html(
        _variant({"ate_rmse": 0.09}), _variant({"ate_rmse": 0.08}), Toggles.from_config({})
    )
    assert "#c0392b" in _row(worse, "ATE RMSE (m)")
