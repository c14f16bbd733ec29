"""``Detection.batch`` (core/types.py): the vectorised constructor the simulator uses builds
the same detections as the checked one-by-one constructor and rejects the same inputs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bpda_slam.core.types import Detection, TypesError


def _valid(rng: np.random.Generator, n: int, k: int) -> tuple[np.ndarray, ...]:
    pos = rng.normal(size=(n, 3)) * 5
    A = rng.normal(size=(n, 3, 3))
    cov = A @ np.transpose(A, (0, 2, 1)) + 0.05 * np.eye(3)
    probs = rng.dirichlet(np.ones(k), size=n)
    return pos, cov, probs


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 12), st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_batch_equals_one_by_one(n: int, k: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    pos, cov, probs = _valid(rng, n, k)
    scores = rng.uniform(size=n)
    gt = rng.integers(-1, 5, size=n)
    batch = Detection.batch(pos, cov, probs, scores=scores, gt_landmarks=gt, has_gt=True)
    single = tuple(
        Detection(
            pos[i], cov[i], probs[i], float(scores[i]), None if gt[i] < 0 else int(gt[i]), True
        )
        for i in range(n)
    )
    assert len(batch) == n
    for b, s in zip(batch, single, strict=True):
        np.testing.assert_array_equal(b.position, s.position)
        np.testing.assert_array_equal(b.covariance, s.covariance)
        np.testing.assert_array_equal(b.class_probs, s.class_probs)
        assert (b.score, b.gt_landmark, b.has_gt, b.source_index) == (
            s.score,
            s.gt_landmark,
            s.has_gt,
            s.source_index,
        )


@pytest.mark.parametrize(
    ("field", "bad", "message"),
    [
        ("position", lambda p, c, q: p.__setitem__((2, 1), np.nan), "position: contains NaN"),
        ("cov-nan", lambda p, c, q: c.__setitem__((2, 0, 0), np.inf), "covariance: contains NaN"),
        (
            "cov-asym",
            lambda p, c, q: c.__setitem__((2, 0, 1), c[2, 0, 1] + 0.1),
            "covariance: not symmetric positive definite",
        ),
        (
            "cov-neg",
            lambda p, c, q: c.__setitem__(2, -np.eye(3)),
            "covariance: not symmetric positive definite",
        ),
        ("probs-sum", lambda p, c, q: q.__setitem__(2, q[2] * 2), "class_probs: must be"),
        ("probs-neg", lambda p, c, q: q.__setitem__((2, 0), -0.5), "class_probs: must be"),
    ],
)
def test_batch_names_the_bad_detection(field: str, bad: object, message: str) -> None:
    pos, cov, probs = _valid(np.random.default_rng(1), 4, 3)
    bad(pos, cov, probs)  # type: ignore[operator]
    with pytest.raises(TypesError, match=f"detection 2: {message}"):
        Detection.batch(pos, cov, probs)


def test_batch_rejects_mismatched_shapes() -> None:
    pos, cov, probs = _valid(np.random.default_rng(2), 3, 2)
    with pytest.raises(TypesError):
        Detection.batch(pos, cov[:2], probs)
