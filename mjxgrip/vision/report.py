"""Command-line entry functions of the vision side, runtime measurement and counted work.

`vision_report` (``mjxgrip vision``) writes the paper's Fig. 3 (runtime and angle-error std
against the rotation quantization), CSV/JSON of the same, the error samples, and sample images
with detections drawn. `locate_report` (``mjxgrip locate``) finds the part in a photo.
`calibrate_cli` (``mjxgrip calibrate``) lives in `mjxgrip.vision.calibrate`.
"""

from __future__ import annotations

import csv
import json
import math
import os
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjxgrip import figures
from mjxgrip.config import InputError, TaskSpec, task_to_dict
from mjxgrip.kernels.ncc import ncc_flops
from mjxgrip.vision.errors import (
    error_model,
    fit_runtime_model,
    render_scene_set,
    runtime_model_to_dict,
)
from mjxgrip.vision.match import locate_poses, match_templates, validate_host_images
from mjxgrip.vision.opencv import opencv_bank, opencv_match
from mjxgrip.vision.templates import build_template_bank, match_layout

__all__ = [
    "matcher_work",
    "measure_runtime",
    "vision_report",
    "read_image",
    "locate_report",
    "draw_detections",
]


# ---------------------------------------------------------------------------------------------
# Counted work and runtime


def matcher_work(task: TaskSpec, num_templates: int, *, method: str = "task") -> dict[str, float]:
    """Counted work per image of the matcher for N templates (FFT flops and array bytes).

    Args:
      task: the task (layout, pyramid settings).
      num_templates: N.
      method: "task", "exhaustive" or "pyramid".

    Returns:
      {"flops", "bytes", "fft_per_image", "fine_templates"} for one image (template spectra
      amortized over a batch are not counted in bytes beyond one read per image).
    """
    spec = task.vision
    lay = match_layout(task)
    shared = spec.mask != "band"
    use_pyr = method == "pyramid" or (method == "task" and spec.pyramid_levels > 0)
    n = int(num_templates)
    if use_pyr and lay.levels > 0:
        step = (
            math.radians(spec.theta_range_deg) / max(n - 1, 1)
            if spec.theta_range_deg < 360
            else 2 * math.pi / n
        )
        w = int(math.ceil(math.radians(spec.fine_window_deg) / step - 1e-9))
        k = min(spec.num_candidates, n)
        fine_n = k * (2 * w + 3)
        if fine_n < n:
            coarse = ncc_flops(1, n, lay.coarse_fft, shared_mask=shared)
            fine = ncc_flops(1, fine_n, lay.fft, shared_mask=shared)
            return {
                "flops": coarse["flops"] + fine["flops"],
                "bytes": coarse["bytes"] + fine["bytes"],
                "fft_per_image": coarse["fft_per_image"] + fine["fft_per_image"],
                "fine_templates": float(fine_n),
            }
    w = ncc_flops(1, n, lay.fft, shared_mask=shared)
    w["fine_templates"] = float(n)
    return w


