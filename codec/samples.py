"""Sample images for benchmarks and tests when no recorded camera frames are at hand."""

from __future__ import annotations

import numpy as np


def natural_image(size: int = 128, seed: int = 0) -> np.ndarray:
    """Smooth gradients, a few flat discs and mild noise: a stand-in for a camera frame."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    img = np.stack([0.5 + 0.4 * np.sin(3 * xx + seed), 0.3 + 0.5 * yy, 0.6 - 0.3 * xx * yy], -1)
    for _ in range(4):
        cy, cx, r = rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), rng.uniform(0.05, 0.15)
        img[(yy - cy) ** 2 + (xx - cx) ** 2 < r * r] = rng.uniform(0, 1, 3)
    img += rng.normal(0, 0.01, img.shape)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)
