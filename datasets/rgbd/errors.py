"""The exception of the RGB-D data sets."""

from __future__ import annotations

from bpda_slam.datasets.base import DatasetError


class RgbdError(DatasetError):
    """An unknown scene, an unknown or invalid parameter of ``rgbd:<scene>``, or a scene or
    sequence that cannot be built (a ``DatasetError``, so registry callers catch only that)."""
