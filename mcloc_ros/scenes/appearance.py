"""Render-to-camera domain shift: a render made to look like a camera photo."""
from __future__ import annotations

import numpy as np


def domain_shift(rgb: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """A render made to look like a camera image: exposure, gamma, colour cast, vignetting,
    slight blur, sensor noise. rgb: (H, W, 3) or (N, H, W, 3) uint8 -> same shape, uint8."""
    from scipy.ndimage import gaussian_filter

    img = np.asarray(rgb)
    if img.dtype != np.uint8 or img.ndim not in (3, 4) or img.shape[-1] != 3:
        raise ValueError(f"rgb must be (H, W, 3) or (N, H, W, 3) uint8, got {img.shape} {img.dtype}")
    if not (np.isfinite(strength) and strength >= 0):
        raise ValueError(f"invalid strength {strength}: expected a finite value >= 0")
    if img.ndim == 4:
        return np.stack([domain_shift(im, rng, strength) for im in img])
    s = float(strength)
    x = img.astype(np.float32) / 255.0
    h, w = x.shape[:2]
    gamma = float(np.exp(rng.normal(0, 0.12 * s)))
    gain = float(np.exp(rng.normal(0, 0.20 * s)))
    cast = np.exp(rng.normal(0, 0.06 * s, 3)).astype(np.float32)
    x = np.power(x, gamma) * gain * cast + 0.015 * s  # black level
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    x *= (1 - 0.12 * s * r2 / 2)[..., None]
    sigma = float(rng.uniform(0.4, 0.9) * s)
    if sigma > 0.05:
        x = gaussian_filter(x, sigma=(sigma, sigma, 0))
    noise_std = float(rng.uniform(0.008, 0.02) * s)
    x = x + rng.normal(0, 1, x.shape).astype(np.float32) * noise_std * np.sqrt(np.clip(x, 0.02, 1.0) + 0.05)
    return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)
