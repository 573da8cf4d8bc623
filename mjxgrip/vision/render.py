"""Synthetic scenes in pure JAX: the part's silhouette at one intensity, its shadow, a background
texture, noise; plus checkerboard images for calibration.

Images are float32 in [0, 1], shape (H, W) or (N, H, W) (row = v, column = u). Poses are
(x_m, y_m, theta_rad) of the part frame on the table plane (z = 0). The part is a union of convex
hulls; the silhouette of each hull, seen from a point (the camera or the light), is a convex
polygon bounded by the hull's silhouette edges (edges between a front- and a back-facing face).
A pixel's coverage is ``clip(0.5 - d, 0, 1)`` with d its signed distance (px) to that polygon:
one-pixel box-filter anti-aliasing, differentiable in the pose. Hulls are combined by summing
coverages (exact for hulls that only touch, as a convex decomposition's pieces do). The shadow is
the silhouette seen from the light, projected onto the table and then into the camera.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjxgrip.config import ConfigError, PartSpec, TaskSpec, VisionSpec
from mjxgrip.vision.camera import Camera, apply, camera_center, camera_from_spec, project

__all__ = [
    "PartGeometry",
    "part_geometry",
    "part_hulls",
    "sample_poses",
    "part_coverage",
    "shadow_coverage",
    "fractal_texture",
    "background_image",
    "render_scenes",
    "render_part_window",
    "render_checkerboard",
    "SceneLayout",
    "scene_layout",
]


# ---------------------------------------------------------------------------------------------
# Part geometry


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PartGeometry:
    """Convex hulls of the part, padded to common sizes (P hulls, V vertices, F faces, E edges).

    Attributes:
      vertices: (P, V, 3) metres, part frame (padding repeats a real vertex).
      normals: (P, F, 3) outward face normals; offsets: (P, F) with n . x = offset on the face.
      edges: (P, E, 2) int32 vertex indices; edge_faces: (P, E, 2) int32 adjacent faces.
      edge_valid: (P, E) bool (False for padding and for edges between coplanar faces).
      centroids: (P, 3) an interior point of each hull.
      radius_m, height_m: horizontal radius about the part origin and top height (static).
    """

    vertices: jax.Array
    normals: jax.Array
    offsets: jax.Array
    edges: jax.Array
    edge_faces: jax.Array
    edge_valid: jax.Array
    centroids: jax.Array
    radius_m: float = dataclasses.field(metadata=dict(static=True))
    height_m: float = dataclasses.field(metadata=dict(static=True))


def _hull_arrays(hull) -> dict[str, np.ndarray]:
    normals = np.asarray(hull.face_normals, np.float64)
    faces = np.asarray(hull.faces)
    verts = np.asarray(hull.vertices, np.float64)
    offsets = np.einsum("fi,fi->f", normals, verts[faces[:, 0]])
    adj = np.asarray(hull.face_adjacency)
    adj_edges = np.asarray(hull.face_adjacency_edges)
    coplanar = np.einsum("ij,ij->i", normals[adj[:, 0]], normals[adj[:, 1]]) > 1.0 - 1e-9
    keep = ~coplanar
    return {
        "vertices": verts,
        "normals": normals,
        "offsets": offsets,
        "edges": adj_edges[keep],
        "edge_faces": adj[keep],
        "centroid": verts.mean(axis=0),
    }


def part_hulls(part: PartSpec) -> tuple:
    """Convex pieces (trimesh) of the part in its resting pose: the mesh's hull if it is convex."""
    try:
        from mjxgrip.geometry import load_part
    except ImportError:  # geometry without load_part: the built-in lever only
        from mjxgrip.geometry import default_part_mesh

        if part.kind != "default":
            raise ConfigError("part.kind = 'mesh' needs mjxgrip.geometry.load_part") from None
        return (default_part_mesh().convex_hull,)
    p = load_part(part)
    if p.mesh.is_convex:
        return (p.mesh.convex_hull,)
    return tuple(p.hulls)


