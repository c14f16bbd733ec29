"""iSAM2 back-end (DESIGN.md §3): incremental solution against batch Levenberg-Marquardt,
the null component against a wrong association, decoupling, landmark removal and recovery
from an indeterminate update."""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from bpda_slam.core.backend import Backend, BackendError
from bpda_slam.core.config import BackendConfig
from bpda_slam.core.factors import (
    DetectionFactor,
    MixtureComponent,
    component_constant,
    detection_table,
    max_mixture_factor,
    mixture_costs,
    semantic_components,
    table_costs,
)
from bpda_slam.core.geometry import T_inv, T_planar, transform_points
from bpda_slam.core.types import Odometry

Q_ODOM = np.diag([1e-4, 1e-4, 1e-4, 2.5e-3, 2.5e-3, 2.5e-3])  # rx ry rz tx ty tz
R_DET = 0.05**2 * np.eye(3)
PRIOR_SIGMAS = np.array([1e-3] * 6)


@dataclass
class Problem:
    """A square trajectory with noisy odometry and a few landmarks seen from several poses."""

    T_gt: list[np.ndarray]
    odometry: list[Odometry | None]
    T_dr: list[np.ndarray]  # dead reckoning from the first pose
    landmarks: dict[int, np.ndarray]
    # (frame, detection index, landmark, body-frame z)
    observations: list[tuple[int, int, int, np.ndarray]] = field(default_factory=list)


def square_problem(seed: int = 0, per_side: int = 4, side: float = 4.0) -> Problem:
    rng = np.random.default_rng(seed)
    T_gt = []
    for k in range(4):
        th = k * np.pi / 2
        cx, cy = [(0.0, 0.0), (side, 0.0), (side, side), (0.0, side)][k]
        for i in range(per_side):
            u = side * i / per_side
            T_gt.append(T_planar(cx + u * np.cos(th), cy + u * np.sin(th), th))
    landmarks = {
        1: np.array([2.0, -1.5, 0.3]),
        2: np.array([5.5, 2.0, 0.5]),
        3: np.array([2.0, 5.5, 0.2]),
        4: np.array([-1.5, 2.0, 0.4]),
        5: np.array([2.0, 2.0, 1.0]),
    }
    sq = np.sqrt(np.diag(Q_ODOM))
    odometry: list[Odometry | None] = [None]
    T_dr = [T_gt[0]]
    for t in range(1, len(T_gt)):
        delta = T_inv(T_gt[t - 1]) @ T_gt[t] @ gtsam.Pose3.Expmap(rng.normal(0, sq)).matrix()
        odometry.append(Odometry(delta, Q_ODOM))
        T_dr.append(T_dr[-1] @ delta)
    problem = Problem(T_gt, odometry, T_dr, landmarks)
    for t, T in enumerate(T_gt):
        i = 0
        for j, p in landmarks.items():
            z = transform_points(T_inv(T), p)
            if np.linalg.norm(z) < 4.5:
                problem.observations.append((t, i, j, z + rng.normal(0, 0.05, 3)))
                i += 1
    return problem


def run_backend(
    problem: Problem,
    backend: Backend,
    decouple: bool = False,
    extra: dict[int, list[tuple[int, np.ndarray, list[tuple[int, float]], float | None]]]
    | None = None,
) -> Backend:
    """Feed the problem frame by frame (update after each), then finalize. ``extra`` maps a
    frame to additional detections ``(index, z, components, null_weight)``."""
    extra = extra or {}
    for t in range(len(problem.T_gt)):
        backend.add_pose(t, problem.T_dr[t], problem.odometry[t])
        for ft, i, j, z in problem.observations:
            if ft != t:
                continue
            if j not in backend.landmark_ids():
                backend.add_landmark(j, transform_points(problem.T_dr[t], z))
            backend.add_semantic_factor(t, i, z, R_DET, [(j, 0.9)], 0.1, decouple)
        for i, z, comps, null_w in extra.get(t, []):
            backend.add_semantic_factor(t, i, z, R_DET, comps, null_w, decouple)
        backend.update()
    backend.finalize()
    return backend


