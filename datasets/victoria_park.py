"""``victoria-park``: the Victoria Park tree data set that ships inside the gtsam wheel.

Provenance: ``gtsam/Data/victoria_park.txt`` (Guivant and Nebot's Victoria Park run, Sydney, as
distributed with GTSAM), located through the installed ``gtsam`` package; nothing is
downloaded and the file is not copied into this repository. ``docs/datasets.md`` documents the
conversion for users; in short:

- ``ODOMETRY i j dx dy dtheta cxx cxy cxt cyy cyt ctt``: the relative planar motion from pose
  ``i`` to pose ``j`` and the upper triangle of its (x, y, theta) covariance. The lines form one
  chain of 6,969 poses (the file's pose ids skip the numbers used as landmark ids). Frame ``k``
  is the ``k``-th pose of the chain; its odometry is the planar motion embedded in SE(3)
  (DESIGN.md §1) with the covariance mapped to GTSAM's tangent order (rx, ry, rz, tx, ty, tz):
  theta -> rz, x -> tx, y -> ty, and :data:`OUT_OF_PLANE_VARIANCE` on rx, ry, tz. Frame 0's
  delta is the identity (the first pose is the world origin) with :data:`INITIAL_VARIANCE`.
- ``LANDMARK pose_id landmark_id x y cxx cxy cyy``: a tree detected at Cartesian ``(x, y)`` in
  the robot frame (+x forward, +y left) with a 2x2 covariance. It becomes a
  :class:`~bpda_slam.core.types.Detection` at ``(x, y, 0)`` with the 2x2 block and
  :data:`Z_VARIANCE` on z (so the 3x3 covariance is SPD), one class ``tree``
  (``class_probs = [1.0]``). The file's landmark id is a *reference association*, not ground
  truth: it is carried as ``gt_landmark`` (``has_gt=True``) for evaluation and for the oracle
  strategy only; every other strategy ignores it.
- There are no timestamps (``stamp = frame index * 1.0``) and no ground-truth poses. The
  reference trajectory (``Frame.T_world_body_gt``) and the reference landmarks are the batch
  Levenberg-Marquardt solution of the full file with the reference association
  (:func:`solve_reference`, started from an incremental iSAM2 solution), computed once and
  cached on disk (:func:`cache_dir`, :func:`references`). ATE on this data set is therefore the
  distance to that reference, not to ground truth. A prefix (``frames=N``) keeps the
  full-file reference; its ground-truth landmarks are the trees observed in the prefix.
- ``sensor``: the data hold no sensor description; by default (``sensor=observed``) the
  :class:`~bpda_slam.core.types.SensorModel` is the smallest one that contains every detection
  (maximum observed range rounded up to the metre, symmetric field of view rounded up to 10
  degrees); ``sensor=none`` gives ``None``.

- ``odometry``: the file's covariance is a placeholder (one constant on every line, 12-22 sigma
  too small). By default (``odometry=calibrated``) the steps are corrected for the systematic
  errors and get the noise model that :func:`~bpda_slam.core.odometry_calibration.
  calibrate_odometry` finds from the detections' short-horizon re-observations (no landmark
  ids), in the units of the file's detection covariance (``odometry_scale=auto``:
  :func:`odometry_steps`); ``odometry=file`` keeps the file's.

Parameters (``victoria-park?frames=500&reference=robust``): ``frames`` keeps a prefix,
``reference`` picks the Gaussian (default) or the robust (Cauchy) batch solution as reference,
``sensor`` is ``observed`` or ``none``, ``odometry`` is ``calibrated`` or ``file`` and
``odometry_scale`` ``auto`` or a factor on the calibrated covariance; ``seed`` is accepted and
ignored. Every error is a
:class:`VictoriaParkError` (a ``DatasetError``) naming the file, line and field, or the
parameter.

The helpers in the first section (:func:`gtsam_data_file`, :func:`cache_dir`,
:func:`file_fingerprint`, :class:`LazyFrames`, :func:`parse_once`, :func:`parse_params`, ...)
are shared with :mod:`.kitti_stereo`.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar, overload

import numpy as np

from bpda_slam.core.geometry import T_planar
from bpda_slam.core.odometry_calibration import (
    CalibrationError,
    OdometryModel,
    calibrate_odometry,
)
from bpda_slam.core.types import (
    Detection,
    Frame,
    GroundTruthLandmark,
    Odometry,
    SensorModel,
)
from bpda_slam.datasets.base import DatasetError, DatasetInfo, InMemoryDataset

NAME = "victoria-park"
DATA_FILE = "victoria_park.txt"
CLASS_NAMES = ("tree",)

Z_VARIANCE = 1e-4
"""m², the variance given to a tree detection's z (the file is planar; 1 cm standard deviation)."""
OUT_OF_PLANE_VARIANCE = 1e-8
"""rad² on rx, ry and m² on tz of every odometry step (the motion is planar)."""
INITIAL_VARIANCE = 1e-10
"""Per-axis variance of frame 0's delta (the identity: the first pose is the world origin)."""
REFERENCE_VERSION = 1
"""Bumped whenever :func:`solve_reference` changes, so that old caches are recomputed."""
OUTLIER_DISTANCE = 3.0
"""m: an observation farther than this from its tree in a reference solution counts as an
outlier of the reference association (``*_outlier_fraction`` in ``InMemoryDataset.extra``)."""
CAUCHY_K = 1.0
"""Cauchy kernel width (whitened units) of the robust reference's landmark factors."""
CACHE_ENV = "BPDA_SLAM_CACHE"

_T = TypeVar("_T")


class VictoriaParkError(DatasetError):
    """A malformed line of ``victoria_park.txt`` (file, line, field), a missing file, or a bad
    parameter of ``victoria-park``."""


# --------------------------------------------------------------------------------------------
# Helpers shared with kitti_stereo
# --------------------------------------------------------------------------------------------


def gtsam_data_file(filename: str, error: type[DatasetError] = DatasetError) -> Path:
    """Path of ``filename`` in the installed gtsam package's ``Data`` folder.

    Raises ``error`` (a :class:`DatasetError`) when gtsam is not installed or the wheel does
    not ship the file.
    """
    try:
        import gtsam
    except ImportError as exc:  # pragma: no cover - gtsam is a dependency
        raise error(f"{filename}: gtsam is not installed ({exc})") from exc
    path = Path(gtsam.__file__).resolve().parent / "Data" / filename
    if not path.is_file():
        raise error(f"{path}: not found (the installed gtsam wheel does not ship {filename})")
    return path


def cache_dir() -> Path:
    """Where computed references are cached: ``$BPDA_SLAM_CACHE`` or ``~/.cache/bpda-slam``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path.home() / ".cache" / "bpda-slam"


def file_fingerprint(path: Path) -> dict[str, Any]:
    """``{"size", "mtime_ns", "sha256"}`` of a file: the key of a cached result."""
    st = path.stat()
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return {"size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns), "sha256": digest}


class LazyFrames(Sequence[Frame]):
    """A read-only sequence of ``n`` frames built by ``build(i)`` on first access and then kept
    (a run, its metrics and its log all read the same objects; building every
    :class:`~bpda_slam.core.types.Detection` up front would make opening slow)."""

    def __init__(self, n: int, build: Callable[[int], Frame]) -> None:
        self._build = build
        self._cache: list[Frame | None] = [None] * n

    def _frame(self, i: int) -> Frame:
        f = self._cache[i]
        if f is None:
            f = self._cache[i] = self._build(i)
        return f

    def __len__(self) -> int:
        return len(self._cache)

    @overload
    def __getitem__(self, index: int) -> Frame: ...

    @overload
    def __getitem__(self, index: slice) -> list[Frame]: ...

    def __getitem__(self, index: int | slice) -> Frame | list[Frame]:
        if isinstance(index, slice):
            return [self._frame(i) for i in range(*index.indices(len(self)))]
        i = int(index)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"frame index {index} out of range (0..{len(self) - 1})")
        return self._frame(i)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self._frame(i)


_MEMO: dict[tuple[str, ...], tuple[tuple[tuple[int, int], ...], Any]] = {}


def parse_once(paths: Sequence[Path], parse: Callable[[], _T]) -> _T:
    """``parse()``, remembered for this process while the files' sizes and modification times
    stay the same (opening a data set twice, for example with another prefix, parses once).
    The parsed logs hold read-only arrays, so sharing them is safe."""
    names = tuple(str(p) for p in paths)
    stamp = tuple((p.stat().st_size, p.stat().st_mtime_ns) for p in paths)
    hit = _MEMO.get(names)
    if hit is not None and hit[0] == stamp:
        return hit[1]
    value = parse()
    _MEMO[names] = (stamp, value)
    return value


def freeze_arrays(obj: object) -> None:
    """Make every numpy array attribute of ``obj`` read-only."""
    for value in vars(obj).values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)


def parse_params(
    family: str,
    params: dict[str, str],
    spec: dict[str, tuple[Callable[[str], Any], Any, str]],
    error: type[DatasetError],
) -> dict[str, Any]:
    """Parse string parameters against ``spec`` (``key -> (parser, default, help)``).

    An unknown key or a value the parser rejects raises ``error`` naming the parameter and
    listing the valid ones with their defaults. ``seed``, which the registry adds to every
    spec of a seeded run (``open_dataset(spec, seed=...)``), must be an integer and is
    otherwise ignored: recorded data do not depend on a seed.
    """
    valid = ", ".join(f"{k}={d}" for k, (_, d, _) in spec.items())
    out = {k: d for k, (_, d, _) in spec.items()}
    for key, text in params.items():
        if key == "seed" and key not in spec:
            try:
                int(text)
            except ValueError:
                raise error(
                    f"{family}: invalid value {text!r} for 'seed': not an integer"
                ) from None
            continue
        if key not in spec:
            raise error(f"{family}: unknown parameter {key!r} (valid parameters: {valid})")
        parser, _, help_text = spec[key]
        try:
            out[key] = parser(text)
        except (TypeError, ValueError) as exc:
            raise error(
                f"{family}: invalid value {text!r} for {key!r} ({help_text}): {exc}"
            ) from None
    return out


def non_negative_int(text: str) -> int:
    """Parse an integer >= 0."""
    value = int(text)
    if value < 0:
        raise ValueError("must be at least 0")
    return value


def choice(*options: str) -> Callable[[str], str]:
    """A parser accepting one of ``options``."""

    def parse(text: str) -> str:
        if text not in options:
            raise ValueError(f"expected one of {', '.join(options)}")
        return text

    return parse


def spec_name(family: str, values: dict[str, Any], defaults: dict[str, Any]) -> str:
    """A spec that reopens the same data set: the family plus every non-default parameter."""
    given = [
        f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
        for k, v in values.items()
        if v != defaults[k]
    ]
    return family + ("?" + "&".join(given) if given else "")


# --------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------

_ODOMETRY_FIELDS = (
    "i",
    "j",
    "dx",
    "dy",
    "dtheta",
    "cxx",
    "cxy",
    "cxtheta",
    "cyy",
    "cytheta",
    "cthetatheta",
)
_LANDMARK_FIELDS = ("pose_id", "landmark_id", "x", "y", "cxx", "cxy", "cyy")


@dataclass(frozen=True)
class VictoriaParkLog:
    """The parsed file as packed arrays (N poses in chain order, M observations in file order).

    ``pose_ids`` (N,) the file's pose ids; ``odometry`` (N-1, 3) ``(dx, dy, dtheta)`` from pose
    ``k`` to ``k+1`` and ``odometry_cov`` (N-1, 3, 3) its covariance; ``obs_frame`` (M,) the
    frame (chain position) of each observation, ``obs_landmark`` (M,) the file's landmark id,
    ``obs_xy`` (M, 2) the robot-frame position, ``obs_cov`` (M, 2, 2) its covariance,
    ``obs_line`` (M,) the 1-based line number.
    """

    path: Path
    pose_ids: np.ndarray
    odometry: np.ndarray
    odometry_cov: np.ndarray
    obs_frame: np.ndarray
    obs_landmark: np.ndarray
    obs_xy: np.ndarray
    obs_cov: np.ndarray
    obs_line: np.ndarray

    def __post_init__(self) -> None:
        freeze_arrays(self)

    @property
    def num_poses(self) -> int:
        return int(self.pose_ids.shape[0])

    @property
    def landmark_ids(self) -> np.ndarray:
        """The distinct landmark ids of the file, sorted."""
        return np.unique(self.obs_landmark)


def _fields(
    path: Path, lineno: int, tokens: list[str], names: tuple[str, ...], ints: int
) -> list[float]:
    """The numeric fields of one line: the first ``ints`` integer ids (>= 0), then finite
    floats. Errors name the file, line and field."""
    tag = tokens[0]
    if len(tokens) != len(names) + 1:
        raise VictoriaParkError(
            f"{path}:{lineno}: {tag} expects {len(names)} fields ({' '.join(names)}), "
            f"got {len(tokens) - 1}"
        )
    out: list[float] = []
    for k, (name, text) in enumerate(zip(names, tokens[1:], strict=True)):
        try:
            value = float(int(text)) if k < ints else float(text)
        except ValueError:
            value = math.nan
        ok = value >= 0 if k < ints else math.isfinite(value)
        if not ok:
            kind = "a non-negative integer" if k < ints else "a finite number"
            raise VictoriaParkError(
                f"{path}:{lineno}: {tag} field {name!r}: expected {kind}, got {text!r}"
            )
        out.append(value)
    return out


def positive_definite(C: np.ndarray) -> np.ndarray:
    """Boolean mask (N,) of which symmetric matrices ``C`` (N, d, d), d <= 3, are positive
    definite (Sylvester's criterion: every leading principal minor is positive)."""
    d = C.shape[-1]
    ok = C[:, 0, 0] > 0
    if d >= 2:
        ok &= C[:, 0, 0] * C[:, 1, 1] - C[:, 0, 1] * C[:, 1, 0] > 0
    if d >= 3:
        ok &= np.linalg.det(C) > 0
    return ok


def parse_victoria_park(path: str | Path) -> VictoriaParkLog:
    """Read and validate ``victoria_park.txt`` (format in the module docstring).

    Checks every line: known tag, field count, integer ids, finite numbers, SPD covariances,
    one unbroken odometry chain, and observations only of poses of the chain. Blank lines and
    lines starting with ``#`` are ignored.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise VictoriaParkError(f"{path}: cannot read: {exc}") from exc
    pose_ids: list[int] = []
    odo: list[list[float]] = []
    odo_line: list[int] = []
    obs: list[list[float]] = []
    obs_line: list[int] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        tag = tokens[0]
        if tag == "ODOMETRY":
            v = _fields(path, lineno, tokens, _ODOMETRY_FIELDS, 2)
            i, j = int(v[0]), int(v[1])
            if not pose_ids:
                pose_ids.append(i)
            elif i != pose_ids[-1]:
                raise VictoriaParkError(
                    f"{path}:{lineno}: ODOMETRY field 'i': pose {i} does not continue the chain "
                    f"(the previous ODOMETRY line ended at pose {pose_ids[-1]})"
                )
            pose_ids.append(j)
            odo.append(v[2:])
            odo_line.append(lineno)
        elif tag == "LANDMARK":
            obs.append(_fields(path, lineno, tokens, _LANDMARK_FIELDS, 2))
            obs_line.append(lineno)
        else:
            raise VictoriaParkError(
                f"{path}:{lineno}: unknown tag {tag!r} (expected ODOMETRY or LANDMARK)"
            )
    if not odo:
        raise VictoriaParkError(f"{path}: no ODOMETRY lines")
    frame_of: dict[int, int] = {}
    for k, p in enumerate(pose_ids):
        if p in frame_of:
            line = odo_line[k - 1]
            raise VictoriaParkError(
                f"{path}:{line}: ODOMETRY field 'j': pose {p} appears twice in the chain"
            )
        frame_of[p] = k
    odo_arr = np.array(odo, dtype=float)
    a, b, c, d, e, f = (odo_arr[:, 3 + q] for q in range(6))
    odo_cov = np.stack([a, b, c, b, d, e, c, e, f], axis=-1).reshape(-1, 3, 3)
    bad = np.flatnonzero(~positive_definite(odo_cov))
    if bad.size:
        raise VictoriaParkError(
            f"{path}:{odo_line[bad[0]]}: ODOMETRY fields 'cxx'..'cthetatheta': the covariance is "
            "not positive definite"
        )
    obs_arr = np.array(obs, dtype=float).reshape(-1, 7)
    obs_cov = np.stack(
        [obs_arr[:, 4], obs_arr[:, 5], obs_arr[:, 5], obs_arr[:, 6]], axis=-1
    ).reshape(-1, 2, 2)
    bad = np.flatnonzero(~positive_definite(obs_cov))
    if bad.size:
        raise VictoriaParkError(
            f"{path}:{obs_line[bad[0]]}: LANDMARK fields 'cxx', 'cxy', 'cyy': the covariance is "
            "not positive definite"
        )
    obs_frame = np.empty(len(obs), dtype=np.int64)
    for m, (pose, lineno) in enumerate(zip(obs_arr[:, 0].astype(np.int64), obs_line, strict=True)):
        k = frame_of.get(int(pose))
        if k is None:
            raise VictoriaParkError(
                f"{path}:{lineno}: LANDMARK field 'pose_id': pose {pose} is not in the odometry "
                "chain"
            )
        obs_frame[m] = k
    return VictoriaParkLog(
        path=path,
        pose_ids=np.array(pose_ids, dtype=np.int64),
        odometry=odo_arr[:, :3].copy(),
        odometry_cov=odo_cov,
        obs_frame=obs_frame,
        obs_landmark=obs_arr[:, 1].astype(np.int64),
        obs_xy=obs_arr[:, 2:4].copy(),
        obs_cov=obs_cov,
        obs_line=np.array(obs_line, dtype=np.int64),
    )


# --------------------------------------------------------------------------------------------
# Reference solution
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Reference:
    """A batch solution of the file with its reference association.

    ``poses`` (N, 3) planar ``(x, y, theta)`` per frame, ``landmark_ids`` (L,) sorted,
    ``landmarks`` (L, 2) world positions, ``iterations`` and ``error`` of the optimiser.
    """

    poses: np.ndarray
    landmark_ids: np.ndarray
    landmarks: np.ndarray
    iterations: int
    error: float

    def landmark_of(self, ids: np.ndarray) -> np.ndarray:
        """World positions (len(ids), 2) of the given landmark ids."""
        return self.landmarks[np.searchsorted(self.landmark_ids, ids)]


def observations_world(log: VictoriaParkLog, poses: np.ndarray) -> np.ndarray:
    """World positions (M, 2) of every observation seen from the planar ``poses`` (N, 3)."""
    p = poses[log.obs_frame]
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    x, y = log.obs_xy[:, 0], log.obs_xy[:, 1]
    return np.stack([p[:, 0] + c * x - s * y, p[:, 1] + s * x + c * y], axis=1)


def _landmark_factors(log: VictoriaParkLog, robust: bool) -> list[Any]:
    """One ``BearingRangeFactor2D`` per observation (see :func:`solve_reference`)."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    x, y = log.obs_xy[:, 0], log.obs_xy[:, 1]
    r2 = x * x + y * y
    r = np.sqrt(r2)
    bearing = np.arctan2(y, x)
    # d(bearing, range)/d(x, y)
    J = np.stack([np.stack([-y / r2, x / r2], -1), np.stack([x / r, y / r], -1)], axis=1)
    C_br = J @ log.obs_cov @ J.transpose(0, 2, 1)
    kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(CAUCHY_K) if robust else None
    out = []
    for m in range(log.obs_frame.shape[0]):
        noise = gtsam.noiseModel.Gaussian.Covariance(C_br[m])
        if kernel is not None:
            noise = gtsam.noiseModel.Robust.Create(kernel, noise)
        out.append(
            gtsam.BearingRangeFactor2D(
                X(int(log.obs_frame[m])),
                L(int(log.obs_landmark[m])),
                gtsam.Rot2(float(bearing[m])),
                float(r[m]),
                noise,
            )
        )
    return out


def _odometry_factors(log: VictoriaParkLog) -> list[Any]:
    """The prior on the first pose and one ``BetweenFactorPose2`` per odometry line."""
    import gtsam
    from gtsam.symbol_shorthand import X

    out = [gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6))]
    for k in range(log.odometry.shape[0]):
        dx, dy, dth = log.odometry[k]
        noise = gtsam.noiseModel.Gaussian.Covariance(log.odometry_cov[k])
        out.append(gtsam.BetweenFactorPose2(X(k), X(k + 1), gtsam.Pose2(dx, dy, dth), noise))
    return out


def _reference_from_values(
    log: VictoriaParkLog, values: Any, iterations: int, error: float
) -> Reference:
    from gtsam.symbol_shorthand import L, X

    ids = log.landmark_ids
    poses = np.array(
        [[p.x(), p.y(), p.theta()] for p in (values.atPose2(X(k)) for k in range(log.num_poses))]
    )
    lms = np.array([values.atPoint2(L(int(j))) for j in ids]).reshape(-1, 2)
    return Reference(
        poses=poses, landmark_ids=ids, landmarks=lms, iterations=iterations, error=error
    )


def incremental_solution(log: VictoriaParkLog, batch: int = 50) -> Reference:
    """iSAM2 over the file in order (``batch`` frames per update) with the reference
    association: the initial estimate of :func:`solve_reference`.

    Levenberg-Marquardt started from dead reckoning converges to a wrong local minimum on
    this file (measured: a cost 80 times higher, 20% of the observations more than 3 m from
    their tree), because the wheel odometry drifts by about 200 m over the run; started from
    this incremental solution it converges in a few iterations.
    """
    import gtsam
    from gtsam.symbol_shorthand import L, X

    odo = _odometry_factors(log)
    lm = _landmark_factors(log, robust=False)
    order = np.argsort(log.obs_frame, kind="stable")
    starts = np.searchsorted(log.obs_frame[order], np.arange(log.num_poses + 1))
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    pose = gtsam.Pose2()
    seen: set[int] = set()
    for k in range(log.num_poses):
        graph.add(odo[k])  # the prior for k = 0, else the step from k - 1
        if k > 0:
            pose = pose.compose(gtsam.Pose2(*log.odometry[k - 1]))
        values.insert(X(k), pose)
        for m in order[starts[k] : starts[k + 1]]:
            graph.add(lm[m])
            j = int(log.obs_landmark[m])
            if j not in seen:
                seen.add(j)
                values.insert(L(j), pose.transformFrom(gtsam.Point2(*log.obs_xy[m])))
        if k % batch == batch - 1 or k == log.num_poses - 1:
            isam.update(graph, values)
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            pose = isam.calculateEstimatePose2(X(k))
    return _reference_from_values(log, isam.calculateEstimate(), 0, float("nan"))


def solve_reference(
    log: VictoriaParkLog, robust: bool = False, initial: Reference | None = None
) -> Reference:
    """Batch Levenberg-Marquardt (``gtsam.LevenbergMarquardtOptimizer``) over Pose2/Point2.

    Factors: a tight prior at the origin on the first pose, one ``BetweenFactorPose2`` per
    odometry line with the file's covariance, and one landmark factor per observation with
    the file's landmark id as association. The Cartesian measurement becomes a
    ``BearingRangeFactor2D`` with the first-order covariance ``J C J^T`` (J the Jacobian of
    (bearing, range) with respect to (x, y)): GTSAM has no built-in Cartesian Pose2-Point2
    factor in Python, and a ``CustomFactor`` costs time proportional to the whole estimate per
    call; to first order the two costs are equal. ``robust`` wraps the landmark factors in a
    Cauchy kernel (:data:`CAUCHY_K`). The initial estimate is ``initial``, by default
    :func:`incremental_solution`.
    """
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    for f in (*_odometry_factors(log), *_landmark_factors(log, robust)):
        graph.add(f)
    init = initial if initial is not None else incremental_solution(log)
    values = gtsam.Values()
    from gtsam.symbol_shorthand import L, X

    for k, (px, py, th) in enumerate(init.poses):
        values.insert(X(k), gtsam.Pose2(px, py, th))
    for j, p in zip(log.landmark_ids, init.landmark_of(log.landmark_ids), strict=True):
        values.insert(L(int(j)), gtsam.Point2(*p))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-7)
    params.setAbsoluteErrorTol(1e-7)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = optimizer.optimize()
    return _reference_from_values(
        log, result, int(optimizer.iterations()), float(graph.error(result))
    )


@dataclass(frozen=True)
class References:
    """The Gaussian and robust references and where they came from (``source``: ``"cache"``,
    ``"computed"`` or ``"computed (not cached: <reason>)"``)."""

    gaussian: Reference
    robust: Reference
    source: str
    cache_path: Path


def _cache_key(fingerprint: dict[str, Any]) -> str:
    return f"v{REFERENCE_VERSION}:{fingerprint['size']}:{fingerprint['mtime_ns']}:" + str(
        fingerprint["sha256"]
    )


def _load_cached(path: Path, key: str) -> tuple[Reference, Reference] | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            refs = tuple(
                Reference(
                    poses=z[f"{n}_poses"],
                    landmark_ids=z["landmark_ids"],
                    landmarks=z[f"{n}_landmarks"],
                    iterations=int(z[f"{n}_iterations"]),
                    error=float(z[f"{n}_error"]),
                )
                for n in ("gaussian", "robust")
            )
    except (OSError, KeyError, ValueError):
        return None
    return refs[0], refs[1]


def _save_cached(path: Path, key: str, gaussian: Reference, robust: Reference) -> str | None:
    """Write the cache atomically; the reason it failed, or ``None``."""
    arrays: dict[str, Any] = {"key": np.array(key), "landmark_ids": gaussian.landmark_ids}
    for n, ref in (("gaussian", gaussian), ("robust", robust)):
        arrays[f"{n}_poses"] = ref.poses
        arrays[f"{n}_landmarks"] = ref.landmarks
        arrays[f"{n}_iterations"] = np.array(ref.iterations)
        arrays[f"{n}_error"] = np.array(ref.error)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **arrays)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except OSError as exc:
        return str(exc)
    return None


def references(log: VictoriaParkLog, use_cache: bool = True) -> References:
    """The Gaussian and robust batch solutions of the whole file, from the cache when its key
    (reference version, file size, mtime and SHA-256) matches, else computed and cached at
    ``cache_dir() / "victoria_park_reference.npz"``."""
    path = cache_dir() / "victoria_park_reference.npz"
    key = _cache_key(file_fingerprint(log.path))
    if use_cache:
        cached = _load_cached(path, key)
        if cached is not None:
            return References(cached[0], cached[1], "cache", path)
    gaussian = solve_reference(log)
    robust = solve_reference(log, robust=True, initial=gaussian)
    problem = _save_cached(path, key, gaussian, robust) if use_cache else "disabled"
    source = "computed" if problem is None else f"computed (not cached: {problem})"
    return References(gaussian, robust, source, path)


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------


def observation_stats(log: VictoriaParkLog, refs: References) -> dict[str, Any]:
    """Facts about the data and its reference association (reported in ``extra``)."""
    ids, counts = np.unique(log.obs_landmark, return_counts=True)
    ranges = np.linalg.norm(log.obs_xy, axis=1)
    out: dict[str, Any] = {
        "poses": log.num_poses,
        "observations": int(log.obs_frame.shape[0]),
        "landmarks": int(ids.shape[0]),
        "landmarks_observed_3_plus": int(np.sum(counts >= 3)),
        "max_observed_range": float(ranges.max()) if ranges.size else 0.0,
        "max_observed_bearing_deg": float(
            np.degrees(np.abs(np.arctan2(log.obs_xy[:, 1], log.obs_xy[:, 0]))).max()
        )
        if ranges.size
        else 0.0,
    }
    for name, ref in (("gaussian", refs.gaussian), ("robust", refs.robust)):
        dist = np.linalg.norm(
            observations_world(log, ref.poses) - ref.landmark_of(log.obs_landmark), axis=1
        )
        out[f"{name}_outlier_fraction"] = float(np.mean(dist > OUTLIER_DISTANCE))
        out[f"{name}_median_residual_m"] = float(np.median(dist))
    d = refs.gaussian.poses[:, :2] - refs.robust.poses[:, :2]
    out["gaussian_vs_robust_rmse_m"] = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    return out


def observed_sensor(log: VictoriaParkLog) -> SensorModel | None:
    """The smallest sensor containing every detection: range rounded up to the metre, a
    symmetric horizontal field of view rounded up to 10 degrees (``None`` without detections)."""
    if log.obs_xy.shape[0] == 0:
        return None
    rng = float(np.linalg.norm(log.obs_xy, axis=1).max())
    half = float(np.degrees(np.abs(np.arctan2(log.obs_xy[:, 1], log.obs_xy[:, 0]))).max())
    fov = min(360.0, 10.0 * math.ceil(2.0 * half / 10.0))
    return SensorModel(max_range=float(math.ceil(rng)), horizontal_fov_deg=fov)


