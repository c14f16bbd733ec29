"""The HTTP service (issue #6, docs/service.md) against a real ``bpda-slam serve`` process on
free loopback ports: every endpoint, every error path, a run over HTTP whose metrics equal the
CLI's, queueing and cancelling, a failing run, the viewer switching logs, and a load test (20
clients polling frames for 10 s while a run executes; p95 latency printed and written to
``test-artifacts/service-load.json``). When the server has stopped, its stderr must show no
traceback, unclosed file or leaked semaphore. Timeouts, concurrent first reads and caches
are tested in ``test_reliability_service.py``."""

from __future__ import annotations

import dataclasses
import http.client
import json
import os
import random
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from helpers.service import ServiceProcess, port_open

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"
FIXTURE_SPEC = "sim:office?frames=60"
MATCH_SPEC = "sim:office?frames=150"
LONG_SPEC = "sim:office?frames=2000"
UPLOAD_LIMIT_MB = 2.0
TIMING_KEYS = {
    "runtime_s",
    "frames_per_s",
    "frontend_ms_p50",
    "frontend_ms_p95",
    "backend_ms_p50",
    "backend_ms_p95",
}
LOAD_CLIENTS = 20
LOAD_SECONDS = 10.0


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def logs_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A logs directory holding one run log, ``fixture.mcap``, written by the library."""
    from bpda_slam.app.run import build_config, run

    d = tmp_path_factory.mktemp("service") / "logs"
    d.mkdir()
    run(FIXTURE_SPEC, build_config(), log=d / "fixture.mcap")
    return d


@pytest.fixture(scope="module")
def server(logs_dir: Path) -> Iterator[ServiceProcess]:
    proc = ServiceProcess(logs_dir, max_runs=1, max_upload_mb=UPLOAD_LIMIT_MB)
    with proc:
        yield proc
        print("\n--- server output (tail) ---\n" + proc.output(30))
    # the graceful shutdown stopped the viewer process too
    assert not port_open(proc.viewer_port), "the viewer outlived the server"
    # and nothing left a traceback (but the failing run's, reported on purpose), an unclosed
    # file or a leaked semaphore on its stderr, warnings shown (ServiceProcess.dev_mode)
    assert not proc.problems(), "server stderr:\n" + proc.output(80)


@pytest.fixture(scope="module")
def client(server: ServiceProcess) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=60.0) as c:
        yield c


@pytest.fixture(scope="module")
def fixture_log(logs_dir: Path) -> Iterator[Any]:
    from bpda_slam.datasets.runlog import open_log

    with open_log(logs_dir / "fixture.mcap") as log:
        yield log


@pytest.fixture(scope="module")
def no_gt_scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A scenario whose detections carry no ground-truth ids (the oracle cannot run on it)."""
    from bpda_slam.datasets.base import InMemoryDataset
    from bpda_slam.datasets.registry import open_dataset
    from bpda_slam.datasets.scenario import write_scenario

    ds = open_dataset("sim:office?frames=30")
    frames = [
        dataclasses.replace(
            f,
            detections=tuple(
                dataclasses.replace(d, gt_landmark=None, has_gt=False) for d in f.detections
            ),
        )
        for f in ds
    ]
    bare = InMemoryDataset("nogt", ds.class_names, frames, sensor=ds.sensor)
    return write_scenario(bare, tmp_path_factory.mktemp("scen") / "nogt.mcap")


def raw_get(server: ServiceProcess, target: str) -> tuple[int, bytes]:
    """A GET with the request target sent exactly as written (no client-side normalisation
    of ``..`` or percent escapes)."""
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    try:
        conn.putrequest("GET", target, skip_accept_encoding=True)
        conn.endheaders()
        resp = conn.getresponse()
        return resp.status, resp.read()
    finally:
        conn.close()


def detail(resp: httpx.Response) -> str:
    body = resp.json()
    return body["detail"] if isinstance(body["detail"], str) else json.dumps(body["detail"])


