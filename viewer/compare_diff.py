"""Where two runs of the same inputs associated differently (docs/viewer.md "Two runs side by
side"): the landmark correspondence between the runs and the list of disagreeing detections.

Both runs are reduced to their *assignment*: detection ``(frame, index)`` → the landmark it
belongs to in the run's final map (merges applied), or ``None`` when it belongs to none (it
was rejected, or its landmark stayed tentative or was discarded). This is what a run log's
converged result records and what the result export's ``associations`` hold (DESIGN.md §6).

Landmark ids are each run's own, so they are matched first: landmark ``i`` of run A
corresponds to landmark ``j`` of run B when the one-to-one assignment of A's landmarks to B's
that maximises the number of shared detections (detections held by ``i`` in A and by ``j`` in
B) pairs them, and they share at least one (the Hungarian method,
``scipy.optimize.linear_sum_assignment``). A detection *disagrees* when its landmark in A and
its landmark in B do not correspond: both have a landmark and the two are not paired, or only
one of the runs put it in its map. The number of disagreements does not depend on how ties
in the assignment are broken: it is the detections held by both runs minus the maximum number
of shared detections, plus those held by one run only.

Everything here is a pure function of plain mappings, so it is tested without logs.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from enum import Enum

import numpy as np

Key = tuple[int, int]
"""(frame, detection index), as in the run log and the result export."""
Assignment = Mapping[Key, int | None]


class SortBy(Enum):
    """Orders of the disagreement list."""

    FRAME = "frame"
    WEIGHT = "weight Δ"


@dataclass(frozen=True)
class Correspondence:
    """Landmarks of run A matched to landmarks of run B (see the module docstring).

    ``a_to_b`` and ``b_to_a`` are the pairs; ``shared`` is how many detections each pair
    holds in both runs."""

    a_to_b: Mapping[int, int]
    b_to_a: Mapping[int, int]
    shared: Mapping[tuple[int, int], int]

    def corresponds(self, a: int | None, b: int | None) -> bool:
        """Whether landmark ``a`` of run A and ``b`` of run B stand for the same thing
        (``None`` in both: neither run put the detection in its map)."""
        if a is None or b is None:
            return a is None and b is None
        return self.a_to_b.get(a) == b


def correspondence(a: Assignment, b: Assignment) -> Correspondence:
    """Match the landmarks of run A to those of run B by their shared detections
    (maximum total, one to one; pairs sharing no detection are not matched)."""
    from scipy.optimize import linear_sum_assignment

    counts: dict[tuple[int, int], int] = {}
    for key, la in a.items():
        lb = b.get(key)
        if la is not None and lb is not None:
            counts[(la, lb)] = counts.get((la, lb), 0) + 1
    if not counts:
        return Correspondence({}, {}, {})
    ids_a = sorted({i for i, _ in counts})
    ids_b = sorted({j for _, j in counts})
    row = {i: k for k, i in enumerate(ids_a)}
    col = {j: k for k, j in enumerate(ids_b)}
    shared = np.zeros((len(ids_a), len(ids_b)))
    for (i, j), n in counts.items():
        shared[row[i], col[j]] = n
    rows, cols = linear_sum_assignment(shared, maximize=True)
    pairs = {ids_a[r]: ids_b[c] for r, c in zip(rows, cols, strict=True) if shared[r, c] > 0}
    return Correspondence(
        pairs, {j: i for i, j in pairs.items()}, {(i, j): counts[(i, j)] for i, j in pairs.items()}
    )


def disagreeing(a: Assignment, b: Assignment, corr: Correspondence) -> list[Key]:
    """The detections whose landmarks in A and B do not correspond, in (frame, index) order.
    A detection missing from one assignment counts as held by no landmark there."""
    keys = sorted(set(a) | set(b))
    return [k for k in keys if not corr.corresponds(a.get(k), b.get(k))]


@dataclass(frozen=True)
class Side:
    """What one run did with a disagreeing detection.

    ``decision`` and ``chosen`` are the online decision (``existing``/``new``/``rejected``/
    ``skipped``) and the landmark it joined or started then; ``weight`` is the weight the run
    gave that hypothesis (its tempered posterior: the weight used, DESIGN.md §2.4; NaN when
    the detection was rejected or skipped); ``final`` is the landmark it belongs to in the
    final map (``None``: none)."""

    decision: str
    chosen: int | None
    weight: float
    final: int | None


@dataclass(frozen=True)
class Disagreement:
    """One detection the two runs associated differently; ``counterpart`` is the landmark of
    run B corresponding to A's final landmark (``None``: none)."""

    frame: int
    index: int
    a: Side
    b: Side
    counterpart: int | None

    @property
    def key(self) -> Key:
        return (self.frame, self.index)

    @property
    def weight_delta(self) -> float:
        """B's weight minus A's for the hypothesis each chose (a run that rejected the
        detection gave it no weight: 0)."""
        wa = 0.0 if math.isnan(self.a.weight) else self.a.weight
        wb = 0.0 if math.isnan(self.b.weight) else self.b.weight
        return wb - wa


def sort_disagreements(items: Iterable[Disagreement], by: SortBy) -> list[Disagreement]:
    """By frame (then index), or by the size of the weight difference (largest first)."""
    if by is SortBy.WEIGHT:
        return sorted(items, key=lambda d: (-abs(d.weight_delta), d.frame, d.index))
    return sorted(items, key=lambda d: (d.frame, d.index))


def _landmark(j: int | None) -> str:
    return "none" if j is None else f"L{j}"


def disagreement_option(k: int, d: Disagreement) -> str:
    """The list entry of disagreement ``k``: ``#3 f 55 det 2 · A L4 0.97 / B new 0.61 ·
    Δ −0.36`` (each run's chosen hypothesis and its weight; A's final landmark when it
    differs from the chosen one)."""

    def side(s: Side) -> str:
        what = {"existing": _landmark(s.chosen), "new": "new"}.get(s.decision, s.decision)
        w = "" if math.isnan(s.weight) else f" {s.weight:.2f}"
        fin = "" if s.final == s.chosen else f"→{_landmark(s.final)}"
        return f"{what}{w}{fin}"

    return (
        f"#{k + 1} f {d.frame} det {d.index} · A {side(d.a)} / B {side(d.b)} · "
        f"Δ {d.weight_delta:+.2f}"
    )
