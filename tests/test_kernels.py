"""Kernels: the FFT NCC kernel against OpenCV's TM_CCOEFF_NORMED and its direct twin; pyrDown."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxgrip.kernels import ncc, pyramid
from mjxgrip.kernels.ncc import ncc_flops, next_fast_len

# jitted once per shape: eager dispatch would compile every primitive separately
ncc_fft = jax.jit(ncc.ncc_fft)
ncc_direct = jax.jit(ncc.ncc_direct)
prepare_templates = jax.jit(ncc.prepare_templates, static_argnames="fft_shape")
pyr_down = jax.jit(pyramid.pyr_down)
pyr_down_levels = jax.jit(pyramid.pyr_down_levels, static_argnums=1)

B, H, W = 2, 48, 56
N, TH, TW = 4, 13, 17


def _data(seed=0):
    rng = np.random.default_rng(seed)
    images = rng.random((B, H, W)).astype(np.float32)
    templates = rng.random((N, TH, TW)).astype(np.float32)
    # plant template 2 into image 0 so the argmax is meaningful
    images[0, 20 : 20 + TH, 9 : 9 + TW] = 0.3 + 0.5 * templates[2]
    return images, templates, rng


def _masks(kind, rng):
    if kind == "none":
        return None
    if kind == "shared":
        yy, xx = np.mgrid[:TH, :TW]
        return (((yy - TH // 2) / (TH / 2)) ** 2 + ((xx - TW // 2) / (TW / 2)) ** 2 <= 1).astype(
            np.float32
        )
    return (rng.random((N, TH, TW)) > 0.3).astype(np.float32)


def _opencv(images, templates, masks):
    out = np.zeros((B, N, H - TH + 1, W - TW + 1), np.float32)
    for b in range(B):
        for n in range(N):
            kw = {}
            if masks is not None:
                kw["mask"] = masks if masks.ndim == 2 else masks[n]
            out[b, n] = cv2.matchTemplate(images[b], templates[n], cv2.TM_CCOEFF_NORMED, **kw)
    return out


@pytest.mark.parametrize("kind", ["none", "shared", "per_template"])
def test_fft_and_direct_match_opencv(kind):
    images, templates, rng = _data()
    masks = _masks(kind, rng)
    m = None if masks is None else jnp.asarray(masks)
    prep = prepare_templates(jnp.asarray(templates), masks=m, fft_shape=(next_fast_len(H), 64))
    fft = np.asarray(ncc_fft(prep, jnp.asarray(images)))
    direct = np.asarray(ncc_direct(jnp.asarray(images), jnp.asarray(templates), masks=m))
    ref = _opencv(images, templates, masks)
    assert fft.shape == ref.shape == (B, N, H - TH + 1, W - TW + 1)
    assert np.max(np.abs(fft - ref)) < 1e-4
    assert np.max(np.abs(direct - ref)) < 1e-4
    assert np.max(np.abs(fft - direct)) < 1e-5
    for b in range(B):
        assert np.argmax(fft[b]) == np.argmax(ref[b])
        for n in range(N):
            assert np.argmax(fft[b, n]) == np.argmax(ref[b, n])
    # the planted template is found where it was planted, with score ~1
    n, v, u = np.unravel_index(np.argmax(fft[0]), fft[0].shape)
    assert (n, v, u) == (2, 20, 9) and fft[0, 2, 20, 9] > 0.999


def test_index_selects_templates_per_image():
    images, templates, rng = _data(1)
    masks = _masks("per_template", rng)
    prep = prepare_templates(jnp.asarray(templates), masks=jnp.asarray(masks), fft_shape=(H, W))
    full = np.asarray(ncc_fft(prep, jnp.asarray(images)))
    idx = np.array([[3, 0, 3], [1, 2, 2]], np.int32)
    sel = np.asarray(ncc_fft(prep, jnp.asarray(images), index=jnp.asarray(idx)))
    for b in range(B):
        for k in range(idx.shape[1]):
            np.testing.assert_array_equal(sel[b, k], full[b, idx[b, k]])


def test_centring_keeps_float32_accuracy_under_large_offsets():
    """A large common offset makes sum(I^2) - sum(I)^2 / n cancel catastrophically without
    centring; the score is offset- and gain-invariant, so it must not move."""
    images, templates, rng = _data(2)
    masks = _masks("shared", rng)
    prep = prepare_templates(jnp.asarray(templates), masks=jnp.asarray(masks), fft_shape=(H, W))
    base = np.asarray(ncc_fft(prep, jnp.asarray(images)))
    shifted = np.asarray(ncc_fft(prep, jnp.asarray(200.0 + 3.0 * images)))
    assert np.max(np.abs(shifted - base)) < 1e-4


def test_zero_variance_window_scores_zero_like_opencv():
    images, templates, _ = _data(3)
    images[1, :30, :40] = 0.25  # a flat region larger than the template
    prep = prepare_templates(jnp.asarray(templates), fft_shape=(H, W))
    s = np.asarray(ncc_fft(prep, jnp.asarray(images)))
    ref = _opencv(images, templates, None)
    flat = s[1, :, : 30 - TH + 1, : 40 - TW + 1]
    assert np.all(flat == 0.0)
    assert np.max(np.abs(s - ref)) < 1e-4


@pytest.mark.parametrize("shape", [(40, 50), (41, 37)])
def test_pyr_down_matches_opencv(shape):
    img = np.random.default_rng(4).random(shape).astype(np.float32)
    ours = np.asarray(pyr_down(jnp.asarray(img)))
    ref = cv2.pyrDown(img)
    assert ours.shape == ref.shape
    assert np.max(np.abs(ours - ref)) < 1e-6
    two = np.asarray(pyr_down_levels(jnp.asarray(img), 2))
    assert np.max(np.abs(two - cv2.pyrDown(cv2.pyrDown(img)))) < 1e-6


def test_next_fast_len_and_flops():
    assert [next_fast_len(n) for n in (1, 11, 97, 221, 256)] == [1, 12, 98, 224, 256]
    f = [ncc_flops(1, n, (224, 224))["flops"] for n in (36, 90, 360)]
    assert f[0] < f[1] < f[2]


def test_bad_inputs_raise_clear_errors():
    images, templates, _ = _data()
    prep = prepare_templates(jnp.asarray(templates), fft_shape=(H, W))
    with pytest.raises(TypeError, match="float32"):
        ncc_fft(prep, jnp.asarray(images, jnp.float16))
    with pytest.raises(ValueError, match="3 dimensions"):
        ncc_fft(prep, jnp.asarray(images[0]))
    with pytest.raises(ValueError, match="empty"):
        ncc_fft(prep, jnp.zeros((0, H, W), jnp.float32))
    with pytest.raises(ValueError, match="do not fit"):
        ncc_fft(prep, jnp.zeros((1, H + 8, W), jnp.float32))
    with pytest.raises(ValueError, match="smaller than the templates"):
        ncc_fft(prep, jnp.zeros((1, TH - 1, W), jnp.float32))
    with pytest.raises(ValueError, match="fft_shape"):
        prepare_templates(jnp.asarray(templates), fft_shape=(TH - 1, W))
    with pytest.raises(ValueError, match="masks must have shape"):
        prepare_templates(jnp.asarray(templates), masks=jnp.ones((3, TH, TW)), fft_shape=(H, W))
    with pytest.raises(TypeError, match="float32"):
        pyr_down(jnp.zeros((8, 8), jnp.int32))
