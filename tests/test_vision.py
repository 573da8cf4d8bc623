"""Vision: camera, renderer, template matcher (against OpenCV), error model, VisionTable, CLI.

Small images (160 x 120, 0.58 mm/px, +-6 mm, theta in [-30, 30) deg) so the suite stays fast;
the benchmark uses 640 x 480. Compiled matchers are shared through module-scoped fixtures.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxgrip.config import ConfigError, TaskSpec, VisionSpec, load_task
from mjxgrip.kernels.ncc import ncc_direct, ncc_fft
from mjxgrip.vision import (
    bank_for_step,
    build_template_bank,
    build_vision_table,
    calibrate_cli,
    camera_from_spec,
    error_stats,
    errors_for_step,
    fit_runtime_model,
    locate_poses,
    locate_report,
    match_exhaustive,
    match_layout,
    match_pyramid,
    matcher_work,
    mm_per_px,
    num_templates_for_step,
    opencv_match,
    pixel_to_table,
    pose_errors,
    predict_runtime_s,
    project,
    refine_poses,
    render_checkerboard,
    render_scene_set,
    render_scenes,
    table_from_inputs,
    table_inputs,
    table_to_pixel,
    template_angles,
)
from mjxgrip.vision.camera import matrices_from_spec
from mjxgrip.vision.match import crop_search
from mjxgrip.vision.report import measure_runtime
from mjxgrip.vision.verdict import (
    AMBIGUOUS,
    FOUND,
    NOT_FOUND,
    VERDICTS,
    decide_verdict,
    part_free_images,
    thresholds_from_scores,
    verify_bank,
    verify_poses,
)

NUM_SCENES = 200
STEPS_DEG = (2.0, 5.0, 10.0)
KEY = jax.random.key(7)


def small_vision(**kw) -> VisionSpec:
    base = dict(
        image_width_px=160,
        image_height_px=120,
        fx_px=500.0,
        fy_px=500.0,
        cx_px=79.5,
        cy_px=59.5,
        pose_x_mm=6.0,
        pose_y_mm=6.0,
        theta_range_deg=60.0,
        pyramid_levels=1,
        error_steps_deg=STEPS_DEG,
        batch_size=50,
        table_step_deg=1.0,  # divides every tested step; the default is 0.5
        verdict_num_images=32,
    )
    base.update(kw)
    return VisionSpec(**base)


TASK = TaskSpec(vision=small_vision())
PX_MM = mm_per_px(TASK.vision)
# clean scenes (flat table, light noise, no shadow) with known poses
CLEAN = TaskSpec(vision=small_vision(background="flat", noise_std=0.01, shadow_strength=0.0))
KNOWN_POSES = jnp.array(
    [[2.3e-3, -1.7e-3, math.radians(7.3)], [-4.1e-3, 3.3e-3, math.radians(-21.0)]]
)
# library functions are un-jitted; eager dispatch would compile every primitive separately
render = jax.jit(render_scenes, static_argnums=(1, 2), static_argnames="start_index")


@pytest.fixture(scope="module")
def scenes():
    images, poses = render_scene_set(KEY, TASK, NUM_SCENES)
    return images, poses


@pytest.fixture(scope="module")
def banks():
    return {s: build_template_bank(TASK, theta_step_rad=math.radians(s)) for s in STEPS_DEG}


@pytest.fixture(scope="module")
def exhaustive():
    return jax.jit(lambda b, x: match_exhaustive(b, x, batch_size=50))


@pytest.fixture(scope="module")
def detections(scenes, banks, exhaustive):
    images, _ = scenes
    return {s: exhaustive(banks[s], images) for s in STEPS_DEG}


def _stats(err, step_deg):
    kw = dict(gross_angle_rad=math.radians(10.0), gross_position_m=2e-3)
    return {k: float(v) for k, v in error_stats(err, math.radians(step_deg), **kw).items()}


# ---------------------------------------------------------------------------------------------
# Camera


def test_camera_projection_and_back_projection():
    spec = small_vision(camera_tilt_x_deg=3.0, camera_yaw_deg=-7.0, camera_x_mm=2.0)
    cam = camera_from_spec(spec)
    # straight-down camera: a table point at (x, y) lands at (cx + f x / H, cy - f y / H)
    down = camera_from_spec(small_vision())
    uv = np.asarray(project(down, jnp.array([[0.01, 0.004, 0.0]])))[0]
    np.testing.assert_allclose(uv, [79.5 + 500 * 0.01 / 0.3, 59.5 - 500 * 0.004 / 0.3], atol=1e-3)
    xy = jax.random.uniform(jax.random.key(0), (50, 2), minval=-0.02, maxval=0.02)
    for h in (0.0, 0.008):
        back = pixel_to_table(cam, table_to_pixel(cam, xy, height_m=h), height_m=h)
        assert float(jnp.max(jnp.abs(back - xy))) < 1e-7
    assert abs(PX_MM - 0.6) < 1e-6


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(camera_height_mm=5.0), "camera_height_mm"),
        (dict(camera_tilt_x_deg=80.0), "cannot see"),
        (dict(camera_x_mm=400.0), "cannot see"),
        (dict(pose_x_mm=60.0), "cannot see"),
    ],
)
def test_camera_that_cannot_see_the_table_raises(kw, field):
    task = TaskSpec(vision=small_vision(**kw))
    with pytest.raises(ConfigError, match=field):
        match_layout(task)
    with pytest.raises(ConfigError, match=field):
        render_scenes(KEY, task, 1)


def test_search_window_outside_image_and_bad_config_raise():
    with pytest.raises(ConfigError, match="search window"):
        match_layout(TaskSpec(vision=small_vision(pose_x_mm=12.0, pose_y_mm=12.0)))
    with pytest.raises(ConfigError, match=r"vision.theta_range_deg = 400"):
        small_vision(theta_range_deg=400.0)
    with pytest.raises(ConfigError, match="vision.mask"):
        small_vision(mask="square")


# ---------------------------------------------------------------------------------------------
# Renderer


def test_rasterizer_coverage_area_and_shadow():
    """The anti-aliased coverage integrates to the part's projected outline area, and the shadow
    darkens the table on the side away from the light only."""
    spec = small_vision(
        background="flat",
        noise_std=0.0,
        gain_std=0.0,
        offset_std=0.0,
        blur_sigma_px=0.0,
        shadow_strength=0.0,
    )
    pose = jnp.array([[0.0012, -0.0021, 0.35]])
    img, _ = render(KEY, TaskSpec(vision=spec), 1, poses=pose)
    cov = (np.asarray(img[0]) - spec.background_mean) / (spec.part_intensity - spec.background_mean)
    from mjxgrip.vision.report import _outline_polygons

    top = dataclasses.replace(TASK, vision=spec)
    k, r, t = matrices_from_spec(spec)
    from mjxgrip.vision.render import part_geometry_np

    g = part_geometry_np(top.part)
    v = g["vertices"][0]
    v = v[v[:, 2] > 1e-4]  # top face: the silhouette of a camera above the part
    c, s = math.cos(0.35), math.sin(0.35)
    w = v @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [0.0012, -0.0021, 0]
    pc = w @ r.T + t
    uv = ((pc @ k.T)[:, :2] / pc[:, 2:3]).astype(np.float32)
    area = cv2.contourArea(cv2.convexHull(uv))
    assert abs(cov.sum() / area - 1.0) < 0.01
    assert _outline_polygons(top, [0.0012, -0.0021, 0.35])  # drawing helper works

    shadowed = dataclasses.replace(spec, shadow_strength=0.5)
    img2, _ = render(KEY, TaskSpec(vision=shadowed), 1, poses=pose)
    diff = np.asarray(img2[0]) - np.asarray(img[0])
    assert diff.max() <= 1e-6 and diff.min() < -0.1
    dv, du = np.nonzero(diff < -0.05)
    centre = np.asarray(project(camera_from_spec(spec), jnp.array([0.0012, -0.0021, 0.0])))
    # light at -x, -y of the camera: the shadow falls towards table +x, +y = image +u, -v
    assert du.mean() > centre[0] and dv.mean() < centre[1]


def test_scenes_are_independent_of_batch_size_and_textured():
    a, pa = render(KEY, TASK, 3)
    b, pb = render(KEY, TASK, 2, start_index=1)
    np.testing.assert_allclose(np.asarray(a[1:]), np.asarray(b), atol=1e-5)  # float rounding
    np.testing.assert_array_equal(np.asarray(pa[1:]), np.asarray(pb))
    img = np.asarray(a)
    assert img.dtype == np.float32 and img.min() >= 0 and img.max() <= 1
    corner = img[:, :25, :25]  # background only
    assert abs(corner.std() - 0.12) < 0.05 and abs(corner.mean() - 0.4) < 0.08
    p = np.asarray(pa)
    assert np.all(np.abs(p[:, :2]) <= 6e-3) and np.all(np.abs(p[:, 2]) <= math.radians(30))


def test_user_background_image(tmp_path):
    rng = np.random.default_rng(0)
    photo = (rng.random((60, 80)) * 255).astype(np.uint8)  # resized to the camera's 160 x 120
    path = tmp_path / "table.png"
    cv2.imwrite(str(path), photo)
    spec = small_vision(
        background="image",
        background_path=str(path),
        noise_std=0.0,
        gain_std=0.0,
        offset_std=0.0,
        blur_sigma_px=0.0,
    )
    img, _ = render(KEY, TaskSpec(vision=spec), 1, poses=jnp.array([[0.0, 0.0, 0.0]]))
    expected = cv2.resize(photo, (160, 120), interpolation=cv2.INTER_AREA) / 255.0
    np.testing.assert_allclose(np.asarray(img[0])[:, :30], expected[:, :30], atol=1e-6)
    missing = small_vision(background="image", background_path=str(tmp_path / "none.png"))
    with pytest.raises(ConfigError, match="background_path"):
        render_scenes(KEY, TaskSpec(vision=missing), 1)


# ---------------------------------------------------------------------------------------------
# Matcher


def test_scores_match_opencv_and_direct_twin_on_rendered_scenes(scenes, banks):
    images, _ = scenes
    bank = banks[5.0]
    crop = crop_search(bank.layout, images[:2])
    fft = np.asarray(jax.jit(ncc_fft)(bank.prep, crop))
    direct = np.asarray(jax.jit(ncc_direct)(crop, bank.templates, masks=bank.masks[0]))
    c = np.asarray(crop)
    t = np.asarray(bank.templates)
    m = np.asarray(bank.masks[0])
    ref = np.stack(
        [
            np.stack(
                [cv2.matchTemplate(c[b], t[n], cv2.TM_CCOEFF_NORMED, mask=m) for n in range(len(t))]
            )
            for b in range(2)
        ]
    )
    assert fft.shape == ref.shape
    assert np.max(np.abs(fft - ref)) < 1e-3
    assert np.max(np.abs(direct - ref)) < 1e-3
    assert np.max(np.abs(fft - direct)) < 1e-4
    for b in range(2):
        assert np.argmax(fft[b]) == np.argmax(ref[b])


def test_known_pose_is_located(banks, exhaustive):
    """Within 0.5 px, and within step / 2 in angle before refinement."""
    poses = KNOWN_POSES
    images, _ = render(KEY, CLEAN, 2, poses=poses)
    det = exhaustive(banks[5.0], images)
    err = np.asarray(pose_errors(det.pose_template, poses))
    assert np.all(np.linalg.norm(err[:, :2], axis=1) * 1e3 / PX_MM < 0.5)
    assert np.all(np.abs(err[:, 2]) <= math.radians(2.5) + 1e-6)
    q = np.degrees(np.asarray(det.pose_template[:, 2])) / 5.0  # a template angle
    assert np.all(np.abs(q - np.round(q)) < 1e-4)


@pytest.mark.parametrize("mask", ["band", "full"])
def test_other_mask_kinds_locate_the_part(mask):
    task = TaskSpec(vision=dataclasses.replace(CLEAN.vision, mask=mask))
    bank = build_template_bank(task, theta_step_rad=math.radians(5.0))
    if mask == "band":
        assert bank.masks.shape[0] == bank.num_templates  # one mask per template
        inside = np.asarray(bank.coverage) > 0.5
        assert np.all(np.asarray(bank.masks)[inside] == 1.0)
        assert np.asarray(bank.masks).mean() < 0.5
    images, _ = render(KEY, CLEAN, 2, poses=KNOWN_POSES)  # the renderer ignores the mask
    det = jax.jit(lambda b, x: match_exhaustive(b, x))(bank, images)
    err = np.asarray(pose_errors(det.pose_template, KNOWN_POSES))
    assert np.all(np.linalg.norm(err[:, :2], axis=1) * 1e3 / PX_MM < 0.5)
    assert np.all(np.abs(err[:, 2]) <= math.radians(2.5) + 1e-6)
    cv = opencv_match(bank, np.asarray(images), method="exhaustive", num_threads=1)
    np.testing.assert_allclose(cv["pose"], np.asarray(det.pose), atol=2e-5)


def test_angle_error_std_follows_quantization(scenes, detections):
    """Before refinement the angle error is ~uniform over one step: std ~ step / sqrt(12);
    the sub-angle parabola lowers it."""
    _, poses = scenes
    for s in STEPS_DEG:
        det = detections[s]
        st_t = _stats(pose_errors(det.pose_template, poses), s)
        st = _stats(pose_errors(det.pose, poses), s)
        expected = math.radians(s) / math.sqrt(12)
        assert st_t["gross_rate"] == 0.0 and st["gross_rate"] == 0.0
        assert abs(st_t["std_theta_rad"] / expected - 1.0) < 0.3, (s, st_t["std_theta_rad"])
        assert st["std_theta_rad"] < 0.8 * st_t["std_theta_rad"]


def test_error_falls_and_work_rises_with_template_count(scenes, banks, detections, exhaustive):
    images, poses = scenes
    steps = sorted(STEPS_DEG, reverse=True)  # 10, 5, 2 deg: more templates
    counts = [banks[s].num_templates for s in steps]
    stds = [_stats(pose_errors(detections[s].pose, poses), s)["std_theta_rad"] for s in steps]
    assert counts == sorted(counts) and len(set(counts)) == 3
    assert stds[0] > stds[1] > stds[2]
    for method in ("exhaustive", "pyramid"):
        work = [matcher_work(TASK, n, method=method)["flops"] for n in counts]
        assert work[0] < work[1] < work[2]

    # a coarse timing ratio (compiled already): 31 templates take clearly longer than 7
    def best(bank):
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            exhaustive(bank, images).pose.block_until_ready()
            ts.append(time.perf_counter() - t0)
        return min(ts)

    assert best(banks[2.0]) > 1.3 * best(banks[10.0])


def test_pyramid_and_opencv_peers_equal_exhaustive(scenes, banks, detections):
    images, poses = scenes
    bank = banks[2.0]  # 31 templates: the pyramid really prunes (3 candidates x 7 angles)
    fast = jax.jit(
        lambda b, x: match_pyramid(b, x, num_candidates=3, fine_window_deg=3.0, batch_size=50)
    )(bank, images)
    ex = detections[2.0]
    same = np.all(np.abs(np.asarray(fast.pose - ex.pose)) < 1e-6, axis=1)
    assert same.mean() >= 0.99
    s_fast = _stats(pose_errors(fast.pose, poses), 2.0)
    s_ex = _stats(pose_errors(ex.pose, poses), 2.0)
    assert s_fast["gross_rate"] == s_ex["gross_rate"]
    assert abs(s_fast["std_theta_rad"] / s_ex["std_theta_rad"] - 1) < 0.05
    sub = np.asarray(images[:6])
    for method, jax_det in (("exhaustive", ex), ("pyramid", fast)):
        cv = opencv_match(
            bank, sub, method=method, num_candidates=3, fine_window_deg=3.0, num_threads=2
        )
        np.testing.assert_array_equal(cv["index"], np.asarray(jax_det.index[:6]))
        np.testing.assert_allclose(cv["pose"], np.asarray(jax_det.pose[:6]), atol=2e-5)


def test_optax_refinement_lowers_error(scenes, banks, detections):
    images, poses = scenes
    det = detections[10.0]
    sub = slice(0, 8)
    refined = jax.jit(lambda b, x, p: refine_poses(TASK, b, x, p, num_steps=30))(
        banks[10.0], images[sub], det.pose[sub]
    )
    before = np.abs(np.asarray(pose_errors(det.pose[sub], poses[sub]))[:, 2])
    after = np.abs(np.asarray(pose_errors(refined, poses[sub]))[:, 2])
    assert after.mean() < 0.6 * before.mean()


@pytest.mark.parametrize(
    "make, err",
    [
        (lambda: np.zeros((120, 160), np.float64), TypeError),
        (lambda: np.zeros((120, 150), np.float32), ValueError),
        (lambda: np.zeros((2, 3, 120, 160), np.float32), ValueError),
        (lambda: np.zeros((0, 120, 160), np.float32), ValueError),
        (lambda: np.full((120, 160), np.nan, np.float32), ValueError),
        (lambda: np.full((120, 160), 255.0, np.float32), ValueError),
    ],
)
def test_bad_images_raise_clear_errors(banks, make, err):
    with pytest.raises(err, match="float32|shape|WxH|empty|NaN|lie in"):
        locate_poses(TASK, make(), bank=banks[5.0])


def test_match_rejects_wrong_dtype_under_jit(banks):
    with pytest.raises(TypeError, match="float32"):
        jax.jit(match_exhaustive)(banks[5.0], jnp.zeros((1, 120, 160), jnp.bfloat16))


# ---------------------------------------------------------------------------------------------
# Error model interface for the optimizer


@pytest.fixture(scope="module")
def table_parts():
    return table_inputs(KEY, TASK, num_scenes=NUM_SCENES)


@pytest.fixture(scope="module")
def table(table_parts):
    return table_from_inputs(TASK, *table_parts)


def test_vision_table_is_scored_from_its_inputs(table_parts, table, scenes):
    """`build_vision_table` is `table_from_inputs` of `table_inputs`: the scenes rendered beside
    the templates are the scene set's, and the table is the same."""
    grid, bank, images, truth = table_parts
    np.testing.assert_array_equal(np.asarray(images), np.asarray(scenes[0]))
    np.testing.assert_array_equal(np.asarray(bank.angles), np.asarray(table.fine_angles))
    small = build_vision_table(KEY, TASK, num_scenes=8)  # its own batch: float32 rounding
    np.testing.assert_allclose(np.asarray(small.scores), np.asarray(table.scores[:8]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(small.xy), np.asarray(table.xy[:8]), atol=1e-6)
    assert small.fine_step_rad == table.fine_step_rad and small.range_rad == table.range_rad


def test_banks_taken_from_the_table_templates(table_parts, banks, scenes, exhaustive):
    """A step's bank taken from the table's finer templates is the bank rendered for it: the
    same templates, the same detections, the same OpenCV timing set-up; a step whose angles are
    off the grid gives None (it is rendered)."""
    _, fine, _, _ = table_parts
    images = scenes[0][:20]
    for s in STEPS_DEG:
        sub, ref = bank_for_step(fine, math.radians(s)), banks[s]
        assert sub.num_templates == ref.num_templates and sub.step_rad == ref.step_rad
        np.testing.assert_allclose(np.asarray(sub.angles), np.asarray(ref.angles), atol=1e-6)
        np.testing.assert_allclose(np.asarray(sub.templates), np.asarray(ref.templates), atol=1e-5)
        assert sub.masks.shape == ref.masks.shape
        a, b = exhaustive(sub, images), exhaustive(ref, images)
        np.testing.assert_allclose(np.asarray(a.pose), np.asarray(b.pose), atol=1e-5)
    assert bank_for_step(fine, math.radians(1.5)) is None  # 1.5 deg is off the 1 deg grid
    timed = measure_runtime(
        TASK,
        STEPS_DEG,
        np.asarray(images[:2]),
        backends=("opencv",),
        repeats=1,
        num_threads=1,
        banks=functools.partial(bank_for_step, fine),
    )
    assert timed["num_templates"] == [banks[s].num_templates for s in STEPS_DEG]
    assert all(t > 0 for t in timed["opencv_s"])


def test_vision_table_matches_direct_matcher(scenes, detections, table):
    _, poses = scenes
    np.testing.assert_array_equal(np.asarray(table.truth), np.asarray(poses))
    assert table.scores.shape == (NUM_SCENES, table.fine_angles.shape[0])
    for s in STEPS_DEG:
        direct = _stats(pose_errors(detections[s].pose, poses), s)
        tab = _stats(errors_for_step(table, math.radians(s)), s)
        assert tab["gross_rate"] == direct["gross_rate"]
        assert abs(tab["std_theta_rad"] / direct["std_theta_rad"] - 1) < 0.1
        assert abs(tab["std_x_m"] / direct["std_x_m"] - 1) < 0.1
        unrefined = _stats(errors_for_step(table, math.radians(s), refine=False), s)
        direct_t = _stats(pose_errors(detections[s].pose_template, poses), s)
        assert abs(unrefined["std_theta_rad"] / direct_t["std_theta_rad"] - 1) < 0.1


def test_errors_for_step_traces_once_and_vmaps(table):
    traces = []

    def std_theta(step):
        traces.append(1)
        return jnp.std(errors_for_step(table, step, refine=False)[:, 2])

    f = jax.jit(std_theta)
    a, b = f(jnp.float32(math.radians(3.0))), f(jnp.float32(math.radians(7.0)))
    assert len(traces) == 1 and float(a) < float(b)
    steps = np.array([2.0, 4.0, 8.0, 12.0])
    many = np.asarray(jax.vmap(std_theta)(jnp.radians(jnp.asarray(steps))))
    assert np.all(np.diff(many) > 0) and np.all(np.isfinite(many))
    np.testing.assert_allclose(many, np.radians(steps) / math.sqrt(12), rtol=0.3)
    refined = jax.vmap(lambda s: jnp.std(errors_for_step(table, s)[:, 2]))(jnp.radians(steps))
    assert np.all(np.asarray(refined) < many)


def test_template_counts_and_runtime_model():
    for step in (0.5, 1.0, 2.5, 7.0, 10.0, 17.0):
        for rng in (360.0, 60.0, 45.0):
            n = len(template_angles(math.radians(step), math.radians(rng)))
            assert int(num_templates_for_step(math.radians(step), math.radians(rng))) == n
            if rng == 360.0:
                assert n == math.ceil(360.0 / step - 1e-9)
    model = fit_runtime_model([36, 90, 360], [0.001 + 2e-5 * n for n in (36, 90, 360)])
    assert abs(float(model.intercept_s) - 0.001) < 1e-7
    concave = fit_runtime_model([10, 20, 40], [0.001, 0.004, 0.009])  # line would cross 0 at N>0
    assert float(concave.intercept_s) == 0.0 and float(predict_runtime_s(concave, 1)) > 0
    # Noisy timings that fall with N: the best line with a non-negative slope is flat at their
    # mean (clamping the free fit's negative slope alone would keep its too-high intercept).
    falling = fit_runtime_model([10, 20, 40], [0.005, 0.004, 0.0035])
    assert float(falling.per_template_s) == 0.0
    assert abs(float(falling.intercept_s) - 0.0125 / 3) < 1e-8
    with pytest.raises(ValueError, match="finite"):
        fit_runtime_model([10, 20], [0.001, float("nan")])
    pred = jax.jit(predict_runtime_s)(model, num_templates_for_step(jnp.radians(1.0), 2 * math.pi))
    assert abs(float(pred) - (0.001 + 2e-5 * 360)) < 1e-7


# ---------------------------------------------------------------------------------------------
# Calibration and CLI entry points


def _look_at(base: VisionSpec, tilt_x, tilt_y, yaw, dist_m) -> VisionSpec:
    s = dataclasses.replace(
        base, camera_tilt_x_deg=tilt_x, camera_tilt_y_deg=tilt_y, camera_yaw_deg=yaw
    )
    _, r, _ = matrices_from_spec(s)
    c = -dist_m * r[2]  # on the optical axis through the table origin
    return dataclasses.replace(
        s, camera_x_mm=c[0] * 1e3, camera_y_mm=c[1] * 1e3, camera_height_mm=c[2] * 1e3
    )


def test_calibration_recovers_the_rendering_camera(tmp_path):
    truth = VisionSpec(
        fx_px=1100.0,
        fy_px=1090.0,
        cx_px=322.0,
        cy_px=236.0,
        camera_x_mm=3.0,
        camera_y_mm=-2.0,
        camera_height_mm=320.0,
        camera_tilt_x_deg=2.0,
        camera_tilt_y_deg=-1.5,
        camera_yaw_deg=4.0,
    )
    views = [truth] + [
        _look_at(truth, *v)
        for v in [
            (25, 0, 10, 0.33),
            (-25, 5, -10, 0.35),
            (5, 25, 30, 0.33),
            (-10, -25, -20, 0.32),
            (18, 18, 0, 0.36),
        ]
    ]
    render = jax.jit(lambda c: render_checkerboard(c, board_cols=7, board_rows=5, square_m=0.015))
    paths = []
    for i, v in enumerate(views):
        img = np.asarray(render(camera_from_spec(v, check=False)))
        paths.append(tmp_path / f"board{i}.png")
        cv2.imwrite(str(paths[-1]), np.round(img * 255).astype(np.uint8))
    out = tmp_path / "camera.toml"
    keys = calibrate_cli(paths, board_cols=7, board_rows=5, square_mm=15.0, out_path=out)
    assert keys["num_images"] == 6 and keys["rms_reprojection_px"] < 0.3
    got = load_task(out).vision
    assert abs(got.fx_px / truth.fx_px - 1) < 0.005 and abs(got.fy_px / truth.fy_px - 1) < 0.005
    assert abs(got.cx_px - truth.cx_px) < 2 and abs(got.cy_px - truth.cy_px) < 2
    for name in ("camera_x_mm", "camera_y_mm", "camera_height_mm"):
        assert abs(getattr(got, name) - getattr(truth, name)) < 1.0, name
    for name in ("camera_tilt_x_deg", "camera_tilt_y_deg", "camera_yaw_deg"):
        assert abs(getattr(got, name) - getattr(truth, name)) < 0.3, name
    with pytest.raises(ValueError, match="asymmetric"):
        calibrate_cli(paths, board_cols=6, board_rows=6, square_mm=15.0, out_path=out)


def test_locate_report_finds_the_part_in_a_photo(tmp_path, banks):
    pose = jnp.array([[1.5e-3, 2.5e-3, math.radians(-12.0)]])
    img, _ = render(jax.random.key(3), TASK, 1, poses=pose)
    path = tmp_path / "photo.png"
    cv2.imwrite(str(path), np.round(np.asarray(img[0]) * 255).astype(np.uint8))
    res = locate_report(str(path), TASK, tmp_path / "out")
    assert res["verdict"] == "found" and res["margin"] is None  # no alternative in +-30 deg
    assert abs(res["pose"]["x_mm"] - 1.5) < 0.5 and abs(res["pose"]["y_mm"] - 2.5) < 0.5
    assert abs(res["pose"]["theta_deg"] + 12.0) < 1.5
    saved = json.loads((tmp_path / "out" / "photo_locate.json").read_text())
    assert saved["pose"] == res["pose"]
    overlay = cv2.imread(str(tmp_path / "out" / "photo_locate.png"))
    assert overlay is not None and np.any(overlay[..., 2] > overlay[..., 1] + 100)  # red outline
    with pytest.raises(ValueError, match="camera"):
        big = tmp_path / "big.png"
        cv2.imwrite(str(big), np.zeros((50, 60), np.uint8))
        locate_report(str(big), TASK, tmp_path / "out")


@pytest.mark.slow
def test_vision_report_writes_fig3_and_tables(tmp_path):
    from mjxgrip.vision import vision_report

    task = TaskSpec(
        vision=small_vision(num_scenes=60, error_steps_deg=(5.0, 10.0), runtime_images=4)
    )
    rep = vision_report(task, tmp_path, progress=False)
    for f in rep["files"]:
        assert (tmp_path / f).is_file()
    rows = rep["rows"]
    assert [r["num_templates"] for r in rows] == [13, 7]
    assert rows[0]["std_theta_deg"] < rows[1]["std_theta_deg"]
    assert rows[0]["runtime_jax_ms"] > 0 and rows[0]["runtime_opencv_ms"] > 0
    with np.load(tmp_path / "vision_samples.npz") as samples:
        assert samples["errors"].shape == (2, 60, 3)
    assert rep["fast_vs_exhaustive"]["same_pose_fraction"] >= 0.98


# ---------------------------------------------------------------------------------------------
# `locate` verdict and symmetry verification, on images of an independent renderer (OpenCV
# polygon fill of the projected outline on value-noise textures, noise, JPEG)

LOC_SETS = [
    "vision.image_width_px=160",
    "vision.image_height_px=120",
    "vision.fx_px=500.0",
    "vision.fy_px=500.0",
    "vision.cx_px=79.5",
    "vision.cy_px=59.5",
    "vision.pose_x_mm=6.0",
    "vision.pose_y_mm=6.0",
    "vision.theta_step_deg=10.0",  # the default step, all orientations: flips are possible
    "vision.verdict_num_images=32",
    "vision.batch_size=32",
]
LOC = load_task(None, LOC_SETS)
NUM_LOC = 24


@pytest.fixture(scope="module")
def loc_bank():
    return build_template_bank(LOC)


@pytest.fixture(scope="module")
def loc_parts(loc_bank):
    from independent_images import part_images

    images, poses = part_images(11, LOC, NUM_LOC)
    det = locate_poses(LOC, images, bank=loc_bank)  # calibrates the verdict once
    err = np.asarray(pose_errors(det.pose, jnp.asarray(poses, jnp.float32)))
    return images, poses, det, err


def test_loc_task_is_periodic_at_the_default_step():
    assert LOC.vision.theta_step_deg == 10.0 and LOC.vision.theta_range_deg == 360.0
    assert LOC.vision.symmetry_deg == (180.0,)


def test_independent_part_images_are_found_without_flips(loc_parts):
    _, _, det, err = loc_parts
    pos_mm = np.linalg.norm(err[:, :2], axis=1) * 1e3
    ang = np.degrees(np.abs(err[:, 2]))
    assert np.all(ang < 90.0), f"180 deg flips: {np.sum(ang >= 90.0)} of {len(ang)}"
    correct = (pos_mm < 2.0) & (ang < 10.0)
    assert correct.all()
    assert np.median(pos_mm) < 0.3 and np.median(ang) < 1.0  # the verified fine angle
    verdicts = np.asarray(det.verdict)
    assert np.all(verdicts[correct] == FOUND), verdicts


def test_independent_part_free_images_are_not_found(loc_bank, loc_parts):
    from independent_images import empty_images

    images, kinds = empty_images(12, LOC, NUM_LOC)
    assert set(kinds) == {"texture", "grey", "noise"}
    det = locate_poses(LOC, images, bank=loc_bank)
    assert np.all(np.asarray(det.verdict) == NOT_FOUND), np.asarray(det.verdict)
    # the rejected scores sit well below those of the parts
    assert np.max(np.asarray(det.score)) < np.min(np.asarray(loc_parts[2].score))


def test_verification_undoes_a_180_degree_flip(loc_bank, loc_parts):
    """Hand the verifier the flipped angle: it reports the true orientation and says so."""
    images, poses, _, _ = loc_parts
    fine = verify_bank(LOC)
    flipped = jnp.asarray(poses[:4, 2] + math.pi, jnp.float32)
    ver = jax.jit(
        lambda f, x, th: verify_poses(
            f, x, th, window_rad=math.radians(5.0), alternatives_rad=(math.pi,)
        )
    )(fine, jnp.asarray(images[:4]), flipped)
    err = np.asarray(pose_errors(ver.pose, jnp.asarray(poses[:4], jnp.float32)))
    assert np.all(np.degrees(np.abs(err[:, 2])) < 2.0)
    assert np.all(np.asarray(ver.flipped))
    assert np.all(np.asarray(ver.margin) > 0) and np.all(np.isfinite(np.asarray(ver.alt_score)))


def test_decide_verdict_orders_the_tests():
    score = jnp.array([0.1, 0.5, 0.5, 0.5])
    margin = jnp.array([0.5, 0.01, 0.2, jnp.inf])
    got = np.asarray(decide_verdict(score, margin, jnp.float32(0.3), jnp.float32(0.05)))
    assert got.tolist() == [NOT_FOUND, AMBIGUOUS, FOUND, FOUND]
    assert [VERDICTS[i] for i in got] == ["not_found", "ambiguous", "found", "found"]


def test_score_threshold_is_the_gumbel_quantile():
    rng = np.random.default_rng(0)
    mu, beta = 0.3, 0.02
    x = rng.gumbel(mu, beta, 20000)
    th = thresholds_from_scores(
        {"texture": x, "grey": x[:100] - 0.2},
        np.full(100, 0.9),
        np.full(100, 0.2),
        false_alarm=1e-3,
        margin_fraction=0.25,
    )
    exact = mu - beta * math.log(-math.log(1.0 - 1e-3))
    assert abs(th.score_min - max(exact, x.max())) < 0.1 * beta * 7
    assert th.margin_min == pytest.approx(0.05)
    assert th.summary()["separable"]


def test_part_free_images_are_part_free_and_varied():
    imgs = np.asarray(jax.jit(part_free_images, static_argnums=(1, 2))(KEY, LOC, 8))
    assert imgs.shape == (8, 120, 160) and imgs.dtype == np.float32
    assert imgs.min() >= 0.0 and imgs.max() <= 1.0
    std = imgs.std(axis=(1, 2))
    assert std[2] < 0.05 < std[0]  # grey vs texture (kinds texture, texture, grey, noise)


def _write_u8(path, img):
    cv2.imwrite(str(path), np.round(np.asarray(img) * 255).astype(np.uint8))
    return str(path)


def test_cli_locate_verdicts_and_exit_codes(tmp_path, loc_parts, capsys):
    from independent_images import empty_images

    from mjxgrip.cli import EXIT_NOT_FOUND, main

    images, poses, _, _ = loc_parts
    part = _write_u8(tmp_path / "part.png", images[0])
    empty = _write_u8(tmp_path / "empty.png", empty_images(13, LOC, 1)[0][0])
    sets = [a for s in LOC_SETS for a in ("--set", s)]
    out = str(tmp_path / "out")
    assert main(["locate", part, *sets, "--out", out, "--quiet"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["verdict"] == "found" and res["score"] > res["thresholds"]["score_min"]
    assert abs(res["pose"]["x_mm"] - 1e3 * poses[0, 0]) < 1.0
    assert main(["locate", empty, *sets, "--out", out, "--quiet"]) == EXIT_NOT_FOUND
    res = json.loads(capsys.readouterr().out)
    assert res["verdict"] == "not_found"
    assert (
        json.loads((tmp_path / "out" / "empty_locate.json").read_text())["verdict"] == "not_found"
    )


def test_cli_locate_bad_inputs_say_what_is_wrong(tmp_path, capsys):
    from mjxgrip.cli import main

    sets = [a for s in LOC_SETS for a in ("--set", s)]
    garbage = tmp_path / "notes.png"
    garbage.write_bytes(b"this is not a PNG")
    small = _write_u8(tmp_path / "small.png", np.zeros((50, 60), np.float32))
    cases = [
        (str(tmp_path), "is a directory"),
        (str(tmp_path / "missing.png"), "image not found"),
        (str(garbage), "could not be decoded"),
        (small, r"60x50 \(WxH\) but the camera .* is 160x120"),
    ]
    for path, msg in cases:
        assert main(["locate", path, *sets, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert re.search(msg, err), err
        assert "mjxgrip locate: error:" in err
