"""Reliability of ``bpda-slam serve`` (docs/service.md, "Limits and timeouts"), against a real
server process on free loopback ports: concurrent first reads of several logs answer right,
a declared over-limit body is refused at once, slow clients are dropped within the stated
time, caches never keep what was read from a file that changed or is still being written,
and the server's standard error shows no traceback, unclosed file or leaked semaphore.

The server runs with short connection limits (environment ``BPDA_SLAM_*``) so that the
timeout tests end by themselves in a few seconds."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from helpers.service import ServiceProcess, stderr_problems

RUN_SPEC = "sim:office?frames=150"
SCENARIO_SPEC = "sim:office?frames=40"
LOGS = 6
READS_PER_LOG = 4
ROUNDS = 10
FRAMES_ASKED = (0, 149)
HEADER_TIMEOUT_S = 2.0
KEEP_ALIVE_S = 1.0
BODY_GRACE_S = 1.0
BODY_MIN_BYTES_PER_S = 100.0
SLACK_S = 1.5
"""How much later than its stated limit a connection may be closed (timer, scheduling)."""
LIMITS_ENV = {
    "BPDA_SLAM_HEADER_TIMEOUT_S": str(HEADER_TIMEOUT_S),
    "BPDA_SLAM_KEEP_ALIVE_S": str(KEEP_ALIVE_S),
    "BPDA_SLAM_BODY_GRACE_S": str(BODY_GRACE_S),
    "BPDA_SLAM_BODY_MIN_BYTES_PER_S": str(BODY_MIN_BYTES_PER_S),
}


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One valid 150-frame run log and one 40-frame scenario, with what a right answer about
    them holds (computed here, from the files, by the library)."""
    from bpda_slam.app.run import build_config, run
    from bpda_slam.app.service.logs import dumps, frame_dict
    from bpda_slam.datasets.registry import open_dataset
    from bpda_slam.datasets.runlog import open_log
    from bpda_slam.datasets.scenario import write_scenario

    d = tmp_path_factory.mktemp("sources")
    log = d / "race.mcap"
    run(RUN_SPEC, build_config(), log=log)
    scenario = write_scenario(open_dataset(SCENARIO_SPEC), d / "scene.mcap")
    with open_log(log) as rl:
        assert rl.num_frames == 150 and rl.complete
        frames = {
            t: json.loads(dumps(frame_dict(rl.state_at(t), rl.num_frames))) for t in FRAMES_ASKED
        }
        counts = rl.counts
    return {"log": log, "scenario": scenario, "frames": frames, "counts": counts}


@pytest.fixture(scope="module")
def logs_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("reliability") / "logs"
    d.mkdir()
    return d


@pytest.fixture(scope="module")
def server(logs_dir: Path) -> Iterator[ServiceProcess]:
    """The server the module shares; when it has stopped, its stderr must be clean."""
    proc = ServiceProcess(logs_dir, open_latest=False, max_upload_mb=1.0, env=LIMITS_ENV)
    with proc:
        yield proc
    problems = proc.problems()
    assert not problems, "server stderr:\n" + proc.output(80)


def _copy(src: Path, dst: Path, old: bool = False) -> None:
    """A complete copy under its final name: written beside it, then renamed; ``old``: with
    a modification time an hour ago (as ``cp -p`` of an old log leaves it), else now."""
    tmp = dst.with_name(f".{dst.name}.tmp")
    shutil.copyfile(src, tmp)
    if old:
        hour_ago = time.time_ns() - 3600 * 10**9
        os.utime(tmp, ns=(hour_ago, hour_ago))
    os.replace(tmp, dst)


# ----------------------------------------------------------------------------- concurrency


def _jobs(names: list[str], scenes: list[str]) -> list[tuple[str, str]]:
    """The requests of one round: the detail of every log READS_PER_LOG times, frames of
    every log, the listing twice, and the scenarios' details."""
    jobs = [("detail", f"/api/logs/{n}") for n in names] * READS_PER_LOG
    jobs += [("frame", f"/api/logs/{n}/frames/{t}") for n in names for t in FRAMES_ASKED]
    jobs += [("listing", "/api/logs")] * 2
    jobs += [("scenario", f"/api/logs/{s}") for s in scenes]
    return jobs


