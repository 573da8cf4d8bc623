"""The matcher: batched NCC of all templates over the local search window, peak -> (x, y, theta).

Images are float32 (B, H, W) (or (H, W)) in [0, 1]; poses (B, 3) [x_m, y_m, theta_rad].

Two search paths give the same answer when the coarse level keeps the right angle:
  * exhaustive: every template at full resolution over the search window (FFT correlation);
  * pyramid: every template at pyramid level L over the window, then the `num_candidates`
    best angle peaks (local maxima of the per-angle best score) and +-`fine_window_deg` around
    each at full resolution. A candidate's neighbours are always scored too, so the sub-angle
    parabola sees the same numbers as the exhaustive search.

Per template angle the best score and its sub-pixel position (3-point parabolas in u and v) are
kept; the best angle is refined by a 3-point parabola through its neighbours' best scores;
the position is the sub-pixel position at the best template angle, back-projected to the plane
z = z_ref. Optionally `refine_poses` polishes (x, y, theta) with optax on a differentiable render.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjxgrip.config import TaskSpec
from mjxgrip.kernels.ncc import ncc_fft
from mjxgrip.kernels.pyramid import pyr_down_levels
from mjxgrip.vision.camera import pixel_to_table, project
from mjxgrip.vision.templates import MatchLayout, TemplateBank

__all__ = [
    "Detection",
    "wrap_angle",
    "check_images",
    "crop_search",
    "score_peaks",
    "angle_peaks",
    "select_pose",
    "match_exhaustive",
    "match_pyramid",
    "match_templates",
    "fine_window",
    "refine_poses",
]


class Detection(NamedTuple):
    """Matcher output for a batch of B images.

    Attributes:
      pose: (B, 3) [x_m, y_m, theta_rad] after sub-angle refinement.
      pose_template: (B, 3) the same with theta = the best template's angle (before refinement).
      score: (B,) best NCC score.
      index: (B,) int32 best template index.
      alt_score, margin, flipped, verdict: None from the matcher; `locate_poses` sets them
        (see `mjxgrip.vision.verdict.locate_images`): the best score of the near-symmetric
        alternatives (B,), score - alt_score (B,), whether an alternative won (B,) bool, and the
        verdict code (B,) int32 (0 found, 1 not_found, 2 ambiguous).
    """

    pose: jax.Array
    pose_template: jax.Array
    score: jax.Array
    index: jax.Array
    alt_score: jax.Array | None = None
    margin: jax.Array | None = None
    flipped: jax.Array | None = None
    verdict: jax.Array | None = None


def wrap_angle(a: jax.Array) -> jax.Array:
    """Angles wrapped to [-pi, pi)."""
    return jnp.mod(a + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def check_images(images, height: int, width: int) -> jax.Array:
    """Validate a batch of images and return it as (B, H, W) float32 (static checks only; works
    under jit). Raises TypeError (dtype) or ValueError (shape, empty)."""
    if not hasattr(images, "dtype") or not hasattr(images, "shape"):
        raise TypeError(f"images must be an array, got {type(images).__name__}")
    if images.dtype != np.float32:
        raise TypeError(
            f"images must be float32 in [0, 1], got dtype {images.dtype} "
            "(convert uint8 with img.astype(np.float32) / 255)"
        )
    if images.ndim == 2:
        images = images[None]
    if images.ndim != 3:
        raise ValueError(f"images must be (H, W) or (B, H, W), got shape {tuple(images.shape)}")
    if images.size == 0:
        raise ValueError(f"images are empty: shape {tuple(images.shape)}")
    if tuple(images.shape[1:]) != (height, width):
        raise ValueError(
            f"images are {images.shape[2]}x{images.shape[1]} (WxH) but the camera "
            f"(vision.image_width_px x image_height_px) is {width}x{height}"
        )
    return jnp.asarray(images)


def crop_search(layout: MatchLayout, images: jax.Array) -> jax.Array:
    """The search crop (B, ch, cw) of images (B, H, W)."""
    u0, v0 = layout.crop_origin
    ch, cw = layout.crop
    return images[:, v0 : v0 + ch, u0 : u0 + cw]


def _parabola(sm, s0, sp):
    """Vertex offset in [-0.5, 0.5] of a parabola through (-1, sm), (0, s0), (1, sp)."""
    den = sm - 2.0 * s0 + sp
    off = jnp.where(den < 0, 0.5 * (sm - sp) / jnp.where(den < 0, den, -1.0), 0.0)
    return jnp.clip(off, -0.5, 0.5)


def score_peaks(scores: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Best score and sub-pixel top-left position of each score map.

    The sub-pixel offset is the vertex of the least-squares quadric through the 3 x 3
    neighbourhood of the integer argmax (the cross term matters: the peak of an elongated part is
    a ridge along its axis, and separate 1-D parabolas in u and v are biased for a rotated ridge).
    Falls back to 1-D parabolas where the quadric has no maximum; no offset on the map border.

    Args:
      scores: (..., oh, ow) score maps.

    Returns:
      peak (...,) scores and positions (..., 2) [u, v] in map pixels.
    """
    oh, ow = scores.shape[-2:]
    flat = scores.reshape(scores.shape[:-2] + (oh * ow,))
    idx = jnp.argmax(flat, axis=-1)
    iv, iu = idx // ow, idx % ow
    s0 = jnp.take_along_axis(flat, idx[..., None], -1)[..., 0]

    def at(dv, du):
        v = jnp.clip(iv + dv, 0, oh - 1)
        u = jnp.clip(iu + du, 0, ow - 1)
        return jnp.take_along_axis(flat, (v * ow + u)[..., None], -1)[..., 0]

    n = {(dv, du): at(dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1)}
    col = {du: n[(-1, du)] + n[(0, du)] + n[(1, du)] for du in (-1, 0, 1)}
    row = {dv: n[(dv, -1)] + n[(dv, 0)] + n[(dv, 1)] for dv in (-1, 0, 1)}
    b = (col[1] - col[-1]) / 6.0
    c = (row[1] - row[-1]) / 6.0
    d = (col[1] + col[-1] - 2.0 * col[0]) / 6.0
    f = (row[1] + row[-1] - 2.0 * row[0]) / 6.0
    e = (n[(1, 1)] - n[(-1, 1)] - n[(1, -1)] + n[(-1, -1)]) / 4.0
    det = 4.0 * d * f - e * e
    ok = (d < 0) & (f < 0) & (det > 0)
    safe = jnp.where(ok, det, 1.0)
    qu = jnp.clip((e * c - 2.0 * f * b) / safe, -1.0, 1.0)
    qv = jnp.clip((e * b - 2.0 * d * c) / safe, -1.0, 1.0)
    pu = _parabola(n[(0, -1)], s0, n[(0, 1)])
    pv = _parabola(n[(-1, 0)], s0, n[(1, 0)])
    interior = (iu > 0) & (iu < ow - 1) & (iv > 0) & (iv < oh - 1)
    du = jnp.where(interior, jnp.where(ok, qu, pu), 0.0)
    dv = jnp.where(interior, jnp.where(ok, qv, pv), 0.0)
    pos = jnp.stack([iu.astype(jnp.float32) + du, iv.astype(jnp.float32) + dv], axis=-1)
    return s0, pos


