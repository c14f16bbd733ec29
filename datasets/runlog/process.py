"""The writer process and its protocol: :class:`_WriterProcess` runs
:class:`~.file_writer._LogEncoder` in a fresh interpreter fed with length-prefixed pickled
commands on its stdin; :func:`_pack_step` / :func:`_unpack_step` turn a step and its input
frame into plain tuples and arrays (cheap to pickle) and back; :func:`_writer_main` is the
child's loop."""

from __future__ import annotations

import contextlib
import pickle
import struct
import sys
import warnings
from pathlib import Path
from typing import IO, Any, Final

import numpy as np

from bpda_slam.core.types import (
    DECISION_CODES,
    LANDMARK_STATUS_CODES,
    AssociationRecord,
    Candidate,
    Detection,
    ExistenceStatistics,
    ExistenceUpdate,
    Frame,
    LandmarkState,
    StepResult,
)

from .file_writer import _LogEncoder
from .format import RunLogError

WRITER_SCRIPT: Final = "from bpda_slam.datasets.runlog.process import _writer_main; _writer_main()"
"""What the writer process runs (a fresh interpreter: no fork of the caller's threads, no
re-import of its ``__main__``)."""
MAX_BACKLOG: Final = 16
"""Steps that may wait for the writer process before the pipeline waits for it."""
_LENGTH: Final = struct.Struct("<Q")


class _WriterProcess:
    """The encoder in a child interpreter fed through its stdin with length-prefixed pickled
    commands, written synchronously: the pipeline pickles and writes into the pipe, and only
    waits when the pipe is full (the child is behind). When the caller dies (even by SIGKILL)
    the child reads what is in the pipe, sees the end of its input and finishes the file with
    every step it was handed. :data:`MAX_BACKLOG` bounds, in the tests, how many steps the
    child may hold unwritten when both processes are killed."""

    def __init__(self, path: Path, params: dict[str, Any]) -> None:
        import subprocess
        import tempfile

        self.path = path
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 - closed in close()
        self._proc = subprocess.Popen(
            [sys.executable, "-c", WRITER_SCRIPT],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
        )
        self.pid = self._proc.pid
        assert self._proc.stdin is not None
        self._write(self._proc.stdin, pickle.dumps((str(path), params)))
        self._broken: BaseException | None = None
        self._ready = False

    @staticmethod
    def _write(stream: IO[bytes], data: bytes) -> None:
        stream.write(_LENGTH.pack(len(data)))
        stream.write(data)
        stream.flush()

    def _failure(self) -> RunLogError:
        self._stderr.seek(0)
        text = self._stderr.read().decode(errors="replace").strip()
        last = text.splitlines()[-1] if text else f"exit status {self._proc.poll()}"
        return RunLogError(f"{self.path}: the run-log writer process failed: {last}")

    def wait_ready(self) -> None:
        """Block until the child has imported its modules and created the file."""
        if self._ready:
            return
        assert self._proc.stdout is not None
        if self._proc.stdout.read(1) != b"R":
            self._proc.wait()
            raise self._failure()
        self._ready = True

    def send(self, command: tuple[Any, ...]) -> None:
        if self._broken is not None or self._proc.poll() is not None:
            raise self._failure()
        # written synchronously: once send() returns the step is in the pipe, so the writer
        # process still gets it if this process is killed (a full pipe is the backpressure)
        assert self._proc.stdin is not None
        try:
            self._write(self._proc.stdin, pickle.dumps(command, protocol=pickle.HIGHEST_PROTOCOL))
        except OSError as exc:
            self._broken = exc
            raise self._failure() from exc

    def close(self, timeout: float = 600.0) -> None:
        """Send the end of input and wait until the child has finished the file."""
        if self._proc.stdin is not None:
            with contextlib.suppress(OSError):
                self._proc.stdin.close()
        try:
            status = self._proc.wait(timeout=timeout)
        except Exception:
            self._proc.kill()
            self._proc.wait()
            raise
        finally:
            if self._proc.stdout is not None:
                self._proc.stdout.close()
        try:
            if status != 0:
                raise self._failure()
        finally:
            self._stderr.close()


_DECISIONS: Final = DECISION_CODES.members
_DECISION_CODE: Final = DECISION_CODES.code
_LM_STATUS: Final = LANDMARK_STATUS_CODES.members
_LM_STATUS_CODE: Final = LANDMARK_STATUS_CODES.code


def _pack_step(r: StepResult, f: Frame) -> tuple[Any, ...]:
    """A step and its input frame as plain tuples and stacked arrays: pickling this costs a
    fraction of pickling the objects (no per-object reduce, no enum look-ups)."""
    recs = r.associations
    lms = r.landmarks_changed
    dets = f.detections
    return (
        r.frame,
        r.stamp,
        r.T_world_body,
        [
            (
                a.index,
                _DECISION_CODE[a.decision],
                a.landmark,
                a.entropy,
                a.ambiguous,
                a.tempered,
                a.alpha_t,
                a.gt_landmark,
                a.has_gt,
                len(a.candidates),
            )
            for a in recs
        ],
        np.array([a.position_world for a in recs], dtype=float).reshape(-1, 3),
        [
            (
                c.landmark,
                c.d2,
                c.prior,
                c.log_geometric,
                c.log_semantic,
                c.posterior,
                c.tempered_posterior,
            )
            for a in recs
            for c in a.candidates
        ],
        [
            (s.id, s.count, _LM_STATUS_CODE[s.status], s.created_frame, s.last_seen_frame)
            for s in lms
        ],
        np.array([s.mean for s in lms], dtype=float).reshape(-1, 3),
        np.array([s.covariance for s in lms], dtype=float).reshape(-1, 3, 3),
        [s.class_counts for s in lms],
        tuple(r.landmarks_removed),
        r.changed_frames,
        r.changed_poses,
        (r.timings.frontend_ms, r.timings.backend_ms),
        r.skipped_detections,
        r.backend_recoveries,
        tuple(r.rejected),
        tuple(r.loop_closures),
        f.index,
        f.stamp,
        f.odometry.T_prev_curr,
        f.odometry.covariance,
        [(d.score, d.gt_landmark, d.has_gt) for d in dets],
        np.array([d.position for d in dets], dtype=float).reshape(-1, 3),
        np.array([d.covariance for d in dets], dtype=float).reshape(-1, 3, 3),
        [d.class_probs for d in dets],
        f.T_world_body_gt,
        f.skipped_detections,
        [tuple(u) for u in r.existence],
        None if r.sensor_statistics is None else tuple(r.sensor_statistics),
    )


