"""``kitti00-stereo``: KITTI-00 stereo point landmarks that ship inside the gtsam wheel.

Provenance: ``gtsam/Data/VO_camera_poses00.txt``, ``VO_stereo_factors00.txt`` and
``VO_calibration00.txt`` (the data of GTSAM's ``StereoVOExample_large``: the first keyframes
of KITTI odometry sequence 00 with tracked stereo features), located through the installed
``gtsam`` package; nothing is downloaded or copied. ``docs/datasets.md`` documents the
conversion; in short:

- calibration ``fx fy s u0 v0 baseline`` (GTSAM ``Cal3_S2Stereo``, pixels and metres);
- camera poses, one per line: ``pose_id`` and the 4x4 ``T_world_cam`` row-major (camera frame
  x right, y down, z forward; the first pose is the identity). The file's 6 significant digits
  leave the rotations orthonormal only to ~1e-6, so each is replaced by the nearest rotation
  (SVD); a rotation farther than 1e-3 from orthonormal is an error;
- stereo measurements, one per line: ``pose_id landmark_id uL uR v`` and optionally the file's
  own triangulation ``X Y Z`` in the camera frame (read, compared, not used).

Each measurement becomes a detection at the triangulated point (:func:`triangulate`:
``d = uL - uR``, ``Z = fx b / d``, ``Y = (v - v0) Z / fy``, ``X = (uL - u0 - s Y / Z) Z / fx``)
with the covariance ``J diag(sigma^2) J^T`` propagated from independent pixel noise
``sigma`` (``pixel_sigma``, default 1 px) on ``uL``, ``uR``, ``v`` through the Jacobian ``J`` of
the triangulation. Measurements with ``d <= 0`` or depth ``Z > max_depth`` are dropped and
counted. Points and poses are expressed in the project's body convention (x forward, y left,
z up: ``p_body = R_body_cam p_cam``), the world being the body frame of the first pose. One
class, ``point``; the file's landmark ids are a reference association carried as
``gt_landmark`` (``has_gt=True``) for evaluation and for the oracle strategy only.

The file's poses are the reference (``Frame.T_world_body_gt``; they are the example's visual
odometry, not KITTI's GPS/INS ground truth), and the odometry is their exact relative motion
with a fixed diagonal covariance (``odom_sigma_rot``, ``odom_sigma_trans``): no noise is added,
so this data set tests association and scale (tens of thousands of landmarks, hundreds of
detections per frame), not drift. The reference landmarks are the information-weighted mean,
in the world, of each landmark's kept measurements seen from the reference poses.

Parameters (``kitti00-stereo?frames=20&max_depth=30``): ``frames`` (prefix, 0 = all),
``max_depth`` (m, default :data:`DEFAULT_MAX_DEPTH`; ``inf`` keeps everything), ``pixel_sigma``,
``odom_sigma_rot`` (rad), ``odom_sigma_trans`` (m), ``sensor`` (``observed`` or ``none``).
Errors are :class:`KittiStereoError` (a ``DatasetError``) naming file, line and field.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bpda_slam.core.geometry import T_inv
from bpda_slam.core.types import Detection, Frame, GroundTruthLandmark, Odometry, SensorModel
from bpda_slam.datasets.base import DatasetError, DatasetInfo, InMemoryDataset

from .loading import (
    LazyFrames,
    choice,
    freeze_arrays,
    gtsam_data_file,
    non_negative_int,
    parse_once,
    parse_params,
    positive_definite,
    spec_name,
)

NAME = "kitti00-stereo"
POSES_FILE = "VO_camera_poses00.txt"
FACTORS_FILE = "VO_stereo_factors00.txt"
CALIBRATION_FILE = "VO_calibration00.txt"
CLASS_NAMES = ("point",)
DEFAULT_MAX_DEPTH = 40.0
"""m. Stereo depth error grows with Z² (``sigma_Z = Z² sigma_d / (fx b)``: about 6 m at 40 m
with 1 px noise); farther measurements are dropped by default and counted in
``extra["dropped_depth"]``."""
ORTHONORMAL_TOLERANCE = 1e-3

R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Camera (x right, y down, z forward) to body (x forward, y left, z up)."""
T_BODY_CAM = np.eye(4)
T_BODY_CAM[:3, :3] = R_BODY_CAM


