"""Tests of the browser viewer (docs/viewer.md) without a browser.

Unit tests cover the run models (live and log agree), the newest-wins render worker, the
inspector's content and verdicts, the scene's geometry helpers and the re-run toggles.
Protocol-level tests drive a real viser server with :class:`ProtocolClient`, a headless
websocket client that sends what a browser sends: scrubbing, clicks on detections and
landmarks, list picks, toggles that re-run the estimator in a worker process, two clients at
once, and the live demo.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers.viewer import ready_session
from hypothesis import given, settings
from hypothesis import strategies as st

from bpda_slam.core.config import Config
from bpda_slam.core.estimator import Estimator
from bpda_slam.core.pipeline import run_pipeline
from bpda_slam.core.types import (
    AssociationRecord,
    Candidate,
    Decision,
    ExistenceEvent,
    LandmarkState,
    LandmarkStatus,
)
from bpda_slam.datasets import runlog as rl
from bpda_slam.datasets.registry import open_dataset
from bpda_slam.datasets.runlog import RunLogWriter
from bpda_slam.viewer.app import ViewerHandle, serve_demo, serve_log
from bpda_slam.viewer.estimator_runs import Toggles, config_key
from bpda_slam.viewer.inspector import (
    association_html,
    existence_html,
    judge,
    landmark_html,
    statistics_html,
)
from bpda_slam.viewer.model import (
    DEFAULT_POSITION_TOLERANCE,
    DeltaEncoder,
    LiveRun,
    LogRun,
    RunIndex,
    ViewerError,
    pack_deltas,
    unpack_deltas,
)
from bpda_slam.viewer.protocol_client import ProtocolClient, scrub_timings
from bpda_slam.viewer.scene import decision_kind, ellipsoids, legend_html, wxyz_from_matrix, wxyz_of
from bpda_slam.viewer.timeline import PlayClock, RenderWorker, next_event, slider_marks

SPEC = "sim:aliased?frames=80&spacing=0.5"
"""Rows of identical objects close together: ambiguous (tempered) decisions and false
positives in a small, quick run."""


class Recorder:
    """A sink that keeps the estimator's exact per-step trajectory (positions)."""

    def __init__(self) -> None:
        self.positions: dict[int, np.ndarray] = {}
        self._cur = np.zeros((0, 3))

    def on_start(self, dataset: Any, config: dict) -> None:
        pass

    def on_step(self, r: Any) -> None:
        n = max(len(self._cur), r.frame + 1)
        cur = np.full((n, 3), np.nan)
        cur[: len(self._cur)] = self._cur
        cur[r.changed_frames] = r.changed_poses[:, :3, 3]
        self._cur = cur
        self.positions[r.frame] = cur.copy()

    def on_finish(self, summary: Any) -> None:
        pass


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One small run, written as a run log and fed live at the same time."""
    path = tmp_path_factory.mktemp("viewer") / "aliased.mcap"
    ds = open_dataset(SPEC)
    cfg = Config()
    live = LiveRun("live")
    rec = Recorder()
    writer = RunLogWriter(path)
    summary = run_pipeline(ds, Estimator(cfg, ds.class_names, ds.sensor), [writer, live, rec])
    writer.close()
    return {"path": path, "dataset": ds, "live": live, "recorder": rec, "summary": summary}


@pytest.fixture(scope="module")
def log_model(run: dict[str, Any]) -> LogRun:
    model = LogRun(run["path"])
    assert model.wait_indexed(60)
    yield model
    model.close()


@pytest.fixture()
def viewer(run: dict[str, Any]) -> ViewerHandle:
    handle = serve_log(run["path"], port=0, block=False, announce=False, prewarm=False)
    yield handle
    handle.stop()


# ----------------------------------------------------------------------------- models


def test_a_long_log_shows_its_first_frames_at_once_then_the_whole_log(
    run: dict[str, Any], log_model: LogRun
) -> None:
    """The first frames are read before ``LogRun`` returns; the rest on :meth:`read_now`
    (or after ``defer`` s). The model then grows like a live run and finishes."""
    seen: list[int] = []
    m = LogRun(run["path"], defer=600.0, prefix_frames=20)
    try:
        m.listeners.append(lambda: seen.append(m.num_frames()))
        assert m.loading and not m.finished
        assert 20 <= m.num_frames() < 80 and m.total_frames == 80  # the run's data set length
        assert len(m.inputs) == m.num_frames() and m.metrics is None
        head = m.num_frames()
        early = m.frame_view(head - 1)
        time.sleep(0.3)
        assert m.loading, "the rest was read before read_now() or the deferral"
        assert m.wait_loaded(60)
        assert not m.loading and m.finished and m.load_error is None
        assert m.num_frames() == m.total_frames == 80 and seen and seen[0] == 80
        assert len(m.inputs) == 80
        gt = m.inputs.ground_truth_positions()
        assert gt is not None and len(gt) == 80
        late = m.frame_view(head - 1)
        np.testing.assert_array_equal(early.trajectory_positions, late.trajectory_positions)
        assert set(early.landmarks) == set(late.landmarks)
        assert m.wait_indexed(60) and m.ambiguous_frames() == log_model.ambiguous_frames()
        assert m.metrics is not None and m.metrics == log_model.metrics
    finally:
        m.close()


def test_a_log_that_goes_missing_while_it_is_read_keeps_its_first_frames(
    run: dict[str, Any], tmp_path: Path
) -> None:
    copy = tmp_path / "moved.mcap"
    copy.write_bytes(Path(run["path"]).read_bytes())
    m = LogRun(copy, defer=600.0, prefix_frames=20)
    try:
        head = m.num_frames()
        copy.unlink()
        assert m.wait_loaded(30)
        assert m.finished and not m.loading and m.num_frames() == m.total_frames == head
        assert m.load_error is not None and "moved.mcap" in m.load_error
        assert m.frame_view(head - 1).shown == head - 1
    finally:
        m.close()


def test_live_and_log_models_agree(run: dict[str, Any], log_model: LogRun) -> None:
    live: LiveRun = run["live"]
    assert live.finished and live.num_frames() == log_model.num_frames() == 80
    exact = run["recorder"].positions
    for t in (0, 1, 31, 32, 33, 64, 79):
        a, b = live.frame_view(t), log_model.frame_view(t)
        np.testing.assert_array_equal(a.trajectory_frames, b.trajectory_frames)
        np.testing.assert_array_equal(a.trajectory_frames, np.arange(t + 1))
        # the live model keeps every position within its tolerance of the estimator's
        err = np.abs(a.trajectory_positions - exact[t][: t + 1]).max()
        assert err <= DEFAULT_POSITION_TOLERANCE + 1e-12
        # the log re-logs a past pose once it moved by 0.9 cm (runlog.DEFAULT_POSE_TOLERANCE)
        # and rounds the current one to 1e-4 m
        tol = DEFAULT_POSITION_TOLERANCE + rl.DEFAULT_POSE_TOLERANCE
        assert np.abs(a.trajectory_positions - b.trajectory_positions).max() < tol
        np.testing.assert_allclose(a.T_world_body, b.T_world_body, atol=1e-4)
        assert set(a.landmarks) == set(b.landmarks)
        for j, st_a in a.landmarks.items():
            st_b = b.landmarks[j]
            assert st_a.status is st_b.status
            np.testing.assert_allclose(st_a.mean, st_b.mean, rtol=1e-6, atol=1e-6)
        assert [(r.index, r.landmark, r.decision) for r in a.associations] == [
            (r.index, r.landmark, r.decision) for r in b.associations
        ]
    assert live.ambiguous_frames() == log_model.ambiguous_frames()
    assert len(live.ambiguous_frames()) > 0
    assert len(live.index.ambiguous) == len(log_model.index.ambiguous)
    s_live, s_log = live.series(), log_model.series()
    np.testing.assert_allclose(s_live.position_error, s_log.position_error, atol=1e-4)
    np.testing.assert_allclose(s_live.entropy_max, s_log.entropy_max, rtol=1e-6, equal_nan=True)
    assert s_live.confirmed[-1] == s_log.confirmed[-1]
    assert s_live.gt_total == s_log.gt_total == 48


def test_model_rejects_out_of_range_frames(log_model: LogRun) -> None:
    with pytest.raises(ViewerError, match="outside"):
        log_model.frame_view(log_model.total_frames)
    with pytest.raises(ViewerError):
        LiveRun("empty").frame_view(0)


def test_delta_encoder_keeps_moves_beyond_tolerance() -> None:
    from bpda_slam.core.types import StepResult, Timings

    enc = DeltaEncoder(position_tolerance=0.01)

    def step(t: int, moved: dict[int, float]) -> Any:
        frames = np.array(sorted(moved), dtype=np.int64)
        poses = np.tile(np.eye(4), (len(frames), 1, 1))
        poses[:, 0, 3] = [moved[f] for f in frames]
        return StepResult(t, float(t), poses[-1], (), (), (), frames, poses, Timings(1, 1))

    d0 = enc.encode(step(0, {0: 0.0}))
    assert d0.moved_frames.tolist() == [0]
    d1 = enc.encode(step(1, {0: 0.005, 1: 1.0}))  # frame 0 moved less than the tolerance
    assert d1.moved_frames.tolist() == [1]
    d2 = enc.encode(step(2, {0: 0.02, 1: 1.0, 2: 2.0}))  # 0.02 from the kept 0.0
    assert d2.moved_frames.tolist() == [0, 2]


def _same(a: Any, b: Any) -> bool:
    """Deep equality of step deltas and their parts (arrays with NaN equal to NaN)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (np.isnan(a) and np.isnan(b))
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(
            _same(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__
        )
    return type(a) is type(b) and a == b


def test_packed_deltas_unpack_to_the_same_steps(run: dict[str, Any]) -> None:
    """What a re-run worker sends (flat arrays, pickled) gives back every step delta
    exactly: poses, moved positions, landmark states, removals, records and candidates."""
    import pickle

    steps: list[Any] = []

    class Keep:
        def on_start(self, dataset: Any, config: dict) -> None: ...
        def on_step(self, r: Any) -> None:
            steps.append(r)

        def on_finish(self, summary: Any) -> None: ...

    ds = run["dataset"]
    deltas = []
    for tempering in (True, False):  # ambiguous records tempered, and not
        steps.clear()
        cfg = Config.model_validate({"tempering": {"enabled": tempering}})
        run_pipeline(ds, Estimator(cfg, ds.class_names, ds.sensor), [Keep()])
        enc = DeltaEncoder()
        deltas += [enc.encode(r) for r in steps]
    flags = {(r.ambiguous, r.tempered) for d in deltas for r in d.associations}
    assert {(True, True), (True, False), (False, False)} <= flags
    assert any(d.landmarks_removed for d in deltas) or any(
        r.landmark is None for d in deltas for r in d.associations
    )
    assert any(len(r.candidates) > 2 for d in deltas for r in d.associations)
    events = {u.event for d in deltas for u in d.existence}
    assert {ExistenceEvent.BIRTH, ExistenceEvent.SIGHTING, ExistenceEvent.MISS} <= events
    assert all(d.sensor_statistics is not None for d in deltas)
    back: list[Any] = []
    for batch in (deltas[:1], deltas[1:7], deltas[7:]):
        back += unpack_deltas(pickle.loads(pickle.dumps(pack_deltas(batch))))
    assert len(back) == len(deltas)
    for a, b in zip(back, deltas, strict=True):
        assert _same(a, b), a.frame
    assert unpack_deltas(pack_deltas([])) == []


def _record(
    frame: int,
    index: int,
    decision: Decision,
    landmark: int | None,
    cands: list[tuple[int | None, float]],
    gt: int | None,
    has_gt: bool = True,
    ambiguous: bool = False,
) -> AssociationRecord:
    c = tuple(
        Candidate(j, 1.0 if j is not None else float("nan"), 0.5, -1.0, -0.5, w, w)
        for j, w in cands
    )
    return AssociationRecord(
        frame,
        index,
        decision,
        landmark,
        c,
        0.7 if ambiguous else 0.1,
        ambiguous,
        ambiguous,
        2.0 if ambiguous else 1.0,
        np.zeros(3),
        gt,
        has_gt,
    )


def _state(j: int, created: int = 0) -> LandmarkState:
    return LandmarkState(
        j,
        np.zeros(3),
        np.eye(3) * 0.01,
        np.array([3.0, 1.0]),
        3.0,
        LandmarkStatus.CONFIRMED,
        created,
        created,
    )


def test_run_index_and_verdicts() -> None:
    idx = RunIndex(min_weight=0.05, soft=True)
    idx.add_frame(
        0,
        [
            _record(0, 0, Decision.NEW, 1, [(None, 1.0)], gt=7),
            _record(0, 1, Decision.NEW, 2, [(None, 1.0)], gt=None),
        ],
    )
    idx.add_frame(
        1,
        [
            _record(
                1,
                0,
                Decision.EXISTING,
                1,
                [(1, 0.9), (2, 0.08), (None, 0.02)],
                gt=7,
                ambiguous=True,
            )
        ],
    )
    assert [c.frame for c in idx.contributions[1]] == [0, 1]
    assert [c.dominant for c in idx.contributions[2]] == [True, False]  # soft contribution
    assert idx.identity(1) == (7, 1.0)
    assert idx.identity(2) == (None, 1.0)
    assert len(idx.ambiguous) == 1 and idx.gt_seen == [1, 1]
    with pytest.raises(ViewerError):
        idx.add_frame(5, [])
    lms = {1: _state(1), 2: _state(2)}
    ok = judge(_record(1, 0, Decision.EXISTING, 1, [(1, 1.0), (None, 0.0)], gt=7), idx, lms)
    assert ok.ok is True and "object 7" in ok.text
    wrong = judge(_record(2, 0, Decision.EXISTING, 1, [(1, 1.0), (None, 0.0)], gt=9), idx, lms)
    assert wrong.ok is False
    fp = judge(_record(2, 1, Decision.EXISTING, 1, [(1, 1.0), (None, 0.0)], gt=None), idx, lms)
    assert fp.ok is False and "false positive" in fp.text
    dup = judge(
        _record(3, 0, Decision.NEW, 3, [(None, 1.0)], gt=7), idx, {**lms, 3: _state(3, created=3)}
    )
    assert dup.ok is False and "duplicate" in dup.text
    first = judge(_record(3, 0, Decision.NEW, 3, [(None, 1.0)], gt=11), idx, lms)
    assert first.ok is True
    assert (
        judge(_record(3, 0, Decision.NEW, 3, [(None, 1.0)], gt=None, has_gt=False), idx, lms).ok
        is None
    )
    hard = RunIndex(soft=False)
    hard.add_frame(0, [_record(0, 0, Decision.EXISTING, 1, [(1, 0.9), (2, 0.1)], gt=7)])
    assert 2 not in hard.contributions


# ----------------------------------------------------------------------------- helpers


def test_render_worker_draws_only_the_newest_frame() -> None:
    drawn: list[int] = []
    gate = threading.Event()

    def draw(t: int) -> None:
        gate.wait(1.0)
        drawn.append(t)

    w = RenderWorker(draw, idle_s=0.05)
    try:
        for t in range(500):
            w.request(t)
        gate.set()
        assert w.idle(5)
        assert drawn[-1] == 499
        assert len(drawn) <= 3  # a burst costs one or two draws, never one per request
        errors: list[BaseException] = []
        w2 = RenderWorker(lambda t: 1 / 0, on_error=errors.append)
        w2.request(1)
        assert w2.idle(5) and isinstance(errors[0], ZeroDivisionError)
        w2.stop()
    finally:
        w.stop()


def test_play_clock_and_marks() -> None:
    clock = PlayClock(fps=50)
    assert clock.due() == 0 and clock.wait() is None
    clock.start()
    time.sleep(0.1)
    assert 3 <= clock.due() <= 7
    marks = slider_marks(1000, list(range(0, 1000, 2)), max_marks=100)
    assert marks[0] == (0, "0") and marks[-1] == (999, "999")
    assert len(marks) <= 102
    assert next_event([3, 10, 20], 10, forward=True) == 20
    assert next_event([3, 10, 20], 10, forward=False) == 3
    assert next_event([3, 10, 20], 20, forward=True) is None


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    st.lists(st.floats(0.01, 2), min_size=3, max_size=3),
)
def test_ellipsoids_reproduce_the_covariance(angles: list[float], sig: list[float]) -> None:
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", angles).as_matrix()
    cov = R @ np.diag(np.square(sig)) @ R.T
    wxyz, axes = ellipsoids(cov[None], sigma=3.0)
    q = wxyz[0]
    Rq = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    rebuilt = Rq @ np.diag(np.square(axes[0] / 3.0)) @ Rq.T
    np.testing.assert_allclose(rebuilt, cov, atol=1e-6 + 1e-3 * max(sig) ** 2)
    np.testing.assert_allclose(np.abs(wxyz_of(R)), np.abs(wxyz_from_matrix(R[None])[0]), atol=1e-9)


