"""The command line end to end (real files, in-process through typer's runner)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from bpda_slam.app.cli import app
from bpda_slam.datasets.scenario import read_scenario

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
TIMING = {
    "runtime_s",
    "frames_per_s",
    "frontend_ms_p50",
    "frontend_ms_p95",
    "backend_ms_p50",
    "backend_ms_p95",
    "backend_recoveries",
    "births_decisions",
    "ambiguous_decisions",
    "tempered_decisions",
    "discarded_decisions",
    "trajectory",
}


def _ok(args: list[str]) -> str:
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output + repr(res.exception)
    return res.output


def test_datasets_lists_every_preset() -> None:
    out = _ok(["datasets"])
    for p in ("office", "aliased", "noisy-classifier", "clutter", "loop", "large"):
        assert f"sim:{p}" in out


def test_simulate_writes_a_valid_scenario(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    _ok(["simulate", "aliased?frames=60", "--seed", "1", "-o", str(path)])
    ds = read_scenario(path)
    assert len(ds) == 60 and ds.ground_truth_landmarks is not None
    assert ds.skipped_detections == 0


def test_run_on_a_scenario_from_an_independent_writer(tmp_path: Path, monkeypatch) -> None:
    """The plain-mcap writer of docs/formats.md (not the project's writer), then run --out."""
    text = (ROOT / "docs" / "formats.md").read_text()
    section = text[text.index("## Scenario files") :]
    code = section[section.index("```python\n") + len("```python\n") :]
    monkeypatch.chdir(tmp_path)
    exec(compile(code[: code.index("```")], "docs/formats.md", "exec"), {})
    _ok(
        [
            "run",
            "my_run.mcap",
            "--out",
            "r.json",
            "--trajectory-tum",
            "t.txt",
            "--metrics-json",
            "m.json",
            "--quiet",
        ]
    )
    exp = json.loads(Path("r.json").read_text())
    assert set(exp) == {"trajectory", "landmarks", "associations", "config"}
    ds = read_scenario("my_run.mcap")
    assert len(exp["trajectory"]) == len(ds) == len(Path("t.txt").read_text().splitlines())
    n_det = sum(len(f.detections) for f in ds)
    assert len(exp["associations"]) == n_det
    for a in exp["associations"]:
        assert set(a) == {"frame", "index", "landmark"}
        assert 0 <= a["index"] < len(ds[a["frame"]].detections)
    assert exp["config"]["strategy"] == "bpda-gmm"
    m = json.loads(Path("m.json").read_text())
    assert m["ate_rmse"] is None and m["frames"] == len(ds)  # no ground truth in that file


def test_evaluate_reproduces_the_run_metrics(tmp_path: Path) -> None:
    scen = tmp_path / "o.mcap"
    _ok(["simulate", "office?frames=80", "-o", str(scen)])
    _ok(
        [
            "run",
            str(scen),
            "--strategy",
            "nn",
            "--out",
            str(tmp_path / "r.json"),
            "--metrics-json",
            str(tmp_path / "m.json"),
            "--quiet",
        ]
    )
    out = _ok(
        ["evaluate", str(tmp_path / "r.json"), "--scenario", str(scen), "--metrics-json", "-"]
    )
    ev = json.loads(out)
    m = json.loads((tmp_path / "m.json").read_text())
    for k, v in m.items():
        if k in TIMING or k not in ev:
            continue
        if isinstance(v, float):
            assert np.isclose(ev[k], v, rtol=1e-6, atol=1e-6), k
        else:
            assert ev[k] == v, k


def test_bad_override_and_unknown_dataset_fail_clearly() -> None:
    res = runner.invoke(app, ["run", "sim:office?frames=5", "--set", "tempering.nope=1"])
    assert res.exit_code == 2 and "tempering.nope" in res.output
    res = runner.invoke(app, ["run", "sim:nowhere"])
    assert res.exit_code == 2 and "nowhere" in res.output
    res = runner.invoke(app, ["run", "sim:office?frames=5", "--strategy", "magic"])
    assert res.exit_code == 2 and "magic" in res.output


@pytest.mark.slow
def test_log_inspect_and_rerun_from_the_log(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    _ok(["run", "sim:office?frames=60", "--log", str(log), "--quiet"])
    out = _ok(["inspect", str(log), "--json"])
    s = json.loads(out)
    assert s["frames"] == 60 and s["strategy"] == "bpda-gmm" and s["metrics"] is not None
    out = _ok(
        [
            "run",
            str(log),
            "--strategy",
            "nn",
            "--set",
            "tempering.enabled=false",
            "--metrics-json",
            "-",
            "--quiet",
        ]
    )
    assert json.loads(out)["frames"] == 60
