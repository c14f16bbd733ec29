"""Reading ``victoria_park.txt``: every line checked, the file packed into arrays
(:class:`VictoriaParkLog`). The format is in the package docstring."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bpda_slam.datasets.loading import freeze_arrays, positive_definite

from .errors import VictoriaParkError

_ODOMETRY_FIELDS = (
    "i",
    "j",
    "dx",
    "dy",
    "dtheta",
    "cxx",
    "cxy",
    "cxtheta",
    "cyy",
    "cytheta",
    "cthetatheta",
)
_LANDMARK_FIELDS = ("pose_id", "landmark_id", "x", "y", "cxx", "cxy", "cyy")


@dataclass(frozen=True)
class VictoriaParkLog:
    """The parsed file as packed arrays (N poses in chain order, M observations in file order).

    ``pose_ids`` (N,) the file's pose ids; ``odometry`` (N-1, 3) ``(dx, dy, dtheta)`` from pose
    ``k`` to ``k+1`` and ``odometry_cov`` (N-1, 3, 3) its covariance; ``obs_frame`` (M,) the
    frame (chain position) of each observation, ``obs_landmark`` (M,) the file's landmark id,
    ``obs_xy`` (M, 2) the robot-frame position, ``obs_cov`` (M, 2, 2) its covariance,
    ``obs_line`` (M,) the 1-based line number.
    """

    path: Path
    pose_ids: np.ndarray
    odometry: np.ndarray
    odometry_cov: np.ndarray
    obs_frame: np.ndarray
    obs_landmark: np.ndarray
    obs_xy: np.ndarray
    obs_cov: np.ndarray
    obs_line: np.ndarray

    def __post_init__(self) -> None:
        freeze_arrays(self)

    @property
    def num_poses(self) -> int:
        return int(self.pose_ids.shape[0])

    @property
    def landmark_ids(self) -> np.ndarray:
        """The distinct landmark ids of the file, sorted."""
        return np.unique(self.obs_landmark)


def _fields(
    path: Path, lineno: int, tokens: list[str], names: tuple[str, ...], ints: int
) -> list[float]:
    """The numeric fields of one line: the first ``ints`` integer ids (>= 0), then finite
    floats. Errors name the file, line and field."""
    tag = tokens[0]
    if len(tokens) != len(names) + 1:
        raise VictoriaParkError(
            f"{path}:{lineno}: {tag} expects {len(names)} fields ({' '.join(names)}), "
            f"got {len(tokens) - 1}"
        )
    out: list[float] = []
    for k, (name, text) in enumerate(zip(names, tokens[1:], strict=True)):
        try:
            value = float(int(text)) if k < ints else float(text)
        except ValueError:
            value = math.nan
        ok = value >= 0 if k < ints else math.isfinite(value)
        if not ok:
            kind = "a non-negative integer" if k < ints else "a finite number"
            raise VictoriaParkError(
                f"{path}:{lineno}: {tag} field {name!r}: expected {kind}, got {text!r}"
            )
        out.append(value)
    return out


def parse_victoria_park(path: str | Path) -> VictoriaParkLog:
    """Read and validate ``victoria_park.txt`` (format in the module docstring).

    Checks every line: known tag, field count, integer ids, finite numbers, SPD covariances,
    one unbroken odometry chain, and observations only of poses of the chain. Blank lines and
    lines starting with ``#`` are ignored.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise VictoriaParkError(f"{path}: cannot read: {exc}") from exc
    pose_ids: list[int] = []
    odo: list[list[float]] = []
    odo_line: list[int] = []
    obs: list[list[float]] = []
    obs_line: list[int] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        tag = tokens[0]
        if tag == "ODOMETRY":
            v = _fields(path, lineno, tokens, _ODOMETRY_FIELDS, 2)
            i, j = int(v[0]), int(v[1])
            if not pose_ids:
                pose_ids.append(i)
            elif i != pose_ids[-1]:
                raise VictoriaParkError(
                    f"{path}:{lineno}: ODOMETRY field 'i': pose {i} does not continue the chain "
                    f"(the previous ODOMETRY line ended at pose {pose_ids[-1]})"
                )
            pose_ids.append(j)
            odo.append(v[2:])
            odo_line.append(lineno)
        elif tag == "LANDMARK":
            obs.append(_fields(path, lineno, tokens, _LANDMARK_FIELDS, 2))
            obs_line.append(lineno)
        else:
            raise VictoriaParkError(
                f"{path}:{lineno}: unknown tag {tag!r} (expected ODOMETRY or LANDMARK)"
            )
    if not odo:
        raise VictoriaParkError(f"{path}: no ODOMETRY lines")
    frame_of: dict[int, int] = {}
    for k, p in enumerate(pose_ids):
        if p in frame_of:
            line = odo_line[k - 1]
            raise VictoriaParkError(
                f"{path}:{line}: ODOMETRY field 'j': pose {p} appears twice in the chain"
            )
        frame_of[p] = k
    odo_arr = np.array(odo, dtype=float)
    a, b, c, d, e, f = (odo_arr[:, 3 + q] for q in range(6))
    odo_cov = np.stack([a, b, c, b, d, e, c, e, f], axis=-1).reshape(-1, 3, 3)
    bad = np.flatnonzero(~positive_definite(odo_cov))
    if bad.size:
        raise VictoriaParkError(
            f"{path}:{odo_line[bad[0]]}: ODOMETRY fields 'cxx'..'cthetatheta': the covariance is "
            "not positive definite"
        )
    obs_arr = np.array(obs, dtype=float).reshape(-1, 7)
    obs_cov = np.stack(
        [obs_arr[:, 4], obs_arr[:, 5], obs_arr[:, 5], obs_arr[:, 6]], axis=-1
    ).reshape(-1, 2, 2)
    bad = np.flatnonzero(~positive_definite(obs_cov))
    if bad.size:
        raise VictoriaParkError(
            f"{path}:{obs_line[bad[0]]}: LANDMARK fields 'cxx', 'cxy', 'cyy': the covariance is "
            "not positive definite"
        )
    obs_frame = np.empty(len(obs), dtype=np.int64)
    for m, (pose, lineno) in enumerate(zip(obs_arr[:, 0].astype(np.int64), obs_line, strict=True)):
        k = frame_of.get(int(pose))
        if k is None:
            raise VictoriaParkError(
                f"{path}:{lineno}: LANDMARK field 'pose_id': pose {pose} is not in the odometry "
                "chain"
            )
        obs_frame[m] = k
    return VictoriaParkLog(
        path=path,
        pose_ids=np.array(pose_ids, dtype=np.int64),
        odometry=odo_arr[:, :3].copy(),
        odometry_cov=odo_cov,
        obs_frame=obs_frame,
        obs_landmark=obs_arr[:, 1].astype(np.int64),
        obs_xy=obs_arr[:, 2:4].copy(),
        obs_cov=obs_cov,
        obs_line=np.array(obs_line, dtype=np.int64),
    )
