"""One notion of whether a file holds all it should (docs/formats.md, "Complete, cut short or
damaged"): every reader (run log, scenario, ROS 2 bag) says it the same way, and the CLI, the
service and the viewer show the same words.

- **complete**: the file ends as its writer ends it (MCAP footer; for a run log also the
  ``bpda.summary`` end record).
- **cut short**: the data stop before the end the writer would have written, and nothing
  read is wrong: the run was interrupted (a run log without its end record), or the file ends
  inside a record (the writer was killed, or the file was copied or uploaded in part).
- **damaged**: bytes that cannot be decoded stand before the end of the file (a chunk whose
  CRC or decompression fails): reading stops there.

A cut-short or damaged file is read up to the cut: :attr:`FileStatus.frames` complete frames,
every one of them as written.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Final

RUN_METADATA: Final = "bpda.run"
"""The run log's first metadata record (the run's configuration)."""
SUMMARY_METADATA: Final = "bpda.summary"
"""The run log's end record: written when the run finished."""


class TruncatedWarning(UserWarning):
    """A file ends early or is damaged; the frames before the cut were read. The CLI, the
    service and the viewer report the :class:`FileStatus` instead of this warning."""


class FileState(enum.Enum):
    COMPLETE = "complete"
    CUT_SHORT = "cut short"
    DAMAGED = "damaged"


class Cut(enum.Enum):
    """Why the data stop early (the kinds of :attr:`FileStatus.reason`)."""

    INTERRUPTED = "the run was interrupted (no end record)"
    FILE_ENDS = "the file ends inside a record"
    NO_FOOTER = "the file ends before the MCAP footer"
    CORRUPT = "a record cannot be decoded"


@dataclass(frozen=True)
class FileStatus:
    """Whether a file is complete, cut short or damaged, and where.

    ``frames`` counts the complete frames that were read (frames ``0..frames-1``);
    ``expected_frames`` is what the file said it would hold, when it says (a run log's
    ``frames_in_dataset``); ``offset`` is the byte where reading stopped and ``detail`` the
    reader's own words about it.
    """

    state: FileState
    frames: int
    cut: Cut | None = None
    offset: int | None = None
    size: int | None = None
    detail: str | None = None
    expected_frames: int | None = None
    recovered: int = 0

    @classmethod
    def complete(cls, frames: int, size: int | None = None) -> FileStatus:
        return cls(FileState.COMPLETE, frames, size=size)

    @classmethod
    def interrupted(
        cls, frames: int, size: int | None = None, expected_frames: int | None = None
    ) -> FileStatus:
        """A well-formed file whose writer never wrote its end record."""
        return cls(
            FileState.CUT_SHORT,
            frames,
            Cut.INTERRUPTED,
            size=size,
            expected_frames=expected_frames,
        )

    @classmethod
    def stopped(
        cls,
        frames: int,
        cut: Cut,
        offset: int,
        size: int | None,
        detail: str | None = None,
        expected_frames: int | None = None,
        recovered: int = 0,
    ) -> FileStatus:
        """Reading stopped at byte ``offset``: cut short when the file ends there (or before
        the footer), damaged when undecodable bytes stand before its end."""
        state = FileState.DAMAGED if cut is Cut.CORRUPT else FileState.CUT_SHORT
        return cls(state, frames, cut, offset, size, detail, expected_frames, recovered)

    @property
    def is_complete(self) -> bool:
        return self.state is FileState.COMPLETE

    @property
    def last_frame(self) -> int | None:
        """The last complete frame, ``None`` when there is none."""
        return self.frames - 1 if self.frames else None

    @property
    def reason(self) -> str | None:
        """Why the file is not complete, in a user's words (``None`` when it is)."""
        if self.cut is None:
            return None
        if self.cut is Cut.INTERRUPTED:
            return self.cut.value
        where = f" at byte {self.offset}" if self.offset is not None else ""
        if self.cut is Cut.CORRUPT:
            why = f" ({self.detail})" if self.detail else ""
            return f"a record{where} cannot be decoded{why}"
        what = (
            "the file ends inside a record"
            if self.cut is Cut.FILE_ENDS
            else "the file ends before the MCAP footer"
        )
        return f"{what}{where}: the writer was killed or the file was cut"

    def headline(self) -> str:
        """One line for a header or a warning: ``complete: 1200 frames``, ``cut short at frame
        164 of 2000: the run was interrupted (no end record)``, ``damaged: a record at
        byte 516183 cannot be decoded (chunk CRC mismatch); 58 complete frames (0..57) read``."""
        if self.state is FileState.COMPLETE:
            return f"complete: {self.frames} frames"
        of = f" of {self.expected_frames}" if self.expected_frames else ""
        rec = f"; {self.recovered} messages recovered from the cut chunk" if self.recovered else ""
        if self.state is FileState.CUT_SHORT:
            at = (
                f"at frame {self.last_frame}{of}"
                if self.last_frame is not None
                else "before its first frame"
            )
            return f"cut short {at}: {self.reason}{rec}"
        frames = (
            f"{self.frames} complete frames (0..{self.last_frame})"
            if self.frames
            else "no complete frame"
        )
        return f"damaged: {self.reason}; {frames} read{rec}"

    def as_dict(self) -> dict[str, Any]:
        """JSON of the status (``inspect --json``, the service's listing, the run log's
        summary of its inputs)."""
        return {
            "state": self.state.value,
            "frames": self.frames,
            "last_frame": self.last_frame,
            "expected_frames": self.expected_frames,
            "reason": self.reason,
            "offset": self.offset,
            "size": self.size,
            "headline": self.headline(),
        }
