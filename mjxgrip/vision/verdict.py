"""Verification of a match against its near-symmetric alternatives, and the found / not_found /
ambiguous verdict of `mjxgrip locate`.

Images are float32 (B, H, W) in [0, 1]; poses (B, 3) [x_m, y_m, theta_rad]; scores are masked
NCC in [-1, 1].

Verification (`verify_poses`): the matcher's angle theta and each alternative theta + a
(`vision.symmetry_deg`, 180 deg for the nearly symmetric lever) are hypotheses. Each one is
re-scored at full resolution over the whole search window with templates every
min(`verify_step_deg`, `theta_step_deg`) within +-theta_step_deg / 2 (plus one fine step) of it;
a 3-point parabola refines its angle. The hypothesis with the better score is reported, so a
180 deg flip of the coarse quantization cannot survive: at a 10 deg step the right orientation
can sit 5 deg from every template and lose to the flipped one, but not at the fine step.

Verdict (`decide_verdict`): ``not_found`` when the verified score is below `score_min`,
``ambiguous`` when it is above but its margin over the best alternative is below `margin_min`,
else ``found``. `calibrate_verdict` computes both thresholds from the task:

  * score_min: the best verified scores on part-free images of the task's camera and background
    model (`part_free_images`: its procedural texture at 0.5-1.5x its contrast or its background
    photo, a uniform grey table, strong pixel noise) are maxima of many correlated scores; a
    Gumbel fit per kind gives the score that a part-free image exceeds with probability
    `verdict_false_alarm`; score_min is the largest over kinds (and at least every observed one).
  * margin_min: `verdict_margin_fraction` times the 1 % quantile of the margins on images of the
    part rendered at random poses of the search region (the margins a real part shows).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjxgrip.config import TaskSpec
from mjxgrip.kernels.ncc import prepare_templates
from mjxgrip.vision.match import Detection, angle_peaks, select_pose, wrap_angle
from mjxgrip.vision.templates import TemplateBank, build_template_bank, template_angles

__all__ = [
    "VERDICTS",
    "FOUND",
    "NOT_FOUND",
    "AMBIGUOUS",
    "Verified",
    "VerdictThresholds",
    "verify_bank",
    "verify_poses",
    "PART_FREE_KINDS",
    "part_free_kind",
    "part_free_images",
    "locate_images",
    "thresholds_from_scores",
    "decide_verdict",
    "calibrate_verdict",
]

VERDICTS = ("found", "not_found", "ambiguous")
FOUND, NOT_FOUND, AMBIGUOUS = 0, 1, 2
_EULER_GAMMA = 0.5772156649015329
# Verification scores the high-passed image (image minus its blur at this sigma) against the
# high-passed templates.
HIGHPASS_SIGMA_PX = 2.0


class Verified(NamedTuple):
    """Verified poses of B images.

    Attributes:
      pose: (B, 3) pose of the better hypothesis (sub-angle refined on the fine grid).
      pose_template: (B, 3) the same at its best fine template angle.
      score: (B,) its full-resolution score.
      index: (B,) int32 its fine template index (into the verification bank).
      alt_score: (B,) best score of the other hypotheses (-inf where there is none).
      margin: (B,) score - alt_score (inf where there is no alternative).
      flipped: (B,) bool, an alternative of the matcher's angle won.
    """

    pose: jax.Array
    pose_template: jax.Array
    score: jax.Array
    index: jax.Array
    alt_score: jax.Array
    margin: jax.Array
    flipped: jax.Array


@dataclasses.dataclass(frozen=True)
class VerdictThresholds:
    """The calibrated decision of `decide_verdict` and what it was calibrated on (host floats).

    Attributes:
      score_min: verified score below which the part is not found.
      margin_min: margin to the best alternative below which the pose is ambiguous.
      empty_scores: {kind: (n,) best verified scores on part-free images of that kind}.
      part_scores: (n,) verified scores on rendered part images; part_margins: (n,) margins.
      false_alarm: the target probability that a part-free image is accepted.
    """

    score_min: float
    margin_min: float
    empty_scores: dict
    part_scores: np.ndarray
    part_margins: np.ndarray
    false_alarm: float

    def summary(self) -> dict:
        """JSON-ready numbers for reports."""
        part_q01 = float(np.quantile(self.part_scores, 0.01))
        finite = self.part_margins[np.isfinite(self.part_margins)]
        return {
            "score_min": self.score_min,
            "margin_min": self.margin_min,
            "false_alarm": self.false_alarm,
            "empty_max": {k: float(np.max(v)) for k, v in self.empty_scores.items()},
            "num_empty_images": int(sum(len(v) for v in self.empty_scores.values())),
            "part_score_q01": part_q01,
            "part_margin_q01": float(np.quantile(finite, 0.01)) if len(finite) else None,
            "num_part_images": int(len(self.part_scores)),
            "separable": part_q01 > self.score_min,
        }


def _fine_step_rad(task: TaskSpec) -> float:
    spec = task.vision
    return math.radians(min(spec.verify_step_deg, spec.theta_step_deg))


def verify_bank(task: TaskSpec) -> TemplateBank:
    """The verification bank: templates every min(verify_step_deg, theta_step_deg) over the
    task's angle range (host-level)."""
    spec = task.vision
    if spec.verify_step_deg <= 0:
        raise ValueError("vision.verify_step_deg = 0: verification is off, there is no bank")
    angles = template_angles(_fine_step_rad(task), math.radians(spec.theta_range_deg))
    bank = build_template_bank(task, angles=angles)
    hp = jax.jit(lambda t: jax.vmap(highpass)(t))(bank.templates)
    masks = None if spec.mask == "full" else bank.masks
    prep = jax.jit(prepare_templates, static_argnames="fft_shape")(
        hp, masks=masks, fft_shape=bank.layout.fft
    )
    return dataclasses.replace(bank, templates=hp, prep=prep)


