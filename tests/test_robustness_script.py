"""The robustness harness (``scripts/robustness.py``) end to end on a short world: it converts,
runs the real command line, and its table carries the run's metrics and the dead reckoning."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import gtsam
import numpy as np
import pytest

from bpda_slam.datasets.convert import convert

ROOT = Path(__file__).resolve().parents[1]
SOURCE = "sim:office?frames=40"


@pytest.fixture(scope="module")
def harness() -> ModuleType:
    spec = importlib.util.spec_from_file_location("robustness", ROOT / "scripts" / "robustness.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["robustness"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_dead_reckoning_matches_an_independent_composition(
    harness: ModuleType, tmp_path: Path
) -> None:
    out = tmp_path / "o.mcap"
    convert(SOURCE, out, odometry_scale=3.0)
    facts = harness.source_facts(out)
    from bpda_slam.datasets.scenario import read_scenario

    ds = read_scenario(out)
    pose = gtsam.Pose3()
    err = []
    for f in ds:
        pose = pose.compose(gtsam.Pose3(f.odometry.T_prev_curr))
        err.append(np.linalg.norm(pose.translation() - f.T_world_body_gt[:3, 3]))
    assert facts["has_ids"] is True
    assert facts["dr_ate"] == pytest.approx(float(np.sqrt(np.mean(np.square(err)))), rel=1e-9)
    assert facts["dr_ate_aligned"] <= facts["dr_ate"]


def test_harness_table_carries_the_runs_metrics(harness: ModuleType, tmp_path: Path) -> None:
    work = tmp_path / "work"
    report = tmp_path / "r.json"
    args = ["--sources", SOURCE, "--scales", "1,1", "0.01,0.25", "--no-reference"]
    code = harness.main([*args, "--work", str(work), "--json", str(report)])
    assert code == 0
    doc = json.loads(report.read_text(encoding="utf-8"))
    rows = doc["rows"]
    assert [(r["scales"], r["strategy"]) for r in rows] == [
        ([1.0, 1.0], None),
        ([1.0, 1.0], "oracle"),
        ([0.01, 0.25], None),
        ([0.01, 0.25], "oracle"),
    ]
    for r in rows:
        assert r["error"] is None and r["metrics"]["frames"] == 40
    md = harness.render(doc)
    assert doc["command"] in md
    line = next(ln for ln in md.splitlines() if ln.startswith(f"| {SOURCE} | 0.01 | 0.25 | oracle"))
    assert f"| {harness._fmt(rows[3]['metrics']['ari'])} |" in line
    assert f"| {harness._fmt(rows[3]['dead_reckoning']['dr_ate'])} |" in line