def test_inspector_html(log_model: LogRun) -> None:
    rec = log_model.index.ambiguous_sorted("entropy")[0]
    view = log_model.frame_view(rec.frame)
    html = association_html(
        rec,
        log_model.class_names,
        judge(rec, log_model.index, view.landmarks),
        None,
        view.landmarks,
    )
    assert 'id="bpda-assoc-table"' in html
    assert html.count("<tr") == len(rec.candidates) + 1
    for col in ("D²", "CRP prior", "log N (geom.)", "c (sem.)", "posterior", "tempered"):
        assert col in html
    assert "α<sub>t</sub>" in html and "bpda-verdict" in html
    j = next(iter(view.landmarks))
    lm = landmark_html(
        view.landmarks[j],
        log_model.class_names,
        log_model.index.contributions.get(j, []),
        rec.frame,
        log_model.index.identity(j),
    )
    assert f"Landmark L{j}" in lm and "class distribution" in lm and "built by" in lm
    assert decision_kind(rec) in ("tempered", "ambiguous")
    legend = legend_html(log_model.class_names)
    for word in ("existing", "new", "ambiguous", "tempered", "false positive", "ground truth"):
        assert word in legend


def test_existence_in_the_models_and_the_landmark_inspector(
    run: dict[str, Any], log_model: LogRun
) -> None:
    """Each tentative landmark's existence over time (docs/design-existence.md) reaches the
    viewer's index alike from the live run and from the log; the landmark inspector says at
    which frame and why it was confirmed or discarded, and the frame at which that shows in
    the landmark set is that frame; the learned statistics come per frame."""
    live: LiveRun = run["live"]
    a, b = live.index, log_model.index
    assert sorted(a.existence) == sorted(b.existence) and len(a.existence) > 10
    for j, ups in a.existence.items():
        assert [(u.frame, u.event, u.status) for u in ups] == [
            (u.frame, u.event, u.status) for u in b.existence[j]
        ]
        np.testing.assert_allclose(
            [u.log_odds for u in ups], [u.log_odds for u in b.existence[j]], rtol=1e-6
        )
    n = live.num_frames()
    assert a.statistics_frames == b.statistics_frames == list(range(n))
    assert a.statistics_at(-1) is None and a.statistics_at(n - 1) is a.statistics[-1]
    cfg = Config().landmarks
    decided = {LandmarkStatus.CONFIRMED: 0, LandmarkStatus.DISCARDED: 0}
    for j, ups in b.existence.items():
        last = ups[-1]
        if last.status not in decided:
            continue
        decided[last.status] += 1
        f = last.frame
        before, at = log_model.frame_view(f - 1).landmarks, log_model.frame_view(f).landmarks
        assert j in before and before[j].status is LandmarkStatus.TENTATIVE
        html = existence_html(
            b.existence_of(j, f), f, cfg.p_confirm, cfg.p_discard, cfg.min_sightings
        )
        assert 'id="bpda-existence"' in html and 'id="bpda-existence-plot"' in html
        if last.status is LandmarkStatus.CONFIRMED:
            assert at[j].status is LandmarkStatus.CONFIRMED
            assert f"confirmed at frame {f}" in html and "p_confirm" in html
        else:
            assert j not in at
            assert f"discarded at frame {f}" in html and "p_discard" in html
        # one frame earlier it was still undecided
        early = existence_html(b.existence_of(j, f - 1), f - 1, cfg.p_confirm, cfg.p_discard)
        assert early == "" or f"tentative at frame {f - 1}" in early
        misses = sum(u.event is ExistenceEvent.MISS for u in ups)
        assert f"{misses} misses" in html
    assert decided[LandmarkStatus.CONFIRMED] > 5
    stats = statistics_html(b.statistics_at(n - 1), log_model.class_names)
    assert "learned P_D" in stats and "clutter" in stats
    assert statistics_html(None, log_model.class_names) == ""


