"""Template bank: the part rendered from its mesh at each template angle, with masks, and the
static matcher layout (template size, search window, FFT sizes, pyramid sizes).

Template angles for a rotation step d (radians) over a range R:
  * R = 2 pi (periodic): k d for k = 0 .. N - 1 with N = ceil(2 pi / d);
  * R < 2 pi: k d for integer k with |k d| <= R / 2 + d / 2, i.e. N = 2 floor(R / (2 d) + 1/2) + 1,
    so every angle of [-R/2, R/2] has a template within d / 2.

The reference point of a template is the image of the point (0, 0, z_ref) of the part frame (on
its rotation axis); z_ref is the length-weighted mean height of the silhouette edges seen by the
camera, so a matched reference pixel back-projects onto the plane z = z_ref to the part's (x, y).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from mjxgrip.config import ConfigError, TaskSpec
from mjxgrip.kernels.ncc import NCCTemplates, next_fast_len, prepare_templates
from mjxgrip.kernels.pyramid import pyr_down_levels
from mjxgrip.vision.camera import Camera, camera_from_spec, matrices_from_spec
from mjxgrip.vision.render import (
    blur,
    light_position_from_spec,
    part_coverage,
    part_geometry,
    part_geometry_np,
    scene_layout,
)

__all__ = [
    "MatchLayout",
    "TemplateBank",
    "match_layout",
    "template_angles",
    "num_templates_for_step",
    "is_periodic",
    "build_template_bank",
    "take_templates",
    "bank_for_step",
]

_TWO_PI = 2.0 * math.pi
# A step that divides the range up to this fraction of a step counts as dividing it exactly
# (float32 traced steps: 2 pi / radians(2.5) = 144.00001).
COUNT_TOL = 1e-4


def is_periodic(range_rad: float) -> bool:
    """True when the angle range covers all orientations."""
    return range_rad >= _TWO_PI - 1e-9


def template_angles(theta_step_rad: float, range_rad: float) -> np.ndarray:
    """Template angles (N,) float64 in radians for a step and range (see the module docstring)."""
    if not (theta_step_rad > 0 and math.isfinite(theta_step_rad)):
        raise ValueError(f"theta_step_rad = {theta_step_rad!r} must be a positive number")
    if is_periodic(range_rad):
        n = int(math.ceil(_TWO_PI / theta_step_rad - COUNT_TOL))
        return np.arange(n) * theta_step_rad
    k = int(math.floor(range_rad / (2 * theta_step_rad) + 0.5 + COUNT_TOL))
    return np.arange(-k, k + 1) * theta_step_rad


def num_templates_for_step(theta_step_rad: jax.Array, range_rad: float) -> jax.Array:
    """Number of templates (float32, jnp; traceable in `theta_step_rad`) for a step and range."""
    step = jnp.asarray(theta_step_rad, jnp.float32)
    if is_periodic(range_rad):
        return jnp.ceil(_TWO_PI / step - COUNT_TOL)
    return 2.0 * jnp.floor(range_rad / (2.0 * step) + 0.5 + COUNT_TOL) + 1.0


@dataclasses.dataclass(frozen=True)
class MatchLayout:
    """Static matcher geometry in pixels (host-side numbers; hashable).

    Positions are template top-left pixels; a match at top-left p has its reference point at
    pixel p + ref_offset. The search crop is image[v0 : v0 + crop[0], u0 : u0 + crop[1]].
    """

    template_size: int
    ref_offset: tuple[float, float]  # (u, v)
    ref_height_m: float
    disc_radius_px: float
    crop_origin: tuple[int, int]  # (u0, v0)
    crop: tuple[int, int]  # (h, w)
    out: tuple[int, int]  # (h, w) positions searched
    fft: tuple[int, int]
    levels: int
    coarse_template_size: int
    coarse_crop: tuple[int, int]
    coarse_out: tuple[int, int]
    coarse_fft: tuple[int, int]


def _down_size(n: int, levels: int) -> int:
    for _ in range(levels):
        n = (n + 1) // 2
    return n


def _ref_height(task: TaskSpec) -> float:
    """Length-weighted mean height of the silhouette edges of the part at the nominal pose."""
    g = part_geometry_np(task.part)
    k, r, t = matrices_from_spec(task.vision)
    c = -r.T @ t
    total, acc = 0.0, 0.0
    for th in np.linspace(0, _TWO_PI, 24, endpoint=False):
        rot = np.array(
            [[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]]
        )
        for p in range(g["vertices"].shape[0]):
            v = g["vertices"][p] @ rot.T
            n = g["normals"][p] @ rot.T
            front = n @ c - g["offsets"][p] > 0
            e, ef, ok = g["edges"][p], g["edge_faces"][p], g["edge_valid"][p]
            sil = ok & (front[ef[:, 0]] != front[ef[:, 1]])
            pc = v @ r.T + t
            uv = (pc @ k.T)[:, :2] / pc[:, 2:3]
            length = np.linalg.norm(uv[e[:, 1]] - uv[e[:, 0]], axis=1) * sil
            zmid = 0.5 * (v[e[:, 0], 2] + v[e[:, 1], 2])
            acc += float(np.sum(length * zmid))
            total += float(np.sum(length))
    return acc / max(total, 1e-12)


@functools.lru_cache(maxsize=32)
def match_layout(task: TaskSpec) -> MatchLayout:
    """The static matcher layout of a task (raises `ConfigError` if the search does not fit)."""
    spec = task.vision
    scene_layout(task)  # camera / light checks
    g = part_geometry_np(task.part)
    k, r, t = matrices_from_spec(spec)
    z_ref = _ref_height(task)

    def proj(p):
        pc = np.asarray(p, float) @ r.T + t
        return (pc @ k.T)[..., :2] / pc[..., 2:3]

    ref0 = proj([0.0, 0.0, z_ref])
    # template radius: farthest silhouette point from the reference over all angles, nominal pose
    ang = np.linspace(0, _TWO_PI, 72, endpoint=False)
    verts = g["vertices"].reshape(-1, 3)
    rmax = 0.0
    for th in ang:
        rot = np.array(
            [[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]]
        )
        uv = proj(verts @ rot.T)
        rmax = max(rmax, float(np.max(np.linalg.norm(uv - ref0, axis=1))))
    disc = rmax + spec.template_margin_px + 1.0
    half = int(math.ceil(disc + 3.0 * spec.blur_sigma_px)) + 1
    ts = 2 * half + 1
    origin0 = np.floor(ref0) - half
    ref_offset = ref0 - origin0
    corners = np.array(
        [
            [sx * spec.pose_x_mm * 1e-3, sy * spec.pose_y_mm * 1e-3, z_ref]
            for sx in (-1, 1)
            for sy in (-1, 1)
        ]
    )
    ref_px = proj(corners)
    lo = ref_px.min(axis=0) - spec.search_margin_px - ref_offset
    hi = ref_px.max(axis=0) + spec.search_margin_px - ref_offset
    step = 2**spec.pyramid_levels
    u0 = int(math.floor(lo[0] / step) * step)
    v0 = int(math.floor(lo[1] / step) * step)
    cw = int(math.ceil(hi[0])) - u0 + ts
    ch = int(math.ceil(hi[1])) - v0 + ts
    cw = int(math.ceil(cw / step) * step)
    ch = int(math.ceil(ch / step) * step)
    w, h = spec.image_width_px, spec.image_height_px
    if u0 < 0 or v0 < 0 or u0 + cw > w or v0 + ch > h:
        raise ConfigError(
            f"vision: the search window (pixels u {u0}..{u0 + cw}, v {v0}..{v0 + ch}: the pose "
            f"range +-{spec.pose_x_mm:g} x +-{spec.pose_y_mm:g} mm plus a {ts} px template) does "
            f"not fit the {w}x{h} image; reduce vision.pose_x_mm / pose_y_mm or centre the camera"
        )
    cts = _down_size(ts, spec.pyramid_levels)
    cch, ccw = ch // step, cw // step
    if spec.pyramid_levels and (cch < cts or ccw < cts):
        raise ConfigError(
            f"vision.pyramid_levels = {spec.pyramid_levels} is too deep for the window"
        )
    return MatchLayout(
        template_size=ts,
        ref_offset=(float(ref_offset[0]), float(ref_offset[1])),
        ref_height_m=float(z_ref),
        disc_radius_px=float(disc),
        crop_origin=(u0, v0),
        crop=(ch, cw),
        out=(ch - ts + 1, cw - ts + 1),
        fft=(next_fast_len(ch), next_fast_len(cw)),
        levels=spec.pyramid_levels,
        coarse_template_size=cts,
        coarse_crop=(cch, ccw),
        coarse_out=(cch - cts + 1, ccw - cts + 1),
        coarse_fft=(next_fast_len(cch), next_fast_len(ccw)),
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TemplateBank:
    """Templates of the part at each angle, ready for matching.

    Attributes:
      angles: (N,) float32 template angles, radians.
      templates: (N, S, S) float32 rendered templates (part at `part_intensity` on
        `background_mean`, blurred like the scenes).
      coverage: (N, S, S) float32 silhouette coverage in [0, 1].
      masks: (Nm, S, S) float32 binary match masks (Nm = 1: one shared mask).
      prep: the templates transformed for `ncc_fft` at the full-resolution FFT size.
      coarse_templates, coarse_masks, coarse_prep: the same at pyramid level `layout.levels`
        (None without a pyramid).
      camera: the camera.
      layout: the static `MatchLayout`; step_rad, range_rad: static.
    """

    angles: jax.Array
    templates: jax.Array
    coverage: jax.Array
    masks: jax.Array
    prep: NCCTemplates
    coarse_templates: jax.Array | None
    coarse_masks: jax.Array | None
    coarse_prep: NCCTemplates | None
    camera: Camera
    layout: MatchLayout = dataclasses.field(metadata=dict(static=True))
    step_rad: float = dataclasses.field(metadata=dict(static=True))
    range_rad: float = dataclasses.field(metadata=dict(static=True))

    @property
    def num_templates(self) -> int:
        return self.angles.shape[0]

    @property
    def periodic(self) -> bool:
        return is_periodic(self.range_rad)


def _render_templates(task: TaskSpec, angles: jax.Array, layout: MatchLayout):
    spec = task.vision
    geom = part_geometry(task.part)
    camera = camera_from_spec(spec, check=False)
    ts = layout.template_size
    k, r, t = matrices_from_spec(spec)
    pc = np.array([0.0, 0.0, layout.ref_height_m]) @ r.T + t
    ref0 = (pc @ k.T)[:2] / pc[2]
    origin = jnp.asarray(np.round(ref0 - np.asarray(layout.ref_offset)), jnp.float32)

    def one(theta):
        pose = jnp.stack([jnp.zeros_like(theta), jnp.zeros_like(theta), theta])
        cov = part_coverage(geom, camera, pose, origin, (ts, ts))
        img = spec.background_mean + (spec.part_intensity - spec.background_mean) * cov
        return blur(img, spec.blur_sigma_px, int(math.ceil(3 * spec.blur_sigma_px))), cov

    return jax.vmap(one)(angles)


def _masks(task: TaskSpec, coverage: jax.Array, layout: MatchLayout) -> jax.Array | None:
    spec = task.vision
    ts = layout.template_size
    if spec.mask == "full":
        return None
    if spec.mask == "disc":
        c = np.arange(ts) - np.asarray(layout.ref_offset)[:, None]
        d2 = c[0][None, :] ** 2 + c[1][:, None] ** 2
        return jnp.asarray(d2 <= layout.disc_radius_px**2, jnp.float32)[None]
    m = spec.template_margin_px
    inside = (coverage > 0.02).astype(jnp.float32)
    return jax.lax.reduce_window(
        inside, 0.0, jax.lax.max, (1, 2 * m + 1, 2 * m + 1), (1, 1, 1), "SAME"
    )


@functools.partial(jax.jit, static_argnums=(0, 2))
def _bank_arrays(task: TaskSpec, angles: jax.Array, layout: MatchLayout) -> dict:
    """All array members of a bank, in one compiled function (one compile per template count)."""
    templates, coverage = _render_templates(task, angles, layout)
    masks = _masks(task, coverage, layout)
    prep = prepare_templates(templates, masks=masks, fft_shape=layout.fft)
    ts = layout.template_size
    masks_arr = jnp.ones((1, ts, ts), jnp.float32) if masks is None else masks
    coarse_t = coarse_m = coarse_prep = None
    if layout.levels > 0:
        coarse_t = pyr_down_levels(templates, layout.levels)
        coarse_m = (pyr_down_levels(masks_arr, layout.levels) > 0.5).astype(jnp.float32)
        coarse_prep = prepare_templates(
            coarse_t, masks=None if masks is None else coarse_m, fft_shape=layout.coarse_fft
        )
    return dict(
        angles=angles,
        templates=templates,
        coverage=coverage,
        masks=masks_arr,
        prep=prep,
        coarse_templates=coarse_t,
        coarse_masks=coarse_m,
        coarse_prep=coarse_prep,
    )


def build_template_bank(
    task: TaskSpec, *, theta_step_rad: float | None = None, angles=None
) -> TemplateBank:
    """Render the template bank of a task for a rotation step (host-level, not traceable).

    Args:
      task: the task (camera, part, matcher settings).
      theta_step_rad: the rotation step; default `task.vision.theta_step_deg`.
      angles: explicit template angles (N,) in radians instead of the step's (e.g. a fine grid);
        their spacing is then taken as the step.

    Returns:
      The `TemplateBank`.
    """
    spec = task.vision
    layout = match_layout(task)
    range_rad = math.radians(spec.theta_range_deg)
    if angles is None:
        step = (
            math.radians(spec.theta_step_deg) if theta_step_rad is None else float(theta_step_rad)
        )
        angles = template_angles(step, range_rad)
    else:
        angles = np.asarray(angles, np.float64)
        if angles.ndim != 1 or len(angles) == 0:
            raise ValueError(f"angles must be a non-empty 1-D array, got shape {angles.shape}")
        step = float(np.median(np.diff(angles))) if len(angles) > 1 else _TWO_PI
    arrays = _bank_arrays(task, jnp.asarray(angles, jnp.float32), layout)
    return TemplateBank(
        **arrays,
        camera=camera_from_spec(spec, check=False),
        layout=layout,
        step_rad=float(step),
        range_rad=float(range_rad),
    )


def light_position(task: TaskSpec) -> np.ndarray:
    """The point light's position (3,) in metres (host-side)."""
    return light_position_from_spec(task.vision)


