"""End to end on small simulated worlds for every strategy (DESIGN.md §2-§4)."""

from __future__ import annotations

import numpy as np
import pytest

from bpda_slam.app.run import build_config, export_dict, run
from bpda_slam.core.config import Strategy
from bpda_slam.core.estimator import Estimator, EstimatorError
from bpda_slam.core.types import BackendMode, Decision
from bpda_slam.datasets.registry import open_dataset

SMALL = "sim:office?frames=150&seed=2"


@pytest.fixture(scope="module")
def small():
    return open_dataset(SMALL)


@pytest.mark.parametrize("strategy", [s.value for s in Strategy])
def test_every_strategy_runs_end_to_end(small, strategy: str) -> None:
    out = run(small, build_config(strategy=strategy))
    m = out.metrics
    assert m["frames"] == len(small)
    assert m["num_landmarks"] > 0
    assert m["ate_rmse"] is not None and np.isfinite(m["ate_rmse"])
    assert m["landmark_f1"] > 0.3, m
    exp = export_dict(out.summary)
    assert len(exp["trajectory"]) == len(small)
    n_det = sum(len(f.detections) for f in small)
    assert len(exp["associations"]) == n_det
    ids = {lm["id"] for lm in exp["landmarks"]}
    assert all(a["landmark"] is None or a["landmark"] in ids for a in exp["associations"])


def test_oracle_is_accurate_and_rejects_false_positives(small) -> None:
    m = run(small, build_config(strategy="oracle")).metrics
    assert m["association_accuracy"] > 0.95
    assert m["duplicate_landmarks"] == 0


def test_records_are_complete_and_weights_normalised(small) -> None:
    est = Estimator(build_config(), small.class_names, small.sensor)
    n_amb = 0
    for frame in list(small)[:80]:
        res = est.step(frame)
        assert len(res.associations) == len(frame.detections)
        for rec in res.associations:
            w = rec.weights
            assert np.isclose(w.sum(), 1.0)
            assert rec.candidates[-1].landmark is None  # "new" is last
            assert 0.0 <= rec.entropy <= 1.0 + 1e-9
            if rec.decision is Decision.NEW:
                assert int(np.argmax(w)) == len(w) - 1
            n_amb += rec.ambiguous
            if rec.tempered:
                assert rec.ambiguous and rec.alpha_t >= 2.0
        assert res.frame in res.changed_frames.tolist()
        np.testing.assert_allclose(res.T_world_body, res.changed_poses[-1])
        # one landmark is the dominant association of at most one detection per frame
        doms = [r.landmark for r in res.associations if r.decision is Decision.EXISTING]
        assert len(doms) == len(set(doms))


def test_decoupled_backend_leaves_trajectory_at_dead_reckoning(small) -> None:
    cfg = build_config(overrides={"backend.mode": BackendMode.DECOUPLED.value})
    out = run(small, cfg)
    T = np.eye(4)
    dr = []
    for i, f in enumerate(small):
        T = f.odometry.T_prev_curr if i == 0 else T @ f.odometry.T_prev_curr
        dr.append(T)
    err = np.abs(out.summary.trajectory[:, :3, 3] - np.array(dr)[:, :3, 3]).max()
    assert err < 1e-3


def test_frames_must_increase(small) -> None:
    est = Estimator(build_config(), small.class_names, small.sensor)
    est.step(small[0])
    with pytest.raises(EstimatorError, match="frames must increase"):
        est.step(small[0])


def test_duplicate_landmarks_are_merged() -> None:
    """On an aliased world, merging (the default) folds duplicates into one landmark: fewer
    or equal duplicates and no worse association than without it, and the export points
    every detection of a merged-away landmark at the survivor."""
    ds = open_dataset("sim:aliased?frames=400&seed=2")
    off = run(ds, build_config(strategy="bpda-gmm", overrides=["landmarks.merge=false"]))
    on = run(ds, build_config(strategy="bpda-gmm"))
    assert on.summary.extra["counts"]["merged"] > 0
    assert off.summary.extra["counts"]["merged"] == 0
    assert on.metrics["duplicate_landmarks"] <= off.metrics["duplicate_landmarks"]
    assert on.metrics["association_accuracy"] >= off.metrics["association_accuracy"]
    exp = export_dict(on.summary)
    ids = {lm["id"] for lm in exp["landmarks"]}
    assert all(a["landmark"] is None or a["landmark"] in ids for a in exp["associations"])
    oracle = run(ds, build_config(strategy="oracle"))
    assert oracle.summary.extra["counts"]["merged"] == 0


