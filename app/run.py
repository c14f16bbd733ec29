"""Compose a data set, an estimator and sinks into a run; evaluate and export results.

The CLI, the service, the benchmark and the tests all call these functions (STYLE.md: a thin
CLI over library functions).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bpda_slam.core.config import (
    Config,
    ConfigError,
    Strategy,
    apply_dataset_settings,
    apply_overrides,
    merge_config_data,
    override_pairs,
    read_config_file,
    user_keys,
)
from bpda_slam.core.geometry import T_from_quat, quat_from_T
from bpda_slam.core.pipeline import RunOutcome, run_estimator
from bpda_slam.core.types import Dataset, RunSummary, Sink
from bpda_slam.datasets.base import dataset_settings
from bpda_slam.datasets.registry import open_dataset


class RunError(ValueError):
    """A run could not be set up (bad strategy name, unreadable export, ...)."""


def build_config(
    *,
    strategy: str | None = None,
    config_file: str | None = None,
    overrides: Sequence[str] | dict[str, Any] | None = None,
    seed: int | None = None,
    base: Config | None = None,
    dataset: Dataset | None = None,
    use_dataset_settings: bool = True,
) -> Config:
    """The resolved configuration, lowest first: ``base`` (or the defaults) < the data set's
    settings (:func:`dataset_settings`, unless ``use_dataset_settings`` is false) < the
    configuration file < ``overrides`` < ``strategy``/``seed``.

    The file and the overrides change only the keys they set, so a data set's setting holds
    unless the user gives that key; ``Config.dataset_settings`` records which were applied.
    """
    config = base if base is not None else Config()
    file_data = read_config_file(config_file) if config_file else {}
    pairs = (
        override_pairs(list(overrides) if not isinstance(overrides, dict) else overrides)
        if overrides
        else {}
    )
    applied: dict[str, Any] = {}
    if dataset is not None and use_dataset_settings:
        config = apply_dataset_settings(
            config, dataset_settings(dataset), user_keys(file_data) | set(pairs)
        )
        applied = dict(config.dataset_settings)
    if file_data:
        try:
            config = merge_config_data(config, file_data)
        except ConfigError as exc:
            raise ConfigError(f"{config_file}: {exc}") from exc
    if pairs:
        config = apply_overrides(config, pairs)
    updates: dict[str, Any] = {"dataset_settings": applied}
    if strategy is not None:
        try:
            updates["strategy"] = Strategy(strategy)
        except ValueError as exc:
            names = ", ".join(s.value for s in Strategy)
            raise RunError(f"unknown strategy {strategy!r} (one of: {names})") from exc
    if seed is not None:
        updates["seed"] = seed
    return config.model_copy(update=updates)


def describe_dataset_settings(dataset: Dataset, config: Config, enabled: bool = True) -> str | None:
    """One line naming the settings ``dataset`` states and whether ``config`` applied each
    (``None`` when it states none); the CLI prints it. ``enabled`` is false when the user
    switched them off (``--no-dataset-settings``)."""
    stated = dataset_settings(dataset)
    if not stated:
        return None
    items = ", ".join(
        f"{k}={json.dumps(v)}"
        + ("" if not enabled or k in config.dataset_settings else " (overridden by yours)")
        for k, v in sorted(stated.items())
    )
    if not enabled:
        return f"{dataset.name}: settings of its data not applied (--no-dataset-settings): {items}"
    return (
        f"{dataset.name}: applying settings of its data (--no-dataset-settings to ignore): {items}"
    )


def run(
    dataset: Dataset | str,
    config: Config,
    sinks: Sequence[Sink] = (),
    *,
    log: str | Path | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> RunOutcome:
    """Run ``config.strategy`` over ``dataset`` (a data set or a spec such as ``sim:office``).

    With ``log``, a run log (DESIGN.md §6) is written incrementally to that path, the metrics
    included once the run has finished.
    """
    ds = open_dataset(dataset) if isinstance(dataset, str) else dataset
    if log is None:
        return run_estimator(ds, config, sinks, should_stop=should_stop)
    from bpda_slam.datasets.runlog import RunLogWriter

    writer = RunLogWriter(log)
    try:
        outcome = run_estimator(ds, config, [*sinks, writer], should_stop=should_stop)
        writer.write_metrics(outcome.metrics)
    finally:
        writer.close()
    return outcome


# ---------------------------------------------------------------------- export (DESIGN.md §6)
def export_dict(summary: RunSummary) -> dict[str, Any]:
    """The result export of DESIGN.md §6."""
    return {
        "trajectory": [
            {
                "frame": int(f),
                "stamp": float(s),
                "translation": T[:3, 3].tolist(),
                "rotation": quat_from_T(T).tolist(),
            }
            for f, s, T in zip(summary.frames, summary.stamps, summary.trajectory, strict=True)
        ],
        "landmarks": [
            {
                "id": lm.id,
                "position": np.asarray(lm.mean).tolist(),
                "covariance": np.asarray(lm.covariance).reshape(-1).tolist(),
                "class_probs": lm.class_probs.tolist(),
                "count": lm.count,
            }
            for lm in summary.landmarks
        ],
        "associations": [
            {"frame": int(f), "index": int(i), "landmark": None if j is None else int(j)}
            for f, i, j in sorted(summary.associations)
        ],
        "config": summary.config,
    }


def write_export(summary: RunSummary, path: str | Path) -> None:
    Path(path).write_text(json.dumps(export_dict(summary)), encoding="utf-8")


def write_tum(summary: RunSummary, path: str | Path) -> None:
    """``stamp tx ty tz qx qy qz qw`` per line (TUM format, readable by evo)."""
    lines = []
    for s, T in zip(summary.stamps, summary.trajectory, strict=True):
        q = quat_from_T(T)
        lines.append(" ".join(f"{v:.9f}" for v in [s, *T[:3, 3], *q]))
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def summary_from_export(path: str | Path, dataset: Dataset) -> tuple[RunSummary, Config]:
    """Rebuild what :func:`~bpda_slam.core.pipeline.run_metrics` needs from a result export
    (``bpda-slam evaluate``)."""
    from bpda_slam.core.config import load_config
    from bpda_slam.core.types import LandmarkState, LandmarkStatus

    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise RunError(f"{path}: cannot read result export: {exc}") from exc
    try:
        traj = data["trajectory"]
        T = np.stack(
            [T_from_quat(np.array(p["translation"]), np.array(p["rotation"])) for p in traj]
        )
        lms = tuple(
            LandmarkState(
                id=int(lm["id"]),
                mean=np.asarray(lm["position"], dtype=float),
                covariance=np.asarray(lm.get("covariance", np.eye(3).ravel()), dtype=float).reshape(
                    3, 3
                ),
                class_counts=np.asarray(lm["class_probs"], dtype=float),
                count=float(lm.get("count", 0.0)),
                status=LandmarkStatus.CONFIRMED,
                created_frame=0,
                last_seen_frame=0,
            )
            for lm in data["landmarks"]
        )
        assoc = tuple(
            (int(a["frame"]), int(a["index"]), a["landmark"]) for a in data["associations"]
        )
        config = load_config(data.get("config") or {})
    except (KeyError, TypeError, ValueError) as exc:
        raise RunError(f"{path}: malformed result export: {exc}") from exc
    summary = RunSummary(
        frames=np.array([int(p["frame"]) for p in traj]),
        stamps=np.array([float(p["stamp"]) for p in traj]),
        trajectory=T,
        online_trajectory=T,
        landmarks=lms,
        associations=assoc,
        frontend_ms=np.zeros(0),
        backend_ms=np.zeros(0),
        skipped_detections=int(getattr(dataset, "skipped_detections", 0)),
        backend_recoveries=0,
        runtime_s=0.0,  # an export has no timing; timing metrics come out empty
        config=data.get("config") or {},
    )
    return summary, config
