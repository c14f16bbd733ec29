"""The command line's one convention (README, "The command line at a glance"), checked on every
command the typer app registers: ``-h``, defaults in the help, ``--out`` for outputs,
``--strategy``/``--config``/``--set`` where the estimator runs, hidden old spellings; then the
wrong-file errors and ``inspect --json`` on real files, and ``view`` on a scenario file and on
two run logs through a real viewer process."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import typer.main
from typer.testing import CliRunner

from bpda_slam.app.cli import app
from bpda_slam.datasets.scenario import read_scenario

runner = CliRunner()
GROUP: Any = typer.main.get_command(app)  # typer's click group (typer vendors click)
COMMANDS = sorted(GROUP.commands)
WORLD = "sim:office?frames=30"
WIDE = {"COLUMNS": "250"}

RUNS_ESTIMATOR = {"run", "demo", "view"}
NO_ESTIMATOR = {
    "datasets": "lists the registered data sets",
    "simulate": "writes a simulated world; nothing is estimated",
    "convert": "rewrites a data set's inputs with scaled covariances",
    "evaluate": "scores an exported result against ground truth",
    "inspect": "reads a file; on a scenario it runs only the noise calibration's fixed first "
    "pass (DESIGN.md §2.9), whose settings are not the user's to choose",
    "bench": "a suite fixes the strategies and settings it compares; --strategies picks those "
    "of a custom comparison",
    "bench-viewer": "times the viewer's own re-runs of the log's settings",
    "serve": "each run is requested over HTTP with its own strategy and overrides",
}
NAMED_OUTPUTS = {
    ("run", "--log"): "a run log: another kind of output beside the export",
    ("run", "--trajectory-tum"): "the trajectory in TUM format beside the export",
    ("run", "--metrics-json"): "the metrics, FILE or - for stdout, beside the export",
    ("evaluate", "--metrics-json"): "the metrics, FILE or - for stdout, beside the table",
}
HIDDEN_ALIASES = {("simulate", "--output"), ("run", "--export"), ("demo", "--dataset")}


def _invoke(args: list[str], **kw: Any) -> Any:
    return runner.invoke(app, args, catch_exceptions=False, **kw)


def _ok(args: list[str]) -> str:
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output + repr(res.exception)
    return res.output


def _command(name: str) -> Any:
    return GROUP.commands[name]


def _visible(cmd: Any) -> list[Any]:
    return [p for p in cmd.params if not getattr(p, "hidden", False) and p.name != "help"]


def _help_rows(name: str) -> list[str]:
    """The rows of the argument and option panels of ``bpda-slam NAME -h`` (a row that wraps
    is joined with its continuation lines)."""
    out = _invoke([name, "-h"], env=WIDE).output
    rows: list[str] = []
    for line in out.splitlines():
        if not line.startswith("│"):
            continue
        body = line.strip("│").rstrip()
        if re.match(r"^ {1,8}\S", body):  # a continuation starts in the help column
            rows.append(body.strip())
        elif rows:
            rows[-1] += " " + body.strip()
    return rows


def _is_argument(param: Any) -> bool:
    return param.param_type_name == "argument"


def _row(rows: list[str], param: Any) -> str:
    names = (
        [param.metavar or param.name.upper()]
        if _is_argument(param)
        else [*param.opts, *param.secondary_opts]
    )
    found = [
        r for r in rows if set(r.replace("*", " ").split()[:3]) & {n.strip("[]") for n in names}
    ]
    assert len(found) == 1, (param.name, names, rows)
    return found[0]


# ------------------------------------------------------------------------------- the walk
def test_every_command_is_classified_as_running_the_estimator_or_not() -> None:
    assert set(COMMANDS) == RUNS_ESTIMATOR | set(NO_ESTIMATOR)
    assert not RUNS_ESTIMATOR & set(NO_ESTIMATOR)


@pytest.mark.parametrize("name", [None, *COMMANDS])
def test_dash_h_is_help_and_exits_0(name: str | None) -> None:
    args = [] if name is None else [name]
    short = _invoke([*args, "-h"], env=WIDE)
    assert short.exit_code == 0, short.output
    assert "Usage:" in short.output
    assert short.output == _invoke([*args, "--help"], env=WIDE).output


@pytest.mark.parametrize("name", COMMANDS)
def test_help_shows_every_default(name: str) -> None:
    """Every visible argument and option shows ``[default: ...]`` in its help row: the value
    itself when it has one, else (``show_default`` text) what happens without it. Required
    ones say so instead."""
    rows = _help_rows(name)
    for param in _visible(_command(name)):
        row = _row(rows, param)
        if param.required or "(required)" in (getattr(param, "help", None) or ""):
            assert "[required]" in row or "(required)" in row, row
            continue
        assert "[default: " in row, row
        is_bool = isinstance(param.default, bool)
        if param.default is not None and not (is_bool and not param.default):
            assert param.show_default is True, (name, param.name, "hides its value")
            shown = str(param.default) if not is_bool else param.opts[0].lstrip("-")
            assert f"[default: {shown}]" in row, row


@pytest.mark.parametrize("name", COMMANDS)
def test_outputs_are_named_out(name: str) -> None:
    """An option whose help says it writes is ``--out`` (with ``-o``), or a named output of
    another kind in the allow-list."""
    for param in _visible(_command(name)):
        if _is_argument(param):
            continue
        help_text = (param.help or "").lower()
        long_name = next(o for o in param.opts if o.startswith("--"))
        if long_name == "--out":
            assert "-o" in param.opts, (name, param.opts)
            assert help_text.startswith("write"), (name, help_text)
        elif help_text.startswith("write") or "output" in help_text.split(":")[0]:
            assert (name, long_name) in NAMED_OUTPUTS, (name, long_name, help_text)


def test_the_named_outputs_allow_list_is_not_stale() -> None:
    for name, option in NAMED_OUTPUTS:
        opts = {o for p in _command(name).params if not _is_argument(p) for o in p.opts}
        assert option in opts, (name, option)


@pytest.mark.parametrize("name", sorted(RUNS_ESTIMATOR))
def test_estimator_commands_take_strategy_config_and_set(name: str) -> None:
    opts = {o for p in _visible(_command(name)) if not _is_argument(p) for o in p.opts}
    assert {"--strategy", "--config", "--set"} <= opts


def test_commands_that_do_not_run_the_estimator_do_not_pretend_to() -> None:
    for name in NO_ESTIMATOR:
        opts = {o for p in _command(name).params if not _is_argument(p) for o in p.opts}
        assert not {"--strategy", "--set", "--config"} & opts, name


@pytest.mark.parametrize(("name", "option"), sorted(HIDDEN_ALIASES))
def test_old_spellings_are_hidden(name: str, option: str) -> None:
    param = next(p for p in _command(name).params if option in getattr(p, "opts", ()))
    assert getattr(param, "hidden", False)
    rows = _help_rows(name)
    assert not any(option in r.split()[:3] for r in rows), rows


def test_old_spellings_still_parse(tmp_path: Path) -> None:
    new, old = tmp_path / "new.mcap", tmp_path / "old.mcap"
    _ok(["simulate", "office?frames=10", "--out", str(new)])
    _ok(["simulate", "office?frames=10", "--output", str(old)])
    assert len(read_scenario(new)) == len(read_scenario(old)) == 10
    _ok(["run", str(new), "--export", str(tmp_path / "a.json"), "--quiet"])
    _ok(["run", str(new), "-o", str(tmp_path / "b.json"), "--quiet"])
    a = json.loads((tmp_path / "a.json").read_text())
    b = json.loads((tmp_path / "b.json").read_text())
    assert a["associations"] == b["associations"] and len(a["trajectory"]) == 10
    out = _ok(["demo", "--dataset", "sim:office?frames=10", "--no-view"])
    assert "bpda-gmm on sim:office?frames=10" in out
    res = runner.invoke(app, ["simulate", "office?frames=5", "--out", "x", "--output", "y"])
    assert res.exit_code == 2 and "give one" in res.output


# ------------------------------------------------------------------- demo takes the settings
def _table(out: str) -> dict[str, str]:
    rows = {}
    for line in out.splitlines():
        cells = [c.strip() for c in line.strip().strip("│").split("│")]
        timing = cells[0].startswith(("runtime", "frames/s")) or "ms p95" in cells[0]
        if len(cells) == 2 and cells[0] and not timing:
            rows[cells[0]] = cells[1]
    return rows


def test_demo_takes_strategy_and_set() -> None:
    """``demo --no-view`` runs with the chosen strategy and overrides: the same metrics as
    ``run`` with them, different ones from the default, and the values in use printed."""
    args = ["--strategy", "nn", "--set", "tempering.enabled=false", "--set", "calibration.mode=off"]
    demo = _ok(["demo", WORLD, "--no-view", *args])
    assert f"nn on {WORLD}" in demo
    assert 'strategy nn; tempering.enabled=false, calibration.mode="off"' in demo
    run = _ok(["run", WORLD, *args])
    default = _ok(["demo", WORLD, "--no-view"])
    assert _table(demo) == _table(run) and _table(demo)["noise calibration"] == "off"
    assert _table(default) != _table(demo) and _table(default)["noise calibration"] == "auto"
    bad = runner.invoke(app, ["demo", WORLD, "--no-view", "--set", "tempering.nope=1"])
    assert bad.exit_code == 2 and "tempering.nope" in bad.output


# ------------------------------------------------------------------------ real small files
@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A scenario file, a ROS 2 bag, a run log, a result export, a text file and a folder."""
    d = tmp_path_factory.mktemp("kinds")
    f = {
        "scenario": d / "scen.mcap",
        "bag": d / "bag.mcap",
        "log": d / "log.mcap",
        "export": d / "r.json",
        "text": d / "notes.txt",
        "dir": d / "folder",
        "missing": d / "nope.mcap",
    }
    _ok(["simulate", WORLD, "--out", str(f["scenario"])])
    _ok(["convert", str(f["scenario"]), "--format", "ros2", "--out", str(f["bag"])])
    _ok(["run", str(f["scenario"]), "--log", str(f["log"]), "--out", str(f["export"]), "--quiet"])
    f["text"].write_text("hello\n", encoding="utf-8")
    f["dir"].mkdir()
    return f