def test_pose_uncertainty_adds_the_propagated_pose_covariance(small) -> None:
    """``frontend.pose_uncertainty``: ``Rw`` gains ``J P J^T`` where ``J`` is the derivative of
    the world point ``T Exp(xi) z`` with respect to the pose perturbation ``xi`` (checked by
    central differences through gtsam's ``Pose3.retract``)."""
    import gtsam

    est = Estimator(
        build_config(overrides=["frontend.pose_uncertainty=true"]), small.class_names, small.sensor
    )
    frame = next(f for f in small if len(f.detections) >= 2)
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6)) * 0.05
    P = A @ A.T + 1e-4 * np.eye(6)
    T = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, -0.2, 0.7), np.array([1.0, -2.0, 0.5]))
    plain = est._prepare(frame, T.matrix())
    infl = est._prepare(frame, T.matrix(), P)
    for a, b, d in zip(plain, infl, frame.detections, strict=True):
        J = np.zeros((3, 6))
        for k in range(6):
            e = np.zeros(6)
            e[k] = 1e-6
            hi = T.retract(e).transformFrom(d.position)
            lo = T.retract(-e).transformFrom(d.position)
            J[:, k] = (hi - lo) / 2e-6
        np.testing.assert_allclose(b.Rw, a.Rw + J @ P @ J.T, atol=1e-9)
        np.testing.assert_allclose(b.zw, a.zw)
    out = run(small, build_config(overrides=["frontend.pose_uncertainty=true"]))
    assert out.metrics["association_accuracy"] > 0.9


# ---------------------------------------------------------------------- update schedule
def _steps_with_update(est: Estimator, frames) -> list[int]:
    """Step through ``frames``; the frames in which the back-end was updated."""
    updated = []
    for frame in frames:
        n = len(est.backend.update_ms)
        est.step(frame)
        if len(est.backend.update_ms) > n:
            updated.append(frame.index)
    return updated


def test_update_schedule_predicts_by_odometry_between_updates(small) -> None:
    """``backend.update_every`` K: iSAM2 takes the pending factors every K frames; in between
    a step reports the odometry prediction from the last estimate (and only its own frame);
    replaying the reported poses always gives the back-end's trajectory (DESIGN.md §3)."""
    K = 4
    cfg = build_config(overrides={"backend.update_every": K, "backend.update_on_revisit": 0})
    est = Estimator(cfg, small.class_names, small.sensor)
    T_prev = None
    last_update = -1
    reported: dict[int, np.ndarray] = {}
    for frame in small:
        n = len(est.backend.update_ms)
        res = est.step(frame)
        odo = frame.odometry.T_prev_curr
        if len(est.backend.update_ms) == n:
            expected = odo if T_prev is None else T_prev @ odo
            np.testing.assert_allclose(res.T_world_body, expected, atol=1e-12)
            assert res.changed_frames.tolist() == [frame.index]
        else:
            assert frame.index - last_update == K
            last_update = frame.index
        np.testing.assert_allclose(res.T_world_body, res.changed_poses[-1])
        reported.update(zip(res.changed_frames.tolist(), res.changed_poses, strict=True))
        frames, T_all = est.backend.trajectory()
        assert sorted(reported) == frames.tolist()
        np.testing.assert_allclose(np.array([reported[f] for f in frames]), T_all, atol=1e-5)
        T_prev = res.T_world_body
    assert len(est.backend.update_ms) == len(small) // K


def test_update_schedule_converges_to_the_every_frame_result(small) -> None:
    """The exported (converged) estimate with K > 1 matches K = 1 closely: finish() submits
    what is pending and iterates to convergence either way (DESIGN.md §3)."""
    one = run(small, build_config(overrides={"backend.update_every": 1}))
    many = run(small, build_config(overrides={"backend.update_every": 5}))
    t1, t5 = one.summary.trajectory[:, :3, 3], many.summary.trajectory[:, :3, 3]
    assert np.abs(t1 - t5).max() < 0.01
    assert abs(one.metrics["ate_rmse"] - many.metrics["ate_rmse"]) < 0.002
    assert abs(one.metrics["num_landmarks"] - many.metrics["num_landmarks"]) <= 1
    assert many.metrics["landmark_f1"] >= one.metrics["landmark_f1"] - 0.02


def _still_frames(n: int, seen: set[int]) -> list:
    """A robot standing still that sees one object at (2, 0, 0) in the frames ``seen``."""
    from bpda_slam.core.types import Detection, Frame, Odometry

    frames = []
    for t in range(n):
        dets = ()
        if t in seen:
            dets = (Detection(np.array([2.0, 0, 0]), 0.01 * np.eye(3), np.array([0.9, 0.1])),)
        odo = Odometry(np.eye(4), 1e-4 * np.eye(6))
        frames.append(Frame(index=t, stamp=0.1 * t, odometry=odo, detections=dets))
    return frames


