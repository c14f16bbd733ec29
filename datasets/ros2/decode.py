"""Decoding one topic's messages with located errors, and the small conversions of decoded
ROS messages (vectors, quaternions, rigid transforms)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import zstandard
from scipy.spatial.transform import Rotation

from .common import QUATERNION_NORM_TOLERANCE, Ros2BagError, StampSource
from .scan import _Raw


def _norm_frame(frame_id: str) -> str:
    return frame_id.lstrip("/")


class _Topic:
    """Decodes the messages of one topic and builds located errors."""

    def __init__(self, label: str, topic: str, raws: list[_Raw], stamps: StampSource) -> None:
        self.label = label
        self.topic = topic
        self.raws = raws
        self.stamps = stamps
        self.from_log_time = 0

    def error(
        self, problem: str, k: int | None = None, stamp: int | None = None, fld: str | None = None
    ) -> Ros2BagError:
        path = self.raws[k].channel.file if k is not None else self.label
        return Ros2BagError(path, problem, topic=self.topic, message=k, stamp_ns=stamp, field=fld)

    def decode(self, k: int) -> Any:
        raw = self.raws[k]
        ch = raw.channel
        if ch.decoder is None:
            if ch.encoding != "cdr":
                raise self.error(f"message encoding {ch.encoding!r} is not cdr", k)
            if ch.schema is None or ch.schema.encoding != "ros2msg":
                enc = None if ch.schema is None else ch.schema.encoding
                raise self.error(
                    f"schema encoding {enc!r} is not supported (only ros2msg message "
                    "definitions can be decoded without ROS)",
                    k,
                )
            try:
                ch.decoder = ch.factory.decoder_for("cdr", ch.schema)
            except Exception as exc:
                raise self.error(
                    f"cannot parse the message definition of {ch.type}: {exc}", k
                ) from exc
            if ch.decoder is None:
                raise self.error(f"no decoder for {ch.type}", k)
        data = raw.data
        try:
            if ch.message_compressed:
                data = zstandard.ZstdDecompressor().decompressobj().decompress(data)
            return ch.decoder(data)
        except Exception as exc:
            raise self.error(f"cannot decode the {ch.type} message: {exc}", k) from exc

    def stamp(self, k: int, header: Any) -> int:
        log_time = self.raws[k].log_time
        if self.stamps is StampSource.LOG_TIME:
            return log_time
        ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
        if ns == 0:
            self.from_log_time += 1
            return log_time
        return ns


def _finite(values: Sequence[float]) -> bool:
    return all(math.isfinite(v) for v in values)


def _xyz(v: Any) -> list[float]:
    return [float(v.x), float(v.y), float(v.z)]


def _xyzw(q: Any) -> list[float]:
    return [float(q.x), float(q.y), float(q.z), float(q.w)]


def _T(translation: Sequence[float], quat_xyzw: Sequence[float]) -> np.ndarray:
    T = np.eye(4)
    q = np.asarray(quat_xyzw, dtype=float)
    T[:3, :3] = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
    T[:3, 3] = translation
    return T


def _quat_problem(q: Sequence[float]) -> str | None:
    n = math.sqrt(sum(v * v for v in q))
    if abs(n - 1.0) > QUATERNION_NORM_TOLERANCE:
        return f"quaternion norm {n:.6g} is not 1"
    return None


def _check_rigid(T: object, what: str, label: str) -> np.ndarray:
    M = np.asarray(T, dtype=float)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise Ros2BagError(label, f"{what}: expected a finite 4x4 matrix, got shape {M.shape}")
    R = M[:3, :3]
    if (
        not np.allclose(R @ R.T, np.eye(3), atol=1e-6)
        or abs(np.linalg.det(R) - 1.0) > 1e-6
        or not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0])
    ):
        raise Ros2BagError(label, f"{what}: not a rigid transform")
    return M
