"""Rate losses of SPARC (paper §4.2)."""

from __future__ import annotations

import torch


def masked_rate_loss(b: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """l_rate(y; m) = (1/N) sum_j m_j b_j, per sample. b, m: (B, ...)."""
    return (m * b).flatten(1).mean(1)


def tilted_rate_loss(b: torch.Tensor, m: torch.Tensor, alpha: float = 0.4,
                     eps: float = 1e-6) -> torch.Tensor:
    """Tilted rate loss, eq. (5): ((1/N) sum m_j b_j^alpha) * sum b_j / sum b_j^alpha.

    ``b`` is the local bit vector (bits per latent entry, eq. 3), ``m`` the mask, both
    (B, ...) for one camera; returns one value per sample. ``alpha`` in [0, 1]
    compresses the dynamic range of the bit penalties so that the selector is not
    pushed to drop exactly the rare, expensive entries; alpha = 1 is the plain masked
    rate. The normalization keeps the scale comparable across alpha.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    b = b.flatten(1).clamp_min(eps)
    m = m.flatten(1)
    b_alpha = b ** alpha
    return (m * b_alpha).mean(1) * b.sum(1) / b_alpha.sum(1)


def multi_camera_tilted_rate(bits: list[torch.Tensor], masks: list[torch.Tensor],
                             alpha: float = 0.4) -> torch.Tensor:
    """Per-camera tilted rate losses, summed over cameras (paper §4.2), per sample."""
    if len(bits) != len(masks):
        raise ValueError(f"{len(bits)} bit tensors for {len(masks)} masks")
    return sum(tilted_rate_loss(b, m, alpha) for b, m in zip(bits, masks, strict=True))