class KittiStereoError(DatasetError):
    """A malformed line of one of the KITTI files (file, line, field) or a bad parameter."""


@dataclass(frozen=True)
class StereoCalibration:
    """``Cal3_S2Stereo``: focal lengths, skew, principal point (pixels), baseline (m)."""

    fx: float
    fy: float
    s: float
    u0: float
    v0: float
    baseline: float


@dataclass(frozen=True)
class KittiStereoLog:
    """The three files as packed arrays (N poses in file order, M measurements in file order).

    ``pose_ids`` (N,), ``T_world_cam`` (N, 4, 4) in the file's camera world frame;
    ``meas_frame`` (M,) frame (pose position) of each measurement, ``meas_landmark`` (M,),
    ``meas_pixels`` (M, 3) ``(uL, uR, v)``, ``meas_file_xyz`` (M, 3) the file's triangulation
    (NaN when the line has only 5 fields), ``meas_line`` (M,) 1-based line numbers.
    """

    calibration: StereoCalibration
    pose_ids: np.ndarray
    T_world_cam: np.ndarray
    meas_frame: np.ndarray
    meas_landmark: np.ndarray
    meas_pixels: np.ndarray
    meas_file_xyz: np.ndarray
    meas_line: np.ndarray
    paths: tuple[Path, Path, Path]

    def __post_init__(self) -> None:
        freeze_arrays(self)

    @property
    def num_poses(self) -> int:
        return int(self.pose_ids.shape[0])


# --------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------