def no_part_files(logs_dir: Path) -> bool:
    return not [p for p in logs_dir.iterdir() if p.name.endswith(".part")]


# ----------------------------------------------------------------------------- basics


def test_health_openapi_and_index(client: httpx.Client, server: ServiceProcess) -> None:
    h = client.get("/api/health").json()
    assert h["status"] == "ok" and h["logs"] >= 1 and h["max_runs"] == 1
    assert set(h["runs"]) == {"queued", "running", "done", "failed", "cancelled"}
    spec = client.get("/openapi.json").json()
    paths = {(p, m) for p, ops in spec["paths"].items() for m in ops}
    for path, method in [
        ("/api/health", "get"),
        ("/api/datasets", "get"),
        ("/api/logs", "get"),
        ("/api/logs", "post"),
        ("/api/logs/{name}", "get"),
        ("/api/logs/{name}/frames/{frame}", "get"),
        ("/api/logs/{name}/associations", "get"),
        ("/api/logs/{name}/download", "get"),
        ("/api/logs/{name}/open", "post"),
        ("/api/runs", "post"),
        ("/api/runs/{run_id}", "get"),
        ("/api/runs/{run_id}", "delete"),
    ]:
        assert (path, method) in paths, f"{method.upper()} {path} missing from the OpenAPI"
    upload = spec["paths"]["/api/logs"]["post"]["requestBody"]["content"]
    assert {"multipart/form-data", "application/octet-stream"} <= set(upload)
    assert client.get("/docs").status_code == 200
    page = client.get("/")
    assert page.status_code == 200 and "Start a run" in page.text
    assert client.get("/static/index.js").status_code == 200
    # the newest run log is shown in the viewer from the start
    end = time.monotonic() + 60
    while not client.get("/api/viewer").json()["running"] and time.monotonic() < end:
        time.sleep(0.2)
    v = client.get("/api/viewer").json()
    assert v["running"] and v["log"] == "fixture.mcap" and v["port"] == server.viewer_port


def test_datasets_and_strategies(client: httpx.Client) -> None:
    from bpda_slam.core.config import Strategy
    from bpda_slam.datasets.registry import list_datasets

    got = client.get("/api/datasets").json()
    assert [d["name"] for d in got] == [i.name for i in list_datasets()]
    assert "sim:office" in {d["name"] for d in got}
    assert all(set(d) == {"name", "description", "has_ground_truth"} for d in got)
    assert client.get("/api/strategies").json() == [s.value for s in Strategy]


def test_list_and_detail_of_a_log(client: httpx.Client, logs_dir: Path, fixture_log: Any) -> None:
    logs = {i["name"]: i for i in client.get("/api/logs").json()}
    info = logs["fixture.mcap"]
    assert info["kind"] == "runlog" and info["strategy"] == "bpda-gmm"
    assert info["frames"] == fixture_log.num_frames == 60 and info["complete"] is True
    assert info["size"] == (logs_dir / "fixture.mcap").stat().st_size
    assert info["created"] == fixture_log.created
    assert info["metrics"]["frames"] == 60
    assert info["metrics"]["landmark_f1"] == pytest.approx(fixture_log.metrics["landmark_f1"])
    d = client.get("/api/logs/fixture.mcap").json()
    assert d["config"] == fixture_log.config and d["config"]["strategy"] == "bpda-gmm"
    assert d["summary"]["counts"] == fixture_log.counts
    assert "path" not in d["summary"], "the server's directory is not shown"
    assert str(logs_dir) not in json.dumps(d)


