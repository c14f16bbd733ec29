"""Data set names to frame sources: ``sim:<preset>?k=v``, scenario ``.mcap`` paths, and the
registered real data sets. ``bpda-slam datasets`` lists every entry with one line each.

The registry imports the readers (lazily, when a name is first opened); the readers never
import the registry: :class:`DatasetError` and :class:`DatasetInfo` are defined in
:mod:`.base` and re-exported here for callers of the registry."""

from __future__ import annotations

import os
from collections.abc import Callable
from urllib.parse import parse_qsl, urlsplit

from .base import DatasetError, DatasetInfo, InMemoryDataset

__all__ = [
    "DatasetError",
    "DatasetInfo",
    "list_datasets",
    "open_dataset",
    "parse_spec",
    "register_family",
]

_FAMILIES: dict[
    str, tuple[Callable[[str, dict[str, str]], InMemoryDataset], Callable[[], list[DatasetInfo]]]
] = {}


def register_family(
    prefix: str,
    opener: Callable[[str, dict[str, str]], InMemoryDataset],
    lister: Callable[[], list[DatasetInfo]],
) -> None:
    """Register a family of data sets named ``prefix:<name>`` (or ``prefix`` alone)."""
    _FAMILIES[prefix] = (opener, lister)


def _load_builtin_families() -> None:
    if "sim" not in _FAMILIES:
        from .sim import presets

        register_family("sim", presets.open_preset, presets.list_presets)
    if "victoria-park" not in _FAMILIES:
        from . import victoria_park

        register_family(
            victoria_park.NAME, victoria_park.open_victoria_park, victoria_park.list_victoria_park
        )
    if "kitti00-stereo" not in _FAMILIES:
        from . import kitti_stereo

        register_family(
            kitti_stereo.NAME, kitti_stereo.open_kitti_stereo, kitti_stereo.list_kitti_stereo
        )
    if "rgbd" not in _FAMILIES:
        from . import rgbd

        register_family(rgbd.NAME, rgbd.open_rgbd, rgbd.list_rgbd)


def parse_spec(spec: str) -> tuple[str, str, dict[str, str]]:
    """Split ``sim:aliased?seed=3&landmarks=400`` into ``("sim", "aliased", {...})``."""
    parts = urlsplit(spec)
    base = spec.split("?", 1)[0]
    params = dict(parse_qsl(parts.query, keep_blank_values=True)) if "?" in spec else {}
    family, _, name = base.partition(":")
    return family, name, params


def open_dataset(spec: str, seed: int | None = None, ros2: dict | None = None) -> InMemoryDataset:
    """Open a data set by registered name, scenario-file path or ROS 2 bag.

    ``seed`` (when given) overrides a ``seed`` parameter of simulated worlds. A path is read
    as a ROS 2 bag when ``ros2`` is given (keyword arguments of
    :func:`bpda_slam.datasets.ros2.read_ros2_bag`) or when the file says it is one (rosbag2
    directory or ``ros2`` MCAP profile); otherwise as a scenario file (DESIGN.md §6).
    """
    if spec.endswith(".mcap") or os.path.isdir(spec) or os.path.exists(spec):
        from .ros2 import is_ros2_bag, read_ros2_bag

        if ros2 is not None or is_ros2_bag(spec):
            return read_ros2_bag(spec, **(ros2 or {}))
        from .scenario import read_scenario

        return read_scenario(spec)
    _load_builtin_families()
    family, name, params = parse_spec(spec)
    if seed is not None:
        params["seed"] = str(seed)
    if family not in _FAMILIES:
        known = ", ".join(sorted(_FAMILIES))
        raise DatasetError(f"unknown data set {spec!r} (families: {known}; or a .mcap path)")
    opener, _ = _FAMILIES[family]
    return opener(name, params)


def list_datasets() -> list[DatasetInfo]:
    """Every registered data set, one entry each."""
    _load_builtin_families()
    out: list[DatasetInfo] = []
    for _, lister in _FAMILIES.values():
        out.extend(lister())
    return out
