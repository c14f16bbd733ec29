"""One pass over a run log's bytes: :class:`_Scanner` walks the MCAP records of a (possibly cut)
file in memory and fills an :class:`_Index`: metadata, schemas and channels, where each
frame's detections, records, existence message and trajectory snapshots lie (chunk and byte
range), and the decoded timings, pose and landmark updates. Chunk decompression and the
recovery of a cut chunk are :mod:`..mcap_io`'s; the walk is this module's, because the index
holds byte positions inside chunks."""

from __future__ import annotations

import json
import mmap
import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import zstandard
from mcap.opcode import Opcode

from bpda_slam.core.types import GroundTruthLandmark

from ..mcap_io import MAGIC, cut_chunk_payload, decompress_chunk
from ..scenario import DETECTIONS_TOPIC, GT_LANDMARKS_TOPIC, GT_POSES_TOPIC
from ..status import Cut
from .decode import _frame_of, _LandmarkBlock, _parse_landmarks, _parse_poses
from .format import (
    ASSOCIATIONS_TOPIC,
    CONVERGED_TOPIC,
    EXISTENCE_TOPIC,
    LANDMARKS_TOPIC,
    LOOP_CLOSURES_TOPIC,
    POSES_TOPIC,
    TIMINGS_TOPIC,
    TRAJECTORY_CONVERGED_TOPIC,
    TRAJECTORY_TOPIC,
)


@dataclass(frozen=True)
class _Loc:
    """Where a message's data lies: chunk ``chunk`` (-1: top level), bytes ``[start, end)``."""

    chunk: int
    start: int
    end: int


@dataclass
class _ChunkSource:
    """A chunk's compressed records in the file (or, for a cut chunk, its recovered bytes)."""

    offset: int
    length: int
    compression: str
    uncompressed_size: int
    data: bytes | None = None


class _Index:
    """Compact per-frame indexes built in one pass over a run log (see :class:`RunLog`)."""

    def __init__(self) -> None:
        self.metadata: dict[str, dict[str, str]] = {}
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, tuple[str, str, int]] = {}
        self.topic_bytes: dict[str, int] = {}
        self.topic_messages: dict[str, int] = {}
        self.chunks: list[_ChunkSource] = []
        self.detections: dict[int, _Loc] = {}
        self.records: dict[int, _Loc] = {}
        self.existence: dict[int, _Loc] = {}
        self.gt_poses: dict[int, np.ndarray] = {}
        self.gt_landmarks: tuple[GroundTruthLandmark, ...] | None = None
        self.gt_landmark_msg: bytes | None = None
        self.snapshots: dict[int, _Loc] = {}
        self.converged_traj: _Loc | None = None
        self.converged: dict[str, Any] | None = None
        self.timings: dict[int, dict[str, Any]] = {}
        self.rec_counts: dict[int, tuple[int, int, int, int]] = {}
        self.pose_msgs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.lm_msgs: dict[int, _LandmarkBlock] = {}
        self.loop_closures: dict[int, list[dict[str, Any]]] = {}
        self.data_end = False
        self.stopped_at: int | None = None  # the scan stopped here at its frame limit
        self.damage: tuple[int, str, Cut] | None = None
        self.recovered = 0
        self.size = 0


