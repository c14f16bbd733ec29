"""One pass over a bag: its topics with types and counts, and the raw messages of the topics
that may be needed."""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Message, Schema
from mcap_ros2.decoder import DecoderFactory

from ..mcap_io import Damage, read_summary
from .common import Ros2BagTruncatedWarning, TopicInfo
from .storage import _records, _storage, _StorageFile


def _normalise_type(name: str) -> str:
    """``nav_msgs/Odometry`` -> ``nav_msgs/msg/Odometry`` (some converters drop ``msg``)."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


@dataclass
class _Channel:
    topic: str
    type: str
    encoding: str
    schema: Schema | None
    factory: DecoderFactory
    file: str
    message_compressed: bool
    decoder: Callable[[bytes], Any] | None = None


@dataclass(frozen=True)
class _Raw:
    channel: _Channel
    log_time: int
    data: bytes


@dataclass
class _Scan:
    label: str
    topics: dict[str, dict[str, int]] = field(default_factory=dict)  # name -> type -> count
    messages: dict[str, list[_Raw]] = field(default_factory=dict)
    damage: Damage | None = None

    def topic_infos(self) -> list[TopicInfo]:
        return _topic_infos(self.topics)


def _topic_infos(topics: Mapping[str, Mapping[str, int]]) -> list[TopicInfo]:
    return sorted(
        (TopicInfo(n, t, c) for n, types in topics.items() for t, c in types.items()),
        key=lambda i: (i.name, i.type),
    )


def _scan(
    label: str,
    files: Sequence[_StorageFile],
    keep: Callable[[str, str], bool],
    count_only: bool = False,
) -> _Scan:
    """Read the storage files in order up to the first damage. Messages of topics for which
    ``keep(topic, type)`` holds are stored raw; every topic is counted."""
    scan = _Scan(label)
    for sf in files:
        factory = DecoderFactory()  # schema ids are per file
        schemas: dict[int, Schema] = {}
        channels: dict[int, _Channel] = {}
        for record in _records(sf):
            if isinstance(record, Damage):
                scan.damage = record
                return scan
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                schema = schemas.get(record.schema_id)
                typ = _normalise_type(schema.name) if schema is not None else "(no schema)"
                ch = _Channel(
                    record.topic,
                    typ,
                    record.message_encoding,
                    schema,
                    factory,
                    str(sf.path),
                    sf.message_compressed,
                )
                channels[record.id] = ch
                scan.topics.setdefault(record.topic, {}).setdefault(typ, 0)
            elif isinstance(record, Message):
                ch = channels.get(record.channel_id)
                if ch is None:
                    continue  # a message before its channel: not valid MCAP, ignored
                scan.topics[ch.topic][ch.type] += 1
                if not count_only and keep(ch.topic, ch.type):
                    scan.messages.setdefault(ch.topic, []).append(
                        _Raw(ch, record.log_time, record.data)
                    )
    return scan


def _summary_topics(sf: _StorageFile) -> dict[str, dict[str, int]] | None:
    """Topic counts from an indexed file's summary section, or None (then the file is read)."""
    if sf.file_compressed:
        return None
    try:
        with open(sf.path, "rb") as f:
            summary = read_summary(f, None)
    except OSError:
        return None
    if summary is None or summary.statistics is None or not summary.channels:
        return None
    out: dict[str, dict[str, int]] = {}
    counts = summary.statistics.channel_message_counts
    for cid, ch in summary.channels.items():
        schema = summary.schemas.get(ch.schema_id)
        typ = _normalise_type(schema.name) if schema is not None else "(no schema)"
        by_type = out.setdefault(ch.topic, {})
        by_type[typ] = by_type.get(typ, 0) + counts.get(cid, 0)
    return out


def list_topics(path: str | os.PathLike[str]) -> list[TopicInfo]:
    """Every topic of a bag (a ``.mcap`` file or a rosbag2 directory) with its type and message
    count, sorted by name (what ``bpda-slam inspect`` prints). Indexed files are answered from
    their summary; others are read (a damaged one up to the damage, with a warning)."""
    p = Path(path)
    merged: dict[str, dict[str, int]] = {}
    for sf in _storage(p):
        topics = _summary_topics(sf)
        damage = None
        if topics is None:
            scan = _scan(str(p), [sf], lambda _t, _y: False, count_only=True)
            topics, damage = scan.topics, scan.damage
        for name, types in topics.items():
            for typ, count in types.items():
                by_type = merged.setdefault(name, {})
                by_type[typ] = by_type.get(typ, 0) + count
        if damage is not None:
            warnings.warn(damage.describe(), Ros2BagTruncatedWarning, stacklevel=2)
            break
    return _topic_infos(merged)


def _format_topics(topics: Sequence[TopicInfo]) -> str:
    if not topics:
        return "the bag has no topics"
    return "topics in the bag: " + ", ".join(f"{t.name} [{t.type}] ({t.count})" for t in topics)