@functools.lru_cache(maxsize=16)
def part_geometry_np(part: PartSpec) -> dict:
    hulls = [_hull_arrays(h) for h in part_hulls(part)]
    nv = max(len(h["vertices"]) for h in hulls)
    nf = max(len(h["normals"]) for h in hulls)
    ne = max(len(h["edges"]) for h in hulls)
    out = {k: [] for k in ("vertices", "normals", "offsets", "edges", "edge_faces", "edge_valid")}
    for h in hulls:
        v, n, o, e, ef = h["vertices"], h["normals"], h["offsets"], h["edges"], h["edge_faces"]
        out["vertices"].append(np.concatenate([v, np.repeat(v[:1], nv - len(v), 0)]))
        out["normals"].append(np.concatenate([n, np.repeat(n[:1], nf - len(n), 0)]))
        out["offsets"].append(np.concatenate([o, np.repeat(o[:1], nf - len(o), 0)]))
        out["edges"].append(np.concatenate([e, np.zeros((ne - len(e), 2), int)]))
        out["edge_faces"].append(np.concatenate([ef, np.zeros((ne - len(ef), 2), int)]))
        out["edge_valid"].append(np.arange(ne) < len(e))
    arrays = {k: np.stack(v) for k, v in out.items()}
    arrays["centroids"] = np.stack([h["centroid"] for h in hulls])
    allv = np.concatenate([h["vertices"] for h in hulls])
    arrays["radius_m"] = float(np.max(np.linalg.norm(allv[:, :2], axis=1)))
    arrays["height_m"] = float(np.max(allv[:, 2]))
    if np.min(allv[:, 2]) < -1e-6:
        raise ConfigError("part: the mesh reaches below the table (min z < 0) in its resting pose")
    return arrays


def part_geometry(part: PartSpec) -> PartGeometry:
    """The part's hull arrays (host-side, cached per spec) as a `PartGeometry` of JAX arrays."""
    a = part_geometry_np(part)
    return PartGeometry(
        vertices=jnp.asarray(a["vertices"], jnp.float32),
        normals=jnp.asarray(a["normals"], jnp.float32),
        offsets=jnp.asarray(a["offsets"], jnp.float32),
        edges=jnp.asarray(a["edges"], jnp.int32),
        edge_faces=jnp.asarray(a["edge_faces"], jnp.int32),
        edge_valid=jnp.asarray(a["edge_valid"]),
        centroids=jnp.asarray(a["centroids"], jnp.float32),
        radius_m=a["radius_m"],
        height_m=a["height_m"],
    )


# ---------------------------------------------------------------------------------------------
# Silhouette coverage


def _rz(theta: jax.Array) -> jax.Array:
    c, s = jnp.cos(theta), jnp.sin(theta)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def _silhouette_lines(geom: PartGeometry, pose: jax.Array, viewpoint: jax.Array, to_pixel):
    """Per hull and edge: unit 2-D normals (P, E, 2) and offsets (P, E) of the silhouette lines in
    pixels (inside: n . q < offset), and a validity mask (P, E)."""
    rot = _rz(pose[2])
    pos = jnp.stack([pose[0], pose[1], jnp.zeros_like(pose[0])])
    verts = apply(rot, geom.vertices) + pos  # (P, V, 3)
    normals = apply(rot, geom.normals)
    offsets = geom.offsets + jnp.sum(normals * pos, axis=-1)
    front = jnp.sum(normals * viewpoint, axis=-1) - offsets > 0.0
    f0 = jnp.take_along_axis(front, geom.edge_faces[..., 0], axis=1)
    f1 = jnp.take_along_axis(front, geom.edge_faces[..., 1], axis=1)
    uv = to_pixel(verts)  # (P, V, 2)
    centre = to_pixel(apply(rot, geom.centroids) + pos)  # (P, 2)
    a = jnp.take_along_axis(uv, geom.edges[..., 0:1], axis=1)  # (P, E, 2)
    b = jnp.take_along_axis(uv, geom.edges[..., 1:2], axis=1)
    d = b - a
    length = jnp.linalg.norm(d, axis=-1)
    valid = geom.edge_valid & (f0 != f1) & (length > 1e-6)
    n = (
        jnp.stack([d[..., 1], -d[..., 0]], axis=-1)
        / jnp.where(length > 1e-6, length, 1.0)[..., None]
    )
    side = jnp.sum(n * (centre[:, None, :] - a), axis=-1)
    n = jnp.where((side > 0)[..., None], -n, n)  # the interior is on the negative side
    off = jnp.sum(n * a, axis=-1)
    return n, off, valid


