"""The estimator's exception."""

from __future__ import annotations


class EstimatorError(ValueError):
    """A frame the estimator cannot take (out of order, wrong number of classes)."""
