"""Vision error model: matcher errors over many synthetic scenes per rotation quantization, the
`VisionTable` the joint optimizer evaluates at a traced rotation step, and runtime models.

Errors are (dx_m, dy_m, dtheta_rad) = estimate - truth (angles wrapped to [-pi, pi)). A sample is a
gross failure when |dtheta| > max(gross_angle, step) or |(dx, dy)| > gross_position; the stds and
percentiles are over the other samples, and the gross-failure rate is reported beside them.
"""

from __future__ import annotations

import dataclasses
import math
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from mjxgrip.config import TaskSpec
from mjxgrip.vision.match import (
    angle_peaks,
    check_images,
    match_exhaustive,
    match_templates,
    vertex3,
    wrap_angle,
)
from mjxgrip.vision.render import render_scenes
from mjxgrip.vision.templates import (
    COUNT_TOL,
    TemplateBank,
    build_template_bank,
    is_periodic,
    num_templates_for_step,
)

__all__ = [
    "pose_errors",
    "error_stats",
    "VisionTable",
    "build_vision_table",
    "table_inputs",
    "table_from_inputs",
    "table_peaks",
    "errors_for_step",
    "RuntimeModel",
    "fit_runtime_model",
    "predict_runtime_s",
    "runtime_model_to_dict",
    "runtime_model_from_dict",
    "num_templates_for_step",
    "render_scene_set",
    "error_model",
]


def pose_errors(estimate: jax.Array, truth: jax.Array) -> jax.Array:
    """(N, 3) errors [dx_m, dy_m, dtheta_rad] of estimated poses (N, 3) against the truth."""
    d = estimate - truth
    return jnp.concatenate([d[:, :2], wrap_angle(d[:, 2:3])], axis=1)


def error_stats(
    errors: jax.Array,
    theta_step_rad: float | jax.Array,
    *,
    gross_angle_rad: float,
    gross_position_m: float,
) -> dict[str, jax.Array]:
    """Summary statistics of pose errors (pure jnp; jit-able, `theta_step_rad` may be traced).

    Args:
      errors: (N, 3) [dx_m, dy_m, dtheta_rad].
      theta_step_rad: the rotation step (the gross angle threshold is at least the step).
      gross_angle_rad, gross_position_m: gross-failure thresholds.

    Returns:
      dict of scalars: std_x_m, std_y_m, std_theta_rad, mean_theta_rad, rms_position_m,
      p99_position_m, p99_abs_theta_rad, max_abs_theta_rad, gross_rate, num_samples.
    """
    dpos = jnp.linalg.norm(errors[:, :2], axis=1)
    dth = errors[:, 2]
    gross = (jnp.abs(dth) > jnp.maximum(gross_angle_rad, theta_step_rad)) | (
        dpos > gross_position_m
    )
    good = ~gross
    cnt = jnp.maximum(jnp.sum(good), 1)

    def mstd(x):
        m = jnp.sum(jnp.where(good, x, 0.0)) / cnt
        return jnp.sqrt(jnp.sum(jnp.where(good, (x - m) ** 2, 0.0)) / cnt), m

    sx, _ = mstd(errors[:, 0])
    sy, _ = mstd(errors[:, 1])
    st, mt = mstd(dth)
    nan = jnp.nan
    return {
        "std_x_m": sx,
        "std_y_m": sy,
        "std_theta_rad": st,
        "mean_theta_rad": mt,
        "rms_position_m": jnp.sqrt(jnp.sum(jnp.where(good, dpos**2, 0.0)) / cnt),
        "p99_position_m": jnp.nanpercentile(jnp.where(good, dpos, nan), 99.0),
        "p99_abs_theta_rad": jnp.nanpercentile(jnp.where(good, jnp.abs(dth), nan), 99.0),
        "max_abs_theta_rad": jnp.max(jnp.where(good, jnp.abs(dth), 0.0)),
        "gross_rate": jnp.mean(gross.astype(jnp.float32)),
        "num_samples": jnp.asarray(errors.shape[0], jnp.float32),
    }


# ---------------------------------------------------------------------------------------------
# Scenes in chunks


def render_scene_set(key: jax.Array, task: TaskSpec, num_scenes: int, *, chunk: int = 256):
    """Render num_scenes scenes in jitted chunks (same scenes as one `render_scenes` call).

    Returns:
      images (num_scenes, H, W) and poses (num_scenes, 3) as JAX arrays.
    """
    chunk = max(1, min(chunk, num_scenes))
    fn = jax.jit(lambda k, s: render_scenes(k, task, chunk, start_index=s))
    imgs, poses = [], []
    for start in range(0, num_scenes, chunk):
        i, p = fn(key, start)
        imgs.append(i)
        poses.append(p)
    return jnp.concatenate(imgs)[:num_scenes], jnp.concatenate(poses)[:num_scenes]


