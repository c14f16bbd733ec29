"""Noise models from the data's own re-observations, for any frame source (DESIGN.md §2.9).

Why: the covariances a data set states are often placeholders. An odometry covariance that is
too small makes the back-end trust dead reckoning over the landmarks and puts a revisit outside
every gate; one that is too large lets every detection pull the trajectory and widens the
gates until distinct objects share them; detection covariances that are wrong by a factor do
the same to the map. What the data themselves say is how well the odometry predicts an object
seen a short while ago: a detection mapped through the odometry from frame ``k`` into a later
frame ``k'`` lands near the re-observation of the same object, with a spread that grows with the
odometry noise of the steps in between and with the two detections' own noise. This module
generalises :mod:`.odometry_calibration` (planar, per-axis variances) to full SE(3) motion and
to *scale factors relative to the stated model*, so that it works whatever shape the stated
covariances have.

What it does (detections and odometry only: no landmark ids, no reference trajectory):

1. **Links and tracks** (:class:`ReobservationCollector`, online, one frame at a time). Every
   detection ``b`` of frame ``k'`` is compared with the detections ``a`` of the frames
   ``k'-max_frames .. k'-1`` (at most ``max_travel`` m of odometry path back), mapped by dead
   reckoning. As in :func:`.odometry_calibration.find_pairs`, ``a -> b`` is a *link* when ``a``
   is the latest semantically compatible candidate within ``radius`` of ``b``, the match is
   unambiguous (no other detection of ``a``'s frame near ``b``, none of ``b``'s frame near
   ``a``, a single candidate in ``a``'s frame) and ``b`` is ``a``'s first such re-observation.
   Links chain into *tracks*; each track of two or more links also gives the pair (first, last)
   of its detections, a long horizon over which the odometry noise shows (short links are
   dominated by the detections' noise). An estimator adds longer pairs through its own
   associations (:meth:`ReobservationCollector.landmark_pairs`). ``radius`` is measured from
   the data when not given: ``radius_factor`` times the median distance from a detection to
   its nearest neighbour in the previous frame with detections, over the first
   ``warmup_frames`` such frames (true re-observations dominate that distance, whatever the
   stated covariances say).
2. **Model** (:func:`pair_terms`). Step ``i`` has a right perturbation ``xi_i`` with
   covariance ``D Q_i D``, ``Q_i`` the stated 6x6 covariance (GTSAM tangent order rx, ry, rz,
   tx, ty, tz) and ``D = diag(sqrt(s_rot) I3, sqrt(s_trans) I3)``; the detections have
   ``kappa R``. Moving every perturbation to the end of the chain (``C(t)``, the world-frame
   running sum of :mod:`.relative_uncertainty`), the innovation ``r = z_b - T_b^-1 T_a z_a``
   has covariance ``S = s_rot A_rr + s_trans A_tt + sqrt(s_rot s_trans) A_rt + kappa A_det``
   with ``A_xx = H Ad(T_b^-1) (C_xx(k') - C_xx(k)) Ad(T_b^-1)^T H^T`` for the rotation block,
   the translation block and their cross terms of ``Q``, ``H = [-[q]x, I]``, and
   ``A_det = R_b + R_ab R_a R_ab^T``. An innovation axis on which every pair has exactly zero
   residual (a planar data set embedded in SE(3): z and roll/pitch never move, whatever the
   placeholder variances say) carries no evidence and is left out of the fit. Long pairs get
   one more term, ``kappa_long A_det``: a detection's error may be steady over a few frames
   and change with the viewpoint (the centre of a tree trunk seen from another side), which
   links cannot show; the estimator's detection scale is ``kappa + kappa_long``, the noise
   over the whole horizon across which a landmark is associated.
3. **Fit** (:func:`fit_scales`). The composite likelihood of the links and long pairs under
   ``(1 - eps) N(0, S) + eps U(ball)`` (``U`` uniform over the pairing ball: wrong pairs) is
   maximised over ``log s_rot, log s_trans, log kappa`` and ``logit eps`` by L-BFGS-B with the
   analytic gradient. Long pairs over the same odometry steps share that noise, so the
   standard errors come from the likelihood with those pairs down-weighted
   (:func:`_overlap_weights`); each log-scale has a normal prior centred on the stated model,
   and the scale used is its posterior mean given the estimate and that error: a scale the
   data barely measure stays near the stated value. When the blocks are not separately
   identified one common odometry factor is fitted; when the odometry is a negligible part of
   the spread its stated covariance is kept. With fewer than ``min_pairs`` links the stated
   model is kept; the result says so in plain words.
4. **Consistency** (:class:`NoiseCalibration.nis`). The mean normalised innovation squared
   (NIS) of the pairs the fit explains, expected to be the innovation dimension for a
   consistent model: the odometry's over the track pairs (long horizons; detection term at the
   calibrated ``kappa``) and the detections' over the links (odometry at its calibrated
   scales), each under the stated and the calibrated model.

What it cannot see: systematic odometry errors (a wheel-radius error; see
:mod:`.odometry_calibration` for the planar bias fit), and errors correlated over longer than a
track (a slowly varying bias looks like white noise of the wrong size here).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.special import gammaln

from .relative_uncertainty import adjoint
from .types import Frame


class NoiseCalibrationError(ValueError):
    """Inputs of the wrong shape or order for the noise calibration."""


@dataclass(frozen=True)
class NoiseScales:
    """Factors on the stated covariances (module docstring, step 2): ``rotation`` on the
    odometry covariance's rotation block, ``translation`` on its translation block (the cross
    block takes the geometric mean), ``detection`` (``kappa``) on every detection covariance."""

    rotation: float = 1.0
    translation: float = 1.0
    detection: float = 1.0

    @property
    def is_identity(self) -> bool:
        return self.rotation == 1.0 and self.translation == 1.0 and self.detection == 1.0

    def odometry_factor(self) -> np.ndarray:
        """``D`` (6,): the odometry covariance becomes ``D[:, None] * Q * D[None, :]``."""
        return np.array([math.sqrt(self.rotation)] * 3 + [math.sqrt(self.translation)] * 3)

    def odometry_covariance(self, Q: np.ndarray) -> np.ndarray:
        """``D Q D`` for one (6, 6) or many (N, 6, 6) stated covariances."""
        d = self.odometry_factor()
        return np.asarray(Q, dtype=float) * d[:, None] * d[None, :]

    def relative_to(self, other: NoiseScales) -> NoiseScales:
        """The factors that turn covariances scaled by ``other`` into ones scaled by ``self``."""
        return NoiseScales(
            self.rotation / other.rotation,
            self.translation / other.translation,
            self.detection / other.detection,
        )

    def for_use(self, lower_detections: bool = False) -> NoiseScales:
        """The factors the estimator applies (DESIGN.md §2.9). A detection scale above 1 (the
        stated detection covariance is too small) is applied as it is; one below 1, unless
        ``lower_detections``, as a ratio: the detections keep their stated covariance and the
        odometry's factors are divided by it. Short re-observations measure only the part of
        a detection's error that changes from frame to frame; a stated covariance larger than
        that may be deliberate (a tree trunk's centre moves with the viewpoint over a
        landmark's life), and what the estimate needs right is the balance between odometry
        and detections. Overconfident detections are never kept."""
        if self.detection >= 1.0 or lower_detections:
            return self
        k = self.detection
        return NoiseScales(self.rotation / k, self.translation / k, 1.0)

    def adopt(self, other: NoiseScales, tolerance: float) -> NoiseScales:
        """These factors with each one of ``other`` taken where it differs by more than the
        factor ``1 + tolerance`` (a refit changes only what it really moved: every change
        re-weights factors of the whole graph)."""
        limit = math.log1p(tolerance)

        def pick(a: float, b: float) -> float:
            return b if abs(math.log(b / a)) > limit else a

        odometry = (
            pick(self.rotation, other.rotation) != self.rotation
            or pick(self.translation, other.translation) != self.translation
        )
        return NoiseScales(
            other.rotation if odometry else self.rotation,
            other.translation if odometry else self.translation,
            pick(self.detection, other.detection),
        )

    def differs(self, other: NoiseScales, tolerance: float) -> bool:
        """Does any factor differ from ``other``'s by more than the factor ``1 + tolerance``?"""
        limit = math.log1p(tolerance)
        pairs = zip(
            (self.rotation, self.translation, self.detection),
            (other.rotation, other.translation, other.detection),
            strict=True,
        )
        return any(abs(math.log(a / b)) > limit for a, b in pairs)


STATED = NoiseScales()


@dataclass(frozen=True)
class PairTerms:
    """Innovations of the re-observation pairs and their covariance terms (module docstring,
    step 2): ``r`` (P, 3) in frame ``k'``; ``A`` (P, 4, 3, 3) the terms ``A_rr``, ``A_tt``,
    ``A_rt``, ``A_det``; ``long`` (P,) true for long pairs (tracks, landmarks), false for
    links; ``radius`` the pairing radius (m); ``span`` (P, 2) the pair's frames ``(k, k')``
    (the collector's frame numbers, 0, 1, ...); ``links`` the number of links found when
    only an even subset of them is carried (:meth:`ReobservationCollector.terms` with
    ``max_links``), ``None`` when every link is."""

    r: np.ndarray
    A: np.ndarray
    long: np.ndarray
    radius: float
    span: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    links: int | None = None

    def __len__(self) -> int:
        return len(self.r)


@dataclass(frozen=True)
class NoiseCalibration:
    """The outcome of one calibration (module docstring).

    ``calibrated`` is false when the stated model was kept (``scales`` is then
    :data:`STATED`); ``message`` says why in a sentence. ``links`` and ``track_pairs`` count the
    pairs, ``dim`` the innovation axes used, ``log_se`` the standard errors of the log-scales
    (rotation, translation, detection; ``nan`` when not fitted), ``fixed`` the scales kept at
    the stated value, ``outlier_fraction`` the fitted share of wrong pairs, ``radius`` the
    pairing radius (m). ``nis`` maps ``odometry_stated``, ``odometry_calibrated``,
    ``detection_stated``, ``detection_calibrated`` to mean NIS (expected ``dim``)."""

    calibrated: bool
    scales: NoiseScales
    message: str
    links: int = 0
    track_pairs: int = 0
    dim: int = 3
    log_se: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    fixed: tuple[str, ...] = ()
    outlier_fraction: float = math.nan
    radius: float = math.nan
    nis: dict[str, float] = field(default_factory=dict)
    frame: int | None = None

    def sentences(self) -> list[str]:
        """Plain sentences: how wrong the stated covariances are, or why they were kept."""
        if not self.calibrated:
            return [self.message]
        out = []
        s = self.scales
        for what, value, name in (
            ("odometry rotation", s.rotation, "rotation"),
            ("odometry translation", s.translation, "translation"),
            ("detection", s.detection, "detection"),
        ):
            if name in self.fixed:
                out.append(f"the stated {what} covariance is kept")
            else:
                out.append(f"the stated {what} covariance is {_times(value)}")
        return ["; ".join(out) + f" ({self.message})"]

    def as_dict(self) -> dict[str, object]:
        """JSON-friendly summary (``RunSummary.extra["calibration"]``, the metrics)."""
        return {
            "calibrated": self.calibrated,
            "rotation_scale": self.scales.rotation,
            "translation_scale": self.scales.translation,
            "detection_scale": self.scales.detection,
            "links": self.links,
            "track_pairs": self.track_pairs,
            "dim": self.dim,
            "log_se": list(self.log_se),
            "fixed": list(self.fixed),
            "outlier_fraction": self.outlier_fraction,
            "radius": self.radius,
            "frame": self.frame,
            "message": self.message,
            "nis": dict(self.nis),
            "summary": " ".join(self.sentences()),
        }


def _times(value: float) -> str:
    """``4.0`` -> "4 times too small" (the true covariance is 4 times the stated)."""
    if 0.8 <= value <= 1.25:
        return f"about right (x{value:.2g})"
    if value > 1:
        return f"{value:.3g} times too small"
    return f"{1.0 / value:.3g} times too large"


class ReobservationCollector:
    """Links and tracks of re-observations, found online (module docstring, step 1).

    :meth:`push` takes each frame's stated odometry ``T_prev_curr`` (the initial pose for the
    first frame) and covariance, and its detections' positions, covariances and class
    probabilities. :meth:`terms` returns the :class:`PairTerms` of everything seen so far.
    Costs per frame one vectorised distance table between the frame's detections and the
    window's.
    """

    def __init__(
        self,
        *,
        max_frames: int = 30,
        max_travel: float = 20.0,
        radius: float | None = None,
        radius_factor: float = 3.0,
        warmup_frames: int = 20,
        semantic_gate: float = 0.05,
    ) -> None:
        self.max_frames = int(max_frames)
        self.max_travel = float(max_travel)
        self.radius = None if radius is None else float(radius)
        self.radius_factor = float(radius_factor)
        self.warmup_frames = int(warmup_frames)
        self.semantic_gate = float(semantic_gate)
        self.frame_ids: list[int] = []
        self._T: list[np.ndarray] = []  # dead-reckoned poses
        self._path: list[float] = []
        self._C: list[np.ndarray] = []  # (3, 6, 6) cumulative rr, tt, rt terms
        self._det_start: list[int] = []
        cap = 1024
        self._world = np.zeros((cap, 3))
        self._z = np.zeros((cap, 3))
        self._R = np.zeros((cap, 3, 3))
        self._s: np.ndarray | None = None
        self._frame = np.zeros(cap, dtype=np.int64)  # internal frame number
        self._next = np.full(cap, -1, dtype=np.int64)
        self._head = np.zeros(cap, dtype=np.int64)
        self._depth = np.zeros(cap, dtype=np.int64)
        self._tail: dict[int, int] = {}  # track head -> last detection
        self._M = 0
        self._links: list[tuple[int, int]] = []
        self._linked_upto = 0  # frames whose links have been looked for
        self._key: dict[tuple[int, int], int] = {}  # (frame, detection index) -> row

    def __len__(self) -> int:
        return len(self.frame_ids)

    @property
    def num_links(self) -> int:
        return len(self._links)

    @property
    def num_detections(self) -> int:
        return self._M

    def _grow(self, extra: int) -> None:
        cap = self._world.shape[0]
        need = self._M + extra
        if need <= cap:
            return
        new = max(2 * cap, need)
        for name in ("_world", "_z", "_R", "_s", "_frame", "_next", "_head", "_depth"):
            old = getattr(self, name)
            if old is None:
                continue
            arr = np.full((new, *old.shape[1:]), -1 if name == "_next" else 0, dtype=old.dtype)
            arr[:cap] = old
            setattr(self, name, arr)

    def push(
        self,
        frame: int,
        T_prev_curr: np.ndarray,
        Q: np.ndarray,
        z: np.ndarray,
        R: np.ndarray,
        s: np.ndarray,
        indices: list[int] | None = None,
    ) -> None:
        """Add one frame (frames in increasing order). ``z`` (n, 3) body-frame positions,
        ``R`` (n, 3, 3) their stated covariances, ``s`` (n, K) class probabilities;
        ``indices`` the detections' indices as the estimator names them (default
        ``0..n-1``), for :meth:`landmark_pairs`."""
        if self.frame_ids and frame <= self.frame_ids[-1]:
            raise NoiseCalibrationError(f"frame {frame} after {self.frame_ids[-1]}")
        T_step = np.asarray(T_prev_curr, dtype=float)
        if not self._T:
            T = T_step
            C = np.zeros((3, 6, 6))
            path = 0.0
        else:
            T = self._T[-1] @ T_step
            Ad = adjoint(T)
            Qf = np.asarray(Q, dtype=float)
            blocks = np.zeros((3, 6, 6))
            blocks[0, :3, :3] = Qf[:3, :3]
            blocks[1, 3:, 3:] = Qf[3:, 3:]
            blocks[2, :3, 3:] = Qf[:3, 3:]
            blocks[2, 3:, :3] = Qf[3:, :3]
            C = self._C[-1] + Ad @ blocks @ Ad.T
            path = self._path[-1] + float(np.linalg.norm(T_step[:3, 3]))
        k = len(self.frame_ids)
        self.frame_ids.append(int(frame))
        self._T.append(T)
        self._C.append(C)
        self._path.append(path)
        self._det_start.append(self._M)
        n = len(z)
        if n:
            z = np.asarray(z, dtype=float).reshape(n, 3)
            s = np.asarray(s, dtype=float).reshape(n, -1)
            if self._s is None:
                self._s = np.zeros((self._world.shape[0], s.shape[1]))
            self._grow(n)
            sl = slice(self._M, self._M + n)
            self._z[sl] = z
            self._world[sl] = z @ T[:3, :3].T + T[:3, 3]
            self._R[sl] = R
            self._s[sl] = s
            self._frame[sl] = k
            self._head[sl] = np.arange(self._M, self._M + n)
            self._depth[sl] = 0
            for i, idx in enumerate(range(n) if indices is None else indices):
                self._key[(int(frame), int(idx))] = self._M + i
            self._M += n
        if self.radius is None:
            self._try_radius()
        if self.radius is not None:
            for kk in range(self._linked_upto, k + 1):
                self._link_frame(kk)
            self._linked_upto = k + 1

    def _frame_slice(self, k: int) -> slice:
        end = self._det_start[k + 1] if k + 1 < len(self._det_start) else self._M
        return slice(self._det_start[k], end)

    def _try_radius(self) -> None:
        """The data's pairing radius (module docstring, step 1) once ``warmup_frames``
        consecutive pairs of frames with detections have been seen."""
        ks = [
            k for k in range(len(self.frame_ids)) if self._frame_slice(k).stop > self._det_start[k]
        ]
        if len(ks) < self.warmup_frames + 1:
            return
        d: list[np.ndarray] = []
        for k0, k1 in itertools.pairwise(ks):
            a, b = self._world[self._frame_slice(k0)], self._world[self._frame_slice(k1)]
            dist = np.linalg.norm(b[:, None, :] - a[None, :, :], axis=2)
            d.append(dist.min(axis=1))
        med = float(np.median(np.concatenate(d)))
        self.radius = max(self.radius_factor * med, 1e-6)

    def _link_frame(self, k: int) -> None:
        """Step 1's link rule for the detections of internal frame ``k``, vectorised over
        the frame's detections."""
        cur = self._frame_slice(k)
        if cur.stop == cur.start or k == 0:
            return
        lo_k = k - 1
        path = self._path
        while lo_k - 1 >= 0 and lo_k - 1 >= k - self.max_frames:
            if path[k] - path[lo_k - 1] > self.max_travel:
                break
            lo_k -= 1
        if path[k] - path[lo_k] > self.max_travel:
            return
        win = slice(self._det_start[lo_k], cur.start)
        nw = win.stop - win.start
        if nw == 0:
            return
        assert self._s is not None and self.radius is not None
        r = self.radius
        W = self._world[win]
        B = self._world[cur]
        nb = len(B)
        # squared distances (nb, nw) by one product (cheaper than a broadcast difference)
        d2 = (B * B).sum(axis=1)[:, None] + (W * W).sum(axis=1)[None, :] - 2.0 * (B @ W.T)
        r2 = r * r
        near_all = d2 <= r2
        near = near_all & (self._s[cur] @ self._s[win].T >= self.semantic_gate)
        wf = self._frame[win]
        ka = np.where(near, wf[None, :], -1).max(axis=1)  # latest compatible candidate frame
        in_ka = wf[None, :] == ka[:, None]
        pick = near & in_ka
        ok = (ka >= 0) & (pick.sum(axis=1) == 1) & ((near_all & in_ka).sum(axis=1) == 1)
        ia = np.argmax(pick, axis=1)
        # no other detection of b's frame within r of a
        others = d2[:, ia] <= r2  # [i', b]: detection i' of this frame near b's a
        others[np.arange(nb), np.arange(nb)] = False
        ok &= ~others.any(axis=0)
        a_idx = win.start + ia
        ok &= self._next[a_idx] < 0  # b is a's first re-observation
        for ib in np.flatnonzero(ok).tolist():
            a = int(a_idx[ib])
            b = cur.start + ib
            self._next[a] = b
            h = int(self._head[a])
            self._head[b] = h
            self._depth[b] = self._depth[a] + 1
            self._tail[h] = b
            self._links.append((a, b))

    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(a, b, long)``: the detection indices of every link and track pair."""
        links = np.asarray(self._links, dtype=np.int64).reshape(-1, 2)
        heads = [(h, t) for h, t in self._tail.items() if self._depth[t] >= 2]
        tracks = np.asarray(heads, dtype=np.int64).reshape(-1, 2)
        a = np.concatenate([links[:, 0], tracks[:, 0]])
        b = np.concatenate([links[:, 1], tracks[:, 1]])
        long = np.concatenate([np.zeros(len(links), bool), np.ones(len(tracks), bool)])
        return a, b, long

    def terms(
        self, extra: tuple[np.ndarray, np.ndarray] | None = None, max_links: int | None = None
    ) -> PairTerms:
        """The :class:`PairTerms` of every link and track pair so far (step 2), plus the
        long pairs ``extra`` (``(a, b)`` rows, e.g. :meth:`landmark_pairs`). With
        ``max_links``, of more links only the evenly spaced ones :func:`fit_scales` would
        keep under the same ``max_links`` (the terms of the others are not computed; the
        result counts them all in ``links``)."""
        a, b, long = self.pairs()
        if extra is not None and len(extra[0]):
            a = np.concatenate([a, extra[0]])
            b = np.concatenate([b, extra[1]])
            long = np.concatenate([long, np.ones(len(extra[0]), bool)])
        n_links = int(np.count_nonzero(~long))
        if max_links is None or n_links <= max_links:
            return self.pair_terms(a, b, long)
        link_idx = np.flatnonzero(~long)
        keep = np.concatenate(
            [
                link_idx[np.linspace(0, n_links - 1, max_links).astype(np.int64)],
                np.flatnonzero(long),
            ]
        )
        return dataclasses.replace(self.pair_terms(a[keep], b[keep], long[keep]), links=n_links)

    def landmark_pairs(
        self, groups: list[list[tuple[int, int]]], per_group: int = 8, max_travel: float = 60.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Long pairs through an estimator's own associations (DESIGN.md §2.9): ``groups``
        lists, per landmark, the ``(frame, detection index)`` of its detections. Each group's
        first detection pairs with up to ``per_group`` later ones (evenly spaced, at least two
        frames later, within ``max_travel`` m of odometry path): horizons far longer than a
        track's, over which the odometry's noise shows. The innovations are still the dead
        reckoning's (the stated model does not enter); only the association is borrowed."""
        path = np.asarray(self._path)
        k_of = {f: k for k, f in enumerate(self.frame_ids)}
        aa: list[int] = []
        bb: list[int] = []
        for group in groups:
            rows = [self._key.get((int(f), int(i))) for f, i in sorted(group)]
            rows = [r for r in rows if r is not None]
            if len(rows) < 2:
                continue
            a = rows[0]
            ka = int(self._frame[a])
            later = [
                r
                for r in rows[1:]
                if self._frame[r] >= ka + 2 and path[self._frame[r]] - path[ka] <= max_travel
            ]
            if not later:
                continue
            pick = np.unique(np.linspace(0, len(later) - 1, min(per_group, len(later))).astype(int))
            for i in pick.tolist():
                aa.append(a)
                bb.append(later[i])
        del k_of
        return np.asarray(aa, dtype=np.int64), np.asarray(bb, dtype=np.int64)

    def pair_terms(self, a: np.ndarray, b: np.ndarray, long: np.ndarray) -> PairTerms:
        """:class:`PairTerms` of the detection pairs ``(a, b)`` (rows; ``b`` later)."""
        radius = float(self.radius) if self.radius is not None else math.nan
        if not len(a):
            return PairTerms(np.zeros((0, 3)), np.zeros((0, 4, 3, 3)), long, radius)
        span = np.column_stack([self._frame[a], self._frame[b]])
        T = np.asarray(self._T)
        C = np.asarray(self._C)
        ka, kb = self._frame[a], self._frame[b]
        Ta, Tb = T[ka], T[kb]
        Rb_T = np.transpose(Tb[:, :3, :3], (0, 2, 1))
        R_ab = Rb_T @ Ta[:, :3, :3]
        q = np.einsum("pij,pj->pi", Rb_T, self._world[a] - Tb[:, :3, 3])
        r = self._z[b] - q
        H = np.zeros((len(a), 3, 6))
        H[:, 0, 1], H[:, 0, 2] = q[:, 2], -q[:, 1]  # -[q]x
        H[:, 1, 0], H[:, 1, 2] = -q[:, 2], q[:, 0]
        H[:, 2, 0], H[:, 2, 1] = q[:, 1], -q[:, 0]
        H[:, :, 3:] = np.eye(3)
        Tb_inv = np.zeros_like(Tb)
        Tb_inv[:, :3, :3] = Rb_T
        Tb_inv[:, :3, 3] = -np.einsum("pij,pj->pi", Rb_T, Tb[:, :3, 3])
        Tb_inv[:, 3, 3] = 1.0
        HA = H @ adjoint(Tb_inv)  # (P, 3, 6)
        A = np.empty((len(a), 4, 3, 3))
        for c in range(3):
            dC = C[kb, c] - C[ka, c]
            A[:, c] = HA @ dC @ np.transpose(HA, (0, 2, 1))
        A[:, 3] = self._R[b] + R_ab @ self._R[a] @ np.transpose(R_ab, (0, 2, 1))
        A = 0.5 * (A + np.transpose(A, (0, 1, 3, 2)))
        return PairTerms(r, A, long, radius, span)


def push_frame(collector: ReobservationCollector, frame: Frame) -> None:
    """Hand one core :class:`~.types.Frame`'s stated odometry and detections to
    ``collector`` (what the estimator does with every frame it sees)."""
    dets = frame.detections
    n = len(dets)
    z = np.array([d.position for d in dets]).reshape(n, 3)
    R = np.array([d.covariance for d in dets]).reshape(n, 3, 3)
    s = np.array([d.class_probs for d in dets]).reshape(n, -1) if n else np.zeros((0, 1))
    o = frame.odometry
    idx = [i if d.source_index is None else d.source_index for i, d in enumerate(dets)]
    collector.push(frame.index, o.T_prev_curr, o.covariance, z, R, s, idx)


# ---------------------------------------------------------------------- the fit (step 3)
def _covariances(theta: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``S`` (P, d, d) and ``dS/dtheta_c`` (4, P, d, d) for the log-scales ``theta[:3]`` and
    ``theta[4]`` (the long pairs' extra detection scale, on ``A[4]``); ``A`` (5, P, d, d)
    holds the terms one after the other (:func:`_by_term`), so that every term is one
    contiguous block."""
    sr, st, kap = np.exp(theta[:3])
    kv = math.exp(theta[4])
    x = math.sqrt(sr * st)
    S = sr * A[0] + st * A[1] + x * A[2] + kap * A[3] + kv * A[4]
    dS = np.stack(
        [
            sr * A[0] + 0.5 * x * A[2],
            st * A[1] + 0.5 * x * A[2],
            kap * A[3],
            kv * A[4],
        ]
    )
    return S, dS


def _by_term(A: np.ndarray) -> np.ndarray:
    """``A`` (P, 5, d, d) as (5, P, d, d), each term contiguous (what :func:`_covariances`
    takes)."""
    return np.ascontiguousarray(np.moveaxis(A, 1, 0))


def _log_ball(dim: int, radius: float) -> float:
    """``log`` of the volume of a ``dim``-ball of ``radius``."""
    return 0.5 * dim * math.log(math.pi) - float(gammaln(0.5 * dim + 1)) + dim * math.log(radius)


def _inv_det(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse and determinant of a stack (P, d, d), d <= 3, in closed form (numpy's batched
    LAPACK calls cost more than the arithmetic for thousands of tiny matrices)."""
    d = S.shape[-1]
    if d == 1:
        det = S[:, 0, 0]
        return (1.0 / det)[:, None, None], det
    if d == 2:
        a, b, c, e = S[:, 0, 0], S[:, 0, 1], S[:, 1, 0], S[:, 1, 1]
        det = a * e - b * c
        inv = np.stack([np.stack([e, -b], -1), np.stack([-c, a], -1)], -2) / det[:, None, None]
        return inv, det
    if d != 3:
        return np.linalg.inv(S), np.linalg.det(S)
    a = S
    c00 = a[:, 1, 1] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 1]
    c01 = a[:, 1, 2] * a[:, 2, 0] - a[:, 1, 0] * a[:, 2, 2]
    c02 = a[:, 1, 0] * a[:, 2, 1] - a[:, 1, 1] * a[:, 2, 0]
    det = a[:, 0, 0] * c00 + a[:, 0, 1] * c01 + a[:, 0, 2] * c02
    adj = np.empty_like(S)
    adj[:, 0, 0] = c00
    adj[:, 1, 0] = c01
    adj[:, 2, 0] = c02
    adj[:, 0, 1] = a[:, 0, 2] * a[:, 2, 1] - a[:, 0, 1] * a[:, 2, 2]
    adj[:, 1, 1] = a[:, 0, 0] * a[:, 2, 2] - a[:, 0, 2] * a[:, 2, 0]
    adj[:, 2, 1] = a[:, 0, 1] * a[:, 2, 0] - a[:, 0, 0] * a[:, 2, 1]
    adj[:, 0, 2] = a[:, 0, 1] * a[:, 1, 2] - a[:, 0, 2] * a[:, 1, 1]
    adj[:, 1, 2] = a[:, 0, 2] * a[:, 1, 0] - a[:, 0, 0] * a[:, 1, 2]
    adj[:, 2, 2] = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
    return adj / det[:, None, None], det


def _nll(
    phi: np.ndarray,
    M: np.ndarray,
    base: np.ndarray,
    r: np.ndarray,
    A: np.ndarray,
    log_u: float,
    w: np.ndarray,
) -> tuple[float, np.ndarray]:
    """Weighted negative log-likelihood of the mixture at ``theta = base + M phi`` (``theta``
    the log-scales rotation, translation, detection and the outliers' logit; ``w`` (P,) the
    pairs' weights) and its gradient in ``phi``. ``A`` (5, P, d, d) as :func:`_covariances`
    takes it; ``S`` and the gradient are each one product with the terms laid out as rows."""
    theta = base + M @ phi
    sr, st, kap = np.exp(theta[:3])
    kv = math.exp(theta[4])
    x = math.sqrt(sr * st)
    flat = A.reshape(5, -1)
    S = (np.array([sr, st, x, kap, kv]) @ flat).reshape(A.shape[1:])
    dim = r.shape[1]
    Sinv, det = _inv_det(S)
    if not np.all(det > 0):
        return math.inf, np.zeros(len(phi))
    u = np.einsum("pij,pj->pi", Sinv, r)
    nis = np.einsum("pi,pi->p", u, r)
    log_g = -0.5 * nis - 0.5 * np.log(det) - 0.5 * dim * math.log(2 * math.pi)
    eps = 1.0 / (1.0 + math.exp(-theta[3]))
    a = math.log1p(-eps) + log_g
    b = math.log(eps) + log_u
    ll = np.logaddexp(a, b)
    gam = np.exp(a - ll)  # inlier responsibility
    # d log_g / dS = -0.5 (S^-1 - u u^T), weighted by the responsibility
    G = (-0.5 * w * gam)[:, None, None] * (Sinv - u[:, :, None] * u[:, None, :])
    gA = flat @ G.reshape(-1)  # dS/dtheta_c is a combination of the terms (_covariances)
    grad = np.empty(5)
    grad[0] = sr * gA[0] + 0.5 * x * gA[2]
    grad[1] = st * gA[1] + 0.5 * x * gA[2]
    grad[2] = kap * gA[3]
    grad[3] = float(np.sum(w * ((1.0 - gam) - eps)))
    grad[4] = kv * gA[4]
    return -float(w @ ll), -(M.T @ grad)


# the stated model, 5% wrong pairs, no extra detection noise over long horizons
_BASE = np.array([0.0, 0.0, 0.0, -3.0, -9.0])
_BOUNDS = {
    0: (-14.0, 14.0),
    1: (-14.0, 14.0),
    2: (-14.0, 14.0),
    3: (-12.0, 3.0),
    4: (-14.0, 5.0),
}


def _parameter_map(odometry: str) -> np.ndarray:
    """``M`` (4, k) for ``theta = base + M phi``: ``odometry`` ``"blocks"`` (one factor per
    block), ``"common"`` (one factor on the whole odometry covariance) or ``"stated"``."""
    cols = {
        "blocks": [[1, 0, 0, 0, 0], [0, 1, 0, 0, 0]],
        "common": [[1, 1, 0, 0, 0]],
        "stated": [],
    }
    rest = [[0, 0, 1, 0, 0], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1]]
    return np.array(cols[odometry] + rest, dtype=float).T


def _bfgs(
    f: Callable[[np.ndarray], tuple[float, np.ndarray]],
    x0: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    max_iter: int = 100,
) -> tuple[np.ndarray, float]:
    """A small BFGS with backtracking and box bounds (by projection) for the fit's two to
    four parameters: scipy's L-BFGS-B spent milliseconds of bookkeeping per iteration here,
    more than the likelihood itself."""
    x = np.clip(x0, lo, hi)
    fx, g = f(x)
    H = np.eye(len(x))
    scaled = False
    for _ in range(max_iter):
        p = -H @ g
        if float(g @ p) >= 0.0:  # not a descent direction: restart from steepest descent
            H = np.eye(len(x)) * (float(np.diag(H).mean()) if scaled else 1.0)
            p = -H @ g
        free = ~(((x <= lo) & (p < 0)) | ((x >= hi) & (p > 0)))
        p = np.where(free, p, 0.0)
        if not np.any(p):
            break
        t = 1.0
        for _halving in range(30):
            xn = np.clip(x + t * p, lo, hi)
            fn, gn = f(xn)
            if fn <= fx + 1e-4 * float(g @ (xn - x)):
                break
            t *= 0.5
        else:
            break  # no decrease along the direction: converged as far as it goes
        s, y = xn - x, gn - g
        done = fx - fn <= 1e-10 * (1.0 + abs(fx)) and float(np.max(np.abs(s))) < 1e-7
        x, fx, g = xn, fn, gn
        if done or float(np.max(np.abs(np.where(free, g, 0.0)))) < 1e-6 * (1.0 + abs(fx)):
            break
        sy = float(s @ y)
        if sy > 1e-12:
            if not scaled:  # the first curvature sets the scale of the inverse Hessian
                H = np.eye(len(x)) * sy / float(y @ y)
                scaled = True
            rho = 1.0 / sy
            V = np.eye(len(x)) - rho * np.outer(s, y)
            H = V @ H @ V.T + rho * np.outer(s, s)
    return x, float(fx)


def _fit(
    r: np.ndarray,
    A: np.ndarray,
    log_u: float,
    M: np.ndarray,
    w_se: np.ndarray,
    start: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The maximum composite-likelihood ``theta`` (4,) under the map ``M`` (every pair counted
    once) and the standard errors of ``phi`` from the Hessian of the likelihood with the pairs
    weighted by ``w_se`` (:func:`_overlap_weights`: the evidence the correlated pairs really
    carry), by central differences of the analytic gradient. Without a ``start`` (a
    ``theta``), the descent starts from the stated model and from odometry scales 50 times
    larger, and the best is kept: where the stated odometry is a small part of the spread
    the likelihood is flat around it, and a descent from there alone stops before the
    optimum (a stated odometry that is too large dominates the spread and shows at once)."""
    bounds = [_BOUNDS[int(np.flatnonzero(col)[-1])] for col in M.T]
    odo = np.array([bool(col[0] or col[1]) for col in M.T])
    ones = np.ones(len(r))
    if start is not None:
        starts = [np.linalg.lstsq(M, np.asarray(start) - _BASE, rcond=None)[0]]
    else:
        starts = [np.where(odo, x, 0.0) for x in ((0.0, 4.0) if odo.any() else (0.0,))]
    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])

    def f(x: np.ndarray) -> tuple[float, np.ndarray]:
        return _nll(x, M, _BASE, r, A, log_u, ones)

    best: tuple[float, np.ndarray] | None = None
    for x0 in starts:
        x, fx = _bfgs(f, np.asarray(x0, dtype=float), lo, hi)
        if best is None or fx < best[0]:
            best = (fx, x)
    assert best is not None
    phi = best[1]
    k = len(phi)
    h = 1e-4
    Hm = np.empty((k, k))
    for i in range(k):
        e = np.zeros(k)
        e[i] = h
        Hm[i] = (
            _nll(phi + e, M, _BASE, r, A, log_u, w_se)[1]
            - _nll(phi - e, M, _BASE, r, A, log_u, w_se)[1]
        ) / (2 * h)
    Hm = 0.5 * (Hm + Hm.T)
    try:
        var = np.diag(np.linalg.inv(Hm))
    except np.linalg.LinAlgError:
        var = np.full(k, np.inf)
    se = np.where(np.isfinite(var) & (var > 0), np.sqrt(np.abs(var)), np.inf)
    return _BASE + M @ phi, se


def _horizon_growth(
    r: np.ndarray, A: np.ndarray, long: np.ndarray, radius: float, min_pairs: int
) -> float:
    """The detection scale that the long pairs alone show (``nan`` with fewer than
    ``min_pairs`` of them): a fit of one odometry factor, ``kappa`` and the outliers to the
    long pairs, wrong pairs uniform over a ball that holds 99% of their innovations (an
    estimator's associations reach farther than the links' pairing ball). Detection errors
    that are independent from frame to frame give the short links' ``kappa``; errors that
    persist over a few frames and change with the viewpoint give a larger one."""
    if int(np.count_nonzero(long)) < min_pairs:
        return math.nan
    rl = r[long]
    AL = A[:, long].copy()
    AL[4] = 0.0
    reach = max(radius, float(np.quantile(np.linalg.norm(rl, axis=1), 0.99)))
    log_u = -_log_ball(rl.shape[1], reach)
    M = np.array([[1, 1, 0, 0, 0], [0, 0, 1, 0, 0], [0, 0, 0, 1, 0]], dtype=float).T
    theta, _ = _fit(rl, AL, log_u, M, np.ones(len(rl)))
    return float(math.exp(theta[2]))


def _overlap_weights(span: np.ndarray, long: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Weights (P,) of the pairs in the composite likelihood: 1 for a link; for a long pair,
    ``1 / (1 + (c - 1) rho)`` with ``c`` the mean number of long pairs that span each of its
    odometry steps and ``rho`` (P,) the odometry's share of its innovation covariance. Long
    pairs over the same steps share that odometry noise (correlation about ``rho``), so ``c``
    of them carry the evidence of ``c / (1 + (c - 1) rho)`` independent ones; unweighted, the
    fit would count one drift realisation many times over and report a standard error far
    too small."""
    w = np.ones(len(span))
    idx = np.flatnonzero(long)
    if not len(idx):
        return w
    ka, kb = span[idx, 0], span[idx, 1]
    n = int(span.max()) + 2
    diff = np.zeros(n)
    np.add.at(diff, ka + 1, 1.0)  # steps ka+1 .. kb
    np.add.at(diff, kb + 1, -1.0)
    cover = np.cumsum(diff)  # long pairs over step k
    total = np.concatenate([[0.0], np.cumsum(cover)])  # total[k] = sum of cover[0..k-1]
    mean_cover = np.maximum((total[kb + 1] - total[ka + 1]) / np.maximum(kb - ka, 1), 1.0)
    w[idx] = 1.0 / (1.0 + (mean_cover - 1.0) * np.clip(rho[idx], 0.0, 1.0))
    return w


def _pair_shares(theta: np.ndarray, A: np.ndarray) -> np.ndarray:
    """The odometry's share (P,) of ``tr S`` of each pair at ``theta``."""
    S, _ = _covariances(theta, A)
    tr = np.trace(S, axis1=1, axis2=2)
    det = math.exp(theta[2]) * A[3] + math.exp(theta[4]) * A[4]
    return 1.0 - np.trace(det, axis1=1, axis2=2) / tr


def _informative_axes(r: np.ndarray) -> np.ndarray:
    """Innovation axes with evidence (module docstring, step 2): not identically zero."""
    rms = np.sqrt(np.mean(r**2, axis=0))
    return np.flatnonzero(rms > 1e-9 * max(float(rms.max()), 1e-300))


def _mean_nis(r: np.ndarray, S: np.ndarray) -> float:
    if not len(r):
        return math.nan
    return float(np.mean(np.einsum("pi,pij,pj->p", r, _inv_det(S)[0], r)))


def _odometry_share(theta: np.ndarray, A: np.ndarray) -> float:
    """Mean share of the odometry in ``tr S`` over the pairs ``A`` at ``theta``."""
    return float(np.mean(_pair_shares(theta, A))) if A.shape[1] else 0.0


def fit_scales(
    terms: PairTerms,
    *,
    min_pairs: int = 200,
    max_log_se: float = 0.25,
    prior_log_sd: float = 5.0,
    odometry_z: float = 1.0,
    min_odometry_share: float = 0.02,
    max_links: int = 2000,
    max_horizon_growth: float = 4.0,
    min_horizon_pairs: int = 50,
    frame: int | None = None,
) -> NoiseCalibration:
    """Step 3 (and 4) of the module docstring: the scale factors that make the stated model
    explain the re-observations, or the stated model with the reason it was kept.

    The estimate maximises the composite likelihood of all pairs; its standard errors come
    from the likelihood with the pairs weighted by :func:`_overlap_weights` (long pairs over
    the same odometry steps share its noise, so they carry less evidence than their number).
    Each log-scale then has a normal prior of standard deviation ``prior_log_sd`` centred on
    the stated model, and the scale used is the posterior mean given the estimate and its
    standard error: where the re-observations say little about a scale (the odometry of a
    robot whose detections are far noisier than its drift over a track), it stays near the
    stated value; where they say much, the data decide. An odometry scale that moves by less
    than ``odometry_z`` standard errors stays at the stated value. First
    one factor per odometry block and ``kappa``; when a block's log-scale has a posterior
    standard error above ``max_log_se``, one common factor on the whole odometry covariance.
    When the odometry explains less than ``min_odometry_share`` of the long pairs' innovation
    spread under both the stated and the fitted model, its stated covariance is kept.
    ``kappa`` is kept at 1 when its standard error exceeds ``max_log_se``. When the
    detection scale that the long pairs alone show (:func:`_horizon_growth`, at least
    ``min_horizon_pairs`` of them) exceeds ``max_horizon_growth`` times the short links', the
    detections' error grows with the horizon (an object's centroid moves with the viewpoint),
    neither scale is measured, and every stated covariance is kept. At most
    ``max_links`` links (evenly spaced) enter the fit, every long pair does."""
    n_links = int(np.count_nonzero(~terms.long)) if terms.links is None else int(terms.links)
    n_tracks = int(np.count_nonzero(terms.long))
    common = {"links": n_links, "track_pairs": n_tracks, "radius": terms.radius, "frame": frame}
    if n_links < min_pairs:
        return NoiseCalibration(
            False,
            STATED,
            f"stated covariances kept: only {n_links} unambiguous re-observation pairs "
            f"(at least {min_pairs} needed)",
            **common,
        )
    link_idx = np.flatnonzero(~terms.long)
    if len(link_idx) > max_links:
        link_idx = link_idx[np.linspace(0, len(link_idx) - 1, max_links).astype(np.int64)]
    sel = np.concatenate([link_idx, np.flatnonzero(terms.long)])
    axes = _informative_axes(terms.r[sel])
    r = terms.r[sel][:, axes]
    A = terms.A[sel][:, :, axes][:, :, :, axes]
    long = terms.long[sel]
    # the fifth term: the detections' covariance again, on long pairs only (their extra
    # noise over horizons where the object is seen from other viewpoints)
    A = np.concatenate([A, (A[:, 3] * long[:, None, None])[:, None]], axis=1)
    span = terms.span[sel] if len(terms.span) else np.zeros((len(sel), 2), dtype=np.int64)
    ok = np.all(np.linalg.eigvalsh(A.sum(axis=1)) > 0, axis=1)  # a pair that can be scored
    r, long, span = r[ok], long[ok], span[ok]
    A = _by_term(A[ok])
    dim = len(axes)
    log_u = -_log_ball(dim, terms.radius)
    fixed: list[str] = []
    growth = _horizon_growth(r, A, long, terms.radius, min_horizon_pairs)
    # a first fit gives each long pair's odometry share, hence its weight for the errors
    theta0, _ = _fit(r, A, log_u, _parameter_map("common"), np.ones(len(r)))
    w = _overlap_weights(span, long, _pair_shares(theta0, A))
    theta, se_phi = _fit(r, A, log_u, _parameter_map("blocks"), w, theta0)
    se = (float(se_phi[0]), float(se_phi[1]), float(se_phi[2]))
    odometry = "blocks"
    if max(se[:2]) > max_log_se:
        odometry = "common"
        theta, se_phi = _fit(r, A, log_u, _parameter_map("common"), w, theta0)
        se = (float(se_phi[0]), float(se_phi[0]), float(se_phi[1]))
    stated_odo = np.array([0.0, 0.0, theta[2], theta[3], theta[4]])
    share = max(_odometry_share(theta, A[:, long]), _odometry_share(stated_odo, A[:, long]))
    reason = ""
    if share < min_odometry_share:
        reason = f"its noise is {share:.1%} of the re-observations' spread"
        odometry = "stated"
        theta, se_phi = _fit(r, A, log_u, _parameter_map("stated"), w, theta0)
        se = (math.nan, math.nan, float(se_phi[0]))
        fixed += ["rotation", "translation"]
    if not se[2] <= max_log_se:
        theta[2] = 0.0
        fixed.append("detection")
    # the prior log s ~ N(0, prior_log_sd^2) around the stated model: the posterior mean of
    # each log-scale given the estimate and its standard error; an odometry scale that moves
    # by less than its standard error is not a finding and stays at the stated value
    for i in range(3):
        if math.isfinite(se[i]):
            theta[i] *= prior_log_sd**2 / (prior_log_sd**2 + se[i] ** 2)
        elif i < 2 and odometry != "stated":
            theta[i] = 0.0
    if odometry != "stated" and all(abs(theta[i]) < odometry_z * se[i] for i in range(2)):
        theta[:2] = 0.0
        fixed += ["rotation", "translation"]
        reason = f"the data do not move it by {odometry_z:g} standard errors"
        odometry = "stated"
    sr, st, kap_short = (float(v) for v in np.exp(theta[:3]))
    kap_extra = math.exp(theta[4]) if theta[4] > _BASE[4] + 1.0 else 0.0
    if growth > max_horizon_growth * kap_short:
        # the detections' error grows with the horizon: the short links cannot measure it,
        # and over long pairs it is confounded with the odometry's drift, so neither scale
        # is measured; the stated model is kept (its NIS is still reported)
        theta[:3] = 0.0
        theta[4] = _BASE[4]
        sr = st = 1.0
        fixed = ["rotation", "translation", "detection"]
        odometry = "horizon"
        reason = (
            f"the detections' error grows with the horizon (x{growth / kap_short:.3g} from "
            "short links to long pairs), so the re-observations cannot separate the "
            "odometry's noise from the detections'"
        )
    # the detections' covariance must cover the whole horizon over which a landmark is
    # associated: the short-term scale plus the long pairs' extra
    kap = kap_short + kap_extra if "detection" not in fixed else 1.0
    scales = NoiseScales(sr, st, kap)
    # step 4: NIS of the pairs the fit explains
    S_cal, _ = _covariances(theta, A)
    eps = 1.0 / (1.0 + math.exp(-theta[3]))
    S_inv, S_det = _inv_det(S_cal)
    nis_cal = np.einsum("pi,pij,pj->p", r, S_inv, r)
    log_g = -0.5 * nis_cal - 0.5 * np.log(S_det) - 0.5 * dim * math.log(2 * math.pi)
    inl = (math.log1p(-eps) + log_g) >= (math.log(eps) + log_u)

    def nis_of(t: np.ndarray, which: np.ndarray) -> float:
        return _mean_nis(r[which], _covariances(t, A[:, which])[0])

    odo, det = inl & long, inl & ~long
    nis = {
        "odometry_stated": nis_of(np.array([0.0, 0.0, theta[2], theta[3], theta[4]]), odo),
        "odometry_calibrated": nis_of(theta, odo),
        "detection_stated": nis_of(np.array([theta[0], theta[1], 0.0, theta[3], theta[4]]), det),
        "detection_calibrated": nis_of(theta, det),
        "odometry_pairs": int(np.count_nonzero(odo)),
        "detection_pairs": int(np.count_nonzero(det)),
        "odometry_share": share,
        "detection_short_scale": kap_short,
        "detection_long_extra": kap_extra,
        "detection_horizon_growth": growth / kap_short if math.isfinite(growth) else math.nan,
    }
    how = {
        "blocks": f"one factor per block (log standard errors {se[0]:.2g}, {se[1]:.2g})",
        "common": f"one factor on the whole covariance (log standard error {se[0]:.2g})",
    }
    if odometry == "horizon":
        note = f"all kept: {reason}"
    elif odometry == "stated":
        note = f"odometry kept: {reason}"
    else:
        note = f"odometry: {how[odometry]}"
    return NoiseCalibration(
        True,
        scales,
        f"fitted from {n_links} re-observation links and {n_tracks} long pairs; {note}",
        dim=dim,
        log_se=se,
        fixed=tuple(fixed),
        outlier_fraction=eps,
        nis=nis,
        **common,
    )


def calibration_metrics(report: dict | None) -> dict[str, object]:
    """Flat metric keys of an estimator's calibration report (``RunSummary.extra
    ["calibration"]``, :meth:`.Estimator.calibration_report`) for the run's metrics: the mode,
    the model in use, the mean NIS of the final fit under the stated and the calibrated model
    (``nis_dim`` is what a consistent model gives), the associations' mean D2 before and
    after the switch (below 3 by the gate's selection), and the summary sentence."""
    if not report:
        return {}
    final = report.get("final") or {}
    nis = final.get("nis") or {}
    in_use = report.get("in_use") or {}
    assoc = report.get("nis_associations") or {}
    out: dict[str, object] = {
        "calibration_mode": report.get("mode"),
        "calibration_switch_frame": report.get("switch_frame"),
        "calibration_rotation_scale": in_use.get("rotation_scale"),
        "calibration_translation_scale": in_use.get("translation_scale"),
        "calibration_detection_scale": in_use.get("detection_scale"),
        "calibration_links": final.get("links"),
        "nis_dim": final.get("dim"),
    }
    for key in (
        "odometry_stated",
        "odometry_calibrated",
        "detection_stated",
        "detection_calibrated",
    ):
        v = nis.get(key)
        out[f"nis_{key}"] = None if v is None or not math.isfinite(v) else float(v)
    out["nis_associations_stated"] = assoc.get("stated")
    out["nis_associations_calibrated"] = assoc.get("calibrated")
    out["calibration_summary"] = report.get("summary")
    return out


__all__ = [
    "STATED",
    "NoiseCalibration",
    "NoiseCalibrationError",
    "NoiseScales",
    "PairTerms",
    "ReobservationCollector",
    "calibration_metrics",
    "fit_scales",
    "push_frame",
]