class _Scanner:
    """Walks the MCAP records of a (possibly cut) file once, filling an :class:`_Index`."""

    def __init__(
        self, path: Path, buf: mmap.mmap | bytes, index: _Index, frame_limit: int | None = None
    ) -> None:
        self.path = path
        self.buf = buf
        self.ix = index
        self.frame_limit = frame_limit
        self._topic_of: dict[int, str] = {}

    def run(self) -> None:
        buf, ix = self.buf, self.ix
        size = len(buf)
        ix.size = size
        pos = len(MAGIC)
        while pos < size:
            if pos + 9 > size:
                self._damage(pos, "the file ends inside a record header", Cut.FILE_ENDS)
                return
            op = buf[pos]
            length = int.from_bytes(buf[pos + 1 : pos + 9], "little")
            body_start, end = pos + 9, pos + 9 + length
            if end > size:
                if op == Opcode.CHUNK and not ix.data_end:
                    self._cut_chunk(pos, body_start, size)
                self._damage(pos, "the file ends inside a record (incomplete chunk)", Cut.FILE_ENDS)
                return
            try:
                if op == Opcode.FOOTER:
                    return
                self._record(op, pos, body_start, end)
            except (ValueError, KeyError, IndexError, struct.error, zstandard.ZstdError) as exc:
                self._damage(pos, f"corrupt record ({exc})", Cut.CORRUPT)
                return
            pos = end
            if self.frame_limit is not None and len(ix.timings) >= self.frame_limit:
                if pos < size:
                    ix.stopped_at = pos
                return
        self._damage(
            size, "the file ends before the MCAP footer (writing was interrupted)", Cut.NO_FOOTER
        )

    def _damage(self, offset: int, cause: str, cut: Cut) -> None:
        if not self.ix.data_end:
            self.ix.damage = (offset, cause, cut)

    def _record(self, op: int, pos: int, start: int, end: int) -> None:
        buf, ix = self.buf, self.ix
        if op == Opcode.CHUNK:
            if ix.data_end:
                return
            usize, crc = struct.unpack_from("<QI", buf, start + 16)
            clen = int.from_bytes(buf[start + 28 : start + 32], "little")
            compression = bytes(buf[start + 32 : start + 32 + clen]).decode()
            p = start + 32 + clen
            rlen = int.from_bytes(buf[p : p + 8], "little")
            rstart = p + 8
            if rstart + rlen > end:
                raise ValueError("chunk records overrun the chunk")
            data = decompress_chunk(compression, memoryview(buf)[rstart : rstart + rlen], usize)
            if len(data) != usize:
                raise ValueError(f"chunk decompresses to {len(data)} bytes, expected {usize}")
            if crc and zlib.crc32(data) != crc:
                raise ValueError("chunk CRC mismatch")
            k = len(ix.chunks)
            ix.chunks.append(_ChunkSource(rstart, rlen, compression, usize))
            self._records(data, k, complete=True)
        elif op == Opcode.MESSAGE:
            self._message(buf, start, end, -1)
        elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
            self._definition(op, bytes(buf[start:end]))
        elif op == Opcode.METADATA:
            self._metadata(bytes(buf[start:end]))
        elif op == Opcode.DATA_END:
            ix.data_end = True

    def _cut_chunk(self, pos: int, start: int, size: int) -> None:
        """Recover the complete records at the start of a chunk the file cuts short."""
        data = cut_chunk_payload(bytes(self.buf[start:size]))
        if not data:
            return
        k = len(self.ix.chunks)
        self.ix.chunks.append(_ChunkSource(0, 0, "", len(data), data=data))
        self.ix.recovered = self._records(data, k, complete=False)

    def _records(self, data: bytes, k: int, complete: bool) -> int:
        """Records inside a (decompressed) chunk; returns the number of messages read."""
        p, n, count = 0, len(data), 0
        while p + 9 <= n:
            op = data[p]
            length = int.from_bytes(data[p + 1 : p + 9], "little")
            end = p + 9 + length
            if end > n:
                if complete:
                    raise ValueError("chunk record overruns the chunk")
                break
            if op == Opcode.MESSAGE:
                try:
                    self._message(data, p + 9, end, k)
                except (ValueError, KeyError, IndexError, struct.error):
                    if complete:
                        raise
                    break
                count += 1
            elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
                self._definition(op, data[p + 9 : end])
            p = end
        return count

    def _definition(self, op: int, body: bytes) -> None:
        ix = self.ix
        if op == Opcode.SCHEMA:
            sid = int.from_bytes(body[0:2], "little")
            p = 2
            name, p = _read_str(body, p)
            encoding, p = _read_str(body, p)
            dlen = int.from_bytes(body[p : p + 4], "little")
            ix.schemas.setdefault(sid, (name, encoding, body[p + 4 : p + 4 + dlen]))
        else:
            cid = int.from_bytes(body[0:2], "little")
            schema_id = int.from_bytes(body[2:4], "little")
            topic, p = _read_str(body, 4)
            encoding, p = _read_str(body, p)
            if cid not in ix.channels:
                ix.channels[cid] = (topic, encoding, schema_id)
                self._topic_of[cid] = topic

    def _metadata(self, body: bytes) -> None:
        name, p = _read_str(body, 0)
        total = int.from_bytes(body[p : p + 4], "little")
        p += 4
        stop = p + total
        out: dict[str, str] = {}
        while p < stop:
            key, p = _read_str(body, p)
            value, p = _read_str(body, p)
            out[key] = value
        self.ix.metadata.setdefault(name, out)

    def _message(self, data: bytes | mmap.mmap, start: int, end: int, k: int) -> None:
        cid = int.from_bytes(data[start : start + 2], "little")
        topic = self._topic_of.get(cid)
        if topic is None:
            raise ValueError(f"message on channel id {cid}, which no channel record defines")
        dstart = start + 22  # channel u16, sequence u32, log time u64, publish time u64
        ix = self.ix
        ix.topic_bytes[topic] = ix.topic_bytes.get(topic, 0) + (end - dstart)
        ix.topic_messages[topic] = ix.topic_messages.get(topic, 0) + 1
        seq = int.from_bytes(data[start + 2 : start + 6], "little")
        if topic in _LOCATED:
            loc = _Loc(k, dstart, end) if k >= 0 else None
            payload = None
            if loc is None:  # an unchunked message: keep its bytes
                payload = bytes(data[dstart:end])
                ix.chunks.append(_ChunkSource(0, 0, "", len(payload), data=payload))
                loc = _Loc(len(ix.chunks) - 1, 0, len(payload))
            if topic == DETECTIONS_TOPIC:
                ix.detections[_frame_of(data[dstart:end], topic)] = loc
            elif topic == ASSOCIATIONS_TOPIC:
                ix.records[self._on_records(data[dstart:end])] = loc
            elif topic == TRAJECTORY_TOPIC:
                ix.snapshots[seq] = loc
            elif topic == EXISTENCE_TOPIC:
                ix.existence[seq] = loc
            else:
                ix.converged_traj = loc
            return
        handler = _DECODED.get(topic)
        if handler is not None:
            handler(self, data[dstart:end])

    # -- decoded channels ---------------------------------------------------------------

    def _on_records(self, raw: bytes) -> int:
        """Counts of a frame's records without decoding them: the keys below occur once per
        record and nowhere else (the schema has no free-form strings), so counting them in the
        raw JSON is exact and much cheaper than parsing every number. Returns the frame."""
        frame = _frame_of(raw, ASSOCIATIONS_TOPIC)
        self.ix.rec_counts[frame] = (
            len(_DECISION_RE.findall(raw)),
            len(_AMBIGUOUS_RE.findall(raw)),
            len(_TEMPERED_RE.findall(raw)),
            len(_NEW_RE.findall(raw)),
        )
        return frame

    def _on_poses(self, raw: bytes) -> None:
        frame, frames, poses = _parse_poses(raw)
        self.ix.pose_msgs[frame] = (frames, poses)

    def _on_landmarks(self, raw: bytes) -> None:
        frame, block = _parse_landmarks(raw)
        self.ix.lm_msgs[frame] = block

    def _on_timings(self, raw: bytes) -> None:
        msg = json.loads(raw)
        self.ix.timings[int(msg["frame"])] = msg

    def _on_gt_pose(self, raw: bytes) -> None:
        msg = json.loads(raw)
        p = [*msg["translation"], *msg["rotation"]]
        self.ix.gt_poses[int(msg["frame"])] = np.asarray(p, dtype=float)

    def _on_gt_landmarks(self, raw: bytes) -> None:
        self.ix.gt_landmark_msg = bytes(raw)

    def _on_converged(self, raw: bytes) -> None:
        self.ix.converged = json.loads(raw)

    def _on_loop_closures(self, raw: bytes) -> None:
        msg = json.loads(raw)
        self.ix.loop_closures[int(msg["frame"])] = list(msg["records"])


