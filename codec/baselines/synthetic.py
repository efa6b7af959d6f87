"""A deterministic synthetic scene for codec tests and quick benchmarks.

Natural images are smooth regions separated by edges, with some texture and
sensor noise; flat colour fields or white noise both mislead a codec
comparison. This card has a lit gradient backdrop, a textured "table", shaded
objects with soft and hard edges and mild noise; ``t`` moves the objects a few
pixels per step, like a robot arm in a camera stream.
"""

from __future__ import annotations

import numpy as np


def synthetic_frame(height: int = 128, width: int = 128, t: int = 0, seed: int = 0) -> np.ndarray:
    """An HxWx3 uint8 RGB frame; the same arguments always give the same pixels."""
    if height < 1 or width < 1:
        raise ValueError(f"synthetic_frame: size {height}x{width} must be positive")
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    u, v = x / width, y / height
    img = np.empty((height, width, 3))
    # Backdrop: a vertical light falloff with a warm-to-cool horizontal tint.
    img[..., 0] = 150 + 60 * u - 40 * v
    img[..., 1] = 160 - 30 * v
    img[..., 2] = 190 - 50 * u
    # Table top on the lower third, with a wood-like low-frequency grain.
    table = v > 0.62
    grain = 12 * np.sin(2 * np.pi * (6 * u + 1.5 * np.sin(2 * np.pi * 2 * v)))
    img[table] = np.stack([120 + grain, 85 + 0.6 * grain, 55 + 0.3 * grain], -1)[table]
    _disc(img, u, v, cx=0.30 + 0.02 * t, cy=0.55, r=0.14, colour=(200, 40, 35))
    _disc(img, u, v, cx=0.72 - 0.015 * t, cy=0.40, r=0.09, colour=(40, 150, 70))
    # A box with a hard edge (the gripper, say), sliding down.
    top = 0.10 + 0.01 * t
    box = (u > 0.48) & (u < 0.62) & (v > top) & (v < top + 0.22)
    img[box] = (70, 70, 85)
    noise = np.random.default_rng(seed + 7919 * t).normal(0.0, 2.0, img.shape)
    return np.clip(img + noise, 0, 255).round().astype(np.uint8)


def _disc(img: np.ndarray, u: np.ndarray, v: np.ndarray, cx: float, cy: float, r: float,
          colour: tuple[int, int, int]) -> None:
    """A shaded ball: Lambert-like shading and an anti-aliased rim."""
    d = np.hypot(u - cx, v - cy) / r
    alpha = np.clip((1.0 - d) * 20.0, 0.0, 1.0)[..., None]
    shade = np.clip(1.15 - 0.6 * np.hypot(u - cx + 0.4 * r, v - cy + 0.4 * r) / r, 0.35, 1.2)
    ball = np.asarray(colour, dtype=np.float64) * shade[..., None]
    img[...] = img * (1 - alpha) + ball * alpha
