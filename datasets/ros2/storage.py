"""The storage files of a bag (one ``.mcap`` file or a rosbag2 directory) and their records
(:func:`..mcap_io.file_records`)."""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from mcap.records import McapRecord

from ..mcap_io import Damage, file_records, header_profile
from .common import Ros2BagError


@dataclass(frozen=True)
class _StorageFile:
    path: Path
    file_compressed: bool = False  # rosbag2 compression_mode "file" (zstd)
    message_compressed: bool = False  # rosbag2 compression_mode "message" (zstd)


def _natural_key(name: str) -> list[Any]:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def storage_files(path: str | os.PathLike[str]) -> list[Path]:
    """The storage files of a bag in reading order: the ``.mcap`` file itself, or the files a
    rosbag2 directory's ``metadata.yaml`` lists (without one, its ``*.mcap`` files in natural
    order: ``bag_2.mcap`` before ``bag_10.mcap``)."""
    return [s.path for s in _storage(Path(path))]


def _storage(path: Path) -> list[_StorageFile]:
    if not path.exists():
        raise Ros2BagError(path, "no such file or directory")
    if not path.is_dir():
        return [_StorageFile(path)]
    meta_path = path / "metadata.yaml"
    if not meta_path.exists():
        found = sorted(path.glob("*.mcap"), key=lambda p: _natural_key(p.name))
        if not found:
            raise Ros2BagError(path, "not a rosbag2 directory: no metadata.yaml and no .mcap files")
        return [_StorageFile(p) for p in found]
    try:
        meta = yaml.safe_load(meta_path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise Ros2BagError(meta_path, f"cannot read the rosbag2 metadata: {exc}") from exc
    info = meta.get("rosbag2_bagfile_information") if isinstance(meta, dict) else None
    if not isinstance(info, dict):
        raise Ros2BagError(meta_path, "no rosbag2_bagfile_information mapping")
    storage_id = info.get("storage_identifier", "mcap")
    if storage_id != "mcap":
        raise Ros2BagError(
            meta_path,
            f"storage {storage_id!r} is not supported, only mcap (convert the bag with "
            "`ros2 bag convert` or `rosbags-convert`)",
        )
    mode = info.get("compression_mode") or ""
    fmt = info.get("compression_format") or ""
    if mode and mode.lower() != "none" and fmt != "zstd":
        raise Ros2BagError(meta_path, f"compression format {fmt!r} is not supported (only zstd)")
    names = info.get("relative_file_paths") or [f.get("path") for f in info.get("files") or []]
    if not names:
        raise Ros2BagError(meta_path, "relative_file_paths is empty")
    files = []
    for name in names:
        p = path / str(name)
        if not p.exists():
            raise Ros2BagError(meta_path, f"the storage file {name!r} it lists does not exist")
        files.append(
            _StorageFile(
                p,
                file_compressed=mode.lower() == "file",
                message_compressed=mode.lower() == "message",
            )
        )
    return files


def _records(sf: _StorageFile) -> Iterator[McapRecord | Damage]:
    """The records of one storage file in order up to DataEnd (:func:`.mcap_io.file_records`)."""
    return file_records(sf.path, zstd_file=sf.file_compressed, error=Ros2BagError)


def is_ros2_bag(path: str | os.PathLike[str]) -> bool:
    """True for a rosbag2 directory (``metadata.yaml``, or ``.mcap`` files of the ``ros2``
    profile), or an MCAP file whose header profile is ``ros2`` (the project's scenario files
    have an empty profile: DESIGN.md §6)."""
    p = Path(path)
    if p.is_dir():
        if (p / "metadata.yaml").exists():
            return True
        found = sorted(p.glob("*.mcap"), key=lambda f: _natural_key(f.name))
        return bool(found) and header_profile(found[0]) == "ros2"
    return header_profile(p) == "ros2"