# ---------------------------------------------------------------------------------------------
# The optimizer's table


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class VisionTable:
    """Per scene and per fine template angle: the best NCC score and its sub-pixel position.

    Attributes:
      scores: (S, F) float32 best score of fine angle f in scene s.
      xy: (S, F, 2) float32 table position (m) of that peak.
      fine_angles: (F,) float32 fine angle grid, radians, ascending.
      truth: (S, 3) float32 ground-truth poses.
      fine_step_rad, range_rad, gross_angle_rad, gross_position_m: static.
    """

    scores: jax.Array
    xy: jax.Array
    fine_angles: jax.Array
    truth: jax.Array
    fine_step_rad: float = dataclasses.field(metadata=dict(static=True))
    range_rad: float = dataclasses.field(metadata=dict(static=True))
    gross_angle_rad: float = dataclasses.field(metadata=dict(static=True))
    gross_position_m: float = dataclasses.field(metadata=dict(static=True))

    @property
    def periodic(self) -> bool:
        return is_periodic(self.range_rad)


def _fine_grid(fine_step: float, range_rad: float, max_step: float) -> np.ndarray:
    if is_periodic(range_rad):
        n = int(round(2 * math.pi / fine_step))
        return np.arange(n) * (2 * math.pi / n)
    k = int(math.ceil((0.5 * range_rad + 0.5 * max_step) / fine_step + 1e-9))
    return np.arange(-k, k + 1) * fine_step


def table_peaks(bank, images: jax.Array, *, batch_size: int = 16) -> tuple[jax.Array, jax.Array]:
    """Per-angle peaks (S, N) and positions (S, N, 2) of all templates of `bank`, in chunks."""
    from mjxgrip.vision.match import chunked

    images = check_images(images, bank.camera.height, bank.camera.width)
    return chunked(lambda x: angle_peaks(bank, x), images, batch_size)


def table_inputs(
    key: jax.Array, task: TaskSpec, *, num_scenes: int, max_step_deg: float | None = None
) -> tuple[np.ndarray, TemplateBank, jax.Array, jax.Array]:
    """What the vision table is scored from: (fine angle grid (F,) float64, its template bank,
    scenes (S, H, W), their true poses (S, 3)). The bank renders in a thread beside the scenes,
    so that their compiles and device work overlap. Host-level. Arguments as
    `build_vision_table`."""
    spec = task.vision
    if max_step_deg is None:
        max_step_deg = max((*spec.error_steps_deg, spec.theta_step_deg))
    range_rad = math.radians(spec.theta_range_deg)
    grid = _fine_grid(math.radians(spec.table_step_deg), range_rad, math.radians(max_step_deg))
    with ThreadPoolExecutor(1, thread_name_prefix="mjxgrip-templates") as pool:
        bank = pool.submit(build_template_bank, task, angles=grid)
        images, truth = render_scene_set(key, task, num_scenes)
        return grid, bank.result(), images, truth


def table_from_inputs(
    task: TaskSpec, grid: np.ndarray, bank: TemplateBank, images: jax.Array, truth: jax.Array
) -> VisionTable:
    """Score `table_inputs`' scenes against its bank: the `VisionTable` (host-level)."""
    spec = task.vision
    fine_step = float(grid[1] - grid[0]) if len(grid) > 1 else 2 * math.pi
    peak_fn = jax.jit(lambda b, x: table_peaks(b, x, batch_size=spec.batch_size))
    scores, xy = peak_fn(bank, images)
    return VisionTable(
        scores=scores,
        xy=xy,
        fine_angles=jnp.asarray(grid, jnp.float32),
        truth=truth,
        fine_step_rad=fine_step,
        range_rad=math.radians(spec.theta_range_deg),
        gross_angle_rad=math.radians(spec.gross_angle_deg),
        gross_position_m=spec.gross_position_mm * 1e-3,
    )


def build_vision_table(
    key: jax.Array, task: TaskSpec, *, num_scenes: int, max_step_deg: float | None = None
) -> VisionTable:
    """Render scenes once and match them against templates on the fine angle grid.

    The grid has spacing `vision.table_step_deg` (adjusted to divide 360 for a periodic range)
    and, for a partial range, extends half of `max_step_deg` (default: the largest of
    `vision.error_steps_deg` and `vision.theta_step_deg`) beyond it, so that every template
    angle of a step up to max_step_deg has a fine entry. Host-level (renders, compiles):
    `table_from_inputs(task, *table_inputs(...))`.

    Args:
      key: PRNG key for the scenes.
      task: the task.
      num_scenes: number of scenes S.
      max_step_deg: the largest rotation step the table must serve.
    """
    inputs = table_inputs(key, task, num_scenes=num_scenes, max_step_deg=max_step_deg)
    return table_from_inputs(task, *inputs)


