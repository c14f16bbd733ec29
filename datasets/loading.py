"""What every data set read from files uses: locating a file in the installed gtsam wheel, the
on-disk cache directory and a file's fingerprint (the key of a cached result), parsing a file
once per process, frames built on first access, atomic cache writes, and the parsers of a
spec's ``key=value`` parameters.

:mod:`.victoria_park`, :mod:`.kitti_stereo`, :mod:`.rgbd` and :mod:`.sim` import these; this
module imports none of them.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar, overload

import numpy as np
from pydantic import ValidationError

from bpda_slam.core.types import Frame
from bpda_slam.datasets.base import DatasetError

CACHE_ENV = "BPDA_SLAM_CACHE"

_T = TypeVar("_T")


def gtsam_data_file(filename: str, error: type[DatasetError] = DatasetError) -> Path:
    """Path of ``filename`` in the installed gtsam package's ``Data`` folder.

    Raises ``error`` (a :class:`DatasetError`) when gtsam is not installed or the wheel does
    not ship the file.
    """
    try:
        import gtsam
    except ImportError as exc:  # pragma: no cover - gtsam is a dependency
        raise error(f"{filename}: gtsam is not installed ({exc})") from exc
    path = Path(gtsam.__file__).resolve().parent / "Data" / filename
    if not path.is_file():
        raise error(f"{path}: not found (the installed gtsam wheel does not ship {filename})")
    return path


def cache_dir() -> Path:
    """Where computed results (references, rendered sequences) are cached: ``$BPDA_SLAM_CACHE``
    or ``~/.cache/bpda-slam``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path.home() / ".cache" / "bpda-slam"


def file_fingerprint(path: Path) -> dict[str, Any]:
    """``{"size", "mtime_ns", "sha256"}`` of a file: the key of a cached result."""
    st = path.stat()
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return {"size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns), "sha256": digest}


class FrameIndexing:
    """Indexing and iteration of a read-only frame sequence over ``_frame(i)`` and
    ``__len__`` (negative indices count from the end, slices give lists), shared by every
    data set that builds its frames on first access."""

    def _frame(self, i: int) -> Frame:
        raise NotImplementedError

    def __len__(self) -> int:
        raise NotImplementedError

    @overload
    def __getitem__(self, index: int) -> Frame: ...

    @overload
    def __getitem__(self, index: slice) -> list[Frame]: ...

    def __getitem__(self, index: int | slice) -> Frame | list[Frame]:
        if isinstance(index, slice):
            return [self._frame(i) for i in range(*index.indices(len(self)))]
        i = int(index)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"frame index {index} out of range (0..{len(self) - 1})")
        return self._frame(i)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self._frame(i)


class LazyFrames(FrameIndexing, Sequence[Frame]):
    """A read-only sequence of ``n`` frames built by ``build(i)`` on first access and then kept
    (a run, its metrics and its log all read the same objects; building every
    :class:`~bpda_slam.core.types.Detection` up front would make opening slow)."""

    def __init__(self, n: int, build: Callable[[int], Frame]) -> None:
        self._build = build
        self._cache: list[Frame | None] = [None] * n

    def _frame(self, i: int) -> Frame:
        f = self._cache[i]
        if f is None:
            f = self._cache[i] = self._build(i)
        return f

    def __len__(self) -> int:
        return len(self._cache)


_MEMO: dict[tuple[str, ...], tuple[tuple[tuple[int, int], ...], Any]] = {}


def parse_once(paths: Sequence[Path], parse: Callable[[], _T]) -> _T:
    """``parse()``, remembered for this process while the files' sizes and modification times
    stay the same (opening a data set twice, for example with another prefix, parses once).
    The parsed logs hold read-only arrays, so sharing them is safe."""
    names = tuple(str(p) for p in paths)
    stamp = tuple((p.stat().st_size, p.stat().st_mtime_ns) for p in paths)
    hit = _MEMO.get(names)
    if hit is not None and hit[0] == stamp:
        return hit[1]
    value = parse()
    _MEMO[names] = (stamp, value)
    return value


