"""What the viewer tests share: a run log of a small world, a browser session once it is
drawn, headless Chromium with the flags of NOTES.md, and the camera of docs/viewer.md's
close-up screenshots."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from bpda_slam.app.bench.viewer import CHROMIUM_FLAGS

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = list(CHROMIUM_FLAGS)  # NOTES.md, shared with ``bpda-slam bench-viewer``


def write_log(spec: str, path: Path) -> Path:
    """Run BPDA-GMM (default configuration) over ``spec`` and write its run log to ``path``."""
    from bpda_slam.core.config import Config
    from bpda_slam.core.estimator import Estimator
    from bpda_slam.core.pipeline import run_pipeline
    from bpda_slam.datasets.registry import open_dataset
    from bpda_slam.datasets.runlog import RunLogWriter

    ds = open_dataset(spec)
    writer = RunLogWriter(path)
    run_pipeline(ds, Estimator(Config(), ds.class_names, ds.sensor), [writer])
    writer.close()
    return path


def ready_session(handle: Any, n: int = 1) -> Any:
    """The newest of the first ``n`` sessions of a served viewer, once it is built and idle."""
    s = handle.app.wait_for_clients(n)[-1]
    assert s.ready.wait(30), "the session did not finish building"
    assert s.worker.idle(30)
    return s


@contextlib.contextmanager
def chromium() -> Iterator[Any]:
    """A headless Chromium (Playwright, a dev dependency: fails loudly if absent)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS)
        try:
            yield b
        finally:
            b.close()


def aim_at_detection(client: Any, z: np.ndarray, pose: np.ndarray) -> None:
    """Point ``client``'s camera at the midpoint of a detection ``z`` and the robot ``pose``
    (world positions), from behind and above the robot: the close-up of the screenshots."""
    mid = 0.5 * (z + pose)
    dist = max(float(np.linalg.norm(z - pose)), 3.0)
    away = (mid - pose) / max(float(np.linalg.norm(mid - pose)), 1e-6)
    client.camera.position = tuple(mid - 0.9 * dist * away + np.array([0.0, 0.0, 0.9 * dist]))
    client.camera.look_at = tuple(mid)