def test_update_is_forced_by_a_revisit_or_many_pending_factors() -> None:
    """A frame that re-observes a landmark after the odometry added ``update_on_revisit``
    times the detection's variance updates the back-end at once; so does a pending count
    reaching ``update_max_pending``."""
    # per frame the odometry adds 3e-4 m^2 + (2 m)^2 x 3e-4 rad^2 = 1.5e-3 m^2; trace R = 0.03:
    # from frame 4 to 30 that is 0.039, 1.3 times the detection's variance
    frames = _still_frames(40, {0, 1, 2, 3, 4, 30})
    classes = ("chair", "table")
    # the count rule keeps the object seen five times then missed 25 times as a landmark to
    # revisit; the existence rule (docs/design-existence.md) rightly discards it on a robot
    # that looks at it all along
    count = {"landmarks.rule": "count"}
    for ratio, expected in ((1.0, [30]), (1.25, [30]), (0, []), (1.4, [])):
        cfg = build_config(
            overrides={
                "backend.update_every": 1000,
                "backend.update_on_revisit": ratio,
                **count,
            }
        )
        assert _steps_with_update(Estimator(cfg, classes), frames) == expected, ratio
    cfg = build_config(overrides={"backend.update_every": 1000, "backend.update_max_pending": 10})
    est = Estimator(cfg, classes)
    updated = _steps_with_update(est, frames)
    assert updated and est.backend.num_pending() < 10
    out = est.finish()  # the pending rest is submitted and converged
    assert len(out.frames) == 40 and est.backend.num_pending() == 0


def _reference_hypotheses(strat, ctx, det, exclude):
    """One detection's hypotheses from the per-detection functions of ``core.crp``
    (DESIGN.md §2.2-§2.5), as the strategy scored them before it was vectorised."""
    from bpda_slam.core.crp import crp_log_prior, fixed_log_prior

    g = ctx.gate(det, exclude)
    log_sem = np.log(np.maximum(g.semantic, 1e-300))
    if strat.use_crp:
        log_prior = crp_log_prior(ctx.counts[g.indices], strat.alpha)
    else:
        log_prior = fixed_log_prior(len(g.indices), strat.fixed_null_weight)
    log_lik = np.concatenate((g.log_geometric + log_sem, (ctx.log_new_likelihood,)))
    t = strat._temper(log_prior, log_lik)  # core.crp.temper with the strategy's settings
    return g, log_sem, log_prior, log_lik, t


@pytest.mark.parametrize(
    ("strategy", "overrides"),
    [
        ("bpda-gmm", []),
        ("bpda-gmm", ["frontend.use_crp=false"]),
        ("bpda-gmm", ["tempering.ambiguity_entropy=0.2"]),  # tempering on many detections
        ("pda-fixed", []),
        ("maxmix-fixed", []),
    ],
)
def test_frame_scoring_equals_the_per_detection_reference(
    strategy: str, overrides: list[str]
) -> None:
    """The vectorised scorer gives, for every detection of every frame of a run (and for a
    detection scored again without its dominant landmark), what the per-detection CRP and
    tempering functions give (DESIGN.md §2.2-§2.5)."""
    ds = open_dataset("sim:aliased?frames=80&seed=2")
    est = Estimator(build_config(strategy=strategy, overrides=overrides), ds.class_names, ds.sensor)
    strat = est.strategy
    frame_scorer = strat.score_frame
    seen = {"detections": 0, "ambiguous": 0, "tempered": 0, "multi": 0, "excluded": 0}

    def check(ctx, det, a, exclude) -> None:
        g, log_sem, log_prior, log_lik, t = _reference_hypotheses(strat, ctx, det, exclude)
        seen["detections"] += 1
        seen["ambiguous"] += a.ambiguous
        seen["tempered"] += a.tempered
        seen["multi"] += len(a.cand) >= 2
        assert (a.ambiguous, a.tempered, a.alpha_t) == (t.ambiguous, t.tempered, t.alpha_t)
        assert a.entropy == pytest.approx(t.entropy, abs=1e-12)
        np.testing.assert_array_equal(a.cand, g.indices)
        for got, want in (
            (a.d2, g.d2),
            (a.log_geo, g.log_geometric),
            (a.log_sem, log_sem),
            (a.log_prior, log_prior),
            (a.log_lik, log_lik),
            (a.posterior, t.posterior),
            (a.weights, t.weights),
        ):
            np.testing.assert_allclose(got, want, atol=1e-12)

    def checked(ctx, dets, excludes=None):
        fast = frame_scorer(ctx, dets, excludes)
        for i, (a, det) in enumerate(zip(fast, dets, strict=True)):
            check(ctx, det, a, set() if excludes is None else excludes[i])
            if excludes is None and len(a.cand) and i % 3 == 0:  # again, without its best
                ex = {int(a.cand[int(np.argmax(a.weights[:-1]))])}
                check(ctx, det, strat.score(ctx, det, ex), ex)
                seen["excluded"] += 1
        return fast

    strat.score_frame = checked
    for frame in ds:
        est.step(frame)
    assert seen["detections"] > 300 and seen["multi"] > 0 and seen["excluded"] > 50
    if "tempering.ambiguity_entropy=0.2" in overrides:
        assert seen["ambiguous"] > 0 and seen["tempered"] > 0


