"""Reversible loop closure (docs/loop-closure.md, "Reversible"): a wrong closure forced into
the estimator at a revisit is contradicted by what the robot sees next (the old landmarks it
predicts are not there), rejected and taken back: its merges are undone, its correction is
taken off the estimate, and the true closure that follows maps the world once."""

from __future__ import annotations

import numpy as np
import pytest
from test_loop_closure_grid import grid_world, revisit_error

from bpda_slam.core.closure_consistency import ClosureAssessment, Outcome
from bpda_slam.core.config import Config, apply_overrides
from bpda_slam.core.estimator import Estimator
from bpda_slam.core.landmarks import CONFIRMED
from bpda_slam.core.revisit import fit_yaw_translation, yaw_matrix


def _wrong_closure(est: Estimator, frame: int, shift: np.ndarray) -> ClosureAssessment:
    """The true correction of the recent landmarks onto their old twins (by ground truth),
    moved by ``shift``, with each recent landmark paired to the old one nearest to where that
    puts it: a consistent-looking closure that joins the wrong objects."""
    m = est.map
    active = m.active_ids()
    recent = [int(i) for i in active if m.created[i] > frame - 120 and m.n[i] >= 2]
    old = [int(j) for j in active if m.created[j] < 100 and m.status[j] == CONFIRMED]
    truth_old = {est._landmark_truth(j): j for j in old}
    true_pairs = [(i, truth_old[g]) for i in recent if (g := est._landmark_truth(i)) in truth_old]
    a = m.mean[[i for i, _ in true_pairs]]
    b = m.mean[[j for _, j in true_pairs]]
    psi, t = fit_yaw_translation(a, b)
    t = t + shift
    moved = m.mean[recent] @ yaw_matrix(psi).T + t
    pairs, used = [], set()
    for i, p in zip(recent, moved, strict=True):
        d = np.linalg.norm(m.mean[old] - p, axis=1)
        j = old[int(np.argmin(d))]
        if d.min() < 1.5 and j not in used:
            used.add(j)
            pairs.append((i, j))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = yaw_matrix(psi), t
    return ClosureAssessment(
        outcome=Outcome.ACCEPTED,
        pairs=tuple(pairs),
        transform=T,
        yaw=psi,
        displacement=float(np.linalg.norm(t)),
        clique=len(pairs),
        exact=True,
        runner_up=0,
        candidate_pairs=len(pairs),
        plausibility_d2=0.0,
        plausibility_max=0.0,
        residual_rms=0.0,
        since_frame=0,
    )


@pytest.mark.parametrize(
    ("kernel", "reason"),
    [
        (3.0, "the back-end pulls the pairs apart"),
        # a kernel this wide never lets go: what the robot sees next has to reject it
        (1e6, "the old landmarks the correction predicts are not seen"),
    ],
)
def test_a_wrong_closure_is_rejected_and_taken_back(kernel: float, reason: str) -> None:
    frames, pts, lap = grid_world(0, jitter=0.6)  # not aliased: a wrong shift shows
    cfg = apply_overrides(
        Config(), {"loop_closure.enabled": True, "loop_closure.identity_kernel": kernel}
    )
    est = Estimator(cfg, ("pole",))
    inject = 785  # the search closes the loop by itself at frame 789
    n_before = None
    for f in frames:
        if f.index == inject:
            res = _wrong_closure(est, f.index, np.array([4.0, 0.0, 0.0]))
            assert len(res.pairs) >= 3
            wrong = [
                (i, j) for i, j in res.pairs if est._landmark_truth(i) != est._landmark_truth(j)
            ]
            assert len(wrong) >= 3
            # what _revisit does with an accepted closure
            est._record_candidate(f.index, res, Outcome.ACCEPTED)
            est._lc_old_set = np.zeros(est.map.size, dtype=bool)
            old = est.map.active_ids()
            est._lc_old_set[old[est.map.last_seen[old] < inject - 200]] = True
            est._lc_old_set[[j for _, j in res.pairs]] = False
            n_before = est.map.active_ids().size
            est._close_loop(res, f.index)
            assert est.map.active_ids().size == n_before - len(res.pairs)
        est.step(f)
    out = est.finish()
    events = out.extra["loop_closure_events"]
    assert events[0] == {"frame": inject, "closure": 0, "event": "accepted"}
    assert events[1]["event"] == "rejected" and events[1]["closure"] == 0, events
    assert events[1]["reason"] == reason
    assert events[1]["frame"] - inject <= 40
    assert out.extra["loop_closures"][0]["status"] == "rejected"
    assert out.extra["counts"]["loop_closures_rejected"] == 1
    # the wrong merges were taken back: every landmark stands for one object (not checked
    # with the quadratic identity, which drags the old landmarks towards the wrong objects
    # while the closure holds)
    for lm in out.landmarks if kernel < 100 else ():
        votes = est._gt_votes.get(lm.id, {})
        assert sum(c > 0 for c in votes.values()) <= 1 or max(votes.values()) > 0.9 * sum(
            votes.values()
        ), (lm.id, votes)
    # and the map followed: the search's own (true) closure maps the world once
    assert any(
        c["status"] == "reinforced" and c["pairs_true"] == c["pairs_known"]
        for c in out.extra["loop_closures"][1:]
    ), out.extra["loop_closures"]
    assert len(out.landmarks) <= len(pts) + 2
    assert revisit_error(out, frames, lap) < 0.3


def test_an_undone_merge_restores_both_landmarks() -> None:
    """:meth:`Estimator._unmerge` gives both landmarks back what they had before the
    provisional merge: information, soft count and the existence evidence
    (docs/design-existence.md §4), whatever the confirmation rule."""
    frames, _, _ = grid_world(0, jitter=0.6)
    est = Estimator(apply_overrides(Config(), {"loop_closure.enabled": True}), ("pole",))
    for f in frames[:200]:
        est.step(f)
    m = est.map
    active = [int(k) for k in m.active_ids()]
    i, j = active[-1], active[0]
    fields = ("Lambda", "n", "log_odds", "hit_evidence", "sightings")
    before = {
        (k, name): np.array(getattr(m, name)[k], copy=True) for k in (i, j) for name in fields
    }
    assert before[(i, "hit_evidence")] != 0.0  # the merge moves existence evidence
    snap = est._provisional_merge(i, j)
    assert m.n[j] > before[(j, "n")] and m.log_odds[j] != before[(j, "log_odds")]
    est._unmerge(snap)
    for (k, name), value in before.items():
        np.testing.assert_allclose(getattr(m, name)[k], value, rtol=1e-9, atol=1e-9, err_msg=name)
