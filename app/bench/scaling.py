"""How the cost grows (docs/benchmarks.md, section 4): association time per detection against
the size of the map, and the overhead of writing a run log.

**Association against synthetic maps.** For each size ``N`` an :class:`Estimator` is built with
the default configuration and its :class:`LandmarkMap` is filled with ``N`` landmarks placed
uniformly at random at a constant density (``density`` per m² of ground, heights between 0.3
and 1.7 m): the world grows with ``N``, so the number of landmarks inside a detection's gate
stays what it is in the simulated worlds (``sim:large`` has 0.5 per m²). Each landmark has a
soft count between 3 and 20, the covariance of a detection at 4 m divided by that count, and
Dirichlet counts concentrated on its class. Frames are then made at random poses inside the
world: the landmarks the sensor sees (8 m, 100° x 90°, the simulator's sensor) are detected
with probability 0.7 with range-dependent noise and a classifier that puts 0.85 on the true
class, plus Poisson(0.2) false positives per frame. Each frame's detections are associated
through the estimator's own front-end code, exactly as ``Estimator.step`` does it up to the
decision: world-frame preparation, the joint gate of the whole frame through the spatial index,
and the strategy's scoring with per-frame exclusivity (:func:`associate_frame`). The closed-form
update and the back-end factor that follow in ``step`` are not timed: they need a back-end that
holds every landmark, and their cost does not depend on ``N``. The time of a frame divided by its
number of detections is one sample; p50 and p95 are over frames.

Two states of the spatial index are timed: ``steady``, just after the index was rebuilt, and
``pending``, with the largest number of moved landmarks the index tolerates before it rebuilds
(``max(min_rebuild, rebuild_fraction * N)`` of them, searched by brute force): the best and
the worst case a running estimator sees between two rebuilds. Both the wall-clock time and this
process's CPU time are reported: on a shared machine the wall clock also counts the time other
processes hold the CPU.
"""

from __future__ import annotations

import math
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bpda_slam.core.config import Config, Strategy
from bpda_slam.core.estimator import Estimator
from bpda_slam.core.geometry import T_planar
from bpda_slam.core.strategies import Hypotheses
from bpda_slam.core.types import Detection, Frame, Odometry, SensorModel

SENSOR = SensorModel(max_range=8.0, horizontal_fov_deg=100.0, vertical_fov_deg=90.0)
CLASS_NAMES = tuple(f"class{k}" for k in range(10))
ASSOCIATION_METRICS = ("association_accuracy", "ari", "landmark_f1", "duplicate_landmarks")


def associate_frame(est: Estimator, frame: Frame, T_world_body: np.ndarray) -> list[Hypotheses]:
    """The front-end association of one frame at pose ``T_world_body``, through the same calls
    ``Estimator.step`` makes before it applies the decisions (tests/test_bench.py checks that
    the decisions equal those of ``step``). The map is not changed."""
    dets = est._prepare(frame, T_world_body)
    est._frame_gates = est._gate_frame(dets)
    return est.strategy.associate(est.frame_context(frame.index), dets)


def _detection_covariance(p_body: np.ndarray) -> np.ndarray:
    r = float(np.linalg.norm(p_body))
    sigma = 0.03 + 0.02 * r
    return sigma * sigma * np.eye(3)


def _class_probs(k: int, K: int) -> np.ndarray:
    s = np.full(K, 0.15 / (K - 1))
    s[k] = 0.85
    return s


def fill_map(est: Estimator, n: int, density: float, rng: np.random.Generator) -> float:
    """Put ``n`` random landmarks into ``est.map`` (see the module docstring); returns the side
    of the square world in metres."""
    side = math.sqrt(n / density)
    pos = np.column_stack(
        [rng.uniform(0, side, n), rng.uniform(0, side, n), rng.uniform(0.3, 1.7, n)]
    )
    cls = rng.integers(0, est.K, n)
    m = est.map
    R0 = _detection_covariance(np.array([4.0, 0.0, 0.0]))
    index, m.index = m.index, _DeferredIndex()  # one bulk insertion below instead of N
    try:
        for j in range(n):
            m.birth(pos[j], R0, _class_probs(int(cls[j]), est.K), 0, j)
    finally:
        m.index = index
    counts = rng.uniform(3.0, 20.0, n)
    cov = R0[None] / counts[:, None, None]
    m.n[:n] = counts
    m.cov[:n] = cov
    m.Lambda[:n] = np.linalg.inv(cov)
    m.eta[:n] = np.einsum("nij,nj->ni", m.Lambda[:n], pos)
    m.a[:n] = est.config.frontend.a0 + counts[:, None] * np.stack(
        [_class_probs(int(c), est.K) for c in cls]
    )
    m.confirm_ready()
    index.set_many(np.arange(n), m.mean[:n])
    index.rebuild()
    m.refresh_max_eig()
    return side


