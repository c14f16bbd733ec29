"""Tests of the scenario file format (DESIGN.md §6): round trip, an independent hand-written
file, every validation rule (fatal vs skipped), truncation, and the fast paths' agreement with
the reference implementations they stand in for."""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from jsonschema import Draft202012Validator
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from bpda_slam.core.geometry import T_from_quat, exp_se3, quat_from_T
from bpda_slam.core.types import (
    Detection,
    Frame,
    GroundTruthLandmark,
    Odometry,
    SensorModel,
    is_spd,
)
from bpda_slam.datasets import scenario as sc
from bpda_slam.datasets.base import InMemoryDataset
from bpda_slam.datasets.registry import open_dataset
from bpda_slam.datasets.scenario import (
    ScenarioError,
    ScenarioTruncatedWarning,
    ScenarioWriter,
    iter_scenario,
    load_schema,
    read_scenario,
    schema_bytes,
    write_scenario,
)

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "datasets" / "schemas"
SCHEMA_NAMES = ["bpda.Odometry", "bpda.Detections", "bpda.Pose", "bpda.Landmarks"]
CLASSES = ("chair", "table", "plant", "lamp")
K = len(CLASSES)


# --------------------------------------------------------------------------------------------
# Synthetic data sets (the simulator is not used: these tests stand alone)
# --------------------------------------------------------------------------------------------


def random_spd(rng: np.random.Generator, n: int, floor: float = 0.05) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A @ A.T * 0.1 + floor * np.eye(n)


def make_dataset(
    n_frames: int = 25,
    *,
    seed: int = 0,
    gt: bool = True,
    max_detections: int = 6,
    sensor: SensorModel | None = SensorModel(12.0, 90.0, 60.0),
    description: str = "synthetic test scenario",
) -> InMemoryDataset:
    """Random walk poses, random detections of every kind: with a ground-truth id, false
    positives (``gt_landmark`` null), without ground truth, with and without score, and
    frames with no detections."""
    rng = np.random.default_rng(seed)
    landmarks = tuple(
        GroundTruthLandmark(100 + j, rng.uniform(-20, 20, 3), int(rng.integers(K)))
        for j in range(12)
    )
    frames = []
    T_world_body = np.eye(4)
    for t in range(n_frames):
        delta = exp_se3(rng.normal(0, 0.2, 6)) if t else exp_se3(rng.normal(0, 1.0, 6))
        T_world_body = T_world_body @ delta
        detections = []
        for i in range(int(rng.integers(0, max_detections + 1)) if t % 7 else 0):
            kind = (t + i) % 4
            has_gt = gt and kind != 2
            detections.append(
                Detection(
                    position=rng.normal(0, 5, 3),
                    covariance=random_spd(rng, 3),
                    class_probs=rng.dirichlet(np.ones(K)),
                    score=None if kind == 3 else float(rng.uniform()),
                    gt_landmark=100 + int(rng.integers(12)) if has_gt and kind != 1 else None,
                    has_gt=has_gt,
                )
            )
        frames.append(
            Frame(
                index=t,
                stamp=0.1 * t + 5.0,
                odometry=Odometry(delta, random_spd(rng, 6, 1e-3)),
                detections=tuple(detections),
                T_world_body_gt=T_world_body.copy() if gt else None,
            )
        )
    return InMemoryDataset(
        name="synthetic",
        class_names=CLASSES,
        frames=frames,
        sensor=sensor,
        ground_truth_landmarks=landmarks if gt else None,
        description=description,
    )


def assert_frames_equal(a: Frame, b: Frame, atol: float = 1e-12) -> None:
    assert a.index == b.index
    assert a.stamp == b.stamp
    np.testing.assert_allclose(a.odometry.T_prev_curr, b.odometry.T_prev_curr, atol=atol)
    np.testing.assert_array_equal(a.odometry.covariance, b.odometry.covariance)
    if a.T_world_body_gt is None:
        assert b.T_world_body_gt is None
    else:
        np.testing.assert_allclose(a.T_world_body_gt, b.T_world_body_gt, atol=atol)
    assert a.skipped_detections == b.skipped_detections
    assert len(a.detections) == len(b.detections)
    for d, e in zip(a.detections, b.detections, strict=True):
        np.testing.assert_array_equal(d.position, e.position)
        np.testing.assert_array_equal(d.covariance, e.covariance)
        np.testing.assert_allclose(d.class_probs, e.class_probs, rtol=1e-15, atol=1e-15)
        assert (d.score, d.gt_landmark, d.has_gt) == (e.score, e.gt_landmark, e.has_gt)


# --------------------------------------------------------------------------------------------
# An independent minimal writer: plain mcap.writer.Writer + json, no project code
# --------------------------------------------------------------------------------------------

SCHEMA_OF = {
    "/odometry": "bpda.Odometry",
    "/detections": "bpda.Detections",
    "/ground_truth/poses": "bpda.Pose",
    "/ground_truth/landmarks": "bpda.Landmarks",
}
META = {"format_version": "1", "classes": json.dumps(list(CLASSES))}
EYE3 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
EYE6 = np.eye(6).reshape(-1).tolist()