def test_relative_pose_uncertainty_widens_only_old_landmarks(small) -> None:
    """``frontend.relative_pose_uncertainty``: a landmark's gate covariance gains the
    odometry's uncertainty since it was last seen (core/relative_uncertainty.py), times
    ``relative_pose_scale``: nothing for one seen in the last frame, more for older ones."""
    cfg = build_config(
        overrides=["frontend.relative_pose_uncertainty=true", "frontend.relative_pose_scale=4"]
    )
    est = Estimator(cfg, small.class_names, small.sensor)
    for frame in list(small)[:100]:
        est.step(frame)
    m = est.map
    ids = m.active_ids()
    zw = m.mean[ids[:1]]
    radii = np.ones(1)
    covs, wide = est._relative_gate_covs(zw, radii)
    extra = np.trace(covs[ids] - m.cov[ids], axis1=1, axis2=2)
    recent = m.last_seen[ids] == est._last_frame
    assert recent.any() and (~recent).any()
    np.testing.assert_allclose(extra[recent], 0.0, atol=1e-12)
    age = est._last_frame - m.last_seen[ids]
    assert np.all(extra[~recent] > 0)
    oldest, newest = int(np.argmax(age)), int(np.argmin(np.where(recent, np.inf, age)))
    assert extra[oldest] > extra[newest]
    assert wide[0] >= radii[0]
    # the scale multiplies the odometry covariance
    est1 = Estimator(
        build_config(overrides=["frontend.relative_pose_uncertainty=true"]),
        small.class_names,
        small.sensor,
    )
    for frame in list(small)[:100]:
        est1.step(frame)
    covs1, _ = est1._relative_gate_covs(zw, radii)
    old = ids[~recent][:3]
    np.testing.assert_allclose(
        covs[old] - m.cov[old], 4 * (covs1[old] - est1.map.cov[old]), rtol=1e-6
    )
    out = run(small, cfg)
    assert out.metrics["association_accuracy"] > 0.9


def test_run_collects_garbage_less_often_and_restores_the_thresholds(small) -> None:
    """``run`` raises the collector's first threshold while it runs (core.pipeline's
    long_lived_heap) and restores the caller's thresholds afterwards, also after overlapping
    runs."""
    import gc

    from bpda_slam.core import pipeline as run_module

    before = gc.get_threshold()
    seen: list[tuple[int, int, int]] = []

    class Probe:
        def on_start(self, dataset, config) -> None:
            seen.append(gc.get_threshold())

        def on_step(self, result) -> None:
            pass

        def on_finish(self, summary) -> None:
            pass

    try:
        with run_module.long_lived_heap():  # an overlapping run
            run(small, build_config(), [Probe()])
            assert gc.get_threshold()[0] == max(run_module.RUN_GC_THRESHOLD0, before[0])
        assert seen[0][0] == max(run_module.RUN_GC_THRESHOLD0, before[0])
        assert seen[0][1:] == before[1:]
    finally:
        assert gc.get_threshold() == before


def test_oracle_starts_a_landmark_at_every_first_sighting() -> None:
    """A first sighting of an object goes to a new landmark even when another landmark passes
    its gate (dense same-class objects): no landmark holds detections of two objects, and no
    object's detections are spread over two landmarks unless one was discarded."""
    from collections import defaultdict

    from bpda_slam.core.estimator import Estimator
    from bpda_slam.core.pipeline import run_pipeline
    from bpda_slam.datasets.registry import open_dataset

    ds = open_dataset("sim:large?frames=150", seed=1)
    est = Estimator(build_config(strategy="oracle"), ds.class_names, ds.sensor)
    run_pipeline(ds, est, [])
    objects: dict[int, set[int]] = defaultdict(set)
    checked = 0
    for f in ds:
        for i, d in enumerate(f.detections):
            j = est.assignment.get((f.index, i))
            if j is not None and d.gt_landmark is not None:
                objects[j].add(int(d.gt_landmark))
                checked += 1
    assert checked > 1000
    mixed = {j: g for j, g in objects.items() if len(g) > 1}
    assert not mixed, f"landmarks holding two objects: {dict(list(mixed.items())[:5])}"