def test_toggles_and_config_keys(log_model: LogRun) -> None:
    base = Toggles.from_config(log_model.config)
    assert base == Toggles(True, "coupled", "bpda-gmm", 1.0)
    off = Toggles(False, "adaptive", "bpda-gmm", 2.5).apply(log_model.config)
    assert off["tempering"]["enabled"] is False and off["backend"]["mode"] == "adaptive"
    assert off["frontend"]["alpha"] == 2.5
    assert config_key(base.apply(log_model.config)) == config_key(log_model.config)
    assert config_key(off) != config_key(log_model.config)
    assert "tempering off" in Toggles.from_config(off).describe(base)


def test_metrics_of_a_log_without_them_match_the_run_composition(
    run: dict[str, Any], log_model: LogRun
) -> None:
    """A log written without metrics gets them from its converged result
    (viewer.evaluation.metrics_from_log), equal to those of the run composition."""
    from bpda_slam.core.pipeline import run_metrics

    ds, summary = run["dataset"], run["summary"]
    theirs = run_metrics(ds, summary, Config())
    m = log_model.metrics
    assert m is not None
    for k in ("ate_rmse", "landmark_f1", "duplicate_landmarks", "association_accuracy"):
        assert np.isclose(m[k], theirs[k]), k


# ----------------------------------------------------------------------------- protocol


