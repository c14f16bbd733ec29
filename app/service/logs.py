"""The service's logs directory (``docs/service.md``): safe log names, the listing,
atomic never-overwriting uploads, and a run log's frames and association records as JSON.

Every file the service shows lives directly in one directory. A **log name** is the file's
name, e.g. ``office.mcap``: letters, digits, ``.``, ``_`` and ``-``, not starting with ``.``,
ending in ``.mcap``, at most 128 characters. Anything else (``..``, ``/``, ``\\``, absolute
paths, hidden files) is refused before the file system is touched; a symbolic link in the
directory is followed only when its target lies inside the directory too.

The directory holds run logs and scenario files (a run log is itself a scenario, DESIGN.md
§6); files being written are hidden (``.upload-*.part``, ``.run-*.part``) and appear under
their name only once complete, through ``os.link`` (which fails instead of replacing an
existing name).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import re
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any, Final

import numpy as np

from bpda_slam.datasets.runlog import jsonable, record_fields

LOG_NAME_RE: Final = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,122}\.mcap$")
NAME_RULE: Final = (
    "a log name is a file name ending in .mcap, of letters, digits, '.', '_' and '-', "
    "not starting with '.', at most 128 characters"
)
PART_PREFIXES: Final = (".upload-", ".run-")
OPEN_LOGS: Final = 8
"""Run logs kept open for frame requests (least recently used are closed)."""
FRAME_CACHE_BYTES: Final = 64 * 1024 * 1024
"""Encoded frame states kept (a log never changes once it has its name, so a frame's JSON
can be served again as it is, and encoding one costs far more CPU than sending it)."""
WRITER_QUIET_S: Final = 10.0
"""A file that is not a finished run log (no summary, or not readable) and was modified less
than this long ago may still have a writer appending to it (``bpda-slam run --log`` into
the directory, a copy in progress): what is read of it is answered but not cached."""
RACY_S: Final = 2.0
"""Nothing read from a file whose modification time is less than this long ago is cached,
finished or not: a change within the file system's timestamp granularity can leave its
identity as it was (git's "racily clean" entries)."""

FileKey = tuple[int, int, int, int, int]
"""A file's identity: device, inode, size, modification and change time (ns)."""


class LogStoreError(Exception):
    """A request about a log that cannot be served; ``status`` is the HTTP status to answer."""

    status: int = 400

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        if status is not None:
            self.status = status


class InvalidLogName(LogStoreError):
    status = 422


class LogNotFound(LogStoreError):
    status = 404


class LogOutside(LogStoreError):
    status = 403


class LogConflict(LogStoreError):
    status = 409


class WrongKind(LogStoreError):
    status = 409


class InvalidUpload(LogStoreError):
    status = 422


class UploadTooLarge(LogStoreError):
    status = 413


def validate_name(name: str) -> str:
    """``name`` when it is a valid log name (see the module docstring), else raise."""
    if not isinstance(name, str) or not LOG_NAME_RE.fullmatch(name) or ".." in name:
        raise InvalidLogName(f"invalid log name {name!r}: {NAME_RULE}")
    return name


def dumps(value: Any) -> bytes:
    """Compact JSON bytes; non-finite numbers become ``null``."""
    try:
        return json.dumps(value, separators=(",", ":"), allow_nan=False).encode()
    except (ValueError, TypeError):
        return json.dumps(jsonable(value), separators=(",", ":"), allow_nan=False).encode()


def _iso(ts: float) -> str:
    return _dt.datetime.fromtimestamp(ts, _dt.UTC).isoformat(timespec="seconds")


# ----------------------------------------------------------------------------- JSON of a frame


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """``(M, 4)`` quaternions ``[qx, qy, qz, qw]`` (qw >= 0) of rotations ``(M, 3, 3)``."""
    from scipy.spatial.transform import Rotation

    if len(R) == 0:
        return np.zeros((0, 4))
    q = Rotation.from_matrix(R).as_quat()
    q[q[:, 3] < 0] *= -1.0
    return q


def record_dict(r: Any) -> dict[str, Any]:
    """One :class:`~bpda_slam.core.types.AssociationRecord` (DESIGN.md §2.8) as JSON: the run
    log's ``/bpda/associations`` object (:func:`~bpda_slam.datasets.runlog.record_fields`,
    unrounded) plus ``frame``."""
    return {"frame": int(r.frame), **record_fields(r)}


def frame_dict(state: Any, num_frames: int, trajectory: bool = True) -> dict[str, Any]:
    """A :class:`~bpda_slam.datasets.runlog.FrameState` as JSON (``docs/service.md``)."""
    lms = state.landmarks
    statuses = ("tentative", "confirmed", "discarded")
    counts = np.asarray(lms.class_counts, dtype=float)
    probs = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1e-300) if len(counts) else []
    landmarks = [
        {
            "id": int(i),
            "position": m,
            "covariance": c,
            "class_probs": p,
            "count": n,
            "status": statuses[int(s)],
            "created_frame": int(cf),
            "last_seen_frame": int(ls),
        }
        for i, m, c, p, n, s, cf, ls in zip(
            lms.ids.tolist(),
            np.asarray(lms.means).tolist(),
            np.asarray(lms.covariances).reshape(len(lms.ids), 9).tolist(),
            np.asarray(probs).tolist(),
            np.asarray(lms.counts, dtype=float).tolist(),
            lms.status_codes.tolist(),
            lms.created_frames.tolist(),
            lms.last_seen_frames.tolist(),
            strict=True,
        )
    ]
    detections = [
        {
            "index": k if d.source_index is None else int(d.source_index),
            "position": d.position.tolist(),
            "covariance": d.covariance.reshape(-1).tolist(),
            "class_probs": d.class_probs.tolist(),
            "score": d.score,
            "gt_landmark": d.gt_landmark,
        }
        for k, d in enumerate(state.detections)
    ]
    out: dict[str, Any] = {
        "frame": int(state.frame),
        "num_frames": int(num_frames),
        "stamp": float(state.stamp),
        "T_world_body": np.asarray(state.T_world_body).tolist(),
        "T_world_body_gt": (
            None if state.T_world_body_gt is None else np.asarray(state.T_world_body_gt).tolist()
        ),
        "landmarks": landmarks,
        "landmarks_removed": [int(j) for j in state.landmarks_removed],
        "detections": detections,
        "associations": [record_dict(r) for r in state.associations],
        "timings": {"frontend_ms": state.frontend_ms, "backend_ms": state.backend_ms},
    }
    if trajectory:
        poses = np.asarray(state.trajectory_poses)
        out["trajectory"] = [
            {"frame": int(f), "translation": t, "rotation": q}
            for f, t, q in zip(
                np.asarray(state.trajectory_frames).tolist(),
                poses[:, :3, 3].tolist(),
                _quat_xyzw(poses[:, :3, :3]).tolist(),
                strict=True,
            )
        ]
    return out


