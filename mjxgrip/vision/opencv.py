"""The same matcher on OpenCV: ``cv2.matchTemplate(TM_CCOEFF_NORMED)`` with the bank's masks,
``cv2.pyrDown`` for the pyramid, one image per thread on all CPU cores.

It is the baseline of the benchmark and the peer a user would otherwise pick: the exhaustive
search (every template at full resolution over the search window) and the same coarse-to-fine
algorithm as `mjxgrip.vision.match.match_pyramid`. Sub-pixel and sub-angle refinement use the
same formulas as the JAX matcher (NumPy here), so both return the same poses up to float noise.
Images are float32 (B, H, W) in [0, 1]; poses (B, 3) [x_m, y_m, theta_rad].
"""

from __future__ import annotations

import contextlib
import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from mjxgrip.vision.templates import TemplateBank

__all__ = ["opencv_match", "OpenCVBank", "opencv_bank", "opencv_threads"]


class OpenCVBank:
    """Host (NumPy) copies of a bank's arrays for OpenCV (built once; reused per image)."""

    def __init__(self, bank: TemplateBank):
        self.angles = np.asarray(bank.angles, np.float64)
        self.templates = np.ascontiguousarray(np.asarray(bank.templates, np.float32))
        masks = np.asarray(bank.masks, np.float32)
        self.full_mask = bool(np.all(masks > 0.5))
        self.masks = np.ascontiguousarray(masks)
        self.coarse_templates = (
            None
            if bank.coarse_templates is None
            else np.ascontiguousarray(np.asarray(bank.coarse_templates, np.float32))
        )
        self.coarse_masks = (
            None
            if bank.coarse_masks is None
            else np.ascontiguousarray(np.asarray(bank.coarse_masks, np.float32))
        )
        self.layout = bank.layout
        self.periodic = bank.periodic
        self.step_rad = bank.step_rad
        self.K = np.asarray(bank.camera.K, np.float64)
        self.R = np.asarray(bank.camera.R, np.float64)
        self.t = np.asarray(bank.camera.t, np.float64)

    def mask(self, n: int, coarse: bool = False):
        if self.full_mask:
            return None
        m = self.coarse_masks if coarse else self.masks
        return m[0] if m.shape[0] == 1 else m[n]


def opencv_bank(bank: TemplateBank) -> OpenCVBank:
    return OpenCVBank(bank)


@contextlib.contextmanager
def opencv_threads(num: int):
    """Set OpenCV's own thread count for the block (1 while we run our own thread pool)."""
    import cv2  # optional dependency

    old = cv2.getNumThreads()
    cv2.setNumThreads(num)
    try:
        yield
    finally:
        cv2.setNumThreads(old)


def _parabola(sm, s0, sp):
    den = sm - 2.0 * s0 + sp
    return float(np.clip(0.5 * (sm - sp) / den, -0.5, 0.5)) if den < 0 else 0.0


def _peak(r: np.ndarray) -> tuple[float, float, float]:
    """Best score and sub-pixel (u, v) of one score map (same quadric as the JAX matcher)."""
    oh, ow = r.shape
    iv, iu = np.unravel_index(int(np.argmax(r)), r.shape)
    s0 = float(r[iv, iu])
    if not (0 < iu < ow - 1 and 0 < iv < oh - 1):
        return s0, float(iu), float(iv)
    n = r[iv - 1 : iv + 2, iu - 1 : iu + 2].astype(np.float64)
    col = n.sum(axis=0)  # index du + 1
    row = n.sum(axis=1)
    b = (col[2] - col[0]) / 6.0
    c = (row[2] - row[0]) / 6.0
    d = (col[2] + col[0] - 2 * col[1]) / 6.0
    f = (row[2] + row[0] - 2 * row[1]) / 6.0
    e = (n[2, 2] - n[0, 2] - n[2, 0] + n[0, 0]) / 4.0
    det = 4 * d * f - e * e
    if d < 0 and f < 0 and det > 0:
        du = float(np.clip((e * c - 2 * f * b) / det, -1, 1))
        dv = float(np.clip((e * b - 2 * d * c) / det, -1, 1))
    else:
        du = _parabola(n[1, 0], s0, n[1, 2])
        dv = _parabola(n[0, 1], s0, n[2, 1])
    return s0, iu + du, iv + dv