def take_templates(bank: TemplateBank, index, *, step_rad: float) -> TemplateBank:
    """The templates `index` (M,) of `bank` as the bank of rotation step `step_rad` (host-level).

    What `build_template_bank` gives for those angles, without rendering or compiling: every
    template is rendered on its own, so a subset of a bank is the bank of the subset's angles.
    A shared mask stays shared.
    """
    idx = np.asarray(index, np.int32)
    n = bank.num_templates

    def rows(x):  # gathered on the host: no compile per shape
        return jnp.asarray(np.asarray(x)[idx])

    def take(x):  # per-template arrays; a shared mask (1 of n > 1) is kept
        return x if x is None or (x.shape[0] == 1 < n) else rows(x)

    def take_prep(prep):
        if prep is None:
            return None
        return dataclasses.replace(
            prep,
            spectra=rows(prep.spectra),
            norms=rows(prep.norms),
            mask_spectra=take(prep.mask_spectra),
            counts=take(prep.counts),
        )

    return dataclasses.replace(
        bank,
        angles=rows(bank.angles),
        templates=rows(bank.templates),
        coverage=rows(bank.coverage),
        masks=take(bank.masks),
        prep=take_prep(bank.prep),
        coarse_templates=take(bank.coarse_templates),
        coarse_masks=take(bank.coarse_masks),
        coarse_prep=take_prep(bank.coarse_prep),
        step_rad=float(step_rad),
    )


def bank_for_step(fine: TemplateBank, theta_step_rad: float) -> TemplateBank | None:
    """The bank of a rotation step taken from a bank on a finer angle grid (the vision table's),
    or None where some template angle of the step is not on that grid (to 1e-5 rad)."""
    target = template_angles(float(theta_step_rad), fine.range_rad)
    have = np.asarray(fine.angles, np.float64)
    diff = target[:, None] - have[None, :]
    if fine.periodic:
        diff = (diff + math.pi) % _TWO_PI - math.pi
    idx = np.argmin(np.abs(diff), axis=1)
    if np.max(np.abs(diff[np.arange(len(target)), idx])) > 1e-5:
        return None
    return take_templates(fine, idx, step_rad=theta_step_rad)