def test_scrub_draws_the_newest_frame(viewer: ViewerHandle) -> None:
    with ProtocolClient(viewer.port) as c:
        s = ready_session(viewer)
        slider = c.element("Frame")
        assert c.props(slider)["max"] == 79
        marks = c.wait_for(
            lambda: len(c.gui[slider]["props"]["_marks"]) > 2 and c.gui[slider]["props"]["_marks"]
        )  # ambiguous frames marked
        assert marks[0]["label"] == "0" and marks[-1]["label"] == "79"
        c.set_value(slider, 20)
        c.html_containing("<b>frame 20</b>")
        assert s.worker.idle(10) and s.worker.drawn == 20
        draws = s.worker.draws
        for t in range(0, 80):  # a fast drag
            c.set_value(slider, t)
        c.html_containing("<b>frame 79</b>")
        assert s.worker.idle(10) and s.worker.drawn == 79
        assert s.worker.draws - draws < 80  # never one draw per message queued up
        assert not s.errors


def test_step_play_and_jump_buttons(viewer: ViewerHandle, log_model: LogRun) -> None:
    with ProtocolClient(viewer.port) as c:
        s = ready_session(viewer)
        slider = c.element("Frame")
        c.set_value(slider, 10)
        c.html_containing("<b>frame 10</b>")
        c.click_button(c.element("Step"), "+10")
        c.html_containing("<b>frame 20</b>")
        c.click_button(c.element("Step"), "−1")
        c.html_containing("<b>frame 19</b>")
        amb = log_model.ambiguous_frames()
        c.click_button(c.element("Jump"), "ambiguous ▶")
        target = next_event(amb, 19, True)
        c.html_containing(f"<b>frame {target}</b>")
        c.html_containing('id="bpda-assoc-table"')  # the jump selects its decision
        assert s.selection is not None and s.selection[0] == target
        c.set_value(slider, 0)
        c.html_containing("<b>frame 0</b>")
        c.click_button(c.element("Play"))
        c.wait_for(lambda: (s.worker.drawn or 0) >= 5, timeout=10)
        c.click_button(c.element("Pause"))
        assert s.worker.idle(5)
        stopped = s.worker.drawn
        time.sleep(0.4)
        assert s.worker.drawn == stopped