def test_frame_state_matches_the_log(client: httpx.Client, fixture_log: Any) -> None:
    from bpda_slam.app.service import FrameStateOut

    for t in (0, 31, fixture_log.num_frames - 1):
        resp = client.get(f"/api/logs/fixture.mcap/frames/{t}")
        assert resp.status_code == 200, resp.text
        body = resp.json()
        FrameStateOut.model_validate(body)  # the documented schema is what is served
        state = fixture_log.state_at(t)
        assert body["frame"] == t and body["num_frames"] == fixture_log.num_frames
        np.testing.assert_allclose(body["T_world_body"], state.T_world_body)
        assert [lm["id"] for lm in body["landmarks"]] == list(state.landmarks)
        assert len(body["detections"]) == len(state.detections)
        assert [a["index"] for a in body["associations"]] == [r.index for r in state.associations]
        assert [a["decision"] for a in body["associations"]] == [
            r.decision.value for r in state.associations
        ]
        traj = body["trajectory"]
        assert [p["frame"] for p in traj] == state.trajectory_frames.tolist()
        np.testing.assert_allclose(
            [p["translation"] for p in traj], state.trajectory_poses[:, :3, 3]
        )
    short = client.get("/api/logs/fixture.mcap/frames/5", params={"trajectory": False}).json()
    assert "trajectory" not in short and short["frame"] == 5
    resp = client.get("/api/logs/fixture.mcap/frames/60")
    assert resp.status_code == 404 and "frames 0..59" in detail(resp)
    assert client.get("/api/logs/fixture.mcap/frames/-1").status_code == 422
    assert client.get("/api/logs/fixture.mcap/frames/abc").status_code == 422


def test_associations_pages(client: httpx.Client, fixture_log: Any) -> None:
    every = [(r.frame, r.index) for r in fixture_log.all_associations()]
    page = client.get("/api/logs/fixture.mcap/associations", params={"limit": 7, "offset": 3})
    body = page.json()
    assert body["total"] == len(every) and body["offset"] == 3 and body["limit"] == 7
    assert [(a["frame"], a["index"]) for a in body["items"]] == every[3:10]
    amb = [(r.frame, r.index) for r in fixture_log.all_associations(ambiguous_only=True)]
    got: list[tuple[int, int]] = []
    offset = 0
    while True:
        b = client.get(
            "/api/logs/fixture.mcap/associations",
            params={"ambiguous": "true", "limit": 2, "offset": offset},
        ).json()
        assert b["total"] == len(amb) and b["ambiguous"] is True
        assert all(a["ambiguous"] for a in b["items"])
        got += [(a["frame"], a["index"]) for a in b["items"]]
        offset += 2
        if offset >= b["total"]:
            break
    assert got == amb
    end = client.get(
        "/api/logs/fixture.mcap/associations", params={"offset": len(every) + 5}
    ).json()
    assert end["items"] == [] and end["total"] == len(every)
    for bad in ({"limit": 0}, {"limit": 1001}, {"offset": -1}, {"ambiguous": "maybe"}):
        assert client.get("/api/logs/fixture.mcap/associations", params=bad).status_code == 422


def test_download(client: httpx.Client, logs_dir: Path) -> None:
    resp = client.get("/api/logs/fixture.mcap/download")
    assert resp.status_code == 200
    assert resp.content == (logs_dir / "fixture.mcap").read_bytes()
    assert "fixture.mcap" in resp.headers["content-disposition"]


# ----------------------------------------------------------------------------- unsafe names


TRAVERSALS = [
    "/api/logs/..%2F..%2Fetc%2Fpasswd",
    "/api/logs/..%2F..%2Fetc%2Fpasswd/download",
    "/api/logs/..%2F..%2Fetc%2Fpasswd/frames/0",
    "/api/logs/%2Fetc%2Fpasswd/download",
    "/api/logs/%2e%2e%2f%2e%2e%2fetc%2fpasswd/download",
    "/api/logs/../../etc/passwd",
    "/api/logs/..",
    "/api/logs/../download",
    "/api/logs/..%5C..%5Cetc%5Cpasswd/download",
    "/api/logs/.hidden.mcap/download",
    "/api/logs/fixture.mcap%00.txt/download",
    "/api/logs/%2E%2E/download",
]


