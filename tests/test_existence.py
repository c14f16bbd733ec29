"""Landmark existence (docs/design-existence.md, the new DESIGN.md §2.7): the log-odds update,
confirmation and discard, and the sensor statistics learned from a run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bpda_slam.app.run import build_config, run
from bpda_slam.core.config import ConfigError, apply_overrides, load_config
from bpda_slam.core.estimator import Estimator
from bpda_slam.core.existence import (
    ConfirmationRule,
    ExistencePriors,
    ObservedSensor,
    SensorStatistics,
    frame_log_likelihood_ratio,
    logit,
    probability,
    visible_volume,
)
from bpda_slam.core.landmarks import CONFIRMED, DISCARDED, TENTATIVE, LandmarkMap
from bpda_slam.core.types import ExistenceEvent, LandmarkStatus, SensorModel
from bpda_slam.datasets.registry import open_dataset

# A detection's log-likelihood under its landmark and the log clutter density it is compared
# with: log(P_D L / kappa) = log P_D + 5 per consistent sighting.
LOG_LIK, LOG_KAPPA = 1.0, -4.0


def _stats(p_d: float, birth: float = 0.1, clutter: float = 1.0) -> SensorStatistics:
    """Statistics whose P_D and rates sit at the given values (strong priors, no data)."""
    priors = ExistencePriors(
        pd_mean=p_d, pd_strength=1e9, clutter_rate=clutter, birth_rate=birth, rate_frames=1e9
    )
    return SensorStatistics(2, priors)


def _map(rule: ConfirmationRule = ConfirmationRule.EXISTENCE, **kw: float) -> LandmarkMap:
    return LandmarkMap(
        2,
        a0=0.5,
        min_observations=3,
        tentative_timeout=10,
        rule=rule,
        log_odds_confirm=logit(kw.get("p_confirm", 0.999)),
        log_odds_discard=logit(kw.get("p_discard", 0.05)),
        min_sightings=int(kw.get("min_sightings", 3)),
    )


def _drive(
    m: LandmarkMap,
    stats: SensorStatistics,
    hits: set[int],
    frames: int,
    w: float = 1.0,
    log_kappa: float = LOG_KAPPA,
):
    """Birth at frame 0, a detection at the frames in ``hits``, every frame predicted visible
    (no sensor model). Returns the landmark id and the frames it was confirmed / doomed."""
    zw, Rw, s = np.zeros(3), 0.01 * np.eye(3), np.array([0.9, 0.1])
    j = m.birth(zw, Rw, s, 0, 0, stats.birth_log_odds())
    log_clutter = np.full(2, log_kappa)
    confirmed_at = doomed_at = None
    for f in range(1, frames):
        if f in hits:
            m.update(j, zw, np.linalg.inv(Rw), s, w, f, 0, LOG_LIK, 0)
        m.flush()
        conf, doomed = m.update_existence(f, np.eye(4), None, stats, log_clutter)
        if j in conf and confirmed_at is None:
            confirmed_at = f
        if j in doomed and doomed_at is None:
            doomed_at = f
            m.discard(j)
            break
    return j, confirmed_at, doomed_at


def test_log_likelihood_ratio_of_a_hit_and_a_miss() -> None:
    p_d = 0.8
    miss = frame_log_likelihood_ratio(np.zeros(0), np.zeros(0), np.zeros(0), p_d)
    assert miss == pytest.approx(math.log(0.2))
    hit = frame_log_likelihood_ratio(
        np.array([1.0]), np.array([LOG_LIK]), np.array([LOG_KAPPA]), p_d
    )
    assert hit == pytest.approx(math.log(p_d) + LOG_LIK - LOG_KAPPA)
    # a weak sighting (weight 0.1) adds little: mostly a miss
    weak = frame_log_likelihood_ratio(
        np.array([0.1]), np.array([LOG_LIK]), np.array([LOG_KAPPA]), p_d
    )
    assert weak == pytest.approx(0.1 * hit + 0.9 * miss)
    # an inconsistent sighting (far from the landmark: low likelihood) lowers the odds
    far = frame_log_likelihood_ratio(np.array([1.0]), np.array([-8.0]), np.array([LOG_KAPPA]), p_d)
    assert far < 0
    # weights of one frame are one object's: they are scaled to sum at most 1
    two = frame_log_likelihood_ratio(
        np.array([1.0, 1.0]), np.array([LOG_LIK] * 2), np.array([LOG_KAPPA] * 2), p_d
    )
    assert two == pytest.approx(hit)
    assert frame_log_likelihood_ratio(
        np.array([1.0]), np.array([LOG_LIK]), np.array([LOG_KAPPA]), p_d, max_hit=2.0
    ) == pytest.approx(2.0)


def test_clutter_seen_three_times_but_missed_is_discarded() -> None:
    """A blob seen in 3 frames (birth and two more, at full weight) while a real object of
    P_D 0.8 would have been seen in most of the 10: the count rule confirms it, the existence
    rule discards it."""
    hits = {2, 5}
    m = _map()
    j, confirmed, doomed = _drive(m, _stats(0.8, birth=1.0, clutter=1.0), hits, 30)
    assert confirmed is None and doomed is not None and m.status[j] == DISCARDED
    assert m.sightings[j] == 3

    count = _map(ConfirmationRule.COUNT)
    zw, Rw, s = np.zeros(3), 0.01 * np.eye(3), np.array([0.9, 0.1])
    k = count.birth(zw, Rw, s, 0, 0)
    for f in sorted(hits):
        count.update(k, zw, np.linalg.inv(Rw), s, 1.0, f, 0)
    assert count.confirm_ready() == [k]  # soft count 3: the old rule takes the blob


def test_sparse_true_object_with_consistent_sightings_is_confirmed() -> None:
    """P_D 0.15 (Victoria Park's trees): three sightings 7 frames apart at weight 0.99 are
    confirmed (sparse clutter: a consistent sighting is strong evidence, a miss weak); the count
    rule's soft count (2.98) never reaches 3 and its timeout discards it."""
    hits = {7, 14}
    m = _map()
    stats = _stats(0.15, birth=0.1, clutter=0.1)
    j, confirmed, doomed = _drive(m, stats, hits, 20, w=0.99, log_kappa=-7.0)
    assert confirmed == 14 and doomed is None and m.status[j] == CONFIRMED
    assert probability(m.log_odds[j]) >= 0.999

    count = _map(ConfirmationRule.COUNT)
    zw, Rw, s = np.zeros(3), 0.01 * np.eye(3), np.array([0.9, 0.1])
    k = count.birth(zw, Rw, s, 0, 0)
    expired_at = None
    for f in range(1, 20):
        if f in hits:
            count.update(k, zw, np.linalg.inv(Rw), s, 0.99, f, 0)
        count.flush()
        assert count.confirm_ready() == []
        if count.age_tentative(f, np.eye(4), None) == [k]:
            expired_at = f
            break
    assert expired_at == 11  # the timeout of 10 visible frames


def test_min_sightings_holds_back_a_strong_pair() -> None:
    """Two very consistent sightings pass p_confirm but not the minimum of three frames."""
    m = _map(min_sightings=3, p_confirm=0.99)
    j, confirmed, _ = _drive(m, _stats(0.9, birth=1.0, clutter=1.0), {1}, 2)
    assert confirmed is None and m.status[j] == TENTATIVE
    assert probability(m.log_odds[j]) > 0.99
    m2 = _map(min_sightings=2, p_confirm=0.99)
    _, confirmed2, _ = _drive(m2, _stats(0.9, birth=1.0, clutter=1.0), {1}, 2)
    assert confirmed2 == 1


def test_merge_adds_the_sightings_evidence_once() -> None:
    m = _map(min_sightings=2)
    stats = _stats(0.5, birth=1.0, clutter=1.0)
    zw, Rw, s = np.zeros(3), 0.01 * np.eye(3), np.array([0.9, 0.1])
    a = m.birth(zw, Rw, s, 0, 0, stats.birth_log_odds())
    b = m.birth(zw + 0.01, Rw, s, 0, 1, stats.birth_log_odds())
    m.update(b, zw, np.linalg.inv(Rw), s, 1.0, 1, 0, LOG_LIK, 0)
    m.flush()
    m.update_existence(1, np.eye(4), None, stats, np.full(2, LOG_KAPPA))
    before = float(m.log_odds[a])
    m.merge(b, a)
    assert m.log_odds[a] == pytest.approx(before + m.hit_evidence[b])
    assert m.sightings[a] == 3 and m.status[a] == TENTATIVE and m.status[b] == DISCARDED


def test_sensor_statistics_posteriors() -> None:
    st = SensorStatistics(2, ExistencePriors(pd_mean=0.5, pd_strength=2, pd_class_strength=0))
    assert st.p_detect_global() == pytest.approx(0.5)
    st.add_visible(
        np.array([0] * 90 + [1] * 10), np.array([1.0] * 72 + [0.0] * 18 + [1.0] * 2 + [0.0] * 8)
    )
    assert st.p_detect_global() == pytest.approx((1 + 74) / (2 + 100))
    assert st.p_detect()[0] == pytest.approx(0.8) and st.p_detect()[1] == pytest.approx(0.2)
    for _ in range(90):
        st.add_frame()
    st.add_clutter(np.zeros(180, dtype=np.int64))
    assert st.clutter_rate() == pytest.approx((1.0 * 10 + 180) / 100)
    share = st.clutter_class_share()
    assert share.sum() == pytest.approx(1.0) and share[0] > 0.9


def test_observed_sensor_and_volume() -> None:
    obs = ObservedSensor()
    assert obs.model() is None
    obs.add(np.array([[10.0, 0.0, 0.0], [5.0, 5.0, 0.0], [3.0, -1.0, 0.0]]))
    model = obs.model()
    assert model is not None and model.max_range == pytest.approx(10.0)
    assert model.horizontal_fov_deg == pytest.approx(90.0, abs=1e-3)
    assert visible_volume(SensorModel(max_range=2.0, horizontal_fov_deg=360.0), 1.0) == (
        pytest.approx(math.pi * 4.0)
    )


def test_config_rule_and_thresholds() -> None:
    cfg = load_config()
    assert cfg.landmarks.rule is ConfirmationRule.EXISTENCE
    assert apply_overrides(cfg, ["landmarks.rule=count"]).landmarks.rule is ConfirmationRule.COUNT
    with pytest.raises(ConfigError):
        apply_overrides(cfg, ["landmarks.p_discard=0.999", "landmarks.p_confirm=0.99"])


def _true_p_detect(ds) -> float:
    """The simulator's detection probability over the frames in which a landmark is visible:
    true detections over visible (landmark, frame) pairs."""
    log = ds.frames.log
    pos = np.array([g.position for g in ds.ground_truth_landmarks])
    visible = 0
    for T in log.T_world_body:
        p_body = (pos - T[:3, 3]) @ T[:3, :3]
        visible += int(ds.sensor.visible(p_body).sum())
    return float(np.sum(log.det_gt >= 0)) / visible


def test_learned_p_detect_and_clutter_rate_match_the_simulator() -> None:
    ds = open_dataset("sim:office?frames=500&seed=3&fp_rate=1.0")
    est = Estimator(build_config(), ds.class_names, ds.sensor)
    for frame in ds:
        est.step(frame)
    st = est.sensor_stats
    assert st.pd_frames.sum() > 2000
    assert st.p_detect_global() == pytest.approx(_true_p_detect(ds), abs=0.05)
    assert st.clutter_rate() == pytest.approx(1.0, abs=0.25)
    rep = est.existence_report()
    assert rep["rule"] == "existence" and rep["visibility"] == "sensor metadata"


def test_existence_keeps_phantoms_out_where_the_count_rule_does_not() -> None:
    """sim:phantoms (transient false positives near real detections), 300 frames: the
    existence rule's map is at least as precise and as complete as the count rule's."""
    ds = open_dataset("sim:phantoms?frames=300&seed=1")
    new = run(ds, build_config()).metrics
    old = run(ds, build_config(overrides=["landmarks.rule=count"])).metrics
    assert new["confirmation_rule"] == "existence" and old["confirmation_rule"] == "count"
    assert new["landmark_precision"] >= old["landmark_precision"] - 1e-9, (new, old)
    assert new["landmark_f1"] >= old["landmark_f1"] - 1e-9, (new, old)
    assert new["duplicate_landmarks"] <= old["duplicate_landmarks"]


def test_step_results_explain_every_confirmation_and_discard() -> None:
    """Every tentative landmark's existence changes come with the step (StepResult.existence):
    they start at its birth prior, add up to its log-odds, and the update that confirmed it
    is at or above logit(p_confirm), the one that discarded it (the id removed in that step)
    at or below logit(p_discard); the count rule reports none."""
    ds = open_dataset("sim:phantoms?frames=150&seed=2")
    cfg = build_config()
    lm = cfg.landmarks
    est = Estimator(cfg, ds.class_names, ds.sensor)
    by_lm: dict[int, list] = {}
    confirmed_at: dict[int, int] = {}
    discarded_at: dict[int, int] = {}
    stats = []
    for frame in ds:
        res = est.step(frame)
        stats.append(res.sensor_statistics)
        for u in res.existence:
            assert u.frame == frame.index
            by_lm.setdefault(u.landmark, []).append(u)
        for st in res.landmarks_changed:
            if st.status is LandmarkStatus.CONFIRMED and st.id not in confirmed_at:
                confirmed_at[st.id] = frame.index
        for j in res.landmarks_removed:
            if j in by_lm and by_lm[j][-1].status is LandmarkStatus.DISCARDED:
                discarded_at[j] = frame.index
    assert len(confirmed_at) > 20 and len(discarded_at) > 20
    for j, ups in by_lm.items():
        assert ups[0].event is ExistenceEvent.BIRTH and ups[0].delta == ups[0].log_odds
        total = np.cumsum([u.delta for u in ups])
        np.testing.assert_allclose(total, [u.log_odds for u in ups], rtol=1e-9, atol=1e-9)
        assert all(u.status is LandmarkStatus.TENTATIVE for u in ups[:-1]), j
        assert math.isclose(ups[-1].log_odds, float(est.map.log_odds[j]), abs_tol=1e-9)
        misses = [u for u in ups if u.event is ExistenceEvent.MISS]
        assert all(u.delta < 0 and u.weight == 0.0 for u in misses)
        last = ups[-1]
        if last.status is LandmarkStatus.CONFIRMED:
            assert confirmed_at.get(j) == last.frame
            assert last.log_odds >= logit(lm.p_confirm) - 1e-12
            sightings = sum(u.event is not ExistenceEvent.MISS for u in ups)
            assert sightings >= lm.min_sightings
        elif last.status is LandmarkStatus.DISCARDED:
            assert discarded_at.get(j) == last.frame
            assert last.log_odds <= logit(lm.p_discard) + 1e-12
    # every confirmation of a landmark born tentative is explained by one of its updates
    born_tentative = {j for j, ups in by_lm.items()}
    for j, t in confirmed_at.items():
        if j in born_tentative:
            assert by_lm[j][-1].status is LandmarkStatus.CONFIRMED and by_lm[j][-1].frame == t
    assert all(s is not None and 0.0 < s.p_detect < 1.0 for s in stats)
    assert stats[-1].p_detect_by_class.shape == (len(ds.class_names),)
    count = Estimator(build_config(overrides=["landmarks.rule=count"]), ds.class_names, ds.sensor)
    res = [count.step(f) for f in list(ds)[:30]]
    assert all(r.existence == () and r.sensor_statistics is None for r in res)
