"""Configuration: one pydantic model per DESIGN.md section, defaults in one place.

The starting defaults are DESIGN.md §2 "Starting defaults"; the benchmark's sensitivity study
(docs/benchmarks.md) is where any change of default is justified. ``Config.model_dump()`` is the
resolved configuration written into every run log and export.
"""

from __future__ import annotations

import enum
from collections.abc import Set as AbstractSet
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .existence import ConfirmationRule
from .types import BackendMode


class ConfigError(ValueError):
    """An unknown key or an invalid value in a configuration or ``--set`` override."""


class Strategy(enum.Enum):
    """The association strategies of DESIGN.md §4."""

    BPDA_GMM = "bpda-gmm"
    ORACLE = "oracle"
    NN = "nn"
    JCBB = "jcbb"
    PDA_FIXED = "pda-fixed"
    MAXMIX_FIXED = "maxmix-fixed"


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, use_enum_values=False)


class FrontendConfig(_Section):
    """Association of one detection (DESIGN.md §2.1-§2.4, §2.6)."""

    alpha: float = Field(1.0, gt=0, description="CRP concentration (weight of 'new')")
    use_crp: bool = Field(True, description="False: fixed null weight instead of the CRP prior")
    fixed_null_weight: float = Field(
        0.1, gt=0, lt=1, description="prior weight of 'new' when the CRP is off (pda/maxmix)"
    )
    gate_probability: float = Field(0.99, gt=0, lt=1)
    semantic_gate: float = Field(0.05, ge=0, le=1)
    sigma_new: float = Field(2.0, gt=0, description="std of the base measure G0 (m)")
    a0: float = Field(0.5, gt=0, description="Dirichlet prior pseudo-count per class")
    pose_inflation: float = Field(0.01, ge=0, description="isotropic m^2 added to Rw")
    pose_uncertainty: bool = Field(
        False,
        description="also add the predicted pose's marginal, J P J^T, to Rw (iSAM2 marginal of "
        "the previous pose through the odometry): gates widen as the trajectory drifts",
    )
    relative_pose_uncertainty: bool = Field(
        False,
        description="add to each landmark's covariance in the gate the odometry's uncertainty "
        "since the landmark was last seen (J P_rel J^T; core/relative_uncertainty.py): gates "
        "widen for revisited landmarks only. Honest only with an honest odometry covariance",
    )
    relative_pose_scale: float = Field(
        1.0,
        gt=0,
        description="factor on the odometry covariance for relative_pose_uncertainty: 1 when "
        "the covariance is the step's absolute uncertainty; a data set whose odometry "
        "covariance is expressed relative to conservative detection covariances says which "
        "factor makes it absolute (victoria-park: extra['odometry_calibration'])",
    )
    min_component_weight: float = Field(0.05, ge=0, le=1)
    confusion: list[list[float]] | None = Field(
        None, description="optional KxK classifier confusion C[true, predicted] for c_ij"
    )
    follow_radius_margin: float = Field(
        5.0, ge=0, description="m beyond the sensor range within which means follow the back-end"
    )


class TemperingConfig(_Section):
    """Ambiguity-triggered alpha-divergence tempering (DESIGN.md §2.5)."""

    enabled: bool = True
    ambiguity_entropy: float = Field(0.6, ge=0, le=1)
    ambiguity_ratio: float = Field(3.0, ge=1)
    tempering_alpha: float = Field(2.0, ge=1)
    tempering_alpha_max: float = Field(8.0, ge=1)
    alpha_step: float = Field(2.0, gt=1, description="multiplicative step of alpha_t")


