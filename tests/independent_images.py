"""Camera images from a renderer that is not mjxgrip's: OpenCV polygon fill of the part's projected
outline on a procedural value-noise texture, with blur, gain, noise and a JPEG round trip.

The outline comes from the part geometry (its convex pieces) and the camera model of
`mjxgrip.vision.camera` only; nothing of `mjxgrip.vision.render` draws a pixel here. Images are
float32 (H, W) in [0, 1] (what `mjxgrip locate` reads back from the JPEG file).

Run as a script for the verdict measurement on a larger set (see `main`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from mjxgrip.config import TaskSpec
from mjxgrip.vision.camera import matrices_from_spec
from mjxgrip.vision.render import part_hulls

_SUPER = 4  # supersampling factor of the polygon fill (anti-aliasing)
_SHIFT = 4  # fractional bits of cv2.fillPoly's vertex coordinates


def outline_polygons(task: TaskSpec, pose) -> list[np.ndarray]:
    """Pixel polygons (M, 2) [u, v] of the part's pieces at pose [x_m, y_m, theta_rad]: the
    convex hull of each convex piece's projected vertices (a convex solid projects to the hull of
    its projected vertices)."""
    k, r, t = matrices_from_spec(task.vision)
    x, y, th = (float(v) for v in pose)
    c, s = math.cos(th), math.sin(th)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    polys = []
    for hull in part_hulls(task.part):
        v = np.asarray(hull.vertices, np.float64) @ rot.T + [x, y, 0.0]
        pc = v @ r.T + t
        uv = (pc @ k.T)[:, :2] / pc[:, 2:3]
        polys.append(cv2.convexHull(uv.astype(np.float32))[:, 0, :].astype(np.float64))
    return polys


def value_noise(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Zero-mean, unit-std texture (H, W): octaves of bicubically upsampled uniform noise."""
    acc = np.zeros((h, w), np.float64)
    cell = max(h, w) / 2.0
    amp = 1.0
    while cell >= 2.0:
        gh, gw = int(math.ceil(h / cell)) + 2, int(math.ceil(w / cell)) + 2
        grid = rng.uniform(-1.0, 1.0, (gh, gw)).astype(np.float32)
        up = cv2.resize(grid, (int(gw * cell), int(gh * cell)), interpolation=cv2.INTER_CUBIC)
        oy, ox = rng.integers(0, int(cell) + 1, 2)
        acc += amp * up[oy : oy + h, ox : ox + w]
        cell /= 2.0
        amp *= rng.uniform(0.5, 0.75)
    acc -= acc.mean()
    return acc / max(acc.std(), 1e-9)


def _finish(rng: np.random.Generator, img: np.ndarray, noise_std: float) -> np.ndarray:
    """Blur, gain/offset, noise, 8-bit JPEG round trip -> float32 in [0, 1]."""
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), rng.uniform(0.5, 0.9))
    img = img * rng.uniform(0.9, 1.1) + rng.uniform(-0.03, 0.03)
    img = img + rng.normal(0.0, noise_std, img.shape)
    u8 = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", u8, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(80, 96))])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0


def background(rng: np.random.Generator, task: TaskSpec, kind: str) -> np.ndarray:
    """A part-free table (H, W) float64: "texture" (value noise, random mean and contrast),
    "grey" (uniform), or "noise" (uniform grey plus strong per-pixel noise)."""
    spec = task.vision
    h, w = spec.image_height_px, spec.image_width_px
    mean = rng.uniform(0.3, 0.5)
    if kind == "texture":
        return mean + rng.uniform(0.04, 0.15) * value_noise(rng, h, w)
    if kind == "grey":
        return np.full((h, w), mean)
    if kind == "noise":
        return mean + rng.uniform(0.05, 0.15) * rng.standard_normal((h, w))
    raise ValueError(f"kind {kind!r} must be 'texture', 'grey' or 'noise'")


def draw_part(rng: np.random.Generator, task: TaskSpec, bg: np.ndarray, pose) -> np.ndarray:
    """bg with the part filled at pose (bright, with a soft offset shadow), anti-aliased."""
    h, w = bg.shape
    polys = outline_polygons(task, pose)
    cover = np.zeros((h * _SUPER, w * _SUPER), np.uint8)
    shadow = np.zeros_like(cover)
    d = rng.uniform(1.0, 4.0, 2) * _SUPER
    for p in polys:
        q = np.round((p * _SUPER + (_SUPER - 1) / 2.0) * (1 << _SHIFT)).astype(np.int32)
        cv2.fillPoly(cover, [q], 255, lineType=cv2.LINE_8, shift=_SHIFT)
        qs = np.round((p * _SUPER + (_SUPER - 1) / 2.0 + d) * (1 << _SHIFT)).astype(np.int32)
        cv2.fillPoly(shadow, [qs], 255, lineType=cv2.LINE_8, shift=_SHIFT)
    cov = cv2.resize(cover.astype(np.float32) / 255.0, (w, h), interpolation=cv2.INTER_AREA)
    sh = cv2.resize(shadow.astype(np.float32) / 255.0, (w, h), interpolation=cv2.INTER_AREA)
    sh = cv2.GaussianBlur(sh, (0, 0), 1.5)
    img = bg * (1.0 - rng.uniform(0.0, 0.4) * sh)
    part = rng.uniform(0.7, 0.9) + 0.02 * rng.standard_normal(bg.shape)  # matte, slightly rough
    return img * (1.0 - cov) + part * cov


