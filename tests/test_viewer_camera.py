"""The viewer's camera (docs/viewer.md "Camera"): the neighbourhood it frames, the whole-map
view, the landmarks' pixel floor, and, against a real server through ``ProtocolClient``,
following the robot while scrubbing, stopping when the user moves the camera, and the
Camera buttons and keys."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers.viewer import ready_session, write_log
from hypothesis import given, settings
from hypothesis import strategies as st

from bpda_slam.viewer.app import ViewerHandle, serve_log
from bpda_slam.viewer.camera import (
    MIN_LANDMARK_PIXELS,
    CameraDirector,
    CameraMode,
    CameraPose,
    fit_pose,
    focal_pixels,
    follow_pose,
    neighbourhood_radius,
    pixel_floor,
)
from bpda_slam.viewer.protocol_client import CAMERA, ProtocolClient

SPEC = "sim:aliased?frames=60&spacing=0.5"


def project(points: np.ndarray, cam: CameraPose, fov: float, w: float, h: float) -> np.ndarray:
    """Pixel coordinates ``(N, 2)`` (origin at the image centre) and depth of ``points``
    seen from ``cam`` with z up: an independent pinhole model (look-at basis)."""
    fwd = cam.look_at - cam.position
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right = right / np.linalg.norm(right)
    up = np.cross(right, fwd)
    v = np.asarray(points, dtype=float).reshape(-1, 3) - cam.position
    z = v @ fwd
    f = 0.5 * h / np.tan(0.5 * fov)
    return np.stack([f * (v @ right) / z, f * (v @ up) / z, z], axis=1)


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:2, 3] = (x, y)
    return T


# ----------------------------------------------------------------------------- geometry


def test_the_neighbourhood_scales_with_the_world() -> None:
    """The sensor's range when declared, never more than half the map; without a sensor a
    multiple of the landmark spacing, so a world 30 times larger gets a 30 times larger
    neighbourhood (a 10 m office and a 300 m park frame alike)."""
    rng = np.random.default_rng(1)
    office = rng.uniform(0, 10, (40, 3)) * [1, 1, 0]
    assert neighbourhood_radius(8.0, office, 40.0) == 8.0
    assert neighbourhood_radius(80.0, office, 10.0) == 5.0  # half the map
    r_office = neighbourhood_radius(None, office, 10.0)
    r_park = neighbourhood_radius(None, 30.0 * office, 300.0)
    assert 1.0 < r_office <= 5.0
    assert r_park == pytest.approx(30.0 * r_office)
    assert neighbourhood_radius(None, office[:1], 10.0) == pytest.approx(2.5)  # one landmark
    assert neighbourhood_radius(None, np.zeros((0, 3)), 0.0) == 1.0


@settings(max_examples=40, deadline=None)
@given(
    st.floats(-300, 300),
    st.floats(-300, 300),
    st.floats(-np.pi, np.pi),
    st.floats(1.0, 100.0),
    st.floats(0.5, 1.4),
    st.floats(0.6, 2.5),
)
def test_the_follow_view_holds_the_neighbourhood(
    x: float, y: float, yaw: float, radius: float, fov: float, aspect: float
) -> None:
    """Every point on the ground disc of the radius around the robot is in the image, and
    the robot is near the image's centre."""
    h = 800.0
    w = aspect * h
    cam = follow_pose(_pose(x, y, yaw), radius, fov, aspect)
    a = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    disc = np.stack([x + radius * np.cos(a), y + radius * np.sin(a), np.zeros_like(a)], axis=1)
    p = project(disc, cam, fov, w, h)
    assert np.all(p[:, 2] > 0)
    assert np.all(np.abs(p[:, 0]) <= w / 2) and np.all(np.abs(p[:, 1]) <= h / 2)
    robot = project(np.array([[x, y, 0.0]]), cam, fov, w, h)[0]
    assert abs(robot[0]) < 0.25 * w and abs(robot[1]) < 0.25 * h
    # not absurdly far: the disc fills at least a third of the narrower side
    assert np.ptp(p[:, 1]) > h / 3 or np.ptp(p[:, 0]) > w / 3