def batch_lm(
    problem: Problem,
    extra: list[tuple[int, np.ndarray, list[MixtureComponent]]] = (),
    decouple: bool = False,
    initial: gtsam.Values | None = None,
) -> gtsam.Values:
    """The same problem built independently and solved by batch Levenberg-Marquardt.

    It starts from the ground truth (or ``initial``): max-mixture problems have several local
    optima, and from dead reckoning LM can settle in one where drifted detections took their
    null component, with higher error than the incremental solution that tracked them."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    graph.add(
        gtsam.PriorFactorPose3(
            X(0), gtsam.Pose3(problem.T_dr[0]), gtsam.noiseModel.Diagonal.Sigmas(PRIOR_SIGMAS)
        )
    )
    for t, T in enumerate(problem.T_gt):
        values.insert(X(t), gtsam.Pose3(T))
        if t:
            graph.add(
                gtsam.BetweenFactorPose3(
                    X(t - 1),
                    X(t),
                    gtsam.Pose3(problem.odometry[t].T_prev_curr),
                    gtsam.noiseModel.Gaussian.Covariance(Q_ODOM),
                )
            )
    for j, p in problem.landmarks.items():
        if any(jj == j for _, _, jj, _ in problem.observations):
            values.insert(L(j), p)
    for t, _, j, z in problem.observations:
        comps = semantic_components([(j, 0.9)], R_DET, 0.1, 30.0, 0.01)
        graph.add(max_mixture_factor(t, z, comps, decouple_pose=decouple)[0])
    for t, z, comps in extra:
        graph.add(max_mixture_factor(t, z, comps)[0])
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(200)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial or values, params).optimize()


def assert_matches(backend: Backend, values: gtsam.Values, atol: float = 1e-5) -> None:
    frames, T = backend.trajectory()
    for f, T_f in zip(frames, T, strict=True):
        np.testing.assert_allclose(T_f, values.atPose3(X(int(f))).matrix(), atol=atol)
    for j in backend.landmark_ids():
        np.testing.assert_allclose(backend.landmark(j), values.atPoint3(L(j)), atol=atol)


def max_deviation(backend: Backend, other: Backend) -> float:
    _, T_a = backend.trajectory()
    _, T_b = other.trajectory()
    ids = backend.landmark_ids()
    return max(
        float(np.abs(T_a - T_b).max()),
        float(np.abs(backend.landmarks(ids) - other.landmarks(ids)).max()),
    )


# ---------------------------------------------------------------------- solving
def test_incremental_matches_batch_levenberg_marquardt() -> None:
    problem = square_problem()
    backend = run_backend(problem, Backend())
    assert backend.recoveries == 0
    assert backend.landmark_ids() == [1, 2, 3, 4, 5]
    assert len(backend.update_ms) == len(problem.T_gt)  # finalize adds none: nothing pending
    assert_matches(backend, batch_lm(problem), atol=1e-5)
    # and the solution is a SLAM solution: better than dead reckoning
    _, T = backend.trajectory()
    err = np.linalg.norm(T[:, :3, 3] - np.array(problem.T_gt)[:, :3, 3], axis=1).max()
    err_dr = np.linalg.norm(
        np.array(problem.T_dr)[:, :3, 3] - np.array(problem.T_gt)[:, :3, 3], axis=1
    ).max()
    assert err < err_dr


def test_wrong_association_with_null_component_does_not_pull() -> None:
    problem = square_problem(seed=1)
    t = 9  # frame 9 sees landmark 3; its detection is given to landmark 2 with a low weight
    j_seen, j_wrong = 3, 2
    z = transform_points(T_inv(problem.T_gt[t]), problem.landmarks[j_seen])
    clean = run_backend(problem, Backend())
    wrong = run_backend(problem, Backend(), extra={t: [(99, z, [(j_wrong, 0.1)], 0.9)]})
    assert max_deviation(wrong, clean) < 5e-3
    # the null component is what protects: the same factor without it pulls by decimetres
    pulled = run_backend(problem, Backend(), extra={t: [(99, z, [(j_wrong, 0.1)], None)]})
    assert max_deviation(pulled, clean) > 0.1
    # and the batch solution agrees on the protected problem
    comps = semantic_components([(j_wrong, 0.1)], R_DET, 0.9, 30.0, 0.01)
    assert_matches(wrong, batch_lm(problem, extra=[(t, z, comps)]), atol=1e-5)


def test_decoupled_factors_leave_dead_reckoning_trajectory() -> None:
    problem = square_problem(seed=2)
    backend = run_backend(problem, Backend(), decouple=True)
    _, T = backend.trajectory()
    np.testing.assert_allclose(T, np.array(problem.T_dr), atol=1e-9)
    # Landmarks are still refined with the poses held: each is the information-weighted mean
    # of its detections seen from the dead-reckoning poses, weight 1 where the detection's
    # dominant component wins and 1/30^2 where its null component does. (Dead reckoning
    # drifts, so late detections go to null: a different max-mixture optimum than the one
    # batch LM reaches from the all-dominant start, with lower error.)
    est = backend.isam.calculateEstimate()
    specs = {
        (s.frame, s.detection_index): s
        for s in map(backend.semantic_factor, backend.detection_handles().values())
    }
    n_null = 0
    for j in backend.landmark_ids():
        pts, w = [], []
        for t, i, jj, z in problem.observations:
            if jj == j:
                null_wins = specs[(t, i)].state.winner(est) == 1
                n_null += null_wins
                pts.append(transform_points(problem.T_dr[t], z))
                w.append(1.0 / 900.0 if null_wins else 1.0)
        expected = np.average(pts, axis=0, weights=w)
        np.testing.assert_allclose(backend.landmark(j), expected, atol=1e-6)
    assert n_null > 0
    # and it is a stationary point of the independently built decoupled problem
    assert_matches(backend, batch_lm(problem, decouple=True, initial=est), atol=1e-6)


def test_finalize_converges_and_is_idempotent() -> None:
    problem = square_problem(seed=3)
    backend = run_backend(problem, Backend(final_max_iterations=20, final_tolerance=1e-9))
    assert backend.finalize() == 1  # already converged: one iteration shows no change


def test_batch_final_iterations_equal_rebuilding_isam2_and_the_backend_goes_on() -> None:
    """finalize()'s Gauss-Newton outside iSAM2 gives what rebuilding iSAM2 at every
    iteration gives (the fallback for an indeterminate system); afterwards the back-end
    takes new poses and factors as before (iSAM2 rebuilt at the final estimate first)."""
    problem = square_problem(seed=5)
    fast = run_backend(problem, Backend())
    slow = Backend()

    def indeterminate() -> int:
        raise RuntimeError("the linear system is indeterminate (forced by the test)")

    slow._batch_iterations = indeterminate  # type: ignore[method-assign]
    run_backend(problem, slow)
    f_frames, f_T = fast.trajectory()
    s_frames, s_T = slow.trajectory()
    assert np.array_equal(f_frames, s_frames)
    np.testing.assert_allclose(f_T, s_T, atol=1e-10)
    ids = fast.landmark_ids()
    np.testing.assert_allclose(fast.landmarks(ids), slow.landmarks(ids), atol=1e-10)
    for t in f_frames[::5]:
        np.testing.assert_allclose(fast.pose(int(t)), slow.pose(int(t)), atol=1e-10)
    # the estimate differs from the online one (the final iterations did something)
    online = gtsam.utilities.extractPose3(fast._isam.calculateEstimate())
    assert np.max(np.abs(online[:, 9:] - f_T[:, :3, 3])) > 1e-8
    # and the back-end continues: one more pose observing a known landmark
    t = len(problem.T_gt)
    j = ids[0]
    T_next = problem.T_dr[-1]
    for b in (fast, slow):
        b.add_pose(t, T_next, problem.odometry[-1])
        z = transform_points(np.linalg.inv(b.pose(t - 1)), b.landmark(j))
        b.add_semantic_factor(t, 0, z, R_DET, [(j, 0.9)], 0.1)
        b.update()
        b.finalize()
    np.testing.assert_allclose(fast.trajectory()[1], slow.trajectory()[1], atol=1e-9)


# ---------------------------------------------------------------------- removal
def _live_keys(backend: Backend) -> set[int]:
    graph = backend.isam.getFactorsUnsafe()
    keys: set[int] = set()
    for i in range(graph.size()):
        if graph.exists(i):
            keys.update(graph.at(i).keys())
    return keys


def test_remove_landmark_removes_factors_and_variable() -> None:
    problem = square_problem(seed=4)
    backend = Backend()
    # detections of landmark 5 that list landmark 1 as a second hypothesis, at frames 2 and 6
    extra = {}
    for t in (2, 6):
        z = transform_points(T_inv(problem.T_gt[t]), problem.landmarks[5]) + 0.01
        extra[t] = [(50 + t, z, [(5, 0.7), (1, 0.2)], 0.1)]
    run_backend(problem, backend, extra=extra)
    dominant_1 = sorted((t, i) for t, i, j, _ in problem.observations if j == 1)
    secondary = [backend.detection_handles()[(t, 50 + t)] for t in (2, 6)]
    n_before = backend.num_factors()

    rejected = backend.remove_landmark(1)
    assert sorted(rejected) == dominant_1
    assert 1 not in backend.landmark_ids()
    with pytest.raises(BackendError):
        backend.add_landmark(1, np.zeros(3))  # removal still pending
    backend.update()

    assert not backend.isam.valueExists(L(1))
    assert L(1) not in _live_keys(backend)
    assert backend.num_factors() == n_before - len(dominant_1)
    for h in secondary:  # rebuilt without landmark 1, null still on the dominant landmark 5
        spec = backend.semantic_factor(h)
        assert spec.candidates == ((5, 0.7),)
        assert spec.state.keys == [X(spec.frame), L(5)]
    assert all(k not in backend.detection_handles() for k in dominant_1)
    backend.finalize()
    # the rest still solves: the batch solution of what remains
    batch = gtsam.LevenbergMarquardtOptimizer(
        backend.factor_graph(), backend.isam.calculateEstimate()
    ).optimize()
    assert_matches(backend, batch, atol=1e-5)
    with pytest.raises(BackendError):
        backend.remove_landmark(1)


def test_landmark_losing_its_last_factor_waits_and_returns() -> None:
    """A landmark whose only factor goes with another landmark leaves iSAM2 (GTSAM drops the
    variable) but keeps its estimate, and re-enters with its next factor."""
    problem = square_problem(seed=5)
    backend = Backend()
    for t in range(4):
        backend.add_pose(t, problem.T_dr[t], problem.odometry[t])
    p_a, p_d = np.array([1.0, 2.0, 0.0]), np.array([2.0, -1.0, 0.5])
    backend.add_landmark(10, p_a)
    backend.add_landmark(11, p_d)
    for t in range(3):  # landmark 10 seen three times
        backend.add_semantic_factor(
            t, 0, transform_points(T_inv(problem.T_dr[t]), p_a), R_DET, [(10, 0.9)], 0.1
        )
    # landmark 11's only factor: 10 dominant, 11 second, the measurement fits 11 (11 wins)
    z_d = transform_points(T_inv(problem.T_dr[3]), p_d)
    backend.add_semantic_factor(3, 0, z_d, R_DET, [(10, 0.6), (11, 0.3)], 0.1)
    backend.update()
    assert backend.recoveries == 0
    p_11 = backend.landmark(11)
    assert backend.remove_landmark(10) == [(0, 0), (1, 0), (2, 0), (3, 0)]
    backend.update()
    assert backend.landmark_ids() == [11]
    assert not backend.isam.valueExists(L(11))
    np.testing.assert_allclose(backend.landmark(11), p_11)
    np.testing.assert_allclose(backend.landmarks([11]), [p_11])
    backend.add_pose(4, problem.T_dr[4], problem.odometry[4])
    backend.add_semantic_factor(
        4, 0, transform_points(T_inv(problem.T_dr[4]), p_d), R_DET, [(11, 0.9)], 0.1
    )
    backend.update()
    assert backend.isam.valueExists(L(11))
    np.testing.assert_allclose(backend.landmark(11), p_d, atol=1e-6)


def test_landmark_without_factor_is_held_back() -> None:
    backend = Backend()
    backend.add_pose(0, np.eye(4), None)
    backend.add_landmark(7, np.array([1.0, 2.0, 3.0]))
    backend.update()
    assert backend.recoveries == 0
    assert not backend.isam.valueExists(L(7))
    np.testing.assert_allclose(backend.landmark(7), [1.0, 2.0, 3.0])
    backend.remove_landmark(7)
    backend.update()
    assert backend.landmark_ids() == []


# ---------------------------------------------------------------------- recovery
def feed(backend: Backend, problem: Problem, frames: range) -> None:
    """Add the problem's frames (pose, landmarks at first sight, detections), update each."""
    for t in frames:
        backend.add_pose(t, problem.T_dr[t], problem.odometry[t])
        for ft, i, j, z in problem.observations:
            if ft == t:
                if j not in backend.landmark_ids():
                    backend.add_landmark(j, transform_points(problem.T_dr[t], z))
                backend.add_semantic_factor(t, i, z, R_DET, [(j, 0.9)], 0.1)
        backend.update()