def _template_selection(table: VisionTable, step: jax.Array):
    """For the template angles k * step: which fine entries they use (mask (F,)), each entry's k,
    and a function k -> (fine index, exists)."""
    fine = table.fine_step_rad
    a = table.fine_angles.astype(jnp.float32)
    nf = a.shape[0]
    k = jnp.round(a / step)
    f_idx = jnp.arange(nf)
    if table.periodic:
        num = jnp.ceil(2 * jnp.pi / step - COUNT_TOL)

        def fine_of(kk):
            exists = (kk >= 0) & (kk < num)
            return jnp.mod(jnp.round(kk * step / fine), nf).astype(jnp.int32), exists

        def wrap_k(kk):
            return jnp.mod(kk, num)

    else:
        kmax = jnp.floor(table.range_rad / (2 * step) + 0.5 + COUNT_TOL)
        f0 = jnp.round(-a[0] / fine)

        def fine_of(kk):
            f = jnp.round(kk * step / fine) + f0
            exists = (jnp.abs(kk) <= kmax) & (f >= 0) & (f < nf)
            return jnp.clip(f, 0, nf - 1).astype(jnp.int32), exists

        def wrap_k(kk):
            return kk

    fk, exists = fine_of(k)
    selected = exists & (fk == f_idx)
    return selected, k, fine_of, wrap_k


def errors_for_step(
    table: VisionTable, theta_step_rad: jax.Array, *, refine: bool = True
) -> jax.Array:
    """Matcher errors of every table scene for a rotation step (pure jnp, static shapes).

    Selects the template angles k * step (each on its nearest fine-grid entry), takes the
    masked argmax over them, refines the angle with a 3-point parabola through the neighbouring
    template angles k +- 1, and reads the position at the chosen angle. jit- and vmap-able over
    a traced `theta_step_rad` (clamped to >= the fine step).

    Args:
      table: the `VisionTable`.
      theta_step_rad: scalar rotation step, radians.
      refine: apply the sub-angle parabola.

    Returns:
      (S, 3) errors [dx_m, dy_m, dtheta_rad].
    """
    step = jnp.maximum(jnp.asarray(theta_step_rad, jnp.float32), table.fine_step_rad)
    selected, kf, fine_of, wrap_k = _template_selection(table, step)
    a = table.fine_angles
    periodic = table.periodic

    def one(scores, xy, truth):
        f = jnp.argmax(jnp.where(selected, scores, -jnp.inf))
        k = kf[f]
        fm, em = fine_of(wrap_k(k - 1))
        fp, ep = fine_of(wrap_k(k + 1))
        th0 = a[f]
        hm = wrap_angle(th0 - a[fm]) if periodic else th0 - a[fm]
        hp = wrap_angle(a[fp] - th0) if periodic else a[fp] - th0
        ok = em & ep & (hm > 0) & (hp > 0) & (fm != f) & (fp != f)
        if refine:
            dth = jnp.where(
                ok,
                vertex3(
                    scores[fm],
                    scores[f],
                    scores[fp],
                    jnp.where(ok, hm, 1.0),
                    jnp.where(ok, hp, 1.0),
                ),
                0.0,
            )
        else:
            dth = 0.0
        est = jnp.concatenate([xy[f], (th0 + dth)[None]])
        d = est - truth
        return jnp.concatenate([d[:2], wrap_angle(d[2:3])])

    return jax.vmap(one)(table.scores, table.xy, table.truth)


# ---------------------------------------------------------------------------------------------
# Runtime models


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RuntimeModel:
    """runtime_s(N) = intercept_s + per_template_s * N (per image), fitted to measurements.

    Attributes:
      intercept_s, per_template_s: () float32.
      label: what was measured (e.g. "jax-pyramid@NVIDIA H100"); static.
    """

    intercept_s: jax.Array
    per_template_s: jax.Array
    label: str = dataclasses.field(default="", metadata=dict(static=True))


def fit_runtime_model(num_templates, runtime_s, *, label: str = "") -> RuntimeModel:
    """Least-squares line through measured (N, seconds per image) points (host-side), with a
    non-negative intercept and slope (non-negative least squares), so predictions are never
    negative: on a loaded machine an unconstrained fit of a few noisy timings can come out with
    a negative slope or intercept."""
    from scipy.optimize import nnls  # heavy: lazy

    n = np.asarray(num_templates, np.float64)
    t = np.asarray(runtime_s, np.float64)
    if n.shape != t.shape or n.ndim != 1 or n.size < 1:
        raise ValueError(f"need matching, non-empty N and runtime arrays, got {n.shape}, {t.shape}")
    if not (np.all(np.isfinite(n)) and np.all(np.isfinite(t))):
        raise ValueError("need finite N and runtime values")
    if n.size == 1 or np.ptp(n) == 0:  # one template count: a line through the origin
        icpt, slope = 0.0, float(np.mean(t / np.maximum(n, 1)))
    else:
        (icpt, slope), _ = nnls(np.stack([np.ones_like(n), n], -1), t)
    return RuntimeModel(
        intercept_s=jnp.asarray(max(float(icpt), 0.0), jnp.float32),
        per_template_s=jnp.asarray(max(float(slope), 0.0), jnp.float32),
        label=label,
    )


