"""Object detections from rendered RGB-D frames, made the way a real pipeline makes them.

For every frame (:meth:`ObjectDetector.detect`):

1. **Instance masks.** The rendered per-pixel object ids stand in for an instance segmenter:
   the mask of object ``j`` is the pixels whose ray hit it first (occluded parts are not in it)
   and that have a depth measurement.
2. **Occlusion and size filter.** An object is a candidate when its mask has at least
   ``min_area`` of the image's pixels and at least ``min_visible`` of its camera-facing surface
   is visible. The visible fraction comes from ``samples_per_object`` fixed surface samples of
   the object (:func:`.meshes.sample_surface`): a sample facing the camera counts as visible
   when it projects into the image and nothing is rendered in front of it (rendered depth at
   its pixel >= its depth - tolerance, or the pixel shows the same object). Out-of-image
   samples count as hidden, so strongly truncated objects are dropped too. A candidate is
   detected with probability ``p_detect`` (missed detections).
3. **Back-projection.** The mask pixels ``(u, v)`` with their *noisy* depths ``z`` give camera
   points ``P = z K^-1 [u, v, 1]`` (at most ``max_points``, drawn at random, for the moments;
   the count ``n`` is the full mask's). The detection is their centroid ``c``, dropped when
   ``|c| > max_range``.
4. **Covariance** (camera frame, then rotated into the body frame with the camera extrinsic)::

       R = shape_sigma^2 (S + s u u^T) + S / n + floor_sigma^2 I

   ``S`` is the points' covariance (their spread), ``s = trace(S) / 3``, ``u`` the unit ray to
   the centroid. ``S / n`` is the standard error of the centroid under pixel noise; the first
   term is the partial-visibility error: the centroid of the *visible* surface moves with the
   viewpoint by a fraction of the object's extent, across the ray as far as the points spread
   and along the ray by about the same (the unseen back of an object is as deep as its seen
   face is wide). A mask that touches the image border is a cut-off view of its object, whose
   centroid can be off by up to half the object: it gets ``shape_sigma_truncated`` instead
   (the pipeline knows this from the mask alone). ``floor_sigma`` keeps ``R`` positive
   definite for tiny masks. The measured
   consistency (mean NEES against the object centres) is reported in the data set's ``extra``.
5. **Classes.** The classifier model of the simulator
   (:class:`bpda_slam.datasets.sim.sensor.ClassifierModel`, a confusion matrix with more
   confusion between :data:`.scenes.SIMILAR_PAIRS`) turns the true class into a probability
   vector; its confidence is the detection's ``score``.
6. **False positives.** ``Poisson(fp_rate)`` per frame: the detector fires on a patch of
   background (wall, floor, poster, ceiling): a random window around a random background pixel,
   the pixels of the same surface in it (at least ``min_area``), back-projected and summarised
   exactly like an object, with a class drawn uniformly. Their ground-truth id is -1.

The detections of a frame are shuffled (their order carries no ground truth). Positions and
covariances are in the **body** frame (DESIGN.md §1), via ``Camera.T_body_cam``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bpda_slam.datasets.sim.sensor import ClassifierModel

from .meshes import sample_surface
from .render import Camera, RenderedFrame
from .scenes import Scene


@dataclass(frozen=True)
class DetectorModel:
    """Parameters of :class:`ObjectDetector` (module docstring): ``min_area`` (fraction of the
    image's pixels), ``min_visible`` (fraction of the camera-facing surface), ``p_detect``,
    ``max_range`` (m, centroid distance from the camera), ``shape_sigma``,
    ``shape_sigma_truncated``, ``floor_sigma`` (m),
    ``max_points``, ``fp_rate`` (false positives per frame), ``fp_window`` (half-size range of a
    false positive's window as a fraction of the image width), ``visibility_tolerance`` (m),
    ``samples_per_object``."""

    min_area: float = 0.002
    min_visible: float = 0.35
    p_detect: float = 0.95
    max_range: float = 5.0
    shape_sigma: float = 0.3
    shape_sigma_truncated: float = 0.7
    floor_sigma: float = 0.02
    max_points: int = 2000
    fp_rate: float = 0.1
    fp_window: tuple[float, float] = (0.03, 0.08)
    visibility_tolerance: float = 0.05
    samples_per_object: int = 400


@dataclass(frozen=True)
class FrameDetections:
    """The detections of one frame (M of them): ``position`` (M, 3) and ``covariance``
    (M, 3, 3) in the body frame, ``probs`` (M, K), ``score`` (M,), ``gt`` (M,) landmark id or -1
    (false positive), ``true_class`` (M,) or -1, ``pred_class`` (M,), ``pixels`` (M,) mask
    size, ``visible`` (M,) visible fraction (NaN for false positives), ``truncated`` (M,) whether
    the mask touches the image border."""

    position: np.ndarray
    covariance: np.ndarray
    probs: np.ndarray
    score: np.ndarray
    gt: np.ndarray
    true_class: np.ndarray
    pred_class: np.ndarray
    pixels: np.ndarray
    visible: np.ndarray
    truncated: np.ndarray

    @property
    def count(self) -> int:
        return int(self.gt.shape[0])


def point_moments(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (3,) and covariance (3, 3) (normalised by the count) of points (N, 3)."""
    c = P.mean(axis=0)
    D = P - c
    return c, D.T @ D / P.shape[0]


def detection_covariance(
    c: np.ndarray, S: np.ndarray, n: int, shape_sigma: float, floor_sigma: float
) -> np.ndarray:
    """``R = shape_sigma^2 (S + s u u^T) + S / n + floor_sigma^2 I`` (module docstring, step 4)
    for a centroid ``c`` (3,), point covariance ``S`` (3, 3) of ``n`` points, in the frame
    they are expressed in (whose origin is the sensor)."""
    u = c / max(float(np.linalg.norm(c)), 1e-9)
    s = float(np.trace(S)) / 3.0
    R = shape_sigma**2 * (S + s * np.outer(u, u)) + S / max(n, 1) + floor_sigma**2 * np.eye(3)
    return 0.5 * (R + R.T)


class ObjectDetector:
    """Turns a rendered frame and its noisy depth into :class:`FrameDetections`."""

    def __init__(
        self,
        scene: Scene,
        camera: Camera,
        model: DetectorModel,
        classifier: ClassifierModel,
        sample_rng: np.random.Generator,
    ) -> None:
        self.scene = scene
        self.camera = camera
        self.model = model
        self.classifier = classifier
        pts, nrm, own = [], [], []
        for obj in scene.objects:
            p, n, _ = sample_surface(obj.mesh, model.samples_per_object, sample_rng)
            pts.append(p)
            nrm.append(n)
            own.append(np.full(p.shape[0], obj.id))
        self._sp = np.concatenate(pts) if pts else np.zeros((0, 3))
        self._sn = np.concatenate(nrm) if nrm else np.zeros((0, 3))
        self._so = np.concatenate(own) if own else np.zeros(0, dtype=np.int64)
        self._rays = camera.rays()
        self._R_bc = camera.T_body_cam[:3, :3]
        self._t_bc = camera.T_body_cam[:3, 3]

    @property
    def num_objects(self) -> int:
        return len(self.scene.objects)

    def min_pixels(self) -> float:
        return self.model.min_area * self.camera.width * self.camera.height

    def visible_fraction(self, frame: RenderedFrame, T_world_cam: np.ndarray) -> np.ndarray:
        """Fraction (N_objects,) of each object's camera-facing surface samples that are in the
        image and not hidden by anything else (module docstring, step 2)."""
        R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
        p = (self._sp - o) @ R
        n = self._sn @ R
        facing = np.einsum("ij,ij->i", n, p) < 0.0
        z = p[:, 2]
        cam = self.camera
        in_front = facing & (z > 0.05)
        row = np.full(z.shape, -1, dtype=np.int64)
        col = np.full(z.shape, -1, dtype=np.int64)
        if np.any(in_front):
            row[in_front], col[in_front] = cam.project(p[in_front])
        inside = in_front & (row >= 0) & (row < cam.height) & (col >= 0) & (col < cam.width)
        vis = np.zeros(z.shape, dtype=bool)
        r, c = row[inside], col[inside]
        tol = self.model.visibility_tolerance + 0.02 * z[inside]
        rendered = frame.depth[r, c]
        vis[inside] = (frame.object[r, c] == self._so[inside]) | (
            (rendered == 0) | (rendered >= z[inside] - tol)
        )
        n_obj = self.num_objects
        front = np.bincount(self._so[facing], minlength=n_obj).astype(float)
        seen = np.bincount(self._so[vis & facing], minlength=n_obj).astype(float)
        return np.divide(seen, front, out=np.zeros(n_obj), where=front > 0)

    def touches_border(self, pix: np.ndarray) -> bool:
        """Whether any of the flat pixel indices ``pix`` lies on the image border."""
        W, H = self.camera.width, self.camera.height
        rows, cols = np.divmod(pix, W)
        return bool(np.any((rows == 0) | (rows == H - 1) | (cols == 0) | (cols == W - 1)))

    def _summarise(
        self, pix: np.ndarray, depth: np.ndarray, rng: np.random.Generator, truncated: bool
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Body-frame centroid and covariance of the back-projected pixels ``pix`` (flat
        indices with depth), or ``None`` beyond ``max_range``."""
        n = int(pix.shape[0])
        if n > self.model.max_points:
            pix = rng.choice(pix, self.model.max_points, replace=False)
        P = self._rays[pix] * depth[pix, None].astype(np.float64)
        c, S = point_moments(P)
        if float(np.linalg.norm(c)) > self.model.max_range:
            return None
        shape = self.model.shape_sigma_truncated if truncated else self.model.shape_sigma
        Rc = detection_covariance(c, S, n, shape, self.model.floor_sigma)
        return self._R_bc @ c + self._t_bc, self._R_bc @ Rc @ self._R_bc.T

    def detect(
        self,
        frame: RenderedFrame,
        depth: np.ndarray,
        T_world_cam: np.ndarray,
        rng: np.random.Generator,
    ) -> FrameDetections:
        """The detections of one frame from its rendering ``frame`` (ids, surfaces), the noisy
        ``depth`` (H, W) the sensor measured, and the true camera pose ``T_world_cam`` (used only
        to place the visibility samples, as a renderer would)."""
        m = self.model
        obj = frame.object.ravel()
        z = depth.ravel()
        has = (obj >= 0) & (z > 0)
        idx = np.flatnonzero(has)
        owner = obj[idx]
        counts = np.bincount(owner, minlength=self.num_objects)
        min_px = self.min_pixels()
        visible = np.zeros(self.num_objects)
        candidates = np.flatnonzero(counts >= max(min_px, 3))
        if candidates.size:
            visible = self.visible_fraction(frame, T_world_cam)
            candidates = candidates[visible[candidates] >= m.min_visible]
            candidates = candidates[rng.random(candidates.size) < m.p_detect]
        order = np.argsort(owner, kind="stable")
        starts = np.searchsorted(owner[order], np.arange(self.num_objects + 1))
        pos, cov, gt, npx, vis, trunc = [], [], [], [], [], []
        for j in candidates:
            pix = idx[order[starts[j] : starts[j + 1]]]
            cut = self.touches_border(pix)
            out = self._summarise(pix, z, rng, cut)
            if out is None:
                continue
            pos.append(out[0])
            cov.append(out[1])
            gt.append(int(j))
            npx.append(int(pix.shape[0]))
            vis.append(float(visible[j]))
            trunc.append(cut)
        for _ in range(int(rng.poisson(m.fp_rate))):
            fp = self._false_positive(frame, z, rng)
            if fp is not None:
                pos.append(fp[0])
                cov.append(fp[1])
                gt.append(-1)
                npx.append(fp[2])
                vis.append(float("nan"))
                trunc.append(fp[3])
        k = len(gt)
        gt_arr = np.array(gt, dtype=np.int64)
        real = gt_arr >= 0
        true_class = np.full(k, -1, dtype=np.int64)
        true_class[real] = self.scene.landmark_classes[gt_arr[real]]
        K = self.classifier.num_classes
        pred = np.empty(k, dtype=np.int64)
        pred[real] = self.classifier.sample_predicted(rng, true_class[real])
        pred[~real] = rng.integers(0, K, int(np.sum(~real)))
        probs, score = self.classifier.sample_probabilities(rng, pred)
        perm = rng.permutation(k)
        return FrameDetections(
            position=np.array(pos).reshape(-1, 3)[perm],
            covariance=np.array(cov).reshape(-1, 3, 3)[perm],
            probs=probs.reshape(k, K)[perm],
            score=np.asarray(score, dtype=float).reshape(k)[perm],
            gt=gt_arr[perm],
            true_class=true_class[perm],
            pred_class=pred[perm],
            pixels=np.array(npx, dtype=np.int64)[perm],
            visible=np.array(vis, dtype=float)[perm],
            truncated=np.array(trunc, dtype=bool)[perm],
        )

    def _false_positive(
        self, frame: RenderedFrame, z: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, int, bool] | None:
        """A detection on a background patch (module docstring, step 6), or ``None`` when the
        patch has too few pixels or lies beyond range."""
        H, W = self.camera.height, self.camera.width
        geom = frame.geometry.ravel()
        background = np.flatnonzero((frame.object.ravel() < 0) & (geom >= 0) & (z > 0))
        if background.size == 0:
            return None
        seed = int(rng.choice(background))
        r0, c0 = divmod(seed, W)
        half = max(2, int(rng.uniform(*self.model.fp_window) * W))
        rows = np.arange(max(0, r0 - half), min(H, r0 + half + 1))
        cols = np.arange(max(0, c0 - half), min(W, c0 + half + 1))
        win = (rows[:, None] * W + cols[None, :]).ravel()
        win = win[(geom[win] == geom[seed]) & (frame.object.ravel()[win] < 0) & (z[win] > 0)]
        if win.size < max(self.min_pixels(), 3):
            return None
        cut = self.touches_border(win)
        out = self._summarise(win, z, rng, cut)
        if out is None:
            return None
        return out[0], out[1], int(win.size), cut