def _add_losing_alternative(backend: Backend, problem: Problem, t: int):
    """A second detection of a landmark seen at frame ``t`` that lists a new landmark 20 as a
    (losing) alternative: landmark 20 has no other factor."""
    _, _, j, z = next(o for o in problem.observations if o[0] == t)
    backend.add_landmark(20, transform_points(problem.T_dr[t], z) + np.array([3.0, 0.0, 0.0]))
    backend.add_semantic_factor(t, 77, z, R_DET, [(j, 0.9), (20, 0.05)], 0.1)
    return j, z


@pytest.mark.parametrize("factorization", ["QR", "CHOLESKY"])
def test_zero_jacobian_landmark_recovers_with_custom_factors_in_isam2(factorization: str) -> None:
    """With the CustomFactor itself in iSAM2, a landmark whose only factor never lets it win
    has an all-zero Jacobian: GTSAM raises 'Indeterminate linear system ... near variable'
    (with QR from the back-substitution after the update; with Cholesky from
    the update itself). The back-end adds a weak prior on it, rebuilds iSAM2 (the failed
    object has lost part of its Bayes tree, or holds factors at slots it never reported) and
    carries on."""
    problem = square_problem(seed=6)
    backend = Backend(
        recovery_prior_sigma=10.0, linearize_in_python=False, factorization=factorization
    )
    n = len(problem.T_gt)
    half = n // 2
    feed(backend, problem, range(half))
    assert backend.recoveries == 0
    old_isam = backend.isam
    t_bad = half - 1
    j_bad, z_bad = _add_losing_alternative(backend, problem, t_bad)
    # GTSAM itself fails on this update (shown on a fresh iSAM2 with the same factors)
    est = backend.isam.calculateEstimate()
    bad = gtsam.Values(est)
    bad.insert(L(20), backend.landmark(20))
    with pytest.raises(RuntimeError, match=r"(?is)indetermina.*near variable"):
        gtsam.ISAM2().update(backend.factor_graph(), bad)

    backend.update()  # does not raise
    assert backend.recoveries == 1
    event = backend.recovery_events[0]
    assert (event.frame, event.key) == (t_bad, "l20")
    assert "winning component" in event.reason and "ndetermina" in event.reason
    assert backend.isam is not old_isam  # rebuilt
    # no duplicated or lost factors in the rebuilt iSAM2
    assert backend.isam.getFactorsUnsafe().nrFactors() == backend.num_factors()

    # the run continues, and later factor removals use the rebuilt slots
    feed(backend, problem, range(half, n))
    backend.remove_landmark(20)  # removes its recovery prior too
    backend.update()
    assert not backend.isam.valueExists(L(20))
    assert backend.isam.getFactorsUnsafe().nrFactors() == backend.num_factors()
    backend.finalize()
    assert backend.recoveries == 1
    # equal to the batch solution of the problem plus the extra detection, now without 20
    # (to iSAM2's relinearisation tolerance: with CustomFactors, finalize only iterates
    # isam.update(), which leaves O(threshold^2))
    comps = semantic_components([(j_bad, 0.9)], R_DET, 0.1, 30.0, 0.01)
    assert_matches(backend, batch_lm(problem, extra=[(t_bad, z_bad, comps)]), atol=3e-4)


