"""Tests of the ROS 2 bag reader (``datasets/ros2/``, docs/ros2.md).

Every bag here is written with ``rosbags`` (an implementation independent of the
``mcap-ros2-support`` decoder the reader uses), with the vision_msgs 4.x message definitions
registered from their text. A simulated world converted to a bag reads back as the same frames,
and the estimator gives the same metrics on both (the acceptance criterion).
"""

from __future__ import annotations

import dataclasses
import functools
import shutil
import threading
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation

from bpda_slam.core.geometry import quat_from_T
from bpda_slam.core.types import Frame
from bpda_slam.datasets import ros2
from bpda_slam.datasets.base import InMemoryDataset
from bpda_slam.datasets.registry import open_dataset
from bpda_slam.datasets.ros2 import (
    OdometryCovariance,
    OdometryNoise,
    Ros2BagError,
    Ros2BagTruncatedWarning,
    StampSource,
    TopicInfo,
    is_ros2_bag,
    list_topics,
    read_ros2_bag,
    ros_pose_covariance_to_tangent,
    tangent_to_ros_pose_covariance,
)
from bpda_slam.datasets.status import FileState

# vision_msgs 4.x (ROS 2 Humble and later), written out as message definition text.
VISION_MSGS = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"
    ),
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\n"
        "vision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox3D bbox\n"
        "string id\n"
    ),
    "vision_msgs/msg/Detection3DArray": (
        "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n"
    ),
}
ODOM = "nav_msgs/msg/Odometry"
DETS = "vision_msgs/msg/Detection3DArray"
BASE_NS = 1_700_000_000 * 10**9  # bags carry epoch stamps
TIMING_KEYS = {"runtime_s", "frames_per_s"}


@functools.cache
def typestore() -> Any:
    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def msg(name: str, **fields: Any) -> Any:
    return typestore().types[name](**fields)


