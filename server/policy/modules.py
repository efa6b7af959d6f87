"""Building blocks of the flow policy: image resizing and shift augmentation,
the per-camera CNN, the flow-time embedding and a mean/std normalizer.

Everything that touches images stays differentiable in them, because the codec
is trained through the policy's loss.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def resize(images: torch.Tensor, size: int) -> torch.Tensor:
    """(N, 3, H, W) -> (N, 3, size, size) by area averaging (exact 2x2 means for 128 -> 64).

    Area averaging, not bilinear, so that downscaling does not alias: codec
    artefacts then reach the policy the way the policy's own training data did.
    """
    if images.shape[-2:] == (size, size):
        return images
    return F.interpolate(images, size=(size, size), mode="area")


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None) -> torch.Tensor:
    """DrQ-style augmentation: pad by replication, crop back at a random integer offset.

    Per image, drawn from ``generator`` so a training step is reproducible. Done
    with ``grid_sample`` at pixel centres, which is an exact crop and keeps the
    gradient to every input pixel.
    """
    if pad <= 0:
        return images
    n, _, h, w = images.shape
    if h != w:
        raise ValueError(f"random_shift expects square images, got {h}x{w}")
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    eps = 1.0 / (h + 2 * pad)
    base = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * pad, device=images.device)[:h]
    grid_y, grid_x = torch.meshgrid(base, base, indexing="ij")
    grid = torch.stack([grid_x, grid_y], dim=-1).unsqueeze(0).expand(n, h, h, 2)
    shift = torch.randint(0, 2 * pad + 1, (n, 1, 1, 2), generator=generator).to(images.device)
    grid = grid + shift.to(images.dtype) * (2.0 / (h + 2 * pad))
    return F.grid_sample(padded, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


class SpatialSoftmax(nn.Module):
    """Expected image coordinates of ``k`` learned keypoint maps (Levine et al. 2016).

    Average pooling keeps *what* is in view but blurs *where*; the soft-argmax
    keeps object positions to sub-cell precision, which grasping needs.
    """

    def __init__(self, channels: int, k: int):
        super().__init__()
        self.keypoints = nn.Conv2d(channels, k, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C, h, w) -> (N, 2k) coordinates in [-1, 1]."""
        n, _, h, w = x.shape
        attn = self.keypoints(x).flatten(2).softmax(dim=-1)  # (N, k, h*w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        coords = torch.stack([grid_x.flatten(), grid_y.flatten()], dim=-1)  # (h*w, 2)
        return (attn @ coords).flatten(1)


class CameraEncoder(nn.Module):
    """Small strided CNN shared by all cameras: ``pool x pool`` average-pooled feature
    tokens, plus one token of ``keypoints`` soft-argmax coordinates when asked."""

    def __init__(self, channels: tuple[int, ...], strides: tuple[int, ...], pool: int,
                 d_model: int, keypoints: int = 0):
        super().__init__()
        if len(channels) != len(strides):
            raise ValueError(f"{len(channels)} conv widths but {len(strides)} strides")
        layers: list[nn.Module] = []
        c_in = 3
        for c, stride in zip(channels, strides, strict=True):
            layers += [nn.Conv2d(c_in, c, 3, stride=stride, padding=1),
                       nn.GroupNorm(min(8, c), c), nn.GELU()]
            c_in = c
        self.net = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(pool)
        self.proj = nn.Linear(c_in, d_model)
        self.softmax = SpatialSoftmax(c_in, keypoints) if keypoints > 0 else None
        self.keypoint_proj = nn.Linear(2 * keypoints, d_model) if keypoints > 0 else None
        self.tokens = pool * pool + (1 if keypoints > 0 else 0)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, h, w) in [0, 1] -> (N, tokens, d_model)."""
        x = self.net(images * 2.0 - 1.0)
        tokens = self.proj(self.pool(x).flatten(2).transpose(1, 2))
        if self.softmax is None:
            return tokens
        keypoints = self.keypoint_proj(self.softmax(x))[:, None, :]
        return torch.cat([tokens, keypoints], dim=1)


class TimeEmbedding(nn.Module):
    """Sinusoidal embedding of the flow time t in [0, 1], then an MLP."""

    def __init__(self, d_model: int):
        super().__init__()
        self.d_model = d_model
        self.mlp = nn.Sequential(nn.Linear(d_model, d_model), nn.GELU(),
                                 nn.Linear(d_model, d_model))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.d_model // 2
        freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=t.device) / half)
        angles = t[:, None] * 1000.0 * freqs[None, :]
        emb = torch.cat([angles.sin(), angles.cos()], dim=-1)
        return self.mlp(emb)


class Normalizer(nn.Module):
    """(x - mean) / std with dataset statistics kept as buffers (saved with the weights)."""

    def __init__(self, dim: int, min_std: float = 1e-2):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.min_std = min_std

    def set_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.mean.copy_(mean.to(self.mean))
        # A dimension the experts never move (std ~ 0) would otherwise blow up.
        self.std.copy_(std.to(self.std).clamp_min(self.min_std))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean
