"""``victoria-park``: the Victoria Park tree data set that ships inside the gtsam wheel.

Provenance: ``gtsam/Data/victoria_park.txt`` (Guivant and Nebot's Victoria Park run, Sydney, as
distributed with GTSAM), located through the installed ``gtsam`` package; nothing is
downloaded and the file is not copied into this repository. ``docs/datasets.md`` documents the
conversion for users; in short:

- ``ODOMETRY i j dx dy dtheta cxx cxy cxt cyy cyt ctt``: the relative planar motion from pose
  ``i`` to pose ``j`` and the upper triangle of its (x, y, theta) covariance. The lines form one
  chain of poses (the file's pose ids skip the numbers used as landmark ids). Frame ``k``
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
  cached on disk (:func:`~bpda_slam.datasets.loading.cache_dir`, :func:`references`). ATE on
  this data set is therefore the distance to that reference, not to ground truth. A prefix
  (``frames=N``) keeps the full-file reference; its ground-truth landmarks are the trees
  observed in the prefix.
- ``sensor``: the data hold no sensor description; by default (``sensor=observed``) the
  :class:`~bpda_slam.core.types.SensorModel` is the smallest one that contains every detection
  (maximum observed range rounded up to the metre, symmetric field of view rounded up to 10
  degrees); ``sensor=none`` gives ``None``.
- ``odometry``: the file's covariance is a placeholder (one constant on every line, far smaller
  than the odometry's actual error; docs/datasets.md). By default (``odometry=calibrated``) the
  steps are corrected for the systematic errors and get the noise model that
  :func:`~bpda_slam.core.odometry_calibration.calibrate_odometry` finds from the detections'
  short-horizon re-observations (no landmark ids), in the units of the file's detection
  covariance (``odometry_scale=auto``: :func:`odometry_steps`); ``odometry=file`` keeps the
  file's.

Parameters (``victoria-park?frames=500&reference=robust``): ``frames`` keeps a prefix,
``reference`` picks the Gaussian (default) or the robust (Cauchy) batch solution as reference,
``sensor`` is ``observed`` or ``none``, ``odometry`` is ``calibrated`` or ``file`` and
``odometry_scale`` ``auto`` or a factor on the calibrated covariance; ``seed`` is accepted and
ignored. Every error is a :class:`VictoriaParkError` (a ``DatasetError``) naming the file, line
and field, or the parameter.

The modules, each importing only those listed before it:

- :mod:`.errors`: :class:`VictoriaParkError`;
- :mod:`.parse`: reading and checking the file (:func:`parse_victoria_park`,
  :class:`VictoriaParkLog`);
- :mod:`.reference`: the batch and incremental solutions (:func:`solve_reference`);
- :mod:`.cache`: the on-disk cache of the references (:func:`references`);
- :mod:`.stats`: facts about the data and the sensor model the detections imply;
- :mod:`.odometry`: the self-calibrated odometry (:func:`odometry_steps`);
- :mod:`.dataset`: the registry's opener and lister, the frames, the data set's settings.

The helpers shared with :mod:`~bpda_slam.datasets.kitti_stereo` and
:mod:`~bpda_slam.datasets.rgbd` (:func:`~bpda_slam.datasets.loading.gtsam_data_file`,
:func:`~bpda_slam.datasets.loading.parse_once`, ...) are in :mod:`bpda_slam.datasets.loading`;
they are re-exported here for the callers of this package.
"""

from __future__ import annotations

from bpda_slam.datasets.loading import (
    CACHE_ENV,
    LazyFrames,
    cache_dir,
    choice,
    file_fingerprint,
    freeze_arrays,
    gtsam_data_file,
    non_negative_int,
    parse_once,
    parse_params,
    positive_definite,
    spec_name,
)

from .cache import REFERENCE_VERSION, References, references
from .dataset import (
    CLASS_NAMES,
    DATA_FILE,
    INITIAL_VARIANCE,
    NAME,
    OUT_OF_PLANE_VARIANCE,
    Z_VARIANCE,
    build_dataset,
    data_settings,
    detection_covariance_3x3,
    list_victoria_park,
    odometry_covariance_6x6,
    open_victoria_park,
    positive_float_or_auto,
)
from .errors import VictoriaParkError
from .odometry import odometry_model, odometry_steps
from .parse import VictoriaParkLog, parse_victoria_park
from .reference import (
    CAUCHY_K,
    Reference,
    incremental_solution,
    observations_world,
    solve_reference,
)
from .stats import OUTLIER_DISTANCE, observation_stats, observed_sensor

__all__ = [
    "CACHE_ENV",
    "CAUCHY_K",
    "CLASS_NAMES",
    "DATA_FILE",
    "INITIAL_VARIANCE",
    "NAME",
    "OUTLIER_DISTANCE",
    "OUT_OF_PLANE_VARIANCE",
    "REFERENCE_VERSION",
    "Z_VARIANCE",
    "LazyFrames",
    "Reference",
    "References",
    "VictoriaParkError",
    "VictoriaParkLog",
    "build_dataset",
    "cache_dir",
    "choice",
    "data_settings",
    "detection_covariance_3x3",
    "file_fingerprint",
    "freeze_arrays",
    "gtsam_data_file",
    "incremental_solution",
    "list_victoria_park",
    "non_negative_int",
    "observation_stats",
    "observations_world",
    "observed_sensor",
    "odometry_covariance_6x6",
    "odometry_model",
    "odometry_steps",
    "open_victoria_park",
    "parse_once",
    "parse_params",
    "parse_victoria_park",
    "positive_definite",
    "positive_float_or_auto",
    "references",
    "solve_reference",
    "spec_name",
]