def _median_time(fn, repeats: int) -> float:
    fn()  # compile / warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure_runtime(
    task: TaskSpec,
    steps_deg,
    images: np.ndarray,
    *,
    backends=("jax", "opencv"),
    method: str = "task",
    repeats: int = 3,
    num_threads: int | None = None,
    progress: bool = False,
    banks=None,
) -> dict:
    """Seconds per image of the matcher for each rotation step (JAX on the default device,
    OpenCV on all CPU cores), and a fitted `RuntimeModel` per backend.

    Args:
      task: the task.
      steps_deg: rotation steps to time.
      images: (B, H, W) float32 scenes.
      backends: any of "jax", "opencv".
      method: "task" (pyramid if vision.pyramid_levels > 0), "exhaustive" or "pyramid".
      repeats: timed repetitions (median; the first call, the compile, is excluded).
      num_threads: OpenCV worker threads (default: all cores).
      banks: `theta_step_rad -> TemplateBank | None`, the bank to time for a step (e.g.
        `functools.partial(bank_for_step, fine_bank)`); None, or where it gives None: rendered.

    Returns:
      {"steps_deg", "num_templates", "<backend>_s": [...], "<backend>_model": dict,
       "device": str, "cpu_count": int, "method": str}.
    """
    import dataclasses as dc

    spec = task.vision
    if method == "exhaustive":
        task = dc.replace(task, vision=dc.replace(spec, pyramid_levels=0))
    use_pyr = task.vision.pyramid_levels > 0
    images = np.asarray(images, np.float32)
    b = images.shape[0]
    out = {
        "steps_deg": [],
        "num_templates": [],
        "method": "pyramid" if use_pyr else "exhaustive",
        "device": jax.devices()[0].device_kind,
        "cpu_count": os.cpu_count(),
    }
    for be in backends:
        out[f"{be}_s"] = []
    jitted = jax.jit(lambda bk, x: match_templates(task, bk, x).pose)
    x_dev = jnp.asarray(images)
    it = list(steps_deg)
    if progress:
        from tqdm import tqdm  # heavy: lazy

        it = tqdm(it, desc="runtime", unit="step")
    for step_deg in it:
        bank = banks(math.radians(step_deg)) if banks is not None else None
        if bank is None:
            bank = build_template_bank(task, theta_step_rad=math.radians(step_deg))
        out["steps_deg"].append(float(step_deg))
        out["num_templates"].append(int(bank.num_templates))
        if "jax" in backends:
            t = _median_time(lambda bank=bank: jitted(bank, x_dev).block_until_ready(), repeats)
            out["jax_s"].append(t / b)
        if "opencv" in backends:
            cb = opencv_bank(bank)
            kw = dict(
                method="pyramid" if use_pyr else "exhaustive",
                num_candidates=spec.num_candidates,
                fine_window_deg=spec.fine_window_deg,
                num_threads=num_threads,
            )
            t = _median_time(
                lambda cb=cb, kw=kw: opencv_match(cb, images, **kw), max(1, repeats - 1)
            )
            out["opencv_s"].append(t / b)
    for be in backends:
        model = fit_runtime_model(
            out["num_templates"], out[f"{be}_s"], label=f"{be}-{out['method']}"
        )
        out[f"{be}_model"] = runtime_model_to_dict(model)
    return out


# ---------------------------------------------------------------------------------------------
# Drawing


def _outline_polygons(task: TaskSpec, pose) -> list[np.ndarray]:
    """Image outlines (list of (M, 2) float arrays) of the part's hulls at a pose."""
    import cv2  # optional dependency

    from mjxgrip.vision.camera import matrices_from_spec
    from mjxgrip.vision.render import part_geometry_np

    g = part_geometry_np(task.part)
    k, r, t = matrices_from_spec(task.vision)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    polys = []
    for p in range(g["vertices"].shape[0]):
        v = g["vertices"][p] @ rot.T + np.array([pose[0], pose[1], 0.0])
        pc = v @ r.T + t
        uv = ((pc @ k.T)[:, :2] / pc[:, 2:3]).astype(np.float32)
        polys.append(cv2.convexHull(uv).reshape(-1, 2))
    return polys


def draw_detections(
    task: TaskSpec, image: np.ndarray, poses: dict, *, scale: int = 2
) -> np.ndarray:
    """A BGR uint8 overlay of the part outline at each named pose ({"truth": pose, ...}).

    Colours: truth green, detection red, ambiguous orange, anything else blue.
    """
    import cv2  # optional dependency

    img = (np.clip(image, 0, 1) * 255).astype(np.uint8)
    img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    colours = {"truth": (0, 200, 0), "detection": (0, 0, 255), "ambiguous": (0, 165, 255)}
    for name, pose in poses.items():
        col = colours.get(name, (255, 128, 0))
        for poly in _outline_polygons(task, np.asarray(pose, float)):
            pts = np.round((poly + 0.5) * scale - 0.5).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(bgr, [pts], True, col, 1, cv2.LINE_AA)
    return bgr


# ---------------------------------------------------------------------------------------------
# mjxgrip vision


def _fig3(path: Path, rows: list[dict], runtime: dict) -> None:
    """`mjxgrip vision`'s Fig. 3 (`figures.fig3_figure`, the one implementation `run` uses too)."""

    series = []
    if "jax_s" in runtime:
        series.append((f"runtime JAX ({runtime['device']})", [1e3 * t for t in runtime["jax_s"]]))
    if "opencv_s" in runtime:
        series.append(
            (
                f"runtime OpenCV ({runtime['cpu_count']} threads)",
                [1e3 * t for t in runtime["opencv_s"]],
            )
        )
    fig = figures.fig3_figure(
        [r["step_deg"] for r in rows],
        series,
        [
            ("angle-error std (refined)", [r["std_theta_deg"] for r in rows]),
            ("angle-error std (template angle)", [r["std_theta_template_deg"] for r in rows]),
        ],
        title=f"{runtime['method']} matcher: runtime and angle error vs quantization",
        gross_rate=[r["gross_rate"] for r in rows],
        log_runtime=True,
    )
    fig.savefig(path, dpi=120)


