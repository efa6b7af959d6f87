"""SPARC: the hyperprior backbone plus the temporal mask selector, and its coding.

The coding functions here are the single definition of what a frame's bits mean;
the stream objects in :mod:`codec.learned` only hold the per-camera memory and
pack/unpack the payload. Everything both ends must agree on (hyper-synthesis,
scale indices, mask, synthesis) runs inside :func:`codec.determinism.deterministic`.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from codec.api import InputError
from codec.determinism import deterministic
from codec.models import BackboneConfig, MeanScaleHyperprior
from codec.selector import TemporalMaskSelector, hard_mask
from codec.temporal import TemporalPrior


@dataclass(frozen=True)
class SparcConfig:
    N: int = 128
    M: int = 192
    history: int = 1  # L: memory holds L + 1 hyper-decoder features
    state_dim: int = 9
    num_cameras: int = 3
    layers: int = 2
    heads: int = 8
    mlp_ratio: int = 4
    use_selector: bool = True  # False: the plain backbone (the paper's MS-ILLM row)
    temporal: bool = False  # entropy parameters also from the previous frame (codec.temporal)
    temporal_width: int = 192

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def backbone(self) -> BackboneConfig:
        return BackboneConfig(self.N, self.M)


@dataclass
class CodingState:
    """What both ends derive from z_hat, the memory and the robot state."""

    means: torch.Tensor  # (1, M, h, w)
    indexes: np.ndarray  # (M, h, w) int16 scale-table indices
    mask: np.ndarray  # (M, h, w) bool
    u: torch.Tensor  # (1, C_u, h, w), goes into the memory
    checksum: int
    offsets: np.ndarray | None = None  # (M, h, w) float64 symbol means of the temporal prior


@dataclass
class TemporalContext:
    """What the previous frame of a stream leaves both ends for the temporal prior."""

    y_hat: torch.Tensor  # (1, M, h, w) its decoded latent, 0 where masked
    mask: torch.Tensor  # (1, M, h, w) float, its mask
    z_symbols: torch.Tensor  # (1, N, hz, wz) float, its hyper-latent symbols

    def checksum(self, crc: int) -> int:
        for t in (self.y_hat, self.mask, self.z_symbols):
            crc = zlib.crc32(t.numpy().tobytes(), crc)
        return crc


class SPARC(nn.Module):
    def __init__(self, cfg: SparcConfig = SparcConfig()):
        super().__init__()
        self.cfg = cfg
        self.backbone = MeanScaleHyperprior(cfg.backbone)
        self.selector = (
            TemporalMaskSelector(cfg.backbone.u_channels, cfg.M, cfg.state_dim, cfg.history,
                                 cfg.num_cameras, layers=cfg.layers, heads=cfg.heads,
                                 mlp_ratio=cfg.mlp_ratio)
            if cfg.use_selector else None
        )
        self.temporal = (TemporalPrior(cfg.N, cfg.M, cfg.temporal_width)
                         if cfg.temporal else None)

    # ---- training -------------------------------------------------------------------
    def forward(self, x: torch.Tensor, memory: torch.Tensor | None = None,
                state: torch.Tensor | None = None, camera: torch.Tensor | None = None,
                use_mask: bool = True) -> dict:
        """x (B, 3, H, W) in [0, 1]; memory (B, L, C_u, h, w) of past u, oldest first.

        With the selector on, y_hat is multiplied by a straight-through Gumbel mask
        in training (a hard threshold in eval) before the synthesis; ``m`` and the
        local bit vector ``b`` are returned for the tilted rate loss.
        """
        out = self.backbone(x)
        if self.selector is None or not use_mask:
            out["m"] = torch.ones_like(out["y_hat"])
            return out
        u = out["u"]
        H = self._memory_with(u, memory)
        state, camera = self._defaults(x.shape[0], state, camera, x.device)
        logits = self.selector(H, state, camera)
        m = self.selector.gumbel_mask(logits) if self.training else hard_mask(logits)
        out["logits"], out["m"] = logits, m
        out["x_hat"] = self.backbone.g_s(out["y_hat"] * m)
        return out

    def _memory_with(self, u: torch.Tensor, memory: torch.Tensor | None) -> torch.Tensor:
        L = self.cfg.history
        if memory is None:  # a refresh: the memory holds the current feature only
            memory = u.detach().unsqueeze(1).expand(-1, L, -1, -1, -1)
        return torch.cat([memory, u.unsqueeze(1)], dim=1)

    def _defaults(self, batch, state, camera, device):
        if state is None:
            state = torch.zeros(batch, self.cfg.state_dim, device=device)
        if camera is None:
            camera = torch.zeros(batch, dtype=torch.long, device=device)
        return state, camera

    # ---- coding (batch of one, CPU) --------------------------------------------------
    def update(self, find_medians: bool = True) -> None:
        self.backbone.update(find_medians)

    def coding_state(self, z_hat: torch.Tensor, memory: torch.Tensor | None,
                     state: np.ndarray | None, camera: int, mask_ratio: float | None,
                     timings: dict | None = None,
                     context: TemporalContext | None = None) -> CodingState:
        """Derive means, scale indices and mask exactly as both ends must.

        With a temporal prior and the previous frame's ``context``, the scales (and
        the symbols' offsets) come from the prior; the means and the mask do not.
        """
        timings = {} if timings is None else timings
        offsets = None
        with deterministic():
            t0 = time.perf_counter()
            means, scales, u = self.backbone.hyper_synthesis(z_hat)
            if context is not None:
                if self.temporal is None:
                    raise InputError("a temporal context was given to a model without a prior")
                d, scales = self.temporal.y_params(means, scales, context.y_hat, context.mask)
                offsets = d[0].double().numpy()
            indexes = self.backbone.gaussian_conditional.build_indexes(scales)[0]
            t1 = time.perf_counter()
            state_t = torch.from_numpy(_state_array(state, self.cfg.state_dim)).unsqueeze(0)
            if self.selector is None:
                mask = np.ones(indexes.shape, dtype=bool)
                H = u.unsqueeze(1)
            else:
                H = self._memory_with(u, memory)
                logits = self.selector(H, state_t, torch.tensor([camera]))
                mask = hard_mask(logits, mask_ratio)[0].numpy().astype(bool)
            t2 = time.perf_counter()
        timings["hyper_dec_ms"] = (t1 - t0) * 1e3
        timings["mask_ms"] = (t2 - t1) * 1e3
        checksum = zlib.crc32(indexes.tobytes())
        checksum = zlib.crc32(np.packbits(mask).tobytes(), checksum)
        checksum = zlib.crc32(H.numpy().tobytes(), checksum)
        checksum = zlib.crc32(state_t.numpy().tobytes(), checksum)
        if context is not None:
            checksum = zlib.crc32(offsets.tobytes(), context.checksum(checksum))
        return CodingState(means, indexes, mask, u, checksum, offsets)

    def z_coding(self, context: TemporalContext) -> tuple[np.ndarray, np.ndarray]:
        """Means (float64) and scale indices of z's symbols under the temporal prior."""
        gc = self.backbone.gaussian_conditional
        with deterministic():
            means, scales = self.temporal.z_params(context.z_symbols)
            indexes = gc.build_indexes(scales)
        return means.double().numpy().reshape(-1), indexes.reshape(-1)

    def synthesize(self, y_hat: torch.Tensor) -> np.ndarray:
        """y_hat (B, M, h, w) -> (B, H, W, 3) uint8, on the deterministic path. Each image
        is computed on its own there (no oneDNN), so a batch gives the very pixels that
        one call per image gives (test)."""
        with deterministic():
            x_hat = self.backbone.g_s(y_hat).clamp(0, 1)
        return (x_hat.permute(0, 2, 3, 1).numpy() * 255.0 + 0.5).astype(np.uint8)

    def reconstruct(self, image: np.ndarray, memory: torch.Tensor | None = None,
                    state: np.ndarray | None = None, camera: int = 0,
                    mask_ratio: float | None = None) -> tuple[np.ndarray, CodingState]:
        """The model's own deterministic reconstruction, without entropy coding.

        Decoding the bytes the stream encoder writes must give exactly this image.
        """
        x = torch.from_numpy(image).permute(2, 0, 1).unsqueeze(0).float() / 255.0
        y, z = self.analyze(x)
        eb, gc = self.backbone.entropy_bottleneck, self.backbone.gaussian_conditional
        z_hat = eb.dequantize(eb.symbols(z))
        cs = self.coding_state(z_hat, memory, state, camera, mask_ratio)
        return self.synthesize(masked_y_hat(gc.symbols(y, cs.means), cs.means, cs.mask))[0], cs

    def analyze(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Encoder side only: x (1, 3, H, W) -> (y, z). Need not be deterministic."""
        with torch.no_grad():
            y = self.backbone.g_a(x)
            z = self.backbone.h_a(y)
        return y, z


def _state_array(state: np.ndarray | None, dim: int) -> np.ndarray:
    if state is None:
        return np.zeros(dim, dtype=np.float32)
    s = np.asarray(state, dtype=np.float32).reshape(-1)
    if s.shape != (dim,):
        raise InputError(f"robot state must have {dim} entries, got shape {np.shape(state)}")
    return s


def masked_y_hat(symbols: np.ndarray, means: torch.Tensor, mask: np.ndarray) -> torch.Tensor:
    """y_hat = m * (s + mu): masked entries are filled with zeros (paper §4.1)."""
    s = torch.from_numpy(symbols.astype(np.float32)).view_as(means)
    return (s + means) * torch.from_numpy(mask).to(means.dtype).unsqueeze(0)
