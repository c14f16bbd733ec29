"""Links and tracks of re-observations, found online (step 1 of :mod:`.`)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np

from ..geometry import adjoint
from ..types import Frame
from .model import NoiseCalibrationError, PairTerms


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