class LandmarkConfig(_Section):
    """Confirmation (DESIGN.md §2.7 as docs/design-existence.md defines it) and merging (§6
    "after any merges") of landmarks."""

    rule: ConfirmationRule = Field(
        ConfirmationRule.EXISTENCE,
        description="existence: the existence probability of docs/design-existence.md; count: "
        "the soft count reaching min_observations within tentative_timeout visible frames "
        "(DESIGN.md §2.7 old, kept for the ablation)",
    )
    p_confirm: float = Field(
        0.999, gt=0, lt=1, description="existence probability that confirms a landmark"
    )
    p_discard: float = Field(
        0.01, gt=0, lt=1, description="existence probability below which a tentative is discarded"
    )
    min_sightings: int = Field(
        3,
        ge=1,
        description="rule = existence: frames in which a landmark was the dominant association "
        "(birth included) before it can be confirmed (the SPRT's minimum sample)",
    )
    max_hit_llr: float | None = Field(
        None,
        gt=0,
        description="rule = existence: cap on one detection's log(P_D L / kappa) (None: none)",
    )
    pd_prior_mean: float = Field(0.5, gt=0, lt=1, description="Beta prior mean of P_D")
    pd_prior_strength: float = Field(
        2.0, ge=0, description="pseudo-frames of the Beta prior of the global P_D"
    )
    pd_class_strength: float = Field(
        20.0, ge=0, description="pseudo-frames shrinking each class's P_D to the global one"
    )
    clutter_prior_rate: float = Field(
        1.0, gt=0, description="Gamma prior mean of the clutter detections per frame"
    )
    birth_prior_rate: float = Field(
        0.1, gt=0, description="Gamma prior mean of the new landmarks per frame"
    )
    rate_prior_frames: float = Field(
        10.0, ge=0, description="pseudo-frames of the clutter and birth rates' Gamma priors"
    )
    clutter_class_strength: float = Field(
        10.0, ge=0, description="pseudo-detections shrinking each class's clutter share to 1/K"
    )
    min_observations: float = Field(3.0, gt=0, description="rule = count: the soft count to reach")
    tentative_timeout: int = Field(
        10, ge=1, description="rule = count: predicted-visible frames before a discard"
    )
    confirm_probability: float = Field(
        1.0,
        ge=0.5,
        le=1,
        description="rule = count: also confirm a tentative landmark once the probability that "
        "it was seen min_observations times (Poisson-binomial over its association weights) "
        "reaches this; 1: the soft count alone (DESIGN.md §2.7 old), which three sightings "
        "with weights 0.99 (n = 2.98) never reach",
    )
    merge: bool = Field(
        True,
        description="merge two landmarks that pass each other's joint gate and were (almost) "
        "never observed in the same frame; every strategy but the oracle",
    )
    merge_max_coobserved: float = Field(
        0.1,
        ge=0,
        le=1,
        description="largest fraction of the smaller landmark's frames in which both were "
        "observed that still allows a merge",
    )

    @model_validator(mode="after")
    def _thresholds(self) -> LandmarkConfig:
        if self.p_discard >= self.p_confirm:
            raise ValueError(
                f"landmarks.p_discard ({self.p_discard}) must be below p_confirm ({self.p_confirm})"
            )
        return self