def random_poses(rng: np.random.Generator, task: TaskSpec, num: int) -> np.ndarray:
    """(num, 3) poses uniform in the search region (+-pose_x_mm, +-pose_y_mm, theta range)."""
    spec = task.vision
    half = math.radians(spec.theta_range_deg) / 2.0
    return np.stack(
        [
            rng.uniform(-spec.pose_x_mm, spec.pose_x_mm, num) * 1e-3,
            rng.uniform(-spec.pose_y_mm, spec.pose_y_mm, num) * 1e-3,
            rng.uniform(-half, half, num),
        ],
        axis=1,
    )


def part_images(seed: int, task: TaskSpec, num: int) -> tuple[np.ndarray, np.ndarray]:
    """num images (num, H, W) float32 of the part at random poses on textures, and the poses."""
    rng = np.random.default_rng(seed)
    poses = random_poses(rng, task, num)
    out = [
        _finish(rng, draw_part(rng, task, background(rng, task, "texture"), p), 0.02) for p in poses
    ]
    return np.stack(out), poses


def empty_images(seed: int, task: TaskSpec, num: int) -> tuple[np.ndarray, list[str]]:
    """num part-free images (num, H, W) float32: textures, uniform grey and noise in turn."""
    rng = np.random.default_rng(seed)
    kinds = [("texture", "texture", "grey", "noise")[i % 4] for i in range(num)]
    out = [_finish(rng, background(rng, task, kd), 0.02) for kd in kinds]
    return np.stack(out), kinds


def measure(task: TaskSpec, num: int, *, seed: int = 0) -> dict:
    """Verdict rates of `locate_poses` on num part images and num part-free images."""
    import jax.numpy as jnp

    from mjxgrip.vision import build_template_bank, locate_poses, pose_errors
    from mjxgrip.vision.verdict import VERDICTS

    bank = build_template_bank(task)
    parts, poses = part_images(seed, task, num)
    empty, _ = empty_images(seed + 1, task, num)
    dp = locate_poses(task, parts, bank=bank)
    de = locate_poses(task, empty, bank=bank)
    err = np.asarray(pose_errors(dp.pose, jnp.asarray(poses, jnp.float32)))
    pos_mm = np.linalg.norm(err[:, :2], axis=1) * 1e3
    ang_deg = np.abs(np.degrees(err[:, 2]))
    spec = task.vision
    correct = (pos_mm <= spec.gross_position_mm) & (ang_deg <= max(spec.gross_angle_deg, 1e-9))
    vp, ve = np.asarray(dp.verdict), np.asarray(de.verdict)
    return {
        "theta_step_deg": spec.theta_step_deg,
        "num_part_images": num,
        "num_empty_images": num,
        "correct_rate": float(correct.mean()),
        "flip_rate": float(np.mean(ang_deg > 90.0)),
        "accepted_correct_rate": float(np.mean(vp[correct] == 0)) if correct.any() else None,
        "wrong_but_found": int(np.sum((vp == 0) & ~correct)),
        "empty_rejected_rate": float(np.mean(ve != 0)),
        "empty_not_found_rate": float(np.mean(ve == 1)),
        "part_verdicts": {VERDICTS[i]: int(np.sum(vp == i)) for i in range(3)},
        "empty_verdicts": {VERDICTS[i]: int(np.sum(ve == i)) for i in range(3)},
        "part_score_min": float(np.min(np.asarray(dp.score))),
        "empty_score_max": float(np.max(np.asarray(de.score))),
        "median_position_mm": float(np.median(pos_mm[correct])) if correct.any() else None,
    }


def main(argv=None) -> None:
    """python tests/independent_images.py [--num N] [--set section.key=value ...]"""
    import argparse
    import json

    from mjxgrip.config import load_task

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--num", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("config", nargs="?", default=None)
    p.add_argument("--set", action="append", default=[])
    args = p.parse_args(argv)
    task = load_task(args.config, args.set)
    print(json.dumps(measure(task, args.num, seed=args.seed), indent=2))


if __name__ == "__main__":
    main()
