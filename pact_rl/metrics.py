"""Image-quality metrics: PSNR, SSIM (Gaussian window) and PSNR over a pixel mask, in plain torch.

Both take float images in [0, 1] (or uint8 in [0, 255], converted) shaped [B, C, H, W] (or
[C, H, W]) and return one value per image ([B]); SSIM is differentiable, so ``1 - ssim(x, y)``
also serves as a loss term.

SSIM follows Wang et al. (2004) with the usual constants: an 11 x 11 Gaussian window of sigma 1.5
(shrunk to the largest odd size that fits images smaller than 11 px), K1 = 0.01, K2 = 0.03,
data range 1, "valid" filtering (no padding), the SSIM map averaged over pixels and channels —
the same definition as ``skimage.metrics.structural_similarity(..., gaussian_weights=True,
sigma=1.5, use_sample_covariance=False, data_range=1)`` up to its border handling.

``masked_mse`` / ``masked_psnr`` restrict the error to the pixels of a bool mask ``[B, H, W]``
(e.g. the task objects' pixels, ``pact_rl.data.object_masks``): the mean over the masked pixels
and all channels, per image, NaN where an image's mask is empty. ``pooled_masked_psnr`` is the
PSNR of the squared error summed over every masked pixel of a batch (a frame with a big object
weighs more).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def _as_float(x: torch.Tensor) -> torch.Tensor:
    if x.dim() == 3:
        x = x.unsqueeze(0)
    if x.dim() != 4:
        raise ValueError(f"images must be [B, C, H, W] or [C, H, W], got shape {tuple(x.shape)}")
    if x.dtype == torch.uint8:
        return x.float() / 255.0
    return x.float()


def psnr(x: torch.Tensor, y: torch.Tensor, data_range: float = 1.0) -> torch.Tensor:
    """Peak signal-to-noise ratio per image, in dB: ``10 log10(data_range^2 / MSE)``;
    ``inf`` where the images are identical."""
    x, y = _as_float(x), _as_float(y)
    if x.shape != y.shape:
        raise ValueError(f"shape mismatch {tuple(x.shape)} vs {tuple(y.shape)}")
    mse = (x - y).pow(2).flatten(1).mean(1)
    return 10.0 * torch.log10(data_range ** 2 / mse)  # mse == 0 -> inf


def gaussian_window(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Normalised 1-D Gaussian of ``size`` taps."""
    t = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-(t ** 2) / (2 * sigma ** 2))
    return g / g.sum()


