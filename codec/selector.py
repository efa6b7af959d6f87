"""SPARC's temporal mask selector S_omega (paper §4.1, appendix Table 5).

Input: the memory H_t = {u_{t-L}, ..., u_t} of hyper-decoder penultimate features,
each augmented with a learned temporal embedding, concatenated over time and
linearly projected to the model width, plus a learned camera embedding and a 2-D
sinusoidal position code. Two pre-norm transformer blocks (8 heads, MLP 4x) with
FiLM from the robot state in every block. Output: one logit per entry of y.
Training binarizes with a straight-through Gumbel-softmax; inference thresholds.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def position_code(h: int, w: int, dim: int, dtype=torch.float32) -> torch.Tensor:
    """Fixed 2-D sinusoidal code (h*w, dim), so any image size works."""
    quarter = dim // 4
    freq = torch.exp(-math.log(10000.0) * torch.arange(quarter, dtype=torch.float64) / quarter)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64),
                            torch.arange(w, dtype=torch.float64), indexing="ij")
    parts = []
    for coord in (ys.reshape(-1, 1), xs.reshape(-1, 1)):
        parts += [torch.sin(coord * freq), torch.cos(coord * freq)]
    code = torch.cat(parts, dim=1)
    if code.shape[1] < dim:
        code = torch.cat([code, torch.zeros(h * w, dim - code.shape[1], dtype=code.dtype)], 1)
    return code.to(dtype)


class FiLMBlock(nn.Module):
    """Pre-norm transformer block whose normalized inputs are modulated by the state."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int, state_dim: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(),
                                 nn.Linear(mlp_ratio * dim, dim))
        self.film = nn.Linear(state_dim, 4 * dim)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)

    def forward(self, x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        g1, b1, g2, b2 = self.film(state).unsqueeze(1).chunk(4, dim=-1)
        h = self.norm1(x) * (1 + g1) + b1
        x = x + self.attn(h, h, h, need_weights=False)[0]
        h = self.norm2(x) * (1 + g2) + b2
        return x + self.mlp(h)


class TemporalMaskSelector(nn.Module):
    def __init__(self, u_channels: int, latent_channels: int, state_dim: int = 9,
                 history: int = 1, num_cameras: int = 3, dim: int | None = None,
                 layers: int = 2, heads: int = 8, mlp_ratio: int = 4, tau: float = 1.0):
        super().__init__()
        self.slots = history + 1  # L + 1 features in the memory
        self.dim = dim or latent_channels
        self.tau = tau
        self.temporal = nn.Parameter(torch.zeros(self.slots, u_channels))
        nn.init.normal_(self.temporal, std=0.02)
        self.proj = nn.Linear(self.slots * u_channels, self.dim)
        self.camera = nn.Embedding(num_cameras, self.dim)
        nn.init.normal_(self.camera.weight, std=0.02)
        self.blocks = nn.ModuleList(
            FiLMBlock(self.dim, heads, mlp_ratio, state_dim) for _ in range(layers)
        )
        self.norm = nn.LayerNorm(self.dim)
        self.head = nn.Linear(self.dim, latent_channels)
        # Start by keeping everything: a positive bias means "transmit" at init.
        nn.init.constant_(self.head.bias, 2.0)

    def forward(self, memory: torch.Tensor, state: torch.Tensor, camera: torch.Tensor):
        """memory (B, L+1, C_u, h, w) oldest first, state (B, S), camera (B,) -> (B, M, h, w)."""
        b, t, c, h, w = memory.shape
        if t != self.slots:
            raise ValueError(f"selector expects {self.slots} memory slots, got {t}")
        x = memory + self.temporal.view(1, t, c, 1, 1).to(memory.dtype)
        x = x.permute(0, 3, 4, 1, 2).reshape(b, h * w, t * c)
        x = self.proj(x) + self.camera(camera).unsqueeze(1)
        x = x + position_code(h, w, self.dim, x.dtype).unsqueeze(0)
        for block in self.blocks:
            x = block(x, state)
        logits = self.head(self.norm(x))
        return logits.transpose(1, 2).reshape(b, -1, h, w)

    def gumbel_mask(self, logits: torch.Tensor,
                    generator: torch.Generator | None = None) -> torch.Tensor:
        """Binary straight-through Gumbel-softmax (two-class, logistic noise)."""
        uniform = torch.rand(logits.shape, generator=generator, dtype=logits.dtype,
                             device=logits.device).clamp(1e-6, 1 - 1e-6)
        noise = torch.log(uniform) - torch.log1p(-uniform)
        soft = torch.sigmoid((logits + noise) / self.tau)
        hard = (soft > 0.5).to(soft.dtype)
        return hard + soft - soft.detach()


def hard_mask(logits: torch.Tensor, ratio: float | None = None) -> torch.Tensor:
    """Inference mask: ``logits > 0``, or keep the top (1 - ratio) entries of each image.

    Uses a stable sort so that both ends break ties by position identically.
    """
    if ratio is None:
        return (logits > 0).to(logits.dtype)
    if not 0.0 <= ratio <= 1.0:
        raise ValueError(f"mask ratio must be in [0, 1], got {ratio}")
    flat = logits.flatten(1)
    n = flat.shape[1]
    keep = n - int(round(ratio * n))
    order = torch.argsort(flat, dim=1, descending=True, stable=True)
    mask = torch.zeros_like(flat)
    mask.scatter_(1, order[:, :keep], 1.0)
    return mask.view_as(logits)
