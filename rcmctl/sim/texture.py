"""Procedural tissue texture: pink parenchyma, mottling and a vessel network.

The texture gives the laparoscope view the texture a perception model needs
(and that simulated bleeding can hide); it is deterministic given the seed.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rcmctl.errors import SimError


def _band_noise(rng: np.random.Generator, size: int, cycles: float) -> NDArray[np.float64]:
    """Periodic noise with most power near `cycles` periods per image, unit std."""
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size) * size
    r = np.hypot(f[:, None], f[None, :])
    spectrum = np.exp(-0.5 * ((r - cycles) / (0.5 * cycles)) ** 2)
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * spectrum))
    return out / (out.std() + 1e-12)


def tissue_texture(size: int = 512, seed: int = 0) -> NDArray[np.uint8]:
    """An RGB tissue texture (size, size, 3), uint8, tileable.

    Vessels are the zero level sets of band-limited noise (thin dark-red ridges
    exp(-(n / w)^2)); mottling is low-frequency brightness noise.
    """
    if int(size) != size or size < 16:
        raise SimError(f"texture size must be an integer >= 16 [px], got {size}")
    rng = np.random.default_rng(seed)
    base = np.array([0.78, 0.38, 0.36])
    mottle = 0.08 * _band_noise(rng, size, 6.0) + 0.04 * _band_noise(rng, size, 20.0)
    img = base[None, None, :] * (1.0 + mottle[..., None])
    vessel_color = np.array([0.45, 0.06, 0.10])
    for cycles, width, strength in ((4.0, 0.05, 0.85), (10.0, 0.035, 0.6), (24.0, 0.03, 0.35)):
        ridge = np.exp(-((_band_noise(rng, size, cycles) / width) ** 2))
        a = (strength * ridge)[..., None]
        img = (1.0 - a) * img + a * vessel_color[None, None, :]
    # specular-looking fat spots
    fat = np.clip(_band_noise(rng, size, 14.0) - 2.2, 0.0, None)[..., None]
    img = img + 0.6 * fat * np.array([0.9, 0.8, 0.5])[None, None, :]
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
