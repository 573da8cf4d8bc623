"""Gaussian image pyramid: `pyr_down`, the JAX twin of ``cv2.pyrDown`` (default border).

Images float32 (..., H, W). One level blurs with the separable 5-tap kernel [1, 4, 6, 4, 1] / 16
(border reflect-101, OpenCV's BORDER_DEFAULT) and keeps the even rows and columns, giving
((H + 1) // 2, (W + 1) // 2); coarse pixel (i, j) sits on fine pixel (2 i, 2 j).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["pyr_down", "pyr_down_levels"]

_TAPS = (1.0 / 16, 4.0 / 16, 6.0 / 16, 4.0 / 16, 1.0 / 16)


def _down_axis(x: jax.Array, axis: int) -> jax.Array:
    n = x.shape[axis]
    if n < 3:
        raise ValueError(f"pyr_down: an image side of {n} px is too small (need >= 3)")
    pad = [(0, 0)] * x.ndim
    pad[axis] = (2, 2)
    xp = jnp.pad(x, pad, mode="reflect")  # numpy "reflect" == OpenCV BORDER_REFLECT_101
    out_n = (n + 1) // 2
    acc = 0.0
    for k, wk in enumerate(_TAPS):
        acc = acc + wk * jax.lax.slice_in_dim(xp, k, k + 2 * out_n - 1, stride=2, axis=axis)
    return acc


def pyr_down(images: jax.Array) -> jax.Array:
    """One pyramid level down: (..., H, W) -> (..., (H + 1) // 2, (W + 1) // 2), float32."""
    if images.dtype != jnp.float32:
        raise TypeError(f"pyr_down: images must be float32, got {images.dtype}")
    if images.ndim < 2:
        raise ValueError(f"pyr_down: images must be (..., H, W), got shape {tuple(images.shape)}")
    return _down_axis(_down_axis(images, images.ndim - 1), images.ndim - 2)


def pyr_down_levels(images: jax.Array, num_levels: int) -> jax.Array:
    """`pyr_down` applied `num_levels` times (0 returns the input)."""
    for _ in range(num_levels):
        images = pyr_down(images)
    return images