@pytest.mark.parametrize(
    ("kind", "text_head", "json_kind"),
    [
        ("log", ": run log", "run log"),
        ("scenario", ": scenario file", "scenario file"),
        ("bag", ": ROS 2 bag, 3 topics", "ROS 2 bag"),
    ],
)
def test_inspect_prints_text_by_default_and_json_with_json(
    files: dict[str, Path], kind: str, text_head: str, json_kind: str
) -> None:
    path = files[kind]
    text = _ok(["inspect", str(path)])
    assert text.splitlines()[0] == f"{path}{text_head}"
    with pytest.raises(json.JSONDecodeError):
        json.loads(text)
    info = json.loads(_ok(["inspect", str(path), "--json"]))
    assert info["kind"] == json_kind and info["path"] == str(path)
    if kind == "bag":
        assert {t["name"] for t in info["topics"]} >= {"/odom", "/detections"}
    else:
        assert info["frames"] == 30
    if kind == "scenario":
        assert info["detections"] > 0 and info["noise_calibration"]["summary"]
        assert "noise calibration: " in text


def test_file_kind_tells_every_kind_apart(files: dict[str, Path], tmp_path: Path) -> None:
    """From the first bytes and the records before the first message: a plain MCAP file
    with a message and no bpda metadata is no run log, a file cut after its header is
    undecided, and a run log cut short is still a run log."""
    from mcap.writer import Writer

    from bpda_slam.app.cli.files import Kind, file_kind

    expected = {
        "log": Kind.RUN_LOG,
        "scenario": Kind.SCENARIO,
        "bag": Kind.ROS2_BAG,
        "export": Kind.JSON,
        "text": Kind.TEXT,
        "dir": Kind.DIRECTORY,
        "missing": Kind.MISSING,
    }
    assert {k: file_kind(files[k]) for k in expected} == expected
    plain = tmp_path / "plain.mcap"
    with open(plain, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="test")
        channel = w.register_channel("/x", "json", w.register_schema("x", "jsonschema", b"{}"))
        w.add_message(channel, log_time=0, data=b"{}", publish_time=0)
        w.finish()
    assert file_kind(plain) is Kind.OTHER_MCAP
    data = files["log"].read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 3])
    assert file_kind(tmp_path / "cut.mcap") is Kind.RUN_LOG
    scen = files["scenario"].read_bytes()
    (tmp_path / "head.mcap").write_bytes(scen[:40])
    assert file_kind(tmp_path / "head.mcap") is Kind.MCAP
    (tmp_path / "bin.dat").write_bytes(bytes(range(256)) * 4)
    assert file_kind(tmp_path / "bin.dat") is Kind.BINARY