def header(stamp_ns: int, frame_id: str) -> Any:
    t = msg("builtin_interfaces/msg/Time", sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    return msg("std_msgs/msg/Header", stamp=t, frame_id=frame_id)


def vec3(x: float, y: float, z: float, name: str = "geometry_msgs/msg/Vector3") -> Any:
    return msg(name, x=float(x), y=float(y), z=float(z))


def pose(T: np.ndarray) -> Any:
    q = quat_from_T(T)
    return msg(
        "geometry_msgs/msg/Pose",
        position=vec3(*T[:3, 3], name="geometry_msgs/msg/Point"),
        orientation=msg("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]),
    )


def odometry(
    stamp_ns: int, T: np.ndarray, cov36: np.ndarray, frame: str = "odom", child: str = "base_link"
) -> bytes:
    zero = vec3(0, 0, 0)
    m = msg(
        ODOM,
        header=header(stamp_ns, frame),
        child_frame_id=child,
        pose=msg(
            "geometry_msgs/msg/PoseWithCovariance",
            pose=pose(T),
            covariance=np.asarray(cov36, dtype=float).reshape(36),
        ),
        twist=msg(
            "geometry_msgs/msg/TwistWithCovariance",
            twist=msg("geometry_msgs/msg/Twist", linear=zero, angular=zero),
            covariance=np.zeros(36),
        ),
    )
    return bytes(typestore().serialize_cdr(m, ODOM))


@dataclasses.dataclass
class Det:
    """One detection to write: position, 3x3 covariance (None: zeros), hypotheses, id."""

    position: Sequence[float]
    hyps: Sequence[tuple[str, float]]
    covariance: np.ndarray | None = None
    id: str = ""
    frame_id: str | None = None  # None: the array's frame


def detections(stamp_ns: int, dets: Sequence[Det], frame_id: str = "base_link") -> bytes:
    items = []
    for d in dets:
        T = np.eye(4)
        T[:3, 3] = d.position
        results = []
        for j, (cid, score) in enumerate(d.hyps):
            cov = np.zeros((6, 6))
            if j == 0 and d.covariance is not None:
                cov[:3, :3] = d.covariance
            results.append(
                msg(
                    "vision_msgs/msg/ObjectHypothesisWithPose",
                    hypothesis=msg(
                        "vision_msgs/msg/ObjectHypothesis", class_id=cid, score=float(score)
                    ),
                    pose=msg(
                        "geometry_msgs/msg/PoseWithCovariance",
                        pose=pose(T),
                        covariance=cov.reshape(36),
                    ),
                )
            )
        items.append(
            msg(
                "vision_msgs/msg/Detection3D",
                header=header(stamp_ns, frame_id if d.frame_id is None else d.frame_id),
                results=results,
                bbox=msg("vision_msgs/msg/BoundingBox3D", center=pose(T), size=vec3(0.5, 0.5, 0.5)),
                id=d.id,
            )
        )
    m = msg(DETS, header=header(stamp_ns, frame_id), detections=items)
    return bytes(typestore().serialize_cdr(m, DETS))


def tf_static(edges: Sequence[tuple[str, str, np.ndarray]]) -> bytes:
    transforms = []
    for parent, child, T in edges:
        q = quat_from_T(T)
        transforms.append(
            msg(
                "geometry_msgs/msg/TransformStamped",
                header=header(0, parent),
                child_frame_id=child,
                transform=msg(
                    "geometry_msgs/msg/Transform",
                    translation=vec3(*T[:3, 3]),
                    rotation=msg("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]),
                ),
            )
        )
    m = msg("tf2_msgs/msg/TFMessage", transforms=transforms)
    return bytes(typestore().serialize_cdr(m, "tf2_msgs/msg/TFMessage"))


def write_bag(
    path: Path,
    messages: Sequence[tuple[str, str, int, bytes]],
    compression: CompressionMode | None = None,
    empty_topics: Sequence[tuple[str, str]] = (),
) -> Path:
    """A rosbag2 directory with ``(topic, type, log_time_ns, data)`` in the given order (and
    channels without messages for ``empty_topics``); returns the directory (its single storage
    file is ``path / f"{path.name}.mcap"``)."""
    w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if compression is not None:
        w.set_compression(compression, CompressionFormat.ZSTD)
    with w:
        conns: dict[str, Any] = {}
        for topic, typ in empty_topics:
            conns[topic] = w.add_connection(topic, typ, typestore=typestore())
        for topic, typ, t, data in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=typestore())
            w.write(conns[topic], t, data)
    return path


def mcap_of(bag: Path) -> Path:
    return bag / f"{bag.name}.mcap"


# --------------------------------------------------------------------------------------------
# A data set -> bag conversion (what a ROS 2 pipeline would have recorded)
# --------------------------------------------------------------------------------------------


def absolute_odometry(ds: Sequence[Frame]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Absolute poses and their tangent covariances, propagated through composition
    (``Sigma_k = Ad(Delta^-1) Sigma_{k-1} Ad(Delta^-1)^T + Q_k``, with GTSAM's adjoint)."""
    poses, covs = [], []
    for f in ds:
        if not poses:
            T, S = f.odometry.T_prev_curr, f.odometry.covariance
        else:
            D = f.odometry.T_prev_curr
            A = gtsam.Pose3(D).inverse().AdjointMap()
            T, S = poses[-1] @ D, A @ covs[-1] @ A.T + f.odometry.covariance
        poses.append(T)
        covs.append(S)
    return poses, covs


def stamp_ns(f: Frame) -> int:
    return BASE_NS + round(f.stamp * 1e9)


def dataset_messages(
    ds: InMemoryDataset,
    *,
    sensor_frame: str = "base_link",
    T_body_sensor: np.ndarray | None = None,
    odom_topic: str = "/odom",
    det_topic: str = "/detections",
) -> list[tuple[str, str, int, bytes]]:
    """The odometry and detections messages of a data set, in frame order. Detections carry
    their non-zero class probabilities as hypotheses, their covariance in ``results[0]``'s pose
    covariance and the ground-truth landmark id (``""`` for a false positive) as ``id``."""
    T_sensor_body = np.eye(4) if T_body_sensor is None else np.linalg.inv(T_body_sensor)
    R_sb = T_sensor_body[:3, :3]
    out = []
    for f, T, S in zip(ds, *absolute_odometry(ds), strict=True):
        t = stamp_ns(f)
        out.append(
            (odom_topic, ODOM, t, odometry(t, T, tangent_to_ros_pose_covariance(S, T[:3, :3])))
        )
        dets = [
            Det(
                position=R_sb @ d.position + T_sensor_body[:3, 3],
                hyps=[(ds.class_names[k], p) for k, p in enumerate(d.class_probs) if p > 0],
                covariance=R_sb @ d.covariance @ R_sb.T,
                id="" if d.gt_landmark is None else str(d.gt_landmark),
            )
            for d in f.detections
        ]
        out.append((det_topic, DETS, t, detections(t, dets, sensor_frame)))
    return out


def with_ground_truth(bag_ds: InMemoryDataset, original: InMemoryDataset) -> InMemoryDataset:
    """The bag's data set with the simulator's ground truth (a bag has none) grafted on."""
    frames = [
        dataclasses.replace(f, T_world_body_gt=o.T_world_body_gt)
        for f, o in zip(bag_ds, original, strict=True)
    ]
    return dataclasses.replace(
        bag_ds, frames=frames, ground_truth_landmarks=original.ground_truth_landmarks
    )


def assert_same_frames(got: Sequence[Frame], want: Sequence[Frame], tol: float = 1e-9) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert g.index == w.index
        assert g.stamp - BASE_NS / 1e9 == pytest.approx(w.stamp, abs=1e-6)
        np.testing.assert_allclose(g.odometry.T_prev_curr, w.odometry.T_prev_curr, atol=tol)
        np.testing.assert_allclose(
            g.odometry.covariance, w.odometry.covariance, rtol=1e-9, atol=1e-16
        )
        assert len(g.detections) == len(w.detections)
        for a, b in zip(g.detections, w.detections, strict=True):
            np.testing.assert_allclose(a.position, b.position, atol=tol)
            np.testing.assert_allclose(a.covariance, b.covariance, atol=tol)
            np.testing.assert_allclose(a.class_probs, b.class_probs, atol=tol)
            assert a.score == pytest.approx(b.score, abs=tol)
            assert (a.gt_landmark, a.has_gt) == (b.gt_landmark, b.has_gt)


@pytest.fixture(scope="module")
def sim() -> InMemoryDataset:
    return open_dataset("sim:office?frames=100")


@pytest.fixture(scope="module")
def sim_bag(sim: InMemoryDataset, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_bag(tmp_path_factory.mktemp("sim") / "office", dataset_messages(sim))


def small_world(n: int = 6) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """``(stamp_ns, T_world_body, ROS covariance)`` of a short planar drive at 10 Hz."""
    out = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", 0.1 * i).as_matrix()
        T[:3, 3] = [0.5 * i, 0.1 * i, 0.0]
        out.append((BASE_NS + i * 100_000_000, T, np.eye(6).reshape(36) * 1e-3 * (i + 1)))
    return out


def small_bag(
    path: Path,
    dets: Sequence[Sequence[Det]] | None = None,
    *,
    frame_id: str = "base_link",
    extra: Sequence[tuple[str, str, int, bytes]] = (),
    odom_topic: str = "/odom",
    det_topic: str = "/detections",
    n: int = 6,
) -> Path:
    """Odometry and detections at the same stamps; by default one chair per frame."""
    world = small_world(n)
    if dets is None:
        dets = [[Det([2.0, 0.0, 0.5], [("chair", 0.8), ("table", 0.2)], 0.01 * np.eye(3))]] * n
    messages = list(extra)
    for (t, T, cov), ds in zip(world, dets, strict=True):
        messages.append((odom_topic, ODOM, t, odometry(t, T, cov)))
        if det_topic:
            messages.append((det_topic, DETS, t, detections(t, ds, frame_id)))
    return write_bag(path, messages)


# --------------------------------------------------------------------------------------------
# Conventions
# --------------------------------------------------------------------------------------------


def test_ros_covariance_conversion_matches_sampling() -> None:
    """A ROS pose covariance (parent-frame axes, x y z rx ry rz) converted to GTSAM's tangent
    covariance is the covariance of ``Logmap(T^-1 T_sample)`` for samples drawn in the ROS
    convention (translation added in the parent frame, rotation about its fixed axes)."""
    rng = np.random.default_rng(3)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [0.7, -0.3, 0.2]).as_matrix()
    T[:3, 3] = [4.0, -2.0, 1.0]
    A = rng.normal(size=(6, 6)) * 0.01
    C_ros = A @ A.T + 1e-5 * np.eye(6)
    xs = rng.multivariate_normal(np.zeros(6), C_ros, size=10000)
    xi = np.empty_like(xs)
    for i, x in enumerate(xs):
        S = np.eye(4)
        S[:3, :3] = Rotation.from_rotvec(x[3:]).as_matrix() @ T[:3, :3]
        S[:3, 3] = T[:3, 3] + x[:3]
        xi[i] = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(T) @ S))
    want = np.cov(xi.T)
    got = ros_pose_covariance_to_tangent(C_ros.reshape(36), T[:3, :3])
    assert np.abs(got - want).max() < 0.05 * np.abs(want).max()
    back = tangent_to_ros_pose_covariance(got, T[:3, :3])
    np.testing.assert_allclose(back, C_ros.reshape(36), atol=1e-15)


def test_adjoint_matches_gtsam() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        T = gtsam.Pose3.Expmap(rng.normal(size=6)).matrix()
        np.testing.assert_allclose(ros2._adjoint(T), gtsam.Pose3(T).AdjointMap(), atol=1e-12)


def test_class_probs_rules() -> None:
    index = {"chair": 0, "table": 1, "sofa": 2}
    # All classes listed, sum 1: only normalised.
    np.testing.assert_allclose(
        ros2._class_probs([("chair", 0.5), ("table", 0.3), ("sofa", 0.2)], index, 3),
        [0.5, 0.3, 0.2],
    )
    # Unassigned mass spread uniformly over the unlisted classes.
    np.testing.assert_allclose(ros2._class_probs([("chair", 0.7)], index, 3), [0.7, 0.15, 0.15])
    # Unknown classes' mass is removed by renormalising; the unassigned rest is spread.
    np.testing.assert_allclose(
        ros2._class_probs([("chair", 0.5), ("lamp", 0.3)], index, 3),
        np.array([0.5, 0.1, 0.1]) / 0.7,
    )
    np.testing.assert_allclose(
        ros2._class_probs([("chair", 0.6), ("lamp", 0.4)], index, 3), [1.0, 0.0, 0.0]
    )
    # Scores summing above 1 are normalised; repeated ids add up.
    np.testing.assert_allclose(
        ros2._class_probs([("chair", 1.0), ("table", 0.5), ("table", 0.5)], index, 3),
        [0.5, 0.5, 0.0],
    )
    assert ros2._class_probs([("lamp", 0.9)], index, 3) is None
    assert ros2._class_probs([("chair", 0.0), ("table", 0.0), ("sofa", 0.0)], index, 3) is None


def test_odometry_noise_model() -> None:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.2]).as_matrix()
    T[:3, 3] = [1.0, 0.0, 0.0]
    m = OdometryNoise(
        translation_per_m=0.1, rotation_per_rad=0.5, translation_floor=0.01, rotation_floor=0.001
    )
    np.testing.assert_allclose(np.diag(m.covariance(T)), [0.101**2] * 3 + [0.11**2] * 3)
    with pytest.raises(ValueError, match="translation_floor"):
        OdometryNoise(translation_floor=0.0)