def test_click_detection_and_landmark(viewer: ViewerHandle, log_model: LogRun) -> None:
    frame = log_model.ambiguous_frames()[0]
    with ProtocolClient(viewer.port) as c:
        s = ready_session(viewer)
        c.set_value(c.element("Frame"), frame)
        c.html_containing(f"<b>frame {frame}</b>")
        assert s.worker.idle(10)
        recs = log_model.frame_view(frame).associations
        k = next(i for i, r in enumerate(recs) if r.ambiguous)
        c.click_node("/detections/markers", k)
        html = c.html_containing(f"Frame {frame} · detection #{recs[k].index}")
        assert 'id="bpda-assoc-table"' in html and "tempered" in html
        assert "right" in html or "wrong" in html  # ground truth verdict
        assert s.selection == (frame, recs[k].index)
        assert any(n.startswith("/selection/line_") for n in c.scene)
        # the frame's detection list names it
        det_list = c.element("Detection")
        assert c.wait_for(lambda: str(c.gui[det_list]["value"]).startswith(f"#{recs[k].index}"))
        ids = s.layers.landmark_ids
        far = (1e4, 1e4, 1e3)  # a pick ray that passes no detection
        c.click_node("/estimate/landmarks", 0, ray_origin=far)
        html = c.html_containing(f"Landmark L{ids[0]}")
        assert "class distribution" in html and "built by" in html
        if log_model.index.existence_of(int(ids[0]), frame):  # born tentative
            assert 'id="bpda-existence"' in html and "P(exists)" in html
        c.html_containing("learned P_D")  # the readout shows the learned statistics
        assert s.landmark == int(ids[0])
        assert "/selection/builders" in c.scene  # lines to the detections that built it
        # a click on a landmark whose ellipsoid holds a detection near the ray picks it
        k2 = (k + 1) % len(recs)
        z = recs[k2].position_world
        c.click_node(
            "/estimate/landmarks", 0, ray_origin=tuple(np.asarray(z) + np.array([0.0, 0.0, 5.0]))
        )
        c.html_containing(f"Frame {frame} · detection #{recs[k2].index}")
        assert s.selection == (frame, recs[k2].index) and s.landmark is None