@pytest.mark.parametrize("target", TRAVERSALS)
def test_traversal_attempts_are_refused(server: ServiceProcess, target: str) -> None:
    status, body = raw_get(server, target)
    assert 400 <= status < 500, (target, status)
    assert b"root:" not in body


def test_symlinks_out_of_the_directory_are_refused(
    client: httpx.Client, server: ServiceProcess, logs_dir: Path
) -> None:
    (logs_dir / "evil.mcap").symlink_to("/etc/passwd")
    (logs_dir / "alias.mcap").symlink_to(logs_dir / "fixture.mcap")
    try:
        for path in ("/api/logs/evil.mcap", "/api/logs/evil.mcap/download"):
            status, body = raw_get(server, path)
            assert status == 403 and b"root:" not in body
        names = [i["name"] for i in client.get("/api/logs").json()]
        assert "evil.mcap" not in names and "alias.mcap" in names
        assert client.get("/api/logs/alias.mcap/frames/3").status_code == 200
    finally:
        (logs_dir / "evil.mcap").unlink()
        (logs_dir / "alias.mcap").unlink()


def test_unknown_and_invalid_log_names(client: httpx.Client) -> None:
    for method, path in [
        ("GET", "/api/logs/nope.mcap"),
        ("GET", "/api/logs/nope.mcap/frames/0"),
        ("GET", "/api/logs/nope.mcap/associations"),
        ("GET", "/api/logs/nope.mcap/download"),
        ("POST", "/api/logs/nope.mcap/open"),
    ]:
        resp = client.request(method, path)
        assert resp.status_code == 404 and "nope.mcap" in detail(resp), (method, path)
    resp = client.get("/api/logs/fixture.txt")
    assert resp.status_code == 422 and "ending in .mcap" in detail(resp)


# ----------------------------------------------------------------------------- uploads


def test_upload_raw_and_never_overwrite(client: httpx.Client, logs_dir: Path) -> None:
    data = (logs_dir / "fixture.mcap").read_bytes()
    resp = client.post("/api/logs", params={"name": "up-raw.mcap"}, content=data)
    assert resp.status_code == 201, resp.text
    info = resp.json()
    assert info["name"] == "up-raw.mcap" and info["kind"] == "runlog" and info["frames"] == 60
    assert (logs_dir / "up-raw.mcap").read_bytes() == data
    again = client.post("/api/logs", params={"name": "up-raw.mcap"}, content=data[::-1])
    assert again.status_code == 409 and "already exists" in detail(again)
    clash = client.post("/api/logs", files={"file": ("fixture.mcap", data)})
    assert clash.status_code == 409
    assert (logs_dir / "fixture.mcap").read_bytes() == data
    assert no_part_files(logs_dir)


def test_upload_multipart_log_and_scenario(
    client: httpx.Client, logs_dir: Path, no_gt_scenario: Path
) -> None:
    data = (logs_dir / "fixture.mcap").read_bytes()
    resp = client.post("/api/logs", files={"file": ("up-form.mcap", data)})
    assert resp.status_code == 201 and resp.json()["name"] == "up-form.mcap"
    named = client.post(
        "/api/logs", files={"file": ("whatever.mcap", data)}, data={"name": "up-named.mcap"}
    )
    assert named.status_code == 201 and named.json()["name"] == "up-named.mcap"
    scen = client.post("/api/logs", files={"file": ("nogt.mcap", no_gt_scenario.read_bytes())})
    assert scen.status_code == 201, scen.text
    assert scen.json()["kind"] == "scenario" and scen.json()["frames"] == 30
    for path in ("/api/logs/nogt.mcap/frames/0", "/api/logs/nogt.mcap/associations"):
        resp = client.get(path)
        assert resp.status_code == 409 and "scenario, not a run log" in detail(resp)
    assert client.post("/api/logs/nogt.mcap/open").status_code == 409
    assert client.get("/api/logs/nogt.mcap").json()["summary"]["ground_truth"] is False