class LoopClosureConfig(_Section):
    """Recognising a revisit after drift (:mod:`.revisit`; an extension of DESIGN.md §2,
    docs/loop-closure.md). Every strategy but the oracle."""

    enabled: bool = True
    min_inliers: int = Field(
        5, ge=2, description="landmarks that must agree on one correction to close a loop"
    )
    min_source_count: float = Field(
        2.0,
        ge=1,
        description="soft count a recent landmark needs to take part (single detections are "
        "often clutter)",
    )
    min_margin: int = Field(
        2,
        ge=1,
        description="the accepted correction must pair this many more landmarks than any "
        "distinct one (repeated layouts give ties)",
    )
    confirmations: int = Field(
        2,
        ge=1,
        description="consecutive searches (within the window) that must find the same "
        "correction before it is applied",
    )
    min_inlier_fraction: float = Field(
        0.2,
        ge=0,
        le=1,
        description="share of the recent landmarks that must agree (at a revisit many of them "
        "are the place's duplicates; a chance alignment explains a few of many)",
    )
    drift_fraction: float = Field(
        0.1,
        ge=0,
        description="largest odometry drift per metre travelled: an old landmark last seen d m "
        "of travel ago may have drifted by up to drift_fraction * d (plus the gate radius)",
    )
    window_ranges: float = Field(
        2.0,
        gt=0,
        description="landmarks born within this many sensor ranges of travel are 'recent' "
        "(candidates for duplicates of a revisited place); landmarks not seen for that long are "
        "'old' (what a revisit can match)",
    )
    slack: float = Field(
        0.02,
        ge=0,
        description="m^2 added to every source/target covariance: the drift between the recent "
        "landmarks that their covariances do not carry (twice the default pose_inflation)",
    )
    max_yaw: float = Field(0.5, gt=0, le=3.1416, description="largest heading correction (rad)")
    max_hypotheses: int = Field(2000, ge=10, description="correction hypotheses scored per search")
    max_sources: int = Field(
        64, ge=2, description="recent landmarks considered per search (the most recently seen)"
    )
    max_candidates: int = Field(
        8,
        ge=1,
        description="old landmarks a recent one may pair with (the most plausible under the drift)",
    )
    pair_probability: float = Field(
        0.99,
        gt=0,
        lt=1,
        description="chi-square probability of a pair's plausibility under the drift (3 dof) "
        "and of two pairs' consistency (2 dof) (:mod:`.closure_consistency`)",
    )
    plausibility_probability: float = Field(
        0.999,
        gt=0,
        lt=1,
        description="chi-square probability (4 dof) within which the correction must lie "
        "under the odometry's drift since the matched landmarks were last seen",
    )
    consistency_slack: float = Field(
        0.002,
        ge=0,
        description="m^2 added to every landmark's covariance in the pairwise consistency and "
        "the inlier gate, on top of each recent landmark's odometry drift since its birth",
    )
    reversible: bool = Field(
        True,
        description="an accepted closure joins its pairs in the back-end by robust identity "
        "factors and stays on probation (reinforced or rejected and taken back) instead of "
        "merging them at once",
    )
    identity_sigma: float = Field(
        0.05, gt=0, description="m, smallest standard deviation of an identity factor"
    )
    identity_kernel: float = Field(
        3.0,
        gt=0,
        description="Geman-McClure width of an identity factor (whitened); a median residual "
        "beyond it rejects the closure",
    )
    probation_frames: int = Field(
        100, ge=1, description="frames after which an uncontradicted closure is reinforced"
    )
    probation_min_detections: int = Field(
        20,
        ge=1,
        description="hits and misses (old landmarks seen or not where the correction "
        "predicts them) needed before the hit fraction can reject a closure",
    )
    reject_fraction: float = Field(
        0.5,
        ge=0,
        le=1,
        description="a closure whose hits are fewer than this share of hits and misses is rejected",
    )
    clique_budget: int = Field(
        20_000,
        ge=100,
        description="branch-and-bound expansions per maximum-clique search (beyond it the "
        "largest clique found stands, recorded as inexact)",
    )