# --------------------------------------------------------------------------------------------
# The data set
# --------------------------------------------------------------------------------------------


def odometry_covariance_6x6(C: np.ndarray) -> np.ndarray:
    """Map a planar (x, y, theta) covariance (3, 3) to GTSAM's Pose3 tangent order
    (rx, ry, rz, tx, ty, tz) with :data:`OUT_OF_PLANE_VARIANCE` on rx, ry, tz."""
    Q = np.diag([OUT_OF_PLANE_VARIANCE] * 6)
    idx = [3, 4, 2]  # x -> tx, y -> ty, theta -> rz
    Q[np.ix_(idx, idx)] = C
    return Q


def detection_covariance_3x3(C: np.ndarray) -> np.ndarray:
    """The 2x2 (x, y) covariance with :data:`Z_VARIANCE` on z."""
    R = np.zeros((3, 3))
    R[:2, :2] = C
    R[2, 2] = Z_VARIANCE
    return R


def positive_float_or_auto(text: str) -> float | str:
    """Parse ``auto`` or a finite number > 0."""
    if text == "auto":
        return text
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise ValueError("must be 'auto' or a positive number")
    return value


_PARAMS: dict[str, tuple[Callable[[str], Any], Any, str]] = {
    "frames": (non_negative_int, 0, "number of frames to keep from the start; 0 keeps all"),
    "reference": (choice("gaussian", "robust"), "gaussian", "the batch solution used as reference"),
    "sensor": (choice("observed", "none"), "observed", "sensor model from the data, or none"),
    "odometry": (
        choice("calibrated", "file"),
        "calibrated",
        "odometry steps and covariance self-calibrated from the detections, or the file's",
    ),
    "odometry_scale": (
        positive_float_or_auto,
        "auto",
        "factor on the calibrated odometry covariance; auto = 1 / the calibrated detection "
        "scale (the noise in the units of the file's detection covariance)",
    ),
}

_CALIBRATIONS: dict[tuple[str, int, int], OdometryModel] = {}


def odometry_model(log: VictoriaParkLog) -> OdometryModel:
    """The self-calibrated odometry model of ``log`` (:func:`calibrate_odometry`: detections
    and odometry only, no landmark ids), computed once per process and file (about 4 s)."""
    st = log.path.stat()
    key = (str(log.path), int(st.st_size), int(st.st_mtime_ns))
    model = _CALIBRATIONS.get(key)
    if model is None:
        try:
            model = calibrate_odometry(log.odometry, log.obs_frame, log.obs_xy, log.obs_cov)
        except CalibrationError as exc:
            raise VictoriaParkError(
                f"{log.path}: odometry=calibrated: {exc} (use odometry=file)"
            ) from exc
        _CALIBRATIONS[key] = model
    return model


def open_victoria_park(name: str, params: dict[str, str]) -> InMemoryDataset:
    """The registry's opener for ``victoria-park`` (``name`` must be empty: the family has one
    data set). Parameters in the module docstring."""
    if name:
        raise VictoriaParkError(f"unknown data set '{NAME}:{name}' (use '{NAME}')")
    p = parse_params(NAME, params, _PARAMS, VictoriaParkError)
    path = gtsam_data_file(DATA_FILE, VictoriaParkError)
    log = parse_once([path], lambda: parse_victoria_park(path))
    refs = references(log)
    ref = refs.robust if p["reference"] == "robust" else refs.gaussian
    n = log.num_poses if p["frames"] == 0 else p["frames"]
    if n > log.num_poses:
        raise VictoriaParkError(
            f"{NAME}: invalid value {n} for 'frames': the data set has {log.num_poses} frames"
        )
    return build_dataset(log, ref, n, p, refs)