def predict_runtime_s(model: RuntimeModel, num_templates: jax.Array) -> jax.Array:
    """Predicted seconds per image for `num_templates` templates (jnp; traceable)."""
    return model.intercept_s + model.per_template_s * jnp.asarray(num_templates, jnp.float32)


def runtime_model_to_dict(model: RuntimeModel) -> dict:
    return {
        "intercept_s": float(model.intercept_s),
        "per_template_s": float(model.per_template_s),
        "label": model.label,
    }


def runtime_model_from_dict(d: dict) -> RuntimeModel:
    """Inverse of `runtime_model_to_dict` (e.g. from a vision report's JSON)."""
    # transfers of host values (an eager `jnp.asarray` compiles a program of its own on a GPU)
    return RuntimeModel(
        intercept_s=jax.device_put(np.float32(d["intercept_s"])),
        per_template_s=jax.device_put(np.float32(d["per_template_s"])),
        label=str(d.get("label", "")),
    )


# ---------------------------------------------------------------------------------------------
# The error model over quantizations


def error_model(
    key: jax.Array,
    task: TaskSpec,
    *,
    steps_deg=None,
    num_scenes: int | None = None,
    method: str = "task",
    images=None,
    poses=None,
    progress: bool = False,
) -> dict:
    """Matcher error statistics and samples for each rotation step, on shared scenes.

    Args:
      key: PRNG key for the scenes.
      task: the task.
      steps_deg: rotation steps (default `vision.error_steps_deg`).
      num_scenes: scenes (default `vision.num_scenes`).
      method: "task" (the task's matcher), "exhaustive" or "pyramid".
      images, poses: pre-rendered scenes instead of rendering.
      progress: show a tqdm bar.

    Returns:
      {"steps_deg": [...], "num_templates": [...], "stats": [dict per step, SI units],
       "stats_template": [the same before sub-angle refinement], "samples": [(S, 3) np arrays],
       "samples_template": [...], "poses": (S, 3) np}.
    """
    import dataclasses as dc

    spec = task.vision
    steps = list(spec.error_steps_deg if steps_deg is None else steps_deg)
    n = spec.num_scenes if num_scenes is None else num_scenes
    if images is None:
        images, poses = render_scene_set(key, task, n)
    if method == "exhaustive":
        task = dc.replace(task, vision=dc.replace(spec, pyramid_levels=0))
    elif method == "pyramid" and spec.pyramid_levels == 0:
        raise ValueError("error_model(method='pyramid') needs vision.pyramid_levels >= 1")
    elif method not in ("task", "pyramid", "exhaustive"):
        raise ValueError(f"method = {method!r}: choose 'task', 'pyramid' or 'exhaustive'")
    kw = dict(
        gross_angle_rad=math.radians(spec.gross_angle_deg),
        gross_position_m=spec.gross_position_mm * 1e-3,
    )
    matcher = jax.jit(lambda b, x: match_templates(task, b, x))
    out = {
        "steps_deg": [],
        "num_templates": [],
        "stats": [],
        "stats_template": [],
        "samples": [],
        "samples_template": [],
        "poses": np.asarray(poses),
    }
    it = steps
    if progress:
        from tqdm import tqdm  # heavy: lazy

        it = tqdm(steps, desc="error model", unit="step")
    for step_deg in it:
        step = math.radians(step_deg)
        bank = build_template_bank(task, theta_step_rad=step)
        det = matcher(bank, images)
        err = pose_errors(det.pose, poses)
        err_t = pose_errors(det.pose_template, poses)
        out["steps_deg"].append(float(step_deg))
        out["num_templates"].append(int(bank.num_templates))
        out["stats"].append({k: float(v) for k, v in error_stats(err, step, **kw).items()})
        out["stats_template"].append(
            {k: float(v) for k, v in error_stats(err_t, step, **kw).items()}
        )
        out["samples"].append(np.asarray(err))
        out["samples_template"].append(np.asarray(err_t))
    return out


def exhaustive_errors(task: TaskSpec, bank, images, poses) -> jax.Array:
    """Errors (S, 3) of the exhaustive matcher (convenience for tests and reports)."""
    det = match_exhaustive(bank, images, batch_size=task.vision.batch_size)
    return pose_errors(det.pose, poses)