class BackendConfig(_Section):
    """iSAM2 back-end with max-mixture semantic factors (DESIGN.md §3)."""

    mode: BackendMode = BackendMode.COUPLED
    null_sigma_scale: float = Field(30.0, gt=1)
    null_weight_floor: float = Field(0.01, gt=0, lt=1)
    min_observations_to_couple: float = Field(3.0, ge=0)
    prior_sigma_rot: float = Field(1e-3, gt=0, description="rad, prior on X(0)")
    prior_sigma_trans: float = Field(1e-3, gt=0, description="m, prior on X(0)")
    relinearize_threshold: float = Field(
        0.1, gt=0, description="iSAM2 relinearisation threshold (GTSAM's default)"
    )
    relinearize_skip: int = Field(
        1,
        ge=1,
        description="iSAM2 relinearizeSkip, counted in updates (GTSAM's default is 10): with "
        "update_every 5 iSAM2 checks for relinearisation every 5 frames",
    )
    final_max_iterations: int = Field(20, ge=0)
    final_tolerance: float = Field(1e-5, gt=0, description="m/rad change that ends iteration")
    final_cost_tolerance: float = Field(
        1e-10,
        ge=0,
        description="relative decrease of the total cost that ends the final solve",
    )
    recovery_prior_sigma: float = Field(10.0, gt=0, description="weak prior used on recovery")
    update_every: int = Field(
        5,
        ge=1,
        description="submit the pending factors to iSAM2 every this many frames (1: every "
        "frame); in between, poses are predicted by odometry and the front-end gates "
        "against its closed-form means (DESIGN.md §3; docs/benchmarks.md measures it)",
    )
    update_on_revisit: float = Field(
        1.0,
        ge=0,
        description="also update in a frame that re-observes a landmark when the odometry "
        "variance accumulated since it was last seen (translation + range^2 x rotation) is at "
        "least this many times the detection's variance (trace R): a revisit, whose "
        "correction then reaches the next pose prediction at once; 0: never",
    )
    update_max_pending: int = Field(
        200,
        ge=1,
        description="also update once this many semantic factors are pending",
    )
    factorization: Literal["AUTO", "CHOLESKY", "QR"] = Field(
        "AUTO",
        description="iSAM2 factorisation; AUTO: Cholesky, QR from the first indeterminate system",
    )


class CalibrationMode(enum.Enum):
    """Whether the estimator calibrates its noise models from the data (DESIGN.md §2.9)."""

    AUTO = "auto"
    OFF = "off"


