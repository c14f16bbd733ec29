"""The comparison of two run logs of the same inputs (docs/viewer.md "Two runs side by side"):
their inputs checked (:mod:`.compare_inputs`), each reduced to its assignment, the landmark
correspondence and the disagreement list (:mod:`.compare_diff`).

A run's assignment is its converged result's (``bpda.Converged``'s ``associations``: the
final landmark of every detection, merges applied, ``None`` outside the final map), the same
as its result export's. A log without a converged result (an interrupted run) falls back to
its online decisions: the landmark each detection joined or started when it was decided.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bpda_slam.core.types import AssociationRecord, Decision

from .compare_diff import (
    Assignment,
    Correspondence,
    Disagreement,
    Key,
    Side,
    correspondence,
    disagreeing,
)
from .compare_inputs import InputIdentity, PairError, check_same_inputs, input_identity


@dataclass(frozen=True)
class Comparison:
    """Two runs of the same inputs compared: ``items`` are the disagreements in frame order;
    ``final`` says whether both assignments are converged results (else online decisions)."""

    path_a: Path
    path_b: Path
    label_a: str
    label_b: str
    inputs: InputIdentity
    correspondence: Correspondence
    items: tuple[Disagreement, ...]
    detections: int
    landmarks_a: int
    landmarks_b: int
    final: bool


def chosen_weight(rec: AssociationRecord) -> float:
    """The weight (tempered posterior) of the hypothesis ``rec`` chose; NaN when it chose
    none (rejected, skipped)."""
    for c in rec.candidates:
        if rec.decision is Decision.EXISTING and c.landmark is not None:
            if c.landmark == rec.landmark:
                return float(c.tempered_posterior)
        elif rec.decision is Decision.NEW and c.landmark is None:
            return float(c.tempered_posterior)
    return math.nan


def side_of(rec: AssociationRecord | None, final: int | None) -> Side:
    """What one run did with a detection: its online decision and the final landmark."""
    if rec is None:
        return Side("no record", None, math.nan, final)
    decided = rec.decision in (Decision.EXISTING, Decision.NEW)
    return Side(rec.decision.value, rec.landmark if decided else None, chosen_weight(rec), final)


def _online(rec: AssociationRecord) -> int | None:
    return rec.landmark if rec.decision in (Decision.EXISTING, Decision.NEW) else None


def log_assignment(log: Any) -> tuple[dict[Key, int | None], bool]:
    """A run log's assignment (module docstring) and whether it is the converged one."""
    conv = log.converged
    if conv is not None and conv.associations is not None:
        return dict(conv.associations), True
    return {(r.frame, r.index): _online(r) for r in log.all_associations()}, False


def compare_assignments(a: Assignment, b: Assignment) -> tuple[Correspondence, list[Key]]:
    """The landmark correspondence of two assignments and the disagreeing detections."""
    corr = correspondence(a, b)
    return corr, disagreeing(a, b, corr)


def build_comparison(path_a: str | Path, path_b: str | Path) -> Comparison:
    """Compare run logs ``path_a`` and ``path_b``; raises :class:`PairError` (a
    ``ValueError``) naming both files when they are not runs of the same inputs."""
    from bpda_slam.datasets.runlog import RunLogError, open_log

    pa, pb = Path(path_a), Path(path_b)
    ida, idb = input_identity(pa), input_identity(pb)
    check_same_inputs(ida, idb)
    try:
        log_a, log_b = open_log(pa), None
        try:
            log_b = open_log(pb)
            return _compare_logs(pa, pb, ida, log_a, log_b)
        finally:
            log_a.close()
            if log_b is not None:
                log_b.close()
    except RunLogError as exc:
        raise PairError(f"{pa} and {pb}: {exc}") from exc


def _compare_logs(pa: Path, pb: Path, inputs: InputIdentity, log_a: Any, log_b: Any) -> Comparison:
    asg_a, final_a = log_assignment(log_a)
    asg_b, final_b = log_assignment(log_b)
    corr, keys = compare_assignments(asg_a, asg_b)
    recs: dict[tuple[str, Key], AssociationRecord] = {}
    for frame in sorted({f for f, _ in keys}):
        for name, log in (("a", log_a), ("b", log_b)):
            if frame < log.num_frames:
                for r in log.associations_at(frame):
                    recs[(name, (r.frame, r.index))] = r
    items = tuple(
        Disagreement(
            k[0],
            k[1],
            side_of(recs.get(("a", k)), asg_a.get(k)),
            side_of(recs.get(("b", k)), asg_b.get(k)),
            None if asg_a.get(k) is None else corr.a_to_b.get(asg_a[k]),  # type: ignore[arg-type]
        )
        for k in keys
    )

    def label(log: Any, p: Path) -> str:
        return f"{log.strategy or 'run'} on {log.dataset_name or p.stem} ({p.name})"

    return Comparison(
        pa,
        pb,
        label(log_a, pa),
        label(log_b, pb),
        inputs,
        corr,
        items,
        len(set(asg_a) | set(asg_b)),
        len({j for j in asg_a.values() if j is not None}),
        len({j for j in asg_b.values() if j is not None}),
        final_a and final_b,
    )


__all__ = ["Comparison", "PairError", "build_comparison", "compare_assignments"]
