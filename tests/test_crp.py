"""CRP prior, posterior and tempering against brute-force references (DESIGN.md §2.2-§2.5)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from bpda_slam.core.crp import (
    crp_log_prior,
    fixed_log_prior,
    is_ambiguous,
    log_new_likelihood,
    normalised_entropy,
    posterior,
    temper,
    top_ratio,
)

counts_st = st.lists(st.floats(0.05, 50.0), min_size=0, max_size=8)
loglik_st = st.floats(-40.0, 5.0)


def test_crp_prior_matches_definition() -> None:
    lp = crp_log_prior(np.array([3.0, 1.0]), alpha=1.0)
    np.testing.assert_allclose(np.exp(lp), [3 / 5, 1 / 5, 1 / 5])


def test_fixed_prior() -> None:
    np.testing.assert_allclose(np.exp(fixed_log_prior(3, 0.1)), [0.3, 0.3, 0.3, 0.1])
    np.testing.assert_allclose(np.exp(fixed_log_prior(0, 0.1)), [1.0])


def test_new_likelihood_is_g0_at_its_mean_times_uniform_class() -> None:
    from scipy.stats import multivariate_normal

    ref = multivariate_normal(np.zeros(3), 4.0 * np.eye(3)).logpdf(np.zeros(3)) - np.log(5)
    assert np.isclose(log_new_likelihood(2.0, 5), ref)


@settings(max_examples=200, deadline=None)
@given(counts=counts_st, alpha=st.floats(0.01, 100.0), data=st.data())
def test_posterior_is_normalised_and_equals_brute_force(counts, alpha, data) -> None:
    n = len(counts)
    loglik = np.array(data.draw(st.lists(loglik_st, min_size=n + 1, max_size=n + 1)))
    lp = crp_log_prior(np.array(counts), alpha)
    w = posterior(lp, loglik)
    assert np.isclose(w.sum(), 1.0)
    raw = np.append(np.array(counts), alpha) * np.exp(loglik)
    np.testing.assert_allclose(w, raw / raw.sum(), rtol=1e-9, atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(
    counts=st.lists(st.floats(0.05, 50.0), min_size=1, max_size=8),
    alpha=st.floats(0.01, 100.0),
    power=st.floats(1.0, 16.0),
    data=st.data(),
)
def test_tempering_never_lowers_the_most_likely_hypothesis(counts, alpha, power, data) -> None:
    n = len(counts)
    loglik = np.array(data.draw(st.lists(loglik_st, min_size=n + 1, max_size=n + 1)))
    lp = crp_log_prior(np.array(counts), alpha)
    top = int(np.argmax(loglik))
    w1 = posterior(lp, loglik)
    wa = posterior(lp, loglik, power)
    assert wa[top] >= w1[top] - 1e-12
    t = temper(
        lp,
        loglik,
        enabled=True,
        entropy_threshold=0.6,
        ratio_threshold=3.0,
        alpha_start=2.0,
        alpha_max=8.0,
        alpha_step=2.0,
    )
    assert t.weights[top] >= t.posterior[top] - 1e-12
    assert np.isclose(t.weights.sum(), 1.0)
    assert 1.0 <= t.alpha_t <= 8.0


def test_tempering_fires_only_when_ambiguous_and_resolves() -> None:
    lp = crp_log_prior(np.array([5.0, 5.0]), 1.0)
    loglik = np.array([-1.0, -1.6, -12.0])  # two close candidates
    t = temper(
        lp,
        loglik,
        enabled=True,
        entropy_threshold=0.6,
        ratio_threshold=3.0,
        alpha_start=2.0,
        alpha_max=8.0,
        alpha_step=2.0,
    )
    assert t.ambiguous and t.tempered
    assert t.alpha_t in (2.0, 4.0, 8.0)
    assert top_ratio(t.weights) > top_ratio(t.posterior)
    off = temper(
        lp,
        loglik,
        enabled=False,
        entropy_threshold=0.6,
        ratio_threshold=3.0,
        alpha_start=2.0,
        alpha_max=8.0,
        alpha_step=2.0,
    )
    assert off.ambiguous and not off.tempered and np.array_equal(off.weights, off.posterior)
    clear = temper(
        lp,
        np.array([-1.0, -15.0, -15.0]),
        enabled=True,
        entropy_threshold=0.6,
        ratio_threshold=3.0,
        alpha_start=2.0,
        alpha_max=8.0,
        alpha_step=2.0,
    )
    assert not clear.ambiguous and not clear.tempered and clear.alpha_t == 1.0


def test_entropy_and_ratio() -> None:
    assert np.isclose(normalised_entropy(np.array([0.5, 0.5])), 1.0)
    assert normalised_entropy(np.array([1.0])) == 0.0
    assert np.isclose(top_ratio(np.array([0.2, 0.6, 0.2])), 3.0)
    assert not is_ambiguous(np.array([1.0]), 0.6, 3.0)
    assert is_ambiguous(np.array([0.55, 0.45]), 0.99, 3.0)
