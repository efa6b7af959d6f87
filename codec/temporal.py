"""Temporal prior: entropy parameters of a frame predicted from the frame before it.

Both ends of a stream keep the previous frame's decoded hyper-latent ``z_hat`` and
its decoded, masked latent ``y_hat`` (the stream's memory, cleared by a refresh).
The hyperprior alone codes every frame from scratch; here

- ``z_t`` is coded with a Gaussian whose mean and scale a small network predicts
  from ``z_hat_{t-1}`` (instead of the factorized density), and
- ``y_t``'s symbols ``round(y_t - mu_t)`` are coded with a Gaussian whose mean and
  scale are predicted from the hyperprior's own ``mu_t, sigma_t`` **and** the
  previous frame's residual ``(y_hat_{t-1} - mu_t)`` where it was kept.

The quantization is unchanged (symbols stay relative to the hyperprior mean), so a
frame decodes to exactly the image the backbone (or SPARC point) would give: the
prior changes only how many bits the same symbols cost. A refresh frame has no
memory and is coded by the backbone's own entropy models. This is conditional
coding in the sense of DCVC (Li et al. 2021), applied to the entropy model only.
Both heads start as the identity of the backbone (zero-initialized last layers).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from codec.layers import conv


class TemporalPrior(nn.Module):
    def __init__(self, N: int, M: int, width: int = 192, z_width: int = 128):
        super().__init__()
        self.N, self.M = N, M
        self.y_net = nn.Sequential(
            conv(4 * M, width, 3, 1), nn.LeakyReLU(inplace=True),
            conv(width, width, 1, 1), nn.LeakyReLU(inplace=True),
            conv(width, 2 * M, 1, 1),
        )
        self.z_net = nn.Sequential(
            conv(N, z_width, 1, 1), nn.LeakyReLU(inplace=True),
            conv(z_width, z_width, 1, 1), nn.LeakyReLU(inplace=True),
            conv(z_width, 2 * N, 1, 1),
        )
        for head in (self.y_net[-1], self.z_net[-1]):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def y_params(self, means: torch.Tensor, scales: torch.Tensor, prev_y_hat: torch.Tensor,
                 prev_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(offsets, scales) of the symbols round(y - means), all (B, M, h, w).

        ``prev_y_hat`` is the previous frame's decoded latent (0 where it was masked),
        ``prev_mask`` its mask; ``means``/``scales`` the current hyperprior output.
        """
        residual = (prev_y_hat - means) * prev_mask
        log_scales = torch.log(scales.clamp_min(0.11))
        d, s = self.y_net(torch.cat([residual, prev_mask, means, log_scales], 1)).chunk(2, 1)
        return d, torch.exp(log_scales + s)

    def z_params(self, prev_z_symbols: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(means, scales) of z's symbols (integers around the bottleneck's medians),
        from the previous frame's symbols; (B, N, h, w)."""
        d, s = self.z_net(prev_z_symbols).chunk(2, 1)
        return prev_z_symbols + d, torch.exp(s + math.log(0.5))
