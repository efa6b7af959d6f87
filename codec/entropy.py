"""Entropy models in torch and arithmetic coding to bytes with constriction's ANS.

- :class:`EntropyBottleneck`: the factorized non-parametric density of Ballé et al.
  2018 (appendix 6.1) for the hyper-latent ``z``.
- :class:`GaussianConditional`: the conditional Gaussian of ``y`` given the
  hyper-decoder's means and scales, with a scale table for coding.

Training uses additive uniform noise for the likelihoods (the rate term), inference
rounds. Coding refuses to run until :meth:`update` has built the tables, the way
CompressAI's ``update()`` works, and raises :class:`TablesNotBuilt` otherwise.
"""

from __future__ import annotations

import math

import constriction
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from codec.api import CodecError, CorruptPayload

# The least probability constriction's 24-bit leaky models give a symbol in range: with
# 1e-9 here an improbable symbol was estimated at 30 bits but coded in <= 24, and frames
# far from the training data (PickPlaceCan's bins, codec trained on Lift) coded 5 % under
# the estimate.
LIKELIHOOD_BOUND = 2.0**-24


class TablesNotBuilt(CodecError):
    """Entropy coding was asked for before ``update()`` built the coding tables."""


class _LowerBound(torch.autograd.Function):
    """max(x, bound) whose gradient flows where x >= bound, or where descent raises x.

    A plain straight-through clamp lets the rate gradient push a clamped scale ever
    lower (it was seen driving scales to -700 in training); a hard clamp would stop
    a clamped value from ever coming back (Ballé et al.'s LowerBound).
    """

    @staticmethod
    def forward(ctx, x, bound):
        ctx.save_for_backward(x)
        ctx.bound = bound
        return torch.clamp(x, min=bound)

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        passes = (x >= ctx.bound) | (grad < 0)
        return grad * passes.to(grad.dtype), None


def _lower_bound(x: torch.Tensor, bound: float) -> torch.Tensor:
    return _LowerBound.apply(x, bound)


def quantize_ste(x: torch.Tensor, offset: torch.Tensor | float = 0.0) -> torch.Tensor:
    """round(x - offset) + offset with a straight-through gradient."""
    return x + (torch.round(x - offset) + offset - x).detach()


def words_to_bytes(words: np.ndarray) -> bytes:
    return np.asarray(words, dtype="<u4").tobytes()


def bytes_to_words(data: bytes) -> np.ndarray:
    if len(data) % 4:
        raise CorruptPayload(f"bitstream of {len(data)} bytes is not a whole number of words")
    return np.frombuffer(data, dtype="<u4").astype(np.uint32)