def highpass(image: jax.Array) -> jax.Array:
    """image (H, W) minus its Gaussian blur of `HIGHPASS_SIGMA_PX`: the outline's step edges stay,
    smooth table texture (blotches that correlate with a blurred part) goes."""
    from mjxgrip.vision.render import blur

    r = int(math.ceil(3 * HIGHPASS_SIGMA_PX))
    return image - blur(image, HIGHPASS_SIGMA_PX, r)


def _hypotheses(fine: TemplateBank, theta: jax.Array, offsets: jax.Array, half: int):
    """Fine template indices (B, H, J), validity (B, H, J), local ascending angles (B, H, J) and
    hypothesis validity (B, H) around theta (B,) + offsets (H,)."""
    angles = fine.angles
    n = angles.shape[0]
    target = theta[:, None] + offsets[None, :]  # (B, H)
    diff = angles[None, None, :] - target[..., None]
    if fine.periodic:
        diff = wrap_angle(diff)
    i0 = jnp.argmin(jnp.abs(diff), axis=-1)  # (B, H)
    near = jnp.min(jnp.abs(diff), axis=-1) <= 0.5 * fine.step_rad + 1e-5
    offs = jnp.arange(-half, half + 1)
    idx = i0[..., None] + offs
    if fine.periodic:
        valid = jnp.ones(idx.shape, bool)
        idx = jnp.mod(idx, n)
    else:
        valid = (idx >= 0) & (idx < n)
        idx = jnp.clip(idx, 0, n - 1)
    local = angles[i0][..., None] + offs.astype(jnp.float32) * jnp.float32(fine.step_rad)
    return idx.astype(jnp.int32), valid, local, near