def test_the_whole_map_view_holds_the_map() -> None:
    lo, hi = np.array([-20.0, 5.0, 0.0]), np.array([280.0, 125.0, 2.0])
    for fov, aspect in ((0.8, 1.0), (1.3, 1.6), (1.0, 0.7)):
        cam = fit_pose(lo, hi, fov, aspect)
        corners = np.array([[x, y, 0.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
        p = project(corners, cam, fov, aspect * 600, 600)
        assert np.all(np.abs(p[:, 0]) <= 300 * aspect) and np.all(np.abs(p[:, 1]) <= 300)


def test_the_pixel_floor_keeps_ellipsoids_visible() -> None:
    """A floored ellipsoid is at least MIN_LANDMARK_PIXELS across on the screen; a large one
    keeps its axes."""
    cam = CameraPose(np.array([0.0, -60.0, 100.0]), np.zeros(3))
    fov, h = 1.0, 700.0
    f = focal_pixels(fov, h)
    rng = np.random.default_rng(3)
    centres = rng.uniform(-50, 50, (30, 3)) * [1, 1, 0]
    tiny = np.full((30, 3), 0.02)
    big = np.full((30, 3), 8.0)
    out = pixel_floor(centres, tiny, cam, f)
    for c, ax in zip(centres, out, strict=True):
        half = np.array([ax[0], 0.0, 0.0])
        p = project(np.array([c - half, c + half]), cam, fov, h, h)
        assert np.linalg.norm(p[1, :2] - p[0, :2]) >= MIN_LANDMARK_PIXELS - 1e-6
    np.testing.assert_array_equal(pixel_floor(centres, big, cam, f), big)


def test_the_director_tells_its_own_moves_from_the_users() -> None:
    applied: list[CameraPose] = []
    d = CameraDirector(applied.append)
    start = CameraPose(np.array([0.0, -10.0, 10.0]), np.zeros(3))
    d.remember(start)
    assert not d.report(start)
    a = CameraPose(np.array([5.0, -5.0, 20.0]), np.array([5.0, 5.0, 0.0]))
    d.command(a)
    b = CameraPose(np.array([6.0, -5.0, 20.0]), np.array([6.0, 5.0, 0.0]))
    d.command(b)
    assert [p.position.tolist() for p in applied] == [a.position.tolist(), b.position.tolist()]
    assert d.mode is CameraMode.FOLLOW
    # the echoes, and the state between applying b's position and its look-at
    assert not d.report(a) and not d.report(b)
    assert not d.report(CameraPose(b.position, a.look_at))
    assert not d.report(CameraPose(b.position + 1e-4, b.look_at))
    assert d.mode is CameraMode.FOLLOW
    # the user orbits or zooms around the look-at: still the viewer's to move along
    assert not d.report(CameraPose(np.array([20.0, 5.0, 15.0]), b.look_at))
    assert d.mode is CameraMode.FOLLOW
    # the user pans away: a look-at the viewer never commanded
    assert d.report(CameraPose(np.array([20.0, 5.0, 15.0]), b.look_at + np.array([3.0, 0, 0])))
    assert d.mode is CameraMode.USER
    d.command(a, CameraMode.MAP)
    assert d.mode is CameraMode.MAP

    # a browser lagging far behind a long playback still echoes the viewer's own states
    def moved(k: int) -> CameraPose:
        dx = np.array([0.1 * k, 0.0, 0.0])
        return CameraPose(b.position + dx, b.look_at + dx)

    d.command(b, CameraMode.FOLLOW)
    for k in range(600):
        d.command(moved(k))
    assert not d.report(moved(10))
    assert d.mode is CameraMode.FOLLOW
    small = CameraDirector(applied.append, history=30)
    for k in range(20):
        small.command(moved(k))
    assert small.report(moved(0))  # forgotten: 60 states since


# ----------------------------------------------------------------------------- a server


@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_log(SPEC, tmp_path_factory.mktemp("camera") / "small.mcap")


@pytest.fixture()
def viewer(small_log: Path) -> Iterator[ViewerHandle]:
    handle = serve_log(small_log, port=0, block=False, announce=False, prewarm=False)
    yield handle
    handle.stop()


def _camera(s: Any) -> CameraPose:
    cam = s.client.camera
    return CameraPose(np.array(cam.position), np.array(cam.look_at))


def _user_camera(
    c: ProtocolClient,
    position: tuple[float, ...],
    look_at: tuple[float, ...],
) -> None:
    """What a browser sends when the user orbits the camera."""
    c.send("ViewerCameraMessage", **{**CAMERA, "position": position, "look_at": look_at})


def test_the_follow_view_keeps_the_users_orbit_and_zoom() -> None:
    T = _pose(3.0, 4.0, 0.3)
    framed = follow_pose(T, 8.0, 1.0, 1.5)
    np.testing.assert_allclose(framed.look_at, [3.0, 4.0, 0.0])
    offset = np.array([5.0, 1.0, 7.0])
    kept = follow_pose(_pose(10.0, -2.0, 2.0), 8.0, 1.0, 1.5, offset)
    np.testing.assert_allclose(kept.look_at, [10.0, -2.0, 0.0])
    np.testing.assert_allclose(kept.position - kept.look_at, offset)


def test_the_camera_follows_the_robot_until_the_user_moves_it(viewer: ViewerHandle) -> None:
    with ProtocolClient(viewer.port) as c:
        s = ready_session(viewer)
        model = s.variant.model
        radius = s._radius
        lo, hi = s._bounds
        extent = float(np.max((hi - lo)[:2]))
        assert radius == pytest.approx(min(model.inputs.sensor.max_range, 0.5 * extent))
        assert s.director.mode is CameraMode.FOLLOW
        slider = c.element("Frame")
        for frame in (10, 35):
            c.set_value(slider, frame)
            c.html_containing(f"<b>frame {frame}</b>")
            assert s.worker.idle(10)
            robot = model.frame_view(frame).T_world_body[:3, 3]
            cam = _camera(s)
            assert np.linalg.norm((cam.look_at - robot)[:2]) <= radius  # on the robot
            dist = float(np.linalg.norm(cam.position - cam.look_at))
            assert radius < dist < 6 * radius  # at the neighbourhood's scale
        # the landmarks drawn are at least the floor across from the browser's camera
        f = focal_pixels(CAMERA["fov"], CAMERA["image_height"])
        means = s.layers._lm_means
        depth = (means - cam.position) @ ((cam.look_at - cam.position) / dist)
        px = 2 * s.layers.landmark_scales.min(axis=1) * f / depth
        assert len(px) and px.min() >= MIN_LANDMARK_PIXELS - 1e-6
        # the user orbits and zooms around the robot: following keeps their angle and distance
        orbit = np.array([12.0, 3.0, 9.0])
        _user_camera(c, tuple(cam.look_at + orbit), tuple(cam.look_at))
        c.wait_for(lambda: np.allclose(_camera(s).position, cam.look_at + orbit))
        c.set_value(slider, 20)
        c.html_containing("<b>frame 20</b>")
        assert s.worker.idle(10)
        assert s.director.mode is CameraMode.FOLLOW
        robot = model.frame_view(20).T_world_body[:3, 3]
        np.testing.assert_allclose(_camera(s).look_at[:2], robot[:2])
        np.testing.assert_allclose(_camera(s).position - _camera(s).look_at, orbit)
        # the user pans away: scrubbing leaves the camera where the user put it
        mine = ((40.0, -30.0, 25.0), (1.0, 2.0, 0.0))
        _user_camera(c, *mine)
        c.wait_for(lambda: s.director.mode is CameraMode.USER)
        assert s.worker.idle(10)
        c.set_value(slider, 50)
        c.html_containing("<b>frame 50</b>")
        assert s.worker.idle(10)
        np.testing.assert_allclose(_camera(s).position, mine[0])
        np.testing.assert_allclose(_camera(s).look_at, mine[1])
        # zoomed out by the user: the floor follows the new distance
        far = ((400.0, -300.0, 250.0), (1.0, 2.0, 0.0))
        before = s.layers.landmark_scales.copy()
        _user_camera(c, *far)
        c.wait_for(lambda: np.linalg.norm(_camera(s).position - far[0]) < 1e-6)
        c.wait_for(lambda: s.layers.landmark_scales.max() > 2 * before.max(), timeout=10)


def test_the_camera_buttons_and_keys(viewer: ViewerHandle) -> None:
    with ProtocolClient(viewer.port) as c:
        s = ready_session(viewer)
        lo, hi = s._bounds
        buttons = c.element("Camera")
        c.click_button(buttons, "whole map")
        c.wait_for(lambda: s.director.mode is CameraMode.MAP)
        assert s.worker.idle(10)
        cam = _camera(s)
        np.testing.assert_allclose(cam.look_at[:2], (0.5 * (lo + hi))[:2])
        assert np.linalg.norm(cam.position - cam.look_at) > 0.5 * np.max(hi - lo)
        c.set_value(c.element("Frame"), 20)  # the whole map stays while scrubbing
        c.html_containing("<b>frame 20</b>")
        assert s.worker.idle(10)
        np.testing.assert_allclose(_camera(s).look_at, cam.look_at)
        c.click_button(buttons, "follow robot")
        c.wait_for(lambda: s.director.mode is CameraMode.FOLLOW)
        assert s.worker.idle(10)
        robot = s.variant.model.frame_view(20).T_world_body[:3, 3]
        assert np.linalg.norm((_camera(s).look_at - robot)[:2]) <= s._radius
        # the keys are viser commands with hotkeys: M fits the map, F follows
        commands = {
            m["props"]["hotkey"]: m["uuid"]
            for m in list(c.messages)
            if m.get("type") == "RegisterCommandMessage"
        }
        assert set(commands) >= {"M", "F"}
        c.send("CommandTriggerMessage", uuid=commands["M"])
        c.wait_for(lambda: s.director.mode is CameraMode.MAP)
        c.send("CommandTriggerMessage", uuid=commands["F"])
        c.wait_for(lambda: s.director.mode is CameraMode.FOLLOW)
        time.sleep(0.2)
        assert not s.errors
