"""Loop-closure candidates in the viewer (docs/viewer.md "Loop closures"): the grid world's
revisit, run once into a run log and a live model; both models list the run's candidates with
their fate, and a viewer served from the log lists them, jumps to them on the timeline, marks
the accepted one on the slider and draws its pairs (protocol-level client, as
tests/test_viewer.py)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from test_loop_closure_grid import grid_world

from bpda_slam.app.run import run
from bpda_slam.core.config import Config
from bpda_slam.datasets.base import InMemoryDataset
from bpda_slam.viewer.app import serve_log
from bpda_slam.viewer.closures import ClosureIndex, closure_segments
from bpda_slam.viewer.model import LiveRun, LogRun, StepDelta, pack_deltas, unpack_deltas
from bpda_slam.viewer.protocol_client import ProtocolClient
from bpda_slam.viewer.scene import CLOSURE_COLORS


@pytest.fixture(scope="module")
def grid_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    frames, _, _ = grid_world(1)
    ds = InMemoryDataset("grid", ("pole",), frames)
    path = tmp_path_factory.mktemp("lc-viewer") / "grid.mcap"
    live = LiveRun("live")
    out = run(ds, Config(), sinks=[live], log=path)
    return {"path": path, "summary": out.summary, "live": live}


def _fates(index: ClosureIndex) -> list[tuple[int, str, str | None, int]]:
    return [(c.frame, c.outcome, c.status, len(c.pairs)) for c in index.candidates()]


def test_live_and_log_models_list_every_candidate_with_its_fate(grid_run: dict[str, Any]) -> None:
    extra = grid_run["summary"].extra
    log = LogRun(grid_run["path"], background=False)
    try:
        cands = log.closures.candidates()
        assert [(c.frame, c.outcome) for c in cands] == [
            (r["frame"], r["outcome"]) for r in extra["loop_closure_candidates"]
        ]
        assert _fates(log.closures) == _fates(grid_run["live"].closures)
    finally:
        log.close()
    accepted = [c for c in cands if c.outcome == "accepted"]
    assert len(accepted) == extra["counts"]["loop_closures"] >= 1
    # the accepted candidate carries its closure's later events: reinforced by the lap
    assert accepted[0].number == 0 and accepted[0].status == "reinforced"
    assert [e["event"] for e in accepted[0].events] == ["accepted", "reinforced"]
    assert not accepted[0].wrong and accepted[0].pairs_true == len(accepted[0].pairs)
    # the refused ones have no closure
    assert all(c.number is None and c.status is None for c in cands if c.outcome != "accepted")
    rec = next(r for r in extra["loop_closure_candidates"] if r["outcome"] == "accepted")
    seg = accepted[0].segments
    assert seg.shape == (len(rec["pairs"]), 2, 3)
    np.testing.assert_allclose(seg.reshape(-1, 6), rec["pair_positions"])
    # a segment runs from the recent landmark to the old one: the correction brings the
    # first onto the second, and they were farther apart than that before
    c, s_ = np.cos(rec["yaw"]), np.sin(rec["yaw"])
    R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    moved = seg[:, 0] @ R.T + np.asarray(rec["translation"])
    after = np.linalg.norm(moved - seg[:, 1], axis=1)
    before = np.linalg.norm(seg[:, 0] - seg[:, 1], axis=1)
    assert after.max() < 3 * rec["residual_rms"] + 1e-9 < before.min()


def test_closure_segments_colour_by_fate_and_by_truth() -> None:
    base = {"kind": "candidate", "frame": 5, "pairs": [[1, 2], [3, 4]], "clique": 2}
    pos = [[0, 0, 0, 1, 0, 0], [0, 1, 0, 1, 1, 0]]
    index = ClosureIndex(
        [
            {**base, "outcome": "accepted", "pair_positions": pos, "pair_truth": [True, False]},
            {"kind": "event", "frame": 5, "closure": 0, "event": "accepted"},
            {**base, "frame": 9, "outcome": "ambiguous", "pair_positions": pos},
            {**base, "frame": 12, "outcome": "implausible", "pair_positions": pos},
            {"kind": "event", "frame": 40, "closure": 0, "event": "rejected", "reason": "r"},
        ]
    )
    cands = index.candidates()
    assert [c.kind for c in cands] == ["rejected", "deferred", "refused"]
    assert cands[0].status == "rejected" and cands[0].number == 0
    assert index.frames() == [5, 9, 12] and index.accepted_frames() == [5]
    seg, col = closure_segments(cands, CLOSURE_COLORS)
    assert seg.shape == (6, 2, 3)
    kinds = ["rejected", "wrong_pair", "deferred", "deferred", "refused", "refused"]
    assert [tuple(c) for c in col] == [CLOSURE_COLORS[k] for k in kinds]


def test_packed_deltas_keep_the_closure_records() -> None:
    rec = {"kind": "candidate", "frame": 3, "outcome": "too_few", "pairs": [[1, 2]], "yaw": 0.01}
    d = StepDelta(
        frame=3,
        stamp=0.3,
        T_world_body=np.eye(4),
        moved_frames=np.array([3]),
        moved_positions=np.zeros((1, 3)),
        landmarks_changed=(),
        landmarks_removed=(),
        associations=(),
        frontend_ms=1.0,
        backend_ms=2.0,
        loop_closures=(rec,),
    )
    empty = StepDelta(**{**d.__dict__, "frame": 4, "loop_closures": ()})
    back = unpack_deltas(pack_deltas([d, empty]))
    assert [b.loop_closures for b in back] == [(rec,), ()]


def test_the_viewer_lists_jumps_to_and_draws_the_candidates(grid_run: dict[str, Any]) -> None:
    extra = grid_run["summary"].extra
    n = len(extra["loop_closure_candidates"])
    rec = next(r for r in extra["loop_closure_candidates"] if r["outcome"] == "accepted")
    first = extra["loop_closure_candidates"][0]["frame"]
    handle = serve_log(grid_run["path"], port=0, block=False, announce=False, prewarm=False)
    try:
        with ProtocolClient(handle.port) as c:
            s = handle.app.wait_for_clients(1)[-1]
            assert s.ready.wait(30) and s.worker.idle(30)
            lc = c.element(f"Closure candidates ({n}, 1 accepted)")
            options = c.wait_for(lambda: c.gui[lc]["props"].get("options"))
            assert len(options) == n + 1
            label = next(o for o in options if "accepted → reinforced" in o)
            assert f"frame {rec['frame']}" in label and f"{len(rec['pairs'])} pairs" in label
            # the accepted closure is marked on the timeline
            slider = c.element("Frame")
            marks = c.wait_for(
                lambda: (
                    len(c.gui[slider]["props"]["_marks"]) > 2 and c.gui[slider]["props"]["_marks"]
                )
            )
            assert {"value": float(rec["frame"]), "label": "⟲"} in marks
            # picking it shows its frame, its scores and its pairs
            c.set_value(lc, label)
            c.html_containing(f"Loop closure candidate, frame {rec['frame']}")
            c.html_containing("#0: reinforced")
            assert s.worker.idle(10) and s.worker.drawn == rec["frame"]
            assert s.layers.closure_segments == len(rec["pairs"])
            c.wait_for(lambda: c.scene.get("/loop_closures/pairs"))  # the browser has it
            pts = np.asarray(s.layers._closures.handle.points).reshape(-1, 3)
            np.testing.assert_allclose(
                pts, np.asarray(rec["pair_positions"]).reshape(-1, 3), atol=1e-4
            )
            # a frame without a candidate draws no pairs
            c.set_value(slider, 0)
            c.html_containing("<b>frame 0</b>")
            assert s.worker.idle(10) and s.layers.closure_segments == 0
            # the jump buttons walk the candidates' frames
            c.click_button(c.element("Loop closures"), "candidate ▶")
            c.html_containing(f"<b>frame {first}</b>")
            assert s.worker.idle(10) and s.layers.closure_segments > 0
    finally:
        handle.stop()
