"""The inspector's content (docs/viewer.md "Inspector"): one association decision or one
landmark, as HTML for the GUI panel, plus the ground-truth verdict on a decision.

Everything here is a pure function of records and states, so it is tested without a browser.
Element ids (``bpda-assoc``, ``bpda-assoc-table``, ``bpda-verdict``, ``bpda-landmark``) let
tests and users find the tables in the page.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from bpda_slam.core.types import AssociationRecord, Decision, Detection, LandmarkState

from .model import Contribution, RunIndex
from .scene import DECISION_COLORS, DECISION_LABELS, class_color, decision_kind

POSTERIOR_COLOR = "#3498db"
TEMPERED_COLOR = "#e67e22"
OK_COLOR = "#1e8449"
WRONG_COLOR = "#c0392b"


@dataclass(frozen=True)
class Verdict:
    """Whether a decision was right according to ground truth (``ok`` is ``None`` when the
    data has no ground truth for it), with a one-line reason."""

    ok: bool | None
    text: str


def judge(
    record: AssociationRecord,
    index: RunIndex,
    landmarks: Mapping[int, LandmarkState],
) -> Verdict:
    """Judge one decision against ground truth (docs/viewer.md "Was it right?").

    A landmark stands for the ground-truth object most of its detections came from
    (:meth:`RunIndex.identity`). Joining landmark ``j`` is right when ``j`` stands for the
    detection's object; starting a new landmark is right unless another landmark held at
    that frame already stands for it (a duplicate); a false positive is right when it was
    kept apart (a new tentative landmark, expected to expire, or rejected).
    """
    if not record.has_gt:
        return Verdict(None, "no ground truth for this detection")
    g = record.gt_landmark
    j = record.landmark
    if record.decision in (Decision.REJECTED, Decision.SKIPPED):
        if g is None:
            return Verdict(True, "false positive, rejected")
        return Verdict(False, f"object {g} was seen but the detection was rejected")
    if record.decision is Decision.NEW:
        if g is None:
            return Verdict(
                True, "false positive kept apart (a tentative landmark that should expire)"
            )
        for k, st in landmarks.items():
            if k == j or st.created_frame > record.frame:
                continue
            ident = index.identity(k)
            if ident is not None and ident[0] == g and st.created_frame < record.frame:
                return Verdict(False, f"duplicate: L{k} already stood for object {g}")
        return Verdict(True, f"first landmark of object {g}")
    ident = None if j is None else index.identity(j)
    if ident is None:
        return Verdict(None, f"L{j} has no ground truth yet")
    who, share = ident
    what = "false positives" if who is None else f"object {who}"
    if g is None:
        return Verdict(False, f"false positive merged into L{j} (which stands for {what})")
    if who == g:
        return Verdict(True, f"L{j} stands for object {g} ({share:.0%} of its detections)")
    return Verdict(False, f"detection of object {g} joined L{j}, which stands for {what}")


def _fmt(x: float, digits: int = 3) -> str:
    if x is None or not math.isfinite(x):
        return "–"
    if x != 0 and (abs(x) < 10 ** -(digits - 1) or abs(x) >= 1e4):
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}f}"


def _bar(value: float, color: str) -> str:
    w = max(0.0, min(1.0, float(value))) * 100
    return (
        '<div style="background:#eee;height:7px;border-radius:2px;margin:1px 0">'
        f'<div style="width:{w:.1f}%;height:7px;background:{color};border-radius:2px"></div>'
        "</div>"
    )


def _class_summary(probs: np.ndarray, class_names: Sequence[str], top: int = 3) -> str:
    order = np.argsort(-probs)[:top]
    return ", ".join(f"{html.escape(class_names[k])} {probs[k]:.2f}" for k in order)


def association_html(
    record: AssociationRecord,
    class_names: Sequence[str],
    verdict: Verdict | None = None,
    detection: Detection | None = None,
    landmarks: Mapping[int, LandmarkState] | None = None,
) -> str:
    """The decision on one detection: a summary line, the candidate table (D², CRP prior,
    geometric and semantic likelihood, posterior and tempered posterior; the chosen
    hypothesis in bold) and a bar plot of posterior against tempered posterior."""
    kind = decision_kind(record)
    r, g, b = DECISION_COLORS[kind]
    chosen = "new" if record.decision is Decision.NEW else None
    target = "–" if record.landmark is None else f"L{record.landmark}"
    head = [
        f'<div style="font-weight:600">Frame {record.frame} · detection #{record.index}</div>',
        f'<div><span style="color:rgb({r},{g},{b});font-weight:600">{kind}</span> — '
        f"{html.escape(DECISION_LABELS[kind])} → <b>{target}</b></div>",
        f"<div>entropy {record.entropy:.3f} · ambiguous: {'yes' if record.ambiguous else 'no'}"
        f" · tempered: {'yes' if record.tempered else 'no'} · α<sub>t</sub> = "
        f"{record.alpha_t:g}</div>",
    ]
    if detection is not None:
        head.append(
            f"<div>classifier: {_class_summary(np.asarray(detection.class_probs), class_names)}"
            "</div>"
        )
    if verdict is not None:
        if verdict.ok is None:
            mark, color = "?", "#7f8c8d"
        else:
            mark, color = ("✔ right", OK_COLOR) if verdict.ok else ("✘ wrong", WRONG_COLOR)
        head.append(
            f'<div id="bpda-verdict" style="color:{color};font-weight:600">'
            f"{mark}: {html.escape(verdict.text)}</div>"
        )
    rows = []
    bars = []
    for c in record.candidates:
        if c.landmark is None:
            name = "new"
            sem = math.exp(c.log_semantic)
            cls = ""
        else:
            name = f"L{c.landmark}"
            sem = math.exp(c.log_semantic)
            cls = ""
            if landmarks is not None and c.landmark in landmarks:
                k = int(np.argmax(landmarks[c.landmark].class_counts))
                cr, cg, cb = class_color(k)
                cls = (
                    f' <span style="color:rgb({cr},{cg},{cb})">●</span>'
                    f"<small>{html.escape(class_names[k])}</small>"
                )
        is_chosen = (
            c.landmark is not None
            and c.landmark == record.landmark
            and record.decision is Decision.EXISTING
        ) or (c.landmark is None and chosen == "new")
        style = ' style="font-weight:700;background:#fff4c2"' if is_chosen else ""
        rows.append(
            f"<tr{style}><td>{name}{cls}</td><td>{_fmt(c.d2, 2)}</td><td>{_fmt(c.prior)}</td>"
            f"<td>{c.log_geometric:.2f}</td><td>{_fmt(sem)}</td>"
            f"<td>{_fmt(c.posterior)}</td><td>{_fmt(c.tempered_posterior)}</td></tr>"
        )
        bars.append(
            f'<div style="display:flex;align-items:center;gap:6px;margin:2px 0">'
            f'<div style="width:64px;font-size:0.9em">{name}</div>'
            f'<div style="flex:1">{_bar(c.posterior, POSTERIOR_COLOR)}'
            f"{_bar(c.tempered_posterior, TEMPERED_COLOR)}</div>"
            f'<div style="width:86px;font-size:0.85em;text-align:right">'
            f"{c.posterior:.2f} → {c.tempered_posterior:.2f}</div></div>"
        )
    table = (
        '<table id="bpda-assoc-table" style="width:100%;border-collapse:collapse;'
        'font-size:0.82em;margin-top:4px">'
        '<thead><tr style="border-bottom:1px solid #bbb;text-align:left">'
        "<th>hypothesis</th><th>D²</th><th>CRP prior</th><th>log N (geom.)</th>"
        "<th>c (sem.)</th><th>posterior</th><th>tempered</th></tr></thead>"
        f"<tbody>{''.join(rows)}</tbody></table>"
    )
    legend = (
        f'<div style="font-size:0.8em;margin-top:6px"><span style="color:{POSTERIOR_COLOR}">'
        f'■</span> posterior <span style="color:{TEMPERED_COLOR}">■</span> tempered '
        "posterior (the weights used)</div>"
    )
    return (
        f'<div id="bpda-assoc" style="font-size:0.85em;line-height:1.45">{"".join(head)}'
        f"{table}{legend}{''.join(bars)}</div>"
    )


def landmark_html(
    state: LandmarkState,
    class_names: Sequence[str],
    contributions: Sequence[Contribution],
    frame: int,
    identity: tuple[int | None, float] | None = None,
    max_rows: int = 12,
) -> str:
    """One landmark: status, count, class distribution, covariance, and the detections that
    built it up to ``frame``."""
    probs = np.asarray(state.class_probs, dtype=float)
    order = np.argsort(-probs)[:5]
    cls_rows = "".join(
        '<div style="display:flex;align-items:center;gap:6px">'
        f'<div style="width:76px">{html.escape(class_names[k])}</div>'
        f'<div style="flex:1">{_bar(probs[k], "rgb({},{},{})".format(*class_color(int(k))))}</div>'
        f'<div style="width:40px;text-align:right">{probs[k]:.2f}</div></div>'
        for k in order
    )
    cov = np.asarray(state.covariance, dtype=float)
    sig = np.sqrt(np.clip(np.linalg.eigvalsh(0.5 * (cov + cov.T)), 0, None))
    cov_rows = "".join("<tr>" + "".join(f"<td>{v:.4f}</td>" for v in row) + "</tr>" for row in cov)
    built = [c for c in contributions if c.frame <= frame]
    dom = sum(c.dominant for c in built)
    rows = "".join(
        f"<tr><td>{c.frame}</td><td>#{c.index}</td><td>{c.weight:.2f}</td>"
        f"<td>{'yes' if c.dominant else 'soft'}</td>"
        f"<td>{'–' if not c.has_gt else ('FP' if c.gt_landmark is None else c.gt_landmark)}</td>"
        "</tr>"
        for c in built[-max_rows:][::-1]
    )
    ident = ""
    if identity is not None:
        who, share = identity
        ident = (
            "<div>ground truth: "
            + ("false positives" if who is None else f"object {who}")
            + f" ({share:.0%} of its detections)</div>"
        )
    return (
        f'<div id="bpda-landmark" style="font-size:0.85em;line-height:1.45">'
        f'<div style="font-weight:600">Landmark L{state.id} · {state.status.value}</div>'
        f"<div>created at frame {state.created_frame} · last seen {state.last_seen_frame} · "
        f"soft count n = {state.count:.2f}</div>{ident}"
        f"<div style='margin-top:4px'><b>class distribution</b></div>{cls_rows}"
        f"<div style='margin-top:4px'><b>mean</b> ({', '.join(f'{v:.2f}' for v in state.mean)})"
        f" m · <b>σ</b> {', '.join(f'{v:.3f}' for v in sig)} m</div>"
        f'<table style="font-size:0.85em;border-collapse:collapse">{cov_rows}</table>'
        f"<div style='margin-top:4px'><b>built by</b> {len(built)} detections up to frame "
        f"{frame} ({dom} as dominant hypothesis); latest:</div>"
        '<table style="width:100%;font-size:0.82em;border-collapse:collapse">'
        "<tr style='text-align:left'><th>frame</th><th>det.</th><th>weight</th>"
        f"<th>dominant</th><th>gt</th></tr>{rows}</table></div>"
    )


def detection_option(record: AssociationRecord) -> str:
    """A detection's entry in the frame's detection list."""
    kind = decision_kind(record)
    target = "" if record.landmark is None else f" → L{record.landmark}"
    ent = f" · H={record.entropy:.2f}" if record.ambiguous else ""
    return f"#{record.index} {kind}{target}{ent}"


def ambiguous_option(record: AssociationRecord) -> str:
    """A decision's entry in the run's list of ambiguous decisions."""
    kind = "tempered" if record.tempered else "ambiguous"
    target = "" if record.landmark is None else f" → L{record.landmark}"
    return f"H={record.entropy:.2f} · frame {record.frame} #{record.index} {kind}{target}"


EMPTY_ASSOCIATION = (
    '<div id="bpda-assoc" style="font-size:0.85em;color:#666">Click a detection (a small cube) '
    "in the scene, or pick one above, to see how it was associated.</div>"
)
EMPTY_LANDMARK = (
    '<div id="bpda-landmark" style="font-size:0.85em;color:#666">Click a landmark ellipsoid to '
    "see its class distribution, covariance and the detections that built it.</div>"
)