def _coverage_from_lines(n, off, valid, origin: jax.Array, shape: tuple[int, int]) -> jax.Array:
    """Anti-aliased coverage (h, w) of a union of convex polygons on pixels origin + (row, col)."""
    h, w = shape
    u = origin[0] + jnp.arange(w, dtype=jnp.float32)
    v = origin[1] + jnp.arange(h, dtype=jnp.float32)
    dist = (
        n[..., 0, None, None] * u[None, None, None, :]
        + n[..., 1, None, None] * v[None, None, :, None]
        - off[..., None, None]
    )  # (P, E, h, w)
    sdf = jnp.max(jnp.where(valid[..., None, None], dist, -jnp.inf), axis=1)  # (P, h, w)
    cov = jnp.clip(0.5 - sdf, 0.0, 1.0)
    return jnp.minimum(jnp.sum(cov, axis=0), 1.0)


def part_coverage(
    geom: PartGeometry, camera: Camera, pose: jax.Array, origin: jax.Array, shape: tuple[int, int]
) -> jax.Array:
    """Coverage (h, w) in [0, 1] of the part at `pose` (3,) on the pixel window whose top-left
    pixel is `origin` (2,) [u, v] and whose size is `shape` (h, w)."""
    n, off, valid = _silhouette_lines(
        geom, pose, camera_center(camera), lambda x: project(camera, x)
    )
    return _coverage_from_lines(n, off, valid, origin.astype(jnp.float32), shape)


def shadow_coverage(
    geom: PartGeometry,
    camera: Camera,
    light: jax.Array,
    pose: jax.Array,
    origin: jax.Array,
    shape: tuple[int, int],
) -> jax.Array:
    """Coverage (h, w) of the part's shadow on the table from a point light at `light` (3,) m."""

    def to_pixel(x):
        s = light[2] / (light[2] - x[..., 2:3])
        return project(camera, light + (x - light) * s)

    n, off, valid = _silhouette_lines(geom, pose, light, to_pixel)
    return _coverage_from_lines(n, off, valid, origin.astype(jnp.float32), shape)


# ---------------------------------------------------------------------------------------------
# Scene layout (static, host-side)


@dataclasses.dataclass(frozen=True)
class SceneLayout:
    """Static sizes for rendering: the square window (px) holding the part and its shadow, and
    the blur kernel radius."""

    height: int
    width: int
    window: tuple[int, int]  # (h, w)
    window_half: int
    blur_radius: int


def light_position_from_spec(spec: VisionSpec) -> np.ndarray:
    return 1e-3 * np.array(
        [
            spec.camera_x_mm + spec.light_x_mm,
            spec.camera_y_mm + spec.light_y_mm,
            spec.camera_height_mm + spec.light_z_mm,
        ]
    )