def _positions_to_table(bank: TemplateBank, pos: jax.Array) -> jax.Array:
    """Table (x, y) in metres (..., 2) of full-resolution crop top-left positions (..., 2)."""
    lay = bank.layout
    uv = pos + jnp.asarray(lay.crop_origin, jnp.float32) + jnp.asarray(lay.ref_offset, jnp.float32)
    return pixel_to_table(bank.camera, uv, height_m=lay.ref_height_m)


def angle_peaks(
    bank: TemplateBank, images: jax.Array, index: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Full-resolution per-template peaks: best score (B, K) and its table position (B, K, 2) m.

    Args:
      bank: the template bank.
      images: (B, H, W) float32 full images.
      index: None (all N templates, K = N) or (B, K) template indices per image.
    """
    crop = crop_search(bank.layout, images)
    with jax.named_scope("match_fine"):
        scores = ncc_fft(bank.prep, crop, index=index)
    peak, pos = score_peaks(scores)
    return peak, _positions_to_table(bank, pos)


def vertex3(sm, s0, sp, hm, hp):
    """Vertex (relative to the middle abscissa) of the parabola through (-hm, sm), (0, s0),
    (hp, sp), clipped to [-hm / 2, hp / 2]; 0 when not a maximum."""
    a = (hp * (sm - s0) + hm * (sp - s0)) / (hm * hp * (hm + hp))
    b = ((sp - s0) - a * hp * hp) / hp
    ok = a < 0
    x = jnp.where(ok, -b / (2.0 * jnp.where(ok, a, -1.0)), 0.0)
    return jnp.clip(x, -0.5 * hm, 0.5 * hp)


def select_pose(
    scores: jax.Array,
    xy: jax.Array,
    angles: jax.Array,
    *,
    periodic: bool,
    valid: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Pose from per-angle peaks of one image.

    Args:
      scores: (N,) best score per template angle (angles sorted ascending).
      xy: (N, 2) table position of each angle's peak, metres.
      angles: (N,) template angles, radians.
      periodic: whether the angles wrap around 2 pi.
      valid: optional (N,) bool, angles that may be chosen (others are ignored).

    Returns:
      pose (3,) refined, pose_template (3,), best score (), best index () int32.
    """
    n = scores.shape[0]
    masked = scores if valid is None else jnp.where(valid, scores, -jnp.inf)
    k = jnp.argmax(masked).astype(jnp.int32)
    s0 = scores[k]
    if periodic:
        km, kp = jnp.mod(k - 1, n), jnp.mod(k + 1, n)
        has_m = has_p = jnp.asarray(n >= 3)
    else:
        km, kp = jnp.maximum(k - 1, 0), jnp.minimum(k + 1, n - 1)
        has_m, has_p = k > 0, k < n - 1
    if valid is not None:
        has_m = has_m & valid[km]
        has_p = has_p & valid[kp]
    th0 = angles[k]
    hm = wrap_angle(th0 - angles[km]) if periodic else th0 - angles[km]
    hp = wrap_angle(angles[kp] - th0) if periodic else angles[kp] - th0
    ok = has_m & has_p & (hm > 0) & (hp > 0)
    dth = jnp.where(
        ok,
        vertex3(scores[km], s0, scores[kp], jnp.where(ok, hm, 1.0), jnp.where(ok, hp, 1.0)),
        0.0,
    )
    theta = th0 + dth
    if periodic:
        theta, th0 = wrap_angle(theta), wrap_angle(th0)
    pose = jnp.concatenate([xy[k], theta[None]])
    pose_t = jnp.concatenate([xy[k], th0[None]])
    return pose, pose_t, s0, k


def chunked(fn, images: jax.Array, batch_size: int):
    """Apply fn (batch -> pytree with leading batch axis) in chunks of batch_size images."""
    b = images.shape[0]
    if b <= batch_size:
        return fn(images)
    nb = -(-b // batch_size)
    pad = nb * batch_size - b
    x = jnp.concatenate([images, jnp.repeat(images[-1:], pad, axis=0)]) if pad else images
    out = jax.lax.map(fn, x.reshape((nb, batch_size) + images.shape[1:]))
    return jax.tree.map(lambda a: a.reshape((nb * batch_size,) + a.shape[2:])[:b], out)


def match_exhaustive(bank: TemplateBank, images: jax.Array, *, batch_size: int = 16) -> Detection:
    """Exhaustive full-resolution search of all templates over the search window.

    Args:
      bank: the template bank.
      images: (B, H, W) or (H, W) float32 images in [0, 1].
      batch_size: images per chunk (bounds memory).
    """
    images = check_images(images, bank.camera.height, bank.camera.width)

    def run(x):
        peak, xy = angle_peaks(bank, x)
        sel = jax.vmap(lambda s, p: select_pose(s, p, bank.angles, periodic=bank.periodic))
        return Detection(*sel(peak, xy))

    return chunked(run, images, batch_size)


def fine_window(bank: TemplateBank, fine_window_deg: float) -> int:
    """Half-width w (templates) of the fine-level angle window around a coarse candidate."""
    return int(math.ceil(math.radians(fine_window_deg) / bank.step_rad - 1e-9))


def _candidate_indices(profile: jax.Array, num_candidates: int, w: int, periodic: bool):
    """(K, 2w + 3) template indices around the K best local maxima of a per-angle profile (N,)."""
    n = profile.shape[0]
    if periodic:
        left, right = jnp.roll(profile, 1), jnp.roll(profile, -1)
    else:
        left = jnp.concatenate([jnp.full((1,), -jnp.inf), profile[:-1]])
        right = jnp.concatenate([profile[1:], jnp.full((1,), -jnp.inf)])
    is_max = (profile >= left) & (profile > right)
    _, top = jax.lax.top_k(jnp.where(is_max, profile, -jnp.inf), num_candidates)
    offs = jnp.arange(-w - 1, w + 2)
    idx = top[:, None] + offs[None, :]
    return jnp.mod(idx, n) if periodic else jnp.clip(idx, 0, n - 1)


def match_pyramid(
    bank: TemplateBank,
    images: jax.Array,
    *,
    num_candidates: int = 3,
    fine_window_deg: float = 3.0,
    batch_size: int = 16,
) -> Detection:
    """Coarse-to-fine search: all templates at pyramid level L, the fine level near candidates.

    Args:
      bank: a template bank built with `pyramid_levels` > 0.
      images: (B, H, W) or (H, W) float32 images in [0, 1].
      num_candidates: angle peaks kept at the coarse level.
      fine_window_deg: the fine level scores +-this (at least the neighbours) around each.
      batch_size: images per chunk.
    """
    if bank.coarse_prep is None:
        raise ValueError("match_pyramid needs a bank built with vision.pyramid_levels >= 1")
    images = check_images(images, bank.camera.height, bank.camera.width)
    n = bank.num_templates
    w = fine_window(bank, fine_window_deg)
    k = min(num_candidates, n)
    if k * (2 * w + 3) >= n:  # the fine level would score every template anyway
        return match_exhaustive(bank, images, batch_size=batch_size)
    lay = bank.layout

    def run(x):
        crop = crop_search(lay, x)
        with jax.named_scope("match_coarse"):
            coarse = pyr_down_levels(crop, lay.levels)
            cscores = ncc_fft(bank.coarse_prep, coarse)  # (B, N, coh, cow)
            profile = jnp.max(cscores, axis=(2, 3))  # (B, N)
        idx = jax.vmap(lambda p: _candidate_indices(p, k, w, bank.periodic))(profile)  # (B,K,J)
        b, _, j = idx.shape
        crop_peak, xy = angle_peaks(bank, x, index=idx.reshape(b, k * j))
        crop_peak = crop_peak.reshape(b, k, j)
        xy = xy.reshape(b, k, j, 2)

        def pick(s, p, ii):
            inner = s[:, 1:-1]
            flat = jnp.argmax(inner.reshape(-1))
            c, jj = flat // (j - 2), flat % (j - 2) + 1
            tri = jnp.stack([ii[c, jj - 1], ii[c, jj], ii[c, jj + 1]])
            ang = bank.angles[tri]
            valid = jnp.stack([tri[0] != tri[1], jnp.asarray(True), tri[2] != tri[1]])
            sc = jnp.stack([s[c, jj - 1], s[c, jj], s[c, jj + 1]])
            # order the three by template index so that select_pose sees ascending angles
            pose, pose_t, sbest, _ = _select3(sc, p[c, jj], ang, valid, bank.periodic)
            return pose, pose_t, sbest, ii[c, jj].astype(jnp.int32)

        return Detection(*jax.vmap(pick)(crop_peak, xy, idx))

    return chunked(run, images, batch_size)


def _select3(sc, xy0, ang, valid, periodic):
    """Sub-angle refinement from the scores of (left neighbour, best, right neighbour)."""
    th0 = ang[1]
    hm = wrap_angle(th0 - ang[0]) if periodic else th0 - ang[0]
    hp = wrap_angle(ang[2] - th0) if periodic else ang[2] - th0
    ok = valid[0] & valid[2] & (hm > 0) & (hp > 0)
    dth = jnp.where(
        ok, vertex3(sc[0], sc[1], sc[2], jnp.where(ok, hm, 1.0), jnp.where(ok, hp, 1.0)), 0.0
    )
    theta = th0 + dth
    if periodic:
        theta, th0 = wrap_angle(theta), wrap_angle(th0)
    return (
        jnp.concatenate([xy0, theta[None]]),
        jnp.concatenate([xy0, th0[None]]),
        sc[1],
        None,
    )


def match_templates(task: TaskSpec, bank: TemplateBank, images: jax.Array) -> Detection:
    """The task's matcher: the pyramid when `vision.pyramid_levels` > 0, else exhaustive; then
    `refine_poses` when `vision.refine_steps` > 0."""
    spec = task.vision
    if spec.pyramid_levels > 0:
        det = match_pyramid(
            bank,
            images,
            num_candidates=spec.num_candidates,
            fine_window_deg=spec.fine_window_deg,
            batch_size=spec.batch_size,
        )
    else:
        det = match_exhaustive(bank, images, batch_size=spec.batch_size)
    if spec.refine_steps > 0:
        images = check_images(images, bank.camera.height, bank.camera.width)
        pose = refine_poses(task, bank, images, det.pose)
        det = det._replace(pose=pose)
    return det


# ---------------------------------------------------------------------------------------------
# Continuous refinement with optax


def refine_poses(
    task: TaskSpec,
    bank: TemplateBank,
    images: jax.Array,
    poses: jax.Array,
    *,
    num_steps: int | None = None,
    learning_rate_px: float | None = None,
) -> jax.Array:
    """Polish poses by maximizing the masked NCC between each image and the part rendered at a
    continuous pose (differentiable anti-aliased silhouette), with Adam (optax).

    Parameters are scaled to pixels of motion (x, y by the pixel size, theta by the part's radius
    in pixels) so one learning rate fits all three.

    Args:
      task: the task (part, camera, `vision.refine_steps`, `vision.refine_lr_px` defaults).
      bank: the template bank (layout and camera).
      images: (B, H, W) float32.
      poses: (B, 3) initial poses [x_m, y_m, theta_rad].
      num_steps, learning_rate_px: override the task's settings.

    Returns:
      (B, 3) refined poses.
    """
    import optax  # heavy: lazy

    from mjxgrip.vision.render import blur, part_coverage, part_geometry

    spec = task.vision
    steps = spec.refine_steps if num_steps is None else num_steps
    lr = spec.refine_lr_px if learning_rate_px is None else learning_rate_px
    geom = part_geometry(task.part)
    cam = bank.camera
    lay = bank.layout
    ts = lay.template_size
    from mjxgrip.vision.camera import mm_per_px

    px_m = mm_per_px(spec) * 1e-3
    radius_px = max(geom.radius_m / px_m, 1.0)
    scale = jnp.asarray([px_m, px_m, 1.0 / radius_px], jnp.float32)
    rb = int(math.ceil(3 * spec.blur_sigma_px))
    c = np.arange(ts) - np.asarray(lay.ref_offset)[:, None]
    disc = jnp.asarray(
        c[0][None, :] ** 2 + c[1][:, None] ** 2 <= lay.disc_radius_px**2, jnp.float32
    )
    opt = optax.adam(lr)

    def one(img, pose0):
        ref = project(cam, jnp.stack([pose0[0], pose0[1], jnp.asarray(lay.ref_height_m)]))
        origin = jnp.round(ref - jnp.asarray(lay.ref_offset)).astype(jnp.int32)
        origin = jnp.clip(origin, 0, jnp.asarray([cam.width - ts, cam.height - ts]))
        patch = jax.lax.dynamic_slice(img, (origin[1], origin[0]), (ts, ts))
        pm = patch - jnp.sum(disc * patch) / jnp.sum(disc)
        pm = disc * pm
        pnorm = jnp.sqrt(jnp.sum(pm * pm)) + 1e-12

        def loss(q):
            pose = pose0 + q * scale
            cov = part_coverage(geom, cam, pose, origin, (ts, ts))
            t = blur(cov, spec.blur_sigma_px, rb) * (spec.part_intensity - spec.background_mean)
            tm = disc * (t - jnp.sum(disc * t) / jnp.sum(disc))
            return -jnp.sum(tm * pm) / (jnp.sqrt(jnp.sum(tm * tm)) + 1e-12) / pnorm

        def step(carry, _):
            q, st = carry
            g = jax.grad(loss)(q)
            upd, st = opt.update(g, st, q)
            return (optax.apply_updates(q, upd), st), None

        q0 = jnp.zeros(3, jnp.float32)
        (q, _), _ = jax.lax.scan(step, (q0, opt.init(q0)), None, length=steps)
        pose = pose0 + q * scale
        if bank.periodic:
            pose = pose.at[2].set(wrap_angle(pose[2]))
        return pose

    with jax.named_scope("refine"):
        return jax.vmap(one)(images, poses)


# ---------------------------------------------------------------------------------------------
# Host-level entry point for user images


def validate_host_images(images, height: int, width: int) -> np.ndarray:
    """Full validation of user images (host-side): dtype, shape, empty, finite, range."""
    if isinstance(images, jax.Array):
        if images.dtype != jnp.float32:
            check_images(images, height, width)  # raises the dtype error
        images = np.asarray(images)
    if not isinstance(images, np.ndarray):
        raise TypeError(f"images must be a numpy or JAX array, got {type(images).__name__}")
    check_images(images, height, width)
    if not np.all(np.isfinite(images)):
        bad = int(np.sum(~np.isfinite(images)))
        raise ValueError(f"images contain {bad} NaN or infinite pixels")
    lo, hi = float(images.min()), float(images.max())
    if lo < -1e-6 or hi > 1.0 + 1e-6:
        raise ValueError(f"images must lie in [0, 1], got values in [{lo:.3g}, {hi:.3g}]")
    return images if images.ndim == 3 else images[None]


_LOCATORS: dict = {}
_VERIFY_BANKS: dict = {}
THRESHOLDS: dict = {}


def _locator(task: TaskSpec):
    fn = _LOCATORS.get(task)
    if fn is None:
        from mjxgrip.vision.verdict import locate_images

        fn = _LOCATORS[task] = jax.jit(
            lambda b, fb, x, smin, mmin: locate_images(task, b, fb, x, smin, mmin)
        )
    return fn


def locate_poses(
    task: TaskSpec,
    images,
    *,
    bank: TemplateBank | None = None,
    fine_bank: TemplateBank | None = None,
    thresholds=None,
) -> Detection:
    """Locate the part in user images with the task's matcher, verify each pose against its
    near-symmetric alternatives and give the verdict (host-level: validates the images, builds
    the banks and calibrates the verdict once per task, compiles once per task).

    Args:
      task: the task (camera, part, matcher, `verify_step_deg`, `symmetry_deg`, `verdict_*`).
      images: (H, W) or (B, H, W) float32 in [0, 1] (numpy or JAX).
      bank: an existing template bank (default: built from the task).
      fine_bank: an existing verification bank (default: `verify_bank(task)`).
      thresholds: a `VerdictThresholds` (default: `calibrate_verdict` on the task, cached).

    Returns:
      A `Detection` with a leading batch axis and its verdict fields set.

    Raises:
      TypeError / ValueError: wrong dtype or shape, empty, NaN / inf, or out-of-range pixels.
    """
    from mjxgrip.vision.templates import build_template_bank
    from mjxgrip.vision.verdict import calibrate_verdict, verify_bank

    spec = task.vision
    images = validate_host_images(images, spec.image_height_px, spec.image_width_px)
    if bank is None:
        bank = build_template_bank(task)
    if fine_bank is None and spec.verify_step_deg > 0:
        fine_bank = _VERIFY_BANKS.get(task)
        if fine_bank is None:
            fine_bank = _VERIFY_BANKS[task] = verify_bank(task)
    fn = _locator(task)
    cal_key = (task, bank.num_templates, bank.step_rad)
    if thresholds is None:
        thresholds = THRESHOLDS.get(cal_key)
    if thresholds is None:
        inf = jnp.float32(jnp.inf)
        thresholds = THRESHOLDS[cal_key] = calibrate_verdict(
            jax.random.key(spec.seed), task, lambda x: fn(bank, fine_bank, x, inf, inf)
        )
    smin = jnp.float32(thresholds.score_min)
    mmin = jnp.float32(thresholds.margin_min)
    return fn(bank, fine_bank, jnp.asarray(images), smin, mmin)
