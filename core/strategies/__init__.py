"""Association strategies (DESIGN.md §4) behind one protocol, and the factory that turns a
configuration into one."""

from __future__ import annotations

from ..config import Config, Strategy
from .base import AssociationStrategy, DetectionInput, FrameContext, Hypotheses
from .jcbb import JCBBStrategy
from .nn import NearestNeighbourStrategy
from .oracle import OracleError, OracleStrategy
from .probabilistic import ProbabilisticStrategy

__all__ = [
    "AssociationStrategy",
    "DetectionInput",
    "FrameContext",
    "Hypotheses",
    "OracleError",
    "make_strategy",
]


def make_strategy(config: Config) -> AssociationStrategy:
    """The strategy named by ``config.strategy`` with its constructor arguments from the
    configuration (ablation switches of ``bpda-gmm``: ``frontend.use_crp``,
    ``tempering.enabled``)."""
    fe, tp = config.frontend, config.tempering
    common = dict(
        alpha=fe.alpha,
        fixed_null_weight=fe.fixed_null_weight,
        ambiguity_entropy=tp.ambiguity_entropy,
        ambiguity_ratio=tp.ambiguity_ratio,
        tempering_alpha=tp.tempering_alpha,
        tempering_alpha_max=tp.tempering_alpha_max,
        alpha_step=tp.alpha_step,
    )
    s = config.strategy
    if s is Strategy.BPDA_GMM:
        return ProbabilisticStrategy(
            name=s.value,
            use_crp=fe.use_crp,
            tempering=tp.enabled,
            soft_update=True,
            mixture_factor=True,
            **common,
        )
    if s is Strategy.PDA_FIXED:
        return ProbabilisticStrategy(
            name=s.value,
            use_crp=False,
            tempering=False,
            soft_update=True,
            mixture_factor=False,
            **common,
        )
    if s is Strategy.MAXMIX_FIXED:
        return ProbabilisticStrategy(
            name=s.value,
            use_crp=False,
            tempering=False,
            soft_update=False,
            mixture_factor=True,
            **common,
        )
    if s is Strategy.NN:
        return NearestNeighbourStrategy()
    if s is Strategy.JCBB:
        return JCBBStrategy(gate_probability=fe.gate_probability, pose_inflation=fe.pose_inflation)
    if s is Strategy.ORACLE:
        return OracleStrategy()
    raise ValueError(f"unknown strategy {s!r}")