def scene_layout(task: TaskSpec) -> SceneLayout:
    """Window and kernel sizes of the task's scenes (host-side; raises `ConfigError` when the
    camera cannot see the part region or the light is not above the part)."""
    spec = task.vision
    g = part_geometry_np(task.part)
    from mjxgrip.vision.camera import check_camera_sees, matrices_from_spec

    check_camera_sees(spec, radius_m=g["radius_m"], height_m=g["height_m"])
    light = light_position_from_spec(spec)
    if light[2] <= g["height_m"] + 1e-3:
        raise ConfigError(
            f"vision.light_z_mm = {spec.light_z_mm:g}: the light must be above the part "
            f"(at {light[2] * 1e3:.1f} mm it is not)"
        )
    k, r, t = matrices_from_spec(spec)
    # Extent of part + shadow over the pose range: project a ring at the part's radius, grown by
    # the shadow's reach, at both heights, for the corners of the pose range.
    reach = (
        g["height_m"]
        * (
            np.linalg.norm(light[:2])
            + spec.pose_x_mm * 1e-3
            + spec.pose_y_mm * 1e-3
            + g["radius_m"]
        )
        / (light[2] - g["height_m"])
    )
    ang = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    half = 0.0
    for sx in (-1, 0, 1):
        for sy in (-1, 0, 1):
            c = np.array([sx * spec.pose_x_mm, sy * spec.pose_y_mm]) * 1e-3
            for z in (0.0, g["height_m"]):
                ring = np.stack(
                    [
                        c[0] + (g["radius_m"] + reach) * np.cos(ang),
                        c[1] + (g["radius_m"] + reach) * np.sin(ang),
                        np.full_like(ang, z),
                    ],
                    -1,
                )
                pts = np.concatenate([ring, [[c[0], c[1], z]]])
                pc = pts @ r.T + t
                uv = (pc @ k.T)[:, :2] / pc[:, 2:3]
                half = max(half, float(np.max(np.linalg.norm(uv[:-1] - uv[-1], axis=1))))
    half_px = int(math.ceil(half)) + 3
    size = 2 * half_px + 1
    window = (min(size, spec.image_height_px), min(size, spec.image_width_px))
    return SceneLayout(
        height=spec.image_height_px,
        width=spec.image_width_px,
        window=window,
        window_half=half_px,
        blur_radius=int(math.ceil(3.0 * spec.blur_sigma_px)),
    )


# ---------------------------------------------------------------------------------------------
# Background and noise


def _texture_filter(spec: VisionSpec, h: int, w: int) -> np.ndarray:
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f_lo = 1.0 / spec.texture_max_wavelength_px
    f_hi = 1.0 / spec.texture_min_wavelength_px
    amp = np.maximum(f, f_lo) ** (-0.5 * spec.texture_beta) * np.exp(-0.5 * (f / f_hi) ** 2)
    amp[0, 0] = 0.0
    return amp.astype(np.float32)


def fractal_texture(key: jax.Array, spec: VisionSpec, shape: tuple[int, int]) -> jax.Array:
    """A seeded band-limited fractal texture (h, w) with mean `background_mean` and std
    `background_contrast`, clipped to [0, 1]."""
    h, w = shape
    white = jax.random.normal(key, (h, w), jnp.float32)
    spectrum = jnp.fft.rfft2(white) * jnp.asarray(_texture_filter(spec, h, w))
    tex = jnp.fft.irfft2(spectrum, s=(h, w))
    tex = (tex - jnp.mean(tex)) / jnp.maximum(jnp.std(tex), 1e-12)
    return jnp.clip(spec.background_mean + spec.background_contrast * tex, 0.0, 1.0)


@functools.lru_cache(maxsize=4)
def _load_background(path: str, width: int, height: int) -> np.ndarray:
    import cv2  # optional dependency

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"vision.background_path = {path!r}: file not found")
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    if img is None or img.size == 0:
        raise ConfigError(f"vision.background_path = {path!r}: not a readable image")
    img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return img.astype(np.float32) / 255.0


def background_image(spec: VisionSpec) -> np.ndarray:
    """The user background (H, W) float32 of `background = "image"` (host-side, cached)."""
    return _load_background(spec.background_path, spec.image_width_px, spec.image_height_px)


