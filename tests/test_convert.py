"""Tests of the converter (``datasets/convert.py``) and the ROS 2 bag writer
(``datasets/ros2/write.py``): files read back hold exactly the scaled covariances, the same
frames and the same ground truth; bags read back equal the scenario; bad input is rejected with
the file and field named; the bag's messages decode with an independent CDR implementation."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from typer.testing import CliRunner

from bpda_slam.app.cli import app
from bpda_slam.core.types import Frame
from bpda_slam.datasets.base import InMemoryDataset
from bpda_slam.datasets.convert import (
    ConvertError,
    CovarianceScales,
    OutputFormat,
    convert,
    open_source,
    scale_frame,
)
from bpda_slam.datasets.registry import open_dataset
from bpda_slam.datasets.ros2 import is_ros2_bag
from bpda_slam.datasets.ros2.write import (
    DETECTIONS_TOPIC,
    GT_POSE_TOPIC,
    ODOM_TOPIC,
    Ros2WriteError,
    odometry_recoverability,
    write_ros2_bag,
)
from bpda_slam.datasets.scenario import read_scenario

SIM = "sim:office?frames=30"
VP = "victoria-park?odometry=file&frames=120"
runner = CliRunner()


@pytest.fixture(scope="module")
def sim() -> InMemoryDataset:
    return open_dataset(SIM)


@pytest.fixture(scope="module")
def sim_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("conv") / "office.mcap"
    convert(SIM, out)
    return out


def assert_frames(
    got: Sequence[Frame],
    want: Sequence[Frame],
    *,
    a: float = 1.0,
    b: float = 1.0,
    tol: float = 1e-12,
    cov_rtol: float = 1e-12,
    scores: bool = True,
) -> None:
    """``got`` are ``want`` with odometry covariances times ``a`` and detection covariances
    times ``b``; every other field equal within ``tol``."""
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert g.index == w.index
        assert g.stamp == pytest.approx(w.stamp, abs=1e-9)
        np.testing.assert_allclose(g.odometry.T_prev_curr, w.odometry.T_prev_curr, atol=tol)
        np.testing.assert_allclose(
            g.odometry.covariance,
            a * w.odometry.covariance,
            rtol=cov_rtol,
            atol=cov_rtol * a * np.abs(w.odometry.covariance).max(),
        )
        if w.T_world_body_gt is None:
            assert g.T_world_body_gt is None
        else:
            np.testing.assert_allclose(g.T_world_body_gt, w.T_world_body_gt, atol=tol)
        assert len(g.detections) == len(w.detections)
        for x, y in zip(g.detections, w.detections, strict=True):
            np.testing.assert_allclose(x.position, y.position, atol=tol)
            np.testing.assert_allclose(x.covariance, b * y.covariance, rtol=1e-12, atol=tol)
            np.testing.assert_allclose(x.class_probs, y.class_probs, atol=tol)
            assert (x.gt_landmark, x.has_gt) == (y.gt_landmark, y.has_gt)
            if scores:
                assert x.score == pytest.approx(y.score, abs=tol)


def assert_landmarks(got: InMemoryDataset, want: InMemoryDataset) -> None:
    assert got.class_names == want.class_names
    assert want.ground_truth_landmarks is not None and got.ground_truth_landmarks is not None
    assert len(got.ground_truth_landmarks) == len(want.ground_truth_landmarks)
    for g, w in zip(got.ground_truth_landmarks, want.ground_truth_landmarks, strict=True):
        assert (g.id, g.class_index) == (w.id, w.class_index)
        np.testing.assert_allclose(g.position, w.position, atol=1e-12)


# --------------------------------------------------------------------------------------------
# Scenario files
# --------------------------------------------------------------------------------------------


def test_identity_conversion_keeps_frames_and_ground_truth(
    sim: InMemoryDataset, sim_file: Path
) -> None:
    back = read_scenario(sim_file)
    assert_frames(back, sim)
    assert_landmarks(back, sim)
    assert back.sensor == sim.sensor
    assert any(f.T_world_body_gt is not None for f in back)
    assert any(d.gt_landmark is None and d.has_gt for f in back for d in f.detections)


@pytest.mark.parametrize(("a", "b"), [(0.01, 0.25), (25.0, 4.0)])
def test_scaled_file_has_exactly_the_scaled_covariances(
    sim: InMemoryDataset, tmp_path: Path, a: float, b: float
) -> None:
    out = tmp_path / "scaled.mcap"
    report = convert(SIM, out, odometry_scale=a, detection_scale=b)
    back = read_scenario(out)
    assert_frames(back, sim, a=a, b=b)
    assert_landmarks(back, sim)
    assert (report.frames, report.detections) == (len(sim), sum(len(f.detections) for f in sim))
    assert report.ground_truth_poses and report.ground_truth_ids
    assert report.dropped_settings == {} and report.notes == ()


def test_scaling_a_scenario_file_composes(sim: InMemoryDataset, sim_file: Path, tmp_path: Path):
    once = tmp_path / "once.mcap"
    twice = tmp_path / "twice.mcap"
    convert(sim_file, once, odometry_scale=2.0, detection_scale=3.0)
    convert(once, twice, odometry_scale=5.0, detection_scale=0.5)
    assert_frames(read_scenario(twice), sim, a=10.0, b=1.5)


def test_scale_frame_changes_only_covariances(sim: InMemoryDataset) -> None:
    f = sim[3]
    g = scale_frame(f, CovarianceScales(4.0, 9.0))
    assert g.odometry.T_prev_curr is f.odometry.T_prev_curr
    np.testing.assert_array_equal(g.odometry.covariance, 4.0 * f.odometry.covariance)
    for x, y in zip(g.detections, f.detections, strict=True):
        np.testing.assert_array_equal(x.covariance, 9.0 * y.covariance)
        for name in ("position", "class_probs", "score", "gt_landmark", "has_gt", "source_index"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name))
    assert scale_frame(f, CovarianceScales()) is f


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), True, "2"])
@pytest.mark.parametrize("which", ["odometry", "detection"])
def test_bad_scales_are_rejected(sim_file: Path, tmp_path: Path, bad: object, which: str) -> None:
    kwargs = {f"{which}_scale": bad}
    out = tmp_path / "x.mcap"
    with pytest.raises(ConvertError, match=f"--{which}-scale"):
        convert(sim_file, out, **kwargs)  # type: ignore[arg-type]
    assert not out.exists()


def test_bad_outputs_and_sources_name_the_file(sim_file: Path, tmp_path: Path) -> None:
    with pytest.raises(ConvertError, match=r"x\.txt, --out: .*\.mcap"):
        convert(sim_file, tmp_path / "x.txt")
    with pytest.raises(ConvertError, match="does not exist"):
        convert(sim_file, tmp_path / "missing" / "x.mcap")
    with pytest.raises(ConvertError, match="overwrite the source"):
        convert(sim_file, sim_file)
    with pytest.raises(ConvertError, match="--format: unknown format 'bag'"):
        convert(sim_file, tmp_path / "x.mcap", fmt="bag")
    with pytest.raises(ConvertError, match=r"nope\.mcap: no such file"):
        convert(tmp_path / "nope.mcap", tmp_path / "x.mcap")
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(sim_file.read_bytes()[:20])
    with pytest.raises(ValueError, match=r"broken\.mcap"):
        convert(broken, tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists()


# --------------------------------------------------------------------------------------------
# Victoria Park: its own covariances, no settings, the reference as ground truth
# --------------------------------------------------------------------------------------------


def test_victoria_park_file_odometry_converts_without_settings(tmp_path: Path) -> None:
    ds = open_dataset(VP)
    assert ds.settings == {}  # the file's odometry states no estimator settings
    out = tmp_path / "vp.mcap"
    report = convert(VP, out)
    assert report.dropped_settings == {} and report.notes == ()
    back = read_scenario(out)
    assert_frames(back, ds)  # reference poses as ground-truth poses, reference trees
    assert_landmarks(back, ds)
    assert back.class_names == ("tree",)
    seen = next(f for f in back if f.detections)
    np.testing.assert_allclose(seen.detections[0].covariance[:2, :2], 0.4 * np.eye(2))


def test_victoria_park_calibrated_reports_the_dropped_settings(tmp_path: Path) -> None:
    report = convert("victoria-park?frames=40", tmp_path / "vp.mcap")
    assert report.dropped_settings["frontend.relative_pose_uncertainty"] is True
    assert "frontend.relative_pose_scale" in report.dropped_settings
    assert any("cannot carry" in n for n in report.notes)


# --------------------------------------------------------------------------------------------
# ROS 2 bags
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("a", "b"), [(1.0, 1.0), (25.0, 4.0)])
def test_bag_converted_back_equals_the_scenario(
    sim: InMemoryDataset, sim_file: Path, tmp_path: Path, a: float, b: float
) -> None:
    bag = tmp_path / "office_bag.mcap"
    report = convert(sim_file, bag, odometry_scale=a, detection_scale=b, fmt=OutputFormat.ROS2)
    assert is_ros2_bag(bag) and report.format is OutputFormat.ROS2
    assert report.notes == ()  # every step recoverable; scores are the top class probability
    back_file = tmp_path / "back.mcap"
    convert(bag, back_file)
    back = read_scenario(back_file)
    # The odometry goes through absolute poses and covariances and their difference.
    assert_frames(back, sim, a=a, b=b, tol=1e-9, cov_rtol=1e-7)
    assert_landmarks(back, sim)


def test_victoria_park_bag_reads_back(tmp_path: Path) -> None:
    ds = open_dataset(VP)
    bag = write_ros2_bag(ds, tmp_path / "vp_bag.mcap")
    back = open_source(bag)
    assert back.class_names == ("tree",)
    assert_frames(back[1:], ds[1:], tol=1e-9, cov_rtol=1e-6, scores=False)
    assert_landmarks(back, ds)
    # Frame 0 is the identity with 1e-10 per axis: below what the reader accepts as a
    # covariance, it gets the reader's floor (the estimator puts its own prior on frame 0).
    np.testing.assert_allclose(back[0].odometry.T_prev_curr, np.eye(4), atol=1e-12)


def test_unrecoverable_steps_are_counted(sim: InMemoryDataset) -> None:
    assert odometry_recoverability(sim) == (len(sim) - 1, len(sim) - 1)
    tiny = [scale_frame(f, CovarianceScales(1e-9 if f.index == 7 else 1.0)) for f in sim]
    ok, steps = odometry_recoverability(tiny)
    assert steps == len(sim) - 1 and ok < steps


def test_bag_messages_decode_with_an_independent_implementation(
    sim: InMemoryDataset, tmp_path: Path
) -> None:
    """``rosbags`` (its own ROS 2 Humble definitions of nav_msgs and geometry_msgs, vision_msgs
    4.x from the text in tests/test_ros2.py) decodes every message the writer produced."""
    from test_ros2 import VISION_MSGS  # the tests folder is on sys.path under pytest

    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    bag = write_ros2_bag(sim, tmp_path / "b.mcap")
    counts = {ODOM_TOPIC: 0, DETECTIONS_TOPIC: 0, GT_POSE_TOPIC: 0}
    with open(bag, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            assert schema is not None
            m = store.deserialize_cdr(message.data, schema.name)
            f = sim[counts[channel.topic]]
            counts[channel.topic] += 1
            if channel.topic == DETECTIONS_TOPIC:
                assert len(m.detections) == len(f.detections)
                for d, want in zip(m.detections, f.detections, strict=True):
                    c = d.bbox.center.position
                    np.testing.assert_allclose([c.x, c.y, c.z], want.position)
                    cov = d.results[0].pose.covariance.reshape(6, 6)[:3, :3]
                    np.testing.assert_allclose(cov, want.covariance)
            elif channel.topic == ODOM_TOPIC:
                assert (m.header.frame_id, m.child_frame_id) == ("odom", "base_link")
    assert counts == {ODOM_TOPIC: len(sim), DETECTIONS_TOPIC: len(sim), GT_POSE_TOPIC: len(sim)}


def test_bag_writer_rejects_stamps_that_do_not_increase(
    sim: InMemoryDataset, tmp_path: Path
) -> None:
    frames = list(sim[:5])
    frames[3] = dataclasses.replace(frames[3], stamp=frames[2].stamp)
    ds = dataclasses.replace(sim, frames=frames)
    out = tmp_path / "b.mcap"
    with pytest.raises(Ros2WriteError, match=r"b\.mcap: frame 3, field stamp: .*does not increase"):
        write_ros2_bag(ds, out)
    assert not out.exists() and not (tmp_path / "b.mcap.partial").exists()


# --------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------


def test_cli_convert_writes_and_reports(sim: InMemoryDataset, tmp_path: Path) -> None:
    out = tmp_path / "c.mcap"
    args = ["convert", SIM, "--out", str(out), "--odometry-scale", "0.01"]
    res = runner.invoke(app, [*args, "--detection-scale", "0.25"])
    assert res.exit_code == 0, res.output
    assert f"wrote {out} (scenario): {len(sim)} frames" in res.output
    assert_frames(read_scenario(out), sim, a=0.01, b=0.25)


def test_cli_convert_fails_clearly(tmp_path: Path) -> None:
    res = runner.invoke(
        app, ["convert", SIM, "--out", str(tmp_path / "c.mcap"), "--odometry-scale", "-2"]
    )
    assert res.exit_code == 2
    assert "--odometry-scale: must be a finite number > 0" in res.output
    res = runner.invoke(app, ["convert", "sim:nowhere", "--out", str(tmp_path / "c.mcap")])
    assert res.exit_code == 2 and "nowhere" in res.output