def _round(
    server: ServiceProcess, n_jobs: int, names: list[str], scenes: list[str]
) -> list[tuple[str, Any]]:
    """Every request of :func:`_jobs`, all started at once from threads of their own, each
    on a new connection of its own (plain HTTP: ``verify=False`` only spares each client
    loading the CA bundle)."""
    jobs = _jobs(names, scenes)
    assert len(jobs) == n_jobs
    clients = [httpx.Client(base_url=server.url, timeout=120.0, verify=False) for _ in jobs]
    results: list[tuple[str, Any]] = [("", None)] * len(jobs)
    barrier = threading.Barrier(len(jobs))

    def fetch(i: int, kind: str, path: str) -> None:
        barrier.wait()
        try:
            r = clients[i].get(path)
            results[i] = (kind, (r.status_code, r.json()))
        except Exception as exc:  # reported as a wrong answer below
            results[i] = (kind, (None, repr(exc)))

    threads = [
        threading.Thread(target=fetch, args=(i, kind, path)) for i, (kind, path) in enumerate(jobs)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    for c in clients:
        c.close()
    return [(kind, (path, res)) for (kind, res), (_, path) in zip(results, jobs, strict=True)]


def _wrong(
    results: list[tuple[str, Any]], sources: dict[str, Any], names: list[str], scenes: list[str]
) -> list[str]:
    """What is wrong in a round's answers, one line each starting with the request's kind
    (empty: all right)."""
    wrong = []
    for kind, (path, (status, body)) in results:
        if status != 200:
            wrong.append(f"{kind} {path}: {status} {body}")
        elif kind == "detail":
            if not (
                body["kind"] == "runlog"
                and body["frames"] == 150
                and body["complete"] is True
                and body["summary"]["counts"] == sources["counts"]
            ):
                wrong.append(f"detail {path}: {body['kind']} {body['frames']} {body['complete']}")
        elif kind == "frame":
            t = int(path.rsplit("/", 1)[1])
            expected = {**sources["frames"][t], "log": path.split("/")[3]}
            if body != expected:
                wrong.append(f"frame {path}: {body.get('frame')} of {body.get('num_frames')}")
        elif kind == "scenario":
            if not (body["kind"] == "scenario" and body["frames"] == 40):
                wrong.append(f"scenario {path}: {body['kind']} {body['frames']}")
        else:
            listed = {i["name"]: i for i in body}
            for n in names:
                i = listed.get(n)
                if i is None or (i["kind"], i["frames"], i["complete"]) != ("runlog", 150, True):
                    wrong.append(f"listing: {n}: {i}")
            for s in scenes:
                i = listed.get(s)
                if i is None or (i["kind"], i["frames"]) != ("scenario", 40):
                    wrong.append(f"listing: {s}: {i}")
    return wrong


def test_concurrent_first_reads_answer_right(
    server: ServiceProcess, logs_dir: Path, sources: dict[str, Any]
) -> None:
    """ROUNDS rounds; in each, LOGS new copies of one valid log (new names: every read is a
    first read) and two scenarios, then 24 detail requests, 12 frame requests, 2 listings
    and 2 scenario details at once. Copies are just written in even rounds (too new to be
    cached) and an hour old in odd ones, where the same requests are then made again and
    answered from the caches."""
    previous: list[Path] = []
    tally: list[int] = []
    took: list[float] = []
    n_jobs = len(_jobs(["x"] * LOGS, ["y"] * 2))
    for k in range(ROUNDS):
        for p in previous:
            p.unlink()
        names = [f"r{k}-race{i}.mcap" for i in range(LOGS)]
        scenes = [f"r{k}-scene{j}.mcap" for j in range(2)]
        for n in names:
            _copy(sources["log"], logs_dir / n, old=k % 2 == 1)
        for s in scenes:
            _copy(sources["scenario"], logs_dir / s, old=k % 2 == 1)
        previous = [logs_dir / n for n in names + scenes]
        t0 = time.monotonic()
        first = _wrong(_round(server, n_jobs, names, scenes), sources, names, scenes)
        took.append(time.monotonic() - t0)
        again = (
            _wrong(_round(server, n_jobs, names, scenes), sources, names, scenes)
            if k % 2 == 1
            else []
        )
        tally.append(LOGS * READS_PER_LOG - sum(w.startswith("detail") for w in first))
        wrong = first + again
        assert not wrong, f"round {k}: {len(wrong)} wrong answers:\n" + "\n".join(wrong[:20])
        assert server.proc is not None and server.proc.poll() is None, "the server died"
    print(
        f"\nright first-read details per round (of {LOGS * READS_PER_LOG}): {tally}; "
        f"{n_jobs} requests at once, first round {min(took):.2f}-{max(took):.2f} s"
    )
    assert tally == [LOGS * READS_PER_LOG] * ROUNDS


# ----------------------------------------------------------------------------- caches


def test_a_log_rewritten_in_place_is_read_again(
    server: ServiceProcess, logs_dir: Path, sources: dict[str, Any]
) -> None:
    """A file rewritten in place with its size and modification time as before (what
    ``cp -p`` onto an existing file leaves) is not answered from the cache."""
    p = logs_dir / "inplace.mcap"
    _copy(sources["log"], p, old=True)
    hour_ago = p.stat().st_mtime_ns
    with httpx.Client(base_url=server.url, timeout=60.0) as c:
        before = c.get("/api/logs/inplace.mcap").json()
        assert (before["frames"], before["complete"]) == (150, True)
        assert c.get("/api/logs/inplace.mcap/frames/149").status_code == 200
        data = bytearray(p.read_bytes())
        data[len(data) // 2 :] = bytes(len(data) - len(data) // 2)  # the second half zeroed
        with open(p, "r+b") as f:
            f.write(data)
        os.utime(p, ns=(hour_ago, hour_ago))
        after = c.get("/api/logs/inplace.mcap").json()
        assert after["complete"] is not True and after["frames"] != 150, after
        frame = c.get("/api/logs/inplace.mcap/frames/149")
        assert frame.status_code in (404, 409), frame.text
    p.unlink()


def test_a_log_still_being_written_is_not_cached_as_final(tmp_path: Path) -> None:
    """While a run writes its log into the directory, the store answers what is there so far
    (incomplete, frames growing) and keeps none of it; once the log is finished, it is
    listed complete and cached."""
    from bpda_slam.app.run import build_config, run
    from bpda_slam.app.service.logs import LogStore

    store = LogStore(tmp_path, 1 << 20)
    frames = 300
    done = threading.Event()
    failure: list[BaseException] = []

    def write() -> None:
        try:
            run(f"sim:office?frames={frames}", build_config(), log=tmp_path / "live.mcap")
        except BaseException as exc:
            failure.append(exc)
        finally:
            done.set()

    writer = threading.Thread(target=write)
    writer.start()
    seen = []
    try:
        while not done.is_set():
            if (tmp_path / "live.mcap").exists():
                info = next((i for i in store.listing() if i["name"] == "live.mcap"), None)
                if info is not None and not done.is_set():
                    seen.append((info["kind"], info["frames"], info["complete"]))
                    assert "live.mcap" not in store.cached_summaries() or done.is_set()
            time.sleep(0.2)
    finally:
        writer.join(300)
    assert not failure, failure
    assert seen, "the log was never seen while being written"
    assert all(complete is not True for _, _, complete in seen[:-1]), seen
    grown = [f for kind, f, _ in seen if kind == "runlog" and f is not None]
    assert grown == sorted(grown), "frames went backwards while the log grew"
    final = store.info("live.mcap")
    assert (final["frames"], final["complete"]) == (frames, True)
    store.close()


# ----------------------------------------------------------------------------- limits


def _read_until_closed(s: socket.socket, limit_s: float) -> tuple[bytes, float | None]:
    """Everything ``s`` receives until the peer closes it (then the time it took) or
    ``limit_s`` passes (then ``None``)."""
    t0 = time.monotonic()
    out = b""
    s.settimeout(0.1)
    while time.monotonic() - t0 < limit_s:
        try:
            chunk = s.recv(65536)
        except TimeoutError:
            continue
        except ConnectionResetError:
            return out, time.monotonic() - t0
        if not chunk:
            return out, time.monotonic() - t0
        out += chunk
    return out, None


def _status(raw: bytes) -> int | None:
    line = raw.split(b"\r\n", 1)[0].split()
    return int(line[1]) if len(line) >= 2 and line[1].isdigit() else None


def test_a_declared_terabyte_is_refused_at_once(server: ServiceProcess, logs_dir: Path) -> None:
    """Content-Length: 1 TB with a 39-byte body: 413 within 1 s, the connection closed, and
    nothing written to the directory."""
    before = sorted(p.name for p in logs_dir.iterdir())
    with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
        t0 = time.monotonic()
        s.sendall(
            b"POST /api/logs?name=huge.mcap HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            b"Content-Type: application/octet-stream\r\nContent-Length: 1000000000000\r\n\r\n"
            + b"\x89MCAP0\r\n" * 4
            + b"1234567"
        )
        raw, closed = _read_until_closed(s, 5.0)
        took = time.monotonic() - t0  # from the first byte sent to the end of the connection
    print(f"\n1 TB declared: answered and closed {took * 1000:.1f} ms after sending")
    assert _status(raw) == 413, raw[:200]
    assert b"limit" in raw
    assert closed is not None and took < 1.0, took
    assert sorted(p.name for p in logs_dir.iterdir()) == before


def test_an_over_limit_client_still_sending_reads_its_413(server: ServiceProcess) -> None:
    """A client that declares 2 MiB over a 1 MiB limit and keeps sending reads the 413 (not a
    reset connection) and is closed within the lingering time."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
        s.sendall(
            b"POST /api/logs?name=big.mcap HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            b"Content-Type: application/octet-stream\r\nContent-Length: 2097152\r\n\r\n"
        )
        stop = threading.Event()

        def keep_sending() -> None:
            chunk = b"\0" * 65536
            sent = 0
            while not stop.is_set() and sent < 2097152:
                try:
                    s.sendall(chunk)
                except OSError:
                    return
                sent += len(chunk)

        sender = threading.Thread(target=keep_sending)
        sender.start()
        try:
            raw, closed_after = _read_until_closed(s, 10.0)
        finally:
            stop.set()
            sender.join(10)
    assert _status(raw) == 413, raw[:200]
    assert closed_after is not None and closed_after < 2.0 + SLACK_S


@pytest.mark.parametrize(
    "target", ["/api/logs?name=slow.mcap", "/api/runs"], ids=["upload", "json"]
)
def test_a_body_at_one_byte_per_second_is_dropped(
    server: ServiceProcess, logs_dir: Path, target: str
) -> None:
    """A body sent at 1 byte/s (the minimum is BODY_MIN_BYTES_PER_S after BODY_GRACE_S):
    408 and closed within the stated time; no half-written upload is left behind."""
    stated = BODY_GRACE_S + 2 / BODY_MIN_BYTES_PER_S
    with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
        s.sendall(
            f"POST {target} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            "Content-Length: 1000\r\n\r\n".encode()
        )
        t0 = time.monotonic()
        raw, closed_after = b"", None
        for _ in range(15):  # 15 s at most
            _send_quietly(s, b"{")
            got, closed_after = _read_until_closed(s, 1.0)
            raw += got
            if closed_after is not None:
                closed_after = time.monotonic() - t0
                break
    print(f"\n1 byte/s body to {target}: closed after {closed_after} s (stated {stated:.2f} s)")
    assert closed_after is not None, "the slow client was never dropped"
    assert closed_after < stated + SLACK_S, closed_after
    assert _status(raw) == 408, raw[:200]
    assert not [p for p in logs_dir.iterdir() if p.name.startswith(".upload-")]


def _send_quietly(s: socket.socket, data: bytes) -> None:
    """Send ``data``, ignoring a connection the server has closed already."""
    with contextlib.suppress(OSError):
        s.sendall(data)


def test_slow_headers_are_dropped(server: ServiceProcess) -> None:
    """Slowloris: header bytes every 0.2 s that never end; 408 and closed after
    HEADER_TIMEOUT_S."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
        t0 = time.monotonic()
        s.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        raw, closed_after = b"", None
        for i in range(100):  # 20 s at most
            _send_quietly(s, b"X-Slow-%d: a\r\n" % i)
            got, closed = _read_until_closed(s, 0.2)
            raw += got
            if closed is not None:
                closed_after = time.monotonic() - t0
                break
    print(f"\nslow headers: closed after {closed_after} s (stated {HEADER_TIMEOUT_S} s)")
    assert closed_after is not None and closed_after < HEADER_TIMEOUT_S + SLACK_S
    assert closed_after > HEADER_TIMEOUT_S - 0.5
    assert _status(raw) == 408, raw[:200]


def test_idle_connections_are_closed(server: ServiceProcess) -> None:
    """A connection that sends nothing is closed after HEADER_TIMEOUT_S (408); one idle after
    an answer (keep-alive) after KEEP_ALIVE_S, with nothing more sent."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
        raw, closed_after = _read_until_closed(s, 20.0)
    assert closed_after is not None and closed_after < HEADER_TIMEOUT_S + SLACK_S
    assert _status(raw) == 408
    with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
        s.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        raw, closed_after = _read_until_closed(s, 20.0)
    print(f"\nidle keep-alive connection closed after {closed_after} s (stated {KEEP_ALIVE_S} s)")
    assert _status(raw) == 200 and raw.count(b"HTTP/1.1") == 1
    assert closed_after is not None and closed_after < KEEP_ALIVE_S + SLACK_S


def test_a_slow_client_above_the_minimum_rate_is_served(server: ServiceProcess) -> None:
    """A body that takes longer than the grace but keeps above the minimum rate is read to
    its end and answered (here 422: the data set is unknown)."""
    body = json.dumps({"dataset": "sim:nowhere", "strategy": "nn", "pad": "x" * 300}).encode()
    with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
        s.sendall(
            b"POST /api/runs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b"Content-Length: %d\r\nConnection: close\r\n\r\n" % len(body)
        )
        step = 40  # bytes per 0.2 s: 200 B/s, twice the minimum
        t0 = time.monotonic()
        for i in range(0, len(body), step):
            s.sendall(body[i : i + step])
            time.sleep(0.2)
        took = time.monotonic() - t0
        raw, _ = _read_until_closed(s, 10.0)
    assert took > BODY_GRACE_S
    assert _status(raw) == 422, raw[:300]


# ----------------------------------------------------------------------------- stderr


def test_viewer_restarts_and_runs_leave_nothing_behind(
    tmp_path: Path, sources: dict[str, Any]
) -> None:
    """Open a log in the viewer, then another (a restart), finish one run and cancel another,
    stop the server: its stderr (warnings shown) has no traceback, unclosed file or leaked
    semaphore."""
    logs = tmp_path / "logs"
    logs.mkdir()
    _copy(sources["log"], logs / "a.mcap")
    _copy(sources["log"], logs / "b.mcap")
    proc = ServiceProcess(logs, open_latest=False)
    with proc, httpx.Client(base_url=proc.url, timeout=120.0) as c:
        for name in ("a.mcap", "b.mcap"):
            r = c.post(f"/api/logs/{name}/open")
            assert r.status_code == 200 and r.json()["log"] == name, r.text
        run = c.post("/api/runs", json={"dataset": "sim:office?frames=30"}).json()
        assert proc.wait_run(c, run["id"])["state"] == "done"
        long = c.post("/api/runs", json={"dataset": "sim:office?frames=3000"}).json()
        end = time.monotonic() + 60
        while c.get(f"/api/runs/{long['id']}").json()["progress"]["done"] < 1:
            assert time.monotonic() < end, "the run did not start"
            time.sleep(0.1)
        assert c.delete(f"/api/runs/{long['id']}").status_code == 200
        assert proc.wait_run(c, long["id"])["state"] == "cancelled"
    assert proc.stderr(), "no stderr captured"
    assert stderr_problems(proc.stderr()) == [], proc.output(80)


def test_stderr_problems_sees_what_it_must() -> None:
    """The stderr check finds a traceback, an unclosed file and leaked semaphores, and leaves
    out only the report of a failed run."""
    run_failure = (
        "bpda-slam serve: run 0123 failed:\nTraceback (most recent call last):\n"
        '  File "x.py", line 1, in f\n    raise OracleError("no ids")\nOracleError: no ids\n'
    )
    assert stderr_problems("INFO: ok\n" + run_failure + "INFO: more\n") == []
    for bad in (
        "Traceback (most recent call last):\n  File ...\nValueError: x",
        "x.py:3: ResourceWarning: unclosed file <_io.TextIOWrapper name=9>",
        "UserWarning: resource_tracker: There appear to be 5 leaked semaphore objects",
    ):
        assert stderr_problems(run_failure + bad) != [], bad


# ----------------------------------------------------------------------------- killed servers

KILL_SPEC = "sim:office?frames=400"


def test_a_killed_server_leaves_cut_short_logs_the_next_one_lists(
    sources: dict[str, Any], tmp_path: Path
) -> None:
    """SIGKILL of the server while a run writes its log, at random points: the run stops
    (its server is gone), its log reads as cut short with every frame as the estimator
    computed it, and the next server lists it under a run's name; a run on a scenario cut
    short says so in its status, once."""
    import random

    from bpda_slam.app.run import build_config, run
    from bpda_slam.datasets.runlog import open_log

    reference = tmp_path / "reference.mcap"
    run(KILL_SPEC, build_config(), log=reference)
    ref = open_log(reference)
    logs = tmp_path / "logs"
    logs.mkdir()
    rng = random.Random(7)
    for _ in range(3):
        kill_after = rng.randrange(5, 300)
        with ServiceProcess(logs, open_latest=False, dev_mode=False) as server:
            with httpx.Client(base_url=server.url, timeout=10.0) as c:
                rid = c.post("/api/runs", json={"dataset": KILL_SPEC}).json()["id"]
                end = time.monotonic() + 120
                while c.get(f"/api/runs/{rid}").json()["progress"]["done"] < kill_after:
                    assert time.monotonic() < end, "the run did not progress"
                    time.sleep(0.05)
            assert server.proc is not None
            os.kill(server.proc.pid, 9)  # the server only: its run worker must notice
            server.proc.wait(10)
            parts = list(logs.glob(".run-*.part"))
            assert len(parts) == 1, parts
            deadline = time.monotonic() + 60
            while True:  # the orphaned worker stops at its next frame and closes its log
                with contextlib.suppress(Exception), open_log(parts[0]) as part:
                    if part.status.reason and "interrupted" in part.status.reason:
                        break
                assert time.monotonic() < deadline, "the orphaned run did not stop"
                time.sleep(0.2)
            with open_log(parts[0]) as part:
                n = part.num_frames
                assert kill_after <= n < ref.num_frames
                for t in sorted({0, n // 2, n - 1}):
                    a, b = part.state_at(t), ref.state_at(t)
                    assert abs(a.T_world_body - b.T_world_body).max() < 1e-2
                    assert sorted(a.landmarks) == sorted(b.landmarks)
        with ServiceProcess(logs, open_latest=False, dev_mode=False) as server:
            listing = httpx.get(f"{server.url}/api/logs", timeout=10.0).json()
        recovered = [e for e in listing if e["kind"] == "runlog" and e["frames"] == n]
        assert len(recovered) == 1, listing
        entry = recovered[0]
        assert entry["complete"] is False and entry["status"]["state"] == "cut short"
        assert "interrupted" in entry["status"]["headline"]
        assert not list(logs.glob(".run-*.part"))
    ref.close()

    # a scenario cut short: listed as such, and a run on it warns once in its status
    raw = Path(sources["scenario"]).read_bytes()
    (logs / "half.mcap").write_bytes(raw[: len(raw) // 2])
    with ServiceProcess(logs, open_latest=False) as server:
        with httpx.Client(base_url=server.url, timeout=30.0) as c:
            entry = c.get("/api/logs/half.mcap").json()
            assert entry["kind"] == "scenario" and entry["complete"] is False
            assert entry["status"]["state"] == "cut short"
            rid = c.post("/api/runs", json={"dataset": "half.mcap"}).json()["id"]
            status = server.wait_run(c, rid)
        assert status["state"] == "done", status
        assert len(status["warnings"]) == 1 and "cut short at frame" in status["warnings"][0]
    assert not server.problems(), server.output(60)