def vertex3(sm, s0, sp, hm, hp):
    a = (hp * (sm - s0) + hm * (sp - s0)) / (hm * hp * (hm + hp))
    b = ((sp - s0) - a * hp * hp) / hp
    if a >= 0:
        return 0.0
    return float(np.clip(-b / (2 * a), -0.5 * hm, 0.5 * hp))


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _to_table(cb: OpenCVBank, u: float, v: float) -> tuple[float, float]:
    lay = cb.layout
    uv1 = np.array(
        [
            u + lay.crop_origin[0] + lay.ref_offset[0],
            v + lay.crop_origin[1] + lay.ref_offset[1],
            1.0,
        ]
    )
    d = cb.R.T @ np.linalg.solve(cb.K, uv1)
    c = -cb.R.T @ cb.t
    s = (lay.ref_height_m - c[2]) / d[2]
    return float(c[0] + s * d[0]), float(c[1] + s * d[1])


def _select(cb: OpenCVBank, scores: np.ndarray, pos: np.ndarray):
    """Pose from per-angle peaks; angles not evaluated carry score -inf."""
    n = len(scores)
    k = int(np.argmax(scores))
    if cb.periodic:
        km, kp = (k - 1) % n, (k + 1) % n
        ok = n >= 3
    else:
        km, kp = max(k - 1, 0), min(k + 1, n - 1)
        ok = 0 < k < n - 1
    th0 = cb.angles[k]
    hm = _wrap(th0 - cb.angles[km]) if cb.periodic else th0 - cb.angles[km]
    hp = _wrap(cb.angles[kp] - th0) if cb.periodic else cb.angles[kp] - th0
    ok = ok and np.isfinite(scores[km]) and np.isfinite(scores[kp]) and hm > 0 and hp > 0
    dth = vertex3(scores[km], scores[k], scores[kp], hm, hp) if ok else 0.0
    x, y = _to_table(cb, pos[k, 0], pos[k, 1])
    th, tht = th0 + dth, th0
    if cb.periodic:
        th, tht = _wrap(th), _wrap(tht)
    return (x, y, th), (x, y, tht), float(scores[k]), k


def _match_one_exhaustive(cb: OpenCVBank, img: np.ndarray):
    import cv2  # optional dependency

    lay = cb.layout
    u0, v0 = lay.crop_origin
    ch, cw = lay.crop
    crop = np.ascontiguousarray(img[v0 : v0 + ch, u0 : u0 + cw])
    n = len(cb.angles)
    scores = np.empty(n)
    pos = np.empty((n, 2))
    for i in range(n):
        r = cv2.matchTemplate(crop, cb.templates[i], cv2.TM_CCOEFF_NORMED, mask=cb.mask(i))
        scores[i], pos[i, 0], pos[i, 1] = _peak(r)
    return _select(cb, scores, pos)


def _candidates(profile: np.ndarray, k: int, w: int, periodic: bool) -> np.ndarray:
    n = len(profile)
    if periodic:
        left, right = np.roll(profile, 1), np.roll(profile, -1)
    else:
        left = np.concatenate([[-np.inf], profile[:-1]])
        right = np.concatenate([profile[1:], [-np.inf]])
    masked = np.where((profile >= left) & (profile > right), profile, -np.inf)
    top = np.argsort(-masked, kind="stable")[:k]
    idx = top[:, None] + np.arange(-w - 1, w + 2)[None, :]
    return np.mod(idx, n) if periodic else np.clip(idx, 0, n - 1)