class CalibrationConfig(_Section):
    """Noise models from the data's own re-observations (DESIGN.md §2.9,
    :mod:`.noise_calibration`). ``auto``: the estimator starts from the stated covariances and
    switches to the calibrated model as soon as the data allow a fit, refitting as evidence
    grows; ``off``: the stated covariances throughout. Either way every run reports the
    consistency (NIS) of the stated and the calibrated model."""

    mode: CalibrationMode = Field(
        CalibrationMode.AUTO,
        description="auto: calibrate online; off: the stated covariances, with the NIS "
        "still reported",
    )
    min_pairs: int = Field(
        200,
        ge=10,
        description="unambiguous re-observation links needed before the first fit (below it "
        "the stated model is kept and the run says so)",
    )
    refit_growth: float = Field(
        4.0,
        gt=1,
        description="refit once the number of links has grown by this factor since the last "
        "fit (fits at min_pairs, x4, x16, ...: a handful per run)",
    )
    switch_tolerance: float = Field(
        0.25,
        ge=0,
        description="a refit replaces the model in use (and re-weights the back-end) only when "
        "some scale changes by more than this fraction",
    )

    @field_validator("mode", mode="before")
    @classmethod
    def _yaml_booleans(cls, value: Any) -> Any:
        """YAML reads ``off`` as false (``--set calibration.mode=off``): take it as meant."""
        if value is False:
            return CalibrationMode.OFF.value
        if value is True:
            return CalibrationMode.AUTO.value
        return value

    max_log_se: float = Field(
        0.25,
        gt=0,
        description="the detection scale is fitted, and the odometry gets one factor per block "
        "(else one common factor), when the log standard error is at most this",
    )
    prior_log_sd: float = Field(
        5.0,
        gt=0,
        description="standard deviation of the prior on each log-scale, centred on the stated "
        "model: a scale the re-observations barely measure stays near its stated value, one "
        "they measure well follows the data",
    )
    odometry_z: float = Field(
        2.0,
        ge=0,
        description="an online fit changes the odometry scale only when it moves by this many "
        "standard errors (a switch re-weights the graph and the gates of the rest of the run, "
        "so early, noisy estimates must be clear)",
    )
    final_odometry_z: float = Field(
        1.0,
        ge=0,
        description="the same for the fit over the whole run before the final iterations",
    )
    min_odometry_share: float = Field(
        0.02,
        ge=0,
        lt=1,
        description="the odometry scale is fitted only when the odometry explains at least "
        "this share of the long re-observation pairs' spread (else the detections' noise "
        "hides it and the stated odometry covariance is kept)",
    )
    relative_gate: bool = Field(
        True,
        description="when the model in use applies a detection scale (at most "
        "relative_gate_below) as a ratio on the odometry, the revisit gate adds the drift "
        "since each landmark was last seen at the "
        "odometry's fitted covariance (frontend.relative_pose_uncertainty with the ratio as "
        "relative_pose_scale; DESIGN.md §2.9)",
    )
    relative_gate_below: float = Field(
        0.1,
        gt=0,
        le=1,
        description="the relative gate is turned on when the ratio applied (the fitted "
        "detection scale) is at most this: the stated detection covariance is ten times or "
        "more wider than the detections' frame-to-frame noise (docs/calibration.md)",
    )
    max_horizon_growth: float = Field(
        4.0,
        gt=1,
        description="when the long re-observation pairs alone show a detection scale this "
        "many times the short links' (the detections' error grows with the horizon, as an "
        "object's centroid moves with the viewpoint), neither scale is measured and every "
        "stated covariance is kept",
    )
    min_horizon_pairs: int = Field(
        50, ge=1, description="long pairs needed for that test (fewer: not tested)"
    )
    max_frames: int = Field(30, ge=1, description="frames back in which a re-observation is sought")
    max_travel: float = Field(20.0, gt=0, description="m of odometry path back, likewise")
    radius: float | None = Field(
        None,
        gt=0,
        description="pairing radius (m); None: radius_factor times the median distance of a "
        "detection to its nearest neighbour in the previous frame with detections",
    )
    radius_factor: float = Field(3.0, gt=0)
    warmup_frames: int = Field(
        20, ge=1, description="frames with detections that measure the pairing radius"
    )
    max_links: int = Field(
        1000, ge=100, description="links (evenly spaced) entering one fit; track pairs all do"
    )
    landmark_pairs: bool = Field(
        True,
        description="also pair each landmark's first detection with later ones through the "
        "estimator's own associations (long horizons, over which the odometry noise shows; "
        "the innovations stay dead reckoning's)",
    )
    pairs_per_landmark: int = Field(8, ge=1, description="long pairs per landmark at most")
    max_pair_travel: float = Field(
        60.0, gt=0, description="m of odometry path a landmark pair may span at most"
    )
    lower_detections: bool = Field(
        False,
        description="apply a detection scale below 1 to the detections themselves; by "
        "default it is applied as a ratio (the detections keep their stated covariance, the "
        "odometry's factors are divided by it): short re-observations see only the "
        "frame-to-frame part of a detection's error (NoiseScales.for_use)",
    )
    first_pass: bool = Field(
        False,
        description="a source that can be read twice (a file, a simulated world) is "
        "calibrated over all its frames before the run (run_pipeline), so that the first "
        "frames already use the calibrated model; no online refits then. Live sources "
        "ignore it",
    )


class MetricsConfig(_Section):
    """Evaluation (DESIGN.md §5)."""

    match_radius: float = Field(1.0, gt=0)


class Config(_Section):
    """The whole configuration of a run."""

    strategy: Strategy = Strategy.BPDA_GMM
    seed: int = 0
    frontend: FrontendConfig = Field(default_factory=FrontendConfig)
    tempering: TemperingConfig = Field(default_factory=TemperingConfig)
    landmarks: LandmarkConfig = Field(default_factory=LandmarkConfig)
    loop_closure: LoopClosureConfig = Field(default_factory=LoopClosureConfig)
    backend: BackendConfig = Field(default_factory=BackendConfig)
    metrics: MetricsConfig = Field(default_factory=MetricsConfig)
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)
    dataset_settings: dict[str, Any] = Field(
        default_factory=dict,
        description="provenance: the settings (dotted keys) that the data set stated as facts "
        "of its data and that this run applied below the user's configuration "
        "(:func:`apply_dataset_settings`); their values are already in the sections above",
    )

    def resolved(self) -> dict[str, Any]:
        """The JSON-serialisable resolved configuration (written with every result)."""
        return self.model_dump(mode="json")