def write_raw(
    path: Path,
    messages: Iterable[tuple[str, Any]],
    *,
    metadata: dict[str, str] | None = META,
    metadata_last: bool = False,
    summary: bool = True,
    schema_names: dict[str, str] | None = None,
    message_encoding: str = "json",
    schema_encoding: str = "jsonschema",
) -> Path:
    """Write a scenario by hand. ``messages`` are ``(topic, payload)`` in file order; a dict
    payload is encoded with ``json.dumps`` (which writes ``NaN``/``Infinity`` tokens), bytes
    are written as they are. Channels are registered at their first message."""
    names = {**SCHEMA_OF, **(schema_names or {})}
    with open(path, "wb") as f:
        if summary:
            writer = Writer(f, chunk_size=4096)
        else:
            writer = Writer(
                f,
                chunk_size=4096,
                index_types=IndexType.NONE,
                repeat_channels=False,
                repeat_schemas=False,
                use_statistics=False,
                use_summary_offsets=False,
            )
        writer.start()
        if metadata is not None and not metadata_last:
            writer.add_metadata("bpda.scenario", metadata)
        channels: dict[str, int] = {}
        for seq, (topic, payload) in enumerate(messages):
            if topic not in channels:
                name = names.get(topic, "foo.Unknown")
                file = SCHEMA_DIR / f"{name}.json"
                data = file.read_bytes() if file.exists() else b"{}"
                schema_id = writer.register_schema(name, schema_encoding, data)
                channels[topic] = writer.register_channel(topic, message_encoding, schema_id)
            data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
            writer.add_message(channels[topic], log_time=seq, data=data, publish_time=seq)
        if metadata is not None and metadata_last:
            writer.add_metadata("bpda.scenario", metadata)
        writer.finish()
    return path


def odo(
    frame: int,
    *,
    t: Iterable[float] | None = None,
    cov: list[float] | None = None,
    q: Iterable[float] = (0.0, 0.0, 0.0, 1.0),
    stamp: float | None = None,
) -> dict:
    return {
        "frame": frame,
        "stamp": float(frame) if stamp is None else stamp,
        "delta": {"translation": list(t or (1.0, 0.0, 0.0)), "rotation": list(q)},
        "covariance": list(EYE6 if cov is None else cov),
    }


def det(
    position: Iterable[float] = (2.0, 1.0, 0.5),
    *,
    cov: list[float] | None = None,
    probs: Iterable[float] = (0.7, 0.1, 0.1, 0.1),
    **extra: Any,
) -> dict:
    return {
        "position": list(position),
        "covariance": list(EYE3 if cov is None else cov),
        "class_probs": list(probs),
        **extra,
    }


def dets(frame: int, items: list[dict]) -> dict:
    return {"frame": frame, "stamp": float(frame), "detections": items}


def simple_messages(n: int = 4, per_frame: int = 2) -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for f in range(n):
        out.append(("/odometry", odo(f)))
        out.append(("/detections", dets(f, [det((f, i, 0.0)) for i in range(per_frame)])))
    return out


def fatal(path: Path) -> str:
    with pytest.raises(ScenarioError) as info:
        read_scenario(path)
    return str(info.value)


# --------------------------------------------------------------------------------------------
# Schemas and the writer
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", [*SCHEMA_NAMES, "bpda.scenario.metadata"])
def test_schema_files_are_draft_2020_12_and_packaged(name: str) -> None:
    schema = load_schema(name)
    Draft202012Validator.check_schema(schema)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema["title"] == name.removesuffix(".metadata")
    assert schema_bytes(name) == (SCHEMA_DIR / f"{name}.json").read_bytes()


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4])
def test_round_trip_equals_including_ground_truth(
    tmp_path: Path, compression: CompressionType
) -> None:
    ds = make_dataset()
    path = write_scenario(ds, tmp_path / "rt.mcap", compression=compression)
    assert not list(tmp_path.glob("*.partial"))
    back = read_scenario(path)
    assert back.name == "rt"
    assert back.class_names == CLASSES
    assert back.sensor == ds.sensor
    assert back.description == ds.description
    assert len(back) == len(ds)
    for a, b in zip(ds, back, strict=True):
        assert_frames_equal(a, b)
    assert back.ground_truth_landmarks is not None and ds.ground_truth_landmarks is not None
    for lm, lm2 in zip(ds.ground_truth_landmarks, back.ground_truth_landmarks, strict=True):
        assert (lm.id, lm.class_index) == (lm2.id, lm2.class_index)
        np.testing.assert_array_equal(lm.position, lm2.position)
    assert back.extra["skipped"] == [] and back.extra["truncated"] is None
    assert back.extra["source_indices"] == {}
    assert back.skipped_detections == 0


