"""Template-matcher throughput: JAX (default device) against OpenCV on all CPU cores.

Same task, same templates, same images, same scores (TM_CCOEFF_NORMED with the bank's masks),
640 x 480 images, N in {36, 90, 360} templates (10, 4 and 1 deg over 360 deg):

  * jax-exhaustive   every template at full resolution over the local search window (FFT);
  * jax-pyramid      the fast path: all templates at pyramid level L, full resolution only for
                     the best angle candidates (`mjxgrip.vision.match_pyramid`);
  * jax-fullimage    every template over the whole image (the plain batched-FFT prototype);
  * opencv-exhaustive, opencv-pyramid   the same two algorithms on cv2.matchTemplate, one image
                     per thread on all cores (cv2.setNumThreads(1) inside the pool).

Each record carries compile time (JAX), median/min seconds per image, throughput, a quality
checksum on the benchmark images (angle-error std, gross failures, agreement with the
exhaustive search), the design's counted bytes per image and the memory-traffic floor they
imply at the device's HBM bandwidth (`--hbm-gbs` overrides the table below), and speed-ups
against both OpenCV baselines. `vision_accuracy` checks, on >= 1000 scenes (full size), that the
fast path keeps the exhaustive search's error statistics.

Flags (benchmarks.run): --templates 36,360 overrides the template counts.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import record, time_fn
from benchmarks.suite import Options
from mjxgrip.config import TaskSpec, VisionSpec
from mjxgrip.kernels.ncc import ncc_fft, next_fast_len, prepare_templates
from mjxgrip.vision import (
    build_template_bank,
    error_stats,
    match_exhaustive,
    match_layout,
    match_pyramid,
    matcher_work,
    opencv_match,
    pose_errors,
    render_scene_set,
)
from mjxgrip.vision.match import score_peaks
from mjxgrip.vision.opencv import opencv_bank

# Peak HBM bandwidth (bytes/s) by JAX device_kind substring; the floor is bytes / bandwidth.
HBM_BYTES_PER_S = {"H200": 4.8e12, "H100 PCIe": 2.0e12, "H100": 3.35e12, "A100": 2.0e12}

SIZES = {
    # tiny: CPU smoke test in seconds (160 x 120 camera)
    "tiny": {
        "hd": False,
        "n": [36],
        "jax_images": 8,
        "cv_images": 4,
        "repeats": 2,
        "accuracy_scenes": 0,
        "fullimage": False,
    },
    "small": {
        "hd": True,
        "n": [36],
        "jax_images": 16,
        "cv_images": 8,
        "repeats": 3,
        "accuracy_scenes": 0,
        "fullimage": True,
    },
    "full": {
        "hd": True,
        "n": [36, 90, 360],
        "jax_images": 128,
        "cv_images": 32,
        "repeats": 5,
        "accuracy_scenes": 1000,
        "fullimage": True,
    },
}


def _task(hd: bool, batch: int) -> TaskSpec:
    if hd:
        return TaskSpec(vision=VisionSpec(batch_size=batch))
    v = VisionSpec(
        image_width_px=160,
        image_height_px=120,
        fx_px=500.0,
        fy_px=500.0,
        cx_px=79.5,
        cy_px=59.5,
        pose_x_mm=6.0,
        pose_y_mm=6.0,
        pyramid_levels=1,
        batch_size=batch,
    )
    return TaskSpec(vision=v)


def _hbm(device_kind: str, given_gbs: float | None = None) -> float | None:
    if given_gbs:
        return given_gbs * 1e9
    for k, v in HBM_BYTES_PER_S.items():
        if k in device_kind:
            return v
    return None


def _quality(task, pose, truth, step, reference=None) -> dict:
    err = pose_errors(jnp.asarray(pose, jnp.float32), truth)
    st = error_stats(
        err,
        step,
        gross_angle_rad=math.radians(task.vision.gross_angle_deg),
        gross_position_m=task.vision.gross_position_mm * 1e-3,
    )
    q = {
        "std_theta_deg": math.degrees(float(st["std_theta_rad"])),
        "rms_position_mm": 1e3 * float(st["rms_position_m"]),
        "gross": int(round(float(st["gross_rate"]) * err.shape[0])),
    }
    if reference is not None:
        same = np.all(np.abs(np.asarray(pose) - np.asarray(reference)) < 1e-5, axis=1)
        q["same_as_exhaustive"] = float(same.mean())
    return q


def _chunk(task, n: int, method: str, num_images: int, budget: float = 4e9) -> int:
    """Images per matcher chunk so that the intermediate spectra and maps stay within budget."""
    per_image = matcher_work(task, n, method=method)["bytes"]
    return int(max(1, min(num_images, budget // max(per_image, 1.0))))


def _fullimage_fn(bank, h: int, w: int):
    """Every template over the whole image: the straightforward batched FFT."""
    prep = prepare_templates(
        bank.templates,
        masks=None if bank.masks.shape[0] == 1 and bool(jnp.all(bank.masks > 0.5)) else bank.masks,
        fft_shape=(next_fast_len(h), next_fast_len(w)),
    )

    def run(images):
        peak, pos = score_peaks(ncc_fft(prep, images))
        best = jnp.argmax(peak, axis=1)
        return jnp.take_along_axis(pos, best[:, None, None], 1)[:, 0], best

    return jax.jit(run), prep


def _jax_matchers(spec, ex_chunk: int, py_chunk: int):
    ex_fn = jax.jit(lambda b, x: match_exhaustive(b, x, batch_size=ex_chunk).pose)
    py_fn = jax.jit(
        lambda b, x: (
            match_pyramid(
                b,
                x,
                num_candidates=spec.num_candidates,
                fine_window_deg=spec.fine_window_deg,
                batch_size=py_chunk,
            ).pose
        )
    )
    return ex_fn, py_fn


def _time_jax(fn, bank, images, repeats: int) -> tuple[dict, np.ndarray]:
    t = time_fn(lambda: fn(bank, images).block_until_ready(), repeats=repeats)
    b = images.shape[0]
    t.update(per_image_s=t["run_s_median"] / b, per_image_s_min=t["run_s_min"] / b, batch=b)
    return t, np.asarray(fn(bank, images))


def _time_opencv(cb, images: np.ndarray, kw: dict, repeats: int) -> tuple[dict, dict]:
    opencv_match(cb, images[:2], **kw)  # warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = opencv_match(cb, images, **kw)
        times.append(time.perf_counter() - t0)
    b = len(images)
    med = float(np.median(times))
    t = {
        "run_s_median": med,
        "run_s_min": float(min(times)),
        "per_image_s": med / b,
        "per_image_s_min": float(min(times)) / b,
        "batch": b,
        "threads": os.cpu_count(),
    }
    return t, out


def _bench_n(task, n: int, images, truth, cfg: dict) -> dict[str, dict]:
    """All paths for one template count: {path: result fields}."""
    spec = task.vision
    h, w = spec.image_height_px, spec.image_width_px
    step = 2 * math.pi / n
    bank = build_template_bank(task, theta_step_rad=step)
    b = images.shape[0]
    ex_chunk = _chunk(task, n, "exhaustive", b)
    py_chunk = _chunk(task, n, "pyramid", b)
    ex_fn, py_fn = _jax_matchers(spec, ex_chunk, py_chunk)
    results = {}
    t, ex_pose = _time_jax(ex_fn, bank, images, cfg["repeats"])
    for path, fn, chunk, method in (
        ("jax-exhaustive", ex_fn, ex_chunk, "exhaustive"),
        ("jax-pyramid", py_fn, py_chunk, "pyramid"),
    ):
        if method == "pyramid":
            t, pose = _time_jax(fn, bank, images, cfg["repeats"])
        else:
            pose = ex_pose
        work = matcher_work(task, n, method=method)
        results[path] = dict(
            t,
            chunk=chunk,
            quality=_quality(task, pose, truth, step, ex_pose),
            bytes_per_image=work["bytes"],
            flops_per_image=work["flops"],
            fine_templates=work["fine_templates"],
        )
    if cfg["fullimage"]:
        fn, prep = _fullimage_fn(bank, h, w)
        chunk = max(1, min(b, int(2e9 // (n * prep.spectra[0].size * 8 * 2))))
        sub = images[:chunk]
        t = time_fn(lambda: jax.block_until_ready(fn(sub)), repeats=cfg["repeats"])
        t.update(
            per_image_s=t["run_s_median"] / chunk,
            per_image_s_min=t["run_s_min"] / chunk,
            batch=chunk,
            fft_shape=list(prep.fft_shape),
        )
        results["jax-fullimage"] = t
    cb = opencv_bank(bank)
    cv_images = np.asarray(images[: cfg["cv_images"]])
    for method in ("exhaustive", "pyramid"):
        kw = dict(
            method=method, num_candidates=spec.num_candidates, fine_window_deg=spec.fine_window_deg
        )
        t, out = _time_opencv(cb, cv_images, kw, max(1, cfg["repeats"] - 2))
        ref = ex_pose[: len(cv_images)]
        t["quality"] = _quality(task, out["pose"], truth[: len(cv_images)], step, ref)
        results[f"opencv-{method}"] = t
    return results


def bench_match(opts: Options) -> list[dict]:
    size = opts.size
    cfg = dict(SIZES[size])
    if opts.templates:
        cfg["n"] = list(opts.templates)
    task = _task(cfg["hd"], cfg["jax_images"])
    spec = task.vision
    images, truth = render_scene_set(jax.random.key(1), task, cfg["jax_images"])
    images.block_until_ready()
    bw = _hbm(jax.devices()[0].device_kind, opts.hbm_gbs)
    recs = []
    for n in cfg["n"]:
        results = _bench_n(task, n, images, truth, cfg)
        common = {
            "num_templates": n,
            "image": [spec.image_width_px, spec.image_height_px],
            "layout": dataclasses.asdict(match_layout(task)),
            "spec": dataclasses.asdict(spec),
        }
        cv_ex = results["opencv-exhaustive"]["per_image_s"]
        cv_py = results["opencv-pyramid"]["per_image_s"]
        for path, res in results.items():
            res["speedup_vs_opencv_exhaustive"] = cv_ex / res["per_image_s"]
            res["speedup_vs_opencv_pyramid"] = cv_py / res["per_image_s"]
            res["images_per_s"] = 1.0 / res["per_image_s"]
            res["matches_per_s"] = n / res["per_image_s"]
            if "bytes_per_image" in res and bw:
                res["hbm_bytes_per_s"] = bw
                res["floor_s_per_image"] = res["bytes_per_image"] / bw
                res["floor_fraction"] = res["floor_s_per_image"] / res["per_image_s"]
            recs.append(record(f"vision_match/{path}", path=path, size=size, **common, **res))
    return recs


def bench_accuracy(opts: Options) -> list[dict]:
    """Fast path vs exhaustive search on >= 1000 scenes at 1 deg (N = 360)."""
    size = opts.size
    cfg = SIZES[size]
    num = cfg["accuracy_scenes"] or 64
    n = 360 if cfg["hd"] else 36
    task = _task(cfg["hd"], 64)
    spec = task.vision
    images, truth = render_scene_set(jax.random.key(2), task, num)
    bank = build_template_bank(task, theta_step_rad=2 * math.pi / n)
    ex_fn, py_fn = _jax_matchers(
        spec, _chunk(task, n, "exhaustive", num), _chunk(task, n, "pyramid", num)
    )
    ex, fast = ex_fn(bank, images), py_fn(bank, images)
    kw = dict(
        gross_angle_rad=math.radians(spec.gross_angle_deg),
        gross_position_m=spec.gross_position_mm * 1e-3,
    )
    s_ex = {
        k: float(v) for k, v in error_stats(pose_errors(ex, truth), 2 * math.pi / n, **kw).items()
    }
    s_fast = {
        k: float(v) for k, v in error_stats(pose_errors(fast, truth), 2 * math.pi / n, **kw).items()
    }
    same = float(np.mean(np.all(np.abs(np.asarray(fast) - np.asarray(ex)) < 1e-5, axis=1)))
    ratio = {
        k: (s_fast[k] / s_ex[k] if s_ex[k] else None)
        for k in ("std_x_m", "std_y_m", "std_theta_rad")
    }
    return [
        record(
            "vision_accuracy/fast_vs_exhaustive",
            size=size,
            num_scenes=num,
            num_templates=n,
            exhaustive=s_ex,
            fast=s_fast,
            same_pose_fraction=same,
            std_ratio=ratio,
            spec=dataclasses.asdict(spec),
        )
    ]