def test_corrupt_uploads_are_not_kept(client: httpx.Client, logs_dir: Path) -> None:
    rng = random.Random(1)
    good = (logs_dir / "fixture.mcap").read_bytes()
    before = sorted(p.name for p in logs_dir.iterdir())
    cases = {
        "noise.mcap": bytes(rng.randrange(256) for _ in range(5000)),
        "magic.mcap": b"\x89MCAP0\r\n" + bytes(rng.randrange(256) for _ in range(5000)),
        "empty.mcap": b"",
        "cut.mcap": good[:4000],  # the header and a little: no complete frame
    }
    for name, data in cases.items():
        resp = client.post("/api/logs", params={"name": name}, content=data)
        assert resp.status_code == 422, (name, resp.status_code, resp.text)
        assert name in detail(resp)
        assert str(logs_dir) not in detail(resp)
    assert sorted(p.name for p in logs_dir.iterdir()) == before
    for bad in ("../x.mcap", "x.txt", ".x.mcap", "a/b.mcap"):
        resp = client.post("/api/logs", params={"name": bad}, content=good)
        assert resp.status_code == 422 and "invalid log name" in detail(resp), bad
    resp = client.post("/api/logs", content=good)
    assert resp.status_code == 422 and "name the log" in detail(resp)
    assert sorted(p.name for p in logs_dir.iterdir()) == before


def test_oversized_uploads_are_refused(client: httpx.Client, logs_dir: Path) -> None:
    before = sorted(p.name for p in logs_dir.iterdir())
    big = b"\x89MCAP0\r\n" + os.urandom(int(UPLOAD_LIMIT_MB * 1024 * 1024) + 100_000)
    raw = client.post("/api/logs", params={"name": "big1.mcap"}, content=big)
    assert raw.status_code == 413 and "limit" in detail(raw)

    def chunks() -> Iterator[bytes]:  # no Content-Length: chunked transfer
        for i in range(0, len(big), 65536):
            yield big[i : i + 65536]

    streamed = client.post("/api/logs", params={"name": "big2.mcap"}, content=chunks())
    assert streamed.status_code == 413
    form = client.post("/api/logs", files={"file": ("big3.mcap", big)})
    assert form.status_code == 413
    assert sorted(p.name for p in logs_dir.iterdir()) == before
    assert client.get("/api/health").status_code == 200


# ----------------------------------------------------------------------------- runs


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ({"dataset": "sim:nowhere"}, "unknown dataset 'sim:nowhere'"),
        ({"dataset": "kitti"}, "unknown dataset 'kitti'"),
        ({"dataset": "missing.mcap"}, "no log of that name"),
        ({"dataset": "../../etc/passwd"}, "unknown dataset '../../etc/passwd'"),
        ({"dataset": "/etc/passwd"}, "unknown dataset '/etc/passwd'"),
        ({"dataset": "sim:office?framez=3"}, "unknown parameter 'framez'"),
        ({"dataset": "sim:office?frames=1"}, "'frames'"),
        ({"dataset": "sim:office", "strategy": "greedy"}, "unknown strategy 'greedy'"),
        (
            {"dataset": "sim:office", "overrides": {"tempering.enabeld": False}},
            "unknown configuration key 'tempering.enabeld'",
        ),
        (
            {"dataset": "sim:office", "overrides": {"frontend.alpha": -1}},
            "frontend.alpha",
        ),
        ({"dataset": "sim:office", "overrides": ["a=b"]}, "overrides"),
        ({"dataset": "sim:office", "colour": "red"}, "colour"),
        ({"strategy": "nn"}, "dataset"),
        ({"dataset": ""}, "dataset"),
    ],
)
def test_invalid_run_requests(client: httpx.Client, body: dict[str, Any], needle: str) -> None:
    resp = client.post("/api/runs", json=body)
    assert resp.status_code == 422, resp.text
    assert needle in detail(resp)