def _unpack_step(p: tuple[Any, ...]) -> tuple[StepResult, Frame]:
    """The inverse of :func:`_pack_step` (through the regular, checking constructors, except
    for detections: see below)."""
    from bpda_slam.core.types import Odometry, Timings

    (
        frame_no, stamp, T, rec_rows, rec_pos, cand_rows, lm_rows, lm_mean, lm_cov, lm_counts,
        removed, changed_frames, changed_poses, timings, skipped, recoveries, rejected,
        loop_closures, f_index, f_stamp, odom_T, odom_cov, det_rows, det_pos, det_cov, det_probs,
        gt, f_skipped, existence_rows, statistics,
    ) = p  # fmt: skip
    cands = [Candidate(*row) for row in cand_rows]
    records = []
    k = 0
    for i, (index, dec, lm, ent, amb, tem, alpha, gt_lm, has_gt, n) in enumerate(rec_rows):
        records.append(
            AssociationRecord(
                frame=frame_no,
                index=index,
                decision=_DECISIONS[dec],
                landmark=lm,
                candidates=tuple(cands[k : k + n]),
                entropy=ent,
                ambiguous=amb,
                tempered=tem,
                alpha_t=alpha,
                position_world=rec_pos[i],
                gt_landmark=gt_lm,
                has_gt=has_gt,
            )
        )
        k += n
    landmarks = tuple(
        LandmarkState(j, lm_mean[i], lm_cov[i], counts, n, _LM_STATUS[st], created, last)
        for i, ((j, n, st, created, last), counts) in enumerate(
            zip(lm_rows, lm_counts, strict=True)
        )
    )
    result = StepResult(
        frame=frame_no,
        stamp=stamp,
        T_world_body=T,
        associations=tuple(records),
        landmarks_changed=landmarks,
        landmarks_removed=removed,
        changed_frames=changed_frames,
        changed_poses=changed_poses,
        timings=Timings(*timings),
        skipped_detections=skipped,
        backend_recoveries=recoveries,
        rejected=rejected,
        existence=tuple(ExistenceUpdate(*row) for row in existence_rows),
        sensor_statistics=None if statistics is None else ExistenceStatistics(*statistics),
        loop_closures=loop_closures,
    )
    detections = []
    for i, ((score, gt_lm, has_gt), probs) in enumerate(zip(det_rows, det_probs, strict=True)):
        # already checked and normalised by its constructor in the caller: re-running it
        # would renormalise the probabilities (changing last bits of the logged input)
        det = object.__new__(Detection)
        det.__dict__.update(
            position=det_pos[i],
            covariance=det_cov[i],
            class_probs=probs,
            score=score,
            gt_landmark=gt_lm,
            has_gt=has_gt,
        )
        detections.append(det)
    frame = Frame(
        index=f_index,
        stamp=f_stamp,
        odometry=Odometry(odom_T, odom_cov),
        detections=tuple(detections),
        T_world_body_gt=gt,
        skipped_detections=f_skipped,
    )
    return result, frame


def _read_command(stream: IO[bytes]) -> bytes | None:
    """One length-prefixed command, or ``None`` at the end of input (or a cut command)."""
    head = stream.read(_LENGTH.size)
    if len(head) < _LENGTH.size:
        return None
    (n,) = _LENGTH.unpack(head)
    data = stream.read(n)
    return data if len(data) == n else None


def _writer_main() -> None:
    """The writer process: apply the commands on stdin to a :class:`_LogEncoder` and finish
    the file at the end of input (whether the caller closed it or died)."""
    import signal
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's to handle
    warnings.simplefilter("ignore")
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    encoder: _LogEncoder | None = None
    try:
        first = _read_command(stdin)
        if first is None:
            return
        path, params = pickle.loads(first)
        encoder = _LogEncoder(Path(path), **params)
        stdout.write(b"R")
        stdout.flush()
        while (data := _read_command(stdin)) is not None:
            kind, *args = pickle.loads(data)
            if kind == "step":
                encoder.on_step(*_unpack_step(args[0]))
            elif kind == "start":
                encoder.on_start(*args)
            elif kind == "finish":
                encoder.on_finish(*args)
            elif kind == "metrics":
                encoder.caller_ms_per_frame = args[1]
                encoder.write_metrics(args[0])
            elif kind == "close":
                encoder.caller_ms_per_frame = args[0]
                break
        encoder.close()
    except BaseException:
        traceback.print_exc()
        if encoder is not None:
            with contextlib.suppress(BaseException):
                encoder.close()
        sys.exit(1)