def verify_poses(
    fine: TemplateBank,
    images: jax.Array,
    theta: jax.Array,
    *,
    window_rad: float,
    alternatives_rad: tuple[float, ...],
) -> Verified:
    """Re-score the matcher's angle and its alternatives at full resolution on the fine grid.

    Args:
      fine: the verification bank (`verify_bank`).
      images: (B, H, W) float32 full images.
      theta: (B,) the matcher's angles, radians.
      window_rad: half-width of the angle window scored around each hypothesis (static).
      alternatives_rad: static offsets of the near-symmetric alternatives (e.g. (pi,)).

    Returns:
      The `Verified` poses.
    """
    half = int(math.ceil(window_rad / fine.step_rad - 1e-6)) + 1
    offsets = jnp.asarray((0.0,) + tuple(alternatives_rad), jnp.float32)
    idx, valid, local, near = _hypotheses(fine, theta, offsets, half)
    b, h, j = idx.shape
    with jax.named_scope("verify"):
        hp = jax.vmap(highpass)(images)
        peak, xy = angle_peaks(fine, hp, index=idx.reshape(b, h * j))
    peak = peak.reshape(b, h, j)
    xy = xy.reshape(b, h, j, 2)

    def one(s, p, a, v):
        pose, pose_t, sbest, k = select_pose(s, p, a, periodic=False, valid=v)
        return pose, pose_t, sbest, k

    sel = jax.vmap(jax.vmap(one))
    pose, pose_t, score, k = sel(peak, xy, local, valid)  # (B, H, ...)
    # the matcher's own hypothesis always counts; an alternative outside the range does not
    ok = near.at[:, 0].set(True)
    score_ok = jnp.where(ok, score, -jnp.inf)
    best = jnp.argmax(score_ok, axis=1)  # (B,)
    take = jax.vmap(lambda x, i: x[i])
    s_best = take(score_ok, best)
    others = jnp.where(jnp.arange(h)[None, :] == best[:, None], -jnp.inf, score_ok)
    alt = jnp.max(others, axis=1)
    fidx = take(jnp.take_along_axis(idx, k[..., None], -1)[..., 0], best)
    wrap = wrap_angle if fine.periodic else (lambda x: x)
    pose_b = take(pose, best)
    pose_tb = take(pose_t, best)
    pose_b = pose_b.at[:, 2].set(wrap(pose_b[:, 2]))
    pose_tb = pose_tb.at[:, 2].set(wrap(pose_tb[:, 2]))
    return Verified(
        pose=pose_b,
        pose_template=pose_tb,
        score=s_best,
        index=fidx.astype(jnp.int32),
        alt_score=alt,
        margin=s_best - alt,
        flipped=best != 0,
    )


def decide_verdict(
    score: jax.Array, margin: jax.Array, score_min: jax.Array, margin_min: jax.Array
) -> jax.Array:
    """Verdict codes (B,) int32 (FOUND, NOT_FOUND, AMBIGUOUS; names in `VERDICTS`) of verified
    scores (B,) and margins (B,) against calibrated thresholds (scalars)."""
    return jnp.where(
        score < score_min,
        jnp.int32(NOT_FOUND),
        jnp.where(margin < margin_min, jnp.int32(AMBIGUOUS), jnp.int32(FOUND)),
    ).astype(jnp.int32)


PART_FREE_KINDS = ("texture", "grey", "noise")
# Part-free textures span more than the configured one (a real table is not the model): spectral
# exponent beta (power ~ 1 / f^beta; 1 = fine grain, 3 = smooth blotches) and contrast factor.
_BETA_RANGE = (1.0, 3.0)
_CONTRAST_RANGE = (0.5, 1.5)


def part_free_kind(i: int) -> str:
    """The kind of part-free image i of `part_free_images`: texture, texture, grey, noise, ..."""
    return ("texture", "texture", "grey", "noise")[i % 4]