# --------------------------------------------------------------------------------------------
# Round trip and acceptance
# --------------------------------------------------------------------------------------------


def test_sim_round_trip(sim: InMemoryDataset, sim_bag: Path) -> None:
    """A simulated world written as a rosbag2 directory reads back as the same frames: the
    relative odometry covariance is recovered exactly from the propagated absolute ones."""
    got = read_ros2_bag(sim_bag, classes=sim.class_names, id_is_ground_truth=True)
    assert got.class_names == sim.class_names
    assert got.extra["odometry_covariance"] == {"difference": len(sim) - 1, "model": 0}
    assert got.extra["truncated"] is None
    assert got.extra["skipped"] == []
    assert (got.extra["world_frame"], got.extra["body_frame"]) == ("odom", "base_link")
    assert_same_frames(list(got), list(sim))


def test_single_mcap_file_and_class_inference(sim: InMemoryDataset, sim_bag: Path) -> None:
    """The storage file alone is a bag too; without ``classes`` the class ids seen are used
    (sorted), which permutes the probability vectors accordingly."""
    got = read_ros2_bag(mcap_of(sim_bag))
    assert got.class_names == tuple(sorted(sim.class_names))
    perm = [sim.class_names.index(c) for c in got.class_names]
    for g, w in zip(got[3].detections, sim[3].detections, strict=True):
        np.testing.assert_allclose(g.class_probs, w.class_probs[perm], atol=1e-12)
        assert not g.has_gt