def test_python_linearization_keeps_a_losing_landmark_out_of_isam2() -> None:
    """The same update with the default python linearisation: the linear factor involves
    only the winner's keys, so landmark 20 never enters iSAM2 and nothing is indeterminate."""
    problem = square_problem(seed=6)
    backend = Backend()
    half = len(problem.T_gt) // 2
    feed(backend, problem, range(half))
    _add_losing_alternative(backend, problem, half - 1)
    p20 = backend.landmark(20)
    backend.update()
    assert backend.recoveries == 0
    assert not backend.isam.valueExists(L(20))
    np.testing.assert_allclose(backend.landmark(20), p20)
    assert 20 in backend.landmark_ids()


def test_auto_factorization_falls_back_to_qr_without_a_prior() -> None:
    """The depthless detection of the next test with the default ``AUTO``: Cholesky reports
    the system nearly indeterminate, the back-end rebuilds iSAM2 with QR (no weak prior, no
    recovery event), keeps QR, and the estimate equals a QR-only back-end's."""
    problem = square_problem(seed=9)
    backends = {"auto": Backend(), "qr": Backend(factorization="QR")}
    p30 = np.array([1.0, 1.0, 1.0])
    R_ray = np.diag([1e-4, 1e-4, 1e8])
    for backend in backends.values():
        feed(backend, problem, range(4))
        backend.add_landmark(30, p30 + 0.2)
        z = transform_points(T_inv(problem.T_dr[3]), p30)
        backend.add_semantic_factor(3, 50, z, R_ray, [(30, 0.9)], 0.1)
        backend.update()
    auto = backends["auto"]
    assert auto.factorization == "QR" and auto.qr_fallbacks == 1
    assert auto.recoveries == 0 and not auto.recovery_events
    assert backends["qr"].qr_fallbacks == 0
    assert auto.isam.getFactorsUnsafe().nrFactors() == auto.num_factors()
    for backend in backends.values():
        feed(backend, problem, range(4, len(problem.T_gt)))
        backend.finalize()
    np.testing.assert_allclose(auto.landmark(30), backends["qr"].landmark(30), atol=1e-6)
    np.testing.assert_allclose(auto.trajectory()[1], backends["qr"].trajectory()[1], atol=1e-6)