def test_round_trip_without_ground_truth_or_sensor(tmp_path: Path) -> None:
    ds = make_dataset(gt=False, sensor=None, description="")
    back = read_scenario(write_scenario(ds, tmp_path / "nogt.mcap", description="override"))
    assert back.sensor is None and back.ground_truth_landmarks is None
    assert back.description == "override"
    for a, b in zip(ds, back, strict=True):
        assert_frames_equal(a, b)
    with open(tmp_path / "nogt.mcap", "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert topics == {"/odometry", "/detections"}


def test_written_file_follows_section_6(tmp_path: Path) -> None:
    ds = make_dataset(n_frames=15)
    path = write_scenario(ds, tmp_path / "s.mcap")
    validators = {n: Draft202012Validator(json.loads(schema_bytes(n))) for n in SCHEMA_NAMES}
    per_topic: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        (meta,) = [m for m in reader.iter_metadata() if m.name == "bpda.scenario"]
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json"
            assert schema.encoding == "jsonschema" and schema.name == SCHEMA_OF[channel.topic]
            assert schema.data == (SCHEMA_DIR / f"{schema.name}.json").read_bytes()
            msg = json.loads(message.data)
            validators[schema.name].validate(msg)
            if "stamp" in msg:
                assert message.log_time == round(msg["stamp"] * 1e9)
            per_topic.setdefault(channel.topic, []).append(msg)
    assert meta.metadata["format_version"] == "1"
    assert json.loads(meta.metadata["classes"]) == list(CLASSES)
    assert json.loads(meta.metadata["sensor"]) == {
        "max_range": 12.0,
        "horizontal_fov_deg": 90.0,
        "vertical_fov_deg": 60.0,
    }
    assert meta.metadata["description"] == "synthetic test scenario"
    n = len(ds)
    assert [m["frame"] for m in per_topic["/odometry"]] == list(range(n))
    assert [m["frame"] for m in per_topic["/detections"]] == list(range(n))  # even empty
    assert [m["frame"] for m in per_topic["/ground_truth/poses"]] == list(range(n))
    assert len(per_topic["/ground_truth/landmarks"]) == 1
    assert {lm["class"] for lm in per_topic["/ground_truth/landmarks"][0]["landmarks"]} <= set(
        CLASSES
    )
    assert any(not m["detections"] for m in per_topic["/detections"])
    for frame, msg in zip(ds, per_topic["/detections"], strict=True):
        for d, j in zip(frame.detections, msg["detections"], strict=True):
            assert ("gt_landmark" in j) == d.has_gt
            if d.has_gt:
                assert j["gt_landmark"] == d.gt_landmark  # null for a false positive
            assert ("score" in j) == (d.score is not None)
            assert j["covariance"] == d.covariance.reshape(-1).tolist()  # row-major
    odo0 = per_topic["/odometry"][0]
    T0 = ds[0].odometry.T_prev_curr
    np.testing.assert_allclose(odo0["delta"]["rotation"], quat_from_T(T0), atol=1e-15)
    assert odo0["delta"]["translation"] == T0[:3, 3].tolist()


def test_writer_rejects_bad_frames(tmp_path: Path) -> None:
    ds = make_dataset(n_frames=3)
    with pytest.raises(ScenarioError, match="class names must be unique"):
        ScenarioWriter(tmp_path / "w.mcap", ["a", "a"])
    with ScenarioWriter(tmp_path / "w.mcap", CLASSES) as writer:
        with pytest.raises(ScenarioError, match=r"frame 1: frames must be written as 0, 1, 2"):
            writer.write_frame(ds[1])
        writer.write_frame(ds[0])
        assert writer.frames_written == 1
    with ScenarioWriter(tmp_path / "w2.mcap", ("a", "b")) as writer:
        frame = next(f for f in ds if f.detections)
        frame = Frame(0, frame.stamp, frame.odometry, frame.detections)
        with pytest.raises(ScenarioError, match=r"class_probs: has 4 entries, expected 2"):
            writer.write_frame(frame)


def test_docs_example_writes_a_readable_scenario(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The plain-mcap example of docs/formats.md ("Scenario files") works as printed."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "formats.md").read_text()
    section = text[text.index("## Scenario files") :]
    code = section[section.index("```python\n") + len("```python\n") :]
    code = code[: code.index("```")]
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "docs/formats.md", "exec"), {})
    ds = read_scenario("my_run.mcap")
    assert len(ds) == 100 and ds.class_names == ("chair", "table", "plant")
    assert ds.sensor == SensorModel(8.0, 90.0, 60.0) and ds.skipped_detections == 0
    np.testing.assert_allclose(ds[0].odometry.T_prev_curr, np.eye(4), atol=1e-15)
    assert ds[5].detections[0].score == 0.9


def test_registry_opens_scenario_paths(tmp_path: Path) -> None:
    path = write_scenario(make_dataset(n_frames=5), tmp_path / "reg.mcap")
    ds = open_dataset(str(path))
    assert ds.name == "reg" and len(ds) == 5


# --------------------------------------------------------------------------------------------
# Streaming and files written by someone else
# --------------------------------------------------------------------------------------------


def test_iter_scenario_streams_frames_with_header_first(tmp_path: Path) -> None:
    ds = make_dataset(n_frames=200, max_detections=8)
    path = write_scenario(ds, tmp_path / "stream.mcap", chunk_size=2048)
    with iter_scenario(path) as reader:
        header = reader.header
        assert header.class_names == CLASSES and header.format_version == "1"
        assert header.sensor == ds.sensor
        frames = iter(reader)
        first = next(frames)
        assert isinstance(first, Frame) and first.index == 0
        assert reader.bytes_read < reader.size / 4  # streaming, not read-all-then-yield
        rest = list(frames)
    assert len(rest) == len(ds) - 1
    assert reader.ground_truth_landmarks is not None
    assert len(reader.ground_truth_landmarks) == 12