_DECISION_RE: Final = re.compile(rb'"decision"\s*:')
_AMBIGUOUS_RE: Final = re.compile(rb'"ambiguous"\s*:\s*true')
_TEMPERED_RE: Final = re.compile(rb'"tempered"\s*:\s*true')
_NEW_RE: Final = re.compile(rb'"decision"\s*:\s*"new"')

_LOCATED: Final = frozenset(
    {
        DETECTIONS_TOPIC,
        ASSOCIATIONS_TOPIC,
        TRAJECTORY_TOPIC,
        TRAJECTORY_CONVERGED_TOPIC,
        EXISTENCE_TOPIC,
    }
)
_DECODED: Final = {
    POSES_TOPIC: _Scanner._on_poses,
    LANDMARKS_TOPIC: _Scanner._on_landmarks,
    TIMINGS_TOPIC: _Scanner._on_timings,
    GT_POSES_TOPIC: _Scanner._on_gt_pose,
    GT_LANDMARKS_TOPIC: _Scanner._on_gt_landmarks,
    CONVERGED_TOPIC: _Scanner._on_converged,
    LOOP_CLOSURES_TOPIC: _Scanner._on_loop_closures,
}


def _read_str(body: bytes, p: int) -> tuple[str, int]:
    n = int.from_bytes(body[p : p + 4], "little")
    if p + 4 + n > len(body):
        raise ValueError("string overruns its record")
    return bytes(body[p + 4 : p + 4 + n]).decode(), p + 4 + n