def test_nearly_indeterminate_update_recovers_and_run_continues() -> None:
    """A detection without depth (10 km standard deviation along the ray, 1 cm across) is a
    landmark's only factor: iSAM2 with Cholesky factorisation reports the system as nearly
    indeterminate (QR solves it). The back-end puts a weak prior on the
    landmark, rebuilds iSAM2 and the run goes on."""
    problem = square_problem(seed=9)
    backend = Backend(recovery_prior_sigma=10.0, factorization="CHOLESKY")
    n = len(problem.T_gt)
    feed(backend, problem, range(4))
    p30 = np.array([1.0, 1.0, 1.0])
    backend.add_landmark(30, p30 + 0.2)
    z = transform_points(T_inv(problem.T_dr[3]), p30)
    R_ray = np.diag([1e-4, 1e-4, 1e8])
    backend.add_semantic_factor(3, 50, z, R_ray, [(30, 0.9)], 0.1)
    old_isam = backend.isam
    backend.update()
    assert backend.recoveries == 1
    assert backend.recovery_events[0].key == "l30"
    assert backend.recovery_events[0].frame == 3
    assert backend.isam is not old_isam
    assert backend.isam.getFactorsUnsafe().nrFactors() == backend.num_factors()
    # the landmark stays where the weak prior and the ray agree
    assert np.linalg.norm(backend.landmark(30) - (p30 + 0.2)) < 0.5
    # the run continues; a second, ordinary, detection from another pose pins it down
    feed(backend, problem, range(4, 6))
    z5 = transform_points(T_inv(problem.T_dr[5]), p30)
    backend.add_semantic_factor(5, 50, z5, R_DET, [(30, 0.9)], 0.1)
    feed(backend, problem, range(6, n))
    assert backend.recoveries == 1
    seen_from_5 = transform_points(backend.pose(5), z5)
    assert np.linalg.norm(backend.landmark(30) - seen_from_5) < 0.15  # poses 3, 5 differ
    backend.remove_landmark(30)  # with its recovery prior
    backend.update()
    backend.finalize()
    assert not backend.isam.valueExists(L(30))
    assert_matches(backend, batch_lm(problem), atol=1e-5)


