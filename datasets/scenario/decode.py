"""The checks and conversions of each scenario channel's messages (DESIGN.md §6 validation
rules), as the part of :class:`.reader.ScenarioReader` that turns a message into values."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from jsonschema import Draft202012Validator
from jsonschema.exceptions import ValidationError, best_match

from bpda_slam.core.types import Detection, GroundTruthLandmark, Odometry, SensorModel

from .format import (
    CHANNEL_SCHEMAS,
    DETECTIONS_TOPIC,
    FORMAT_VERSION,
    GT_LANDMARKS_TOPIC,
    GT_POSES_TOPIC,
    METADATA_NAME,
    METADATA_SCHEMA,
    ODOMETRY_TOPIC,
    PROB_SUM_TOLERANCE,
    ScenarioError,
    ScenarioHeader,
    SkippedDetection,
    load_schema,
)
from .numeric import _is_spd_flat, _T_from_quat, _trusted
from .validate import _describe, _field_of, _is_number, _validator


class _MessageDecoder:
    """Decodes and checks one message at a time into the reader's state (the attributes
    below, set up by :class:`.reader.ScenarioReader`); fatal problems go through
    ``_fail``, malformed single detections are recorded in ``skipped``."""

    # The reader's state and methods this part uses (ScenarioReader sets up and defines them).
    _label: str
    _header: ScenarioHeader | None
    _backlog: list[tuple[str, bytes, int]]
    skipped: list[SkippedDetection]
    source_indices: dict[int, tuple[int, ...]]
    _ground_truth_landmarks: tuple[GroundTruthLandmark, ...] | None
    _odometry: dict[int, tuple[float, Odometry]]
    _odometry_next: int
    _detections: dict[int, tuple[tuple[Detection, ...], int]]
    _detections_last: int
    _gt_poses: dict[int, np.ndarray]
    _gt_poses_last: int
    _next_emit: int
    _fail: Callable[..., ScenarioError]
    _emit: Callable[..., None]

    def _dispatch(self, topic: str, data: bytes, k: int) -> None:
        try:
            msg = json.loads(data)
        except ValueError as exc:
            raise self._fail(
                f"message is not valid JSON ({exc})", channel=topic, message=k
            ) from None
        if topic == ODOMETRY_TOPIC:
            self._on_odometry(msg, k)
        elif topic == DETECTIONS_TOPIC:
            self._on_detections(msg, k)
        elif topic == GT_POSES_TOPIC:
            self._on_gt_pose(msg, k)
        else:
            self._on_gt_landmarks(msg)
        self._emit(final=False)

    def _on_metadata(self, meta: dict[str, str]) -> None:
        where = {"channel": f"metadata {METADATA_NAME}"}
        if self._header is not None:
            raise self._fail(
                f"the file has more than one metadata record {METADATA_NAME!r}", **where
            )
        version = meta.get("format_version")
        if version is not None and version != FORMAT_VERSION:
            raise self._fail(
                f"unsupported format_version {version!r} (this reader reads {FORMAT_VERSION!r})",
                field="format_version",
                **where,
            )
        self._check_schema(METADATA_SCHEMA, meta, where)
        props = load_schema(METADATA_SCHEMA)["properties"]
        decoded: dict[str, Any] = {}
        for key in ("classes", "sensor"):
            if key not in meta:
                continue
            try:
                value = json.loads(meta[key])
            except ValueError as exc:
                raise self._fail(f"not valid JSON ({exc})", field=key, **where) from None
            errors = list(Draft202012Validator(props[key]["contentSchema"]).iter_errors(value))
            if errors:
                path, text = _describe(best_match(errors))
                raise self._fail(text, field=_field_of([key, *path]), **where)
            decoded[key] = value
        sensor = None
        if "sensor" in decoded:
            for k, v in decoded["sensor"].items():
                if _is_number(v) and not math.isfinite(v):
                    raise self._fail("not finite", field=f"sensor.{k}", **where)
            s = decoded["sensor"]
            sensor = SensorModel(
                max_range=float(s["max_range"]),
                horizontal_fov_deg=float(s.get("horizontal_fov_deg", 360.0)),
                vertical_fov_deg=float(s.get("vertical_fov_deg", 180.0)),
            )
        self._header = ScenarioHeader(
            path=self._label,
            format_version=meta["format_version"],
            class_names=tuple(decoded["classes"]),
            description=meta.get("description", ""),
            sensor=sensor,
        )
        backlog, self._backlog = self._backlog, []
        for topic, data, k in backlog:
            self._dispatch(topic, data, k)

    def _check_schema(self, schema_name: str, msg: object, where: dict[str, Any]) -> None:
        errors = _validator(schema_name).errors(msg)
        if errors:
            path, text = _describe(best_match(errors))
            raise self._fail(text, field=_field_of(path), **where)

    @staticmethod
    def _frame_of(msg: object) -> int | None:
        if isinstance(msg, dict) and type(msg.get("frame")) is int:
            return int(msg["frame"])
        return None

    def _check_order(self, topic: str, frame: int, last: int) -> None:
        if frame <= last:
            what = "duplicated" if frame == last else "out of order"
            raise self._fail(
                f"frame {what}: frames must increase on each channel (previous frame {last})",
                channel=topic,
                frame=frame,
            )

    def _pose(self, msg: dict[str, Any], topic: str, frame: int, prefix: str) -> np.ndarray:
        t = msg["translation"]
        q = msg["rotation"]
        for name, value in (("translation", t), ("rotation", q)):
            if not all(math.isfinite(v) for v in value):
                raise self._fail(
                    "contains NaN or infinite values",
                    channel=topic,
                    frame=frame,
                    field=prefix + name,
                )
        try:
            return _T_from_quat(t, q)
        except ValueError as exc:
            raise self._fail(
                str(exc).removeprefix("rotation: "),
                channel=topic,
                frame=frame,
                field=prefix + "rotation",
            ) from None

    def _on_odometry(self, msg: Any, k: int) -> None:
        topic = ODOMETRY_TOPIC
        where = {"channel": topic, "frame": self._frame_of(msg), "message": k}
        self._check_schema(CHANNEL_SCHEMAS[topic], msg, where)
        frame = int(msg["frame"])
        expected = self._odometry_next
        if frame != expected:
            if frame < expected:
                self._check_order(topic, frame, expected - 1)
            if expected == 0:
                problem = "the first odometry frame must be 0"
            else:
                problem = (
                    f"odometry frames must be consecutive: frame {frame} follows frame "
                    f"{expected - 1} (frame {expected} is missing)"
                )
            raise self._fail(problem, channel=topic, frame=frame)
        stamp = msg["stamp"]
        if not math.isfinite(stamp):
            raise self._fail("not finite", channel=topic, frame=frame, field="stamp")
        T = self._pose(msg["delta"], topic, frame, "delta.")
        cov_list = msg["covariance"]
        if not all(map(math.isfinite, cov_list)):
            raise self._fail(
                "contains NaN or infinite values", channel=topic, frame=frame, field="covariance"
            )
        if not _is_spd_flat(cov_list, 6):
            raise self._fail(
                "not symmetric positive definite (6x6 row-major, tangent order "
                "rx, ry, rz, tx, ty, tz)",
                channel=topic,
                frame=frame,
                field="covariance",
            )
        cov = np.array(cov_list, dtype=float).reshape(6, 6)
        self._odometry[frame] = (float(stamp), _trusted(Odometry, T_prev_curr=T, covariance=cov))
        self._odometry_next = frame + 1

    def _on_detections(self, msg: Any, k: int) -> None:
        topic = DETECTIONS_TOPIC
        frame_or_none = self._frame_of(msg)
        where = {"channel": topic, "frame": frame_or_none, "message": k}
        errors = _validator(CHANNEL_SCHEMAS[topic]).errors(msg)
        bad: dict[int, tuple[str, str]] = {}
        envelope: list[ValidationError] = []
        for err in errors:
            p = list(err.absolute_path)
            if len(p) >= 2 and p[0] == "detections" and isinstance(p[1], int):
                path, text = _describe(err)
                bad.setdefault(p[1], (_field_of(path[2:]) or "detection", text))
            else:
                envelope.append(err)
        if envelope:
            path, text = _describe(best_match(envelope))
            raise self._fail(text, field=_field_of(path), **where)
        frame = int(msg["frame"])
        self._check_order(topic, frame, self._detections_last)
        if not math.isfinite(msg["stamp"]):
            raise self._fail("not finite", channel=topic, frame=frame, field="stamp")
        items: list[Any] = msg["detections"]
        assert self._header is not None  # messages are dispatched once the header is known
        K = len(self._header.class_names)
        sources: list[int] = []
        for i, d in enumerate(items):
            problem = bad.get(i) or self._detection_problem(d, K)
            if problem is not None:
                bad[i] = problem
                self.skipped.append(SkippedDetection(frame, i, *problem))
            else:
                sources.append(i)
        kept = self._build_detections([items[i] for i in sources], K, sources if bad else None)
        if bad:
            self.source_indices[frame] = tuple(sources)
        self._detections[frame] = (tuple(kept), len(bad))
        self._detections_last = frame

    @staticmethod
    def _build_detections(
        items: list[dict[str, Any]], K: int, sources: list[int] | None = None
    ) -> list[Detection]:
        """``Detection`` objects of checked detections, normalised as ``Detection`` does
        (symmetrised covariance, probabilities divided by their sum), a few numpy calls per
        message rather than per detection."""
        if not items:
            return []
        m = len(items)
        P = np.array([d["position"] for d in items], dtype=float)
        C = np.array([d["covariance"] for d in items], dtype=float).reshape(m, 3, 3)
        C = 0.5 * (C + C.transpose(0, 2, 1))
        S = np.array([d["class_probs"] for d in items], dtype=float).reshape(m, K)
        S /= S.sum(axis=1, keepdims=True)
        out = []
        for j, d in enumerate(items):
            score = d.get("score")
            gt = d.get("gt_landmark")
            out.append(
                _trusted(
                    Detection,
                    position=P[j],
                    covariance=C[j],
                    class_probs=S[j],
                    score=None if score is None else float(score),
                    gt_landmark=None if gt is None else int(gt),
                    has_gt="gt_landmark" in d,
                    source_index=None if sources is None else sources[j],
                )
            )
        return out

    @staticmethod
    def _detection_problem(d: dict[str, Any], K: int) -> tuple[str, str] | None:
        """The first numeric rule a schema-valid detection breaks, as ``(field, reason)``, or
        ``None``. Pure Python on the decoded lists: cheaper than numpy at a few numbers each."""
        isfinite = math.isfinite
        nan = "contains NaN or infinite values"
        if not all(map(isfinite, d["position"])):
            return "position", nan
        cov = d["covariance"]
        if not all(map(isfinite, cov)):
            return "covariance", nan
        if not _is_spd_flat(cov, 3):
            return "covariance", "not symmetric positive definite"
        probs = d["class_probs"]
        if len(probs) != K:
            return "class_probs", f"has {len(probs)} entries, expected {K} (one per class)"
        if not all(map(isfinite, probs)):
            return "class_probs", nan
        if min(probs) < 0:
            return "class_probs", "has a negative entry"
        total = math.fsum(probs)
        if abs(total - 1.0) > PROB_SUM_TOLERANCE:
            return "class_probs", f"sums to {total:.6g}, not 1 (tolerance {PROB_SUM_TOLERANCE:g})"
        score = d.get("score")
        if score is not None and not isfinite(score):
            return "score", nan
        return None

    def _on_gt_pose(self, msg: Any, k: int) -> None:
        topic = GT_POSES_TOPIC
        where = {"channel": topic, "frame": self._frame_of(msg), "message": k}
        self._check_schema(CHANNEL_SCHEMAS[topic], msg, where)
        frame = int(msg["frame"])
        self._check_order(topic, frame, self._gt_poses_last)
        if frame < self._next_emit:
            raise self._fail(
                "ground-truth pose arrives after its frame was complete (the file's summary "
                f"does not list {GT_POSES_TOPIC}); register the channel before that frame",
                channel=topic,
                frame=frame,
            )
        if not math.isfinite(msg["stamp"]):
            raise self._fail("not finite", channel=topic, frame=frame, field="stamp")
        self._gt_poses[frame] = self._pose(msg, topic, frame, "")
        self._gt_poses_last = frame

    def _on_gt_landmarks(self, msg: Any) -> None:
        topic = GT_LANDMARKS_TOPIC
        if self._ground_truth_landmarks is not None:
            raise self._fail(
                "more than one message (the landmarks are written once)", channel=topic
            )
        self._check_schema(CHANNEL_SCHEMAS[topic], msg, {"channel": topic})
        assert self._header is not None
        index = {name: i for i, name in enumerate(self._header.class_names)}
        out: list[GroundTruthLandmark] = []
        seen: set[int] = set()
        for i, lm in enumerate(msg["landmarks"]):
            if lm["class"] not in index:
                raise self._fail(
                    f"unknown class {lm['class']!r} (classes: {list(index)})",
                    channel=topic,
                    field=f"landmarks[{i}].class",
                )
            if not all(math.isfinite(v) for v in lm["position"]):
                raise self._fail(
                    "contains NaN or infinite values",
                    channel=topic,
                    field=f"landmarks[{i}].position",
                )
            lid = int(lm["id"])
            if lid in seen:
                raise self._fail(
                    f"duplicate landmark id {lid}", channel=topic, field=f"landmarks[{i}].id"
                )
            seen.add(lid)
            position = np.array(lm["position"], dtype=float)
            out.append(GroundTruthLandmark(lid, position, index[lm["class"]]))
        self._ground_truth_landmarks = tuple(out)