class _DeferredIndex:
    """Takes the place of the map's spatial index while :func:`fill_map` adds landmarks one by
    one; the real index then receives them in one ``set_many`` (the map's own index insertion
    per birth costs O(N) each, which would make filling a 100k map quadratic)."""

    def set(self, idx: int, point: np.ndarray) -> None:
        pass


def _frames(
    positions: np.ndarray,
    classes: np.ndarray,
    side: float,
    count: int,
    rng: np.random.Generator,
    K: int,
) -> list[tuple[Frame, np.ndarray]]:
    """``count`` frames at random poses with their detections (module docstring)."""
    out: list[tuple[Frame, np.ndarray]] = []
    margin = min(SENSOR.max_range, 0.25 * side)
    odo_cov = 1e-4 * np.eye(6)
    while len(out) < count:
        x, y = rng.uniform(margin, side - margin, 2)
        T = T_planar(float(x), float(y), float(rng.uniform(-np.pi, np.pi)))
        near = np.flatnonzero(
            np.abs(positions[:, 0] - x) + np.abs(positions[:, 1] - y) < 2 * SENSOR.max_range
        )
        p_body = (positions[near] - T[:3, 3]) @ T[:3, :3]
        vis = near[SENSOR.visible(p_body)]
        vis = vis[rng.random(len(vis)) < 0.7]
        dets = []
        for j in vis:
            pb = (positions[j] - T[:3, 3]) @ T[:3, :3]
            R = _detection_covariance(pb)
            z = pb + rng.multivariate_normal(np.zeros(3), R)
            s = _class_probs(int(classes[j]), K)
            dets.append(Detection(z, R, s, gt_landmark=int(j), has_gt=True))
        for _ in range(rng.poisson(0.2)):
            r, az = rng.uniform(1, SENSOR.max_range), np.radians(rng.uniform(-50, 50))
            z = np.array([r * np.cos(az), r * np.sin(az), rng.uniform(0.3, 1.7)])
            s = _class_probs(int(rng.integers(K)), K)
            dets.append(Detection(z, _detection_covariance(z), s, has_gt=True))
        if not dets:
            continue
        order = rng.permutation(len(dets))
        frame = Frame(
            index=len(out) + 1,
            stamp=float(len(out) + 1),
            odometry=Odometry(np.eye(4), odo_cov),
            detections=tuple(dets[i] for i in order),
        )
        out.append((frame, T))
    return out


def _time_frames(est: Estimator, frames: list[tuple[Frame, np.ndarray]], warmup: int) -> dict:
    """Per-detection association time of each frame after ``warmup`` frames: wall clock
    (``perf_counter``) and this process's CPU time (``process_time``, which leaves out the time
    other processes of a shared machine take the CPU away)."""
    wall: list[float] = []
    cpu: list[float] = []
    gated: list[int] = []
    dets = 0
    for k, (frame, T) in enumerate(frames):
        c0, t0 = time.process_time(), time.perf_counter()
        associate_frame(est, frame, T)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if k < warmup:
            continue
        D = len(frame.detections)
        wall.append(1e3 * dt / D)
        cpu.append(1e3 * dc / D)
        gated.append(sum(len(g.indices) for g in est._frame_gates))
        dets += D
    q = np.percentile(wall, [50, 95])
    qc = np.percentile(cpu, [50, 95])
    return {
        "p50_ms": float(q[0]),
        "p95_ms": float(q[1]),
        "p50_cpu_ms": float(qc[0]),
        "p95_cpu_ms": float(qc[1]),
        "candidates": float(sum(gated) / max(dets, 1)),
        "detections_per_frame": float(dets / max(len(wall), 1)),
    }