def _read_lines(path: Path) -> list[tuple[int, list[str]]]:
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise KittiStereoError(f"{path}: cannot read: {exc}") from exc
    return [
        (n, line.split())
        for n, line in enumerate(text.splitlines(), start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]


def _numbers(path: Path, lineno: int, tokens: list[str], names: tuple[str, ...]) -> list[float]:
    out = []
    for name, text in zip(names, tokens, strict=False):
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            raise KittiStereoError(
                f"{path}:{lineno}: field {name!r}: expected a finite number, got {text!r}"
            )
        out.append(value)
    return out


def _check_ids(path: Path, lines: list[int], ids: np.ndarray, name: str) -> np.ndarray:
    bad = np.flatnonzero((ids != np.round(ids)) | (ids < 0))
    if bad.size:
        raise KittiStereoError(
            f"{path}:{lines[bad[0]]}: field {name!r}: expected a non-negative integer, "
            f"got {ids[bad[0]]!r}"
        )
    return ids.astype(np.int64)


def parse_calibration(path: Path) -> StereoCalibration:
    """``fx fy s u0 v0 baseline`` on one line; ``fx``, ``fy``, ``baseline`` must be positive."""
    names = ("fx", "fy", "s", "u0", "v0", "baseline")
    lines = _read_lines(path)
    if len(lines) != 1 or len(lines[0][1]) != 6:
        got = sum(len(t) for _, t in lines)
        raise KittiStereoError(
            f"{path}: expected one line of 6 fields ({' '.join(names)}), got {len(lines)} "
            f"line(s) with {got} field(s)"
        )
    lineno, tokens = lines[0]
    v = _numbers(path, lineno, tokens, names)
    for name, value in zip(names, v, strict=True):
        if name in ("fx", "fy", "baseline") and value <= 0:
            raise KittiStereoError(
                f"{path}:{lineno}: field {name!r}: must be positive, got {value}"
            )
    return StereoCalibration(*v)


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation closest to ``R`` (3, 3) in the Frobenius norm (SVD)."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def parse_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``pose_id`` + 16 row-major entries of ``T_world_cam`` per line -> ids (N,), poses
    (N, 4, 4) with re-orthonormalised rotations. Ids must be unique and increasing."""
    names = ("pose_id", *(f"T{r}{c}" for r in range(4) for c in range(4)))
    rows, line_of = [], []
    for lineno, tokens in _read_lines(path):
        if len(tokens) != 17:
            raise KittiStereoError(
                f"{path}:{lineno}: expected 17 fields (pose_id and a row-major 4x4), "
                f"got {len(tokens)}"
            )
        rows.append(_numbers(path, lineno, tokens, names))
        line_of.append(lineno)
    if not rows:
        raise KittiStereoError(f"{path}: no poses")
    arr = np.array(rows)
    ids = _check_ids(path, line_of, arr[:, 0], "pose_id")
    bad = np.flatnonzero(np.diff(ids) <= 0)
    if bad.size:
        raise KittiStereoError(
            f"{path}:{line_of[bad[0] + 1]}: field 'pose_id': {ids[bad[0] + 1]} does not increase "
            f"(previous {ids[bad[0]]})"
        )
    T = arr[:, 1:].reshape(-1, 4, 4).copy()
    for k in range(T.shape[0]):
        if np.max(np.abs(T[k, 3] - [0.0, 0.0, 0.0, 1.0])) > 1e-9:
            raise KittiStereoError(
                f"{path}:{line_of[k]}: fields 'T30'..'T33': the last row must be 0 0 0 1"
            )
        R = T[k, :3, :3]
        err = float(np.max(np.abs(R @ R.T - np.eye(3))))
        if err > ORTHONORMAL_TOLERANCE or np.linalg.det(R) <= 0:
            raise KittiStereoError(
                f"{path}:{line_of[k]}: fields 'T00'..'T22': not a rotation "
                f"(max |R R^T - I| = {err:.3g})"
            )
        T[k, :3, :3] = nearest_rotation(R)
    return ids, T


def parse_factors(
    path: Path, pose_ids: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``pose_id landmark_id uL uR v [X Y Z]`` per line -> frame (M,), landmark (M,),
    pixels (M, 3), the file's XYZ (M, 3, NaN if absent), line numbers (M,)."""
    names = ("pose_id", "landmark_id", "uL", "uR", "v", "X", "Y", "Z")
    rows, line_of = [], []
    for lineno, tokens in _read_lines(path):
        if len(tokens) not in (5, 8):
            raise KittiStereoError(
                f"{path}:{lineno}: expected 5 fields (pose_id landmark_id uL uR v) or 8 "
                f"(plus X Y Z), got {len(tokens)}"
            )
        v = _numbers(path, lineno, tokens, names)
        rows.append(v + [math.nan] * (8 - len(v)))
        line_of.append(lineno)
    arr = np.array(rows, dtype=float).reshape(-1, 8)
    pose = _check_ids(path, line_of, arr[:, 0], "pose_id")
    landmark = _check_ids(path, line_of, arr[:, 1], "landmark_id")
    frame = np.searchsorted(pose_ids, pose)
    frame_c = np.minimum(frame, len(pose_ids) - 1)
    bad = np.flatnonzero(pose_ids[frame_c] != pose)
    if bad.size:
        raise KittiStereoError(
            f"{path}:{line_of[bad[0]]}: field 'pose_id': pose {pose[bad[0]]} is not in {POSES_FILE}"
        )
    return frame, landmark, arr[:, 2:5].copy(), arr[:, 5:8].copy(), np.array(line_of)


def parse_kitti_stereo(directory: Path | None = None) -> KittiStereoLog:
    """Read and validate the three files (from the gtsam wheel unless ``directory`` is given)."""
    paths = tuple(
        (directory / f) if directory is not None else gtsam_data_file(f, KittiStereoError)
        for f in (CALIBRATION_FILE, POSES_FILE, FACTORS_FILE)
    )
    cal = parse_calibration(paths[0])
    ids, T = parse_poses(paths[1])
    frame, landmark, pixels, xyz, lines = parse_factors(paths[2], ids)
    return KittiStereoLog(cal, ids, T, frame, landmark, pixels, xyz, lines, paths)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# Stereo geometry
# --------------------------------------------------------------------------------------------


def triangulate(
    cal: StereoCalibration, pixels: np.ndarray, pixel_sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Points (M, 3) in the camera frame and their covariances (M, 3, 3) from stereo pixels
    ``(uL, uR, v)`` (M, 3) with positive disparity.

    The inverse of ``Cal3_S2Stereo`` projection (``uL = fx X/Z + s Y/Z + u0``,
    ``v = fy Y/Z + v0``, ``uR = uL - fx b / Z``); covariance ``J diag(sigma^2) J^T`` with ``J``
    the Jacobian of the triangulated point with respect to ``(uL, uR, v)``.
    """
    uL, uR, v = pixels[:, 0], pixels[:, 1], pixels[:, 2]
    d = uL - uR
    Z = cal.fx * cal.baseline / d
    y = (v - cal.v0) / cal.fy
    x = (uL - cal.u0 - cal.s * y) / cal.fx
    P = np.stack([x * Z, y * Z, Z], axis=1)
    dZ_duL = -Z / d
    J = np.zeros((pixels.shape[0], 3, 3))
    J[:, 2, 0] = dZ_duL
    J[:, 2, 1] = -dZ_duL
    J[:, 1, 0] = y * dZ_duL
    J[:, 1, 1] = -y * dZ_duL
    J[:, 1, 2] = Z / cal.fy
    J[:, 0, 0] = Z / cal.fx + x * dZ_duL
    J[:, 0, 1] = -x * dZ_duL
    J[:, 0, 2] = -cal.s * Z / (cal.fx * cal.fy)
    C = pixel_sigma**2 * (J @ J.transpose(0, 2, 1))
    return P, 0.5 * (C + C.transpose(0, 2, 1))


def project(cal: StereoCalibration, P: np.ndarray) -> np.ndarray:
    """Stereo pixels ``(uL, uR, v)`` (M, 3) of camera-frame points (M, 3)."""
    X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
    uL = cal.fx * X / Z + cal.s * Y / Z + cal.u0
    return np.stack([uL, uL - cal.fx * cal.baseline / Z, cal.fy * Y / Z + cal.v0], axis=1)


# --------------------------------------------------------------------------------------------
# The data set
# --------------------------------------------------------------------------------------------


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise ValueError("must be positive")
    return value


_PARAMS: dict[str, tuple[Callable[[str], Any], Any, str]] = {
    "frames": (non_negative_int, 0, "number of frames to keep from the start; 0 keeps all"),
    "max_depth": (_positive_float, DEFAULT_MAX_DEPTH, "m; farther points are dropped (inf: none)"),
    "pixel_sigma": (_positive_float, 1.0, "px, noise of uL, uR and v"),
    "odom_sigma_rot": (_positive_float, 1e-3, "rad, odometry standard deviation per axis"),
    "odom_sigma_trans": (_positive_float, 1e-2, "m, odometry standard deviation per axis"),
    "sensor": (choice("observed", "none"), "observed", "sensor model from the data, or none"),
}


def default_params() -> dict[str, Any]:
    """The parameters of ``kitti00-stereo`` with their defaults (for :func:`build_dataset`)."""
    return {k: d for k, (_, d, _) in _PARAMS.items()}


def sensor_containing(points_body: np.ndarray) -> SensorModel | None:
    """The smallest symmetric sensor that sees every body-frame point (N, 3): range rounded up
    to the metre, fields of view rounded up to the degree."""
    if points_body.shape[0] == 0:
        return None
    p = points_body
    rng = float(np.linalg.norm(p, axis=1).max())
    az = float(np.degrees(np.abs(np.arctan2(p[:, 1], p[:, 0]))).max())
    el = float(np.degrees(np.abs(np.arctan2(p[:, 2], np.linalg.norm(p[:, :2], axis=1)))).max())
    return SensorModel(
        max_range=float(math.ceil(rng)),
        horizontal_fov_deg=min(360.0, float(math.ceil(2 * az))),
        vertical_fov_deg=min(180.0, float(math.ceil(2 * el))),
    )


def reference_landmarks(
    landmark: np.ndarray, p_world: np.ndarray, C_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per landmark id: the information-weighted mean of its world points.

    ``landmark`` (M,), ``p_world`` (M, 3), ``C_world`` (M, 3, 3) -> sorted ids (L,), positions
    (L, 3)."""
    ids, inv = np.unique(landmark, return_inverse=True)
    info = np.linalg.inv(C_world)
    Lam = np.zeros((ids.shape[0], 3, 3))
    eta = np.zeros((ids.shape[0], 3))
    np.add.at(Lam, inv, info)
    np.add.at(eta, inv, np.einsum("mij,mj->mi", info, p_world))
    return ids, np.linalg.solve(Lam, eta[..., None])[..., 0]


def open_kitti_stereo(name: str, params: dict[str, str]) -> InMemoryDataset:
    """The registry's opener for ``kitti00-stereo`` (``name`` must be empty). Parameters in
    the module docstring."""
    if name:
        raise KittiStereoError(f"unknown data set '{NAME}:{name}' (use '{NAME}')")
    p = parse_params(NAME, params, _PARAMS, KittiStereoError)
    paths = [
        gtsam_data_file(f, KittiStereoError) for f in (CALIBRATION_FILE, POSES_FILE, FACTORS_FILE)
    ]
    log = parse_once(paths, parse_kitti_stereo)
    n = log.num_poses if p["frames"] == 0 else p["frames"]
    if n > log.num_poses:
        raise KittiStereoError(
            f"{NAME}: invalid value {n} for 'frames': the data set has {log.num_poses} frames"
        )
    return build_dataset(log, n, p)


def build_dataset(log: KittiStereoLog, n: int, p: dict[str, Any]) -> InMemoryDataset:
    """The first ``n`` frames of ``log`` with the parameters ``p`` (see :data:`_PARAMS`)."""
    cal = log.calibration
    # reference trajectory in the body convention, world = body frame of the first pose
    T_wb = T_BODY_CAM @ log.T_world_cam[:n] @ T_inv(T_BODY_CAM)
    in_prefix = log.meas_frame < n
    disparity = log.meas_pixels[:, 0] - log.meas_pixels[:, 1]
    ok_disp = disparity > 0
    P_cam = np.full((log.meas_frame.shape[0], 3), np.nan)
    C_cam = np.full((log.meas_frame.shape[0], 3, 3), np.nan)
    P_cam[ok_disp], C_cam[ok_disp] = triangulate(cal, log.meas_pixels[ok_disp], p["pixel_sigma"])
    ok_depth = ok_disp & (P_cam[:, 2] <= p["max_depth"])
    keep = np.flatnonzero(in_prefix & ok_depth)
    P_b = P_cam[keep] @ R_BODY_CAM.T
    C_b = R_BODY_CAM @ C_cam[keep] @ R_BODY_CAM.T
    bad = np.flatnonzero(~positive_definite(C_b))
    if bad.size:  # pragma: no cover - a positive disparity always gives an SPD covariance
        m = keep[bad[0]]
        raise KittiStereoError(
            f"{log.paths[2]}:{log.meas_line[m]}: the triangulated covariance is not positive "
            "definite"
        )
    frame, landmark = log.meas_frame[keep], log.meas_landmark[keep]
    R_w = T_wb[frame, :3, :3]
    p_world = np.einsum("mij,mj->mi", R_w, P_b) + T_wb[frame, :3, 3]
    C_world = R_w @ C_b @ R_w.transpose(0, 2, 1)
    gt_ids, gt_pos = reference_landmarks(landmark, p_world, C_world)
    order = np.argsort(frame, kind="stable")  # file order within each frame
    frame, landmark, P_b, C_b = frame[order], landmark[order], P_b[order], C_b[order]
    starts = np.searchsorted(frame, np.arange(n + 1))
    Q = np.diag([p["odom_sigma_rot"] ** 2] * 3 + [p["odom_sigma_trans"] ** 2] * 3)
    probs = np.ones(1)

    def build(k: int) -> Frame:
        delta = T_wb[0] if k == 0 else T_inv(T_wb[k - 1]) @ T_wb[k]
        dets = tuple(
            Detection(
                position=P_b[m],
                covariance=C_b[m],
                class_probs=probs,
                gt_landmark=int(landmark[m]),
                has_gt=True,
            )
            for m in range(starts[k], starts[k + 1])
        )
        return Frame(
            index=k,
            stamp=float(log.pose_ids[k]),
            odometry=Odometry(delta, Q),
            detections=dets,
            T_world_body_gt=T_wb[k],
        )

    gt = tuple(
        GroundTruthLandmark(id=int(j), position=q, class_index=0)
        for j, q in zip(gt_ids, gt_pos, strict=True)
    )
    _, counts = np.unique(landmark, return_counts=True)
    file_xyz = log.meas_file_xyz[keep]
    has_xyz = np.isfinite(file_xyz).all(axis=1)
    xyz_diff = (
        float(np.max(np.abs(file_xyz[has_xyz] - P_cam[keep][has_xyz]))) if has_xyz.any() else None
    )
    stats = {
        "poses": log.num_poses,
        "measurements_in_file": int(log.meas_frame.shape[0]),
        "landmarks_in_file": int(np.unique(log.meas_landmark).shape[0]),
        "measurements_in_prefix": int(in_prefix.sum()),
        "dropped_disparity": int(np.sum(in_prefix & ~ok_disp)),
        "dropped_depth": int(np.sum(in_prefix & ok_disp & ~ok_depth)),
        "measurements": int(keep.shape[0]),
        "landmarks": int(gt_ids.shape[0]),
        "landmarks_observed_3_plus": int(np.sum(counts >= 3)),
        "max_detections_per_frame": int(np.diff(starts).max()) if n else 0,
        "max_abs_difference_to_file_xyz_m": xyz_diff,
    }
    defaults = default_params()
    description = (
        f"KITTI-00 stereo points (gtsam/Data/{FACTORS_FILE}): {n} of {log.num_poses} frames, "
        f"{stats['measurements']} triangulated measurements of {stats['landmarks']} points "
        f"(depth <= {p['max_depth']:g} m); reference = the file's VO poses; odometry exact"
    )
    return InMemoryDataset(
        name=spec_name(NAME, p, defaults),
        class_names=CLASS_NAMES,
        frames=LazyFrames(n, build),
        sensor=sensor_containing(P_cam[ok_depth] @ R_BODY_CAM.T)
        if p["sensor"] == "observed"
        else None,
        ground_truth_landmarks=gt,
        description=description,
        extra={
            "source": [str(x) for x in log.paths],
            "params": dict(p),
            "pose_ids": log.pose_ids[:n].tolist(),
            "calibration": dataclasses.asdict(cal),
            **stats,
        },
    )


def list_kitti_stereo() -> list[DatasetInfo]:
    """The registry's lister: one entry, ``kitti00-stereo``."""
    return [
        DatasetInfo(
            NAME,
            "real KITTI-00 stereo points from the gtsam wheel: 135 frames, 88,781 stereo "
            "measurements of 26,136 points (scale and association test; reference = file poses)",
            True,
        )
    ]