@pytest.mark.parametrize("summary", [True, False], ids=["summary", "no-summary"])
def test_independent_writer_interleaved_channels(tmp_path: Path, summary: bool) -> None:
    """A file as another program might write it: /detections registered first and two frames
    ahead of /odometry, ground truth trailing, an unknown channel, metadata at the end, a frame
    without a detections message, optional fields absent or null."""
    n = 6
    odometry = {
        f: odo(f, t=(f + 1.0, 0.5, 0.0), q=(0.0, 0.0, math.sin(0.05 * f), math.cos(0.05 * f)))
        for f in range(n)
    }
    detections = {
        f: dets(
            f,
            [
                det((f, 0.0, 1.0), score=0.5, gt_landmark=7),
                det((f, 1.0, 1.0), probs=(0.25,) * 4, gt_landmark=None, score=None),
            ],
        )
        for f in range(n)
        if f != 3
    }
    detections[5]["detections"] = []
    poses = {
        f: {
            "frame": f,
            "stamp": float(f),
            "translation": [f, 0.0, 0.0],
            "rotation": [0.0, 0.0, 0.0, 1.0],
        }
        for f in range(n)
        if f != 1
    }
    landmarks = {"landmarks": [{"id": 7, "position": [1.0, 2.0, 3.0], "class": "lamp"}]}
    messages: list[tuple[str, Any]] = [
        ("/detections", detections[0]),
        ("/camera/info", {"anything": [1, 2]}),
        ("/detections", detections[1]),
    ]
    det_frames = [f for f in detections if f > 1]
    pose_frames = sorted(poses)
    for f in range(n):
        messages.append(("/odometry", odometry[f]))
        if det_frames:
            messages.append(("/detections", detections[det_frames.pop(0)]))
        if f >= 2:
            messages.append(("/ground_truth/poses", poses[pose_frames.pop(0)]))
    messages += [("/ground_truth/poses", poses[f]) for f in pose_frames]
    messages.append(("/ground_truth/landmarks", landmarks))
    meta = {**META, "sensor": json.dumps({"max_range": 8.5})}
    path = write_raw(
        tmp_path / "other.mcap", messages, metadata=meta, metadata_last=True, summary=summary
    )

    ds = read_scenario(path)
    assert ds.class_names == CLASSES and ds.description == ""
    assert ds.sensor == SensorModel(8.5, 360.0, 180.0)
    assert [f.index for f in ds] == list(range(n))
    for f, frame in enumerate(ds):
        assert frame.stamp == float(f)
        expected = T_from_quat(
            np.array([f + 1.0, 0.5, 0.0]),
            np.array([0.0, 0.0, math.sin(0.05 * f), math.cos(0.05 * f)]),
        )
        np.testing.assert_allclose(frame.odometry.T_prev_curr, expected, atol=1e-15)
        np.testing.assert_array_equal(frame.odometry.covariance, np.eye(6))
        if f in (3, 5):
            assert frame.detections == ()
        else:
            a, b = frame.detections
            np.testing.assert_array_equal(a.position, [f, 0.0, 1.0])
            assert (a.score, a.gt_landmark, a.has_gt) == (0.5, 7, True)
            assert (b.score, b.gt_landmark, b.has_gt) == (None, None, True)
            np.testing.assert_array_equal(b.class_probs, [0.25] * 4)
            np.testing.assert_array_equal(a.covariance, np.eye(3))
        if f == 1:
            assert frame.T_world_body_gt is None
        else:
            assert frame.T_world_body_gt is not None
            np.testing.assert_array_equal(frame.T_world_body_gt[:3, 3], [f, 0.0, 0.0])
    (lm,) = ds.ground_truth_landmarks or ()
    assert (lm.id, lm.class_index) == (7, CLASSES.index("lamp"))


def test_detections_without_gt_field_have_no_ground_truth(tmp_path: Path) -> None:
    path = write_raw(tmp_path / "x.mcap", simple_messages(2))
    frame = read_scenario(path)[1]
    assert all(not d.has_gt and d.gt_landmark is None and d.score is None for d in frame.detections)


# --------------------------------------------------------------------------------------------
# Fatal errors
# --------------------------------------------------------------------------------------------