# ---------------------------------------------------------------------- accessors and misuse
def test_accessors_are_consistent() -> None:
    problem = square_problem(seed=7)
    backend = run_backend(problem, Backend())
    frames, T = backend.trajectory()
    np.testing.assert_array_equal(frames, np.arange(len(problem.T_gt)))
    assert T.shape == (len(frames), 4, 4)
    for f in (0, 5, len(frames) - 1):
        np.testing.assert_allclose(backend.pose(f), T[f], atol=1e-12)
    ids = backend.landmark_ids()
    np.testing.assert_allclose(
        backend.landmarks(ids[::-1]), np.array([backend.landmark(j) for j in ids[::-1]])
    )
    assert backend.landmarks([]).shape == (0, 3)
    # a pose not yet submitted: its initial value, also in the trajectory
    T_new = problem.T_dr[-1] @ problem.odometry[1].T_prev_curr
    backend.add_pose(100, T_new, problem.odometry[1])
    np.testing.assert_allclose(backend.pose(100), T_new, atol=1e-12)
    frames, T = backend.trajectory()
    assert frames[-1] == 100
    np.testing.assert_allclose(T[-1], T_new, atol=1e-12)


def test_misuse_raises_backend_error() -> None:
    backend = Backend()
    backend.add_pose(0, np.eye(4), None)
    backend.add_landmark(1, np.zeros(3))
    with pytest.raises(BackendError, match="frames must increase"):
        backend.add_pose(0, np.eye(4), None)
    with pytest.raises(BackendError, match="odometry is required"):
        backend.add_pose(1, np.eye(4), None)
    with pytest.raises(BackendError, match="already exists"):
        backend.add_landmark(1, np.zeros(3))
    with pytest.raises(BackendError, match="unknown landmark 2"):
        backend.add_semantic_factor(0, 0, np.ones(3), R_DET, [(2, 0.9)], 0.1)
    with pytest.raises(BackendError, match="no pose"):
        backend.add_semantic_factor(5, 0, np.ones(3), R_DET, [(1, 0.9)], 0.1)
    with pytest.raises(BackendError, match="weight must be > 0"):
        backend.add_semantic_factor(0, 0, np.ones(3), R_DET, [(1, 0.0)], 0.1)
    with pytest.raises(BackendError, match="positive definite"):
        backend.add_semantic_factor(0, 0, np.ones(3), -R_DET, [(1, 0.5)], 0.1)
    backend.add_semantic_factor(0, 0, np.ones(3), R_DET, [(1, 0.9)], 0.1)
    with pytest.raises(BackendError, match="already has a factor"):
        backend.add_semantic_factor(0, 0, np.ones(3), R_DET, [(1, 0.9)], 0.1)
    with pytest.raises(BackendError, match="no pose"):
        backend.pose(3)
    with pytest.raises(BackendError, match="does not exist"):
        backend.landmark(3)


def test_set_decouple_pose_and_remove_semantic_factor() -> None:
    problem = square_problem(seed=8)
    backend = run_backend(problem, Backend(), decouple=True)
    for h in backend.detection_handles().values():
        backend.set_decouple_pose(h, False)
    backend.update()
    backend.finalize()
    assert_matches(backend, batch_lm(problem), atol=1e-5)
    handles = backend.detection_handles()
    n = backend.num_factors()
    backend.remove_semantic_factor(handles[(0, 0)])
    backend.update()
    assert backend.num_factors() == n - 1
    assert (0, 0) not in backend.detection_handles()


def test_from_config_uses_the_section() -> None:
    cfg = BackendConfig(
        null_sigma_scale=10.0, null_weight_floor=0.05, relinearize_skip=2, recovery_prior_sigma=3.0
    )
    backend = Backend.from_config(cfg)
    assert backend.null_sigma_scale == 10.0
    assert backend.null_weight_floor == 0.05
    assert backend.recovery_prior_sigma == 3.0
    assert backend.isam.params().relinearizeSkip == 2