class EntropyBottleneck(nn.Module):
    """Factorized density p(z_c) per channel, eq. (A.?) of Ballé et al. 2018.

    The cumulative density is a small monotone network per channel; the likelihood of
    a quantization bin is ``c(z + 1/2) - c(z - 1/2)``. For coding, each channel's
    pmf over integer offsets ``-K..K`` around its median is tabulated by :meth:`update`.
    """

    def __init__(self, channels: int, filters: tuple[int, ...] = (3, 3, 3),
                 init_scale: float = 10.0, tail: int = 64):
        super().__init__()
        self.channels = channels
        self.tail = tail
        dims = (1, *filters, 1)
        scale = init_scale ** (1 / (len(filters) + 1))
        self.matrices = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.factors = nn.ParameterList()
        for i in range(len(filters) + 1):
            init = math.log(math.expm1(1 / scale / dims[i + 1]))
            self.matrices.append(nn.Parameter(torch.full((channels, dims[i + 1], dims[i]), init)))
            self.biases.append(nn.Parameter(torch.rand(channels, dims[i + 1], 1) - 0.5))
            if i < len(filters):
                self.factors.append(nn.Parameter(torch.zeros(channels, dims[i + 1], 1)))
        self.register_buffer("medians", torch.zeros(channels))
        self.register_buffer("_pmf", torch.zeros(0), persistent=False)
        self._tables: np.ndarray | None = None

    def _logits_cumulative(self, x: torch.Tensor) -> torch.Tensor:
        """x: (C, 1, B) -> logits of the cumulative density at x, same shape."""
        logits = x
        for i, matrix in enumerate(self.matrices):
            weight = F.softplus(matrix).to(x.dtype)
            logits = torch.matmul(weight, logits) + self.biases[i].to(x.dtype)
            if i < len(self.factors):
                logits = logits + torch.tanh(self.factors[i]).to(x.dtype) * torch.tanh(logits)
        return logits

    def _likelihood(self, z: torch.Tensor) -> torch.Tensor:
        """z: (C, 1, B) values at bin centres."""
        lower = self._logits_cumulative(z - 0.5)
        upper = self._logits_cumulative(z + 0.5)
        # Evaluate in the tail where the sigmoids are far from saturating; a bin centred
        # on the median has lower == -upper, where torch.sign would give 0 (and p = 0).
        sign = torch.where(lower + upper > 0, -1.0, 1.0).to(lower.dtype).detach()
        return torch.abs(torch.sigmoid(sign * upper) - torch.sigmoid(sign * lower))

    @torch.no_grad()
    def _find_medians(self) -> torch.Tensor:
        """Bisection for c(m) = 1/2 per channel (the logits are monotone in x)."""
        lo = torch.full((self.channels, 1, 1), -512.0, dtype=torch.float64)
        hi = -lo
        for _ in range(40):
            mid = (lo + hi) / 2
            below = self._logits_cumulative(mid) < 0
            lo = torch.where(below, mid, lo)
            hi = torch.where(below, hi, mid)
        return ((lo + hi) / 2).view(-1).float()

    def forward(self, z: torch.Tensor, training: bool | None = None):
        """Returns (z_hat for the hyper-synthesis, likelihoods). z: (B, C, h, w)."""
        training = self.training if training is None else training
        if training:
            self.medians.copy_(self._find_medians())
        med = self.medians.view(1, -1, 1, 1)
        if training:
            z_noisy = z + torch.empty_like(z).uniform_(-0.5, 0.5)
            z_hat = quantize_ste(z, med)
        else:
            z_noisy = z_hat = torch.round(z - med) + med
        b, c, h, w = z.shape
        flat = z_noisy.permute(1, 0, 2, 3).reshape(c, 1, -1)
        lik = self._likelihood(flat).reshape(c, b, h, w).permute(1, 0, 2, 3)
        return z_hat, _lower_bound(lik, LIKELIHOOD_BOUND)

    @torch.no_grad()
    def update(self, find_medians: bool = True) -> None:
        """Build the per-channel pmf tables over ``-tail..tail`` (float64), around medians
        found again (after training) or, with ``find_medians=False``, those the weights
        carry. A loaded model keeps its own: found again, they moved by 1.5e-8 on another
        CPU (its float64 matmul rounds differently), and two ends on two machines would
        quantize the hyper-latent around different medians."""
        if find_medians:
            self.medians.copy_(self._find_medians())
        k = torch.arange(-self.tail, self.tail + 1, dtype=torch.float64)
        centres = self.medians.double().view(-1, 1, 1) + k.view(1, 1, -1)
        pmf = self._likelihood(centres).view(self.channels, -1).clamp_min(0.0)
        self._tables = np.ascontiguousarray(pmf.numpy().astype(np.float64))

    def _require_tables(self) -> np.ndarray:
        if self._tables is None:
            raise TablesNotBuilt("EntropyBottleneck: call update() before compress/decompress")
        return self._tables

    def symbols(self, z: torch.Tensor) -> np.ndarray:
        """Integer symbols round(z - median), clamped to the table range. z: (1, C, h, w)."""
        med = self.medians.view(1, -1, 1, 1)
        s = torch.round(z - med).clamp(-self.tail, self.tail)
        return s.to(torch.int64).numpy()

    def dequantize(self, symbols: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(symbols.astype(np.float32)) + self.medians.view(1, -1, 1, 1)

    def _probabilities(self, shape: tuple[int, ...]) -> np.ndarray:
        tables = self._require_tables()
        _, c, h, w = shape
        channel = np.repeat(np.arange(c), h * w)
        return tables[channel]

    def compress(self, z: torch.Tensor) -> tuple[bytes, np.ndarray]:
        s = self.symbols(z)
        probs = self._probabilities(s.shape)
        enc = constriction.stream.stack.AnsCoder()
        model = constriction.stream.model.Categorical(perfect=False)
        enc.encode_reverse((s.reshape(-1) + self.tail).astype(np.int32), model, probs)
        return words_to_bytes(enc.get_compressed()), s

    def decompress(self, data: bytes, shape: tuple[int, ...]) -> np.ndarray:
        probs = self._probabilities(shape)
        model = constriction.stream.model.Categorical(perfect=False)
        try:
            # The coder refuses some hostile words already when built (a last word of 0).
            dec = constriction.stream.stack.AnsCoder(bytes_to_words(data))
            s = dec.decode(model, probs)
        except (ValueError, RuntimeError) as e:
            raise CorruptPayload(f"hyper-latent bitstream does not decode: {e}") from e
        if not dec.is_empty():
            raise CorruptPayload("hyper-latent bitstream has bits left over after decoding")
        return (np.asarray(s, dtype=np.int64) - self.tail).reshape(shape)


class GaussianConditional(nn.Module):
    """p(y | mu, sigma): a Gaussian convolved with a unit uniform (Minnen et al. 2018).

    Coding quantizes sigma up to the nearest entry of a log-spaced scale table, so
    both ends derive identical integer scale indices from the hyper-decoder output.
    """

    def __init__(self, scale_min: float = 0.11, scale_max: float = 256.0, levels: int = 64,
                 tail: int = 255):
        super().__init__()
        self.scale_min = scale_min
        self.tail = tail
        table = torch.exp(torch.linspace(math.log(scale_min), math.log(scale_max), levels))
        self.register_buffer("scale_table", table.double())
        self._ready = False

    def update(self) -> None:
        self._ready = True

    @staticmethod
    def _std_normal_cdf(x: torch.Tensor) -> torch.Tensor:
        return 0.5 * torch.erfc(-x / math.sqrt(2.0))

    def likelihood(self, y: torch.Tensor, scales: torch.Tensor,
                   means: torch.Tensor) -> torch.Tensor:
        scales = _lower_bound(scales, self.scale_min)
        v = torch.abs(y - means)
        upper = self._std_normal_cdf((0.5 - v) / scales)
        lower = self._std_normal_cdf((-0.5 - v) / scales)
        return _lower_bound(upper - lower, LIKELIHOOD_BOUND)

    def forward(self, y: torch.Tensor, scales: torch.Tensor, means: torch.Tensor,
                training: bool | None = None):
        """Returns (y_hat for the synthesis, likelihoods of each entry)."""
        training = self.training if training is None else training
        if training:
            y_noisy = y + torch.empty_like(y).uniform_(-0.5, 0.5)
            y_hat = quantize_ste(y, means)
        else:
            y_noisy = y_hat = torch.round(y - means) + means
        return y_hat, self.likelihood(y_noisy, scales, means)

    def build_indexes(self, scales: torch.Tensor) -> np.ndarray:
        """Index of the smallest table scale >= sigma (int16 per entry)."""
        table = self.scale_table[:-1].to(scales.dtype)
        idx = (scales.unsqueeze(-1) > table).sum(-1)
        return idx.to(torch.int16).numpy()

    def symbols(self, y: torch.Tensor | np.ndarray,
                means: torch.Tensor | np.ndarray) -> np.ndarray:
        """round(y - mu) clamped to the coder's range, in numpy (half to even, as torch).

        numpy, not torch: right after the single-threaded coding-state pass a torch op
        would pay for waking torch's thread pool inside the entropy-coding stage.
        """
        y, means = (v.detach().numpy() if torch.is_tensor(v) else v for v in (y, means))
        s = np.rint(y - means)
        return np.clip(s, -self.tail, self.tail).astype(np.int64)

    def _require(self) -> None:
        if not self._ready:
            raise TablesNotBuilt("GaussianConditional: call update() before compress/decompress")

    def _stds(self, indexes: np.ndarray) -> np.ndarray:
        return self.scale_table.numpy()[indexes.astype(np.int64)]

    @staticmethod
    def _means(means: np.ndarray | None, n: int) -> np.ndarray:
        if means is None:
            return np.zeros(n, dtype=np.float64)
        return np.ascontiguousarray(means, dtype=np.float64).reshape(-1)

    def compress(self, symbols: np.ndarray, indexes: np.ndarray,
                 means: np.ndarray | None = None) -> bytes:
        """Code 1-D arrays of symbols with their scale indices (the unmasked entries only),
        around ``means`` (a temporal prior's offsets; 0 for the hyperprior)."""
        self._require()
        enc = constriction.stream.stack.AnsCoder()
        if symbols.size:
            model = constriction.stream.model.QuantizedGaussian(-self.tail, self.tail)
            enc.encode_reverse(symbols.astype(np.int32), model,
                               self._means(means, symbols.size), self._stds(indexes))
        return words_to_bytes(enc.get_compressed())

    def decompress(self, data: bytes, indexes: np.ndarray,
                   means: np.ndarray | None = None) -> np.ndarray:
        self._require()
        if indexes.size == 0:
            return np.zeros(0, dtype=np.int64)
        model = constriction.stream.model.QuantizedGaussian(-self.tail, self.tail)
        means = self._means(means, indexes.size)
        try:
            dec = constriction.stream.stack.AnsCoder(bytes_to_words(data))
            s = dec.decode(model, means, self._stds(indexes))
        except (ValueError, RuntimeError) as e:
            raise CorruptPayload(f"latent bitstream does not decode: {e}") from e
        if not dec.is_empty():
            raise CorruptPayload("latent bitstream has bits left over after decoding")
        return np.asarray(s, dtype=np.int64)