def part_free_images(key: jax.Array, task: TaskSpec, num_images: int) -> jax.Array:
    """Images (num_images, H, W) float32 of the task's table without the part.

    Image i (from ``fold_in(key, i)``) is of kind `part_free_kind(i)`: "texture" is a fractal
    texture like the task's but with a random spectral exponent in `_BETA_RANGE` and a contrast
    of `_CONTRAST_RANGE` x `background_contrast` (the background photo for background =
    "image"); "grey" a uniform table; "noise" a uniform table with pixel noise of std up to
    max(8 noise_std, 0.05). All are blurred like the scenes, with their gain, offset and noise.
    """
    from mjxgrip.vision.render import background_image, blur

    spec = task.vision
    h, w = spec.image_height_px, spec.image_width_px
    photo = jnp.asarray(background_image(spec)) if spec.background == "image" else None
    radius = int(math.ceil(3 * spec.blur_sigma_px))
    mean = jnp.float32(spec.background_mean)
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = jnp.asarray(np.sqrt(fx * fx + fy * fy), jnp.float32)
    f_lo = 1.0 / spec.texture_max_wavelength_px
    f_hi = 1.0 / spec.texture_min_wavelength_px

    def one(i):
        keys = jax.random.split(jax.random.fold_in(key, i), 7)
        k_tex, k_contrast, k_sigma, k_grain, k_gain, k_off, k_noise = keys
        if photo is None:
            k_white, k_beta = jax.random.split(k_tex)
            beta = jax.random.uniform(k_beta, (), jnp.float32, *_BETA_RANGE)
            amp = jnp.maximum(f, f_lo) ** (-0.5 * beta) * jnp.exp(-0.5 * (f / f_hi) ** 2)
            amp = amp.at[0, 0].set(0.0)
            white = jax.random.normal(k_white, (h, w), jnp.float32)
            tex = jnp.fft.irfft2(jnp.fft.rfft2(white) * amp, s=(h, w))
            tex = (tex - jnp.mean(tex)) / jnp.maximum(jnp.std(tex), 1e-12)
            c = jax.random.uniform(k_contrast, (), jnp.float32, *_CONTRAST_RANGE)
            tex = mean + c * spec.background_contrast * tex
        else:
            tex = photo
        flat = jnp.full((h, w), mean, jnp.float32)
        top = max(8.0 * spec.noise_std, 0.05)
        sigma = top * jax.random.uniform(k_sigma, (), jnp.float32, 0.25, 1.0)
        noisy = flat + sigma * jax.random.normal(k_grain, (h, w), jnp.float32)
        kind = jnp.mod(i, 4)
        img = jnp.where(kind < 2, tex, jnp.where(kind == 2, flat, noisy))
        img = blur(img, spec.blur_sigma_px, radius)
        gain = 1.0 + spec.gain_std * jax.random.normal(k_gain, (), jnp.float32)
        offset = spec.offset_std * jax.random.normal(k_off, (), jnp.float32)
        img = img * gain + offset + spec.noise_std * jax.random.normal(k_noise, (h, w))
        return jnp.clip(img, 0.0, 1.0)

    return jax.vmap(one)(jnp.arange(num_images))


def _gumbel_quantile(x: np.ndarray, p: float) -> float:
    """The p-quantile of a Gumbel (maximum) distribution fitted to x by its moments."""
    beta = max(float(np.std(x, ddof=1)), 1e-6) * math.sqrt(6.0) / math.pi
    mu = float(np.mean(x)) - _EULER_GAMMA * beta
    return mu - beta * math.log(-math.log(p))


def thresholds_from_scores(
    empty_scores: dict, part_scores, part_margins, *, false_alarm: float, margin_fraction: float
) -> VerdictThresholds:
    """`VerdictThresholds` from calibration scores (host-side; see the module docstring)."""
    empty = {k: np.asarray(v, np.float64) for k, v in empty_scores.items()}
    part_scores = np.asarray(part_scores, np.float64)
    margins = np.asarray(part_margins, np.float64)
    margins = margins[np.isfinite(margins)]
    score_min = max(
        max(_gumbel_quantile(v, 1.0 - false_alarm) for v in empty.values() if len(v) > 1),
        max(float(np.max(v)) for v in empty.values()),
    )
    margin_min = margin_fraction * float(np.quantile(margins, 0.01)) if len(margins) else 0.0
    return VerdictThresholds(
        score_min=float(score_min),
        margin_min=float(max(margin_min, 0.0)),
        empty_scores=empty,
        part_scores=part_scores,
        part_margins=np.asarray(part_margins, np.float64),
        false_alarm=float(false_alarm),
    )


