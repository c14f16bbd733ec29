"""Colours of the viewer's scene and its legend (docs/viewer.md "Scene").

Class colours (:data:`PALETTE`), detection colours by decision, the colours of the
trajectories, highlights and loop-closure pairs, a landmark's style from its confidence, and
the legend that explains them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bpda_slam.core.types import AssociationRecord, Decision, LandmarkState, LandmarkStatus

from .camera import MIN_LANDMARK_PIXELS

PALETTE: np.ndarray = np.array(
    [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ],
    dtype=np.uint8,
)
"""Class colours (matplotlib's tab10, as in the run log's Foxglove scene), by class index
modulo 10."""

DECISION_COLORS: dict[str, tuple[int, int, int]] = {
    "existing": (46, 204, 113),
    "new": (52, 152, 219),
    "ambiguous": (243, 156, 18),
    "tempered": (231, 76, 60),
    "rejected": (149, 165, 166),
}
"""Detection colours by decision (tempered beats ambiguous beats the others)."""
DECISION_LABELS: dict[str, str] = {
    "existing": "joined an existing landmark",
    "new": "started a new landmark",
    "ambiguous": "ambiguous (not tempered)",
    "tempered": "ambiguous, tempered",
    "rejected": "rejected / skipped",
}
ESTIMATE_COLOR = (0, 174, 239)
GT_COLOR = (120, 120, 120)
GT_TRAJECTORY_COLOR = (175, 175, 175)
"""The ground-truth trajectory: lighter than the estimate, which is what is inspected."""
GT_LANDMARK_LIGHTEN = 0.6
"""Ground-truth wire boxes are drawn in their class colour mixed this much with white."""
GHOST_COLOR = (204, 102, 204)
HIGHLIGHT_COLOR = (255, 215, 0)
CANDIDATE_COLOR = (255, 255, 255)
FALSE_POSITIVE_COLOR = (20, 20, 20)
FOV_COLOR = (190, 212, 232)
CLOSURE_COLORS: dict[str, tuple[int, int, int]] = {
    "accepted": (46, 204, 64),  # taken (and not taken back)
    "rejected": (255, 65, 54),  # taken, then rejected on probation
    "deferred": (255, 133, 27),  # unconfirmed or ambiguous: waiting for evidence
    "refused": (170, 170, 170),  # implausible, too few pairs, too large a turn
    "wrong_pair": (177, 13, 201),  # ground truth: the pair joins two different objects
}
"""Colours of loop-closure pairs by :attr:`ClosureCandidate.kind` (docs/viewer.md)."""
GRID_MINOR = (232, 232, 232)
GRID_MAJOR = (200, 200, 200)


def class_color(k: int) -> tuple[int, int, int]:
    r, g, b = PALETTE[int(k) % len(PALETTE)]
    return int(r), int(g), int(b)


def lighten(colors: np.ndarray, amount: float) -> np.ndarray:
    """``colors`` ``(..., 3)`` uint8 mixed with white by ``amount`` (0: unchanged, 1: white)."""
    c = np.asarray(colors, dtype=float)
    return np.round(c + (255.0 - c) * float(amount)).astype(np.uint8)


def decision_kind(r: AssociationRecord) -> str:
    """The colour key of a record: ``tempered``, ``ambiguous``, ``rejected``, ``new`` or
    ``existing``."""
    if r.tempered:
        return "tempered"
    if r.ambiguous:
        return "ambiguous"
    if r.decision in (Decision.REJECTED, Decision.SKIPPED):
        return "rejected"
    if r.decision is Decision.NEW:
        return "new"
    return "existing"


def is_false_positive(r: AssociationRecord) -> bool:
    """Ground truth says the detection is a false positive."""
    return bool(r.has_gt and r.gt_landmark is None)


def landmark_style(
    states: Sequence[LandmarkState], min_observations: float = 3.0
) -> tuple[np.ndarray, np.ndarray]:
    """``(colors (L, 3) uint8, opacities (L,))``: dominant-class colour, opacity from the
    confidence (the probability of the dominant class times ``min(1, n / min_observations)``,
    how far the soft count is towards confirmation); tentative landmarks are dimmed and
    greyed."""
    if not states:
        return np.zeros((0, 3), dtype=np.uint8), np.zeros(0, dtype=np.float32)
    a = np.array([s.class_counts for s in states], dtype=float)
    n = np.array([s.count for s in states], dtype=float)
    k = np.argmax(a, axis=1)
    col = PALETTE[k % len(PALETTE)].astype(float)
    conf = (a.max(axis=1) / a.sum(axis=1)) * np.clip(n / max(min_observations, 1e-9), 0.0, 1.0)
    tentative = np.array([s.status is not LandmarkStatus.CONFIRMED for s in states])
    col[tentative] = 0.5 * col[tentative] + 0.5 * 160.0
    op = np.where(tentative, 0.15 + 0.15 * conf, 0.60 + 0.40 * conf)
    return col.astype(np.uint8), op.astype(np.float32)


def _swatch(color: tuple[int, int, int], shape: str = "square") -> str:
    """A small inline HTML colour sample: ``square``, ``round``, ``box`` (outline) or
    ``line``."""
    rgb = "rgb({},{},{})".format(*color)
    base = "display:inline-block;vertical-align:middle;margin-right:4px;"
    if shape == "line":
        return f'<span style="{base}width:16px;height:3px;background:{rgb}"></span>'
    if shape == "box":
        return f'<span style="{base}width:8px;height:8px;border:2px solid {rgb}"></span>'
    radius = "50%" if shape == "round" else "2px"
    style = f"{base}width:10px;height:10px;border-radius:{radius};background:{rgb}"
    return f'<span style="{style}"></span>'


def _item(swatch: str, text: str) -> str:
    return f'<span style="white-space:nowrap;margin-right:8px">{swatch}{text}</span>'


def legend_html(class_names: Sequence[str], present: Sequence[int] | None = None) -> str:
    """The legend: detection decisions, landmark styles, trajectories, and class colours
    (all classes, or only the ``present`` class indices)."""
    det = "".join(
        _item(_swatch(DECISION_COLORS[k]), k)
        for k in ("existing", "new", "ambiguous", "tempered", "rejected")
    )
    idx = range(len(class_names)) if present is None else sorted(set(present))
    classes = "".join(_item(_swatch(class_color(k), "round"), class_names[k]) for k in idx)
    lines = "".join(
        [
            _item(_swatch(ESTIMATE_COLOR, "line"), "estimate"),
            _item(_swatch(GT_TRAJECTORY_COLOR, "line"), "ground truth"),
            _item(_swatch(GHOST_COLOR, "line"), "previous run"),
            _item(_swatch(FALSE_POSITIVE_COLOR, "box"), "false positive"),
        ]
    )
    return (
        '<div style="font-size:0.78em;line-height:1.55">'
        f"<div><b>Detections</b> (cube + ray from the pose): {det}</div>"
        "<div><b>Landmarks</b>: 3σ ellipsoids in their class colour (never drawn smaller "
        f"than {MIN_LANDMARK_PIXELS:.0f} px across); opaque = confident, pale = tentative. "
        "Thin pale wire boxes: ground-truth objects.</div>"
        f"<div>{classes}</div>"
        f"<div>{lines}</div>"
        "</div>"
    )