def freeze_arrays(obj: object) -> None:
    """Make every numpy array attribute of ``obj`` read-only."""
    for value in vars(obj).values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)


def parse_params(
    family: str,
    params: dict[str, str],
    spec: dict[str, tuple[Callable[[str], Any], Any, str]],
    error: type[DatasetError],
) -> dict[str, Any]:
    """Parse string parameters against ``spec`` (``key -> (parser, default, help)``).

    An unknown key or a value the parser rejects raises ``error`` naming the parameter and
    listing the valid ones with their defaults. ``seed``, which the registry adds to every
    spec of a seeded run (``open_dataset(spec, seed=...)``), must be an integer and is
    otherwise ignored: recorded data do not depend on a seed.
    """
    valid = ", ".join(f"{k}={d}" for k, (_, d, _) in spec.items())
    out = {k: d for k, (_, d, _) in spec.items()}
    for key, text in params.items():
        if key == "seed" and key not in spec:
            try:
                int(text)
            except ValueError:
                raise error(
                    f"{family}: invalid value {text!r} for 'seed': not an integer"
                ) from None
            continue
        if key not in spec:
            raise error(f"{family}: unknown parameter {key!r} (valid parameters: {valid})")
        parser, _, help_text = spec[key]
        try:
            out[key] = parser(text)
        except (TypeError, ValueError) as exc:
            raise error(
                f"{family}: invalid value {text!r} for {key!r} ({help_text}): {exc}"
            ) from None
    return out


def validation_problems(exc: ValidationError, params: dict[str, str]) -> list[str]:
    """One sentence per error of a pydantic parameter model built from the string
    ``params``: the unknown parameter, the invalid value and why, or a model-level check."""
    problems = []
    for err in exc.errors():
        key = ".".join(str(x) for x in err["loc"])
        if err["type"] == "extra_forbidden":
            problems.append(f"unknown parameter {key!r}")
        elif key:
            problems.append(f"invalid value {params.get(key)!r} for {key!r}: {err['msg']}")
        else:
            problems.append(err["msg"].removeprefix("Value error, "))
    return problems


def save_npz_atomic(path: Path, arrays: dict[str, Any], compressed: bool = False) -> str | None:
    """Write ``arrays`` to ``path`` as ``.npz`` atomically (a temporary file in the same
    folder, then renamed), so a reader never sees half a cache file. Returns the reason it
    failed, or ``None``."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                (np.savez_compressed if compressed else np.savez)(fh, **arrays)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except OSError as exc:
        return str(exc)
    return None


def non_negative_int(text: str) -> int:
    """Parse an integer >= 0."""
    value = int(text)
    if value < 0:
        raise ValueError("must be at least 0")
    return value


def choice(*options: str) -> Callable[[str], str]:
    """A parser accepting one of ``options``."""

    def parse(text: str) -> str:
        if text not in options:
            raise ValueError(f"expected one of {', '.join(options)}")
        return text

    return parse


def spec_name(family: str, values: dict[str, Any], defaults: dict[str, Any]) -> str:
    """A spec that reopens the same data set: the family plus every non-default parameter."""
    given = [
        f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
        for k, v in values.items()
        if v != defaults[k]
    ]
    return family + ("?" + "&".join(given) if given else "")


def positive_definite(C: np.ndarray) -> np.ndarray:
    """Boolean mask (N,) of which symmetric matrices ``C`` (N, d, d), d <= 3, are positive
    definite (Sylvester's criterion: every leading principal minor is positive)."""
    d = C.shape[-1]
    ok = C[:, 0, 0] > 0
    if d >= 2:
        ok &= C[:, 0, 0] * C[:, 1, 1] - C[:, 0, 1] * C[:, 1, 0] > 0
    if d >= 3:
        ok &= np.linalg.det(C) > 0
    return ok