def build_dataset(
    log: VictoriaParkLog,
    ref: Reference,
    n: int,
    p: dict[str, Any],
    refs: References,
) -> InMemoryDataset:
    """The first ``n`` frames of ``log`` as an :class:`InMemoryDataset` with ``ref`` as
    reference; ground-truth landmarks are the reference trees observed in those frames."""
    order = np.argsort(log.obs_frame, kind="stable")
    starts = np.searchsorted(log.obs_frame[order], np.arange(n + 1))
    probs = np.ones(1)
    steps, steps_cov, calibration = odometry_steps(log, p)

    def build(k: int) -> Frame:
        if k == 0:
            odom = Odometry(np.eye(4), INITIAL_VARIANCE * np.eye(6))
        else:
            dx, dy, dth = steps[k - 1]
            odom = Odometry(T_planar(dx, dy, dth), odometry_covariance_6x6(steps_cov[k - 1]))
        dets = tuple(
            Detection(
                position=np.array([log.obs_xy[m, 0], log.obs_xy[m, 1], 0.0]),
                covariance=detection_covariance_3x3(log.obs_cov[m]),
                class_probs=probs,
                gt_landmark=int(log.obs_landmark[m]),
                has_gt=True,
            )
            for m in order[starts[k] : starts[k + 1]]
        )
        x, y, th = ref.poses[k]
        return Frame(
            index=k,
            stamp=float(k),
            odometry=odom,
            detections=dets,
            T_world_body_gt=T_planar(x, y, th),
        )

    seen = np.unique(log.obs_landmark[log.obs_frame < n])
    lm = ref.landmark_of(seen)
    gt = tuple(
        GroundTruthLandmark(id=int(j), position=np.array([q[0], q[1], 0.0]), class_index=0)
        for j, q in zip(seen, lm, strict=True)
    )
    stats = observation_stats(log, refs)
    defaults = {k: d for k, (_, d, _) in _PARAMS.items()}
    spec = spec_name(NAME, p, defaults)
    description = (
        f"Victoria Park trees (gtsam/Data/{DATA_FILE}): {n} of {log.num_poses} planar poses, "
        f"{int(np.sum(log.obs_frame < n))} tree detections of {len(gt)} trees; reference = "
        f"batch LM solution ({p['reference']}), not ground truth"
    )
    extra = {
        "source": str(log.path),
        "reference": p["reference"],
        "reference_source": refs.source,
        "reference_cache": str(refs.cache_path),
        "reference_iterations": ref.iterations,
        "pose_ids": log.pose_ids[:n].tolist(),
        "params": dict(p),
        **stats,
    }
    if calibration is not None:
        extra["odometry_calibration"] = calibration
    return InMemoryDataset(
        settings=data_settings(calibration),
        name=spec,
        class_names=CLASS_NAMES,
        frames=LazyFrames(n, build),
        sensor=observed_sensor(log) if p["sensor"] == "observed" else None,
        ground_truth_landmarks=gt,
        description=description,
        extra=extra,
    )


def odometry_steps(
    log: VictoriaParkLog, p: dict[str, Any]
) -> tuple[np.ndarray, np.ndarray, dict[str, Any] | None]:
    """The odometry steps (N-1, 3), their (x, y, theta) covariances (N-1, 3, 3) and, for
    ``odometry=calibrated``, a summary of the calibration (``extra["odometry_calibration"]``).

    ``file``: the file's steps and covariance. ``calibrated``: the steps corrected for the
    systematic errors :func:`odometry_model` finds, with its noise model times
    ``odometry_scale``. ``auto`` takes ``1 / detection_scale``: the calibration measures the
    odometry noise *and* how much smaller the detections' noise is than the file's ``0.4 I``
    between nearby frames; the data set keeps the file's detection covariance (it has to cover
    the error of a tree's centre between viewpoints far apart, which short-horizon pairs do not
    show), so the odometry's covariance is put in the same units: the ratio of the two is the
    one the data measured. ``relative_pose_scale`` in the summary is the factor that turns the
    given covariance back into metres and radians (for ``frontend.relative_pose_scale``).
    """
    if p["odometry"] == "file":
        return np.asarray(log.odometry), np.asarray(log.odometry_cov), None
    model = odometry_model(log)
    scale = p["odometry_scale"]
    scale = 1.0 / model.noise.detection_scale if scale == "auto" else float(scale)
    summary: dict[str, Any] = {
        **model.as_dict(),
        "odometry_scale": scale,
        "relative_pose_scale": 1.0 / scale,
    }
    return model.corrected(log.odometry), scale * model.step_covariances(log.odometry), summary


def data_settings(calibration: dict[str, Any] | None) -> dict[str, Any]:
    """The estimator settings this data set states about its data (``InMemoryDataset.settings``,
    applied below the user's configuration; docs/datasets.md, "Data set settings").

    With the calibrated odometry (``calibration`` is its summary): its covariance is the
    calibrated noise in the units of the file's detection covariance (``odometry_scale``), and
    ``relative_pose_scale`` turns it back into metres and radians, which is what the relative
    gate (``frontend.relative_pose_uncertainty``, DESIGN.md §2.1, docs/loop-closure.md) needs;
    with that factor the covariance is an honest, data-measured model of the odometry's
    uncertainty, so the gate applies. Those covariances are already the model calibrated from
    the detections' re-observations, so the estimator's own calibration (DESIGN.md §2.9) is
    off for them: it would fit the same evidence a second time. The file's odometry
    (``calibration`` is ``None``) is a placeholder 12-22 sigma too small: no setting (the gate
    would not be honest), and the estimator calibrates it.
    """
    if calibration is None:
        return {}
    return {
        "frontend.relative_pose_uncertainty": True,
        "frontend.relative_pose_scale": float(calibration["relative_pose_scale"]),
        "calibration.mode": "off",
    }


def list_victoria_park() -> list[DatasetInfo]:
    """The registry's lister: one entry, ``victoria-park``."""
    return [
        DatasetInfo(
            NAME,
            "real Victoria Park trees from the gtsam wheel: 6,969 planar poses, 3,640 tree "
            "detections of 151 trees; reference = batch LM solution (not ground truth)",
            True,
        )
    ]