EXPORT = "a result export (JSON written by `run --out`)"
RUN_LOG = "a run log (MCAP written by `run --log`)"
DATA = "a data set ("
FILE = "a run log, a scenario file or a ROS 2 bag"
NO = "no such file or directory (expected "
DIR = "is a directory (expected "
YAML = "a YAML configuration file"
EVAL = ["evaluate", "{x}", "--scenario", "{scenario}"]
EVAL_ON = ["evaluate", "{export}", "--scenario", "{x}"]
CONFIG = ["run", "{scenario}", "--config", "{x}", "--quiet"]
CONVERT = ["convert", "{x}", "--out", "{dir}/c.mcap"]
VIEW = ["view", "{x}", "--port", "0"]
VIEW_TWO = ["view", "{log}", "{x}", "--port", "0"]
CASES = [
    # (argv with {x} for the file, the file's key, the words expected after "PATH: ")
    (EVAL, "log", f"not {EXPORT}: it is a run log"),
    (EVAL, "scenario", f"not {EXPORT}: it is a scenario file"),
    (EVAL, "missing", f"{NO}{EXPORT})"),
    (EVAL, "dir", f"{DIR}{EXPORT})"),
    (EVAL_ON, "export", f"not {DATA}"),
    (EVAL_ON, "missing", f"{NO}{DATA}"),
    (["run", "{x}", "--quiet"], "export", f"not {DATA}"),
    (["run", "{x}", "--quiet"], "text", f"not {DATA}"),
    (["run", "{x}", "--quiet"], "missing", f"{NO}{DATA}"),
    (["run", "{x}", "--quiet"], "dir", f"{DIR}{DATA}"),
    (CONFIG, "log", f"not {YAML}: it is a run log"),
    (CONFIG, "missing", f"{NO}{YAML})"),
    (CONFIG, "dir", f"{DIR}{YAML})"),
    (CONVERT, "export", f"not {DATA}"),
    (CONVERT, "missing", f"{NO}{DATA}"),
    (CONVERT, "dir", f"{DIR}{DATA}"),
    (["inspect", "{x}"], "export", f"not {FILE}: it is a JSON file"),
    (["inspect", "{x}"], "text", f"not {FILE}: it is a text file"),
    (["inspect", "{x}"], "missing", f"{NO}{FILE})"),
    (["inspect", "{x}"], "dir", f"{DIR}{FILE})"),
    (VIEW, "export", f"not {FILE}: it is a JSON file"),
    (VIEW, "missing", f"{NO}{FILE})"),
    (VIEW, "dir", f"{DIR}{FILE})"),
    (VIEW_TWO, "scenario", f"not {RUN_LOG}: it is a scenario file"),
    (VIEW_TWO, "missing", f"{NO}{RUN_LOG})"),
    (["bench-viewer", "{x}"], "scenario", f"not {RUN_LOG}: it is a scenario file"),
    (["bench-viewer", "{x}"], "export", f"not {RUN_LOG}: it is a JSON file"),
    (["bench-viewer", "{x}"], "missing", f"{NO}{RUN_LOG})"),
    (["bench-viewer", "{x}"], "dir", f"{DIR}{RUN_LOG})"),
    (["simulate", WORLD, "--out", "{x}"], "dir", "is a directory (expected the file to write"),
    (["run", "{scenario}", "--out", "{x}", "--quiet"], "dir", "is a directory (expected the file"),
    (["serve", "--logs", "{x}", "--port", "0"], "text", "not a folder (expected the folder"),
    (["bench", "--out", "{x}"], "text", "not a folder (expected the folder"),
]


