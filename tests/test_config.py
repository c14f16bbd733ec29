"""Tests of the configuration (core/config.py) and of how a run's configuration is built from
the defaults, a data set's settings, a configuration file and ``--set`` (app/run.py
``build_config``; docs/datasets.md "Data set settings")."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from bpda_slam.app.run import build_config, describe_dataset_settings, export_dict, run
from bpda_slam.core.config import (
    Config,
    ConfigError,
    apply_dataset_settings,
    merge_config_data,
    user_keys,
)
from bpda_slam.datasets.base import InMemoryDataset, dataset_settings
from bpda_slam.datasets.registry import open_dataset

SETTINGS = {"frontend.relative_pose_scale": 0.25, "frontend.relative_pose_uncertainty": True}


@pytest.fixture(scope="module")
def stating() -> InMemoryDataset:
    """A short simulated world that states two settings of its data."""
    ds = open_dataset("sim:office?frames=30", seed=1)
    return dataclasses.replace(ds, settings=dict(SETTINGS))


def test_user_keys_and_merge_keep_what_a_file_does_not_set() -> None:
    data = {"frontend": {"alpha": 2.0}, "seed": 4}
    assert user_keys(data) == {"frontend.alpha", "seed"}
    base = apply_dataset_settings(Config(), SETTINGS)
    merged = merge_config_data(base, data)
    assert merged.frontend.alpha == 2.0 and merged.seed == 4
    assert merged.frontend.relative_pose_scale == 0.25  # not in the file: kept
    with pytest.raises(ConfigError, match="frontend"):
        merge_config_data(base, {"frontend": {"alpha": -1}})


def test_dataset_settings_apply_below_the_user(stating: InMemoryDataset, tmp_path: Path) -> None:
    assert Config().frontend.relative_pose_uncertainty is False  # the estimator's default
    cfg = build_config(dataset=stating)
    assert cfg.frontend.relative_pose_uncertainty is True
    assert cfg.frontend.relative_pose_scale == 0.25
    assert cfg.dataset_settings == SETTINGS
    assert cfg.resolved()["dataset_settings"] == SETTINGS  # written with every result

    # --set wins, and the overridden key is not recorded as applied
    cfg = build_config(dataset=stating, overrides=["frontend.relative_pose_scale=0.5"])
    assert cfg.frontend.relative_pose_scale == 0.5
    assert cfg.frontend.relative_pose_uncertainty is True
    assert cfg.dataset_settings == {"frontend.relative_pose_uncertainty": True}
    note = describe_dataset_settings(stating, cfg)
    assert note is not None and "relative_pose_scale=0.25 (overridden by yours)" in note

    # a configuration file wins for the keys it sets, and only for those
    path = tmp_path / "c.yaml"
    path.write_text("frontend:\n  relative_pose_uncertainty: false\n  alpha: 3.0\n")
    cfg = build_config(dataset=stating, config_file=str(path))
    assert cfg.frontend.relative_pose_uncertainty is False and cfg.frontend.alpha == 3.0
    assert cfg.frontend.relative_pose_scale == 0.25
    assert cfg.dataset_settings == {"frontend.relative_pose_scale": 0.25}

    # switched off: the defaults
    off = build_config(dataset=stating, use_dataset_settings=False)
    assert off.model_dump() == Config().model_dump()
    note = describe_dataset_settings(stating, off, enabled=False)
    assert note is not None and "not applied" in note

    # a configuration file copied from an earlier result cannot claim provenance
    path.write_text(json.dumps({"dataset_settings": SETTINGS}))
    assert build_config(config_file=str(path)).dataset_settings == {}


def test_a_dataset_without_settings_changes_nothing() -> None:
    ds = open_dataset("sim:office?frames=5", seed=1)
    assert dataset_settings(ds) == {}
    assert build_config(dataset=ds).model_dump() == Config().model_dump()
    assert describe_dataset_settings(ds, build_config(dataset=ds)) is None


def test_invalid_dataset_settings_fail_naming_the_key(stating: InMemoryDataset) -> None:
    bad = dataclasses.replace(stating, settings={"frontend.nope": 1})
    with pytest.raises(ConfigError, match=r"data set settings.*frontend\.nope"):
        build_config(dataset=bad)
    bad = dataclasses.replace(stating, settings={"frontend.relative_pose_scale": -1.0})
    with pytest.raises(ConfigError, match="relative_pose_scale"):
        build_config(dataset=bad)
    # the user's value for that key is taken instead, so the bad one is never applied
    cfg = build_config(dataset=bad, overrides={"frontend.relative_pose_scale": 2.0})
    assert cfg.frontend.relative_pose_scale == 2.0 and cfg.dataset_settings == {}


def test_the_run_and_its_export_carry_the_applied_settings(stating: InMemoryDataset) -> None:
    cfg = build_config(dataset=stating)
    outcome = run(stating, cfg)
    exported = export_dict(outcome.summary)["config"]
    assert exported["dataset_settings"] == SETTINGS
    assert exported["frontend"]["relative_pose_scale"] == 0.25
    assert exported["frontend"]["relative_pose_uncertainty"] is True
