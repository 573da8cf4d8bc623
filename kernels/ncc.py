"""Batched zero-mean normalized cross-correlation: the score of OpenCV's ``TM_CCOEFF_NORMED``.

Two implementations of the same score: `ncc_fft` (the kernel: FFT correlation, templates
pre-transformed once by `prepare_templates`) and `ncc_direct` (its pure-JAX twin: explicit
patches and a two-pass mean/variance, for parity tests).

Conventions:
  * images: float32, shape (B, H, W); templates: float32, shape (N, th, tw); any intensity scale
    (the score is invariant to gain and offset).
  * masks: None (the whole template), one shared mask (th, tw), or one mask per template
    (N, th, tw). Masks are binarized at 0.5 (OpenCV weights non-binary masks; we do not).
  * scores: float32, shape (B, N, H - th + 1, W - tw + 1); ``scores[b, n, v, u]`` is the score of
    template n with its top-left pixel on pixel (column u, row v) of image b -- the layout of
    ``cv2.matchTemplate``. Values lie in [-1, 1].

With a mask M (binary) the score is OpenCV's masked TM_CCOEFF_NORMED::

    T' = M (T - sum(M T) / sum(M)),   I' = M (I_window - sum(M I_window) / sum(M))
    score = sum(T' I') / sqrt(sum(T'^2) sum(I'^2))

and windows whose variance is (numerically) zero score 0, with OpenCV's threshold.

Numerics: float32 cancellation in ``sum(M I^2) - sum(M I)^2 / sum(M)`` is kept small by centring
each image on its mean before the transforms; everything else is FFTs and elementwise maths, so
reduced matmul precision on GPUs (TF32) never enters the FFT path. The direct twin uses
``precision=HIGHEST`` for its contractions.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "NCCTemplates",
    "next_fast_len",
    "prepare_templates",
    "ncc_fft",
    "ncc_direct",
    "ncc_flops",
]

_HI = jax.lax.Precision.HIGHEST


def next_fast_len(n: int) -> int:
    """Smallest integer >= n whose prime factors are 2, 3, 5 and 7 (fast FFT sizes)."""
    if n < 1:
        raise ValueError(f"next_fast_len: n = {n} must be >= 1")
    m = n
    while True:
        k = m
        for p in (2, 3, 5, 7):
            while k % p == 0:
                k //= p
        if k == 1:
            return m
        m += 1


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NCCTemplates:
    """Templates pre-transformed for `ncc_fft` at one FFT size.

    Attributes:
      spectra: (N, Fh, Fw // 2 + 1) complex64, conj(rfft2(A)) with A = M (T - mean_M T), the
        zero-mean masked template zero-padded to the FFT size.
      mask_spectra: (Nm, Fh, Fw // 2 + 1) complex64, conj(rfft2(M)); Nm = 1 for a shared mask.
      norms: (N,) float32, ||A||_2.
      counts: (Nm,) float32, sum(M).
      template_shape: (th, tw), static.
      fft_shape: (Fh, Fw), static.
    """

    spectra: jax.Array
    mask_spectra: jax.Array
    norms: jax.Array
    counts: jax.Array
    template_shape: tuple[int, int] = dataclasses.field(metadata=dict(static=True))
    fft_shape: tuple[int, int] = dataclasses.field(metadata=dict(static=True))

    @property
    def num_templates(self) -> int:
        return self.spectra.shape[0]

    @property
    def shared_mask(self) -> bool:
        return self.mask_spectra.shape[0] == 1


def _check_float32(name: str, x: jax.Array, ndim: int) -> None:
    if not hasattr(x, "dtype") or x.dtype != jnp.float32:
        raise TypeError(f"{name} must be float32, got dtype {getattr(x, 'dtype', type(x))}")
    if x.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {tuple(x.shape)}")
    if any(s == 0 for s in x.shape):
        raise ValueError(f"{name} is empty: shape {tuple(x.shape)}")


def _masks_array(masks: jax.Array | None, num: int, th: int, tw: int) -> jax.Array:
    """Binary float32 masks of shape (Nm, th, tw), Nm in {1, num}."""
    if masks is None:
        return jnp.ones((1, th, tw), jnp.float32)
    masks = jnp.asarray(masks)
    if masks.shape == (th, tw):
        masks = masks[None]
    if masks.shape not in ((1, th, tw), (num, th, tw)):
        raise ValueError(
            f"masks must have shape ({th}, {tw}) or ({num}, {th}, {tw}), got {tuple(masks.shape)}"
        )
    return (masks > 0.5).astype(jnp.float32)


def prepare_templates(
    templates: jax.Array, *, masks: jax.Array | None = None, fft_shape: tuple[int, int]
) -> NCCTemplates:
    """Zero-mean, mask and Fourier-transform the templates once (reused for every image).

    Args:
      templates: (N, th, tw) float32.
      masks: None, (th, tw) or (N, th, tw); binarized at 0.5.
      fft_shape: (Fh, Fw), the FFT size; images passed to `ncc_fft` must fit inside it.

    Returns:
      The `NCCTemplates` pytree.
    """
    _check_float32("templates", templates, 3)
    num, th, tw = templates.shape
    fh, fw = (int(s) for s in fft_shape)
    if fh < th or fw < tw:
        raise ValueError(f"fft_shape {fft_shape} is smaller than the templates ({th}, {tw})")
    m = _masks_array(masks, num, th, tw)
    counts = jnp.sum(m, axis=(1, 2))
    mean = jnp.sum(m * templates, axis=(1, 2)) / jnp.maximum(counts, 1.0)
    a = m * (templates - mean[:, None, None])
    norms = jnp.sqrt(jnp.sum(a * a, axis=(1, 2)))
    spectra = jnp.conj(jnp.fft.rfft2(a, s=(fh, fw)))
    mask_spectra = jnp.conj(jnp.fft.rfft2(m, s=(fh, fw)))
    return NCCTemplates(
        spectra=spectra.astype(jnp.complex64),
        mask_spectra=mask_spectra.astype(jnp.complex64),
        norms=norms,
        counts=counts,
        template_shape=(th, tw),
        fft_shape=(fh, fw),
    )


_FLAT = 10.0 * float(np.finfo(np.float32).eps)


def _normalize(num: jax.Array, var: jax.Array, norm: jax.Array, raw2: jax.Array) -> jax.Array:
    """OpenCV's normalization, including its handling of (near) zero-variance windows: a window
    whose variance sum is <= min(0.5, 10 FLT_EPSILON sum(M I^2)) (raw, uncentred intensities)
    counts as flat and scores 0."""
    var = jnp.maximum(var, 0.0)
    flat = var <= jnp.minimum(0.5, _FLAT * raw2)
    t = jnp.where(flat, 0.0, jnp.sqrt(var) * norm)
    safe_t = jnp.where(t > 0, t, 1.0)
    return jnp.where(
        jnp.abs(num) < t,
        num / safe_t,
        jnp.where(jnp.abs(num) < 1.125 * t, jnp.sign(num), 0.0),
    )


def ncc_fft(prep: NCCTemplates, images: jax.Array, *, index: jax.Array | None = None) -> jax.Array:
    """Scores of templates over images by FFT correlation.

    Args:
      prep: templates from `prepare_templates`.
      images: (B, H, W) float32 with H <= Fh, W <= Fw of `prep.fft_shape`.
      index: None (all N templates) or (B, K) int32: for each image, the templates to score.

    Returns:
      (B, N or K, H - th + 1, W - tw + 1) float32 scores (see the module docstring).
    """
    _check_float32("images", images, 3)
    _, h, w = images.shape
    th, tw = prep.template_shape
    fh, fw = prep.fft_shape
    if h > fh or w > fw:
        raise ValueError(f"images of size ({h}, {w}) do not fit the FFT size {prep.fft_shape}")
    if h < th or w < tw:
        raise ValueError(f"images of size ({h}, {w}) are smaller than the templates ({th}, {tw})")
    oh, ow = h - th + 1, w - tw + 1
    with jax.named_scope("ncc_fft"):
        # Centre each image: the variance below is a difference of two large sums otherwise.
        mu = jnp.mean(images, axis=(1, 2), keepdims=True)
        x = images - mu
        fx = jnp.fft.rfft2(x, s=(fh, fw))  # (B, Fh, Fw')
        fx2 = jnp.fft.rfft2(x * x, s=(fh, fw))

        def corr(spec_a, spec_b):
            return jnp.fft.irfft2(spec_a * spec_b, s=(fh, fw))[..., :oh, :ow]

        if index is None:
            tspec = prep.spectra[None]  # (1, N, ...)
            norms = prep.norms[None]  # (1, N)
            mspec = prep.mask_spectra[None]
            counts = prep.counts[None]
        else:
            index = jnp.asarray(index, jnp.int32)
            if index.ndim != 2 or index.shape[0] != images.shape[0]:
                raise ValueError(f"index must have shape (B, K), got {tuple(index.shape)}")
            tspec = prep.spectra[index]  # (B, K, ...)
            norms = prep.norms[index]
            if prep.shared_mask:
                mspec = prep.mask_spectra[None]
                counts = prep.counts[None]
            else:
                mspec = prep.mask_spectra[index]
                counts = prep.counts[index]
        num = corr(fx[:, None], tspec)  # (B, N|K, oh, ow)
        s1 = corr(fx[:, None], mspec)  # (B, 1|N|K, oh, ow)
        s2 = corr(fx2[:, None], mspec)
        n = counts[..., None, None]
        var = s2 - s1 * s1 / jnp.maximum(n, 1.0)
        mu = mu[:, None]  # (B, 1, 1, 1)
        raw2 = s2 + 2.0 * mu * s1 + n * mu * mu
        return _normalize(num, var, norms[..., None, None], raw2)


def _patches(images: jax.Array, th: int, tw: int) -> jax.Array:
    """(B, oh, ow, th * tw) exact sliding windows (a gather, so no reduced precision anywhere)."""
    _, h, w = images.shape
    oh, ow = h - th + 1, w - tw + 1
    rows = jnp.arange(oh)[:, None, None, None] + jnp.arange(th)[None, None, :, None]
    cols = jnp.arange(ow)[None, :, None, None] + jnp.arange(tw)[None, None, None, :]
    return images[:, rows, cols].reshape(images.shape[0], oh, ow, th * tw)


def ncc_direct(
    images: jax.Array, templates: jax.Array, *, masks: jax.Array | None = None
) -> jax.Array:
    """The direct twin of `ncc_fft`: explicit windows and two-pass statistics.

    Args:
      images: (B, H, W) float32.
      templates: (N, th, tw) float32.
      masks: None, (th, tw) or (N, th, tw); binarized at 0.5.

    Returns:
      (B, N, H - th + 1, W - tw + 1) float32 scores. Memory grows as B H W th tw: tests only.
    """
    _check_float32("images", images, 3)
    _check_float32("templates", templates, 3)
    num, th, tw = templates.shape
    _, h, w = images.shape
    if h < th or w < tw:
        raise ValueError(f"images of size ({h}, {w}) are smaller than the templates ({th}, {tw})")
    m = _masks_array(masks, num, th, tw)
    m = jnp.broadcast_to(m, (num, th, tw)).reshape(num, th * tw)
    t = templates.reshape(num, th * tw)
    mu = jnp.mean(images, axis=(1, 2), keepdims=True)
    x = images - mu
    p = _patches(x, th, tw)  # (B, oh, ow, k)
    raw = _patches(images, th, tw)

    def one(args):
        mk, tk = args
        cnt = jnp.maximum(jnp.sum(mk), 1.0)
        a = mk * (tk - jnp.sum(mk * tk) / cnt)
        pm = jnp.einsum("bvuk,k->bvu", p, mk, precision=_HI) / cnt
        d = mk * (p - pm[..., None])
        numer = jnp.einsum("bvuk,k->bvu", d, a, precision=_HI)
        var = jnp.einsum("bvuk,bvuk->bvu", d, d, precision=_HI)
        raw2 = jnp.einsum("bvuk,k->bvu", raw * raw, mk, precision=_HI)
        return _normalize(numer, var, jnp.sqrt(jnp.sum(a * a)), raw2)

    out = jax.lax.map(one, (m, t))  # (N, B, oh, ow)
    return jnp.moveaxis(out, 0, 1)


def ncc_flops(
    num_images: int, num_templates: int, fft_shape: tuple[int, int], *, shared_mask: bool = True
) -> dict[str, float]:
    """Counted work of `ncc_fft` (all templates): FFT flops (5 n log2 n per complex transform,
    half for real ones) and the bytes its arrays move, for runtime models and roofline notes."""
    fh, fw = fft_shape
    n = fh * fw
    spec = fh * (fw // 2 + 1)
    fft = 2.5 * n * np.log2(n)  # one real 2-D FFT
    per_image_fft = 2 + num_templates + (2 if shared_mask else 2 * num_templates)
    flops = num_images * (per_image_fft * fft + 6 * spec * num_templates)
    # bytes: spectra products written + read by the inverse FFT, real outputs written + read.
    byts = num_images * num_templates * (2 * 8 * spec + 2 * 4 * n) + num_templates * 8 * spec
    return {"flops": float(flops), "bytes": float(byts), "fft_per_image": float(per_image_fft)}