def measure_association_scaling(
    sizes: tuple[int, ...] = (100, 1000, 10_000, 100_000),
    frames: int = 200,
    density: float = 0.5,
    warmup: int = 5,
    strategy: str = Strategy.BPDA_GMM.value,
    seed: int = 1,
) -> dict[str, Any]:
    """Association time per detection (ms, p50 and p95 over frames) for maps of each size in
    ``sizes`` (module docstring). Returns lists aligned with ``landmarks`` (the map sizes built,
    increasing) plus the growth of p95 between the sizes closest to 1k and 100k."""
    sizes = tuple(sorted(int(n) for n in sizes))
    out: dict[str, Any] = {
        "strategy": strategy,
        "density_per_m2": density,
        "frames": frames,
        "landmarks": [],
        "world_side_m": [],
        "build_s": [],
        "pending": [],
    }
    for state in ("steady", "pending"):
        for key in (
            "p50_ms",
            "p95_ms",
            "p50_cpu_ms",
            "p95_cpu_ms",
            "candidates",
            "detections_per_frame",
        ):
            out[f"{state}_{key}"] = []
    for n in sizes:
        rng = np.random.default_rng([seed, n])
        est = Estimator(Config(strategy=Strategy(strategy), seed=seed), CLASS_NAMES, SENSOR)
        t0 = time.perf_counter()
        side = fill_map(est, n, density, rng)
        out["build_s"].append(time.perf_counter() - t0)
        out["landmarks"].append(len(est.map.index))
        out["world_side_m"].append(side)
        cls = np.argmax(est.map.a[:n], axis=1)
        frame_list = _frames(est.map.mean[:n].copy(), cls, side, frames + warmup, rng, est.K)
        for k, v in _time_frames(est, frame_list, warmup).items():
            out[f"steady_{k}"].append(v)
        # the worst case between two rebuilds: as many moved landmarks as the index tolerates
        index = est.map.index
        limit = int(max(index.min_rebuild, index.rebuild_fraction * len(index)))
        ids = rng.choice(n, size=min(limit, n), replace=False)
        rebuilds = index.rebuilds
        offset = (index.slack + 0.05) * np.array([1.0, 0.0, 0.0])
        est.map.set_means(ids, est.map.mean[ids] + offset)
        out["pending"].append(len(ids) if index.rebuilds == rebuilds else 0)
        for k, v in _time_frames(est, frame_list, warmup).items():
            out[f"pending_{k}"].append(v)
    out["growth_1k_100k"] = _growth(out)
    return out


def _growth(out: dict[str, Any]) -> dict[str, Any] | None:
    """p95 at the size nearest 100k over p95 at the size nearest 1k (both index states, wall
    and CPU time)."""
    lms = out["landmarks"]
    if len(lms) < 2:
        return None
    lo = int(np.argmin([abs(math.log10(max(n, 1)) - 3) for n in lms]))
    hi = int(np.argmin([abs(math.log10(max(n, 1)) - 5) for n in lms]))
    if lo == hi:
        return None
    growth: dict[str, Any] = {"from": lms[lo], "to": lms[hi]}
    for state in ("steady", "pending"):
        for clock in ("", "_cpu"):
            p95 = out[f"{state}_p95{clock}_ms"]
            growth[f"{state}{clock}"] = p95[hi] / p95[lo]
    return growth


def measure_log_overhead(
    dataset: str, strategy: str, seed: int, repeats: int = 1
) -> dict[str, Any]:
    """Wall time of the same run without and with a run log (``run(..., log=...)``), in
    alternation ``repeats`` times; the ratio is of the medians. The log goes to a temporary
    file that is deleted afterwards (its size is reported). The association metrics of both
    runs must agree (``same_metrics``)."""
    from bpda_slam.app.run import build_config, run
    from bpda_slam.datasets.registry import open_dataset

    cfg = build_config(strategy=strategy, seed=seed)
    ds = open_dataset(dataset, seed=seed)
    plain: list[float] = []
    logged: list[float] = []
    sizes: list[int] = []
    same = True
    with tempfile.TemporaryDirectory(prefix="bpda-bench-") as tmp:
        for k in range(repeats):
            t0 = time.perf_counter()
            a = run(ds, cfg)
            plain.append(time.perf_counter() - t0)
            path = Path(tmp) / f"run{k}.mcap"
            t0 = time.perf_counter()
            b = run(ds, cfg, log=path)
            logged.append(time.perf_counter() - t0)
            sizes.append(path.stat().st_size)
            same &= all(a.metrics.get(m) == b.metrics.get(m) for m in ASSOCIATION_METRICS)
    return {
        "dataset": ds.name,
        "frames": len(ds),
        "repeats": repeats,
        "without_log_s": plain,
        "with_log_s": logged,
        "log_bytes": statistics.median(sizes),
        "ratio": statistics.median(logged) / statistics.median(plain),
        "same_metrics": bool(same),
    }