def blur(img: jax.Array, sigma: float, radius: int) -> jax.Array:
    if radius == 0 or sigma <= 0:
        return img
    x = np.arange(-radius, radius + 1)
    wts = np.exp(-0.5 * (x / sigma) ** 2)
    wts = (wts / wts.sum()).astype(np.float32)
    h, w = img.shape
    p = jnp.pad(img, radius, mode="edge")
    rows = sum(float(wk) * p[k : k + h, :] for k, wk in enumerate(wts))
    return sum(float(wk) * rows[:, k : k + w] for k, wk in enumerate(wts))


# ---------------------------------------------------------------------------------------------
# Scenes


def sample_poses(key: jax.Array, spec: VisionSpec, num_scenes: int, *, start_index=0) -> jax.Array:
    """Random poses (num_scenes, 3) [x_m, y_m, theta_rad] in the semi-known range; scene i uses
    ``fold_in(key, start_index + i)`` so it is the same at any batch size."""
    idx = start_index + jnp.arange(num_scenes)

    def one(i):
        u = jax.random.uniform(jax.random.fold_in(key, i), (3,), jnp.float32, -1.0, 1.0)
        return jnp.stack(
            [
                u[0] * spec.pose_x_mm * 1e-3,
                u[1] * spec.pose_y_mm * 1e-3,
                0.5 * u[2] * math.radians(spec.theta_range_deg),
            ]
        )

    return jax.vmap(one)(idx)


def _window_origin(camera: Camera, pose: jax.Array, height_m: float, layout: SceneLayout):
    ref = project(camera, jnp.stack([pose[0], pose[1], jnp.asarray(0.5 * height_m)]))
    wh, ww = layout.window
    o = jnp.round(ref).astype(jnp.int32) - layout.window_half
    return jnp.stack([jnp.clip(o[0], 0, layout.width - ww), jnp.clip(o[1], 0, layout.height - wh)])


def _render_one(key, pose, background, geom, camera, light, spec: VisionSpec, layout):
    k_tex, k_gain, k_off, k_noise = jax.random.split(key, 4)
    if spec.background == "fractal":
        bg = fractal_texture(k_tex, spec, (layout.height, layout.width))
    elif spec.background == "flat":
        bg = jnp.full((layout.height, layout.width), spec.background_mean, jnp.float32)
    else:
        bg = background
    origin = _window_origin(camera, pose, geom.height_m, layout)
    wh, ww = layout.window
    with jax.named_scope("rasterize"):
        cov = part_coverage(geom, camera, pose, origin, layout.window)
        sh = shadow_coverage(geom, camera, light, pose, origin, layout.window)
    win = jax.lax.dynamic_slice(bg, (origin[1], origin[0]), (wh, ww))
    win = win * (1.0 - spec.shadow_strength * sh)
    win = win * (1.0 - cov) + spec.part_intensity * cov
    img = jax.lax.dynamic_update_slice(bg, win, (origin[1], origin[0]))
    img = blur(img, spec.blur_sigma_px, layout.blur_radius)
    gain = 1.0 + spec.gain_std * jax.random.normal(k_gain, (), jnp.float32)
    offset = spec.offset_std * jax.random.normal(k_off, (), jnp.float32)
    img = img * gain + offset
    img = img + spec.noise_std * jax.random.normal(k_noise, img.shape, jnp.float32)
    return jnp.clip(img, 0.0, 1.0)


