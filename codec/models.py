"""Mean-scale hyperprior backbone (Ballé et al. 2018, Minnen et al. 2018).

Names follow the papers: ``g_a``/``g_s`` analysis/synthesis, ``h_a``/``h_s``
hyper-analysis/synthesis, ``y`` latent, ``z`` hyper-latent, ``u`` the
hyper-decoder's penultimate feature that SPARC's mask selector reads.
The latent ``y`` lives at 1/16 of the image size and ``z`` at 1/64, so images must
be a multiple of 64 on each side.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn

from codec.entropy import EntropyBottleneck, GaussianConditional
from codec.layers import GDN, conv, deconv

SIZE_MULTIPLE = 64


@dataclass(frozen=True)
class BackboneConfig:
    N: int = 128  # channels of the transforms and of z
    M: int = 192  # channels of y

    @property
    def u_channels(self) -> int:
        return self.M * 3 // 2

    def to_dict(self) -> dict:
        return asdict(self)


class MeanScaleHyperprior(nn.Module):
    def __init__(self, cfg: BackboneConfig = BackboneConfig()):
        super().__init__()
        self.cfg = cfg
        N, M, U = cfg.N, cfg.M, cfg.u_channels
        self.g_a = nn.Sequential(
            conv(3, N), GDN(N), conv(N, N), GDN(N), conv(N, N), GDN(N), conv(N, M)
        )
        self.g_s = nn.Sequential(
            deconv(M, N), GDN(N, inverse=True), deconv(N, N), GDN(N, inverse=True),
            deconv(N, N), GDN(N, inverse=True), deconv(N, 3),
        )
        self.h_a = nn.Sequential(
            conv(M, N, 3, 1), nn.LeakyReLU(inplace=True), conv(N, N), nn.LeakyReLU(inplace=True),
            conv(N, N),
        )
        # h_s is split so that its penultimate feature u is exposed (SPARC §4.1).
        self.h_s_body = nn.Sequential(
            deconv(N, M), nn.LeakyReLU(inplace=True), deconv(M, U), nn.LeakyReLU(inplace=True),
        )
        self.h_s_head = conv(U, 2 * M, 3, 1)
        self.entropy_bottleneck = EntropyBottleneck(N)
        self.gaussian_conditional = GaussianConditional()

    def hyper_synthesis(self, z_hat: torch.Tensor):
        """z_hat -> (means, scales, u)."""
        u = self.h_s_body(z_hat)
        means, scales = self.h_s_head(u).chunk(2, dim=1)
        return means, scales, u

    def forward(self, x: torch.Tensor) -> dict:
        """Training/analysis pass: x in [0, 1], (B, 3, H, W).

        Returns x_hat, likelihoods of y and z, per-entry bits ``b`` of y (the local bit
        vector of SPARC eq. 3) and the tensors SPARC builds on.
        """
        y = self.g_a(x)
        z = self.h_a(y)
        z_hat, z_lik = self.entropy_bottleneck(z)
        means, scales, u = self.hyper_synthesis(z_hat)
        y_hat, y_lik = self.gaussian_conditional(y, scales, means)
        x_hat = self.g_s(y_hat)
        return {
            "x_hat": x_hat, "y": y, "y_hat": y_hat, "z_hat": z_hat, "u": u,
            "means": means, "scales": scales,
            "likelihoods": {"y": y_lik, "z": z_lik},
            "b": -torch.log2(y_lik),
        }

    def update(self, find_medians: bool = True) -> None:
        """Build the coding tables; required before any compress/decompress (see
        EntropyBottleneck.update for ``find_medians``)."""
        self.entropy_bottleneck.update(find_medians)
        self.gaussian_conditional.update()


def bpp(likelihoods: dict[str, torch.Tensor], num_pixels: int) -> torch.Tensor:
    """Rate in bits per pixel, per image: sum of -log2 p over y and z."""
    total = sum(-torch.log2(lik).flatten(1).sum(1) for lik in likelihoods.values())
    return total / num_pixels


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def latent_shape(height: int, width: int, cfg: BackboneConfig) -> tuple[int, int, int]:
    return cfg.M, height // 16, width // 16


def hyper_shape(height: int, width: int, cfg: BackboneConfig) -> tuple[int, int, int]:
    return cfg.N, math.ceil(height / 64), math.ceil(width / 64)