@pytest.mark.parametrize(("argv", "key", "expected"), CASES)
def test_errors_name_the_file_and_what_was_expected(
    files: dict[str, Path], argv: list[str], key: str, expected: str
) -> None:
    """Exit code 2, one ``error: PATH: ...`` line that says what the file is and what was
    expected, no traceback and (for ``view``) no viewer started."""
    args = [a.format(x=files[key], **files) for a in argv]
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output + repr(res.exception)
    assert f"error: {files[key]}: {expected}" in res.output, res.output
    assert "Traceback" not in res.output and "bpda-slam viewer (" not in res.output


def test_a_missing_output_folder_is_named_before_the_run(files: dict[str, Path]) -> None:
    target = files["dir"] / "no" / "r.json"
    res = runner.invoke(app, ["run", str(files["scenario"]), "--out", str(target)])
    assert res.exit_code == 2
    assert f"{target}: cannot write the result export: the folder {target.parent}" in res.output


# ------------------------------------------------------------------------ view, real process
VIEW_CMD = [sys.executable, "-m", "bpda_slam.app.cli", "view"]


class ViewProcess:
    """``bpda-slam view ...`` in a subprocess; ``url_port`` waits for the printed URL."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(
            [*VIEW_CMD, *args, "--port", "0"],
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    def output(self) -> str:
        return "".join(self.lines)

    def url_port(self, timeout: float = 120.0) -> int:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = re.search(r"bpda-slam viewer \(.*\): http://127\.0\.0\.1:(\d+)", self.output())
            if m:
                return int(m.group(1))
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"no viewer URL:\n{self.output()}")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        code = self.proc.wait(timeout=30)
        self._reader.join(timeout=5)
        return code


def test_view_on_a_scenario_runs_it_first_then_serves_the_run(files: dict[str, Path]) -> None:
    """A scenario file is run into a temporary run log before the viewer starts (said on
    stderr), the browser gets frames of that run, and the log is gone when the viewer stops."""
    from bpda_slam.viewer.protocol_client import ProtocolClient

    view = ViewProcess([str(files["scenario"]), "--strategy", "nn"], files["dir"])
    try:
        port = view.url_port()
        out = view.output()
        notice = re.search(r"running it with nn into the temporary run log (\S+\.mcap)", out)
        assert notice, out
        assert out.index("temporary run log") < out.index("bpda-slam viewer (")
        run_log = Path(notice.group(1))
        assert run_log.is_file()
        with ProtocolClient(port) as client:
            client.html_containing("<b>frame ", timeout=60)
    finally:
        view.stop()
    assert not run_log.exists() and not run_log.parent.exists()


def test_a_view_stopped_during_its_run_removes_the_temporary_log(tmp_path: Path) -> None:
    scenario = tmp_path / "long.mcap"
    _ok(["simulate", "office?frames=400", "--out", str(scenario)])
    view = ViewProcess([str(scenario)], tmp_path)
    try:
        deadline = time.monotonic() + 120
        while "temporary run log" not in view.output() and time.monotonic() < deadline:
            assert view.proc.poll() is None, view.output()
            time.sleep(0.05)
        notice = re.search(r"temporary run log (\S+\.mcap)", view.output())
        assert notice, view.output()
        assert "bpda-slam viewer (" not in view.output()  # still running the estimator
    finally:
        view.stop()
    assert not Path(notice.group(1)).parent.exists(), view.output()


def test_view_strategy_on_two_logs_is_refused(files: dict[str, Path]) -> None:
    res = runner.invoke(app, ["view", str(files["log"]), str(files["log"]), "--strategy", "nn"])
    assert res.exit_code == 2 and "apply to one FILE" in res.output


def test_view_two_logs_side_by_side(files: dict[str, Path], tmp_path: Path) -> None:
    """Two run logs of the same inputs open in one viewer; two of different inputs are
    refused with a message naming both, before any browser could use the server."""
    from bpda_slam.viewer.protocol_client import ProtocolClient

    other = tmp_path / "nn.mcap"
    _ok(["run", str(files["scenario"]), "--strategy", "nn", "--log", str(other), "--quiet"])
    view = ViewProcess([str(files["log"]), str(other)], tmp_path)
    try:
        port = view.url_port()
        with ProtocolClient(port) as client:
            client.html_containing("<b>frame ", timeout=60)
        assert view.proc.poll() is None, view.output()
    finally:
        view.stop()
    different = tmp_path / "other-world.mcap"
    _ok(["run", "sim:office?frames=20&seed=7", "--log", str(different), "--quiet"])
    proc = subprocess.run(
        [*VIEW_CMD, str(files["log"]), str(different), "--port", "0"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "COLUMNS": "250"},
    )
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "error: " in proc.stderr and "Traceback" not in proc.stderr
    assert different.name in proc.stderr and files["log"].name in proc.stderr
    assert "bpda-slam viewer (" not in proc.stdout + proc.stderr  # refused before serving