def render_scenes(
    key: jax.Array,
    task: TaskSpec,
    num_scenes: int,
    *,
    poses: jax.Array | None = None,
    start_index: int | jax.Array = 0,
) -> tuple[jax.Array, jax.Array]:
    """Render synthetic camera images of the part lying on the textured table.

    Scene i (at `start_index + i`) draws its pose, texture and noise from
    ``fold_in(key, start_index + i)``, so a scene is the same at any batch size.

    Args:
      key: PRNG key.
      task: the task (part and `task.vision` settings; static).
      num_scenes: number of scenes N (static).
      poses: optional (N, 3) [x_m, y_m, theta_rad]; default: random in the semi-known range.
      start_index: index of the first scene (for rendering a long sequence in chunks).

    Returns:
      images (N, H, W) float32 in [0, 1] and poses (N, 3) float32 (the ground truth).
    """
    spec = task.vision
    layout = scene_layout(task)
    geom = part_geometry(task.part)
    camera = camera_from_spec(spec, check=False)
    light = jnp.asarray(light_position_from_spec(spec), jnp.float32)
    k_pose, k_scene = jax.random.split(key)
    if poses is None:
        poses = sample_poses(k_pose, spec, num_scenes, start_index=start_index)
    else:
        poses = jnp.asarray(poses, jnp.float32)
        if poses.shape != (num_scenes, 3):
            raise ValueError(f"poses must have shape ({num_scenes}, 3), got {poses.shape}")
    background = (
        jnp.asarray(background_image(spec)) if spec.background == "image" else jnp.zeros(())
    )
    keys = jax.vmap(lambda i: jax.random.fold_in(k_scene, i))(start_index + jnp.arange(num_scenes))
    with jax.named_scope("render"):
        images = jax.vmap(
            lambda k, p: _render_one(k, p, background, geom, camera, light, spec, layout)
        )(keys, poses)
    return images, poses


def render_part_window(
    geom: PartGeometry,
    camera: Camera,
    pose: jax.Array,
    origin: jax.Array,
    shape: tuple[int, int],
    *,
    part_intensity: float,
    background: float,
) -> jax.Array:
    """The part alone at `pose` on a flat background, on a pixel window (a template)."""
    cov = part_coverage(geom, camera, pose, origin, shape)
    return background + (part_intensity - background) * cov


# ---------------------------------------------------------------------------------------------
# Calibration targets


def render_checkerboard(
    camera: Camera,
    *,
    board_cols: int,
    board_rows: int,
    square_m: float,
    supersample: int = 4,
) -> jax.Array:
    """A checkerboard lying on the table, centred at the origin, seen by `camera`.

    The board has (board_cols + 1) x (board_rows + 1) squares, i.e. board_cols x board_rows inner
    corners (OpenCV's pattern size), columns along table +x, with a one-square white border.
    Anti-aliased by `supersample`^2 samples per pixel.

    Returns:
      (H, W) float32 image: black squares 0.1, white 0.9, table outside the border 0.5.
    """
    h, w = camera.height, camera.width
    s = supersample
    offs = (jnp.arange(s, dtype=jnp.float32) + 0.5) / s - 0.5
    u = jnp.arange(w, dtype=jnp.float32)[None, :, None, None] + offs[None, None, None, :]
    v = jnp.arange(h, dtype=jnp.float32)[:, None, None, None] + offs[None, None, :, None]
    uv = jnp.stack(jnp.broadcast_arrays(u, v), axis=-1)  # (h, w, s, s, 2)
    from mjxgrip.vision.camera import pixel_to_table

    xy = pixel_to_table(camera, uv) / square_m
    # corner (i, j) at x = i - (cols - 1) / 2, y = -(j - (rows - 1) / 2) in square units
    gx = xy[..., 0] + 0.5 * (board_cols - 1)
    gy = -xy[..., 1] + 0.5 * (board_rows - 1)
    cell = jnp.floor(gx) + jnp.floor(gy)
    black = jnp.mod(cell, 2.0) == 0
    on_board = (gx >= -1) & (gx < board_cols) & (gy >= -1) & (gy < board_rows)
    border = (gx >= -2) & (gx < board_cols + 1) & (gy >= -2) & (gy < board_rows + 1)
    val = jnp.where(on_board, jnp.where(black, 0.1, 0.9), jnp.where(border, 0.9, 0.5))
    return jnp.mean(val, axis=(2, 3)).astype(jnp.float32)