def _match_one_pyramid(cb: OpenCVBank, img: np.ndarray, k: int, w: int):
    import cv2  # optional dependency

    lay = cb.layout
    u0, v0 = lay.crop_origin
    ch, cw = lay.crop
    crop = np.ascontiguousarray(img[v0 : v0 + ch, u0 : u0 + cw])
    coarse = crop
    for _ in range(lay.levels):
        coarse = cv2.pyrDown(coarse)
    n = len(cb.angles)
    profile = np.empty(n)
    for i in range(n):
        r = cv2.matchTemplate(
            coarse, cb.coarse_templates[i], cv2.TM_CCOEFF_NORMED, mask=cb.mask(i, coarse=True)
        )
        profile[i] = float(r.max())
    idx = _candidates(profile, k, w, cb.periodic)
    scores = np.full(n, -np.inf)
    pos = np.zeros((n, 2))
    for i in np.unique(idx):
        r = cv2.matchTemplate(crop, cb.templates[i], cv2.TM_CCOEFF_NORMED, mask=cb.mask(i))
        scores[i], pos[i, 0], pos[i, 1] = _peak(r)
    # the JAX path picks the best among the candidates' inner windows; their neighbours only
    # feed the parabola
    inner = np.unique(idx[:, 1:-1])
    best = inner[int(np.argmax(scores[inner]))]
    masked = np.full(n, -np.inf)
    masked[best] = scores[best]
    for j in ((best - 1) % n, (best + 1) % n) if cb.periodic else (best - 1, best + 1):
        if 0 <= j < n and np.isfinite(scores[j]):
            masked[j] = scores[j]
    return _select(cb, masked, pos)


def opencv_match(
    bank: TemplateBank | OpenCVBank,
    images: np.ndarray,
    *,
    method: str = "exhaustive",
    num_candidates: int = 3,
    fine_window_deg: float = 3.0,
    num_threads: int | None = None,
) -> dict[str, np.ndarray]:
    """Match images with OpenCV, one image per thread.

    Args:
      bank: a `TemplateBank` (or its `opencv_bank` copy, to keep conversions out of timings).
      images: (B, H, W) float32 in [0, 1].
      method: "exhaustive" or "pyramid" (the algorithm of `match_pyramid`).
      num_candidates, fine_window_deg: pyramid settings (as in `match_pyramid`).
      num_threads: worker threads (default: all CPU cores); OpenCV's own threading is set to 1.

    Returns:
      {"pose": (B, 3), "pose_template": (B, 3), "score": (B,), "index": (B,)} NumPy arrays.
    """
    cb = bank if isinstance(bank, OpenCVBank) else OpenCVBank(bank)
    images = np.asarray(images, np.float32)
    if images.ndim == 2:
        images = images[None]
    if method == "pyramid":
        if cb.coarse_templates is None:
            raise ValueError("opencv_match(method='pyramid') needs vision.pyramid_levels >= 1")
        n = len(cb.angles)
        w = int(math.ceil(math.radians(fine_window_deg) / cb.step_rad - 1e-9))
        k = min(num_candidates, n)
        if k * (2 * w + 3) >= n:
            method = "exhaustive"  # as the JAX matcher does
    if method == "exhaustive":

        def work(img):
            return _match_one_exhaustive(cb, img)
    elif method == "pyramid":

        def work(img):
            return _match_one_pyramid(cb, img, k, w)
    else:
        raise ValueError(f"method = {method!r}: choose 'exhaustive' or 'pyramid'")
    threads = num_threads or os.cpu_count() or 1
    with opencv_threads(1), ThreadPoolExecutor(max_workers=threads) as pool:
        results = list(pool.map(work, images))
    return {
        "pose": np.array([r[0] for r in results], np.float64),
        "pose_template": np.array([r[1] for r in results], np.float64),
        "score": np.array([r[2] for r in results], np.float64),
        "index": np.array([r[3] for r in results], np.int64),
    }
