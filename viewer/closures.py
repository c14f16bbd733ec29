"""Loop-closure candidates as the viewer shows them (docs/viewer.md "Loop closures";
docs/loop-closure.md "Records", an extension of DESIGN.md §2).

The estimator records every candidate closure it judged (accepted or not) and every event of
an accepted one (``accepted``, ``reinforced``, ``rejected``) in ``StepResult.loop_closures``
and on the run log's ``/bpda/loop_closures`` channel. :class:`ClosureIndex` collects them for
one run, from a live run's steps or a log, and answers what the timeline and the scene need:
the frames with a candidate, the candidates of a frame, each candidate's fate, and the
segments joining its pairs (recent landmark to old landmark, where both were when it was
judged). Plain data: no viser here.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

ACCEPTED = "accepted"
DEFERRED = frozenset({"unconfirmed", "ambiguous"})
"""Outcomes that wait for more evidence (the rest but ``accepted`` refuse the candidate)."""


def _num(value: Any) -> float:
    return float("nan") if value is None else float(value)


@dataclass(frozen=True)
class ClosureCandidate:
    """One judged candidate closure (docs/loop-closure.md "Records").

    ``segments`` (P, 2, 3): per pair the recent landmark's and the old landmark's world
    positions when it was judged (empty for a record written without them); ``pair_truth``
    (P,) whether each pair joins one ground-truth object (``None``: unknown). ``number`` is
    the closure's number once accepted, ``status`` its last state (``probation``,
    ``reinforced``, ``rejected``; ``None`` for a candidate that was not accepted)."""

    frame: int
    outcome: str
    pairs: tuple[tuple[int, int], ...]
    segments: np.ndarray
    yaw: float
    displacement: float
    clique: int
    runner_up: int
    candidate_pairs: int
    plausibility_d2: float
    plausibility_max: float
    residual_rms: float
    pairs_true: int | None = None
    pairs_known: int | None = None
    pair_truth: tuple[bool | None, ...] = ()
    number: int | None = None
    status: str | None = None
    events: tuple[Mapping[str, Any], ...] = field(default_factory=tuple)

    @classmethod
    def from_record(cls, rec: Mapping[str, Any]) -> ClosureCandidate:
        """From a ``kind: "candidate"`` record (the run log's JSON or the step's dict)."""
        pos = np.asarray(rec.get("pair_positions") or [], dtype=float).reshape(-1, 2, 3)
        pt, pk = rec.get("pairs_true"), rec.get("pairs_known")
        return cls(
            frame=int(rec["frame"]),
            outcome=str(rec.get("outcome", "")),
            pairs=tuple((int(a), int(b)) for a, b in rec.get("pairs", ())),
            segments=pos,
            yaw=_num(rec.get("yaw")),
            displacement=_num(rec.get("displacement")),
            clique=int(rec.get("clique", 0)),
            runner_up=int(rec.get("runner_up", 0)),
            candidate_pairs=int(rec.get("candidate_pairs", 0)),
            plausibility_d2=_num(rec.get("plausibility_d2")),
            plausibility_max=_num(rec.get("plausibility_max")),
            residual_rms=_num(rec.get("residual_rms")),
            pairs_true=None if pt is None else int(pt),
            pairs_known=None if pk is None else int(pk),
            pair_truth=tuple(None if v is None else bool(v) for v in rec.get("pair_truth", ())),
        )

    @property
    def wrong(self) -> bool:
        """With ground truth: most of its known pairs join two different objects."""
        return bool(self.pairs_known) and 2 * (self.pairs_true or 0) < (self.pairs_known or 0)

    @property
    def kind(self) -> str:
        """``accepted`` (and not rejected later), ``rejected`` (accepted, then taken back),
        ``deferred`` or ``refused``: what the viewer colours by."""
        if self.outcome == ACCEPTED:
            return "rejected" if self.status == "rejected" else ACCEPTED
        return "deferred" if self.outcome in DEFERRED else "refused"


class ClosureIndex:
    """Every candidate closure and closure event of one run, in the order they were made
    (module docstring). Thread-safe: a live run adds while the viewer reads."""

    def __init__(self, records: Iterable[Mapping[str, Any]] = ()) -> None:
        self._lock = threading.Lock()
        self._records: list[Mapping[str, Any]] = []
        self._cache: list[ClosureCandidate] | None = None
        self.add(records)

    def add(self, records: Iterable[Mapping[str, Any]]) -> None:
        """Append a step's (or a log's) ``candidate`` and ``event`` records."""
        new = [r for r in records if r.get("kind") in ("candidate", "event")]
        if not new:
            return
        with self._lock:
            self._records.extend(new)
            self._cache = None

    def __len__(self) -> int:
        return len(self.candidates())

    def candidates(self) -> list[ClosureCandidate]:
        """The candidates in the order judged, each with its closure number, status and
        events when it was accepted. An ``accepted`` event names the closure's number and
        follows its candidate in the same frame; later events of that number update it."""
        with self._lock:
            if self._cache is not None:
                return self._cache
            records = list(self._records)
        out: list[ClosureCandidate] = []
        by_number: dict[int, int] = {}  # closure number -> index in out
        pending: list[int] = []  # accepted candidates not yet matched with their event
        for rec in records:
            if rec["kind"] == "candidate":
                out.append(ClosureCandidate.from_record(rec))
                if out[-1].outcome == ACCEPTED:
                    pending.append(len(out) - 1)
                continue
            number = rec.get("closure")
            if number is None:
                continue
            number = int(number)
            event = str(rec.get("event", ""))
            if event == ACCEPTED and number not in by_number and pending:
                by_number[number] = pending.pop(0)
            k = by_number.get(number)
            if k is None:
                continue
            c = out[k]
            status = "probation" if event == ACCEPTED else event
            out[k] = replace(c, number=number, status=status, events=(*c.events, dict(rec)))
        with self._lock:
            if len(records) == len(self._records):
                self._cache = out
        return out

    def frames(self) -> list[int]:
        """Frames with at least one judged candidate, increasing."""
        return sorted({c.frame for c in self.candidates()})

    def accepted_frames(self) -> list[int]:
        return sorted({c.frame for c in self.candidates() if c.outcome == ACCEPTED})

    def at(self, frame: int) -> list[ClosureCandidate]:
        """The candidates judged before frame ``frame`` was processed."""
        return [c for c in self.candidates() if c.frame == int(frame)]


def closure_option(k: int, c: ClosureCandidate) -> str:
    """The list entry of candidate ``k`` (unique by ``k``)."""
    fate = c.outcome
    if c.status is not None:
        fate += f" → {c.status}"
    truth = ""
    if c.pairs_known:
        truth = f" ({c.pairs_true}/{c.pairs_known} true)"
    return (
        f"#{k} frame {c.frame} · {fate} · {len(c.pairs)} pairs{truth} · "
        f"χ² {c.plausibility_d2:.1f}/{c.plausibility_max:.1f}"
    )


def closure_segments(
    cands: Sequence[ClosureCandidate], colors: Mapping[str, tuple[int, int, int]]
) -> tuple[np.ndarray, np.ndarray]:
    """``(segments (S, 2, 3), colors (S, 3) uint8)`` of the candidates' pairs, coloured by
    :attr:`ClosureCandidate.kind`; a pair that ground truth says is wrong takes
    ``colors["wrong_pair"]``."""
    segs: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    for c in cands:
        if not len(c.segments):
            continue
        col = np.tile(np.asarray(colors[c.kind], dtype=np.uint8), (len(c.segments), 1))
        for p, ok in enumerate(c.pair_truth[: len(c.segments)]):
            if ok is False:
                col[p] = colors["wrong_pair"]
        segs.append(c.segments)
        cols.append(col)
    if not segs:
        return np.zeros((0, 2, 3)), np.zeros((0, 3), dtype=np.uint8)
    return np.concatenate(segs), np.concatenate(cols)


def closure_html(c: ClosureCandidate | None) -> str:
    """The inspector's description of one candidate: why it was taken or refused."""
    if c is None:
        return (
            '<div style="font-size:0.82em;color:#666">No loop-closure candidate selected. '
            "Candidates are judged before a frame; their pairs are drawn from the recent "
            "landmark (where the drifted odometry put it) to the old one.</div>"
        )
    why = {
        "accepted": "plausible under the drift, consistent and unambiguous",
        "unconfirmed": "passed; waits for the next search to find the same correction",
        "ambiguous": "a distinct consistent correction of comparable size exists: deferred",
        "implausible": "the correction is unlikely under the odometry's drift",
        "too_few": "too few pairs agree after refinement",
        "yaw": "the heading correction is too large",
    }.get(c.outcome, "")
    rows = [
        ("outcome", f"<b>{c.outcome}</b> ({why})" if why else f"<b>{c.outcome}</b>"),
        ("pairs", str(len(c.pairs))),
        ("max clique / runner-up", f"{c.clique} / {c.runner_up} of {c.candidate_pairs}"),
        ("plausibility χ² (4 dof)", f"{c.plausibility_d2:.2f} ≤ {c.plausibility_max:.2f}?"),
        ("correction", f"{c.displacement:.2f} m, yaw {np.degrees(c.yaw):.2f}°"),
        ("residual rms", f"{c.residual_rms:.3f} m"),
    ]
    if c.pairs_known:
        rows.append(("ground truth", f"{c.pairs_true} of {c.pairs_known} pairs true"))
    if c.number is not None:
        rows.append(("closure", f"#{c.number}: {c.status}"))
        for e in c.events:
            if e.get("event") == ACCEPTED:
                continue
            reason = f", {e['reason']}" if e.get("reason") else ""
            rows.append(
                (
                    f"{e.get('event')} at frame {e.get('frame')}",
                    f"hits {e.get('hits')}, misses {e.get('misses')}{reason}",
                )
            )
    body = "".join(f"<tr><td>{k}</td><td>{v}</td></tr>" for k, v in rows)
    return (
        f'<div id="bpda-closure" style="font-size:0.82em"><b>Loop closure candidate, frame '
        f"{c.frame}</b><table>{body}</table></div>"
    )