def calibrate_verdict(key: jax.Array, task: TaskSpec, locate_fn) -> VerdictThresholds:
    """Calibrate the verdict thresholds of a task (host-level).

    Args:
      key: PRNG key (split into part-free images and rendered part scenes).
      task: the task (`vision.verdict_num_images` images of each set, `verdict_false_alarm`,
        `verdict_margin_fraction`).
      locate_fn: images (B, H, W) -> a `Detection` with verified `score` and `margin` (the
        compiled locate pipeline, so calibration scores exactly what `locate` reports).
    """
    from mjxgrip.vision.render import render_scenes

    spec = task.vision
    n = spec.verdict_num_images
    k_empty, k_part = jax.random.split(key)
    empty = jax.jit(part_free_images, static_argnums=(1, 2))(k_empty, task, n)
    det: Detection = locate_fn(empty)
    s = np.asarray(det.score, np.float64)
    kinds = np.array([part_free_kind(i) for i in range(n)])
    empty_scores = {kd: s[kinds == kd] for kd in PART_FREE_KINDS}
    images, _ = jax.jit(render_scenes, static_argnums=(1, 2))(k_part, task, n)
    dp: Detection = locate_fn(images)
    return thresholds_from_scores(
        empty_scores,
        np.asarray(dp.score),
        np.asarray(dp.margin),
        false_alarm=spec.verdict_false_alarm,
        margin_fraction=spec.verdict_margin_fraction,
    )


def locate_images(
    task: TaskSpec,
    bank: TemplateBank,
    fine: TemplateBank | None,
    images: jax.Array,
    score_min: jax.Array,
    margin_min: jax.Array,
) -> Detection:
    """The `locate` pipeline on a batch: the task's matcher, verification against the
    near-symmetric alternatives on the fine bank, optional refinement, and the verdict.

    Args:
      task: the task (static).
      bank: the matcher's template bank.
      fine: the verification bank, or None when `vision.verify_step_deg` = 0.
      images: (B, H, W) float32 in [0, 1].
      score_min, margin_min: the verdict thresholds (scalars; see `calibrate_verdict`).

    Returns:
      A `Detection` with `alt_score`, `margin`, `flipped` and `verdict` (B,) set; with
      verification, `pose_template` and `index` refer to the fine bank.
    """
    from mjxgrip.vision.match import check_images, chunked, match_templates, refine_poses

    spec = task.vision
    images = check_images(images, bank.camera.height, bank.camera.width)
    plain = dataclasses.replace(task, vision=dataclasses.replace(spec, refine_steps=0))

    def run(x):
        det = match_templates(plain, bank, x)
        if fine is None:
            b = x.shape[0]
            det = det._replace(
                alt_score=jnp.full((b,), -jnp.inf, jnp.float32),
                margin=jnp.full((b,), jnp.inf, jnp.float32),
                flipped=jnp.zeros((b,), bool),
            )
        else:
            ver = verify_poses(
                fine,
                x,
                det.pose[:, 2],
                window_rad=0.5 * bank.step_rad,
                alternatives_rad=tuple(math.radians(a) for a in spec.symmetry_deg),
            )
            det = Detection(
                pose=ver.pose,
                pose_template=ver.pose_template,
                score=ver.score,
                index=ver.index,
                alt_score=ver.alt_score,
                margin=ver.margin,
                flipped=ver.flipped,
            )
        if spec.refine_steps > 0:
            det = det._replace(pose=refine_poses(task, bank, x, det.pose))
        return det._replace(verdict=decide_verdict(det.score, det.margin, score_min, margin_min))

    return chunked(run, images, spec.batch_size)
