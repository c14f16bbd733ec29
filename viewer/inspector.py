"""The inspector's content (docs/viewer.md "Inspector"): one association decision or one
landmark, as HTML for the GUI panel, plus the ground-truth verdict on a decision.

Everything here is a pure function of records and states, so it is tested without a browser.
Element ids (``bpda-assoc``, ``bpda-assoc-table``, ``bpda-verdict``, ``bpda-landmark``,
``bpda-existence``, ``bpda-sensor-stats``) let tests and users find the tables in the page.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from bpda_slam.core.types import (
    AssociationRecord,
    Decision,
    Detection,
    ExistenceEvent,
    ExistenceStatistics,
    ExistenceUpdate,
    LandmarkState,
    LandmarkStatus,
)

from .run_index import Contribution, RunIndex
from .style import DECISION_COLORS, DECISION_LABELS, class_color, decision_kind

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
    existence: str = "",
) -> str:
    """One landmark: status, count, class distribution, covariance, the detections that
    built it up to ``frame`` and, under the existence rule, ``existence``
    (:func:`existence_html`: why it was confirmed or discarded)."""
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
        f"soft count n = {state.count:.2f}</div>{ident}{existence}"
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


def _probability(log_odds: float) -> float:
    return 1.0 / (1.0 + math.exp(-min(max(log_odds, -700.0), 700.0)))


def _existence_plot(history: Sequence[ExistenceUpdate], p_confirm: float, p_discard: float) -> str:
    """An inline SVG of the existence probability over the frames of ``history``, with the
    confirm and discard thresholds dashed."""
    w, h, pad = 260.0, 70.0, 4.0
    f0, f1 = history[0].frame, history[-1].frame
    span = max(f1 - f0, 1)

    def xy(frame: int, p: float) -> str:
        x = pad + (w - 2 * pad) * (frame - f0) / span
        y = pad + (h - 2 * pad) * (1.0 - p)
        return f"{x:.1f},{y:.1f}"

    pts = " ".join(xy(u.frame, _probability(u.log_odds)) for u in history)
    lines = "".join(
        f'<line x1="{pad}" x2="{w - pad}" y1="{pad + (h - 2 * pad) * (1 - p):.1f}" '
        f'y2="{pad + (h - 2 * pad) * (1 - p):.1f}" stroke="{c}" stroke-dasharray="3,3"/>'
        for p, c in ((p_confirm, OK_COLOR), (p_discard, WRONG_COLOR))
    )
    dots = "".join(
        f'<circle cx="{xy(u.frame, _probability(u.log_odds)).split(",")[0]}" '
        f'cy="{xy(u.frame, _probability(u.log_odds)).split(",")[1]}" r="2" '
        f'fill="{WRONG_COLOR if u.event is ExistenceEvent.MISS else POSTERIOR_COLOR}"/>'
        for u in history
    )
    return (
        f'<svg id="bpda-existence-plot" width="{w:.0f}" height="{h:.0f}" '
        'style="background:#fafafa;border:1px solid #ddd">'
        f'{lines}<polyline points="{pts}" fill="none" stroke="{POSTERIOR_COLOR}"/>{dots}</svg>'
        f'<div style="font-size:0.75em;color:#666">P(exists), frames {f0}–{f1}; dashed: '
        f"p_confirm {p_confirm:g}, p_discard {p_discard:g}; red dots: misses</div>"
    )


def existence_html(
    history: Sequence[ExistenceUpdate],
    frame: int,
    p_confirm: float,
    p_discard: float,
    min_sightings: int = 1,
    max_rows: int = 12,
) -> str:
    """Why a tentative landmark was confirmed or discarded, or where it stands at ``frame``
    (docs/design-existence.md): its existence probability over time, its birth prior, its
    sightings and misses with what each added to the log-odds. Empty without a history (the
    count rule, or a landmark born confirmed)."""
    shown = [u for u in history if u.frame <= frame]
    if not shown:
        return ""
    last = shown[-1]
    p = _probability(last.log_odds)
    prior = shown[0].delta if shown[0].event is ExistenceEvent.BIRTH else 0.0
    kinds = {e: [u for u in shown if u.event is e] for e in ExistenceEvent}
    sights, misses, merges = (
        kinds[ExistenceEvent.SIGHTING],
        kinds[ExistenceEvent.MISS],
        kinds[ExistenceEvent.MERGE],
    )
    n_sight = len(sights) + (1 if kinds[ExistenceEvent.BIRTH] else 0)
    tally = (
        f"birth prior {prior:+.2f}, {n_sight} sightings (birth included; "
        f"{sum(u.delta for u in sights):+.2f}), {len(misses)} misses "
        f"({sum(u.delta for u in misses):+.2f})"
        + (f", {len(merges)} merges ({sum(u.delta for u in merges):+.2f})" if merges else "")
    )
    if last.status is LandmarkStatus.CONFIRMED:
        verdict = (
            f'<span style="color:{OK_COLOR}">confirmed at frame {last.frame}</span>: '
            f"P(exists) {p:.4f} ≥ p_confirm {p_confirm:g} after {tally}"
        )
    elif last.status is LandmarkStatus.DISCARDED:
        verdict = (
            f'<span style="color:{WRONG_COLOR}">discarded at frame {last.frame}</span>: '
            f"P(exists) {p:.4f} ≤ p_discard {p_discard:g} after {tally}"
        )
    else:
        verdict = (
            f"tentative at frame {frame}: P(exists) {p:.4f} after {tally}; confirmed at ≥ "
            f"{p_confirm:g} with ≥ {min_sightings} sightings, discarded at ≤ {p_discard:g}"
        )
    rows = "".join(
        f"<tr><td>{u.frame}</td><td>{u.event.value}"
        + (f" L{u.merged_from}" if u.merged_from is not None else "")
        + f"</td><td>{u.weight:.2f}</td><td>{u.delta:+.2f}</td>"
        f"<td>{_probability(u.log_odds):.4f}</td></tr>"
        for u in shown[-max_rows:][::-1]
    )
    return (
        '<div id="bpda-existence" style="margin-top:4px">'
        f"<div><b>existence</b> · {verdict}</div>"
        f"{_existence_plot(shown, p_confirm, p_discard)}"
        '<table style="width:100%;font-size:0.82em;border-collapse:collapse">'
        "<tr style='text-align:left'><th>frame</th><th>event</th><th>weight</th>"
        f"<th>Δ log-odds</th><th>P(exists)</th></tr>{rows}</table></div>"
    )


def statistics_html(stats: ExistenceStatistics | None, class_names: Sequence[str]) -> str:
    """The sensor statistics learned so far (docs/design-existence.md §5), one line; empty
    under the count rule."""
    if stats is None:
        return ""
    pd = np.asarray(stats.p_detect_by_class, dtype=float)
    top = np.argsort(-pd)[:3] if len(pd) else []
    by_class = ", ".join(f"{html.escape(class_names[k])} {pd[k]:.2f}" for k in top)
    return (
        f'<span id="bpda-sensor-stats">learned P_D {stats.p_detect:.2f}'
        + (f" ({by_class})" if by_class else "")
        + f" · clutter {stats.clutter_per_frame:.2f}/frame · births "
        f"{stats.births_per_frame:.3f}/frame (prior log-odds {stats.birth_log_odds:+.2f})"
        "</span>"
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