def test_pick_from_lists(viewer: ViewerHandle, log_model: LogRun) -> None:
    with ProtocolClient(viewer.port) as c:
        s = ready_session(viewer)
        amb = c.element(f"Ambiguous ({len(log_model.index.ambiguous)})")
        options = c.wait_for(lambda: c.gui[amb]["props"].get("options"))
        ent = [float(o.split("H=")[1].split(" ")[0]) for o in options[1:]]
        assert ent == sorted(ent, reverse=True)  # sorted by entropy, highest first
        c.set_value(amb, options[1])
        best = log_model.index.ambiguous_sorted("entropy")[0]
        c.html_containing(f"Frame {best.frame} · detection #{best.index}")
        assert s.selection == (best.frame, best.index)
        c.click_button(c.element("Ambiguous, by"), "frame")
        by_frame = c.wait_for(
            lambda: c.gui[amb]["props"]["options"] != options and c.gui[amb]["props"]["options"]
        )
        frames = [int(o.split("frame ")[1].split(" ")[0]) for o in by_frame[1:]]
        assert frames == sorted(frames)
        det = c.element("Detection")
        c.set_value(c.element("Frame"), 30)
        c.html_containing("<b>frame 30</b>")
        opts = c.wait_for(
            lambda: len(c.gui[det]["props"]["options"]) > 1 and c.gui[det]["props"]["options"]
        )
        c.set_value(det, opts[1])
        c.html_containing("Frame 30 · detection #")


def test_two_clients_scrub_and_select_independently(viewer: ViewerHandle) -> None:
    with ProtocolClient(viewer.port) as a:
        sa = ready_session(viewer, 1)
        with ProtocolClient(viewer.port) as b:
            sb = ready_session(viewer, 2)
            assert sa is not sb
            a.set_value(a.element("Frame"), 12)
            b.set_value(b.element("Frame"), 55)
            a.html_containing("<b>frame 12</b>")
            b.html_containing("<b>frame 55</b>")
            assert sa.worker.idle(10) and sb.worker.idle(10)
            assert (sa.worker.drawn, sb.worker.drawn) == (12, 55)
            a.click_node("/detections/markers", 0)
            a.html_containing("Frame 12 · detection #")
            assert sa.selection is not None and sa.selection[0] == 12
            assert sb.selection is None


def test_scrub_timing_is_bounded(viewer: ViewerHandle) -> None:
    viewer.model.wait_indexed(30)
    frames = np.random.default_rng(0).integers(0, 80, 40).tolist()
    ms = scrub_timings(viewer, frames)
    assert np.percentile(ms, 95) < 100  # generous here; docs/viewer.md has the measurement


def test_layer_toggles_hide_nodes(viewer: ViewerHandle) -> None:
    with ProtocolClient(viewer.port) as c:
        s = ready_session(viewer)
        box = c.element("Ground truth")
        c.set_value(box, False)
        c.wait_for(lambda: not s.layers.flags.ground_truth)
        assert s.worker.idle(5)
        assert all(not n.visible for n in s.layers._gt_nodes)