def test_run_requests_that_are_not_json(client: httpx.Client) -> None:
    resp = client.post(
        "/api/runs", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert resp.status_code == 422
    assert client.get("/api/runs/doesnotexist").status_code == 404
    assert client.delete("/api/runs/doesnotexist").status_code == 404


def test_run_over_http_matches_the_cli(
    client: httpx.Client, server: ServiceProcess, logs_dir: Path
) -> None:
    resp = client.post("/api/runs", json={"dataset": MATCH_SPEC, "strategy": "bpda-gmm"})
    assert resp.status_code == 202, resp.text
    run_id = resp.json()["id"]
    # the same run through the command line, meanwhile
    cli = subprocess.Popen(
        [sys.executable, "-m", "bpda_slam.app.cli", "run", MATCH_SPEC, "--metrics-json", "-"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    seen: list[tuple[str, int]] = []
    end = time.monotonic() + 240
    while time.monotonic() < end:
        s = client.get(f"/api/runs/{run_id}").json()
        seen.append((s["state"], s["progress"]["done"]))
        if s["state"] in ("done", "failed", "cancelled"):
            break
        time.sleep(0.1)
    out, err = cli.communicate(timeout=240)
    assert cli.returncode == 0, err
    assert s["state"] == "done", s
    assert s["progress"] == {"done": 150, "total": 150, "fraction": 1.0}
    dones = [d for _, d in seen]
    assert dones == sorted(dones), "progress never goes back"
    assert any(st == "running" and 0 < d < 150 for st, d in seen), "progress was reported"
    http_metrics, cli_metrics = s["metrics"], json.loads(out)
    assert set(http_metrics) == set(cli_metrics)
    for key, value in cli_metrics.items():
        if key in TIMING_KEYS:
            continue
        if isinstance(value, float):
            assert http_metrics[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
        else:
            assert http_metrics[key] == value, key
    # its log is kept under the announced name, with the same metrics
    assert s["log_available"] and s["log"].endswith(".mcap") and (logs_dir / s["log"]).is_file()
    info = client.get(f"/api/logs/{s['log']}").json()
    assert info["kind"] == "runlog" and info["frames"] == 150 and info["complete"]
    assert info["metrics"]["landmark_f1"] == pytest.approx(cli_metrics["landmark_f1"])
    assert no_part_files(logs_dir)
    assert client.delete(f"/api/runs/{run_id}").status_code == 409  # finished: cannot cancel


@pytest.fixture(scope="module")
def long_run(client: httpx.Client) -> dict[str, Any]:
    """A run long enough to outlast the load test; it is cancelled at the end."""
    resp = client.post("/api/runs", json={"dataset": LONG_SPEC, "strategy": "bpda-gmm"})
    assert resp.status_code == 202, resp.text
    return resp.json()


def test_runs_queue_beyond_max_runs(client: httpx.Client, long_run: dict[str, Any]) -> None:
    second = client.post("/api/runs", json={"dataset": "sim:office?frames=40"}).json()
    assert second["state"] == "queued"  # max_runs = 1 and the long run holds the slot
    end = time.monotonic() + 60
    while client.get(f"/api/runs/{long_run['id']}").json()["state"] != "running":
        assert time.monotonic() < end
        time.sleep(0.1)
    assert client.get(f"/api/runs/{second['id']}").json()["state"] == "queued"
    listed = {r["id"]: r["state"] for r in client.get("/api/runs").json()}
    assert listed[second["id"]] == "queued" and listed[long_run["id"]] == "running"
    cancelled = client.delete(f"/api/runs/{second['id']}")
    assert cancelled.status_code == 200 and cancelled.json()["state"] == "cancelled"
    assert client.delete(f"/api/runs/{second['id']}").status_code == 409
    assert client.get("/api/health").json()["runs"]["queued"] == 0


@pytest.mark.slow
def test_load_polling_frames_while_a_run_executes(
    client: httpx.Client, server: ServiceProcess, long_run: dict[str, Any]
) -> None:
    """20 clients poll random frames of a log for 10 s while the long run executes."""
    run_url = f"/api/runs/{long_run['id']}"
    end = time.monotonic() + 60
    while client.get(run_url).json()["progress"]["done"] < 1:
        assert time.monotonic() < end, "the long run did not start"
        time.sleep(0.1)
    done_before = client.get(run_url).json()["progress"]["done"]
    cache_before = client.get("/api/health").json()["frame_cache"]
    latencies: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    stop_at = time.monotonic() + LOAD_SECONDS

    def poll(seed: int) -> None:
        rng = random.Random(seed)
        mine: list[float] = []
        bad: list[str] = []
        with httpx.Client(base_url=server.url, timeout=30.0) as c:
            while time.monotonic() < stop_at:
                t = rng.randrange(60)
                t0 = time.perf_counter()
                try:
                    r = c.get(f"/api/logs/fixture.mcap/frames/{t}")
                    ok = r.status_code == 200 and r.json()["frame"] == t
                    if not ok:
                        bad.append(f"frame {t}: HTTP {r.status_code}")
                except httpx.HTTPError as exc:
                    bad.append(f"frame {t}: {type(exc).__name__}: {exc}")
                mine.append(time.perf_counter() - t0)
        with lock:
            latencies.extend(mine)
            errors.extend(bad)

    threads = [threading.Thread(target=poll, args=(i,)) for i in range(LOAD_CLIENTS)]
    t_start = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t_start
    after = client.get(run_url).json()
    assert after["state"] == "running", "the run executed during the whole test"
    cache = client.get("/api/health").json()["frame_cache"]
    ms = np.asarray(latencies) * 1e3
    result = {
        "clients": LOAD_CLIENTS,
        "seconds": round(wall, 2),
        "requests": len(ms),
        "errors": len(errors),
        "requests_per_s": round(len(ms) / wall, 1),
        "latency_ms": {
            "p50": round(float(np.percentile(ms, 50)), 2),
            "p95": round(float(np.percentile(ms, 95)), 2),
            "p99": round(float(np.percentile(ms, 99)), 2),
            "max": round(float(ms.max()), 2),
        },
        "run_frames_during_test": after["progress"]["done"] - done_before,
        "frame_cache": {
            "hits": cache["hits"] - cache_before["hits"],
            "misses": cache["misses"] - cache_before["misses"],
        },
        "endpoint": "GET /api/logs/fixture.mcap/frames/{frame} (60 frames, trajectory included)",
        "cpu_count": os.cpu_count(),
    }
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "service-load.json").write_text(json.dumps(result, indent=2) + "\n")
    print(
        f"\nload test: {result['requests']} requests from {LOAD_CLIENTS} clients in "
        f"{result['seconds']} s, {result['errors']} errors, p95 {result['latency_ms']['p95']} ms "
        f"(p50 {result['latency_ms']['p50']} ms); the run advanced "
        f"{result['run_frames_during_test']} frames meanwhile"
    )
    assert not errors, errors[:5]
    assert len(ms) >= LOAD_CLIENTS
    assert result["run_frames_during_test"] > 0


def test_cancel_a_running_run(
    client: httpx.Client, server: ServiceProcess, logs_dir: Path, long_run: dict[str, Any]
) -> None:
    url = f"/api/runs/{long_run['id']}"
    assert client.get(url).json()["state"] == "running"
    resp = client.delete(url)
    assert resp.status_code == 200 and resp.json()["cancel_requested"] is True
    s = server.wait_run(client, long_run["id"], timeout=60)
    assert s["state"] == "cancelled" and 0 < s["progress"]["done"] < 2000
    assert s["metrics"] is None and "cancelled" in s["error"]
    assert not (logs_dir / s["log"]).exists(), "a cancelled run's partial log is not kept"
    assert s["log"] not in [i["name"] for i in client.get("/api/logs").json()]
    assert client.get(f"/api/logs/{s['log']}").status_code == 404
    assert no_part_files(logs_dir)


def test_a_failing_run_reports_its_error(client: httpx.Client, server: ServiceProcess) -> None:
    """The oracle needs ground-truth ids; nogt.mcap (uploaded above) has none."""
    resp = client.post("/api/runs", json={"dataset": "nogt.mcap", "strategy": "oracle"})
    assert resp.status_code == 202, resp.text
    s = server.wait_run(client, resp.json()["id"], timeout=120)
    assert s["state"] == "failed", s
    assert "OracleError" in s["error"] and "ground-truth" in s["error"]
    assert s["metrics"] is None and not s["log_available"]
    assert client.get("/api/health").json()["status"] == "ok"
    # and the next run still works: a run on a log name replays that log's inputs
    ok = client.post(
        "/api/runs",
        json={"dataset": "fixture.mcap", "strategy": "nn", "overrides": {"seed": 3}},
    ).json()
    s2 = server.wait_run(client, ok["id"], timeout=120)
    assert s2["state"] == "done", s2
    assert s2["metrics"]["frames"] == 60 and s2["log"].startswith("fixture-nn-")


def _children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out += [int(x) for x in text]
    return out


def test_a_killed_worker_fails_the_run_not_the_server(
    client: httpx.Client, server: ServiceProcess, logs_dir: Path
) -> None:
    run = client.post("/api/runs", json={"dataset": "sim:office?frames=600"}).json()
    end = time.monotonic() + 60
    while client.get(f"/api/runs/{run['id']}").json()["progress"]["done"] < 1:
        assert time.monotonic() < end, "the run did not start"
        time.sleep(0.1)
    assert server.proc is not None
    workers = [
        pid
        for pid in _children(server.proc.pid)
        if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()
        and b"resource_tracker" not in Path(f"/proc/{pid}/cmdline").read_bytes()
    ]
    assert len(workers) == 1, workers
    os.kill(workers[0], 9)
    s = server.wait_run(client, run["id"], timeout=60)
    assert s["state"] == "failed" and "exit code -9" in s["error"], s
    assert client.get("/api/health").json()["status"] == "ok"
    assert not (logs_dir / s["log"]).exists() and no_part_files(logs_dir)


def test_open_logs_in_the_viewer(client: httpx.Client, server: ServiceProcess) -> None:
    a = client.post("/api/logs/up-raw.mcap/open")
    assert a.status_code == 200, a.text
    body = a.json()
    assert body["running"] and body["log"] == "up-raw.mcap" and body["port"] == server.viewer_port
    assert body["url"] == f"http://127.0.0.1:{server.viewer_port}/"
    page = httpx.get(body["url"], timeout=30)
    assert page.status_code == 200 and "<html" in page.text.lower()
    t0 = time.monotonic()
    b = client.post("/api/logs/up-raw.mcap/open").json()  # shown already: nothing restarts
    assert b == body and time.monotonic() - t0 < 2.0
    assert client.get("/api/viewer").json()["log"] == "up-raw.mcap"
    assert client.get("/api/health").json()["viewer"]["log"] == "up-raw.mcap"


def test_serve_command_options() -> None:
    from typer.testing import CliRunner

    from bpda_slam.app.cli import app

    res = CliRunner().invoke(app, ["serve", "--help"])
    assert res.exit_code == 0
    for opt in ("--host", "--port", "--logs", "--viewer-port", "--max-runs", "--max-upload-mb"):
        assert opt in res.output
    bad = CliRunner().invoke(app, ["serve", "--max-runs", "0"])
    assert bad.exit_code != 0
