"""Reliability of the readers (docs/formats.md, "Complete, cut short or damaged"): many threads
reading one file get the one right answer; every file kind says the same way whether it is
complete, cut short or damaged; a run killed at a random point leaves a log that reads, says
where and why it was cut, and holds every frame before the cut as the estimator reported it."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bpda_slam.app.run import build_config, run
from bpda_slam.core.estimator import Estimator
from bpda_slam.core.pipeline import PipelineCancelled, run_pipeline
from bpda_slam.datasets.registry import open_dataset
from bpda_slam.datasets.runlog import RunLog, RunLogWriter, open_log, summarize_log
from bpda_slam.datasets.scenario import read_scenario, write_scenario
from bpda_slam.datasets.status import Cut, FileState, FileStatus

WORLD = "sim:office?frames=150"
BIN = Path(sys.executable).parent / "bpda-slam"


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("reliability")
    ds = open_dataset(WORLD)
    scenario = tmp / "office.scenario.mcap"
    write_scenario(ds, scenario, chunk_size=64 * 1024)  # several chunks: damage mid-file
    log = tmp / "office.mcap"
    run(ds, build_config(), log=log)
    return {"log": log, "scenario": scenario}


def in_threads(n: int, job: Callable[[int], Any]) -> list[Any]:
    """``job(i)`` in ``n`` threads started together; their results, or the first error."""
    out: list[Any] = [None] * n
    errors: list[BaseException] = []
    barrier = threading.Barrier(n)

    def work(i: int) -> None:
        try:
            barrier.wait()
            out[i] = job(i)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return out


# --------------------------------------------------------------------------------------------
# Concurrent readers
# --------------------------------------------------------------------------------------------


def test_threads_opening_one_log_all_read_it_whole(files: dict[str, Path]) -> None:
    def job(_: int) -> list[tuple[int, str]]:
        seen = []
        for _ in range(4):
            with open_log(files["log"]) as log:
                seen.append((log.num_frames, log.status.state.value))
        return seen

    got = {x for xs in in_threads(8, job) for x in xs}
    assert got == {(150, "complete")}


def _fingerprint(log: RunLog, t: int) -> tuple[Any, ...]:
    st = log.state_at(t)
    return (
        st.T_world_body.round(9).tobytes(),
        tuple(sorted(st.landmarks)),
        tuple(d.position.round(9).tobytes() for d in st.detections),
        tuple((r.decision, r.landmark, r.weights.round(12).tobytes()) for r in st.associations),
    )


def test_threads_scrubbing_one_log_get_the_frames_one_thread_gets(files: dict[str, Path]) -> None:
    with open_log(files["log"]) as log:
        want = {t: _fingerprint(log, t) for t in range(log.num_frames)}
    with open_log(files["log"]) as shared:

        def job(i: int) -> int:
            rng = random.Random(i)
            for _ in range(150):
                t = rng.randrange(shared.num_frames)
                assert _fingerprint(shared, t) == want[t], f"thread {i}, frame {t}"
            return 150

        assert sum(in_threads(8, job)) == 8 * 150


def test_closing_a_log_while_threads_read_it_is_an_error_not_a_crash(
    files: dict[str, Path],
) -> None:
    log = open_log(files["log"])
    stop = threading.Event()
    outcomes: list[str] = []

    def reader() -> None:
        rng = random.Random(0)
        while not stop.is_set():
            try:
                log.state_at(rng.randrange(log.num_frames))
            except Exception as exc:
                outcomes.append(str(exc))
                return

    threads = [threading.Thread(target=reader) for _ in range(4)]
    for t in threads:
        t.start()
    time.sleep(0.2)
    log.close()
    time.sleep(0.2)
    stop.set()
    for t in threads:
        t.join()
    assert outcomes and all("closed" in o for o in outcomes), outcomes


def test_threads_reading_one_scenario_get_the_same_frames(files: dict[str, Path]) -> None:
    def job(_: int) -> tuple[int, bytes]:
        ds = read_scenario(files["scenario"])
        pos = np.concatenate([[d.position for d in f.detections] for f in ds if f.detections])
        return len(ds), pos.round(9).tobytes()

    got = in_threads(6, job)
    assert len(set(got)) == 1 and got[0][0] == 150


# --------------------------------------------------------------------------------------------
# One notion of complete
# --------------------------------------------------------------------------------------------


def test_status_words() -> None:
    assert FileStatus.complete(12).headline() == "complete: 12 frames"
    s = FileStatus.interrupted(165, expected_frames=2000)
    assert s.state is FileState.CUT_SHORT and s.last_frame == 164
    assert s.headline() == "cut short at frame 164 of 2000: the run was interrupted (no end record)"
    s = FileStatus.stopped(58, Cut.CORRUPT, 516183, 900000, "chunk CRC mismatch")
    assert s.state is FileState.DAMAGED
    assert "byte 516183" in s.headline() and "58 complete frames (0..57)" in s.headline()
    s = FileStatus.stopped(0, Cut.FILE_ENDS, 40, 40)
    assert s.last_frame is None and "before its first frame" in s.headline()
    assert FileStatus.stopped(3, Cut.NO_FOOTER, 99, 99).state is FileState.CUT_SHORT


def test_every_file_kind_says_complete_cut_short_or_damaged(
    files: dict[str, Path], tmp_path: Path
) -> None:
    data = {k: p.read_bytes() for k, p in files.items()}
    for kind, raw in data.items():
        cut = tmp_path / f"cut.{kind}.mcap"
        cut.write_bytes(raw[: len(raw) // 2])
        bad = bytearray(raw)
        bad[len(raw) // 3] ^= 0xFF
        damaged = tmp_path / f"damaged.{kind}.mcap"
        damaged.write_bytes(bytes(bad))
        for path, state, cuts in (
            (files[kind], FileState.COMPLETE, {None}),
            (cut, FileState.CUT_SHORT, {Cut.FILE_ENDS}),
            (damaged, FileState.DAMAGED, {Cut.CORRUPT}),
        ):
            with pytest.warns() if state is not FileState.COMPLETE else _nothing():
                scen = read_scenario(path).extra["status"]
            statuses = [scen]
            if kind == "log":
                with open_log(path) as log:
                    statuses.append(log.status)
                    assert summarize_log(path)["status"] == log.status.as_dict()
            for s in statuses:
                assert s.state is state and s.cut in cuts, (path, s)
                if state is not FileState.COMPLETE:
                    assert s.offset is not None and 0 < s.offset < len(raw)
                    assert 0 < s.frames < 150 and s.reason
            if kind == "log":  # the scenario reader and the run-log reader agree
                assert (statuses[0].state, statuses[0].cut) == (statuses[1].state, statuses[1].cut)


class _nothing:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def stopped_run(spec: str, path: Path, frames: int) -> None:
    """A logged run of ``spec`` stopped by the pipeline after ``frames`` frames (its writer
    closed the file without the end record)."""
    ds = open_dataset(spec)
    est = Estimator(build_config(), ds.class_names, ds.sensor)
    done: list[int] = []

    class Count:
        def on_start(self, dataset: Any, config: Any) -> None: ...
        def on_step(self, result: Any) -> None:
            done.append(result.frame)

        def on_finish(self, summary: Any) -> None: ...

    with pytest.raises(PipelineCancelled):
        run_pipeline(
            ds, est, [RunLogWriter(path), Count()], should_stop=lambda: len(done) >= frames
        )


def test_a_stopped_run_is_cut_short_for_every_reader(tmp_path: Path) -> None:
    path = tmp_path / "stopped.mcap"
    stopped_run("sim:office?frames=60", path, 25)
    with open_log(path) as log:
        s = log.status
    assert s.state is FileState.CUT_SHORT and s.cut is Cut.INTERRUPTED
    assert s.frames == 25 and s.expected_frames == 60
    assert s.headline() == "cut short at frame 24 of 60: the run was interrupted (no end record)"
    assert read_scenario(path).extra["status"] == s


def test_cli_warns_once_about_a_cut_short_input(files: dict[str, Path], tmp_path: Path) -> None:
    raw = files["scenario"].read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(raw[: len(raw) // 2])
    out = subprocess.run(
        [str(BIN), "run", str(half), "--quiet", "--metrics-json", str(tmp_path / "m.json")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"warning: {half}: cut short at frame "), lines
    info = subprocess.run(
        [str(BIN), "inspect", str(half), "--json"], capture_output=True, text=True, timeout=60
    )
    assert json.loads(info.stdout)["status"]["state"] == "cut short", info.stderr


# --------------------------------------------------------------------------------------------
# Fault injection: runs killed at random points
# --------------------------------------------------------------------------------------------

_CHILD = textwrap.dedent(
    """
    import json, os, signal, sys
    from bpda_slam.app.run import build_config, run

    path, world, kill_at, group = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "1"

    class Killer:
        # prints what the estimator holds after each frame, then SIGKILLs the run (or the
        # whole process group, its log writer process included) after frame kill_at
        def on_start(self, dataset, config):
            self.landmarks = {}

        def on_step(self, result):
            for lm in result.landmarks_changed:
                self.landmarks[lm.id] = lm.mean.tolist()
            for j in result.landmarks_removed:
                self.landmarks.pop(j, None)
            msg = {"frame": result.frame, "T": result.T_world_body.tolist(),
                   "landmarks": self.landmarks}
            print(json.dumps(msg), flush=True)
            if result.frame == kill_at:
                if group:
                    os.killpg(os.getpgid(0), signal.SIGKILL)
                os.kill(os.getpid(), signal.SIGKILL)

        def on_finish(self, summary):
            pass

    run(world, build_config(), [Killer()], log=path)
    """
)
KILL_WORLD = "sim:office?frames=120"
SEEDS = range(20)


def _killed_run(path: Path, seed: int) -> tuple[dict[int, Any], int, bool]:
    rng = random.Random(seed)
    kill_at, group = rng.randrange(1, 115), rng.random() < 0.5
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path), KILL_WORLD, str(kill_at), str(int(group))],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = child.communicate(timeout=180)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()
    assert child.returncode == -signal.SIGKILL, stderr
    reports = {}
    for line in stdout.splitlines():
        msg = json.loads(line)
        reports[msg["frame"]] = msg
    return reports, kill_at, group


def _settled(path: Path, timeout: float = 60.0) -> None:
    """Wait until the file stops growing (a surviving writer process finishing it)."""
    deadline, last = time.monotonic() + timeout, -1
    while time.monotonic() < deadline:
        size = path.stat().st_size if path.exists() else -1
        if size == last and size > 0:
            return
        last = size
        time.sleep(0.3)


@pytest.mark.slow
def test_runs_killed_at_random_points_leave_logs_that_say_where_they_were_cut(
    tmp_path: Path,
) -> None:
    """Twenty runs SIGKILLed at a random frame (half of them with their log writer process):
    every log opens, is cut short with its reason, and every frame it holds is what the
    estimator reported; the ones whose writer survived hold every frame it was handed."""
    paths = {s: tmp_path / f"killed-{s}.mcap" for s in SEEDS}
    results: dict[int, tuple[dict[int, Any], int, bool]] = {}

    def job(i: int) -> None:
        for s in list(SEEDS)[i::2]:
            results[s] = _killed_run(paths[s], s)

    in_threads(2, job)
    kept = []
    for s in SEEDS:
        reports, kill_at, group = results[s]
        _settled(paths[s])
        with open_log(paths[s]) as log:
            st = log.status
            assert st.state is FileState.CUT_SHORT, (s, st)
            assert st.reason and st.expected_frames == 120
            assert not log.complete and log.metrics is None
            if group:
                assert st.cut in (Cut.FILE_ENDS, Cut.NO_FOOTER, Cut.INTERRUPTED), (s, st)
                assert log.num_frames <= kill_at
            else:  # the writer was handed frames 0..kill_at-1 (it follows the killer)
                assert st.cut is Cut.INTERRUPTED, (s, st)
                assert log.num_frames == kill_at, (s, log.num_frames, kill_at)
            for t in range(log.num_frames):
                state = log.state_at(t)
                np.testing.assert_allclose(state.T_world_body, reports[t]["T"], atol=1e-4)
                want = {int(j): m for j, m in reports[t]["landmarks"].items()}
                assert sorted(state.landmarks) == sorted(want), (s, t)
                for j, m in want.items():
                    np.testing.assert_allclose(state.landmarks[j].mean, m, rtol=1e-6)
            kept.append((s, kill_at, group, log.num_frames, st.cut.value if st.cut else None))
        with pytest.warns() if group else _nothing():
            assert read_scenario(paths[s]).extra["status"].state is FileState.CUT_SHORT
    print("\nseed, killed after frame, with writer, frames kept, cut:")
    for row in kept:
        print("  ", row)


def test_the_viewer_says_a_killed_run_was_cut_short(tmp_path: Path) -> None:
    """The viewer's header of an interrupted run's log names the frame and the reason, and
    its metrics cells say why they are empty."""
    from bpda_slam.viewer.app import _pending_text
    from bpda_slam.viewer.model import LogRun

    path = tmp_path / "stopped.mcap"
    stopped_run("sim:office?frames=40", path, 17)
    model = LogRun(path, background=False)
    try:
        assert model.finished and model.file_status is not None
        assert model.file_status.headline() == (
            "cut short at frame 16 of 40: the run was interrupted (no end record)"
        )
        assert _pending_text(model) == "n/a (cut short)"
    finally:
        model.close()
    from bpda_slam.viewer.app import serve_log
    from bpda_slam.viewer.protocol_client import ProtocolClient

    handle = serve_log(path, port=0, block=False, announce=False, prewarm=False)
    try:
        with ProtocolClient(handle.port) as c:
            c.html_containing("bpda-status", timeout=30)
            header = c.html_containing("cut short", timeout=30)
            assert "cut short at frame 16 of 40: the run was interrupted" in header
    finally:
        handle.stop()