def test_tempering_toggle_reruns_and_caches(run: dict[str, Any]) -> None:
    handle = serve_log(run["path"], port=0, block=False, announce=False, prewarm=True)
    try:
        with ProtocolClient(handle.port) as c:
            s = ready_session(handle)
            base = s.variant
            temper = c.element("Tempering")
            t0 = time.monotonic()
            c.set_value(temper, False)
            c.wait_for(lambda: s.variant is not base, timeout=10)
            rerun = s.variant
            c.wait_for(lambda: rerun.status == "finished", timeout=90)
            took = time.monotonic() - t0
            table = c.html_containing("previous<br>", timeout=20)
            assert "tempering off" in table and "ATE RMSE" in table and "Δ" in table
            assert s.ghost is base
            assert rerun.model.metrics is not None
            assert len(rerun.model.tempered_frames()) == 0  # tempering really is off
            assert took < 90
            # switching again while a re-run streams cancels the stale one
            mode = c.element("Back-end mode")
            c.set_value(mode, "decoupled")
            c.wait_for(lambda: s.variant is not rerun and s.variant.status == "running", 30)
            stale = s.variant
            c.set_value(mode, "coupled")
            c.wait_for(lambda: stale.status == "cancelled", timeout=20)
            # back to the first configuration: the cached variant, no new run
            assert s.variant is rerun and rerun.status == "finished"
            c.set_value(temper, True)
            c.wait_for(lambda: s.variant is base, timeout=10)
            assert not s.errors
    finally:
        handle.stop()


def test_demo_streams_live_then_stays_open() -> None:
    handle = serve_demo(
        "sim:aliased?frames=40&spacing=0.5", port=0, block=False, announce=False, prewarm=False
    )
    try:
        with ProtocolClient(handle.port) as c:
            s = ready_session(handle)
            c.wait_for(lambda: s.follow or handle.model.finished, timeout=10)
            assert handle.wait_finished(120)
            c.html_containing("40 frames, finished", timeout=20)
            c.html_containing("<b>frame 39</b>", timeout=20)  # followed the live head
            assert handle.model.metrics is not None
            assert not s.errors
    finally:
        handle.stop()


