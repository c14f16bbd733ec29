"""The exception of ``victoria-park``."""

from __future__ import annotations

from bpda_slam.datasets.base import DatasetError


class VictoriaParkError(DatasetError):
    """A malformed line of ``victoria_park.txt`` (file, line, field), a missing file, or a bad
    parameter of ``victoria-park``."""
