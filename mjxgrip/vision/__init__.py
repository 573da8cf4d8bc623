"""Vision side of mjxgrip: camera, synthetic scenes, template bank, matcher, error model.

Images are float32 in [0, 1], shape (H, W) or (N, H, W) (row = v, column = u; pixel centres at
integer coordinates). Poses are (x_m, y_m, theta_rad) of the part frame on the table plane z = 0;
the world frame is the table frame (z up). Lengths in metres, angles in radians, times in seconds
(config keys carry mm / deg / px and are converted at the boundary).

Modules (private; this file is the public API):
  camera      pinhole camera from the config, pixel <-> table conversions
  render      JAX rasterizer: part silhouette, shadow, fractal texture, noise; checkerboards
  templates   template bank for a rotation step, static matcher layout
  match       FFT NCC matcher (exhaustive and pyramid), sub-pixel / sub-angle refinement, optax
  errors      error statistics, the optimizer's VisionTable, runtime models, error model
  opencv      the same matcher on OpenCV (all CPU cores), the baseline and runtime peer
  calibrate   checkerboard calibration (OpenCV)
  report      `mjxgrip vision`, `mjxgrip locate`, `mjxgrip calibrate` entry functions
"""

from mjxgrip.vision.calibrate import calibrate_cli, calibrate_from_images
from mjxgrip.vision.camera import (
    Camera,
    camera_from_matrices,
    camera_from_spec,
    camera_to_spec_keys,
    check_camera_sees,
    mm_per_px,
    pixel_to_table,
    project,
    table_to_pixel,
)
from mjxgrip.vision.errors import (
    RuntimeModel,
    VisionTable,
    build_vision_table,
    error_model,
    error_stats,
    errors_for_step,
    fit_runtime_model,
    pose_errors,
    predict_runtime_s,
    render_scene_set,
    runtime_model_from_dict,
    runtime_model_to_dict,
    table_from_inputs,
    table_inputs,
)
from mjxgrip.vision.match import (
    Detection,
    locate_poses,
    match_exhaustive,
    match_pyramid,
    match_templates,
    refine_poses,
)
from mjxgrip.vision.opencv import opencv_match
from mjxgrip.vision.render import (
    part_geometry,
    render_checkerboard,
    render_scenes,
    sample_poses,
)
from mjxgrip.vision.report import (
    locate_report,
    matcher_work,
    measure_runtime,
    read_image,
    vision_report,
)
from mjxgrip.vision.templates import (
    MatchLayout,
    TemplateBank,
    bank_for_step,
    build_template_bank,
    match_layout,
    num_templates_for_step,
    take_templates,
    template_angles,
)
from mjxgrip.vision.verdict import (
    VERDICTS,
    VerdictThresholds,
    calibrate_verdict,
    decide_verdict,
    part_free_images,
    verify_bank,
    verify_poses,
)

__all__ = [
    "Camera",
    "camera_from_matrices",
    "camera_from_spec",
    "camera_to_spec_keys",
    "check_camera_sees",
    "mm_per_px",
    "pixel_to_table",
    "project",
    "table_to_pixel",
    "part_geometry",
    "render_checkerboard",
    "render_scenes",
    "sample_poses",
    "MatchLayout",
    "TemplateBank",
    "build_template_bank",
    "match_layout",
    "num_templates_for_step",
    "template_angles",
    "Detection",
    "locate_poses",
    "match_exhaustive",
    "match_pyramid",
    "match_templates",
    "refine_poses",
    "RuntimeModel",
    "VisionTable",
    "build_vision_table",
    "table_inputs",
    "table_from_inputs",
    "take_templates",
    "bank_for_step",
    "error_model",
    "error_stats",
    "errors_for_step",
    "fit_runtime_model",
    "pose_errors",
    "predict_runtime_s",
    "render_scene_set",
    "runtime_model_from_dict",
    "runtime_model_to_dict",
    "opencv_match",
    "calibrate_cli",
    "calibrate_from_images",
    "locate_report",
    "read_image",
    "VERDICTS",
    "VerdictThresholds",
    "calibrate_verdict",
    "decide_verdict",
    "part_free_images",
    "verify_bank",
    "verify_poses",
    "matcher_work",
    "measure_runtime",
    "vision_report",
]
