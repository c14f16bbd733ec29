"""Loop closure in a perceptually aliased world (docs/loop-closure.md, "Acceptance"): one
object class on a jittered grid, so every shift by a grid step nearly matches, and a robot
that drives a rectangle around it and comes back to its start with a drift its stated
odometry covariance admits (about two sigma) but its association gate does not. The revisit
must close, and no closure with a wrong pair may be accepted."""

from __future__ import annotations

import numpy as np
import pytest

from bpda_slam.core.config import Config, apply_overrides
from bpda_slam.core.estimator import Estimator
from bpda_slam.core.geometry import T_inv, T_planar, transform_points
from bpda_slam.core.types import Detection, Frame, Odometry, RunSummary

STEP = 4.0  # grid step (m)
SIGMA_DET = 0.05  # detection noise (m)
RANGE = 8.0  # sensor range (m), all around


def grid_world(
    seed: int,
    laps: float = 1.2,
    bias_sigmas: float = 3.0,
    sigma_rot: float = 3e-4,
    jitter: float = 0.1,
) -> tuple[list[Frame], np.ndarray, int]:
    """Frames and landmark positions of the grid world (module docstring); ``jitter`` (m)
    is the standard deviation of the objects' offsets from the grid.

    The heading of every odometry step carries noise drawn from its stated covariance
    (``sigma_rot`` rad per step) plus a constant bias that adds up to ``bias_sigmas`` stated
    standard deviations over the first lap."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(-4.0, 89.0, STEP), np.arange(-4.0, 49.0, STEP))
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    # a band along the ring: the far sides of the ring never see each other
    inner = (xy[:, 0] > 7) & (xy[:, 0] < 77) & (xy[:, 1] > 7) & (xy[:, 1] < 37)
    outer = (xy[:, 0] < -3) | (xy[:, 0] > 87) | (xy[:, 1] < -3) | (xy[:, 1] > 47)
    xy = xy[~inner & ~outer]
    pts = np.column_stack([xy, np.full(len(xy), 0.5)])
    pts[:, :2] += rng.normal(0.0, jitter, (len(pts), 2))
    corners = np.array([[2.0, 2.0], [82.0, 2.0], [82.0, 42.0], [2.0, 42.0]])
    step = 0.3
    path = []
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        n = round(float(np.linalg.norm(b - a)) / step)
        path += [a + (b - a) * k / n for k in range(n)]
    lap = len(path)
    path = np.array(path)
    n_frames = int(laps * lap)
    xy = path[np.arange(n_frames) % lap]
    nxt = path[(np.arange(n_frames) + 1) % lap]
    heading = np.arctan2(nxt[:, 1] - xy[:, 1], nxt[:, 0] - xy[:, 0])
    T_gt = [T_planar(x, y, th) for (x, y), th in zip(xy, heading, strict=True)]
    sig = np.array([1e-5, 1e-5, sigma_rot, 0.01, 0.01, 1e-3])
    Q = np.diag(sig**2)
    bias = bias_sigmas * sigma_rot / np.sqrt(lap)
    frames = []
    for t in range(n_frames):
        if t == 0:
            delta = T_gt[0]
        else:
            true = T_inv(T_gt[t - 1]) @ T_gt[t]
            xi = rng.normal(0.0, sig)
            noise = T_planar(xi[3], xi[4], xi[2] + bias)
            delta = true @ noise
        dets = []
        near = np.flatnonzero(np.linalg.norm(pts[:, :2] - T_gt[t][:2, 3], axis=1) < RANGE)
        for j in near:
            z = transform_points(T_inv(T_gt[t]), pts[j]) + rng.normal(0.0, SIGMA_DET, 3)
            dets.append(
                Detection(z, SIGMA_DET**2 * np.eye(3), np.ones(1), gt_landmark=int(j), has_gt=True)
            )
        frames.append(Frame(t, 0.1 * t, Odometry(delta, Q), tuple(dets), T_gt[t]))
    return frames, pts, lap


def run_world(frames: list[Frame], **overrides: object) -> RunSummary:
    cfg = apply_overrides(Config(), {"loop_closure.enabled": True, **overrides})
    est = Estimator(cfg, ("pole",))
    for f in frames:
        est.step(f)
    return est.finish()


def wrong_pairs(summary: RunSummary) -> int:
    """Pairs of accepted closures that join two different objects (by ground truth)."""
    return sum(
        int(c["pairs_known"]) - int(c["pairs_true"])
        for c in summary.extra["loop_closures"]
        if "pairs_known" in c
    )


def revisit_error(summary: RunSummary, frames: list[Frame], lap: int) -> float:
    """Largest position error (m) of the converged trajectory after the revisit."""
    gt = np.array([f.T_world_body_gt[:3, 3] for f in frames])
    err = np.linalg.norm(summary.trajectory[:, :3, 3] - gt, axis=1)
    return float(err[lap:].max())


@pytest.mark.parametrize("seed", range(5))
def test_the_revisit_closes_and_no_false_closure_is_accepted(seed: int) -> None:
    frames, pts, lap = grid_world(seed)
    on = run_world(frames)
    assert wrong_pairs(on) == 0, on.extra["loop_closures"]
    assert on.extra["counts"]["loop_closures"] >= 1
    # the map is the grid, once: no place mapped twice after the revisit
    assert len(on.landmarks) <= len(pts) + 2
    assert revisit_error(on, frames, lap) < 0.3
    # the closure went in reversibly and the rest of the lap reinforced it
    events = [e["event"] for e in on.extra["loop_closure_events"]]
    assert events[:2] == ["accepted", "reinforced"], on.extra["loop_closure_events"]


def test_without_the_closure_the_place_is_mapped_twice() -> None:
    """The world needs the loop closure: its gate alone maps the revisit again."""
    frames, pts, lap = grid_world(1)
    off = run_world(frames, **{"loop_closure.enabled": False})
    assert len(off.landmarks) >= len(pts) + 10
    assert revisit_error(off, frames, lap) > 0.5