@pytest.mark.parametrize("python", [True, False])
def test_winner_switches_online_when_the_estimate_moves_away(python: bool) -> None:
    """Max-mixture: a detection that fits the landmark's first guess (its dominant component
    wins there) goes to its null component once the other detections have moved the
    landmark away, within two updates (CustomFactor: iSAM2 relinearises the landmark;
    python linearisation: the factor is re-linearised once iSAM2's point for it moved).

    Numbers (sigma 5 cm): the good detections (weight 0.99, null floor 0.01) switch to null
    beyond 5.44 sigma, the odd one (weight 0.3, null 0.7) beyond 4.32 sigma. The first guess
    is 0.25 m = 5 sigma from the truth, so all start on their dominant component; the ten
    good ones pull the landmark to 2.3 cm from the truth, 4.55 sigma from the odd one.
    """
    backend = Backend(linearize_in_python=python)
    truth = np.array([2.0, 0.5, 0.3])
    first_guess = truth + np.array([0.25, 0.0, 0.0])
    odo = Odometry(np.eye(4), Q_ODOM)
    backend.add_pose(0, np.eye(4), None)
    backend.add_landmark(1, first_guess)
    h_odd = backend.add_semantic_factor(0, 0, first_guess, R_DET, [(1, 0.3)], 0.7, True)
    for t in range(10):
        if t:
            backend.add_pose(t, np.eye(4), odo)
        backend.add_semantic_factor(t, 1, truth, R_DET, [(1, 0.99)], 0.01, True)
    state = backend.semantic_factor(h_odd).state
    backend.update()
    est = backend.isam.calculateEstimate()
    np.testing.assert_allclose(est.atPoint3(L(1)), truth + np.array([0.25 / 11, 0, 0]), atol=1e-4)
    assert state.winner(est) == 1  # null, at the new estimate
    # CustomFactor: iSAM2 relinearises the landmark (and re-picks the winner) in the next
    # update; python linearisation follows iSAM2's new linearisation point one update later
    for t in (10, 11):
        backend.add_pose(t, np.eye(4), odo)
        backend.update()
    if python:
        assert backend.relinearized[-1] >= 1
        assert backend._entries[h_odd].winner == 1  # iSAM2 now holds the null component
    # the odd detection no longer pulls (its null component is 30 times broader)
    np.testing.assert_allclose(backend.landmark(1), truth, atol=1e-3)


def test_cholesky_factorization_gives_the_same_solution() -> None:
    problem = square_problem(seed=10)
    chol = run_backend(problem, Backend(factorization="CHOLESKY"))
    qr = run_backend(problem, Backend(factorization="QR"))
    auto = run_backend(problem, Backend())  # AUTO: Cholesky while it works
    assert max_deviation(chol, qr) < 1e-6
    assert max_deviation(auto, qr) < 1e-6
    with pytest.raises(BackendError, match="factorization"):
        Backend(factorization="LU")


def test_python_linearization_tracks_custom_factors_in_isam2_online() -> None:
    """Python linearisation re-linearises exactly the factors of the variables iSAM2
    relinearises, at iSAM2's point: the online estimates equal those of CustomFactors
    evaluated by iSAM2 itself, frame by frame. (Landmarks out of view can differ by up to
    iSAM2's wildfire threshold, 1e-3: iSAM2 stops propagating small changes of the
    solution, and which cliques an update touches differs between the two.)"""
    problem = square_problem(seed=11)
    py, cf = Backend(), Backend(linearize_in_python=False)
    worst_pose = worst_landmark = 0.0
    for t in range(len(problem.T_gt)):
        for backend in (py, cf):
            feed(backend, problem, range(t, t + 1))
        worst_pose = max(worst_pose, float(np.abs(py.pose(t) - cf.pose(t)).max()))
        ids = py.landmark_ids()
        diff = np.abs(py.landmarks(ids) - cf.landmarks(ids)).max()
        worst_landmark = max(worst_landmark, float(diff))
    assert sum(py.relinearized) > 0  # relinearisation happened along the way
    assert worst_pose < 1e-6
    assert worst_landmark < 1e-3


def test_merge_landmark_moves_every_factor_to_the_survivor() -> None:
    """A duplicate of landmark 5 (id 9) takes half of 5's detections; merging 9 into 5 points
    every factor at 5, folds a factor listing both into one component with the summed weight,
    removes L(9), and gives the solution of the problem that never had the duplicate."""
    problem = square_problem(seed=12)
    backend = Backend()
    reference = run_backend(problem, Backend())
    obs5 = [o for o in problem.observations if o[2] == 5]
    dup = {(t, i) for t, i, _, _ in obs5[1::2]}
    both = obs5[1]
    for t in range(len(problem.T_gt)):
        backend.add_pose(t, problem.T_dr[t], problem.odometry[t])
        for ft, i, j, z in problem.observations:
            if ft != t:
                continue
            jj = 9 if (ft, i) in dup else j
            if jj not in backend.landmark_ids():
                backend.add_landmark(jj, transform_points(problem.T_dr[t], z))
            comps = [(9, 0.6), (5, 0.3)] if (ft, i) == both[:2] else [(jj, 0.9)]
            backend.add_semantic_factor(t, i, z, R_DET, comps, 0.1)
        backend.update()
    n_before = backend.num_factors()
    backend.merge_landmark(9, 5)
    assert 9 not in backend.landmark_ids()
    backend.update()
    assert not backend.isam.valueExists(L(9))
    assert backend.num_factors() == n_before
    merged = backend.semantic_factor(backend.detection_handles()[both[:2]])
    assert len(merged.candidates) == 1
    assert merged.candidates[0][0] == 5 and merged.candidates[0][1] == pytest.approx(0.9)
    for key in dup:
        spec = backend.semantic_factor(backend.detection_handles()[key])
        assert spec.candidates[0][0] == 5 and L(9) not in spec.state.keys
    backend.finalize()
    assert max_deviation(backend, reference) < 1e-6
    with pytest.raises(BackendError):
        backend.merge_landmark(9, 5)
    with pytest.raises(BackendError):
        backend.merge_landmark(5, 5)