@pytest.mark.slow
def test_acceptance_same_metrics_as_scenario(sim: InMemoryDataset, sim_bag: Path) -> None:
    """Acceptance: the estimator gives the same metrics on the bag as on the world itself."""
    from bpda_slam.app.run import build_config, run

    bag = read_ros2_bag(
        sim_bag, classes=sim.class_names, id_is_ground_truth=True, sensor=sim.sensor
    )
    bag = with_ground_truth(bag, sim)
    want = run(sim, build_config()).metrics
    got = run(bag, build_config()).metrics
    assert set(got) == set(want)
    for key, value in want.items():
        if key in TIMING_KEYS or key.endswith("_ms_p50") or key.endswith("_ms_p95"):
            continue
        if isinstance(value, float):
            assert got[key] == pytest.approx(value, abs=1e-6), key
        else:
            assert got[key] == value, key


# --------------------------------------------------------------------------------------------
# Topics
# --------------------------------------------------------------------------------------------


def test_list_topics_and_discovery(tmp_path: Path) -> None:
    chatter = typestore().serialize_cdr(
        msg("std_msgs/msg/String", data="hi"), "std_msgs/msg/String"
    )
    bag = small_bag(
        tmp_path / "b",
        extra=[("/chatter", "std_msgs/msg/String", BASE_NS, bytes(chatter))],
        odom_topic="/wheel/odom",
        det_topic="/objects",
    )
    topics = list_topics(bag)
    assert topics == [
        TopicInfo("/chatter", "std_msgs/msg/String", 1),
        TopicInfo("/objects", DETS, 6),
        TopicInfo("/wheel/odom", ODOM, 6),
    ]
    assert list_topics(mcap_of(bag)) == topics
    ds = read_ros2_bag(bag)
    assert (ds.extra["odom_topic"], ds.extra["detections_topic"]) == ("/wheel/odom", "/objects")
    assert len(ds) == 6 and ds.class_names == ("chair", "table")
    assert is_ros2_bag(bag) and is_ros2_bag(mcap_of(bag))