def vision_report(task: TaskSpec, out_dir: Path, *, progress: bool = True) -> dict:
    """`mjxgrip vision`: error model and runtime against the rotation quantization.

    Renders `vision.num_scenes` scenes (seed `vision.seed`), runs the task's matcher for each of
    `vision.error_steps_deg`, times JAX (default device) and OpenCV (all cores) on
    `vision.runtime_images` images, fits runtime models, and checks the fast path against the
    exhaustive search at `vision.theta_step_deg`.

    Writes to out_dir: fig3.png, vision.csv, vision.json, vision_samples.npz (error samples per
    step, the grasp side's perturbations), detections.png (sample scenes, truth green,
    detection red).

    Returns:
      The JSON report as a dict.
    """
    spec = task.vision
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    key = jax.random.key(spec.seed)
    t0 = time.perf_counter()
    images, poses = render_scene_set(key, task, spec.num_scenes)
    model = error_model(key, task, images=images, poses=poses, progress=progress)
    rt_images = np.asarray(images[: spec.runtime_images])
    runtime = measure_runtime(task, spec.error_steps_deg, rt_images, progress=progress)

    # the fast path against the exhaustive search at the task's step
    check = None
    if spec.pyramid_levels > 0:
        ex = error_model(
            key,
            task,
            steps_deg=[spec.theta_step_deg],
            images=images,
            poses=poses,
            method="exhaustive",
        )
        fast = error_model(key, task, steps_deg=[spec.theta_step_deg], images=images, poses=poses)
        check = {
            "step_deg": spec.theta_step_deg,
            "exhaustive": ex["stats"][0],
            "fast": fast["stats"][0],
            "same_pose_fraction": float(
                np.mean(np.all(np.isclose(ex["samples"][0], fast["samples"][0], atol=1e-6), axis=1))
            ),
        }

    rows = []
    for i, step in enumerate(model["steps_deg"]):
        st, stt = model["stats"][i], model["stats_template"][i]
        rows.append(
            {
                "step_deg": step,
                "num_templates": model["num_templates"][i],
                "std_theta_deg": math.degrees(st["std_theta_rad"]),
                "std_theta_template_deg": math.degrees(stt["std_theta_rad"]),
                "expected_template_std_deg": step / math.sqrt(12),
                "std_x_mm": 1e3 * st["std_x_m"],
                "std_y_mm": 1e3 * st["std_y_m"],
                "rms_position_mm": 1e3 * st["rms_position_m"],
                "p99_position_mm": 1e3 * st["p99_position_m"],
                "p99_abs_theta_deg": math.degrees(st["p99_abs_theta_rad"]),
                "gross_rate": st["gross_rate"],
                "runtime_jax_ms": 1e3 * runtime["jax_s"][i],
                "runtime_opencv_ms": 1e3 * runtime["opencv_s"][i],
            }
        )
    with (out_dir / "vision.csv").open("w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    np.savez_compressed(
        out_dir / "vision_samples.npz",
        steps_deg=np.asarray(model["steps_deg"]),
        errors=np.stack(model["samples"]),
        errors_template=np.stack(model["samples_template"]),
        poses=model["poses"],
    )
    _fig3(out_dir / "fig3.png", rows, runtime)

    # sample scenes with detections at the task's step
    bank = build_template_bank(task)
    nshow = min(4, spec.num_scenes)
    det = jax.jit(lambda b, x: match_templates(task, b, x))(bank, images[:nshow])
    tiles = [
        draw_detections(
            task,
            np.asarray(images[i]),
            {"truth": np.asarray(poses[i]), "detection": np.asarray(det.pose[i])},
        )
        for i in range(nshow)
    ]
    import cv2  # optional dependency

    cv2.imwrite(str(out_dir / "detections.png"), np.concatenate(tiles, axis=1))

    report = {
        "task_vision": task_to_dict(task)["vision"],
        "part": task_to_dict(task)["part"],
        "layout": {k: v for k, v in match_layout(task).__dict__.items()},
        "rows": rows,
        "runtime": runtime,
        "runtime_models": {be: runtime[f"{be}_model"] for be in ("jax", "opencv")},
        "fast_vs_exhaustive": check,
        "wall_s": time.perf_counter() - t0,
        "files": ["fig3.png", "vision.csv", "vision.json", "vision_samples.npz", "detections.png"],
    }
    (out_dir / "vision.json").write_text(json.dumps(report, indent=2, default=float))
    return report