_SECTIONS = frozenset(
    name
    for name, f in Config.model_fields.items()
    if isinstance(f.annotation, type) and issubclass(f.annotation, _Section)
)


def _parse_scalar(text: str) -> Any:
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def override_pairs(overrides: dict[str, Any] | list[str]) -> dict[str, Any]:
    """``--set`` strings ``["tempering.enabled=false"]`` as a mapping (a mapping as it is)."""
    if not isinstance(overrides, list):
        return dict(overrides)
    pairs: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected key=value")
        key, value = item.split("=", 1)
        pairs[key.strip()] = _parse_scalar(value.strip())
    return pairs


def apply_overrides(config: Config, overrides: dict[str, Any] | list[str]) -> Config:
    """Return a copy of ``config`` with dotted-key overrides applied.

    ``overrides`` is a mapping ``{"tempering.enabled": False}`` or ``--set`` strings
    ``["tempering.enabled=false"]``. An unknown key raises :class:`ConfigError` naming it.
    """
    overrides = override_pairs(overrides)
    data = config.model_dump(mode="json")
    for key, value in overrides.items():
        parts = key.split(".")
        node: Any = data
        for i, part in enumerate(parts):
            if not isinstance(node, dict) or part not in node:
                raise ConfigError(f"unknown configuration key {key!r}")
            if i == len(parts) - 1:
                node[part] = value
            else:
                node = node[part]
    return load_config(data)


def user_keys(data: dict[str, Any]) -> set[str]:
    """The dotted keys a configuration mapping sets: ``{"tempering": {"enabled": False}}`` ->
    ``{"tempering.enabled"}`` (a section's fields one level down, top-level fields as they are).
    """
    keys: set[str] = set()
    for key, value in data.items():
        if key in _SECTIONS and isinstance(value, dict):
            keys.update(f"{key}.{field}" for field in value)
        else:
            keys.add(key)
    return keys


def merge_config_data(config: Config, data: dict[str, Any]) -> Config:
    """``config`` with the keys set in ``data`` (a nested mapping, as in a YAML file) replaced;
    the keys ``data`` does not set keep their value in ``config``."""
    merged = config.model_dump(mode="json")
    for key, value in data.items():
        if key in _SECTIONS and isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return load_config(merged)


def apply_dataset_settings(
    config: Config, settings: dict[str, Any], user_set: AbstractSet[str] = frozenset()
) -> Config:
    """Apply the estimator settings a data set states about its own data, below the user's.

    ``settings`` maps dotted keys to values (``{"frontend.relative_pose_scale": 0.0022}``):
    facts of the data's sensor model that the estimator cannot learn (for example in which
    units an odometry covariance is given), never tuning. Keys in ``user_set`` (the ones the
    user's configuration file or ``--set`` gives) are not applied: the user always wins. The
    applied ones are recorded in ``Config.dataset_settings`` so that the resolved configuration
    written with every result says where they came from (docs/datasets.md, "Data set
    settings"). An unknown key or invalid value raises :class:`ConfigError` naming it.
    """
    applied = {k: v for k, v in sorted(settings.items()) if k not in user_set}
    try:
        out = apply_overrides(config, applied) if applied else config
    except ConfigError as exc:
        raise ConfigError(f"data set settings: {exc}") from exc
    return out.model_copy(update={"dataset_settings": applied})


def load_config(data: dict[str, Any] | None = None) -> Config:
    """Validate a configuration mapping (from YAML, JSON or a run log)."""
    from pydantic import ValidationError

    try:
        return Config.model_validate(data or {})
    except ValidationError as exc:
        msgs = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"invalid configuration: {msgs}") from exc


def read_config_file(path: str) -> dict[str, Any]:
    """The mapping a YAML or JSON configuration file holds (not yet validated)."""
    import yaml

    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh) or {}
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read configuration: {exc}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data
