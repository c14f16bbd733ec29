"""The simulator's exception."""

from __future__ import annotations

from bpda_slam.datasets.base import DatasetError


class SimError(DatasetError):
    """An unknown preset, an unknown or invalid parameter, or a world that cannot be built.

    A subclass of :class:`bpda_slam.datasets.registry.DatasetError`, so callers of the registry
    need to catch only that.
    """