def test_the_viewer_shows_the_last_frame_once_the_whole_log_is_in(
    run: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A session opened while the log is read shows its first frames' last one, then the
    log's last frame; the status says what is going on."""
    import bpda_slam.viewer.log_model as viewer_log_model

    monkeypatch.setattr(viewer_log_model, "PREFIX_FRAMES", 20)
    handle = serve_log(run["path"], port=0, block=False, announce=False, prewarm=False)
    try:
        with ProtocolClient(handle.port) as c:
            assert handle.model.loading
            s = handle.app.wait_for_clients(1)[-1]
            c.html_containing(f"<b>frame {handle.model.num_frames() - 1}</b> / 79", timeout=20)
            assert s.ready.wait(30)  # the first frame triggers the read (1 s later)
            c.html_containing("<b>frame 79</b> / 79", timeout=30)
            c.html_containing("80 frames, finished", timeout=30)
            assert handle.app.base_variant.status == "finished"
            assert not s.errors
    finally:
        handle.stop()


def test_a_user_who_scrubbed_while_the_log_is_read_stays_where_they_went(
    run: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    import bpda_slam.viewer.app as viewer_app
    import bpda_slam.viewer.log_model as viewer_log_model
    import bpda_slam.viewer.session as viewer_session

    monkeypatch.setattr(viewer_log_model, "PREFIX_FRAMES", 20)
    monkeypatch.setattr(viewer_session, "READ_AFTER_FIRST_FRAME_S", 600.0)
    monkeypatch.setattr(viewer_app, "READ_DEFER_S", 600.0)
    handle = serve_log(run["path"], port=0, block=False, announce=False, prewarm=False)
    try:
        with ProtocolClient(handle.port) as c:
            s = ready_session(handle)
            c.html_containing("reading the log:", timeout=20)
            c.set_value(c.element("Frame"), 3)
            c.html_containing("<b>frame 3</b>", timeout=20)
            assert handle.model.loading
            assert handle.model.wait_loaded(60)
            c.html_containing("80 frames, finished", timeout=30)
            assert s.worker.idle(30) and s._frame() == 3
            c.set_value(c.element("Frame"), 70)  # the rest of the log is there now
            c.html_containing("<b>frame 70</b>", timeout=20)
            assert not s.errors
    finally:
        handle.stop()


def test_serve_log_rejects_a_file_that_is_not_a_log(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not mcap")
    with pytest.raises(ValueError):
        serve_log(bad, port=0, block=False, announce=False)


# ----------------------------------------------------------------------------- start-up


def test_a_browser_that_connects_before_the_log_is_open_gets_its_session(
    run: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """``bpda-slam view`` starts the server before it opens the log (docs/viewer.md): a
    browser already connected sees the "opening" notice, then its own session. (Opening
    takes milliseconds here; a slow disk is stood in for by a pause before it.)"""
    import bpda_slam.viewer.app as viewer_app
    from bpda_slam.viewer.server import start_server

    class SlowLogRun(LogRun):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            time.sleep(0.5)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(viewer_app, "LogRun", SlowLogRun)
    server = start_server("127.0.0.1", 0, "bpda-slam · test")
    handle = None
    try:
        with ProtocolClient(int(server.get_port())) as c:
            c.wait_for(lambda: c.messages)  # connected and served before any log is open
            handle = serve_log(
                run["path"], block=False, announce=False, prewarm=False, server=server
            )
            s = ready_session(handle)
            notice = [m for m in c.messages if "bpda-opening" in str(m.get("props", ""))]
            assert notice, "the browser saw no notice while the log was opening"
            c.html_containing("<b>frame ", timeout=20)
            assert not s.errors
    finally:
        if handle is not None:
            handle.stop()
        else:
            server.stop()


def test_a_log_that_fails_to_open_stops_the_server_it_started(tmp_path: Path) -> None:
    from bpda_slam.viewer.server import start_server

    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not mcap")
    server = start_server("127.0.0.1", 0, "t")
    port = int(server.get_port())
    with pytest.raises(ValueError):
        serve_log(bad, block=False, announce=False, server=server)
    import socket

    with socket.socket() as sock:
        assert sock.connect_ex(("127.0.0.1", port)) != 0, "the server still accepts connections"


def test_meshes_are_closed_outward_and_on_the_unit_sphere() -> None:
    """The landmark sphere and detection cube (built without trimesh, viewer/scene_geometry.py)."""
    from bpda_slam.viewer.scene import _cube, _icosphere

    for (v, f), vertices, faces in ((_icosphere(2), 162, 320), (_cube(), 8, 12)):
        assert v.shape == (vertices, 3) and f.shape == (faces, 3)
        edges = {}
        for a, b, c in f.tolist():
            for e in ((a, b), (b, c), (c, a)):
                assert e not in edges, "an edge is used twice in the same direction"
                edges[e] = True
        assert all((b, a) in edges for a, b in edges), "not closed"
        assert len(v) - len(edges) // 2 + len(f) == 2  # Euler characteristic of a sphere
        tri = v.astype(float)[f]
        volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
        assert volume > 0, "faces point inwards"
    v, f = _icosphere(2)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(_cube()[0].max(axis=0) - _cube()[0].min(axis=0), 1.0)


def test_an_orphaned_rerun_worker_exits(run: dict[str, Any], tmp_path: Path) -> None:
    """A viewer killed outright (SIGKILL: no clean-up runs) does not leave its re-run worker
    behind: the worker notices its parent is gone."""
    import os
    import signal
    import subprocess
    import sys

    script = tmp_path / "parent.py"
    script.write_text(
        "import sys, time\n"
        "from bpda_slam.viewer.model import LogRun\n"
        "from bpda_slam.viewer.estimator_runs import RerunService\n"
        "m = LogRun(sys.argv[1])\n"
        "svc = RerunService(sys.argv[1], m, m.inputs, prewarm=True)\n"
        "print(svc._workers[0].process.pid, flush=True)\n"
        "time.sleep(120)\n"
    )
    proc = subprocess.Popen(
        [sys.executable, str(script), str(run["path"])], stdout=subprocess.PIPE, text=True
    )
    try:
        worker = int(proc.stdout.readline())  # type: ignore[union-attr]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        end = time.monotonic() + 30
        while time.monotonic() < end:
            try:
                os.kill(worker, 0)
            except ProcessLookupError:
                return
            with open(f"/proc/{worker}/stat") as fh:  # a zombie has exited
                if fh.read().split(") ")[-1].startswith("Z"):
                    return
            time.sleep(0.2)
        os.kill(worker, signal.SIGKILL)
        pytest.fail("the re-run worker outlived its killed parent by 30 s")
    finally:
        if proc.poll() is None:
            proc.kill()


def test_serve_log_announces_its_url(
    run: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    handle = serve_log(run["path"], port=0, block=False, prewarm=False)
    try:
        assert f"bpda-slam viewer ({run['path']}): {handle.url}" in capsys.readouterr().out
    finally:
        handle.stop()


def test_metrics_table_shows_the_noise_calibration() -> None:
    """The metrics table carries the NIS of the stated and the calibrated model and the
    calibration's sentence (docs/calibration.md), from a real run's metrics."""
    from types import SimpleNamespace

    from bpda_slam.app.run import build_config
    from bpda_slam.app.run import run as run_dataset
    from bpda_slam.viewer.app import metrics_table_html
    from bpda_slam.viewer.estimator_runs import Toggles, Variant

    metrics = run_dataset("sim:office?frames=80", build_config()).metrics
    assert metrics["nis_dim"] in (2, 3) and metrics.get("calibration_summary")
    v = Variant("base", {}, SimpleNamespace(metrics=metrics), "finished")  # type: ignore[arg-type]
    table = metrics_table_html(v, None, Toggles.from_config({}))
    assert "odometry NIS, stated covariance" in table and "detection NIS, calibrated" in table
    assert f"{metrics['nis_detection_stated']:.4g}" in table
    assert 'id="bpda-calibration"' in table and "noise calibration:" in table
    # the existence rule's learned statistics (docs/design-existence.md §5)
    assert "detection probability P_D (learned)" in table
    assert f"{metrics['existence_p_detect']:.4g}" in table
    assert f"{metrics['existence_clutter_per_frame']:.4g}" in table