# ----------------------------------------------------------------------------- the store


@dataclass
class _OpenLog:
    log: Any
    key: FileKey
    lock: threading.Lock
    closed: bool = False

    def close(self) -> None:
        with self.lock:
            self.closed = True
            self.log.close()


@dataclass
class _Flight:
    """A summary being read: requests for the same file identity wait for it and share it."""

    key: FileKey
    done: threading.Event = field(default_factory=threading.Event)
    info: dict[str, Any] | None = None


class LogStore:
    """The logs directory ``root``: listing with cached summaries, safe paths, uploads, and
    random access into run logs (a few kept open, each behind its own lock).

    Every cache (summaries, open logs, encoded frames) is keyed by the file's identity
    (:data:`FileKey`) taken before the read, and filled only when the identity taken after
    the read is the same: a result computed from a file that changed while it was read, or
    from a file that may still be being written (:data:`RACY_S`, :data:`WRITER_QUIET_S`), is
    answered but never served again. Concurrent first requests for one file's summary share
    a single read of it, and concurrent first requests for its frames a single opening."""

    def __init__(self, root: str | os.PathLike[str], max_upload_bytes: int) -> None:
        self.root = Path(root).expanduser().resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self.max_upload_bytes = int(max_upload_bytes)
        self._lock = threading.Lock()
        self._infos: dict[str, tuple[FileKey, dict[str, Any]]] = {}
        self._reading: dict[str, threading.Lock] = {}
        self._flights: dict[str, _Flight] = {}
        self._open: OrderedDict[str, _OpenLog] = OrderedDict()
        self._frames: OrderedDict[tuple[Any, ...], bytes] = OrderedDict()
        self._frames_bytes = 0
        self.frame_cache_hits = 0
        self.frame_cache_misses = 0

    # -- names and paths -------------------------------------------------------------------

    def remove_stale_parts(self) -> list[str]:
        """Delete half-written files left by an earlier server (``.upload-*``, ``.run-*``)."""
        removed = []
        for p in self.root.iterdir():
            if p.name.startswith(PART_PREFIXES) and p.name.endswith(".part"):
                with contextlib.suppress(OSError):
                    p.unlink()
                    removed.append(p.name)
        return removed

    def path(self, name: str) -> Path:
        """The file of log ``name``: a valid name, present, a regular file inside the
        directory (a symbolic link only when its target is inside too)."""
        validate_name(name)
        p = self.root / name
        if not p.exists() and not p.is_symlink():
            raise LogNotFound(f"no log named {name!r}")
        if p.is_symlink():
            target = p.resolve()
            if target.parent != self.root:
                raise LogOutside(f"log {name!r} is a symbolic link out of the logs directory")
            p = target
        if not p.is_file():
            raise LogNotFound(f"no log named {name!r} (not a regular file)")
        return p

    def exists(self, name: str) -> bool:
        try:
            self.path(name)
        except LogStoreError:
            return False
        return True

    def names(self) -> list[str]:
        """Every valid, visible log name in the directory, sorted."""
        out = []
        for p in self.root.iterdir():
            if LOG_NAME_RE.fullmatch(p.name) and ".." not in p.name and self.exists(p.name):
                out.append(p.name)
        return sorted(out)

    # -- summaries --------------------------------------------------------------------------

    @staticmethod
    def _key(p: Path) -> FileKey:
        st = p.stat()
        return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)

    def _reading_lock(self, name: str) -> threading.Lock:
        """The lock that makes concurrent first reads of ``name`` wait for one read."""
        with self._lock:
            return self._reading.setdefault(name, threading.Lock())

    def _cached_info(self, name: str, key: FileKey) -> dict[str, Any] | None:
        with self._lock:
            hit = self._infos.get(name)
        return hit[1] if hit is not None and hit[0] == key else None

    def info(self, name: str) -> dict[str, Any]:
        """What the listing shows of one log (cached while the file stays the same, see the
        class docstring): ``name``, ``kind`` (``runlog``, ``scenario`` or ``invalid``),
        ``strategy``, ``dataset``, ``frames``, ``complete``, ``metrics``, ``size``,
        ``created``, ``error``; the full summary (configuration included) is under
        ``_detail``."""
        p = self.path(name)
        key = self._key(p)
        info = self._cached_info(name, key)
        if info is not None:
            return info
        with self._lock:
            flight = self._flights.get(name)
            leader = flight is None or flight.key != key
            if leader:
                flight = self._flights[name] = _Flight(key)
        assert flight is not None
        if not leader:  # a read of the same file (same identity) is under way: share it
            flight.done.wait()
            if flight.info is not None:
                return flight.info
            return self._describe(name, p, key)  # the shared read failed: read it here
        try:
            info = self._describe(name, p, key)
            if self._key(p) == key and not _may_be_written(info, key):
                with self._lock:
                    self._infos[name] = (key, info)
            flight.info = info
        finally:
            flight.done.set()
            with self._lock:
                if self._flights.get(name) is flight:
                    del self._flights[name]
        return info

    def _describe(self, name: str, p: Path, key: FileKey) -> dict[str, Any]:
        from bpda_slam.datasets.runlog import RunLogError, summarize_log
        from bpda_slam.datasets.scenario import ScenarioError, read_scenario

        base: dict[str, Any] = {
            "name": name,
            "kind": "invalid",
            "strategy": None,
            "dataset": None,
            "frames": None,
            "complete": None,
            "status": None,
            "metrics": None,
            "size": key[2],
            "created": _iso(key[3] / 1e9),
            "error": None,
        }
        try:
            s = summarize_log(p)
        except RunLogError as log_exc:
            try:
                ds = read_scenario(p)
            except (ScenarioError, OSError, ValueError) as exc:
                base["error"] = _strip_path(f"not a run log ({log_exc}) nor a scenario ({exc})", p)
                return base
            detail = {
                "classes": list(ds.class_names),
                "detections": sum(len(f.detections) for f in ds),
                "ground_truth": ds.ground_truth_landmarks is not None,
                "skipped_detections": ds.skipped_detections,
                "truncated": _strip_path(ds.extra.get("truncated"), p),
                "description": ds.description,
            }
            status = ds.extra["status"]
            base.update(
                kind="scenario",
                frames=len(ds),
                complete=status.is_complete,
                status=status.as_dict(),
                _detail=detail,
            )
            return base
        except (OSError, ValueError) as exc:
            base["error"] = _strip_path(str(exc), p)
            return base
        detail = {k: v for k, v in s.items() if k != "path"}
        detail["truncated"] = _strip_path(detail.get("truncated"), p)
        base.update(
            kind="runlog",
            strategy=s["strategy"] or None,
            dataset=s["dataset"] or None,
            frames=s["frames"],
            complete=s["status"]["state"] == "complete",
            status=s["status"],
            metrics=jsonable(s["metrics"]),
            created=s["created"] or base["created"],
            _detail=jsonable(detail),
        )
        return base

    def listing(self) -> list[dict[str, Any]]:
        """:meth:`info` of every log, newest first (summaries of files that are gone are
        dropped from the cache)."""
        out = []
        names = self.names()
        with self._lock:
            for gone in set(self._infos) - set(names):
                del self._infos[gone]
        for name in names:
            with contextlib.suppress(LogStoreError, OSError):
                info = self.info(name)
                out.append({k: v for k, v in info.items() if not k.startswith("_")})
        out.sort(key=lambda i: (i["created"] or "", i["name"]), reverse=True)
        return out

    def detail(self, name: str) -> dict[str, Any]:
        """:meth:`info` plus the whole summary (configuration, counts, bytes per channel)."""
        info = self.info(name)
        out = {k: v for k, v in info.items() if not k.startswith("_")}
        out["summary"] = info.get("_detail")
        out["config"] = (info.get("_detail") or {}).get("config")
        return out

    def require_runlog(self, name: str, info: dict[str, Any] | None = None) -> Path:
        """The path of run log ``name`` (:class:`WrongKind` for a scenario or an unreadable
        file); ``info`` is its :meth:`info` when the caller has it already."""
        info = self.info(name) if info is None else info
        if info["kind"] != "runlog":
            what = "a scenario" if info["kind"] == "scenario" else "not readable"
            raise WrongKind(f"log {name!r} is {what}, not a run log" + _colon(info["error"]))
        return self.path(name)

    # -- random access ----------------------------------------------------------------------

    @contextlib.contextmanager
    def _opened(self, name: str) -> Iterator[tuple[Any, FileKey]]:
        """The open run log ``name`` and the file identity it was opened at (kept open for
        the next request only when the file did not change while it was opened)."""
        from bpda_slam.datasets.runlog import open_log

        info = self.info(name)
        p = self.require_runlog(name, info)
        key = self._key(p)
        with self._lock:
            entry = self._open.get(name)
            if entry is not None and entry.key == key:
                self._open.move_to_end(name)
            else:
                entry = None
        keep = True
        if entry is None:
            with self._reading_lock(name):  # one opening at a time; the others reuse it
                with self._lock:
                    entry = self._open.get(name)
                    if entry is not None and entry.key != key:
                        entry = None
                if entry is None:
                    entry = _OpenLog(open_log(p), key, threading.Lock())
                    keep = self._key(p) == key and not _may_be_written(info, key)
                    if keep:
                        with self._lock:
                            old = self._open.pop(name, None)
                            self._open[name] = entry
                            evicted = [old] if old is not None else []
                            while len(self._open) > OPEN_LOGS:
                                evicted.append(self._open.popitem(last=False)[1])
                        for e in evicted:
                            e.close()
        try:
            with entry.lock:
                if entry.closed:  # evicted by another request in the meantime
                    entry.log, entry.closed = open_log(p), False
                yield entry.log, entry.key
        finally:
            if not keep:  # changed while it was opened, or still being written
                entry.close()

    def frame_json(self, name: str, frame: int, trajectory: bool = True) -> bytes:
        """JSON of what the estimator held at ``frame`` (:func:`frame_dict`), from a cache
        of recently served frames (keyed by the file's identity before and after the read,
        so a replaced or growing file is never served from it)."""
        info = self.info(name)
        p = self.require_runlog(name, info)
        key = (name, self._key(p), int(frame), bool(trajectory))
        with self._lock:
            body = self._frames.get(key)
            if body is not None:
                self._frames.move_to_end(key)
                self.frame_cache_hits += 1
                return body
            self.frame_cache_misses += 1
        with self._opened(name) as (log, opened_at):
            n = log.num_frames
            if not 0 <= frame < n:
                raise LogNotFound(
                    f"frame {frame} is not in log {name!r} (frames 0..{n - 1})"
                    if n
                    else f"log {name!r} has no complete frame"
                )
            state = log.state_at(frame)
        out = frame_dict(state, n, trajectory)
        out["log"] = name
        body = dumps(out)
        if opened_at == key[1] == self._key(p) and not _may_be_written(info, key[1]):
            with self._lock:
                if key not in self._frames:
                    self._frames[key] = body
                    self._frames_bytes += len(body)
                while self._frames_bytes > FRAME_CACHE_BYTES and self._frames:
                    self._frames_bytes -= len(self._frames.popitem(last=False)[1])
        return body

    def cached_summaries(self) -> list[str]:
        """The names whose summaries (:meth:`info`) are cached, sorted."""
        with self._lock:
            return sorted(self._infos)

    def cache_stats(self) -> dict[str, int]:
        with self._lock:
            return {
                "frames": len(self._frames),
                "bytes": self._frames_bytes,
                "hits": self.frame_cache_hits,
                "misses": self.frame_cache_misses,
            }

    def associations(self, name: str, ambiguous: bool, limit: int, offset: int) -> dict[str, Any]:
        """A page of the log's association records in frame order (only the ambiguous ones
        with ``ambiguous``), and how many there are in all."""
        with self._opened(name) as (log, _):
            counts = log.counts
            total = counts["ambiguous"] if ambiguous else counts["detections"]
            items = [
                record_dict(r)
                for r in islice(log.all_associations(ambiguous), offset, offset + limit)
            ]
        return jsonable(
            {
                "log": name,
                "ambiguous": ambiguous,
                "total": int(total),
                "offset": offset,
                "limit": limit,
                "items": items,
            }
        )

    def close(self) -> None:
        with self._lock:
            entries = list(self._open.values())
            self._open.clear()
        for e in entries:
            e.close()

    # -- writing ------------------------------------------------------------------------------

    def new_part(self, prefix: str) -> tuple[int, Path]:
        """A new hidden file in the directory, created exclusively: ``(fd, path)``."""
        for _ in range(100):
            p = self.root / f"{prefix}{secrets.token_hex(8)}.part"
            try:
                fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                continue
            return fd, p
        raise OSError("cannot create a temporary file in the logs directory")

    def publish(self, part: Path, name: str) -> None:
        """Give the complete hidden file ``part`` the name ``name`` without ever replacing an
        existing file (``os.link`` fails when the name exists), then drop the hidden name."""
        validate_name(name)
        try:
            os.link(part, self.root / name)
        except FileExistsError:
            raise LogConflict(f"a log named {name!r} already exists") from None
        finally:
            with contextlib.suppress(OSError):
                part.unlink()

    def validate_file(self, p: Path, label: str) -> dict[str, Any]:
        """Check that ``p`` (to be called ``label``) is a readable run log or scenario with at
        least one frame: ``{"kind", "frames", "truncated"}``, or :class:`InvalidUpload` saying
        why not."""
        from bpda_slam.datasets.runlog import RunLogError, open_log
        from bpda_slam.datasets.scenario import ScenarioError, read_scenario

        try:
            with open_log(p) as log:
                kind, frames, truncated = "runlog", log.num_frames, log.truncated
                if frames:
                    log.state_at(frames - 1)  # the last frame decodes too
        except RunLogError as log_exc:
            try:
                ds = read_scenario(p)
            except (ScenarioError, OSError, ValueError) as exc:
                why_log = _strip_path(str(log_exc), p, label).removeprefix(f"{label}: ")
                why_scenario = _strip_path(str(exc), p, label).removeprefix(f"{label}: ")
                raise InvalidUpload(
                    f"{label}: neither a run log ({why_log}) nor a scenario ({why_scenario})"
                ) from None
            kind, frames, truncated = "scenario", len(ds), ds.extra.get("truncated")
        except (OSError, ValueError) as exc:
            why = _strip_path(str(exc), p, label).removeprefix(f"{label}: ")
            raise InvalidUpload(f"{label}: the run log cannot be read: {why}") from None
        if frames == 0:
            what = "run log" if kind == "runlog" else kind
            raise InvalidUpload(f"{label}: the {what} has no complete frame")
        return {"kind": kind, "frames": frames, "truncated": _strip_path(truncated, p, label)}


def _may_be_written(info: dict[str, Any], key: FileKey) -> bool:
    """Whether what was read of a file (described by ``info``, identity ``key``) may not be
    final: it was modified within :data:`RACY_S`, or it is not a finished run log or a
    readable scenario and was modified within :data:`WRITER_QUIET_S`."""
    age = time.time() - key[3] / 1e9
    finished = info["kind"] == "scenario" or (info["kind"] == "runlog" and info["complete"])
    return age < RACY_S or (not finished and age < WRITER_QUIET_S)


def _colon(text: str | None) -> str:
    return f": {text}" if text else ""


def _strip_path(text: Any, p: Path, label: str | None = None) -> Any:
    """``text`` without the server's directory in it: messages name the file only (as
    ``label`` when given)."""
    if not isinstance(text, str):
        return text
    return text.replace(str(p), label or p.name)