def test_list_topics_without_summary(tmp_path: Path) -> None:
    """A file without its summary section (a killed recorder) is counted by reading it."""
    bag = small_bag(tmp_path / "b")
    with open(mcap_of(bag), "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    end = max(c.chunk_start_offset + c.chunk_length for c in summary.chunk_indexes)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(mcap_of(bag).read_bytes()[:end])  # the chunks only: no DataEnd, no footer
    with pytest.warns(Ros2BagTruncatedWarning):
        topics = list_topics(cut)
    assert [(t.name, t.count) for t in topics] == [("/detections", 6), ("/odom", 6)]


def test_missing_detections_topic_lists_topics(tmp_path: Path) -> None:
    bag = small_bag(tmp_path / "b", det_topic="")
    with pytest.raises(Ros2BagError, match=r"no topic of type vision_msgs/msg/Detection3DArray"):
        read_ros2_bag(bag)
    with pytest.raises(Ros2BagError, match=r"/odom \[nav_msgs/msg/Odometry\] \(6\)"):
        read_ros2_bag(bag)


def test_given_topic_missing_or_wrong_type(tmp_path: Path) -> None:
    bag = small_bag(tmp_path / "b")
    with pytest.raises(Ros2BagError, match="no odometry topic '/nope'") as err:
        read_ros2_bag(bag, odom_topic="/nope")
    assert err.value.topic == "/nope"
    assert "/detections [vision_msgs/msg/Detection3DArray] (6)" in str(err.value)
    with pytest.raises(Ros2BagError, match="has type vision_msgs/msg/Detection3DArray, expected"):
        read_ros2_bag(bag, odom_topic="/detections")


def test_several_odometry_topics_need_a_choice(tmp_path: Path) -> None:
    (t, T, cov) = small_world(1)[0]
    bag = small_bag(tmp_path / "b", extra=[("/odom2", ODOM, t, odometry(t, T, cov))])
    with pytest.raises(
        Ros2BagError,
        match=r"several topics of type nav_msgs/msg/Odometry.*/odom, /odom2; pass odom_topic",
    ):
        read_ros2_bag(bag)
    assert len(read_ros2_bag(bag, odom_topic="/odom")) == 6
    # A second odometry channel without messages does not make the choice ambiguous.
    world = small_world(2)
    messages = []
    for t, T, c in world:
        messages += [("/odom", ODOM, t, odometry(t, T, c)), ("/d", DETS, t, detections(t, []))]
    quiet = write_bag(tmp_path / "q", messages, empty_topics=[("/odom_unused", ODOM)])
    assert TopicInfo("/odom_unused", ODOM, 0) in list_topics(quiet)
    assert read_ros2_bag(quiet, classes=["chair"]).extra["odom_topic"] == "/odom"


# --------------------------------------------------------------------------------------------
# Classes, covariances, synchronisation
# --------------------------------------------------------------------------------------------


def test_unknown_classes(tmp_path: Path) -> None:
    dets = [
        [
            Det([1, 0, 0], [("chair", 0.6), ("lamp", 0.4)]),
            Det([2, 0, 0], [("lamp", 0.9)]),  # all unknown: skipped
            Det([3, 0, 0], [("table", 0.5)]),
        ]
    ] * 3
    bag = small_bag(tmp_path / "b", dets, n=3)
    ds = read_ros2_bag(bag, classes="chair,table,sofa")
    assert ds.class_names == ("chair", "table", "sofa")
    f = ds[0]
    assert len(f.detections) == 2 and f.skipped_detections == 1
    np.testing.assert_allclose(f.detections[0].class_probs, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(f.detections[1].class_probs, [0.25, 0.5, 0.25])
    assert f.detections[0].score == 0.6
    assert ds.extra["unknown_classes"] == ["lamp"]
    assert ds.extra["source_indices"][0] == (0, 2)
    skip = ds.extra["skipped"][0]
    assert (skip["frame"], skip["index"], skip["message"]) == (0, 1, 0)
    assert skip["reason"] == "unknown class ('lamp')"
    assert ds.skipped_detections == 3
    with pytest.raises(Ros2BagError, match="unique non-empty"):
        read_ros2_bag(bag, classes=["chair", "chair"])


def test_numeric_class_ids_sort_numerically(tmp_path: Path) -> None:
    dets = [[Det([1, 0, 0], [("10", 0.5), ("2", 0.5)]), Det([1, 1, 0], [("b", 1.0)])]] * 2
    ds = read_ros2_bag(small_bag(tmp_path / "b", dets, n=2))
    assert ds.class_names == ("2", "10", "b")


def test_detection_covariance_default_and_replacement(tmp_path: Path) -> None:
    bad = np.diag([1.0, -1.0, 1.0])
    dets = [[Det([1, 0, 0], [("chair", 1.0)]), Det([1, 1, 0], [("chair", 1.0)], bad)]] * 2
    ds = read_ros2_bag(small_bag(tmp_path / "b", dets, n=2), default_covariance=0.2)
    for d in ds[1].detections:
        np.testing.assert_allclose(d.covariance, 0.2 * np.eye(3))
    assert ds.extra["detection_covariance"] == {"bag": 0, "default": 2, "replaced": 2}


def test_constant_odometry_covariance_uses_the_model(tmp_path: Path) -> None:
    """A covariance that does not grow (zeros here) gives no relative covariance: the motion
    model is used, and frame 0 gets the model's floor."""
    world = small_world(4)
    messages = []
    for t, T, _ in world:
        messages.append(("/odom", ODOM, t, odometry(t, T, np.zeros(36))))
        messages.append(("/detections", DETS, t, detections(t, [])))
    noise = OdometryNoise(translation_floor=0.01, rotation_floor=0.002)
    ds = read_ros2_bag(write_bag(tmp_path / "b", messages), classes=["chair"], odom_noise=noise)
    assert ds.extra["odometry_covariance"] == {"difference": 0, "model": 3}
    np.testing.assert_allclose(ds[0].odometry.covariance, noise.covariance(np.eye(4)))
    np.testing.assert_allclose(
        ds[2].odometry.covariance, noise.covariance(ds[2].odometry.T_prev_curr)
    )
    forced = read_ros2_bag(
        small_bag(tmp_path / "c"), odom_covariance=OdometryCovariance.MODEL, odom_noise=noise
    )
    assert forced.extra["odometry_covariance"] == {"difference": 0, "model": 5}


def test_sync_interpolation_and_unmatched_messages(tmp_path: Path) -> None:
    """Detections between two odometry messages get the interpolated pose; one farther than
    ``sync_tolerance`` from any odometry message is skipped and counted."""
    world = small_world(3)
    messages = [("/odom", ODOM, t, odometry(t, T, c)) for t, T, c in world]
    chair = [Det([1, 0, 0], [("chair", 1.0)])]
    t0, t1 = world[0][0], world[1][0]
    stamps = [t0, t0 + 30_000_000, t1, BASE_NS + 2 * 10**9]  # the last has no odometry near
    messages += [("/detections", DETS, t, detections(t, chair)) for t in stamps]
    bag = write_bag(tmp_path / "b", messages)
    ds = read_ros2_bag(bag)
    assert len(ds) == 3
    assert ds.extra["unmatched_messages"] == [{"message": 3, "stamp": stamps[3] / 1e9}]
    T_mid = ds[0].odometry.T_prev_curr @ ds[1].odometry.T_prev_curr
    np.testing.assert_allclose(T_mid[:3, 3], [0.15, 0.03, 0.0], atol=1e-12)
    yaw = Rotation.from_matrix(T_mid[:3, :3]).as_euler("zyx")[0]
    assert yaw == pytest.approx(0.03, abs=1e-12)
    nearest = read_ros2_bag(bag, interpolate=False)
    np.testing.assert_allclose(nearest[1].odometry.T_prev_curr, np.eye(4), atol=1e-12)
    assert len(read_ros2_bag(bag, sync_tolerance=0.01)) == 2
    only_far = write_bag(tmp_path / "c", messages[:1] + messages[-1:])
    with pytest.raises(Ros2BagError, match="no detections message has an odometry message"):
        read_ros2_bag(only_far)
    log = read_ros2_bag(bag, stamp_source=StampSource.LOG_TIME)
    assert [f.stamp for f in log] == [f.stamp for f in ds]


def test_zero_header_stamps_fall_back_to_log_time(tmp_path: Path) -> None:
    world = small_world(3)
    messages = []
    for t, T, c in world:
        messages.append(("/odom", ODOM, t, odometry(0, T, c)))
        messages.append(("/detections", DETS, t, detections(0, [])))
    ds = read_ros2_bag(write_bag(tmp_path / "b", messages), classes=["chair"])
    assert [f.stamp for f in ds] == [t / 1e9 for t, _, _ in world]
    assert ds.extra["stamps_from_log_time"] == {"/odom": 3, "/detections": 3}


# --------------------------------------------------------------------------------------------
# Order, frames of reference, damage
# --------------------------------------------------------------------------------------------


def test_unsorted_stamps_are_sorted(sim: InMemoryDataset, tmp_path: Path) -> None:
    part = InMemoryDataset("part", sim.class_names, list(sim)[:30])
    messages = dataset_messages(part)
    rng = np.random.default_rng(5)
    shuffled = [messages[i] for i in rng.permutation(len(messages))]
    got = read_ros2_bag(
        write_bag(tmp_path / "b", shuffled), classes=sim.class_names, id_is_ground_truth=True
    )
    assert got.extra["odometry_unsorted"] > 0 and got.extra["detections_unsorted"] > 0
    assert_same_frames(list(got), list(part))


def test_duplicate_odometry_stamps_keep_the_first(tmp_path: Path) -> None:
    (t, T, c) = small_world(1)[0]
    T2 = T.copy()
    T2[0, 3] += 5.0
    bag = small_bag(tmp_path / "b", extra=[("/odom", ODOM, t, odometry(t, T2, c))])
    ds = read_ros2_bag(bag)
    assert ds.extra["odometry_duplicates"] == 1
    np.testing.assert_allclose(ds[0].odometry.T_prev_curr, T2)


def test_detections_in_another_frame(sim: InMemoryDataset, tmp_path: Path) -> None:
    """Detections in a camera frame are an error naming both frames, unless the transform is
    given (as an argument, or in /tf_static): then they read back as the body-frame ones."""
    part = InMemoryDataset("part", sim.class_names, list(sim)[:10])
    T_body_cam = np.eye(4)
    T_body_cam[:3, :3] = Rotation.from_euler("xyz", [-90, 0, -90], degrees=True).as_matrix()
    T_body_cam[:3, 3] = [0.2, 0.0, 0.8]
    messages = dataset_messages(part, sensor_frame="camera", T_body_sensor=T_body_cam)
    bag = write_bag(tmp_path / "b", messages)
    with pytest.raises(Ros2BagError, match=r"frame 'camera'.*child frame.*'base_link'") as err:
        read_ros2_bag(bag)
    assert err.value.topic == "/detections" and err.value.message is not None
    assert err.value.field is not None and err.value.field.endswith("header.frame_id")
    kw: dict[str, Any] = {"classes": sim.class_names, "id_is_ground_truth": True}
    assert_same_frames(list(read_ros2_bag(bag, static_transform=T_body_cam, **kw)), list(part))
    by_name = read_ros2_bag(bag, static_transform={"/camera": T_body_cam}, **kw)
    assert by_name.extra["sensor_frames"]["camera"] == "static_transform"
    assert_same_frames(list(by_name), list(part))

    # /tf_static: base_link -> camera_link -> camera (a chain).
    T_link = np.eye(4)
    T_link[:3, 3] = [0.2, 0.0, 0.0]
    tf = tf_static(
        [
            ("base_link", "camera_link", T_link),
            ("camera_link", "camera", np.linalg.inv(T_link) @ T_body_cam),
        ]
    )
    bag2 = write_bag(tmp_path / "c", [("/tf_static", ros2.TF_TYPE, BASE_NS, tf), *messages])
    via_tf = read_ros2_bag(bag2, **kw)
    assert via_tf.extra["sensor_frames"]["camera"] == "/tf_static"
    assert_same_frames(list(via_tf), list(part))
    with pytest.raises(Ros2BagError, match="frame 'camera'"):
        read_ros2_bag(bag2, use_tf_static=False)

    # No frame id at all (neither the detection's nor the array's): the body frame, counted.
    no_id = small_bag(tmp_path / "d", [[Det([1, 2, 3], [("chair", 1.0)])]] * 2, frame_id="", n=2)
    ds = read_ros2_bag(no_id)
    assert ds.extra["detections_without_frame_id"] == 2
    np.testing.assert_allclose(ds[1].detections[0].position, [1, 2, 3])
    in_world = small_bag(tmp_path / "w", frame_id="odom", n=2)
    with pytest.raises(Ros2BagError, match="not the odometry's world frame"):
        read_ros2_bag(in_world)
    with pytest.raises(Ros2BagError, match="not a rigid transform"):
        read_ros2_bag(bag, static_transform=2 * np.eye(4))


def test_truncated_file_reads_up_to_the_damage(
    sim: InMemoryDataset, sim_bag: Path, tmp_path: Path
) -> None:
    data = mcap_of(sim_bag).read_bytes()
    for fraction in (0.35, 0.8):
        cut = tmp_path / f"cut{fraction}.mcap"
        cut.write_bytes(data[: int(len(data) * fraction)])
        with pytest.warns(Ros2BagTruncatedWarning, match="truncated or damaged"):
            got = read_ros2_bag(cut, classes=sim.class_names, id_is_ground_truth=True)
        assert 0 < len(got) < len(sim)
        assert "stopped after frame" in got.extra["truncated"]
        assert str(cut) in got.extra["truncated"]
        status = got.extra["status"]
        assert status.state is FileState.CUT_SHORT and status.reason
        assert status.frames == len(got) and "cut short at frame" in status.headline()
        assert_same_frames(list(got), list(sim)[: len(got)])
    # Within the first chunk: the complete messages of the cut chunk are recovered.
    first = tmp_path / "first.mcap"
    first.write_bytes(data[:200_000])
    with pytest.warns(Ros2BagTruncatedWarning, match="messages recovered from the cut chunk"):
        assert len(read_ros2_bag(first, classes=sim.class_names)) > 0
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(data[:5])
    with pytest.raises(Ros2BagError, match=r"no topic of type nav_msgs/msg/Odometry.*MCAP magic"):
        read_ros2_bag(tiny)
    bogus = tmp_path / "bogus.mcap"
    bogus.write_bytes(b"not a bag at all")
    with pytest.raises(Ros2BagError, match="not an MCAP file"):
        read_ros2_bag(bogus)


def test_a_whole_bag_is_complete(sim: InMemoryDataset, sim_bag: Path) -> None:
    status = read_ros2_bag(sim_bag, classes=sim.class_names).extra["status"]
    assert status.state is FileState.COMPLETE and status.frames == len(sim)


def test_threads_reading_one_bag_get_the_same_frames(sim: InMemoryDataset, sim_bag: Path) -> None:
    out: list[Any] = []

    def job() -> None:
        for _ in range(2):
            out.append(read_ros2_bag(sim_bag, classes=sim.class_names, id_is_ground_truth=True))

    threads = [threading.Thread(target=job) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(out) == 12
    for got in out:
        assert_same_frames(list(got), list(sim))


def test_nan_values(tmp_path: Path) -> None:
    """NaN odometry is fatal, naming topic, message, stamp and field; a NaN detection is
    skipped and counted (or fatal with ``strict``)."""
    messages = []
    for i, (t, T, c) in enumerate(small_world(3)):
        if i == 1:
            T = T.copy()
            T[0, 3] = np.nan
        messages.append(("/odom", ODOM, t, odometry(t, T, c)))
        messages.append(("/detections", DETS, t, detections(t, [])))
    with pytest.raises(
        Ros2BagError,
        match=r"b\.mcap: topic /odom, message 1 \(stamp 1700000000\.100000000 s\), "
        r"field pose\.pose\.position: not finite",
    ) as err:
        read_ros2_bag(write_bag(tmp_path / "b", messages), classes=["chair"])
    assert (err.value.topic, err.value.message, err.value.field) == (
        "/odom",
        1,
        "pose.pose.position",
    )

    dets = [
        [
            Det([np.nan, 0, 0], [("chair", 1.0)]),
            Det([1, 0, 0], [("chair", float("nan"))]),
            Det([1, 0, 0], [("chair", 1.0)]),
        ]
    ] * 3
    bag = small_bag(tmp_path / "c", dets, n=3)
    ds = read_ros2_bag(bag)
    assert [len(f.detections) for f in ds] == [1, 1, 1]
    fields = [s["field"] for s in ds.extra["skipped"][:2]]
    assert fields == ["bbox.center.position", "results[0].hypothesis.score"]
    with pytest.raises(Ros2BagError, match=r"message 0 .*field detections\[0\].bbox.center"):
        read_ros2_bag(bag, strict=True)


def test_rosbag2_directory_with_several_files_and_compression(
    sim: InMemoryDataset, tmp_path: Path
) -> None:
    """A rosbag2 directory whose metadata.yaml lists several storage files is read in that
    order; zstd chunk, message and file compression are read too."""
    part = InMemoryDataset("part", sim.class_names, list(sim)[:20])
    messages = dataset_messages(part)
    kw: dict[str, Any] = {"classes": sim.class_names, "id_is_ground_truth": True}
    for mode in (CompressionMode.STORAGE, CompressionMode.MESSAGE, CompressionMode.FILE):
        bag = write_bag(tmp_path / f"z{mode.name}", messages, compression=mode)
        assert_same_frames(list(read_ros2_bag(bag, **kw)), list(part))

    # Split in two rosbags bags, then assembled as one directory listing both files.
    a = write_bag(tmp_path / "a", messages[:16])
    b = write_bag(tmp_path / "b", messages[16:])
    split = tmp_path / "split"
    split.mkdir()
    shutil.copy(mcap_of(a), split / "split_2.mcap")
    shutil.copy(mcap_of(b), split / "split_10.mcap")
    meta = (a / "metadata.yaml").read_text().replace("a.mcap", "split_2.mcap")
    meta = meta.replace(
        "relative_file_paths:\n  - split_2.mcap",
        "relative_file_paths:\n  - split_2.mcap\n  - split_10.mcap",
    )
    (split / "metadata.yaml").write_text(meta)
    assert [p.name for p in ros2.storage_files(split)] == ["split_2.mcap", "split_10.mcap"]
    assert_same_frames(list(read_ros2_bag(split, **kw)), list(part))
    assert sum(t.count for t in list_topics(split)) == len(messages)
    (split / "metadata.yaml").unlink()  # without metadata: *.mcap in natural order
    assert_same_frames(list(read_ros2_bag(split, **kw)), list(part))


def test_scenario_file_is_not_a_ros2_bag(sim: InMemoryDataset, tmp_path: Path) -> None:
    from bpda_slam.datasets.scenario import write_scenario

    path = tmp_path / "s.mcap"
    part = InMemoryDataset("part", sim.class_names, list(sim)[:3], sensor=sim.sensor)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        write_scenario(part, path)
    assert not is_ros2_bag(path)
    assert not is_ros2_bag(tmp_path)  # a directory of scenario files is not a rosbag2 one