# ---------------------------------------------------------------------- final descent solve
def _large_correction_backend(final_max_iterations: int = 50) -> Backend:
    """Two landmarks fixed by the first pose; the second pose, under a very weak odometry
    factor whose dead reckoning is off by 3.9 rad in heading, sees them with measurements
    that disagree by about a metre (a large-residual problem). From the incremental
    estimate, plain Gauss-Newton's first full step raises the cost."""
    R = 0.1**2 * np.eye(3)
    landmarks = {1: np.array([0.941, 5.248, 1.914]), 2: np.array([-0.526, 6.703, -0.529])}
    z1 = {1: np.array([-5.086, -3.212, 1.086]), 2: np.array([-5.003, -5.193, 0.223])}
    backend = Backend(final_max_iterations=final_max_iterations)
    backend.add_pose(0, np.eye(4), None)
    for i, (j, p) in enumerate(landmarks.items()):
        backend.add_landmark(j, p)
        backend.add_semantic_factor(0, i, p, R, [(j, 0.99)], 0.01, False)
    backend.update()
    delta = T_planar(2.173, 0.059, 1.621)
    backend.add_pose(1, delta, Odometry(delta, 100.0 * np.eye(6)))
    for i, (j, z) in enumerate(z1.items()):
        backend.add_semantic_factor(1, i, z, R, [(j, 0.99)], 0.01, False)
    backend.update()
    return backend


def test_final_solve_descends_where_gauss_newton_overshoots() -> None:
    backend = _large_correction_backend()
    start = gtsam.Values(backend._current_estimate())  # the incremental estimate
    graph = backend.factor_graph()  # exact CustomFactors: an independent cost
    gn = gtsam.GaussNewtonOptimizer(graph, start, gtsam.GaussNewtonParams())
    gn.iterate()
    assert graph.error(gn.values()) > graph.error(start)  # plain GN raises the cost here
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    params.setMaxIterations(500)
    lm = gtsam.LevenbergMarquardtOptimizer(graph, start, params).optimize()

    backend.finalize()
    costs = np.asarray(backend.final_costs)
    assert costs[0] == pytest.approx(graph.error(start), rel=1e-9)
    assert np.all(np.diff(costs) <= 0.0)  # every kept step lowers the cost
    final = backend._current_estimate()
    assert costs[-1] == pytest.approx(graph.error(final), rel=1e-9)
    assert costs[-1] == pytest.approx(graph.error(lm), abs=1e-6)  # the batch optimum
    assert costs[-1] < 0.5 * costs[0]
    for f in (0, 1):
        np.testing.assert_allclose(backend.pose(f), lm.atPose3(X(f)).matrix(), atol=1e-4)
    for j in (1, 2):
        np.testing.assert_allclose(backend.landmark(j), lm.atPoint3(L(j)), atol=1e-4)


def test_final_solve_keeps_gauss_newton_where_it_descends() -> None:
    problem = square_problem()
    backend = run_backend(problem, Backend())
    costs = np.asarray(backend.final_costs)
    assert len(costs) >= 2 and np.all(np.diff(costs) <= 0.0)
    assert_matches(backend, batch_lm(problem), atol=1e-5)


def test_table_costs_equal_brute_force_negative_log_likelihood() -> None:
    rng = np.random.default_rng(3)
    R = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.02], [0.0, 0.02, 0.05]])
    values = gtsam.Values()
    points = {j: rng.normal(0, 2, 3) for j in (1, 2, 3)}
    for j, p in points.items():
        values.insert(L(j), p)
    poses = {t: T_planar(*rng.normal(0, 1, 2), rng.uniform(-3, 3)) for t in (0, 1)}
    for t, T in poses.items():
        values.insert(X(t), gtsam.Pose3(T))
    factors, expected = [], []
    for t, cands, null_w in [
        (0, [(1, 0.7), (2, 0.2)], 0.1),
        (1, [(3, 0.95)], 0.05),
        (1, [(2, 0.5), (1, 0.3), (3, 0.1)], 0.3),
    ]:
        z = transform_points(T_inv(poses[t]), points[cands[0][0]]) + rng.normal(0, 0.5, 3)
        comps = semantic_components(cands, R, null_w, 30.0, 0.01)
        nll = mixture_costs(poses[t], points, z, comps)  # -log(w_k N(z; h, R_k)) per component
        c = np.array([component_constant(w, Rk) for _, w, Rk in comps])
        expected.append(nll.min() - c.min())
        factors.append(DetectionFactor(t, z, R, cands, null_w, 30.0, False))
    got = table_costs(detection_table(factors), values)
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    # and the same as GTSAM's error of the exact CustomFactor
    for f, g in zip(factors, got, strict=True):
        assert f.state.to_gtsam().error(values) == pytest.approx(g, rel=1e-12)