# ---------------------------------------------------------------------------------------------
# mjxgrip locate


def read_image(image_path: str, task: TaskSpec) -> np.ndarray:
    """A photo as (1, H, W) float32 in [0, 1] (8- or 16-bit, grey or colour), checked against the
    camera's image size.

    Raises:
      FileNotFoundError: no such file. IsADirectoryError: the path is a directory.
      PermissionError: the file cannot be read. ValueError: not a decodable image, or a size other
      than the camera's (vision.image_width_px x image_height_px).
    """
    import cv2  # optional dependency

    p = Path(image_path)
    name = repr(str(image_path))
    if p.is_dir():
        raise IsADirectoryError(
            f"IMAGE {name} is a directory; give one image file (PNG, JPEG, TIFF, BMP)"
        )
    if not p.exists():
        raise FileNotFoundError(f"image not found: {name}")
    if not os.access(p, os.R_OK):
        raise PermissionError(f"image {name} is not readable (permission denied)")
    if p.stat().st_size == 0:
        raise InputError(f"image {name} is an empty file (0 bytes)")
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.size == 0:
        raise InputError(
            f"image {name} could not be decoded: not an image format OpenCV reads "
            "(PNG, JPEG, TIFF, BMP, ...) or a damaged file"
        )
    if raw.ndim == 3:
        raw = cv2.cvtColor(raw, cv2.COLOR_BGRA2GRAY if raw.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if raw.dtype not in (np.uint8, np.uint16):
        raise InputError(f"image {name} has {raw.dtype} pixels: only 8- or 16-bit images")
    w, h = task.vision.image_width_px, task.vision.image_height_px
    if raw.shape != (h, w):
        raise InputError(
            f"image {name} is {raw.shape[1]}x{raw.shape[0]} (WxH) but the camera "
            f"(vision.image_width_px x image_height_px) is {w}x{h}: use the calibrated camera's "
            "full-size images, or set the camera keys for this size"
        )
    scale = 65535.0 if raw.dtype == np.uint16 else 255.0
    img = raw.astype(np.float32) / scale
    return validate_host_images(img, h, w)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def locate_report(image_path: str, task: TaskSpec, out_dir: Path) -> dict:
    """`mjxgrip locate IMAGE`: the part's pose in a photo taken with the calibrated camera, with
    the verdict found / not_found / ambiguous (see `mjxgrip.vision.verdict`).

    Writes out_dir/<stem>_locate.png (outline at the pose: red when found, orange when ambiguous,
    none when not found) and out_dir/<stem>_locate.json.

    Returns:
      {"image", "verdict", "pose": {"x_mm", "y_mm", "theta_deg"}, "theta_template_deg",
       "score", "alt_score", "margin", "flipped_by_verification", "thresholds", "num_templates",
       "files"}; the pose is the best one even when the verdict is not "found".

    Raises:
      see `read_image`.
    """
    import cv2  # optional dependency

    from mjxgrip.vision.match import THRESHOLDS
    from mjxgrip.vision.verdict import VERDICTS

    p = Path(image_path)
    img = read_image(image_path, task)
    bank = build_template_bank(task)
    det = locate_poses(task, img, bank=bank)
    thresholds = THRESHOLDS[(task, bank.num_templates, bank.step_rad)]
    verdict = VERDICTS[int(det.verdict[0])]
    pose = np.asarray(det.pose[0], float)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    png = out_dir / f"{p.stem}_locate.png"
    drawn = {"found": {"detection": pose}, "ambiguous": {"ambiguous": pose}}.get(verdict, {})
    cv2.imwrite(str(png), draw_detections(task, img[0], drawn))
    result = {
        "image": str(p),
        "verdict": verdict,
        "pose": {"x_mm": 1e3 * pose[0], "y_mm": 1e3 * pose[1], "theta_deg": math.degrees(pose[2])},
        "theta_template_deg": math.degrees(float(det.pose_template[0, 2])),
        "score": float(det.score[0]),
        "alt_score": _finite(float(det.alt_score[0])),
        "margin": _finite(float(det.margin[0])),
        "flipped_by_verification": bool(det.flipped[0]),
        "thresholds": thresholds.summary(),
        "num_templates": int(bank.num_templates),
        "files": [png.name, f"{p.stem}_locate.json"],
    }
    (out_dir / f"{p.stem}_locate.json").write_text(json.dumps(result, indent=2))
    return result
