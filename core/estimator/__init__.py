"""The online estimator: ``Estimator.step(frame) -> StepResult`` (DESIGN.md §2, §3; STYLE.md).

Per frame: predict the pose from odometry, prepare the detections in the world frame, let the
strategy score every detection's hypotheses through the joint gate, resolve per-frame
exclusivity, apply births and closed-form updates to the semantic Gaussians, add one
max-mixture semantic factor per detection to iSAM2, run the confirmation rule, update the
back-end, and let the front-end means of the landmarks near the robot follow the back-end.
No I/O happens here.

Modules: :mod:`.estimator` (the class, its state and the step), :mod:`.association` (world
frame, gate, decisions), :mod:`.merge` (duplicates), :mod:`.confirmation` (the confirmation
rule), :mod:`.closure` (loop closure), :mod:`.calibration` (noise calibration).
"""

from __future__ import annotations

from .confirmation import OBSERVED_FOV_FLOOR_DEG
from .errors import EstimatorError
from .estimator import Estimator

__all__ = ["OBSERVED_FOV_FLOOR_DEG", "Estimator", "EstimatorError"]
