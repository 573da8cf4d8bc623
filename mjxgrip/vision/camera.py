"""Pinhole camera above the table: intrinsics, pose, and pixel <-> table-plane conversions.

Frames: the world frame is the table frame (z up, table surface z = 0). The camera frame is
OpenCV's (x right, y down, z along the optical axis); a world point X maps to camera coordinates
``R @ X + t`` and to pixel ``(u, v) = (fx x / z + cx, fy y / z + cy)`` (u = column, v = row,
pixel centres at integer coordinates). No lens distortion. Lengths in metres, angles in radians.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from mjxgrip.config import ConfigError, VisionSpec

__all__ = [
    "Camera",
    "camera_from_spec",
    "camera_from_matrices",
    "camera_to_spec_keys",
    "camera_center",
    "project",
    "pixel_rays",
    "pixel_to_table",
    "table_to_pixel",
    "check_camera_sees",
    "mm_per_px",
    "apply",
]


def apply(m: jax.Array, x: jax.Array) -> jax.Array:
    """m @ x for a small matrix m (r, c) and vectors x (..., c), as exact float32 products and
    sums: jnp.matmul would run in TF32 on recent GPUs by default, a 1e-3 relative error (a
    fraction of a pixel here)."""
    return jnp.sum(m * x[..., None, :], axis=-1)


# Nominal camera-to-world rotation of a camera looking straight down: camera x = world x,
# camera y (image down) = world -y, optical axis = world -z.
_DOWN = np.diag([1.0, -1.0, -1.0])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    """A calibrated pinhole camera.

    Attributes:
      K: (3, 3) float32 intrinsic matrix.
      R: (3, 3) float32 world-to-camera rotation.
      t: (3,) float32 world-to-camera translation, metres.
      width, height: image size in pixels (static).
    """

    K: jax.Array
    R: jax.Array
    t: jax.Array
    width: int = dataclasses.field(metadata=dict(static=True))
    height: int = dataclasses.field(metadata=dict(static=True))


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def matrices_from_spec(spec: VisionSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    k = np.array([[spec.fx_px, 0, spec.cx_px], [0, spec.fy_px, spec.cy_px], [0, 0, 1.0]])
    r_cw = (
        _rot_z(math.radians(spec.camera_yaw_deg))
        @ _rot_y(math.radians(spec.camera_tilt_y_deg))
        @ _rot_x(math.radians(spec.camera_tilt_x_deg))
        @ _DOWN
    )
    center = np.array([spec.camera_x_mm, spec.camera_y_mm, spec.camera_height_mm]) * 1e-3
    r = r_cw.T
    return k, r, -r @ center


def camera_from_matrices(k, r, t, width: int, height: int) -> Camera:
    """A `Camera` from numpy/JAX intrinsics K (3, 3), rotation R (3, 3), translation t (3,) m."""
    return Camera(
        K=jnp.asarray(k, jnp.float32),
        R=jnp.asarray(r, jnp.float32),
        t=jnp.asarray(t, jnp.float32).reshape(3),
        width=int(width),
        height=int(height),
    )


def camera_from_spec(spec: VisionSpec, *, check: bool = True) -> Camera:
    """The camera of a `VisionSpec`.

    Args:
      spec: the vision settings.
      check: also verify that the camera sees the semi-known part region (`check_camera_sees`).

    Raises:
      ConfigError: the camera is below the table, looks away from it, or the part region is not
        inside the image.
    """
    k, r, t = matrices_from_spec(spec)
    if check:
        check_camera_sees(spec)
    return camera_from_matrices(k, r, t, spec.image_width_px, spec.image_height_px)


def camera_to_spec_keys(k, r, t, width: int, height: int) -> dict[str, float]:
    """The [vision] config keys (mm, deg, px) of a camera given as OpenCV K, R, t (metres)."""
    k, r, t = (np.asarray(a, np.float64) for a in (k, r, t))
    center = -r.T @ t.reshape(3)
    m = r.T @ _DOWN  # = Rz(yaw) Ry(tilt_y) Rx(tilt_x)   (_DOWN is its own inverse)
    tilt_y = -math.asin(max(-1.0, min(1.0, m[2, 0])))
    tilt_x = math.atan2(m[2, 1], m[2, 2])
    yaw = math.atan2(m[1, 0], m[0, 0])
    return {
        "image_width_px": int(width),
        "image_height_px": int(height),
        "fx_px": float(k[0, 0]),
        "fy_px": float(k[1, 1]),
        "cx_px": float(k[0, 2]),
        "cy_px": float(k[1, 2]),
        "camera_x_mm": float(center[0] * 1e3),
        "camera_y_mm": float(center[1] * 1e3),
        "camera_height_mm": float(center[2] * 1e3),
        "camera_tilt_x_deg": math.degrees(tilt_x),
        "camera_tilt_y_deg": math.degrees(tilt_y),
        "camera_yaw_deg": math.degrees(yaw),
    }


def camera_center(camera: Camera) -> jax.Array:
    """(3,) camera centre in the table frame, metres."""
    return -apply(camera.R.T, camera.t)


def project(camera: Camera, points: jax.Array) -> jax.Array:
    """Pixel coordinates (..., 2) [u, v] of world points (..., 3) in metres."""
    pc = apply(camera.R, points) + camera.t
    uvw = apply(camera.K, pc)
    return uvw[..., :2] / uvw[..., 2:3]


def pixel_rays(camera: Camera, uv: jax.Array) -> jax.Array:
    """World directions (..., 3) (not normalized) of the rays through pixels uv (..., 2)."""
    ones = jnp.ones(uv.shape[:-1] + (1,), uv.dtype)
    k = camera.K  # pinhole inverse in closed form (no LU / matmul precision questions)
    d_cam = jnp.concatenate(
        [
            (uv[..., :1] - k[0, 2] - k[0, 1] * (uv[..., 1:2] - k[1, 2]) / k[1, 1]) / k[0, 0],
            (uv[..., 1:2] - k[1, 2]) / k[1, 1],
            ones,
        ],
        axis=-1,
    )
    return apply(camera.R.T, d_cam)


def pixel_to_table(
    camera: Camera, uv: jax.Array, *, height_m: float | jax.Array = 0.0
) -> jax.Array:
    """Table-plane coordinates (..., 2) [x, y] in metres where the rays through pixels uv (..., 2)
    meet the horizontal plane z = height_m."""
    c = camera_center(camera)
    d = pixel_rays(camera, uv)
    s = (height_m - c[2]) / d[..., 2]
    return c[:2] + s[..., None] * d[..., :2]


def table_to_pixel(
    camera: Camera, xy: jax.Array, *, height_m: float | jax.Array = 0.0
) -> jax.Array:
    """Pixels (..., 2) of table points xy (..., 2) in metres lifted to z = height_m."""
    z = jnp.broadcast_to(jnp.asarray(height_m, xy.dtype), xy.shape[:-1])
    return project(camera, jnp.concatenate([xy, z[..., None]], axis=-1))


def mm_per_px(spec: VisionSpec) -> float:
    """Nominal table-plane pixel size in mm at the image centre (host-side, for layouts)."""
    k, r, t = matrices_from_spec(spec)
    c = -r.T @ t
    d = r.T @ np.linalg.solve(k, [spec.cx_px, spec.cy_px, 1.0])
    d2 = r.T @ np.linalg.solve(k, [spec.cx_px + 1.0, spec.cy_px, 1.0])
    p1 = c + (-c[2] / d[2]) * d
    p2 = c + (-c[2] / d2[2]) * d2
    return float(np.linalg.norm(p2 - p1) * 1e3)


def check_camera_sees(spec: VisionSpec, *, radius_m: float = 0.0, height_m: float = 0.0) -> None:
    """Raise `ConfigError` unless the camera sees the semi-known part region.

    The region is the rectangle +-pose_x_mm, +-pose_y_mm around the table origin, grown by
    `radius_m` (the part's footprint), at heights 0..height_m.
    """
    k, r, t = matrices_from_spec(spec)
    c = -r.T @ t
    axis = r[2]  # optical axis in world coordinates
    where = (
        f"camera at ({spec.camera_x_mm:g}, {spec.camera_y_mm:g}, {spec.camera_height_mm:g}) mm, "
        f"tilt ({spec.camera_tilt_x_deg:g}, {spec.camera_tilt_y_deg:g}) deg"
    )
    if c[2] <= height_m + 1e-3:
        raise ConfigError(
            f"vision.camera_height_mm = {spec.camera_height_mm:g}: the camera must be above the "
            f"part (top at {height_m * 1e3:.1f} mm); {where}"
        )
    if axis[2] >= -1e-6:
        raise ConfigError(
            "vision.camera_tilt_x_deg / camera_tilt_y_deg: the camera cannot see the table (its "
            f"optical axis does not point down); {where}"
        )
    ex, ey = spec.pose_x_mm * 1e-3 + radius_m, spec.pose_y_mm * 1e-3 + radius_m
    corners = np.array(
        [[sx * ex, sy * ey, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, height_m)]
    )
    pc = corners @ r.T + t
    if np.any(pc[:, 2] <= 1e-6):
        raise ConfigError(f"vision: the part region is behind the camera; {where}")
    uv = (pc @ k.T)[:, :2] / pc[:, 2:3]
    w, h = spec.image_width_px, spec.image_height_px
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    if not np.all(inside):
        raise ConfigError(
            "vision: the camera cannot see the whole part region (pose_x_mm = "
            f"{spec.pose_x_mm:g}, pose_y_mm = {spec.pose_y_mm:g} plus the part's radius "
            f"{radius_m * 1e3:.1f} mm): it spans pixels u in [{uv[:, 0].min():.0f}, "
            f"{uv[:, 0].max():.0f}], v in [{uv[:, 1].min():.0f}, {uv[:, 1].max():.0f}] of a "
            f"{w}x{h} image; {where}. Move the camera up or centre it, or shrink the pose range."
        )