def test_not_an_mcap_file(tmp_path: Path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_text("odometry,1,2,3\n")
    assert fatal(path) == (
        f"{path}: not an MCAP file (it starts with b'odometry', not the MCAP magic "
        "b'\\x89MCAP0\\r\\n')"
    )


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    path.write_bytes(b"")
    assert fatal(path) == f"{path}: empty file (0 bytes), not an MCAP scenario"


def test_missing_file(tmp_path: Path) -> None:
    assert "cannot open" in fatal(tmp_path / "nope.mcap")


@pytest.mark.parametrize(
    ("metadata", "fragment"),
    [
        (None, "missing metadata record 'bpda.scenario' (with format_version and classes)"),
        ({"format_version": "1"}, "metadata bpda.scenario, field classes: missing (required)"),
        (
            {"classes": json.dumps(list(CLASSES))},
            "metadata bpda.scenario, field format_version: missing (required)",
        ),
        (
            {**META, "format_version": "2"},
            "metadata bpda.scenario, field format_version: unsupported format_version '2'",
        ),
        (
            {**META, "classes": "chair, table"},
            "metadata bpda.scenario, field classes: not valid JSON",
        ),
        (
            {**META, "classes": "[]"},
            "metadata bpda.scenario, field classes: has 0 entries, expected at least 1",
        ),
        ({**META, "classes": '["a", "a"]'}, "field classes: ['a', 'a'] has non-unique elements"),
        (
            {**META, "sensor": '{"max_range": -1}'},
            "metadata bpda.scenario, field sensor.max_range: -1 is less than or equal to",
        ),
        (
            {**META, "sensor": '{"max_range": NaN}'},
            "metadata bpda.scenario, field sensor.max_range: not finite",
        ),
        (
            {**META, "sensor": '{"horizontal_fov_deg": 90}'},
            "field sensor.max_range: missing (required)",
        ),
    ],
)
def test_bad_metadata(tmp_path: Path, metadata: dict | None, fragment: str) -> None:
    path = write_raw(tmp_path / "m.mcap", simple_messages(), metadata=metadata)
    assert fragment in fatal(path)


def test_missing_odometry_channel(tmp_path: Path) -> None:
    messages = [m for m in simple_messages() if m[0] != "/odometry"]
    for summary in (True, False):
        path = write_raw(tmp_path / f"o{summary}.mcap", messages, summary=summary)
        assert fatal(path) == (
            f"{path}: channel /odometry: the file has no /odometry channel; it is required "
            "(one message per frame)"
        )


def test_missing_detections_channel(tmp_path: Path) -> None:
    messages = [m for m in simple_messages() if m[0] != "/detections"]
    for summary in (True, False):
        path = write_raw(tmp_path / f"d{summary}.mcap", messages, summary=summary)
        assert fatal(path) == (
            f"{path}: channel /detections: the file has no /detections channel; it is "
            "required: write one bpda.Detections message per frame, with an empty list when "
            "nothing was seen"
        )


def test_wrong_schema_name(tmp_path: Path) -> None:
    path = write_raw(tmp_path / "s.mcap", simple_messages(), schema_names={"/odometry": "foo.Bar"})
    assert fatal(path) == (
        f"{path}: channel /odometry: has schema 'foo.Bar', expected schema 'bpda.Odometry'"
    )


def test_wrong_encodings(tmp_path: Path) -> None:
    path = write_raw(tmp_path / "e.mcap", simple_messages(), message_encoding="cbor")
    assert "channel /odometry: message encoding is 'cbor', expected 'json'" in fatal(path)
    path = write_raw(tmp_path / "s.mcap", simple_messages(), schema_encoding="protobuf")
    assert "channel /odometry: schema encoding is 'protobuf', expected 'jsonschema'" in fatal(path)


def _with(messages: list[tuple[str, Any]], index: int, payload: Any) -> list[tuple[str, Any]]:
    out = list(messages)
    out[index] = (out[index][0], payload)
    return out


BAD_COV6 = np.diag([1.0, 1.0, -1.0, 1.0, 1.0, 1.0]).reshape(-1).tolist()
ASYM_COV6 = (np.eye(6) + np.triu(np.full((6, 6), 0.1), 1)).reshape(-1).tolist()


@pytest.mark.parametrize(
    ("payload", "fragment"),
    [
        (
            {k: v for k, v in odo(2).items() if k != "covariance"},
            "channel /odometry, frame 2, field covariance: missing (required)",
        ),
        (
            {**odo(2), "covariance": EYE6[:35]},
            "channel /odometry, frame 2, field covariance: has 35 entries, expected at least 36",
        ),
        (
            {**odo(2), "frame": "2"},
            "channel /odometry, message 2 of the channel, field frame: expected integer, got a "
            "string",
        ),
        (
            {**odo(2), "delta": {"translation": [1.0, 0.0, 0.0]}},
            "channel /odometry, frame 2, field delta.rotation: missing (required)",
        ),
        ({**odo(2), "stamp": None}, "channel /odometry, frame 2, field stamp: expected number"),
        (
            odo(2, cov=[math.nan, *EYE6[1:]]),
            "channel /odometry, frame 2, field covariance: contains NaN or infinite values",
        ),
        (
            odo(2, t=(1.0, math.inf, 0.0)),
            "channel /odometry, frame 2, field delta.translation: contains NaN or infinite values",
        ),
        (odo(2, stamp=math.nan), "channel /odometry, frame 2, field stamp: not finite"),
        (
            odo(2, cov=BAD_COV6),
            "channel /odometry, frame 2, field covariance: not symmetric positive definite",
        ),
        (
            odo(2, cov=ASYM_COV6),
            "channel /odometry, frame 2, field covariance: not symmetric positive definite",
        ),
        (
            odo(2, q=(0.0, 0.0, 0.0, 2.0)),
            "channel /odometry, frame 2, field delta.rotation: quaternion norm 2 is not 1",
        ),
        (
            odo(1),
            "channel /odometry, frame 1: frame duplicated: frames must increase on each "
            "channel (previous frame 1)",
        ),
        (odo(0), "channel /odometry, frame 0: frame out of order"),
        (
            odo(3),
            "channel /odometry, frame 3: odometry frames must be consecutive: frame 3 "
            "follows frame 1 (frame 2 is missing)",
        ),
        (b"{not json", "channel /odometry, message 2 of the channel: message is not valid JSON"),
    ],
)
def test_bad_odometry_is_fatal(tmp_path: Path, payload: Any, fragment: str) -> None:
    path = write_raw(tmp_path / "o.mcap", _with(simple_messages(), 4, payload))  # frame 2
    message = fatal(path)
    assert message.startswith(f"{path}: ")
    assert fragment in message


def test_first_odometry_frame_must_be_zero(tmp_path: Path) -> None:
    messages = [("/odometry", odo(1)), ("/detections", dets(1, []))]
    assert "channel /odometry, frame 1: the first odometry frame must be 0" in fatal(
        write_raw(tmp_path / "z.mcap", messages)
    )


@pytest.mark.parametrize(
    ("payload", "fragment"),
    [
        (
            {"frame": 2, "detections": []},
            "channel /detections, frame 2, field stamp: missing (required)",
        ),
        (
            {"frame": 2, "stamp": 2.0, "detections": {}},
            "channel /detections, frame 2, field detections: expected array, got an object",
        ),
        (
            {"frame": 2, "stamp": math.inf, "detections": []},
            "channel /detections, frame 2, field stamp: not finite",
        ),
        (dets(1, []), "channel /detections, frame 1: frame duplicated"),
        (
            dets(0, []),
            "channel /detections, frame 0: frame out of order: frames must increase "
            "on each channel (previous frame 1)",
        ),
    ],
)
def test_bad_detections_envelope_is_fatal(tmp_path: Path, payload: Any, fragment: str) -> None:
    path = write_raw(tmp_path / "d.mcap", _with(simple_messages(), 5, payload))  # frame 2
    assert fragment in fatal(path)


def test_detections_for_a_frame_without_odometry(tmp_path: Path) -> None:
    messages = [*simple_messages(3), ("/detections", dets(5, [det()]))]
    assert fatal(write_raw(tmp_path / "x.mcap", messages)).endswith(
        "channel /detections, frame 5: no /odometry message for this frame (the last odometry "
        "frame is 2)"
    )


def test_bad_ground_truth_is_fatal(tmp_path: Path) -> None:
    pose = {"frame": 1, "stamp": 1.0, "translation": [0.0, 0.0, 0.0], "rotation": [0, 0, 0, 1]}
    messages = [
        *simple_messages(3),
        ("/ground_truth/poses", pose),
        ("/ground_truth/poses", {**pose, "frame": 0}),
    ]
    assert "channel /ground_truth/poses, frame 0: frame out of order" in fatal(
        write_raw(tmp_path / "p.mcap", messages)
    )
    lms = {"landmarks": [{"id": 1, "position": [0, 0, 0], "class": "sofa"}]}
    assert "channel /ground_truth/landmarks, field landmarks[0].class: unknown class 'sofa'" in (
        fatal(
            write_raw(tmp_path / "l.mcap", [*simple_messages(2), ("/ground_truth/landmarks", lms)])
        )
    )


# --------------------------------------------------------------------------------------------
# Skipped detections
# --------------------------------------------------------------------------------------------

ASYM3 = [1.0, 0.2, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
NEG3 = [-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
SINGULAR3 = [1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0]


@pytest.mark.parametrize(
    ("bad", "field", "reason"),
    [
        (det((1.0, math.nan, 0.0)), "position", "contains NaN or infinite values"),
        (det(cov=[*EYE3[:8], math.inf]), "covariance", "contains NaN or infinite values"),
        (det(cov=ASYM3), "covariance", "not symmetric positive definite"),
        (det(cov=NEG3), "covariance", "not symmetric positive definite"),
        (det(cov=SINGULAR3), "covariance", "not symmetric positive definite"),
        (det(probs=(0.5, 0.5)), "class_probs", "has 2 entries, expected 4 (one per class)"),
        (det(probs=(0.5, 0.5, 0.5, 0.5)), "class_probs", "sums to 2, not 1 (tolerance 0.001)"),
        (
            det(probs=(0.7, 0.1, 0.1, 0.098)),
            "class_probs",
            "sums to 0.998, not 1 (tolerance 0.001)",
        ),
        (det(probs=(1.2, -0.2, 0.0, 0.0)), "class_probs", "has a negative entry"),
        (det(probs=(math.nan, 0.5, 0.5, 0.0)), "class_probs", "contains NaN or infinite values"),
        (det(score=math.nan), "score", "contains NaN or infinite values"),
        (det((1.0, 2.0)), "position", "has 2 entries, expected at least 3"),
        ({"position": [1.0, 2.0, 3.0], "covariance": EYE3}, "class_probs", "missing (required)"),
        (det(gt_landmark="7"), "gt_landmark", "expected integer or null, got a string"),
        ("not a detection", "detection", "expected object, got a string"),
    ],
)
def test_malformed_detection_is_skipped_and_counted(
    tmp_path: Path, bad: Any, field: str, reason: str
) -> None:
    good = [det((0.0, 0.0, 1.0)), det((2.0, 0.0, 1.0))]
    messages = _with(simple_messages(3), 3, dets(1, [good[0], bad, good[1]]))
    ds = read_scenario(write_raw(tmp_path / "skip.mcap", messages))
    assert [f.skipped_detections for f in ds] == [0, 1, 0]
    assert ds.skipped_detections == 1
    assert ds.extra["skipped"] == [{"frame": 1, "index": 1, "field": field, "reason": reason}]
    assert [d.position[0] for d in ds[1].detections] == [0.0, 2.0]
    assert ds.extra["source_indices"] == {1: (0, 2)}


def test_probabilities_within_tolerance_are_kept_and_normalised(tmp_path: Path) -> None:
    messages = _with(simple_messages(2), 1, dets(0, [det(probs=(0.7, 0.1, 0.1, 0.0995))]))
    (d,) = read_scenario(write_raw(tmp_path / "tol.mcap", messages))[0].detections
    assert d.class_probs.sum() == pytest.approx(1.0, abs=1e-15)


def test_several_skips_in_several_frames(tmp_path: Path) -> None:
    messages = simple_messages(4)
    messages = _with(messages, 1, dets(0, [det(probs=(1.0,)), det(probs=(1.0,))]))
    messages = _with(messages, 7, dets(3, [det(), det(cov=NEG3), det()]))
    ds = read_scenario(write_raw(tmp_path / "many.mcap", messages))
    assert [f.skipped_detections for f in ds] == [2, 0, 0, 1]
    assert [(s["frame"], s["index"]) for s in ds.extra["skipped"]] == [(0, 0), (0, 1), (3, 1)]
    assert ds.extra["source_indices"] == {0: (), 3: (0, 2)}


# --------------------------------------------------------------------------------------------
# Truncation
# --------------------------------------------------------------------------------------------


def _read_cut(source: Path, cut: int, tmp_path: Path) -> tuple[InMemoryDataset, list[str]]:
    path = tmp_path / f"cut{cut}.mcap"
    path.write_bytes(source.read_bytes()[:cut])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = read_scenario(path)
    return ds, [str(w.message) for w in caught if w.category is ScenarioTruncatedWarning]


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4])
def test_truncated_file_yields_frames_before_the_damage(
    tmp_path: Path, compression: CompressionType
) -> None:
    ds = make_dataset(n_frames=60, max_detections=4)
    source = write_scenario(ds, tmp_path / "full.mcap", chunk_size=3000, compression=compression)
    with open(source, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    chunk_starts = [c.chunk_start_offset for c in chunks]
    data_end = chunks[-1].chunk_start_offset + chunks[-1].chunk_length  # then indexes, DataEnd
    # The first chunks hold the schemas and the landmarks: frame 0 is complete from chunk 3 on.
    cuts = sorted(
        {
            *np.linspace(chunk_starts[3], data_end + 20, 9).astype(int).tolist(),
            chunk_starts[4],
            chunk_starts[4] + 1,
            chunk_starts[-1] + 50,
        }
    )
    previous = 0
    for cut in cuts:
        back, caught = _read_cut(source, cut, tmp_path)
        n = len(back)
        assert 0 < n <= len(ds)
        assert n >= previous  # more bytes never give fewer frames
        previous = n
        for a, b in zip(ds, back, strict=False):
            assert_frames_equal(a, b)
        note = back.extra["truncated"]
        assert note is not None and note == caught[0]
        assert note.startswith(f"{tmp_path / f'cut{cut}.mcap'}: truncated or damaged at byte")
        assert f"of {cut} (" in note and f"stopped after frame {n - 1}" in note
    assert previous == len(ds)  # the cut after the last chunk loses no frame
    # A cut at a chunk boundary names that offset: the chunk before it is whole.
    back, _ = _read_cut(source, chunk_starts[3], tmp_path)
    assert f"at byte offset {chunk_starts[3]} of {chunk_starts[3]}" in back.extra["truncated"]
    assert "the file ends before the MCAP footer" in back.extra["truncated"]


def test_truncated_inside_a_big_chunk_recovers_its_complete_blocks(tmp_path: Path) -> None:
    ds = make_dataset(n_frames=400, max_detections=6)
    source = write_scenario(ds, tmp_path / "big.mcap")  # chunks of 1 MB (uncompressed)
    with open(source, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    chunk = chunks[-1]
    before = len(_read_cut(source, chunk.chunk_start_offset, tmp_path)[0]) if chunks[1:] else 0
    back, caught = _read_cut(
        source, chunk.chunk_start_offset + int(0.8 * chunk.chunk_length), tmp_path
    )
    assert len(back) > before + 50
    for a, b in zip(ds, back, strict=False):
        assert_frames_equal(a, b)
    assert f"at byte offset {chunk.chunk_start_offset} of" in caught[0]
    assert "messages recovered from the cut chunk" in caught[0]


def test_truncated_footer_only_loses_nothing(tmp_path: Path) -> None:
    ds = make_dataset(n_frames=10)
    source = write_scenario(ds, tmp_path / "f.mcap")
    back, caught = _read_cut(source, source.stat().st_size - 3, tmp_path)
    assert len(back) == len(ds) and back.extra["truncated"] is None and not caught


def test_truncated_before_metadata_or_first_frame_is_fatal(tmp_path: Path) -> None:
    source = write_scenario(make_dataset(n_frames=30), tmp_path / "s.mcap", chunk_size=2000)
    data = source.read_bytes()
    for cut, fragment in [
        (5, "truncated: only 5 bytes, the MCAP magic is not complete"),
        (
            30,
            "missing metadata record 'bpda.scenario' (with format_version and classes) (the "
            "file is truncated or damaged at byte offset",
        ),
        (400, "no complete frame before the damage (the file is truncated or damaged at byte"),
    ]:
        path = tmp_path / f"c{cut}.mcap"
        path.write_bytes(data[:cut])
        assert fragment in fatal(path)


def test_file_without_summary_is_read_by_streaming(tmp_path: Path) -> None:
    path = write_raw(tmp_path / "ns.mcap", simple_messages(5), summary=False)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is None or not summary.channels
    assert len(read_scenario(path)) == 5


def test_corrupt_chunk_stops_reading_before_it(tmp_path: Path) -> None:
    ds = make_dataset(n_frames=60, max_detections=4)
    source = write_scenario(ds, tmp_path / "full.mcap", chunk_size=3000)
    with open(source, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[6]
    before, _ = _read_cut(source, chunk.chunk_start_offset, tmp_path)
    data = bytearray(source.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length - 30] ^= 0xFF  # inside its records
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    with pytest.warns(ScenarioTruncatedWarning):
        back = read_scenario(damaged)
    assert len(back) == len(before)
    for a, b in zip(ds, back, strict=False):
        assert_frames_equal(a, b)
    note = back.extra["truncated"]
    assert f"at byte offset {chunk.chunk_start_offset} of {len(data)}" in note
    assert "incomplete or corrupt record" in note


# --------------------------------------------------------------------------------------------
# The fast paths agree with what they replace
# --------------------------------------------------------------------------------------------

_json_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-3, 40),
    st.floats(allow_nan=True),
    st.text(max_size=3),
)


def _mutations(msg: Any) -> st.SearchStrategy[Any]:
    """Messages near a valid one: one node replaced, removed or an array resized."""

    def paths(x: Any, prefix: tuple = ()) -> list[tuple]:
        out = [prefix]
        if isinstance(x, dict):
            for k, v in x.items():
                out += paths(v, (*prefix, k))
        elif isinstance(x, list):
            for i, v in enumerate(x):
                out += paths(v, (*prefix, i))
        return out

    all_paths = paths(msg)

    @st.composite
    def mutate(draw: st.DrawFn) -> Any:
        m = json.loads(json.dumps(msg))
        path = draw(st.sampled_from(all_paths))
        action = draw(st.sampled_from(["replace", "delete", "grow", "shrink"]))
        if not path:
            return draw(_json_scalars)
        parent = m
        for p in path[:-1]:
            parent = parent[p]
        key = path[-1]
        if action == "replace" or (
            action in ("grow", "shrink") and not isinstance(parent[key], list)
        ):
            parent[key] = draw(
                st.one_of(_json_scalars, st.lists(_json_scalars, max_size=4), st.just({}))
            )
        elif action == "delete":
            del parent[key]
        elif action == "grow":
            parent[key].append(draw(_json_scalars))
        elif parent[key]:
            parent[key].pop()
        return m

    return mutate()


def _valid_messages() -> dict[str, dict]:
    frame = next(f for f in make_dataset(n_frames=12) if len(f.detections) >= 3)
    return {
        "bpda.Odometry": sc.odometry_message(frame),
        "bpda.Detections": sc.detections_message(frame),
        "bpda.Pose": sc.pose_message(frame.index, frame.stamp, np.eye(4)),
        "bpda.Landmarks": {"landmarks": [{"id": 3, "position": [1, 2, 3], "class": "chair"}]},
    }


VALID = _valid_messages()


@pytest.mark.parametrize("name", SCHEMA_NAMES)
def test_fast_check_accepts_valid_messages(name: str) -> None:
    validator = sc._validator(name)
    assert validator.fast(VALID[name])
    assert validator.errors(VALID[name]) == []


@pytest.mark.parametrize("name", SCHEMA_NAMES)
@settings(
    max_examples=100, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(data=st.data())
def test_fast_check_is_conservative(name: str, data: st.DataObject) -> None:
    """Whatever the fast check accepts, the full jsonschema validator accepts."""
    validator = sc._validator(name)
    msg = data.draw(_mutations(VALID[name]))
    if validator.fast(msg):
        assert validator.validator.is_valid(msg), msg


def test_fast_check_refuses_unknown_keywords() -> None:
    with pytest.raises(RuntimeError, match="unsupported schema keywords"):
        sc._compile_fast({"type": "array", "uniqueItems": True})


def _spd_battery(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    out = [random_spd(rng, n) for _ in range(30)]
    out += [np.eye(n) * s for s in (1e-14, 1e-12, 1e-11, 1e-9, 1e-6, 1e6)]
    for eig in (1e-13, 1e-12, 2e-12, 1e-11, 1e-10, 1e-8, 0.0, -1e-12, -1.0):
        Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
        out.append(Q @ np.diag([eig, *rng.uniform(0.5, 2.0, n - 1)]) @ Q.T)
    for eps in (1e-12, 1e-10, 5e-10, 2e-9, 1e-6):
        A = random_spd(rng, n)
        A[0, 1] += eps
        out.append(A)
    big = random_spd(rng, n) * 1e4
    out += [big, -big, np.zeros((n, n)), rng.normal(size=(n, n))]
    return out


@pytest.mark.parametrize("n", [3, 6])
def test_spd_check_agrees_with_core(n: int) -> None:
    rng = np.random.default_rng(n)
    for C in _spd_battery(rng, n):
        assert sc._is_spd_flat(C.reshape(-1).tolist(), n) == is_spd(C), C


def test_quaternion_helpers_agree_with_core_geometry() -> None:
    rng = np.random.default_rng(5)
    for i in range(300):
        T = exp_se3(rng.normal(0, 2, 6))
        if i < 3:
            T[:3, :3] = [np.diag([1, -1, -1]), np.diag([-1, 1, -1]), np.diag([-1, -1, 1])][i]
        np.testing.assert_allclose(sc._quat_from_T(T), quat_from_T(T), atol=1e-14)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q) * rng.uniform(0.9995, 1.0005)
        t = rng.normal(size=3)
        np.testing.assert_allclose(
            sc._T_from_quat(t.tolist(), q.tolist()), T_from_quat(t, q), atol=1e-14
        )
    with pytest.raises(ValueError, match=r"quaternion norm 1\.01 is not 1"):
        sc._T_from_quat([0, 0, 0], [0, 0, 0, 1.01])


def test_trusted_construction_equals_the_checked_one() -> None:
    rng = np.random.default_rng(2)
    cov = random_spd(rng, 3)
    probs = rng.dirichlet(np.ones(K))
    checked = Detection(np.ones(3), cov, probs, 0.5, None, True)
    (trusted,) = sc.ScenarioReader._build_detections(
        [
            {
                "position": [1.0, 1.0, 1.0],
                "covariance": cov.reshape(-1).tolist(),
                "class_probs": probs.tolist(),
                "score": 0.5,
                "gt_landmark": None,
            }
        ],
        K,
    )
    for field in Detection.__dataclass_fields__:
        a, b = getattr(checked, field), getattr(trusted, field)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b)
            assert a.dtype == b.dtype and a.shape == b.shape
        else:
            assert a == b
    odometry = sc._trusted(Odometry, T_prev_curr=np.eye(4), covariance=np.eye(6))
    assert vars(odometry).keys() == vars(Odometry(np.eye(4), np.eye(6))).keys()
    with pytest.raises(TypeError, match="missing fields"):
        sc._trusted(Odometry, T_prev_curr=np.eye(4))