def ssim(x: torch.Tensor, y: torch.Tensor, data_range: float = 1.0, window_size: int = 11,
         sigma: float = 1.5, k1: float = 0.01, k2: float = 0.03) -> torch.Tensor:
    """Structural similarity per image (mean of the SSIM map over pixels and channels); 1.0 for
    identical images. Differentiable."""
    x, y = _as_float(x), _as_float(y)
    if x.shape != y.shape:
        raise ValueError(f"shape mismatch {tuple(x.shape)} vs {tuple(y.shape)}")
    _, c, h, w = x.shape
    size = min(window_size, h, w)
    size -= 1 - size % 2  # odd
    g = gaussian_window(size, sigma).to(x.device)
    gh = g.view(1, 1, size, 1).expand(c, 1, size, 1)
    gw = g.view(1, 1, 1, size).expand(c, 1, 1, size)

    def blur(t):  # separable depthwise Gaussian filter, "valid" border
        return F.conv2d(F.conv2d(t, gh, groups=c), gw, groups=c)

    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    # float32 even under autocast: in bf16 the variances E[x^2] - E[x]^2 cancel to <= 0 on flat
    # regions and the ratio below becomes inf
    with torch.autocast(device_type=x.device.type, enabled=False):
        mx, my = blur(x), blur(y)
        sxx = blur(x * x) - mx * mx
        syy = blur(y * y) - my * my
        sxy = blur(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return s.flatten(1).mean(1)


def psnr_from_mse(mse: float, data_range: float = 1.0) -> float:
    """PSNR in dB of a mean squared error (``inf`` for 0)."""
    return math.inf if mse == 0 else 10.0 * math.log10(data_range ** 2 / mse)


def _check_mask(mask: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``mask`` as bool ``[B, H, W]`` matching images ``x`` ``[B, C, H, W]``."""
    if not isinstance(mask, torch.Tensor):
        mask = torch.as_tensor(mask)
    if mask.dim() == 2:
        mask = mask.unsqueeze(0)
    if mask.dim() == 4 and mask.shape[1] == 1:
        mask = mask[:, 0]
    if mask.dim() != 3 or mask.shape[0] != x.shape[0] or tuple(mask.shape[1:]) != tuple(x.shape[2:]):
        raise ValueError(f"mask: expected shape [B, H, W] = {[x.shape[0], *x.shape[2:]]} (or [H, W] for one "
                         f"image), got {list(mask.shape)}")
    if mask.dtype != torch.bool:
        raise ValueError(f"mask: expected a bool tensor, got dtype {mask.dtype}")
    return mask.to(x.device)


def masked_mse(x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mse [B], pixels [B])``: per image the mean squared error over the pixels where the bool
    ``mask`` ``[B, H, W]`` (or ``[H, W]``) is true, all channels; ``pixels`` counts those pixels
    (``mse`` is NaN where it is 0). Images as :func:`psnr` takes them."""
    x, y = _as_float(x), _as_float(y)
    if x.shape != y.shape:
        raise ValueError(f"shape mismatch {tuple(x.shape)} vs {tuple(y.shape)}")
    m = _check_mask(mask, x)
    pixels = m.flatten(1).sum(1)
    se = ((x - y).pow(2) * m.unsqueeze(1)).flatten(1).sum(1)
    return se / (pixels * x.shape[1]), pixels  # 0 / 0 -> NaN


def masked_psnr(x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor, data_range: float = 1.0) -> torch.Tensor:
    """PSNR per image over the masked pixels only (:func:`masked_mse`), in dB: ``inf`` where they
    are identical, NaN where the mask is empty."""
    mse, _ = masked_mse(x, y, mask)
    return 10.0 * torch.log10(data_range ** 2 / mse)


def pooled_masked_psnr(x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor, data_range: float = 1.0) -> float:
    """PSNR (dB) of the squared error pooled over every masked pixel of the batch (NaN for an empty mask)."""
    mse, pixels = masked_mse(x, y, mask)
    total = int(pixels.sum())
    if total == 0:
        return math.nan
    se = float((torch.nan_to_num(mse) * pixels).sum())
    return psnr_from_mse(se / total, data_range)


def object_psnr_summary(x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> dict:
    """The object-region PSNR of a set of images (``x`` vs ``y`` ``[N, C, H, W]``, bool ``mask``
    ``[N, H, W]``): ``{"psnr_object"``: mean of the finite per-image :func:`masked_psnr` over the
    images whose mask is not empty (``None`` if none is; ``inf`` if all of them are identical),
    ``"psnr_object_pooled"``: :func:`pooled_masked_psnr`, ``"object_frames"``: how many images have
    masked pixels, ``"object_pixels"``: their mean masked pixel count``}``."""
    x, y = _as_float(x), _as_float(y)
    m = _check_mask(mask, x)
    has = m.flatten(1).any(1)
    if not bool(has.any()):
        return {"psnr_object": None, "psnr_object_pooled": None, "object_frames": 0, "object_pixels": 0.0}
    p = masked_psnr(x[has], y[has], m[has])
    finite = p[torch.isfinite(p)]
    return {"psnr_object": float(finite.mean()) if len(finite) else math.inf,
            "psnr_object_pooled": pooled_masked_psnr(x[has], y[has], m[has]),
            "object_frames": int(has.sum()), "object_pixels": float(m[has].flatten(1).sum(1).float().mean())}
