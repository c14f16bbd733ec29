"""What a path holds, decided before a command opens it, and the one wording of every
"wrong file" error: the path, what it is, and what the command expected.

A command checks its inputs with :func:`require` before it starts anything (a server, a run),
so a run log given where a result export belongs, a missing path or a directory fails at once
with a sentence such as ``r.mcap: not a result export (JSON written by `run --out`): it is a
run log``. Errors found later, inside a file of the right kind, come from the readers, which
name the file, frame and field themselves.
"""

from __future__ import annotations

import enum
import os
from pathlib import Path
from typing import NoReturn

import typer

SNIFF_BYTES = 4096
"""How much of a file's start decides between JSON, other text and binary."""
SNIFF_RECORDS = 256
"""MCAP records read from a file's start to find its first message. The project's writers
put their metadata records (``bpda.scenario``, ``bpda.run``, ``bpda.ros2_bag``) before any
message (docs/formats.md, docs/runlog.md)."""


class Kind(enum.Enum):
    """What a path holds; the value completes "it is ..."."""

    MISSING = "missing"
    DIRECTORY = "a directory"
    RUN_LOG = "a run log"
    SCENARIO = "a scenario file"
    ROS2_BAG = "a ROS 2 bag"
    OTHER_MCAP = "an MCAP file without the metadata of a run log or a scenario file"
    MCAP = "an MCAP file"  # ends or is damaged before its first message: kind undecided
    JSON = "a JSON file"
    TEXT = "a text file"
    BINARY = "a binary file that is not MCAP"
    UNREADABLE = "a file that cannot be read"


RESULT_EXPORT = "a result export (JSON written by `run --out`)"
RUN_LOG = "a run log (MCAP written by `run --log`)"
DATA_SET = (
    "a data set (a registered name such as sim:office, a scenario .mcap, a run log or a ROS 2 bag)"
)
INSPECTABLE = "a run log, a scenario file or a ROS 2 bag"
CONFIG_FILE = "a YAML configuration file"

DATA_KINDS = frozenset({Kind.RUN_LOG, Kind.SCENARIO, Kind.ROS2_BAG, Kind.OTHER_MCAP, Kind.MCAP})
"""Kinds the data set readers are tried on (a run log replays its inputs; an MCAP file of
another kind gets the scenario reader's own words)."""
LOG_KINDS = frozenset({Kind.RUN_LOG, Kind.MCAP})
"""Kinds the run-log reader is tried on (an undecided MCAP file gets the reader's own words)."""


def fail(message: str, code: int = 2) -> NoReturn:
    """Print ``error: message`` on stderr and exit with ``code`` (2: bad input)."""
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


def file_kind(path: str | os.PathLike[str]) -> Kind:
    """What ``path`` holds, from its first bytes and, for MCAP, its records up to the first
    message: a run log has a ``bpda.run`` metadata record before it (its writer puts it
    there), a scenario file a ``bpda.scenario`` one and no ``bpda.run``, a ROS 2 bag the
    ``ros2`` profile. A file that reaches a message without ``bpda.run`` is no run log."""
    from bpda_slam.datasets.mcap_io import MAGIC

    p = Path(path)
    if p.is_dir():
        from bpda_slam.datasets.ros2 import is_ros2_bag

        return Kind.ROS2_BAG if is_ros2_bag(p) else Kind.DIRECTORY
    if not p.exists():
        return Kind.MISSING
    try:
        with open(p, "rb") as fh:
            head = fh.read(SNIFF_BYTES)
        if head.startswith(MAGIC):
            return _mcap_kind(p)
    except OSError:
        return Kind.UNREADABLE
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.start < len(head) - 4:  # not just a character cut by the sniff's end
            return Kind.BINARY
        text = head[: exc.start].decode("utf-8")
    return Kind.JSON if text.lstrip().startswith(("{", "[")) else Kind.TEXT


def _mcap_kind(path: Path) -> Kind:
    from mcap.records import Message, Metadata

    from bpda_slam.datasets.mcap_io import RecordStream, header_profile
    from bpda_slam.datasets.status import RUN_METADATA

    if header_profile(path) == "ros2":
        return Kind.ROS2_BAG
    names: set[str] = set()
    with open(path, "rb") as fh:
        for n, record in enumerate(RecordStream(fh, path.stat().st_size, str(path))):
            if isinstance(record, Metadata):
                names.add(record.name)
                if record.name == RUN_METADATA:
                    return Kind.RUN_LOG
            elif isinstance(record, Message):
                if "bpda.scenario" in names:
                    return Kind.SCENARIO
                return Kind.ROS2_BAG if "bpda.ros2_bag" in names else Kind.OTHER_MCAP
            if n >= SNIFF_RECORDS:
                break
    return Kind.MCAP


def looks_like_path(spec: str) -> bool:
    """Whether a data set argument names a file (as ``open_dataset`` decides, or a path such
    as ``data/run``) rather than a registered data set (``family:name?key=value``)."""
    if spec.endswith(".mcap") or os.path.exists(spec):
        return True
    return os.sep in spec and not any(c in spec for c in ":?")


def wrong_kind(path: str | os.PathLike[str], expected: str, kind: Kind) -> str:
    """``PATH: not EXPECTED: it is KIND`` (or ``no such file``/``is a directory``)."""
    if kind is Kind.MISSING:
        return f"{path}: no such file or directory (expected {expected})"
    if kind is Kind.DIRECTORY:
        return f"{path}: is a directory (expected {expected})"
    return f"{path}: not {expected}: it is {kind.value}"


def require(
    path: str | os.PathLike[str],
    expected: str,
    accepted: frozenset[Kind],
    hint: str | None = None,
) -> Kind:
    """The kind of ``path``, or exit with :func:`wrong_kind` (plus ``hint``) when it is not
    one of ``accepted``."""
    kind = file_kind(path)
    if kind not in accepted:
        fail(wrong_kind(path, expected, kind) + (f"; {hint}" if hint else ""))
    return kind


def named(path: str | os.PathLike[str], exc: BaseException) -> str:
    """An exception's message, led by ``path`` unless the message already names it."""
    text = str(exc) or type(exc).__name__
    return text if str(path) in text else f"{path}: {text}"


def output_path(path: Path | None, what: str) -> None:
    """Exit before any work when ``path`` cannot be written as a file: it is a directory, or
    its folder does not exist."""
    if path is None or str(path) == "-":
        return
    if path.is_dir():
        fail(f"{path}: is a directory (expected the file to write {what} to)")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        fail(f"{path}: cannot write {what}: the folder {parent} does not exist")


def output_folder(path: Path, what: str) -> None:
    """Exit before any work when ``path`` exists and is not a folder."""
    if path.exists() and not path.is_dir():
        fail(f"{path}: not a folder (expected the folder for {what}); it is a file")


def one_out(out: Path | None, alias: Path | None, alias_name: str) -> Path:
    """The ``--out`` path, given as ``--out`` or as its older name ``alias_name``."""
    if out is not None and alias is not None and out != alias:
        fail(f"--out {out} and {alias_name} {alias} name two outputs: give one")
    target = out if out is not None else alias
    if target is None:
        fail("missing option --out (-o): the file to write")
    return target
